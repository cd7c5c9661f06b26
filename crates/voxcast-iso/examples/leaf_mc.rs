//! Cut-query triangulation cost: a raw `u8` volume cut into leaf boxes (cells of `LEAF`³ plus
//! the halo a cut query reads: one sample below, two above), each triangulated on its own with
//! `block_cells_to_mesh`, on one thread, against `volume_to_mesh` of the whole volume on one
//! thread (`REPS` runs, default 3; min and median at the end). `cargo run --release -p voxcast-iso --example leaf_mc -- FILE.raw NZ NY NX LEVEL [LEAF]`

use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let data = std::fs::read(&a[0])?;
    let shape: [usize; 3] = [a[1].parse()?, a[2].parse()?, a[3].parse()?];
    let level: f32 = a[4].parse()?;
    let leaf: usize = a.get(5).map_or(Ok(16), |s| s.parse())?;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let reps: usize = std::env::var("REPS").map_or(Ok(3), |v| v.parse())?;
    let (mut whole_ms, mut leaf_ms) = (Vec::new(), Vec::new());
    for rep in 0..reps {
        let t = Instant::now();
        let whole = pool.install(|| voxcast_iso::volume_to_mesh(&data, shape, level, [1.0; 3]))?;
        let whole_secs = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (mut faces, mut verts, mut boxes) = (0usize, 0usize, 0usize);
        let mut buf = Vec::new();
        let cubes = shape.map(|n| n - 1);
        for z in (0..cubes[0]).step_by(leaf) {
            for y in (0..cubes[1]).step_by(leaf) {
                for x in (0..cubes[2]).step_by(leaf) {
                    let lo = [z, y, x];
                    let own_hi = [0, 1, 2].map(|k| (lo[k] + leaf).min(cubes[k]));
                    let b0 = lo.map(|v| v.saturating_sub(1));
                    let b1 = [0, 1, 2].map(|k| (own_hi[k] + 2).min(shape[k]));
                    let dims = [0, 1, 2].map(|k| b1[k] - b0[k]);
                    buf.clear();
                    for zz in b0[0]..b1[0] {
                        for yy in b0[1]..b1[1] {
                            let i = (zz * shape[1] + yy) * shape[2];
                            buf.extend_from_slice(&data[i + b0[2]..i + b1[2]]);
                        }
                    }
                    let cells = [0, 1, 2].map(|k| (lo[k] - b0[k], own_hi[k] - b0[k]));
                    let m = voxcast_iso::volume_to_mesh::block_cells_to_mesh(
                        &buf, dims, cells, level, [1.0; 3],
                    )?;
                    faces += m.faces.len();
                    verts += m.vertices.len();
                    boxes += 1;
                }
            }
        }
        let leaf_secs = t.elapsed().as_secs_f64();
        println!(
            "rep {rep}: whole {:.0} ms ({} faces, {} verts) | {boxes} leaf boxes {:.0} ms ({faces} faces, {verts} verts incl. dup/halo) | ratio {:.2}",
            whole_secs * 1e3,
            whole.faces.len(),
            whole.vertices.len(),
            leaf_secs * 1e3,
            leaf_secs / whole_secs
        );
        whole_ms.push(whole_secs * 1e3);
        leaf_ms.push(leaf_secs * 1e3);
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        (v[0], v[v.len() / 2])
    };
    let ((w0, w1), (l0, l1)) = (med(&mut whole_ms), med(&mut leaf_ms));
    println!("min / median ms: whole {w0:.0} / {w1:.0}, leaf boxes {l0:.0} / {l1:.0}");
    Ok(())
}
