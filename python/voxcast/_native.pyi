"""Type stubs of the Rust extension module (internal; use the voxcast package API)."""

from collections.abc import Callable
from os import PathLike
from typing import Any

import numpy as np
from typing_extensions import Self, final

LAYOUTS: list[str]

__all__ = [
    "LAYOUTS",
    "MAX_IMAGE_EDGE",
    "CorruptIndexError",
    "CorruptStoreError",
    "NativeIndex",
    "NativeMeshStream",
    "NativeRenderer",
    "NativeStore",
    "NativeWriter",
    "StaleIndexError",
    "StoreFormatError",
    "StoreReplacedError",
    "VoxcastError",
    "build_index",
    "calibrate",
    "cut_isosurface",
    "cut_isosurface_mesh",
    "default_profile",
    "drop_unreferenced",
    "lloyd_max",
    "load_index",
    "marching_cubes",
    "plan_index_regions",
    "plan_layout",
    "render_kernels",
    "subvolume_entropies",
    "temporal_regions",
]

class VoxcastError(Exception): ...
class StoreFormatError(VoxcastError): ...
class CorruptStoreError(StoreFormatError): ...
class CorruptIndexError(CorruptStoreError): ...
class StaleIndexError(StoreFormatError): ...
class StoreReplacedError(StoreFormatError): ...

@final
class NativeIndex:
    def info_json(self) -> str: ...

def plan_index_regions(
    kind: str,
    shape: list[int],
    leaf: int,
    regions: list[tuple[int, int, float]],
    max_steps: int = 64,
) -> list[tuple[int, int, list[int], float]]: ...
def build_index(
    store: NativeStore,
    kind: str,
    regions: list[tuple[int, int, list[int], float]],
    memory: int,
    progress: Callable[[int, int], None] | None = None,
) -> NativeIndex: ...
def load_index(store: NativeStore, kind: str) -> NativeIndex: ...
def cut_isosurface(
    store: NativeStore,
    index: NativeIndex,
    level: float,
    cut: tuple[int, float] | None,
    spacing_xyz: list[float],
    origin_xyz: list[float],
    *,
    fetch_depth: int = 2,
    min_batch_leaves: int = 256,
    max_batch_leaves: int = 2048,
    read_only: bool = False,
    on_batch: Callable[[np.ndarray, np.ndarray, np.ndarray, int], None] | None = None,
) -> dict[str, Any]: ...
def cut_isosurface_mesh(
    store: NativeStore,
    index: NativeIndex,
    level: float,
    cut: tuple[int, float] | None,
    spacing_xyz: list[float],
    origin_xyz: list[float],
    *,
    fetch_depth: int = 2,
    min_batch_leaves: int = 256,
    max_batch_leaves: int = 2048,
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], dict[str, Any]]: ...

@final
class NativeStore:
    def __new__(
        cls,
        path: str | PathLike[str],
        *,
        cache_bytes: int,
        direct: bool,
        queue_depth: int,
        max_gap: int,
        max_read: int,
        profile_json: str | None = None,
        io: str = "auto",
    ) -> Self: ...
    def io_backend(self) -> str: ...
    def meta_json(self) -> str: ...
    def arrays_json(self) -> str: ...
    def read(self, sel: list[tuple[int, int, int]]) -> np.ndarray: ...
    def last_io(self) -> dict[str, Any]: ...
    def clear_cache(self) -> None: ...
    def cache_usage(self) -> tuple[int, int, int]: ...
    def files(self) -> list[str]: ...
    def direct(self) -> bool: ...

@final
class NativeWriter:
    def __new__(
        cls,
        path: str | PathLike[str],
        *,
        shape: list[int],
        dtype: str,
        dims: list[str],
        spacing: list[float],
        origin: list[float],
        layout_json: str,
        memory: int,
        overwrite: bool,
        source: str | None = None,
    ) -> Self: ...
    @property
    def tile_shape(self) -> list[int]: ...
    def write_tile(self, origin: list[int], tile: np.ndarray) -> None: ...
    def finish(self) -> str: ...
    def abort(self) -> None: ...

def plan_layout(shape: list[int], dtype: str, layout_json: str, memory: int) -> str: ...
def calibrate(
    directory: str | PathLike[str], *, file_bytes: int, secs_per_depth: float, queue_depth: int
) -> str: ...
def default_profile() -> str: ...
def marching_cubes(
    volume: np.ndarray, level: float, spacing_xyz: list[float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...
def drop_unreferenced(
    vertices: np.ndarray, normals: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None: ...
def lloyd_max(samples: np.ndarray, states: int) -> tuple[list[float], list[float]]: ...
def subvolume_entropies(states: np.ndarray, num_states: int) -> list[float]: ...
def temporal_regions(
    ratios: list[float], *, penalty: float | None = None, min_len: int = 3
) -> list[tuple[int, int]]: ...

@final
class NativeMeshStream:
    def __new__(cls, level: float, spacing_xyz: list[float]) -> Self: ...
    def push(
        self, volume: np.ndarray, first_plane: int, layer_start: int, layer_end: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...
    @property
    def num_vertices(self) -> int: ...

MAX_IMAGE_EDGE: int

def render_kernels() -> list[str]: ...

@final
class NativeRenderer:
    def __new__(
        cls,
        volume: np.ndarray,
        spacing_xyz: tuple[float, float, float],
        origin_xyz: tuple[float, float, float],
        leaf_size: int,
        value_range: tuple[float, float] | None = None,
        absent: bool = False,
    ) -> Self: ...
    @staticmethod
    def prepared_bytes(shape: tuple[int, int, int], sample_bytes: int) -> int: ...
    @staticmethod
    def from_store(
        store: NativeStore,
        fixed: tuple[int, float] | None,
        value_range: tuple[float, float] | None,
        memory_bytes: int,
        cache_bytes: int,
        leaf_size: int,
        spacing_xyz: tuple[float, float, float],
        origin_xyz: tuple[float, float, float],
        fill: float | None = None,
        step: int = 1,
        absent: bool = False,
    ) -> NativeRenderer: ...
    def render(
        self, camera_json: str, tf_json: str, options_json: str, float_output: bool
    ) -> tuple[np.ndarray, str]: ...
    @property
    def shape(self) -> tuple[int, int, int]: ...
    @property
    def leaf_size(self) -> int: ...
    @property
    def value_map(self) -> tuple[float, float]: ...
    @property
    def sample_max(self) -> float: ...
    @property
    def nbytes(self) -> int: ...
    @property
    def paged_info(self) -> tuple[int, int, int] | None: ...
    @property
    def io_backend(self) -> str | None: ...
