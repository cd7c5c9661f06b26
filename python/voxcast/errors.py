"""voxcast's exception types.

Every error names what failed and where. Besides these, voxcast raises the standard types a Python
user expects: ``FileNotFoundError`` (missing store or source), ``FileExistsError`` (destination
exists without ``overwrite=True``), ``ValueError`` (bad arguments, size mismatches), ``IndexError``
(positions outside the field), ``TypeError`` (unsupported dtype or object).
"""

from __future__ import annotations

from ._native import (
    CorruptIndexError,
    CorruptStoreError,
    StaleIndexError,
    StoreFormatError,
    StoreReplacedError,
    VoxcastError,
)

__all__ = [
    "CorruptIndexError",
    "CorruptStoreError",
    "StaleIndexError",
    "StoreFormatError",
    "StoreReplacedError",
    "VoxcastError",
]
