//! End-to-end tests: write a field through every layout tile by tile, read it back by hyperslabs,
//! compare with the field indexed directly; damage files and check the errors.

use std::path::Path;

use proptest::prelude::*;
use voxcast_grid::shape::{c_linear, for_each_coord, num_elements};
use voxcast_grid::AxisSelection;

use crate::device_model::DeviceProfile;
use crate::dtype::DataType;
use crate::error::StoreError;
use crate::io::IoBackend;
use crate::layout::{self, LayoutParams};
use crate::plan::ReadPolicy;
use crate::store::{ReadOptions, Store};
use crate::writer::{FieldInfo, StoreWriter};

fn params(name: &str, n: usize, k: u64) -> LayoutParams {
    match name {
        "lexicographic" => LayoutParams::Lexicographic {
            priority: (0..n).rev().collect(),
        },
        "zorder" => LayoutParams::Zorder { cell_bytes: 64 },
        "component" => LayoutParams::Component { k, cell_bytes: 64 },
        _ => LayoutParams::Tuned {
            k_choices: vec![k],
            options: crate::layout::tuned::TunedOptions {
                profile: DeviceProfile::default(),
                policy: ReadPolicy::default(),
                max_cell_bytes: 4096,
                other_alpha_weight: crate::layout::tuned::DEFAULT_OTHER_ALPHA_WEIGHT,
            },
        },
    }
}

/// Field values: the C-order linear index, as u16 (wrapping).
fn field(shape: &[u64]) -> Vec<u16> {
    (0..num_elements(shape))
        .map(|i| (i % 65_521) as u16)
        .collect()
}

fn convert(dir: &Path, shape: &[u64], p: &LayoutParams, memory: u64) -> std::path::PathBuf {
    let data = field(shape);
    let n = shape.len();
    let plan = layout::plan(shape, DataType::U16, p, memory).expect("plan");
    let info = FieldInfo {
        shape: shape.to_vec(),
        dtype: DataType::U16,
        dims: (0..n).map(|a| format!("d{a}")).collect(),
        spacing: vec![1.0; n],
        origin: vec![0.0; n],
        source: None,
    };
    let path = dir.join("s.zarr");
    let w = StoreWriter::create(&path, info, plan, memory, true).expect("create");
    let tile = w.tile_shape().to_vec();
    let tgrid: Vec<u64> = shape
        .iter()
        .zip(&tile)
        .map(|(&s, &t)| s.div_ceil(t))
        .collect();
    for_each_coord(&tgrid, |t| {
        let origin: Vec<u64> = t.iter().zip(&tile).map(|(&i, &s)| i * s).collect();
        let tshape: Vec<u64> = (0..n).map(|a| tile[a].min(shape[a] - origin[a])).collect();
        let mut bytes = Vec::new();
        for_each_coord(&tshape, |c| {
            let g: Vec<u64> = (0..n).map(|a| c[a] + origin[a]).collect();
            bytes.extend_from_slice(&data[c_linear(&g, shape) as usize].to_ne_bytes());
        });
        w.write_tile(&origin, &bytes).expect("tile");
    });
    w.finish().expect("finish")
}

/// [`convert`] with the smallest memory budget the layout allows (several tiles).
fn convert_in_small_tiles(dir: &Path, shape: &[u64], p: &LayoutParams) -> std::path::PathBuf {
    let arrays = layout::plan(shape, DataType::U16, p, u64::MAX)
        .expect("plan")
        .arrays;
    let min = layout::min_tile_bytes(shape, DataType::U16, &arrays);
    convert(dir, shape, p, (2 * min).max(64))
}

fn expected(shape: &[u64], sel: &[AxisSelection]) -> Vec<u16> {
    let data = field(shape);
    let oshape: Vec<u64> = sel.iter().map(|s| s.len()).collect();
    let mut out = Vec::new();
    for_each_coord(&oshape, |c| {
        let g: Vec<u64> = c
            .iter()
            .zip(sel)
            .map(|(&o, s)| s.start + o * s.step)
            .collect();
        out.push(data[c_linear(&g, shape) as usize]);
    });
    out
}

fn as_u16(bytes: &[u8]) -> Vec<u16> {
    bytes
        .chunks_exact(2)
        .map(|c| u16::from_ne_bytes([c[0], c[1]]))
        .collect()
}

