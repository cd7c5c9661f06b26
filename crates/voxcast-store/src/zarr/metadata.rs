//! `zarr.json` documents: the group (with voxcast's attributes) and its sharded arrays.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use voxcast_grid::component::ComponentCode;
use voxcast_grid::{AxisMap, ChunkOrder};

use crate::array_spec::ArraySpec;
use crate::dtype::DataType;
use crate::error::{Result, StoreError};

pub const FORMAT_VERSION: u32 = 1;

/// voxcast's group attributes (`attributes.voxcast` of the root `zarr.json`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StoreMeta {
    pub format_version: u32,
    /// Axis names in numpy order.
    pub dims: Vec<String>,
    /// Field shape in numpy order.
    pub shape: Vec<u64>,
    pub dtype: String,
    /// World units per voxel along each axis.
    pub spacing: Vec<f64>,
    /// World position of voxel 0.
    pub origin: Vec<f64>,
    /// `[min, max]` of the stored values (NaN ignored), `None` for an all-NaN field.
    pub value_range: Option<[f64; 2]>,
    /// The layout and its parameters, `{"name": ..., ...}`.
    pub layout: Value,
    /// Array paths inside the group; together they hold every voxel exactly once.
    pub arrays: Vec<String>,
    /// How the arrays interleave back into the field, in words (the exact rule is each array's
    /// `axis_maps` attribute).
    pub interleave: String,
    /// Where the data came from.
    #[serde(default)]
    pub source: Option<String>,
    /// Unique per conversion, so an index built for an earlier store at the same path is
    /// recognised as stale.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub store_id: Option<String>,
}

fn order_json(order: &ChunkOrder) -> Value {
    match order {
        ChunkOrder::Morton => json!({"name": "morton"}),
        ChunkOrder::Lexicographic { priority } => {
            json!({"name": "lexicographic", "priority": priority})
        }
    }
}

fn map_json(map: &AxisMap) -> Value {
    match *map {
        AxisMap::Identity => json!({"map": "identity"}),
        AxisMap::Residue { k, nonzero } => json!({"map": "residue", "k": k, "nonzero": nonzero}),
        AxisMap::Offset { start, len } => json!({"map": "offset", "start": start, "len": len}),
    }
}

fn fill_json(dtype: DataType) -> Value {
    if dtype.is_float() {
        json!(0.0)
    } else {
        json!(0)
    }
}

/// The array's `zarr.json`.
pub fn array_json(spec: &ArraySpec, dims: &[String]) -> Value {
    let mut vox = json!({
        "chunk_order": order_json(&spec.order),
        "axis_maps": spec.maps.iter().map(map_json).collect::<Vec<_>>(),
    });
    if let Some(code) = &spec.code {
        vox["code"] = json!(code);
        if let Some(c) = ComponentCode::from_label(code) {
            vox["component_type"] = json!(format!("{:?}", c.kind()));
        }
    }
    json!({
        "zarr_format": 3,
        "node_type": "array",
        "shape": spec.shape,
        "data_type": spec.dtype.zarr_name(),
        "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": spec.shard_shape()}},
        "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
        "fill_value": fill_json(spec.dtype),
        "codecs": [{
            "name": "sharding_indexed",
            "configuration": {
                "chunk_shape": spec.chunk,
                "codecs": [{"name": "bytes", "configuration": {"endian": "little"}}],
                "index_codecs": [
                    {"name": "bytes", "configuration": {"endian": "little"}},
                    {"name": "crc32c"}
                ],
                "index_location": "end"
            }
        }],
        "dimension_names": dims,
        "attributes": {"voxcast": vox},
    })
}

/// The group's `zarr.json`.
pub fn group_json(meta: &StoreMeta) -> Value {
    json!({"zarr_format": 3, "node_type": "group", "attributes": {"voxcast": meta}})
}

