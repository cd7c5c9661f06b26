//! Stage-1 cost: the corner-ray walks and the per-tile list building of one frame, on a raw
//! `u8` volume, without stage 2.
//!
//! ```text
//! cargo run -p voxcast-render --release --example stage1_speed -- FILE.raw NX NY NZ V0:A0,V1:A1,.. [SIZE VIEWS]
//! ```
//! The opacity points are (value, opacity per voxel); 20° elevation, perspective, 30° field of
//! view, views over a full turn. Prints medians over the views of ms per frame for the walks
//! alone (every corner ray traced once) and for whole tiles (walks + lists).

mod common;

use std::error::Error;
use std::time::Instant;

use voxcast_render::camera::{Camera, WorldFromVoxel};
use voxcast_render::leaf_grid::LeafGrid;
use voxcast_render::minmax_tree::MinMaxTree;
use voxcast_render::segment_lists::{choose_k, tiles_in_z_order, ListMode, Stage1, TILE};
use voxcast_render::transfer_function::Table;
use voxcast_render::{TransferFunction, Volume};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 5 {
        return Err("usage: stage1_speed FILE.raw NX NY NZ V0:A0,V1:A1,.. [SIZE VIEWS]".into());
    }
    let dims = [args[1].parse()?, args[2].parse()?, args[3].parse()?];
    let data = std::fs::read(&args[0])?;
    let opacity = common::parse_opacity(&args[4])?;
    let size: usize = args.get(5).map_or(Ok(512), |s| s.parse())?;
    let views: usize = args.get(6).map_or(Ok(12), |s| s.parse())?;
    let volume = Volume::from_slice(&data, dims, None)?;
    let tree = MinMaxTree::build(&volume, 8);
    let tf = TransferFunction {
        opacity,
        color: vec![(0.0, [1.0; 3])],
        unit_distance: 1.0,
    };
    let wfv = WorldFromVoxel::identity();
    let table = Table::build(&tf, 255.0, |s| s, 1.0)?;
    let occupancy = tree.classify(&table);
    let grid = LeafGrid::new(&tree, &occupancy, 1);
    println!(
        "{dims:?}: {} of {} leaves non-empty; {size}² image, {views} views",
        occupancy.num_nonempty_leaves,
        occupancy.levels[0].len()
    );
    let (mut walks, mut tiles_ms, mut traced) = (vec![], vec![], vec![]);
    for view in 0..views {
        let az = 360.0 * view as f64 / views as f64;
        let camera = Camera::orbit(dims, [1.0; 3], az, 20.0, 1.0, false);
        let rays = camera.ray_gen(size, size)?;
        let k = choose_k(
            &rays,
            &wfv,
            dims,
            grid.leaf_size as usize,
            voxcast_render::frame::MAX_K,
        )
        .unwrap_or(1);
        let mode = ListMode::Approximate { k };
        let mut stage1 = Stage1::new(&tree, &grid, rays, wfv, 1.0, mode, false);
        let t0 = Instant::now();
        let cols = size.div_ceil(TILE) * TILE / k + 1;
        for cy in 0..cols {
            for cx in 0..cols {
                std::hint::black_box(stage1.trace((cx * k) as f64, (cy * k) as f64, false));
            }
        }
        walks.push(t0.elapsed().as_secs_f64() * 1e3);
        let mut stage1 = Stage1::new(&tree, &grid, rays, wfv, 1.0, mode, false);
        let t0 = Instant::now();
        let mut n = 0;
        for (i, &(x0, y0)) in tiles_in_z_order(size, size).iter().enumerate() {
            n += std::hint::black_box(stage1.tile(i, x0, y0)).traced_rays;
        }
        tiles_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        traced.push(f64::from(n));
    }
    println!(
        "walks {:.3} ms, tiles (walks + lists) {:.3} ms, {:.0} corner rays (medians)",
        median(walks),
        median(tiles_ms),
        median(traced)
    );
    Ok(())
}
