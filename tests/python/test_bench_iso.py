"""The marching-cubes comparison runs, and voxcast produces VTK Flying Edges' triangle count."""

from __future__ import annotations

import json
from pathlib import Path

from voxcast.bench import iso


def test_quick_iso_bench(tmp_path: Path) -> None:
    report = iso.run(repeats=1, quick=True, json_path=tmp_path / "iso.json", plot_dir=tmp_path)
    case = report["cases"]["marschner_lobb_256_uint8"]
    assert case["voxcast"]["triangles"] > 100_000
    if "vtkFlyingEdges3D" in case:
        # Same case table semantics on this data: identical triangle counts.
        assert case["voxcast"]["triangles"] == case["vtkFlyingEdges3D"]["triangles"]
    if "scikit-image" in case:
        assert (
            abs(case["voxcast"]["triangles"] - case["scikit-image"]["triangles"])
            < 0.005 * case["voxcast"]["triangles"]
        )
    assert json.loads((tmp_path / "iso.json").read_text())["cases"]
    assert (tmp_path / "iso_full_volume.png").stat().st_size > 0
