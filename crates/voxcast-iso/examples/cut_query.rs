//! One cut query through a built index, repeated (warm page cache unless the store's files are
//! dropped between runs), with the query's own statistics: the CPU side of
//! `voxcast bench index` without Python.
//!
//! ```text
//! cargo run --release -p voxcast-iso --example cut_query -- STORE KIND LEVEL AXIS AT [REPS]
//! ```
//! `KIND` is `ia`, `2n` or `tbon`; `AXIS` 0..3 of (t, z, y, x); `READ_ONLY=1` skips the
//! triangulation (the query's I/O reference); `BUFFERED=1` reads through the page cache.

use std::path::Path;
use std::time::Instant;

use voxcast_index::store_index::{IndexKind, StoreIndex};
use voxcast_iso::cut_to_mesh::{cut_to_whole_mesh, CutOptions};
use voxcast_store::store::{ReadOptions, Store};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    if a.len() < 5 {
        return Err("usage: cut_query STORE KIND LEVEL AXIS AT [REPS]".into());
    }
    let mut ro = ReadOptions::default();
    ro.policy.max_gap = 0;
    // `BUFFERED=1`: through the page cache (warm after the first run), so that the CPU side
    // shows; the default reads with O_DIRECT like the benchmark's cold queries.
    if std::env::var_os("BUFFERED").is_some() {
        ro.direct = false;
        ro.policy.align = 1;
    }
    let store = Store::open(Path::new(&a[0]), ro)?;
    let kind = match a[1].as_str() {
        "ia" => IndexKind::Ia,
        "2n" => IndexKind::TwoN,
        "tbon" => IndexKind::Tbon,
        k => return Err(format!("unknown kind {k}").into()),
    };
    let index = StoreIndex::load(&store, kind)?;
    let level: f32 = a[2].parse()?;
    let cut = Some((a[3].parse::<usize>()?, a[4].parse::<f64>()?));
    let reps: usize = a.get(5).map_or(Ok(5), |s| s.parse())?;
    let options = CutOptions {
        read_only: std::env::var_os("READ_ONLY").is_some(),
        ..CutOptions::default()
    };
    for _ in 0..reps {
        let t = Instant::now();
        let (mesh, st) = cut_to_whole_mesh(&store, &index, level, cut, &options, &mut |_| Ok(()))?;
        println!(
            "{:.1} ms: {} faces, {} vertices, {} leaves, {} batches, io {:.1} ms, mesh {:.1} ms busy",
            t.elapsed().as_secs_f64() * 1e3,
            mesh.faces.len(),
            mesh.vertices.len(),
            st.active_leaves,
            st.batches,
            st.io_secs * 1e3,
            st.mesh_secs * 1e3
        );
    }
    Ok(())
}
