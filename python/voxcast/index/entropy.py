"""The spatio-temporal entropy analysis of §4.1.1 on a 4-D field (a store or an array).

At each of ``reference_steps`` time steps spread over the series, ``subvolumes`` random boxes of
``subvolume``³ voxels × ``window`` time steps (starting at the reference step) are read and
quantized with a Lloyd–Max quantizer of ``states`` levels trained on all samples; per box the
entropies along t, z, y and x (eqs. 4.1–4.6) are averaged, and the ratio of mean spatial entropy
to temporal entropy gives the series. Temporal regions are found automatically from that series
(:func:`voxcast._native.temporal_regions`). Only the sampled boxes are read (``Store[...]`` or
array slicing), held in their dtype, plus one float64 copy of them that trains the quantizer
and the quantizer's sorted copy: ``reference_steps × subvolumes × subvolume³ × window`` samples
(16.8 M by default: 2 × 134 MB as float64; 343 MB peak over an open store, measured), whatever
the field's size.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .. import _native


@dataclass(frozen=True)
class EntropyProfile:
    """``times``: the reference steps; ``entropies``: per step ``[E_t, E_z, E_y, E_x]`` (bits);
    ``ratios``: spatial over temporal entropy per step; ``regions``: ``(first_step, end_step)``
    time ranges of the detected temporal regions, each with its mean ratio in ``region_ratios``."""

    times: list[int]
    entropies: list[list[float]]
    ratios: list[float]
    regions: list[tuple[int, int]]
    region_ratios: list[float]
    states: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _read(source: Any, box: tuple[slice, ...]) -> np.ndarray:
    """A box as stored (float64 only where the quantizer needs it: 8 bytes a sample)."""
    return np.asarray(source[box])


def entropy_profile(
    source: Any,
    *,
    reference_steps: int = 32,
    window: int = 8,
    subvolumes: int = 16,
    subvolume: int = 16,
    states: int = 16,
    seed: int = 0,
    min_region_steps: int = 16,
) -> EntropyProfile:
    """The entropy-ratio series and temporal regions of a 4-D ``(t, z, y, x)`` field
    (a :class:`voxcast.Store` or anything indexable like a numpy array).

    ``min_region_steps``: the shortest region in time steps (default 16, the default leaf edge).
    A region cannot hold leaves longer than itself, so a shorter one — a transition between two
    regimes — would cost a temporal layer of leaves of its own; it joins a neighbour instead."""
    shape = tuple(int(s) for s in source.shape)
    if len(shape) != 4:
        raise ValueError(f"the entropy analysis needs a 4-D (t, z, y, x) field, got shape {shape}")
    nt = shape[0]
    if nt < 2:
        raise ValueError("the entropy analysis needs at least two time steps")
    window = max(2, min(window, nt))
    sub = [max(1, min(subvolume, n)) for n in shape[1:]]
    rng = np.random.default_rng(seed)
    last_start = nt - window
    times = sorted(
        {round(i * last_start / max(reference_steps - 1, 1)) for i in range(reference_steps)}
    )
    boxes: list[list[tuple[slice, ...]]] = []
    for t in times:
        row = []
        for _ in range(subvolumes):
            origin = [int(rng.integers(0, n - s + 1)) for n, s in zip(shape[1:], sub, strict=True)]
            box = (
                slice(t, t + window),
                *(slice(o, o + s) for o, s in zip(origin, sub, strict=True)),
            )
            row.append(box)
        boxes.append(row)
    data: list[list[np.ndarray]] = [[_read(source, b) for b in bs] for bs in boxes]
    # One float64 training array, filled box by box (no list of copies to concatenate).
    train = np.empty(sum(arr.size for arrays in data for arr in arrays), dtype=np.float64)
    pos = 0
    for arrays in data:
        for arr in arrays:
            train[pos : pos + arr.size] = arr.ravel()
            pos += arr.size
    thresholds, levels = _native.lloyd_max(train, states)
    del train
    cuts = np.asarray(thresholds, dtype=np.float64)
    entropies: list[list[float]] = []
    ratios: list[float] = []
    for data_row in data:
        e = np.zeros(4)
        for d in data_row:
            q = np.ascontiguousarray(
                np.searchsorted(
                    cuts, np.nan_to_num(d.astype(np.float64), nan=-np.inf), side="right"
                ),
                dtype=np.uint16,
            )
            e += np.asarray(_native.subvolume_entropies(q, len(levels)))
        e /= len(data_row)
        entropies.append(e.tolist())
        spatial = float(e[1:].mean())
        ratios.append(spatial / float(e[0]) if e[0] > 0 else (float("inf") if spatial > 0 else 1.0))
    if int(min_region_steps) < 1:
        raise ValueError(f"min_region_steps must be at least 1, got {min_region_steps!r}")
    # The minimum in reference steps: regions run from one reference step to another.
    per_ref = last_start / max(len(times) - 1, 1)
    min_refs = max(1, math.ceil(int(min_region_steps) / per_ref)) if per_ref > 0 else 1
    segs = _native.temporal_regions(ratios, min_len=min_refs)
    regions: list[tuple[int, int]] = []
    region_ratios: list[float] = []
    for k, (a, b) in enumerate(segs):
        start = 0 if k == 0 else times[a]
        end = nt if k == len(segs) - 1 else times[b]
        regions.append((start, end))
        finite = [r for r in ratios[a:b] if np.isfinite(r)]
        region_ratios.append(float(np.exp(np.mean(np.log(finite)))) if finite else float("inf"))
    return EntropyProfile(
        times=list(times),
        entropies=entropies,
        ratios=ratios,
        regions=regions,
        region_ratios=region_ratios,
        states=len(levels),
    )
