//! Ray-cast volume rendering as a two-stage streaming pipeline (Kim 2008, ch. 5–6).
//!
//! | module | role |
//! |---|---|
//! | [`camera`] | look-at cameras, primary rays, `world_from_voxel` |
//! | [`transfer_function`] | piecewise-linear colour/opacity, opacity-corrected lookup tables |
//! | [`volume`] | the kernels' sample grid (`u8` or 16-bit codes) |
//! | [`paged_volume`] | bricks loaded on demand into a budgeted pool (volumes larger than memory) |
//! | [`minmax_tree`] | min/max octree over bricks, classified per transfer function |
//! | [`leaf_grid`] | the classified leaf level, padded; the DDA leaf walk of stage 1 |
//! | [`store_bricks`] | bricks of a voxcast store (3-D, a time step, a cut) for paged volumes |
//! | [`segment_lists`] | stage 1: per-tile ray-segment lists, approximation + refining |
//! | [`kernel`] | stage 2: sampling, compositing, early ray termination (scalar / AVX2 / AVX-512) |
//! | [`tile_queue`] | the bounded, lock-free hand-off of tiles from stage 1 to the workers |
//! | [`tile_pixels`] | a rendered tile over the background, un-premultiplied, to bytes |
//! | [`frame`] | both stages run concurrently through a bounded queue, with busy-time stats |

#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod camera;
pub mod frame;
pub mod kernel;
pub mod leaf_grid;
pub mod minmax_tree;
pub mod paged_volume;
pub mod segment_lists;
pub mod store_bricks;
pub mod tile_pixels;
pub mod tile_queue;
pub mod transfer_function;
pub mod volume;

pub use camera::{Camera, Projection, RayGen, WorldFromVoxel};
pub use frame::{FrameStats, Image, RenderOptions, Renderer};
pub use kernel::{KernelKind, Shading};
pub use transfer_function::TransferFunction;
pub use volume::Volume;

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("{0}")]
    InvalidArgument(String),
    #[error("{0}")]
    InvalidData(String),
}