fn check_store(path: &Path, shape: &[u64], sels: &[Vec<AxisSelection>]) {
    // Buffered and O_DIRECT files, with and without a tiny cache (the second pass then mixes
    // cached chunks with reads), through both read backends (io_uring where the kernel allows).
    for (direct, cache_bytes, io) in [
        (false, 1 << 16, IoBackend::Auto),
        (true, 0, IoBackend::Auto),
        (true, 1 << 16, IoBackend::Auto),
        (false, 1 << 16, IoBackend::Threads),
        (true, 1 << 16, IoBackend::Threads),
    ] {
        let store = Store::open(
            path,
            ReadOptions {
                direct,
                cache_bytes,
                io,
                ..Default::default()
            },
        )
        .expect("open");
        for sel in sels {
            for _pass in 0..2 {
                let (bytes, oshape) = store.read(sel).expect("read");
                assert_eq!(oshape, sel.iter().map(|s| s.len()).collect::<Vec<_>>());
                assert_eq!(as_u16(&bytes), expected(shape, sel), "selection {sel:?}");
            }
        }
    }
}

fn sel_strategy(shape: Vec<u64>) -> impl Strategy<Value = Vec<AxisSelection>> {
    shape
        .into_iter()
        .map(|n| {
            (0..n, 1..=n, 1u64..4).prop_map(move |(a, len, step)| {
                let stop = (a + len).min(n);
                AxisSelection {
                    start: a,
                    stop,
                    step,
                }
            })
        })
        .collect::<Vec<_>>()
}

/// A field shape, a layout, k, and six random hyperslabs of that shape.
fn case() -> impl Strategy<Value = (Vec<u64>, usize, u64, Vec<Vec<AxisSelection>>)> {
    (
        proptest::collection::vec(1u64..13, 2..5),
        0usize..4,
        2u64..5,
    )
        .prop_flat_map(|(shape, layout_i, k)| {
            let sels = proptest::collection::vec(sel_strategy(shape.clone()), 6);
            (Just(shape), Just(layout_i), Just(k), sels)
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, .. ProptestConfig::default() })]

    #[test]
    fn every_layout_roundtrips((shape, layout_i, k, random_sels) in case()) {
        let name = layout::LAYOUTS[layout_i];
        let dir = tempfile::tempdir().expect("tmp");
        let n = shape.len();
        // Small memory budgets force several tiles.
        let p = params(name, n, k);
        let path = convert_in_small_tiles(dir.path(), &shape, &p);
        // The whole field and random hyperslabs.
        let mut sels = vec![shape.iter().map(|&s| AxisSelection::full(s)).collect::<Vec<_>>()];
        sels.extend(random_sels);
        check_store(&path, &shape, &sels);
    }
}

#[test]
fn every_array_is_listed_and_partitions_the_field() {
    let dir = tempfile::tempdir().expect("tmp");
    let shape = [7u64, 9, 10];
    let path = convert(dir.path(), &shape, &params("component", 3, 2), 1 << 20);
    let store = Store::open(&path, ReadOptions::default()).expect("open");
    assert_eq!(store.arrays().len(), 8);
    let c000 = store
        .arrays()
        .iter()
        .find(|a| a.name == "c000")
        .expect("c000");
    assert_eq!(c000.shape, vec![4, 5, 5]);
}

#[test]
fn existing_destination_needs_overwrite() {
    let dir = tempfile::tempdir().expect("tmp");
    let shape = [4u64, 4];
    let p = params("zorder", 2, 2);
    let path = convert(dir.path(), &shape, &p, 1 << 20);
    let plan = layout::plan(&shape, DataType::U16, &p, 1 << 20).expect("plan");
    let info = FieldInfo {
        shape: shape.to_vec(),
        dtype: DataType::U16,
        dims: vec!["y".into(), "x".into()],
        spacing: vec![1.0; 2],
        origin: vec![0.0; 2],
        source: None,
    };
    let e = StoreWriter::create(&path, info, plan, 1 << 20, false).expect_err("exists");
    assert!(matches!(e, StoreError::Exists { .. }), "{e}");
}

