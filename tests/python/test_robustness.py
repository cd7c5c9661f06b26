"""Damaged stores never crash the process or raise a Rust panic across the FFI: every damage
is a clear Python exception (or, for data bytes, different values — never a wrong shape)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import voxcast

EXPECTED = (voxcast.VoxcastError, OSError, ValueError, TypeError, IndexError)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    arr = np.arange(10 * 11 * 12, dtype=np.uint16).reshape(10, 11, 12)
    store = voxcast.convert(
        arr, tmp_path_factory.mktemp("p") / "s.zarr", layout="component", progress=False
    )
    return store.path


def _mutations() -> st.SearchStrategy:
    values = st.one_of(
        st.none(),
        st.integers(-(2**70), 2**70),
        st.text(max_size=5),
        st.lists(st.integers(-3, 2**40), max_size=5),
        st.floats(allow_nan=True),
        st.booleans(),
    )
    return st.tuples(st.sampled_from(["group", "array"]), st.integers(0, 10_000), values)


def _paths(doc: object, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, (*prefix, i))
    return out


def _set(doc: object, path: tuple, value: object) -> object:
    if not path:
        return value
    cur = doc
    for p in path[:-1]:
        cur = cur[p]  # type: ignore[index]
    cur[path[-1]] = value  # type: ignore[index]
    return doc


@settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(mutation=_mutations())
def test_metadata_mutations_raise_clean_errors(
    tmp_path_factory: pytest.TempPathFactory, pristine: Path, mutation: tuple
) -> None:
    which, pick, value = mutation
    root = tmp_path_factory.mktemp("m") / "s.zarr"
    shutil.copytree(pristine, root)
    target = root / "zarr.json" if which == "group" else root / "c010" / "zarr.json"
    doc = json.loads(target.read_text())
    paths = _paths(doc)
    doc = _set(doc, paths[pick % len(paths)], value)
    target.write_text(json.dumps(doc))
    try:
        store = voxcast.open(root)
        out = store[...]
        assert out.shape == store.shape
    except EXPECTED:
        pass


@settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(offset=st.integers(0, 10**6), length=st.integers(-64, 64), byte=st.integers(0, 255))
def test_shard_byte_damage_is_caught_or_harmless(
    tmp_path_factory: pytest.TempPathFactory, pristine: Path, offset: int, length: int, byte: int
) -> None:
    root = tmp_path_factory.mktemp("b") / "s.zarr"
    shutil.copytree(pristine, root)
    store0 = voxcast.open(root)
    shard = store0.files()[offset % len(store0.files())]
    data = bytearray(shard.read_bytes())
    if length < 0:
        data = data[: max(0, len(data) + length * 97)]  # truncate
    else:
        for i in range(length):
            data[(offset + i) % len(data)] = byte
    shard.write_bytes(bytes(data))
    try:
        store = voxcast.open(root)
        out = store[...]
        assert out.shape == store.shape
    except EXPECTED:
        pass


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_written_files_get_the_mode_of_any_new_file(tmp_path: Path, umask: int) -> None:
    """Outputs are written to a temporary file and renamed: they must not keep mkstemp's 0600."""
    import os
    import stat

    from voxcast.imaging import save_image, save_slice

    mesh = voxcast.marching_cubes(voxcast.datasets.sphere((16, 16, 16)), 0.5)
    old = os.umask(umask)
    try:
        paths = [
            save_image(np.zeros((4, 4, 4), np.uint8), tmp_path / "a.png"),
            save_slice(np.zeros((4, 5), np.float32), tmp_path / "s.npy"),
            mesh.save(tmp_path / "m.ply"),
            mesh.save(tmp_path / "m.glb"),
        ]
        plain = tmp_path / "plain"
        plain.write_bytes(b"")
    finally:
        os.umask(old)
    want = stat.S_IMODE(plain.stat().st_mode)
    assert want == 0o666 & ~umask
    for p in paths:
        assert stat.S_IMODE(Path(p).stat().st_mode) == want, p
