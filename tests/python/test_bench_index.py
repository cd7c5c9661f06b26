"""Smoke test of the isosurface-index benchmark (``--quick``) and of the jets data set it uses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import voxcast
from voxcast import datasets
from voxcast.bench import index as bench_index


def test_quick_index_bench(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    assert bench_index.main(["--quick", "--workdir", str(tmp_path), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["benchmark"] == "isosurface-index"
    assert report["mismatches_total"] == 0
    assert "machine" in report and report["command"].startswith("python -m voxcast.bench.index")
    assert set(report["datasets"]) == {"a", "b", "c"}
    for d in report["datasets"].values():
        assert d["mismatches"] == []
        assert set(d["stores"]) == {"ia", "2n", "tbon"}
        for st in d["stores"].values():
            assert st["index_size_bytes"] > 0 and st["num_leaves"] > 0 and st["regions"]
        e = d["entropy"]
        assert len(e["ratios"]) == len(e["times"]) and e["regions"]
        assert {c["type"] for c in d["cuts"]} == set(bench_index.CUT_TYPES)
        assert len(d["queries"]) == len(d["cuts"]) * len(d["levels"]["levels"])
        for q in d["queries"]:
            assert q["needed_bytes"] >= 0
            for kind in ("ia", "2n", "tbon"):
                k = q["kinds"][kind]
                assert k["faces_match"], (q["cut_type"], q["level"], kind)
                assert k["median"]["faces"] == q["reference_faces"]
                if q["active_cells"]:
                    assert 0 < k["effectiveness"] <= 1.0
                    assert k["median"]["bytes_read"] > 0
        s = d["summary"]
        for pair in ("ia/2n", "ia/tbon"):
            assert set(s["ratios"][pair]) >= {
                "loaded_data",
                "effectiveness",
                "disk_access_time",
                "tree_traversal",
                "total_time",
            }
        tr = s["total_over_ro_io"]
        # CPU accounting: every run measured, the floor is CPU time over the cores.
        for q in d["queries"]:
            for kind in ("ia", "2n", "tbon"):
                k = q["kinds"][kind]
                assert k["median"]["cpu_secs"] >= 0 and k["read_only"]["cpu_secs"] >= 0
        assert tr["cores"] >= 1 and tr["cpu_secs"] > 0
        assert (
            abs(tr["cpu_floor_over_ro_io"] - tr["cpu_secs"] / tr["cores"] / tr["ro_io_secs"]) < 1e-9
        )
        assert len(s["targets"]) == 5
        assert all(t["pass"] in (True, False, None) for t in s["targets"])
    readme = (tmp_path / "README.md").read_text()
    assert readme.startswith("# Isosurface-index benchmark")
    assert "CPU (IA, summed over queries)" in readme


def test_needed_samples_counts_corners() -> None:
    vol = np.zeros((4, 4, 4), dtype=np.float32)
    vol[1, 1, 1] = 1.0  # the 8 cells around (1, 1, 1) are active; corners: 3x3x3
    assert bench_index.needed_samples(vol, 0.5) == (8, 27)
    assert bench_index.needed_samples(vol, 1.0) == (0, 0)  # nothing > level


def test_jets_box_split_is_bit_identical() -> None:
    src = datasets.jets((6, 20, 18, 22), seed=1)
    full = src.read()
    assert full.dtype == np.float32 and full.shape == (6, 20, 18, 22)
    assert 0.0 <= full.min() and full.max() <= 1.0 and full.max() > 0.5
    parts = [
        src.read((slice(0, 6), slice(0, 20), slice(0, 18), slice(0, 9))),
        src.read((slice(0, 6), slice(0, 20), slice(0, 18), slice(9, 22))),
    ]
    np.testing.assert_array_equal(np.concatenate(parts, axis=3), full)
    np.testing.assert_array_equal(
        src.read((slice(2, 4), slice(3, 11), slice(5, 6), slice(0, 22))), full[2:4, 3:11, 5:6]
    )
    np.testing.assert_array_equal(datasets.jets((6, 20, 18, 22), seed=1).read(), full)
    assert not np.array_equal(datasets.jets((6, 20, 18, 22), seed=2).read(), full)


@pytest.mark.parametrize("shape", [(40, 24, 20, 28), (12, 17, 9, 33)])
def test_series_sweep_leaf_counts_match_built_indexes(
    tmp_path: Path, shape: tuple[int, int, int, int]
) -> None:
    # The sweep's leaf counts come from the region planner alone; a built index of the same
    # field must have exactly that many leaves.
    st = voxcast.convert(
        datasets.time_varying(shape, dtype="uint8"),
        tmp_path / "f.zarr",
        layout="component",
        progress=False,
    )
    spec = {"generator": "time_varying", "shape": shape, "kwargs": {"dtype": "uint8"}}
    (row,) = bench_index.series_sweep([spec], leaf=8)
    for kind in ("ia", "2n"):
        ix = st.build_index(kind, leaf=8, progress=False)
        assert row[kind]["leaves"] == ix.num_leaves, kind
        assert [(g["start"], g["end"]) for g in row[kind]["regions"]] == [
            (r["start"], r["end"]) for r in ix.regions
        ]
    assert row["ia_over_2n_leaves"] == row["ia"]["leaves"] / row["2n"]["leaves"]