/// Parses the group `zarr.json` at `path`.
pub fn parse_group(path: &Path, doc: &Value) -> Result<StoreMeta> {
    let bad = |r: &str| StoreError::metadata(path, r.to_string());
    if doc.get("zarr_format") != Some(&json!(3)) || doc.get("node_type") != Some(&json!("group")) {
        return Err(bad("not a Zarr v3 group (zarr_format 3, node_type group)"));
    }
    let vox = doc
        .get("attributes")
        .and_then(|a| a.get("voxcast"))
        .ok_or_else(|| bad("no attributes.voxcast: this Zarr group is not a voxcast store"))?;
    let meta: StoreMeta = serde_json::from_value(vox.clone()).map_err(|e| {
        bad(&format!(
            "attributes.voxcast is incomplete or malformed: {e}"
        ))
    })?;
    if meta.format_version != FORMAT_VERSION {
        return Err(bad(&format!(
            "format_version {} is not supported (this voxcast reads {FORMAT_VERSION})",
            meta.format_version
        )));
    }
    let n = meta.shape.len();
    if meta.dims.len() != n || meta.spacing.len() != n || meta.origin.len() != n {
        return Err(bad(&format!(
            "dims, spacing and origin must each have {n} entries like shape {:?}",
            meta.shape
        )));
    }
    if meta.arrays.is_empty() {
        return Err(bad("the store lists no arrays"));
    }
    DataType::parse(&meta.dtype).map_err(|e| bad(&e.to_string()))?;
    Ok(meta)
}

fn as_u64_vec(v: Option<&Value>) -> Option<Vec<u64>> {
    v?.as_array()?.iter().map(Value::as_u64).collect()
}

fn is_bytes_le(codec: &Value) -> bool {
    codec.get("name") == Some(&json!("bytes"))
        && codec
            .get("configuration")
            .and_then(|c| c.get("endian"))
            .is_none_or(|e| e == "little")
}

