"""Streaming over coordinates: the one block size every large computation uses.

Gram-space stages (completion, self-validation, the model's mode covariances and core) need only
sums over the 3n coordinates, so they gather all shapes' values at a block of coordinates at a
time and never a copy of the whole data tensor (README, Scale).
"""
from __future__ import annotations

from typing import Iterator

#: bytes of one gathered block (rows x coordinates), in float64
BLOCK_BYTES = 64 * 2 ** 20


def column_blocks(rows: int, columns: int, itemsize: int = 8) -> Iterator[slice]:
    """Slices of ``columns`` such that ``rows`` x width values of ``itemsize`` bytes fit BLOCK_BYTES."""
    width = max(1, BLOCK_BYTES // max(1, rows * itemsize))
    for start in range(0, columns, width):
        yield slice(start, min(columns, start + width))
