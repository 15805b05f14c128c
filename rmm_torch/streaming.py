"""Streaming over coordinates: the one block size every large computation uses.

Gram-space stages (completion, self-validation, the model's mode covariances and core) need only
sums over the 3n coordinates, so they gather all shapes' values at a block of coordinates at a
time and never a copy of the whole data tensor (README, Scale).
"""
from __future__ import annotations

from typing import Iterator

import torch

#: bytes of one gathered block (rows x coordinates), in float64
BLOCK_BYTES = 64 * 2 ** 20


def column_blocks(rows: int, columns: int, itemsize: int = 8) -> Iterator[slice]:
    """Slices of ``columns`` such that ``rows`` x width values of ``itemsize`` bytes fit BLOCK_BYTES."""
    width = max(1, BLOCK_BYTES // max(1, rows * itemsize))
    for start in range(0, columns, width):
        yield slice(start, min(columns, start + width))


def all_finite(tensor: torch.Tensor) -> bool:
    """Whether every entry is finite, checked a block of rows at a time: ``torch.isfinite`` on a
    whole tensor takes temporaries of its size (an ``abs`` copy as well as the masks)."""
    rows = tensor.reshape(tensor.shape[0], -1) if tensor.dim() > 1 else tensor.reshape(-1, 1)
    step = max(1, BLOCK_BYTES // max(1, rows.shape[1] * 8))
    return all(bool(torch.isfinite(rows[k:k + step]).all()) for k in range(0, rows.shape[0], step))
