"""Streaming over coordinates: the one block size every large computation uses.

Gram-space stages (completion, self-validation, the model's mode covariances and core) need only
sums over the 3n coordinates, so they gather all shapes' values at a block of coordinates at a
time and never a copy of the whole data tensor (docs/scale.md).
"""
from __future__ import annotations

from typing import Iterator, Optional, Tuple

import torch

from . import progress

#: bytes of one gathered block (rows x coordinates), in float64
BLOCK_BYTES = 64 * 2 ** 20


def column_blocks(rows: int, columns: int, itemsize: int = 8) -> Iterator[slice]:
    """Slices of ``columns`` such that ``rows`` x width values of ``itemsize`` bytes fit BLOCK_BYTES."""
    width = max(1, BLOCK_BYTES // max(1, rows * itemsize))
    for start in range(0, columns, width):
        yield slice(start, min(columns, start + width))


def centred_gram(flat: torch.Tensor, rows: torch.Tensor, offset: Optional[torch.Tensor] = None,
                 float64_products: bool = False) -> Tuple[torch.Tensor, torch.Tensor]:
    """(mean [d1] float64 of ``flat[rows]``, Gram matrix [R, R] float64 of ``flat[rows]`` minus
    that mean, or minus ``offset`` [d1] when given).

    ``float64_products``: float32 data multiplied in float64 too (twice the time): for E_C's
    covariances, whose delta = 0.01 regularisation lies below float32's 1e-7 relative rounding
    of mm^2 inner products (the shape-wise pass's Cholesky factorisations failed with it).

    Streams over blocks of coordinates, so its memory is the Gram matrix plus one block, whatever
    the data size. Each block is centred in float64 before its product (float32 coordinates in mm
    would lose the shapes' mm-sized differences to their 100 mm offsets otherwise); the product is
    taken in the data's dtype and accumulated in float64.
    """
    d1 = flat.shape[1]
    mean = torch.zeros(d1, dtype=torch.float64, device=flat.device)
    gram = torch.zeros(rows.numel(), rows.numel(), dtype=torch.float64, device=flat.device)
    # float32 data: products summed in a float32 accumulator, flushed into the float64 Gram matrix
    # every few blocks (a per-block float64 copy of the product would double the Gram's memory)
    exact = flat.dtype == torch.float64 or float64_products
    partial = (None if exact else
               torch.zeros(rows.numel(), rows.numel(), dtype=flat.dtype, device=flat.device))
    blocks = list(column_blocks(rows.numel(), d1))
    for k, cols in enumerate(progress.bar(blocks, desc="Gram matrix", unit="block",
                                          flops=float(rows.numel()) ** 2 * d1)):
        block = flat[rows, cols].to(torch.float64)
        mean[cols] = block.mean(0)
        block = block - (mean[cols] if offset is None else offset[cols].to(torch.float64))
        if not exact:
            block = block.to(flat.dtype)
        if partial is None:
            gram.addmm_(block, block.T)
            continue
        partial.addmm_(block, block.T)
        if k % 8 == 7 or k == len(blocks) - 1:
            gram += partial  # cast element by element, no float64 temporary
            partial.zero_()
    return mean, gram


def tensor_gram(data: torch.Tensor) -> torch.Tensor:
    """G [N, N] float64 of every slot of a complete tensor [d2, d3, ...] (slot k = i * d3 + e), centred
    by the mean over all N = d2 d3 shapes: :func:`centred_gram` of all rows (float32 data too: the
    log-determinants that relabelling compares need the float64 Gram matrix)."""
    d2, d3 = data.shape[:2]
    return centred_gram(data.reshape(d2 * d3, -1), torch.arange(d2 * d3, device=data.device))[1]


def centred_matvec(flat: torch.Tensor, offset: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
    """[R] float64: (``flat`` [R, d1] - ``offset`` [d1]) @ ``vector`` [d1] (float64), no centred
    copy of ``flat``. float64 data: one mat-vec and <offset, vector> taken off; float32 data:
    centred block of rows by block in float64 (float32 mm coordinates would cancel in the raw
    inner products)."""
    vector = vector.to(torch.float64)
    if flat.dtype == torch.float64:
        return torch.mv(flat, vector).sub_(torch.dot(offset.to(torch.float64), vector))
    offset = offset.to(torch.float64)
    out = torch.empty(flat.shape[0], dtype=torch.float64, device=flat.device)
    step = max(1, BLOCK_BYTES // (8 * flat.shape[1]))
    for start in range(0, flat.shape[0], step):
        out[start:start + step] = (flat[start:start + step].to(torch.float64) - offset) @ vector
    return out


def all_finite(tensor: torch.Tensor) -> bool:
    """Whether every entry is finite, checked a block of rows at a time: ``torch.isfinite`` on a
    whole tensor takes temporaries of its size (an ``abs`` copy as well as the masks)."""
    rows = tensor.reshape(tensor.shape[0], -1) if tensor.dim() > 1 else tensor.reshape(-1, 1)
    step = max(1, BLOCK_BYTES // max(1, rows.shape[1] * 8))
    return all(bool(torch.isfinite(rows[k:k + step]).all()) for k in range(0, rows.shape[0], step))
