"""Tests for voxcast.bench.common: statistics, timer, atomic JSON, cold cache, analytic tables.

``voxcast.bench.common`` imports nothing from the rest of voxcast; if the package itself cannot be
imported (e.g. the native extension is not built yet) the module is loaded from its file.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

COMMON_PATH = Path(__file__).resolve().parents[2] / "python" / "voxcast" / "bench" / "common.py"


def _load_common() -> ModuleType:
    try:
        from voxcast.bench import common as mod

        return mod
    except Exception:
        spec = importlib.util.spec_from_file_location("_voxcast_bench_common", COMMON_PATH)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
        return mod


common = _load_common()


# ---------------------------------------------------------------------------------------------
# statistics
# ---------------------------------------------------------------------------------------------


def test_median_odd_even_and_ignored_values() -> None:
    assert common.median([3, 1, 2]) == 2
    assert common.median([4, 1, 3, 2]) == 2.5
    assert common.median([5.0, None, float("nan"), 1.0, float("inf")]) == 3.0
    assert common.median([]) is None
    assert common.median([None, float("nan")]) is None
    assert common.median(np.array([0.25, 0.5, 0.75], dtype=np.float32)) == 0.5
    assert isinstance(common.median([1, 2]), float)


def test_ratio_and_speedup() -> None:
    assert common.ratio(6, 3) == 2.0
    assert common.ratio(1, 0) is None
    assert common.ratio(1, -2) is None
    assert common.ratio(None, 2) is None
    assert common.ratio(2, None) is None
    assert common.ratio(float("nan"), 2) is None
    assert common.speedup(0.8, 0.2) == pytest.approx(4.0)
    assert common.speedup(0.2, 0.8) == pytest.approx(0.25)


def test_geomean() -> None:
    assert common.geomean([1, 4, 16]) == pytest.approx(4.0)
    assert common.geomean([2, None, 8]) == pytest.approx(4.0)
    assert common.geomean([0, -1]) is None
    assert common.geomean([]) is None


def test_timer_context_and_explicit() -> None:
    with common.Timer() as t:
        time.sleep(0.01)
    assert 0.009 <= t.secs < 1.0
    frozen = t.secs
    time.sleep(0.002)
    assert t.secs == frozen  # stopped timers do not move
    t2 = common.Timer().start()
    assert t2.secs >= 0.0  # readable while running
    assert t2.stop() >= 0.0
    with pytest.raises(RuntimeError):
        common.Timer().stop()
    with pytest.raises(RuntimeError):
        _ = common.Timer().secs


# ---------------------------------------------------------------------------------------------
# JSON
# ---------------------------------------------------------------------------------------------


class _HasToDict:
    def to_dict(self) -> dict[str, object]:
        return {"a": np.int64(3)}


def test_to_jsonable() -> None:
    obj = {
        "i": np.int32(7),
        "f": np.float32(0.5),
        "nan": float("nan"),
        "inf": np.float64("inf"),
        "b": np.bool_(True),
        "arr": np.arange(3),
        "path": Path("/x/y"),
        "tuple": (1, 2),
        "set": {"b", "a"},
        "obj": _HasToDict(),
        3: "int key",
    }
    out = common.to_jsonable(obj)
    assert out == {
        "i": 7,
        "f": 0.5,
        "nan": None,
        "inf": None,
        "b": True,
        "arr": [0, 1, 2],
        "path": "/x/y",
        "tuple": [1, 2],
        "set": ["a", "b"],
        "obj": {"a": 3},
        "3": "int key",
    }
    json.dumps(out, allow_nan=False)  # strict JSON


def test_write_json_atomic_roundtrip_and_replace(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "report.json"
    common.write_json_atomic(target, {"x": np.float64(1.5), "bad": float("nan")})
    assert json.loads(target.read_text()) == {"x": 1.5, "bad": None}
    common.write_json_atomic(target, {"x": 2})
    assert json.loads(target.read_text()) == {"x": 2}
    assert sorted(p.name for p in target.parent.iterdir()) == ["report.json"]  # no temp left


def test_write_json_atomic_failure_keeps_old_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "report.json"
    common.write_json_atomic(target, {"old": True})

    def boom(src: str, dst: str) -> None:
        raise OSError("simulated rename failure")

    monkeypatch.setattr(common.os, "replace", boom)
    with pytest.raises(OSError, match="simulated"):
        common.write_json_atomic(target, {"new": True})
    monkeypatch.undo()
    assert json.loads(target.read_text()) == {"old": True}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]  # temp file cleaned up

    circular: list[object] = []
    circular.append(circular)
    with pytest.raises((ValueError, RecursionError)):
        common.write_json_atomic(target, circular)
    assert json.loads(target.read_text()) == {"old": True}


# ---------------------------------------------------------------------------------------------
# cold cache, files, device counters, machine facts
# ---------------------------------------------------------------------------------------------


def test_files_under(tmp_path: Path) -> None:
    (tmp_path / "d" / "e").mkdir(parents=True)
    for name in ("a.bin", "d/b.bin", "d/e/c.bin"):
        (tmp_path / name).write_bytes(b"x")
    files = common.files_under(tmp_path)
    assert [p.relative_to(tmp_path).as_posix() for p in files] == ["a.bin", "d/b.bin", "d/e/c.bin"]
    assert common.files_under([tmp_path / "a.bin", tmp_path / "a.bin"]) == [tmp_path / "a.bin"]
    assert common.files_under(tmp_path / "missing") == []


def test_cold_cache_fadvise(tmp_path: Path) -> None:
    f = tmp_path / "data.bin"
    f.write_bytes(os.urandom(1 << 16))
    cc = common.ColdCache("fadvise")
    cc.drop([f, tmp_path / "missing.bin"])
    d = cc.describe()
    assert d["method"] == "fadvise"
    assert d["drops"] == 1
    assert d["files_advised"] == 1
    assert len(d["errors"]) == 1  # the missing file is reported, not fatal
    assert f.read_bytes()  # file untouched


def test_cold_cache_method_validation() -> None:
    with pytest.raises(ValueError):
        common.ColdCache("bogus")
    auto = common.ColdCache()
    assert auto.method in ("drop_caches", "fadvise")
    if auto.method == "fadvise":
        assert auto.fallback_reason


def test_block_device_delta() -> None:
    d = common.BlockDeviceStats.delta((10, 2, 100, 5), (15, 3, 108, 9))
    assert d == {"dev_reads": 5, "dev_reads_merged": 1, "dev_read_bytes": 8 * 512, "dev_read_ms": 4}


def test_block_device_for_path(tmp_path: Path) -> None:
    dev = common.BlockDeviceStats.for_path(tmp_path)
    if dev is None:
        pytest.skip("no block device behind tmp_path")
    snap = dev.snapshot()
    assert len(snap) == 4 and all(v >= 0 for v in snap)
    assert dev.queue_facts()["device"] == dev.device


def test_machine_facts(tmp_path: Path) -> None:
    facts = common.machine_facts(tmp_path, packages=("numpy", "surely-not-installed-pkg"))
    for key in ("date_utc", "cpu_model", "nproc", "kernel", "disk", "python", "packages"):
        assert key in facts
    assert facts["disk"]["free_bytes"] > 0
    assert facts["packages"]["numpy"] == np.__version__
    assert facts["packages"]["surely-not-installed-pkg"] is None
    json.dumps(common.to_jsonable(facts), allow_nan=False)


# ---------------------------------------------------------------------------------------------
# analytical model (Kim 2008, §3.2), hand-computed small case: n = 3, M = 4, L = 8
# ---------------------------------------------------------------------------------------------


def test_table_3_1_small_case() -> None:
    # CO_z = 2^(n-1) / M^(n-1) = 4 / 16; EF_z = 1/L
    t = common.table_3_1(3, 4, 8)
    assert t["CO_z"] == pytest.approx(0.25)
    assert t["EF_z"] == pytest.approx(0.125)
    assert common.zorder_contiguity(3, 4, run_blocks=1) == pytest.approx(1 / 16)
    assert common.zorder_contiguity(3, 1) == 1.0  # capped


def test_table_3_2_small_case() -> None:
    t = common.table_3_2(3, 4, 8)
    assert t["type_II"] == {"CO_c": 1.0, "EF_c": 1.0}
    assert t["type_III"]["CO_c"] == pytest.approx(1 / 4)  # 1/M^(n-2)
    assert t["type_III"]["EF_c"] == pytest.approx(1 / 8)
    assert t["type_IV"]["CO_c"] == pytest.approx(0.25)  # = CO_z
    assert t["type_IV"]["EF_c"] == pytest.approx(1 / 8)


def test_lexicographic_contiguity() -> None:
    assert [common.lexicographic_contiguity(4, p) for p in range(3)] == [1.0, 0.25, 0.0625]


def test_component_counts_and_r_n() -> None:
    assert common.component_type_counts(3) == {"type_II": 1, "type_III": 2, "type_IV": 1}
    assert common.component_type_counts(4) == {"type_II": 1, "type_III": 6, "type_IV": 1}
    assert [common.r_n(n, 2) for n in (1, 2, 3, 4)] == [1, 2, 4, 8]  # 2^(n-1)
    # R_3(3) = C(2,0)·2² + C(2,1)·2 + C(2,2)·1 = 4 + 4 + 1
    assert common.r_n(3, 3) == 9


def test_component_k2_small_case() -> None:
    # CObar: harmonic mean of 1 Type II (CO 1) and 2 Type III (CO 1/4): 1/CObar = (1 + 2·4)/3 = 3
    # 1/CO_c = (1/4)·(1/CO_z) + (3/4)·(1/CObar) = (1/4)·4 + (3/4)·3 = 3.25
    assert common.component_contiguity(3, 0.25, m=4) == pytest.approx(1 / 3.25)
    assert common.component_contiguity(3, 0.25, 1 / 3) == pytest.approx(1 / 3.25)
    # 1/EF_c = (3/4)·8 + (1/4)·1 = 6.25
    assert common.component_effectiveness(3, 1 / 8) == pytest.approx(0.16)
    with pytest.raises(ValueError):
        common.component_contiguity(3, 0.25)


def test_component_k3_small_case() -> None:
    # w = (k-1)^(n-1) / R_n(k) = 4/9; 1/EF_c = (5/9)·8 + 4/9 = 44/9
    assert common.component_effectiveness(3, 1 / 8, k=3) == pytest.approx(9 / 44)
    # 1/CO_c = (1/9)·4 + (8/9)·3 = 28/9
    assert common.component_contiguity(3, 0.25, 1 / 3, k=3) == pytest.approx(9 / 28)


def test_paper_bounds() -> None:
    # paper geometry: 2048×1216×800, 8³ blocks: cache 22% smaller (paper §3.3), gain ≤ 4
    g = common.analytic_geometry((800, 1216, 2048), 8, axis_names=("z", "y", "x"))
    s = g["section_3_2_1"]
    assert s["cache_reduction"] == pytest.approx(0.21875)
    assert s["effectiveness_gain_vs_zorder"] == pytest.approx(1.28)
    assert s["effectiveness_gain_upper_bound"] == pytest.approx(4 / 3)
    assert 3.5 < s["contiguity_gain_vs_zorder"] < s["contiguity_gain_upper_bound"] == 4.0
    assert g["supercells_per_axis"] == [100, 152, 256]


def test_analytic_geometry_small_case() -> None:
    # shape (z, y, x) = (16, 32, 64), L = 8 -> supercells (2, 4, 8)
    g = common.analytic_geometry((16, 32, 64), 8, axis_names=("z", "y", "x"))
    assert g["supercells_per_axis"] == [2, 4, 8]
    assert g["M_cube_equivalent"] == pytest.approx(4.0)
    pa = g["per_axis"]
    # blocks a slice needs: z -> 4·8, y -> 2·8, x -> 2·4
    assert [pa[a]["blocks_needed"] for a in "zyx"] == [32, 16, 8]
    # Z-order run length 2^bit, z highest bit (2), x lowest (0)
    assert pa["z"]["zorder"]["full"]["contiguity"] == pytest.approx(4 / 32)
    assert pa["y"]["zorder"]["full"]["contiguity"] == pytest.approx(2 / 16)
    assert pa["x"]["zorder"]["full"]["contiguity"] == pytest.approx(1 / 8)
    assert pa["x"]["zorder"]["full"]["effectiveness"] == pytest.approx(1 / 8)
    assert pa["x"]["zorder"]["half"]["effectiveness"] == pytest.approx(1 / 32)
    # lexicographic block order (z slowest): runs 1, M_z, M_z·M_y
    assert [pa[a]["lexicographic"]["full"]["runs"] for a in "zyx"] == [1, 2, 8]
    # component, z axis: M_eff = sqrt(32); 1/CObar = (1 + 2·sqrt(32))/3
    inv = 0.25 * 8 + 0.75 * (1 + 2 * math.sqrt(32)) / 3
    assert pa["z"]["component"]["full"]["contiguity"] == pytest.approx(1 / inv)
    assert pa["z"]["component"]["full"]["effectiveness"] == pytest.approx(1 / (0.75 * 8 + 0.25))
    assert pa["z"]["component"]["half"] == {"contiguity": 1.0, "effectiveness": 1.0, "runs": 1.0}
    # cube-equivalent tables use M = 4
    assert g["table_3_1"]["CO_z"] == pytest.approx(0.25)
    assert g["section_3_2_1"]["CO_c"] == pytest.approx(1 / 3.25)
    json.dumps(g, allow_nan=False)


def test_analytic_input_validation() -> None:
    with pytest.raises(ValueError):
        common.zorder_contiguity(1, 4)
    with pytest.raises(ValueError):
        common.zorder_effectiveness(0)
    with pytest.raises(ValueError):
        common.lexicographic_contiguity(4, -1)
    with pytest.raises(ValueError):
        common.r_n(3, 1)
    with pytest.raises(ValueError):
        common.analytic_geometry((8,), 2)
