"""Shared fixtures: small fields and stores in every layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import voxcast


@pytest.fixture(scope="session")
def field3() -> np.ndarray:
    rng = np.random.default_rng(7)
    return rng.integers(0, 60000, size=(21, 34, 47), dtype=np.uint16)


@pytest.fixture(scope="session")
def stores3(
    tmp_path_factory: pytest.TempPathFactory, field3: np.ndarray
) -> dict[str, voxcast.Store]:
    root: Path = tmp_path_factory.mktemp("stores3")
    return {
        layout: voxcast.convert(field3, root / f"{layout}.zarr", layout=layout, progress=False)
        for layout in voxcast.LAYOUTS
    }
