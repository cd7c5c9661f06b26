"""Full-volume marching cubes: voxcast against VTK's vtkFlyingEdges3D and scikit-image, side by
side in one run (the issue's reference workloads: Marschner–Lobb 256³ uint8 at 127.5 and 512³
float32 at 0.5), with the same thread count for VTK (vtkSMPTools STDThread) as voxcast uses.

    python -m voxcast.bench.iso [--json PATH] [--plots DIR] [--repeats 5] [--quick]

Medians over repeats; triangle counts are reported beside the times so the outputs can be
compared. VTK and scikit-image are optional: missing ones are recorded as skipped.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import common


def _vtk_runner(threads: int) -> Callable[[np.ndarray, float], int] | None:
    try:
        from vtkmodules.util.numpy_support import numpy_to_vtk
        from vtkmodules.vtkCommonCore import vtkSMPTools
        from vtkmodules.vtkCommonDataModel import vtkImageData
        from vtkmodules.vtkFiltersCore import vtkFlyingEdges3D
    except ImportError:
        return None
    vtkSMPTools.SetBackend("STDThread")
    vtkSMPTools.Initialize(threads)

    def run(vol: np.ndarray, level: float) -> int:
        img = vtkImageData()
        img.SetDimensions(vol.shape[2], vol.shape[1], vol.shape[0])
        img.GetPointData().SetScalars(numpy_to_vtk(vol.ravel(), deep=False))
        fe = vtkFlyingEdges3D()
        fe.SetInputData(img)
        fe.SetValue(0, level)
        fe.ComputeNormalsOn()
        fe.Update()
        return int(fe.GetOutput().GetNumberOfPolys())

    return run


def _skimage_runner() -> Callable[[np.ndarray, float], int] | None:
    try:
        from skimage.measure import marching_cubes
    except ImportError:
        return None
    return lambda vol, level: len(marching_cubes(vol, level)[1])


def _voxcast_runner() -> Callable[[np.ndarray, float], int]:
    import voxcast

    return lambda vol, level: voxcast.marching_cubes(vol, level).num_faces


def run(
    *,
    repeats: int = 5,
    quick: bool = False,
    json_path: Path | None = None,
    plot_dir: Path | None = None,
) -> dict[str, Any]:
    """Runs the comparison and returns the report (also written/drawn when paths are given)."""
    from voxcast import datasets

    threads = os.cpu_count() or 1
    cases = [
        (
            "marschner_lobb_256_uint8",
            lambda: datasets.marschner_lobb_uint8(128 if quick else 256),
            127.5,
        )
    ]
    if not quick:
        cases.append(("marschner_lobb_512_float32", lambda: datasets.marschner_lobb(512), 0.5))
    runners: dict[str, Callable[[np.ndarray, float], int] | None] = {
        "voxcast": _voxcast_runner(),
        "vtkFlyingEdges3D": _vtk_runner(threads),
        "scikit-image": _skimage_runner(),
    }
    report: dict[str, Any] = {
        "benchmark": "iso-full-volume",
        "machine": common.machine_facts(
            Path.cwd(), packages=("numpy", "vtk", "scikit-image", "voxcast")
        ),
        "threads": threads,
        "repeats": repeats,
        "skipped": [k for k, v in runners.items() if v is None],
        "cases": {},
    }
    for name, make, level in cases:
        vol = make()
        row: dict[str, Any] = {"shape": list(vol.shape), "dtype": vol.dtype.name, "level": level}
        for tool, fn in runners.items():
            if fn is None:
                continue
            fn(vol, level)  # warm-up (page faults, lazy imports)
            secs = []
            tris = 0
            for _ in range(repeats):
                t0 = time.perf_counter()
                tris = fn(vol, level)
                secs.append(time.perf_counter() - t0)
            row[tool] = {"median_secs": common.median(secs), "secs": secs, "triangles": tris}
        if "vtkFlyingEdges3D" in row:
            row["voxcast_vs_vtk"] = common.speedup(
                row["vtkFlyingEdges3D"]["median_secs"], row["voxcast"]["median_secs"]
            )
        if "scikit-image" in row:
            row["voxcast_vs_skimage"] = common.speedup(
                row["scikit-image"]["median_secs"], row["voxcast"]["median_secs"]
            )
        report["cases"][name] = row
        print(
            f"{name}: "
            + ", ".join(
                f"{t} {row[t]['median_secs'] * 1e3:.0f} ms ({row[t]['triangles']} tris)"
                for t in runners
                if t in row
            )
        )
    if json_path is not None:
        common.write_json_atomic(json_path, report)
    if plot_dir is not None:
        _plot(report, Path(plot_dir))
    return report


def _plot(report: dict[str, Any], plot_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot_dir.mkdir(parents=True, exist_ok=True)
    cases = list(report["cases"])
    tools = [
        t for t in ("voxcast", "vtkFlyingEdges3D", "scikit-image") if t not in report["skipped"]
    ]
    fig, ax = plt.subplots(figsize=(7, 4))
    width = 0.8 / max(len(tools), 1)
    for i, t in enumerate(tools):
        ax.bar(
            [c + i * width for c in range(len(cases))],
            [report["cases"][c][t]["median_secs"] * 1e3 for c in cases],
            width,
            label=t,
        )
    ax.set_xticks([c + width * (len(tools) - 1) / 2 for c in range(len(cases))], cases, fontsize=8)
    ax.set_ylabel("median ms")
    ax.set_title(f"full-volume marching cubes, {report['threads']} threads")
    ax.legend()
    fig.tight_layout()
    fig.savefig(plot_dir / "iso_full_volume.png", dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m voxcast.bench.iso", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--json", type=Path)
    p.add_argument("--plots", type=Path)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="128³ only, for smoke tests")
    a = p.parse_args(argv)
    run(repeats=a.repeats, quick=a.quick, json_path=a.json, plot_dir=a.plots)
    return 0


if __name__ == "__main__":
    sys.exit(main())
