//! Isosurfaces of scalar volumes.
//!
//! * [`case_table`] — the 256 marching-cubes cases, generated from one rule per cube face so that
//!   neighbouring cubes always agree on a shared face: the surface is watertight by construction.
//! * [`volume_to_mesh`] — welded, multithreaded extraction from an in-memory volume.
//! * [`cut_to_mesh`] — index-driven extraction from a store's hyperplane cut, streamed in
//!   batches (traversal and reads on one thread, triangulation on another).

#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod case_table;
pub mod cut_to_mesh;
pub mod volume_to_mesh;

pub use volume_to_mesh::{block_to_mesh, volume_to_mesh, Mesh, MeshStream, CUBE_PRIVATE};
