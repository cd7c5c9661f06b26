"""Device profiles: calibration measures something plausible; tuned layouts follow the profile."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import voxcast
from voxcast import device


def test_calibrate_small_and_save(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "conf" / "device.json"
    monkeypatch.setenv("VOXCAST_DEVICE_PROFILE", str(target))
    prof = device.calibrate(tmp_path, file_bytes="16M", secs_per_depth=0.05)
    assert prof["bandwidth_bytes_per_sec"] > 1e6
    depths = [d for d, _ in prof["reads_per_sec"]]
    assert depths == sorted(depths) and depths[0] == 1
    assert all(r > 0 for _, r in prof["reads_per_sec"])
    assert json.loads(target.read_text()) == prof
    assert device.load_profile() == prof
    assert not list(tmp_path.glob(".voxcast-calibrate-*"))


def test_default_profile_when_uncalibrated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VOXCAST_DEVICE_PROFILE", str(tmp_path / "none.json"))
    assert device.load_profile()["source"] == "default"
    (tmp_path / "none.json").write_text("{}")
    with pytest.raises(ValueError, match="lacks"):
        device.load_profile()


def test_tuned_layout_depends_on_the_device() -> None:
    base = device.default_profile()
    slow_seeks = dict(base, reads_per_sec=[[1, 100.0], [8, 200.0]])
    fast_seeks = dict(base, reads_per_sec=[[1, 1e7], [8, 1e8]], bandwidth_bytes_per_sec=1e8)
    shape = (200, 304, 512)

    def cells(profile: dict) -> dict[str, list[int]]:
        plan = voxcast.plan(shape, "uint8", layout="tuned", profile=profile)
        return {a["name"]: a["chunk"] for a in plan["description"]["arrays"]}

    a, b = cells(slow_seeks), cells(fast_seeks)
    assert a != b
    # Expensive seeks favour bigger supercells in the all-axes component.
    assert np.prod(a["c000"]) > np.prod(b["c000"])


def test_store_reports_modelled_time(tmp_path: Path) -> None:
    prof = dict(
        device.default_profile(),
        bandwidth_bytes_per_sec=1e9,
        reads_per_sec=[[8, 1e4]],
        queue_depth=8,
    )
    store = voxcast.convert(np.zeros((32, 32, 32), np.uint8), tmp_path / "s.zarr", progress=False)
    store = voxcast.open(store.path, profile=prof, cache_bytes=0)
    store.slice("x", 4)
    io = store.last_io
    assert io is not None and io.modelled_secs is not None
    assert io.modelled_secs == pytest.approx(io.bytes_read / 1e9 + io.requests / 1e4)


def test_tuned_auto_k(tmp_path: Path) -> None:
    arr = np.random.default_rng(3).integers(0, 255, (24, 40, 56), dtype=np.uint8)
    store = voxcast.convert(arr, tmp_path / "a.zarr", layout="tuned", k="auto", progress=False)
    params = store.layout_params
    assert params["k_choices"] == [2, 3, 4]
    assert store.k in (2, 3, 4)
    expected = params["expected_slice_secs_per_k"]
    best = min(expected, key=lambda k: sum(t * t for t in expected[k]))
    assert str(store.k) == best
    np.testing.assert_array_equal(store[...], arr)
    with pytest.raises(ValueError, match="needs layout='tuned'"):
        voxcast.convert(arr, tmp_path / "b.zarr", layout="component", k="auto", progress=False)
    with pytest.raises(ValueError, match="k must be"):
        voxcast.convert(arr, tmp_path / "c.zarr", layout="tuned", k=[2, 1], progress=False)
