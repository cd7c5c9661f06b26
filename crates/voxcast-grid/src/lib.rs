//! Pure index math for voxcast: no I/O, no allocation beyond small vectors.
//!
//! * [`shape`] — C-order strides, element counts, ceil division.
//! * [`order`] — the storage order of chunks inside a shard: lexicographic with an axis priority, or
//!   Morton (Z-order); both as a bijection between chunk coordinates and ranks.
//! * [`component`] — the C-CODE components of the dissertation (§3.1): which grid points belong to which
//!   component for a given `k`, and the bijection between field and component coordinates.
//! * [`selection`] — per-axis selections (`start:stop:step`) and their restriction to a component.

#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod component;
pub mod order;
pub mod selection;
pub mod shape;

pub use component::{AxisMap, ComponentCode};
pub use order::ChunkOrder;
pub use selection::AxisSelection;
