//! Full-volume marching-cubes timing on the Marschner–Lobb signal (as in the Python bench):
//! 256³ uint8 at level 127.5 and 512³ float32 at level 0.5. Median of 5 runs on rayon's pool
//! (set `RAYON_NUM_THREADS`). `cargo run --release -p voxcast-iso --example mc_bench [reps]
//! [256|512|check]`; `check` compares the 256³ mesh with the cube-at-a-time path of
//! `block_to_mesh`.

use std::time::Instant;

/// Marschner & Lobb (1994) on [-1, 1]³, axes (z, y, x), f64 math then cast; values in [0, 1].
fn marschner_lobb(n: usize) -> Vec<f32> {
    let (f_m, alpha) = (6.0f64, 0.25f64);
    let c = |i: usize| -1.0 + 2.0 * i as f64 / (n - 1) as f64;
    let pi = std::f64::consts::PI;
    // The radial part depends on (y, x) only.
    let mut radial = vec![0f64; n * n];
    for y in 0..n {
        for x in 0..n {
            let r = (c(x) * c(x) + c(y) * c(y)).sqrt();
            radial[y * n + x] = (2.0 * pi * f_m * (pi * r / 2.0).cos()).cos();
        }
    }
    let mut v = Vec::with_capacity(n * n * n);
    for z in 0..n {
        let sz = (pi * c(z) / 2.0).sin();
        for &rr in &radial {
            v.push(((1.0 - sz + alpha * (1.0 + rr)) / (2.0 * (1.0 + alpha))) as f32);
        }
    }
    v
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn bench<T: voxcast_iso::volume_to_mesh::Sample>(
    name: &str,
    data: &[T],
    n: usize,
    level: f32,
    reps: usize,
) {
    let shape = [n, n, n];
    let warm = voxcast_iso::volume_to_mesh(data, shape, level, [1.0; 3]).expect("mesh");
    let mut secs = Vec::new();
    for _ in 0..reps {
        let t0 = Instant::now();
        let m = voxcast_iso::volume_to_mesh(data, shape, level, [1.0; 3]).expect("mesh");
        secs.push(t0.elapsed().as_secs_f64());
        assert_eq!(m.faces.len(), warm.faces.len());
        drop(m);
    }
    let mut s = secs.clone();
    s.sort_by(f64::total_cmp);
    println!(
        "{name}: median {:.1} ms (min {:.1}, max {:.1}), {} triangles, {} vertices",
        median(secs) * 1e3,
        s[0] * 1e3,
        s[s.len() - 1] * 1e3,
        warm.faces.len(),
        warm.vertices.len()
    );
}

fn main() {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(5);
    let which = std::env::args().nth(2).unwrap_or_default();
    println!("rayon threads: {}", rayon::current_num_threads());
    if which == "check" {
        let f = marschner_lobb(256);
        let shape = [256; 3];
        let fast = voxcast_iso::volume_to_mesh(&f, shape, 0.5, [1.0; 3]).expect("mesh");
        let mut slow = voxcast_iso::block_to_mesh(&f, shape, 0.5, [1.0; 3]).expect("mesh");
        slow.edge_keys.clear();
        assert_eq!(fast, slow, "sweep and cube-at-a-time meshes differ");
        println!("identical: {} triangles", fast.faces.len());
        return;
    }
    if which != "512" {
        let f = marschner_lobb(256);
        let u: Vec<u8> = f
            .iter()
            .map(|&v| (f64::from(v).clamp(0.0, 1.0) * 255.0).round_ties_even() as u8)
            .collect();
        bench("ml256 uint8 @127.5", &u, 256, 127.5, reps);
    }
    if which != "256" {
        let f = marschner_lobb(512);
        bench("ml512 float32 @0.5", &f, 512, 0.5, reps);
    }
}
