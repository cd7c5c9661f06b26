"""Indexes for isosurface queries (dissertation ch. 4). Today: the entropy analysis that shapes
the Information-Aware 2^n tree (:func:`entropy_profile`); the trees and queries follow."""

from __future__ import annotations

from .entropy import EntropyProfile, entropy_profile

__all__ = ["EntropyProfile", "entropy_profile"]
