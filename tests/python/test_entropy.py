"""The spatio-temporal entropy analysis finds the generator's calm and turbulent phases."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import voxcast
from voxcast import datasets
from voxcast.index import entropy_profile


def test_calm_and_turbulent_phases_are_separate_regions(tmp_path: Path) -> None:
    nt = 60
    arr = datasets.time_varying((nt, 24, 24, 24)).read()
    p = entropy_profile(arr, reference_steps=30, window=4)
    assert len(p.times) == len(p.ratios) == len(p.entropies)
    # regions tile the time axis
    assert p.regions[0][0] == 0 and p.regions[-1][1] == nt
    assert all(a[1] == b[0] for a, b in zip(p.regions, p.regions[1:], strict=False))
    assert len(p.regions) >= 3
    # No region is shorter than a leaf edge (16 steps by default): transitions join a neighbour.
    assert min(b - a for a, b in p.regions) >= 16
    short = entropy_profile(arr, reference_steps=30, window=4, min_region_steps=40)
    assert len(short.regions) == 1 or min(b - a for a, b in short.regions) >= 40
    with pytest.raises(ValueError, match="min_region_steps"):
        entropy_profile(arr, reference_steps=30, window=4, min_region_steps=0)

    # the turbulent middle (tau 0.35–0.65) has a far lower spatio-temporal ratio than the ends
    def ratio_at(t: int) -> float:
        return next(r for (a, b), r in zip(p.regions, p.region_ratios, strict=True) if a <= t < b)

    assert ratio_at(nt // 2) * 5 < min(ratio_at(1), ratio_at(nt - 2))
    # the same analysis through a store reads the same boxes and gives the same series
    store = voxcast.convert(arr, tmp_path / "tv.zarr", progress=False)
    q = entropy_profile(store, reference_steps=30, window=4)
    np.testing.assert_allclose(q.ratios, p.ratios)
    assert q.regions == p.regions


def test_entropy_profile_rejects_non_4d() -> None:
    with pytest.raises(ValueError, match="4-D"):
        entropy_profile(np.zeros((4, 4, 4)))
    with pytest.raises(ValueError, match="two time steps"):
        entropy_profile(np.zeros((1, 4, 4, 4)))
