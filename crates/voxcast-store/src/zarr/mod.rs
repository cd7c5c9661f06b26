//! The Zarr v3 subset voxcast writes and reads: groups, and arrays with the `sharding_indexed` codec
//! holding uncompressed (`bytes`, little-endian) inner chunks, index `bytes` + `crc32c` at the end.

pub mod metadata;
pub mod shard_index;
