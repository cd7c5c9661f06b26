//! voxcast's store layer: the Zarr v3 sharded container, the layouts, the streaming writer, the read
//! planner with its block cache, and hyperslab queries. Slices are hyperslabs one sample thick.

#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod array_spec;
pub mod cache;
pub mod calibrate;
pub mod device_model;
pub mod dtype;
pub mod error;
pub mod io;
#[cfg(target_os = "linux")]
pub mod io_ring;
pub mod layout;
pub mod plan;
pub mod store;
pub mod strided;
pub mod writer;
pub mod zarr;

pub use array_spec::ArraySpec;
pub use device_model::DeviceProfile;
pub use dtype::DataType;
pub use error::{Result, StoreError};
pub use layout::{LayoutParams, LAYOUTS};
pub use plan::{IoStats, ReadPolicy};
pub use store::{ReadOptions, Store};
pub use writer::{FieldInfo, StoreWriter};
#[cfg(test)]
mod roundtrip_tests;
