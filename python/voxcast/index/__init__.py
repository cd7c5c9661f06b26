"""Indexes for isosurface queries (dissertation ch. 4): the entropy analysis that shapes the
Information-Aware 2^n tree (:func:`entropy_profile`) and the indexes saved in a store
(:class:`Index`, built by :meth:`voxcast.Store.build_index`)."""

from __future__ import annotations

from .entropy import EntropyProfile, entropy_profile
from .store_index import KINDS, Index, build_index, load_index, plan_regions

__all__ = [
    "KINDS",
    "EntropyProfile",
    "Index",
    "build_index",
    "entropy_profile",
    "load_index",
    "plan_regions",
]