#[test]
fn geometry_that_json_cannot_hold_is_refused_before_an_existing_store_is_touched() {
    let dir = tempfile::tempdir().expect("tmp");
    let shape = [4u64, 4];
    let p = params("zorder", 2, 2);
    let path = convert(dir.path(), &shape, &p, 1 << 20);
    let before = std::fs::read(path.join("zarr.json")).expect("metadata");
    let bad: [(Vec<f64>, Vec<f64>, &str); 4] = [
        (vec![f64::NAN, 1.0], vec![0.0; 2], "spacing[0]"),
        (vec![1.0, 0.0], vec![0.0; 2], "spacing[1]"),
        (vec![1.0, -2.0], vec![0.0; 2], "spacing[1]"),
        (vec![1.0; 2], vec![0.0, f64::INFINITY], "origin[1]"),
    ];
    for (spacing, origin, what) in bad {
        let plan = layout::plan(&shape, DataType::U16, &p, 1 << 20).expect("plan");
        let info = FieldInfo {
            shape: shape.to_vec(),
            dtype: DataType::U16,
            dims: vec!["y".into(), "x".into()],
            spacing,
            origin,
            source: None,
        };
        let e = StoreWriter::create(&path, info, plan, 1 << 20, true).expect_err(what);
        assert!(e.to_string().contains(what), "{e}");
        assert_eq!(std::fs::read(path.join("zarr.json")).expect("kept"), before);
    }
}

#[test]
fn unfinished_conversion_leaves_no_store() {
    let dir = tempfile::tempdir().expect("tmp");
    let shape = [8u64, 8];
    let p = params("component", 2, 2);
    let plan = layout::plan(&shape, DataType::U16, &p, 1 << 20).expect("plan");
    let info = FieldInfo {
        shape: shape.to_vec(),
        dtype: DataType::U16,
        dims: vec!["y".into(), "x".into()],
        spacing: vec![1.0; 2],
        origin: vec![0.0; 2],
        source: None,
    };
    let path = dir.path().join("s.zarr");
    let w = StoreWriter::create(&path, info, plan, 1 << 20, false).expect("create");
    // finish without tiles fails and removes the temporary directory
    assert!(w.finish().is_err());
    assert!(!path.exists());
    assert_eq!(std::fs::read_dir(dir.path()).expect("ls").count(), 0);
}

#[test]
fn corrupted_index_and_truncated_shard_are_reported() {
    let dir = tempfile::tempdir().expect("tmp");
    let shape = [6u64, 10, 12];
    let path = convert(dir.path(), &shape, &params("zorder", 3, 2), 1 << 20);
    let shard = path.join("data").join("c").join("0").join("0").join("0");
    let full: Vec<AxisSelection> = shape.iter().map(|&s| AxisSelection::full(s)).collect();
    // Flip one byte of the index.
    let mut bytes = std::fs::read(&shard).expect("read");
    let len = bytes.len();
    bytes[len - 10] ^= 0xff;
    std::fs::write(&shard, &bytes).expect("write");
    let store = Store::open(&path, ReadOptions::default()).expect("open");
    let e = store.read(&full).expect_err("crc");
    assert!(
        matches!(e, StoreError::Corrupt { .. }) && e.to_string().contains("checksum"),
        "{e}"
    );
    // Truncate.
    std::fs::write(&shard, &bytes[..100]).expect("write");
    let store = Store::open(&path, ReadOptions::default()).expect("open");
    let e = store.read(&full).expect_err("truncated");
    assert!(matches!(e, StoreError::Corrupt { .. }), "{e}");
}

#[test]
fn missing_or_inconsistent_metadata_is_reported() {
    let dir = tempfile::tempdir().expect("tmp");
    let shape = [6u64, 10];
    let path = convert(dir.path(), &shape, &params("component", 2, 2), 1 << 20);
    let arr = path.join("c01").join("zarr.json");
    let text = std::fs::read_to_string(&arr).expect("read");
    std::fs::write(&arr, text.replacen("\"uint16\"", "\"int16\"", 1)).expect("write");
    let e = Store::open(&path, ReadOptions::default()).expect_err("dtype");
    assert!(e.to_string().contains("dtype"), "{e}");
    std::fs::remove_file(&arr).expect("rm");
    let e = Store::open(&path, ReadOptions::default()).expect_err("missing");
    assert!(matches!(e, StoreError::NotFound { .. }), "{e}");
    std::fs::remove_file(path.join("zarr.json")).expect("rm");
    let e = Store::open(&path, ReadOptions::default()).expect_err("group");
    assert!(e.to_string().contains("zarr.json"), "{e}");
}

