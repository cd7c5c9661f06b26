//! Stage-2 kernel speed: scalar vs AVX2 vs AVX-512 on a Marschner–Lobb volume.
//!
//! ```text
//! cargo run -p voxcast-render --release --example kernel_speed [-- N SIZE VIEWS THREADS REPS]
//! ```
//! `KERNELS=avx512,scalar` limits the kernels measured; `KERNEL_ONLY=1` skips the frame table;
//! `LEAF=4` builds the min/max tree with 4³ leaves instead of 8³ (the lists stay over 16³ nodes).
//! `RAW=FILE.raw DIMS=NX,NY,NZ OPACITY=V0:A0,V1:A1,..` renders a raw `u8` volume with that
//! opacity ramp (white) instead, e.g. the render benchmark's data sets saved with
//! `voxcast.datasets.aneurism(256).tofile(...)`. For the kernel-only table, `MODE=whole` gives
//! every tile one range over the whole ray (the reference mode's lists), `REFINE=0` turns
//! refining off, `ERT=2` early termination (any threshold above 1), `LIST=8` makes the lists
//! over 8³-cell nodes instead of 16³ and `K=4` overrides the approximation's k.
//!
//! Defaults: 256³ `u8` Marschner–Lobb, 512×512, opacity ramp 0 → 0.2 over values 100–255,
//! 8³ leaves, sample distance 1 voxel, early termination at 0.99, approximation + refining,
//! 2 threads, 20 views over a full turn at 20° elevation (perspective and orthographic).
//!
//! Two measurements per kernel:
//! * **frame**: `Renderer::render` with `RenderOptions { kernel: Some(..) }`, both stages on the
//!   given threads; median over the views of ms per frame, of stage-1 busy ms, and of samples per
//!   second per stage-2 worker (samples over the workers' busy time, which includes time a worker
//!   waits for a core while stage 1 runs on it).
//! * **kernel only**: every tile's `TileWork` of a view made up front, then `render_tile` on this
//!   thread, each tile timed on its own and the fastest of REPS runs (default 5) kept, so time
//!   the core spent elsewhere drops out; median over the views of ms per frame on one core and
//!   samples per second.

mod common;

use std::error::Error;
use std::time::Instant;

use voxcast_render::camera::{Camera, Projection, WorldFromVoxel};
use voxcast_render::kernel::{render_tile, KernelCtx, KernelKind};
use voxcast_render::leaf_grid::LeafGrid;
use voxcast_render::segment_lists::{choose_k, tiles_in_z_order, ListMode, Stage1, TILE};
use voxcast_render::transfer_function::Table;
use voxcast_render::{RenderOptions, Renderer, TransferFunction, Volume};

/// Marschner–Lobb test signal (f_M = 6, α = 0.25) on [-1, 1]³, scaled to 0..255.
fn marschner_lobb(n: usize) -> Result<Volume, Box<dyn Error>> {
    let (fm, alpha) = (6.0f64, 0.25f64);
    let pi = std::f64::consts::PI;
    let c = |i: usize| 2.0 * i as f64 / (n - 1) as f64 - 1.0;
    let mut d = Vec::with_capacity(n * n * n);
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let (x, y, z) = (c(x), c(y), c(z));
                let r = (x * x + y * y).sqrt();
                let rho_r = (2.0 * pi * fm * (pi * r / 2.0).cos()).cos();
                let v =
                    (1.0 - (pi * z / 2.0).sin() + alpha * (1.0 + rho_r)) / (2.0 * (1.0 + alpha));
                d.push((v.clamp(0.0, 1.0) * 255.0).round() as u8);
            }
        }
    }
    Ok(Volume::from_slice(&d, [n, n, n], None)?)
}