/// Parses an array `zarr.json` that voxcast wrote (or one rewritten compatibly).
pub fn parse_array(path: &Path, name: &str, doc: &Value) -> Result<ArraySpec> {
    let bad = |r: String| StoreError::metadata(path, r);
    if doc.get("zarr_format") != Some(&json!(3)) || doc.get("node_type") != Some(&json!("array")) {
        return Err(bad("not a Zarr v3 array".into()));
    }
    let shape = as_u64_vec(doc.get("shape"))
        .ok_or_else(|| bad("shape missing or not a list of integers".into()))?;
    let dtype = DataType::parse(doc.get("data_type").and_then(Value::as_str).unwrap_or("?"))
        .map_err(|e| bad(e.to_string()))?;
    let grid = doc
        .get("chunk_grid")
        .ok_or_else(|| bad("chunk_grid missing".into()))?;
    if grid.get("name") != Some(&json!("regular")) {
        return Err(bad("only the regular chunk grid is supported".into()));
    }
    let shard_shape = as_u64_vec(grid.get("configuration").and_then(|c| c.get("chunk_shape")))
        .ok_or_else(|| bad("chunk_grid.configuration.chunk_shape missing".into()))?;
    let key = doc.get("chunk_key_encoding");
    let sep = key
        .and_then(|k| k.get("configuration"))
        .and_then(|c| c.get("separator"))
        .and_then(Value::as_str);
    if key.and_then(|k| k.get("name")) != Some(&json!("default")) || sep.unwrap_or("/") != "/" {
        return Err(bad(
            "only the default chunk key encoding with '/' is supported".into(),
        ));
    }
    let fill = doc.get("fill_value").and_then(Value::as_f64);
    if fill != Some(0.0) {
        return Err(bad(format!(
            "fill_value must be 0, found {:?}",
            doc.get("fill_value")
        )));
    }
    let codecs = doc
        .get("codecs")
        .and_then(Value::as_array)
        .ok_or_else(|| bad("codecs missing".into()))?;
    let [shard] = codecs.as_slice() else {
        return Err(bad("expected exactly one codec, sharding_indexed".into()));
    };
    if shard.get("name") != Some(&json!("sharding_indexed")) {
        return Err(bad("the codec must be sharding_indexed".into()));
    }
    let cfg = shard
        .get("configuration")
        .ok_or_else(|| bad("sharding_indexed.configuration missing".into()))?;
    let chunk = as_u64_vec(cfg.get("chunk_shape"))
        .ok_or_else(|| bad("sharding chunk_shape missing".into()))?;
    let inner = cfg
        .get("codecs")
        .and_then(Value::as_array)
        .cloned()
        .unwrap_or_default();
    if inner.len() != 1 || !is_bytes_le(&inner[0]) {
        return Err(bad(
            "inner codecs must be [bytes little-endian] (uncompressed chunks)".into(),
        ));
    }
    let index = cfg
        .get("index_codecs")
        .and_then(Value::as_array)
        .cloned()
        .unwrap_or_default();
    if index.len() != 2 || !is_bytes_le(&index[0]) || index[1].get("name") != Some(&json!("crc32c"))
    {
        return Err(bad(
            "index_codecs must be [bytes little-endian, crc32c]".into()
        ));
    }
    if cfg
        .get("index_location")
        .and_then(Value::as_str)
        .unwrap_or("end")
        != "end"
    {
        return Err(bad("index_location must be end".into()));
    }
    if chunk.len() != shape.len() || shard_shape.len() != shape.len() {
        return Err(bad(
            "shape, shard shape and chunk shape differ in rank".into()
        ));
    }
    let mut shard_chunks = Vec::with_capacity(shape.len());
    for (&s, &c) in shard_shape.iter().zip(&chunk) {
        if c == 0 || s % c != 0 {
            return Err(bad(format!(
                "shard shape {shard_shape:?} is not a multiple of chunk shape {chunk:?}"
            )));
        }
        shard_chunks.push(s / c);
    }
    let vox = doc
        .get("attributes")
        .and_then(|a| a.get("voxcast"))
        .ok_or_else(|| bad("attributes.voxcast missing".into()))?;
    let order = match vox
        .get("chunk_order")
        .and_then(|o| o.get("name"))
        .and_then(Value::as_str)
    {
        Some("morton") => ChunkOrder::Morton,
        Some("lexicographic") => {
            let p = as_u64_vec(vox["chunk_order"].get("priority"))
                .ok_or_else(|| bad("chunk_order.priority missing".into()))?;
            ChunkOrder::Lexicographic {
                priority: p.into_iter().map(|x| x as usize).collect(),
            }
        }
        other => return Err(bad(format!("unknown chunk_order {other:?}"))),
    };
    let maps_v = vox
        .get("axis_maps")
        .and_then(Value::as_array)
        .ok_or_else(|| bad("axis_maps missing".into()))?;
    let mut maps = Vec::with_capacity(maps_v.len());
    for m in maps_v {
        maps.push(match m.get("map").and_then(Value::as_str) {
            Some("identity") => AxisMap::Identity,
            Some("residue") => {
                let k = m
                    .get("k")
                    .and_then(Value::as_u64)
                    .filter(|&k| k >= 2)
                    .ok_or_else(|| bad("residue map needs k >= 2".into()))?;
                let nonzero = m
                    .get("nonzero")
                    .and_then(Value::as_bool)
                    .ok_or_else(|| bad("residue map needs nonzero".into()))?;
                AxisMap::Residue { k, nonzero }
            }
            Some("offset") => {
                let field = |f: &str| {
                    m.get(f)
                        .and_then(Value::as_u64)
                        .ok_or_else(|| bad(format!("offset map needs {f}")))
                };
                let (start, len) = (field("start")?, field("len")?);
                if len == 0 {
                    return Err(bad("offset map needs len >= 1".into()));
                }
                AxisMap::Offset { start, len }
            }
            other => return Err(bad(format!("unknown axis map {other:?}"))),
        });
    }
    let code = vox.get("code").and_then(Value::as_str).map(str::to_string);
    let spec = ArraySpec {
        name: name.to_string(),
        dtype,
        shape,
        chunk,
        shard_chunks,
        order,
        maps,
        code,
    };
    spec.validate().map_err(bad)?;
    Ok(spec)
}