#[test]
fn half_resolution_type_ii_slice_is_one_run() {
    let dir = tempfile::tempdir().expect("tmp");
    let shape = [40u64, 50, 60];
    let path = convert(dir.path(), &shape, &params("tuned", 3, 2), 1 << 24);
    let store = Store::open(
        &path,
        ReadOptions {
            cache_bytes: 0,
            ..Default::default()
        },
    )
    .expect("open");
    for axis in 0..3 {
        let sel: Vec<AxisSelection> = (0..3)
            .map(|a| {
                if a == axis {
                    AxisSelection::single(10)
                } else {
                    AxisSelection {
                        start: 1,
                        stop: shape[a],
                        step: 2,
                    }
                }
            })
            .collect();
        let (bytes, _) = store.read(&sel).expect("read");
        assert_eq!(as_u16(&bytes), expected(&shape, &sel));
        let io = store.last_io();
        assert_eq!(io.runs, 1, "axis {axis}: {io:?}");
        assert_eq!(io.requests, 1, "axis {axis}: {io:?}");
        // Only the Type II component is read; supercells may pad the plane's edges.
        assert_eq!(io.per_array.len(), 1, "axis {axis}: {io:?}");
        assert!(io.block_bytes < 4 * io.payload_bytes, "axis {axis}: {io:?}");
    }
}

/// A 3-D or 4-D shape, random temporal regions with their leaf lengths, a brick, selections.
#[allow(clippy::type_complexity)]
fn bricks_case(
) -> impl Strategy<Value = (Vec<u64>, Vec<(u64, u64)>, Vec<u64>, Vec<Vec<AxisSelection>>)> {
    (
        proptest::collection::vec(1u64..11, 3..5),
        proptest::collection::vec((1u64..5, 1u64..4), 1..4),
        proptest::collection::vec(1u64..6, 3),
    )
        .prop_flat_map(|(shape, cuts, cell)| {
            let sels = proptest::collection::vec(sel_strategy(shape.clone()), 6);
            (Just(shape), Just(cuts), Just(cell), sels)
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, .. ProptestConfig::default() })]

    #[test]
    fn bricks_roundtrip_alone_and_batched((shape, cuts, cell, sels) in bricks_case()) {
        let dir = tempfile::tempdir().expect("tmp");
        // Region lengths from `cuts`, the last one taking what is left of the time axis.
        let mut regions = Vec::new();
        if shape.len() == 4 {
            let mut start = 0;
            for (i, &(len, steps)) in cuts.iter().enumerate() {
                if start >= shape[0] { break; }
                let end = if i + 1 == cuts.len() { shape[0] } else { (start + len).min(shape[0]) };
                regions.push(crate::layout::bricks::Region { start, end, steps });
                start = end;
            }
            if start < shape[0] {
                regions.push(crate::layout::bricks::Region { start, end: shape[0], steps: 2 });
            }
        }
        let p = LayoutParams::Bricks { regions, cell, kind: "ia".into() };
        let path = convert_in_small_tiles(dir.path(), &shape, &p);
        check_store(&path, &shape, &sels);
        // One batched plan gives what separate reads give (chunks shared between queries are
        // read once and scattered to each).
        let store = Store::open(&path, ReadOptions { direct: false, cache_bytes: 0, ..Default::default() }).expect("open");
        let mut outs: Vec<Vec<u8>> = sels
            .iter()
            .map(|s| vec![0u8; s.iter().map(|a| a.len()).product::<u64>() as usize * 2])
            .collect();
        let mut queries: Vec<(&[AxisSelection], &mut [u8])> = sels
            .iter()
            .zip(outs.iter_mut())
            .map(|(s, o)| (s.as_slice(), o.as_mut_slice()))
            .collect();
        store.read_many(&mut queries).expect("read_many");
        for (s, o) in sels.iter().zip(&outs) {
            prop_assert_eq!(as_u16(o), expected(&shape, s));
        }
    }
}