fn camera(n: usize, view: usize, views: usize, ortho: bool) -> Camera {
    let c = (n - 1) as f64 / 2.0;
    let r = c * 3f64.sqrt();
    let az = 2.0 * std::f64::consts::PI * view as f64 / views as f64;
    let el = 20f64.to_radians();
    let e = [az.sin() * el.cos(), -az.cos() * el.cos(), el.sin()];
    let (dist, projection) = if ortho {
        (3.0 * r, Projection::Orthographic { height: 2.0 * r })
    } else {
        (
            r / 15f64.to_radians().sin(),
            Projection::Perspective { fov_y_deg: 30.0 },
        )
    };
    Camera {
        eye: [c + dist * e[0], c + dist * e[1], c + dist * e[2]],
        target: [c; 3],
        up: [0.0, 0.0, 1.0],
        projection,
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let arg = |i: usize, default: usize| args.get(i).copied().unwrap_or(default);
    let (n, size, views, threads, reps) =
        (arg(0, 256), arg(1, 512), arg(2, 20), arg(3, 2), arg(4, 5));
    let t0 = Instant::now();
    let raw = std::env::var("RAW").ok();
    let (volume, tf, what) = match &raw {
        Some(path) => {
            let dims: Vec<usize> = std::env::var("DIMS")?
                .split(',')
                .map(|d| d.parse())
                .collect::<Result<_, _>>()?;
            let dims: [usize; 3] = dims.try_into().map_err(|_| "DIMS is NX,NY,NZ")?;
            let opacity = common::parse_opacity(&std::env::var("OPACITY")?)?;
            let tf = TransferFunction {
                opacity,
                color: vec![(0.0, [1.0; 3])],
                unit_distance: 1.0,
            };
            (
                Volume::from_slice(&std::fs::read(path)?, dims, None)?,
                tf,
                format!("{path} {dims:?}"),
            )
        }
        None => (
            marschner_lobb(n)?,
            TransferFunction {
                opacity: vec![(100.0, 0.0), (255.0, 0.2)],
                color: vec![(0.0, [1.0, 0.6, 0.2]), (255.0, [0.9, 0.9, 1.0])],
                unit_distance: 1.0,
            },
            format!("{n}³ u8 Marschner–Lobb"),
        ),
    };
    let n = volume.dims.iter().copied().max().unwrap_or(n);
    let leaf: usize = std::env::var("LEAF").map_or(Ok(8), |v| v.parse())?;
    let renderer = Renderer::new(volume, WorldFromVoxel::identity(), leaf)?;
    println!(
        "{what} built in {:.1} s; {size}² image, {threads} threads, {views} views",
        t0.elapsed().as_secs_f64()
    );
    let kernels: Vec<KernelKind> = [KernelKind::Scalar, KernelKind::Avx2, KernelKind::Avx512]
        .into_iter()
        .filter(|k| k.available())
        .filter(|k| std::env::var("KERNELS").map_or(true, |v| v.split(',').any(|n| n == k.name())))
        .collect();

    if std::env::var("KERNEL_ONLY").is_err() {
        println!("\nframe (Renderer::render, {threads} threads): medians over the views");
        println!("| kernel | projection | ms/frame | stage-1 busy ms | M samples/s per worker | M samples | speed-up |");
        println!("|---|---|---|---|---|---|---|");
        for ortho in [false, true] {
            let mut base = None;
            for &kernel in &kernels {
                let opts = RenderOptions {
                    width: size,
                    height: size,
                    threads,
                    kernel: Some(kernel),
                    ..Default::default()
                };
                let (mut ms, mut s1, mut rate, mut msamples) = (vec![], vec![], vec![], vec![]);
                for view in 0..views {
                    let (_, s) = renderer.render(&camera(n, view, views, ortho), &tf, &opts)?;
                    ms.push(s.frame_secs * 1e3);
                    s1.push(s.stage1_busy_secs * 1e3);
                    rate.push(s.num_samples as f64 / (s.stage2_busy_secs * threads as f64) / 1e6);
                    msamples.push(s.num_samples as f64 / 1e6);
                }
                let m = median(ms);
                let b = *base.get_or_insert(m);
                println!(
                    "| {} | {} | {m:.1} | {:.1} | {:.0} | {:.2} | {:.2}× |",
                    kernel.name(),
                    if ortho { "ortho" } else { "persp" },
                    median(s1),
                    median(rate),
                    median(msamples),
                    b / m
                );
            }
        }
    }
    println!(
        "\nkernel only (render_tile on one core, tile work made up front): medians over the views"
    );
    println!("| kernel | projection | ms/frame | M samples/s | speed-up |");
    println!("|---|---|---|---|---|");
    let step = renderer.world_from_voxel.min_spacing();
    let table = Table::build(&tf, 255.0, |s| s, step)?;
    let occupancy = renderer.tree.classify(&table);
    for ortho in [false, true] {
        let mut ms = vec![vec![]; kernels.len()];
        let mut rate = vec![vec![]; kernels.len()];
        for view in 0..views {
            let rays = camera(n, view, views, ortho).ray_gen(size, size)?;
            let wfv = renderer.world_from_voxel;
            // The renderer's defaults: lists over 16³-cell nodes, refining with the leaf bitmap.
            let list_cells: usize = std::env::var("LIST").map_or(Ok(16), |v| v.parse())?;
            let list_level = (list_cells / leaf.min(list_cells)).trailing_zeros() as usize;
            let list_side = renderer.tree.leaf_size << list_level;
            let k = choose_k(
                &rays,
                &wfv,
                renderer.volume.dims,
                list_side,
                voxcast_render::frame::MAX_K,
            )
            .unwrap_or(1);
            let k: usize = std::env::var("K").map_or(Ok(k), |v| v.parse())?;
            let mode = if std::env::var("MODE").is_ok_and(|m| m == "whole") {
                ListMode::Whole
            } else {
                ListMode::Approximate { k }
            };
            let no_refine = std::env::var("REFINE").is_ok_and(|v| v == "0");
            let termination: f32 = std::env::var("ERT").map_or(Ok(0.99), |v| v.parse())?;
            let grid = LeafGrid::new(&renderer.tree, &occupancy, list_level);
            let mut stage1 = Stage1::new(&renderer.tree, &grid, rays, wfv, step, mode, false);
            let work: Vec<_> = tiles_in_z_order(size, size)
                .iter()
                .enumerate()
                .map(|(i, &(x0, y0))| stage1.tile(i, x0, y0))
                .collect();
            let ctx = KernelCtx {
                volume: &renderer.volume,
                table: &table,
                rays,
                world_from_voxel: wfv,
                step,
                termination,
                leaf_shift: renderer.tree.leaf_size.trailing_zeros(),
                leaf_dims: renderer.tree.level_dims[0].map(|d| d as u32),
                shading: None,
                leaf_bitmap: (!no_refine).then_some(grid.bitmap.as_slice()),
                paged: None,
            };
            let mut buf = vec![[0f32; 4]; TILE * TILE];
            let mut best = vec![vec![f64::INFINITY; work.len()]; kernels.len()];
            let mut samples = vec![0u64; kernels.len()];
            for _ in 0..reps {
                for (ki, &kernel) in kernels.iter().enumerate() {
                    samples[ki] = 0;
                    for (w, b) in work.iter().zip(best[ki].iter_mut()) {
                        let t = Instant::now();
                        samples[ki] += render_tile(kernel, &ctx, w, &mut buf).samples;
                        *b = b.min(t.elapsed().as_secs_f64());
                    }
                }
            }
            for ki in 0..kernels.len() {
                let secs: f64 = best[ki].iter().sum();
                ms[ki].push(secs * 1e3);
                rate[ki].push(samples[ki] as f64 / secs / 1e6);
            }
        }
        let base = median(ms[0].clone());
        for (ki, kernel) in kernels.iter().enumerate() {
            let m = median(ms[ki].clone());
            println!(
                "| {} | {} | {m:.1} | {:.0} | {:.2}× |",
                kernel.name(),
                if ortho { "ortho" } else { "persp" },
                median(rate[ki].clone()),
                base / m
            );
        }
    }
    Ok(())
}
