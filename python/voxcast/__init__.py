"""voxcast: out-of-core exploration of 3-D and 4-D scalar fields stored as plain Zarr v3.

>>> import voxcast
>>> store = voxcast.convert("brain.nii.gz", "brain.zarr", layout="component", k=2)
>>> xs = store.slice("x", 150)                     # full resolution, shape (Z, Y)
>>> half = store.slice("z", 100, resolution="half")  # odd sub-lattice, one contiguous read
>>> store.last_io.bytes_read, store.last_io.contiguity
"""

from __future__ import annotations

from . import datasets, index, sources
from .convert import LAYOUTS, convert, plan
from .errors import (
    CorruptIndexError,
    CorruptStoreError,
    StaleIndexError,
    StoreFormatError,
    StoreReplacedError,
    VoxcastError,
)
from .iso import marching_cubes
from .mesh import Mesh, MeshBatch
from .rendering import Camera, Renderer, RenderStats, TransferFunction, render
from .store import IoStats, Store, open

__version__ = "0.1.0"

__all__ = [
    "LAYOUTS",
    "Camera",
    "CorruptIndexError",
    "CorruptStoreError",
    "IoStats",
    "Mesh",
    "MeshBatch",
    "RenderStats",
    "Renderer",
    "StaleIndexError",
    "Store",
    "StoreFormatError",
    "StoreReplacedError",
    "TransferFunction",
    "VoxcastError",
    "__version__",
    "convert",
    "datasets",
    "index",
    "marching_cubes",
    "open",
    "plan",
    "render",
    "sources",
]
