"""Linear completion methods: every estimator here writes each unknown slot as a fixed linear
combination of the registered shapes, W [N, N_obs] with completed = W @ registered, so it runs on
the registered shapes' Gram matrix and is applied block by block over coordinates.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Optional, Tuple

import torch

from .. import progress
from ..database import FaceDatabase
from ..streaming import centred_gram, column_blocks
from .baselines import avs_weights, check_connected, additive_weights, two_way_weights
from .interaction import _additive_unknown_rows, interaction_unknown_weights, interaction_weights

log = logging.getLogger(__name__)

Ranks = Tuple[int, int]


@dataclass(frozen=True)
class Estimator:
    """A linear completion method: ``kind`` in {avs, two_way, additive, interaction}."""

    kind: str
    ranks: Ranks = (0, 0)

    def weights(self, registered: torch.Tensor, gram: torch.Tensor) -> torch.Tensor:
        if self.kind == "avs":
            return avs_weights(registered)
        if self.kind == "two_way":
            return two_way_weights(registered)
        if self.kind == "additive" or (self.kind == "interaction" and min(self.ranks) == 0):
            return additive_weights(registered)
        if self.kind == "interaction":
            return interaction_weights(registered, gram, self.ranks)
        raise ValueError(f"unknown estimator kind '{self.kind}'")

    def unknown_weights(self, registered: torch.Tensor, gram: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(unknown slots u long [U] in slot order, their rows of :meth:`weights` [U, N_obs]); the
        interaction model never forms the N x N_obs matrix."""
        registered = registered.to(torch.bool)
        if self.kind == "interaction" and min(self.ranks) > 0:
            d2, d3 = registered.shape
            r2, r3 = min(int(self.ranks[0]), d2 - 1), min(int(self.ranks[1]), d3 - 1)
            if r2 > 0 and r3 > 0:
                if len(self.ranks) > 2 and int(self.ranks[2]) > 0:
                    W = interaction_weights(registered, gram, self.ranks)
                    u = (~registered).reshape(-1).nonzero().squeeze(1)
                    return u, W[u]
                return interaction_unknown_weights(registered, gram, r2, r3)
        u = (~registered).reshape(-1).nonzero().squeeze(1)
        if self.kind in ("additive", "interaction"):
            check_connected(registered)
            return u, _additive_unknown_rows(registered, u)
        return u, self.weights(registered, gram)[u]

    def __str__(self):
        return f"interaction{self.ranks}" if self.kind == "interaction" and min(self.ranks) > 0 else (
            "additive" if self.kind == "interaction" else self.kind)


def registered_rows(db: FaceDatabase) -> Tuple[torch.Tensor, torch.Tensor]:
    """(the shapes as a view [N, d1] in slot order k = i * d3 + e, the registered rows long [N_obs])."""
    d2, d3 = db.registered.shape
    return db.shapes.reshape(d2 * d3, -1), db.registered.reshape(-1).nonzero().squeeze(1)


def registered_gram(db: FaceDatabase) -> Tuple[torch.Tensor, torch.Tensor]:
    """(mean [d1] of the registered shapes, their centred Gram matrix [N_obs, N_obs]), both float64,
    streamed over coordinates (:func:`centred_gram`)."""
    return centred_gram(*registered_rows(db))


def apply_weights(weights: torch.Tensor, flat: torch.Tensor, rows: torch.Tensor, out: torch.Tensor,
                  offset: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``out`` [H, d1] = weights [H, R] @ (flat[rows] - offset), block by block over coordinates
    (no copy of ``flat[rows]``); float64 arithmetic, written in ``out``'s dtype."""
    weights = weights.to(torch.float64)
    shift = None if offset is None else weights.sum(1, keepdim=True)
    blocks = list(column_blocks(rows.numel(), flat.shape[1]))
    flops = float(weights.shape[0]) * rows.numel() * flat.shape[1]
    for cols in progress.bar(blocks, desc="completing", unit="block", flops=flops):
        block = weights @ flat[rows, cols].to(torch.float64)
        if shift is not None:
            block -= shift * offset[cols]
        out[:, cols] = block
    return out


def complete(db: FaceDatabase, estimator: Estimator, gram: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Complete every unregistered slot with a linear estimator; [d2, d3, n, 3] in the database's
    dtype, registered slots unchanged (bit for bit).

    ``gram``: the registered shapes' Gram matrix from :func:`registered_gram`, if already computed.
    Memory: the result plus the weights; the unknown rows are computed block by block.
    """
    d2, d3, n, _ = db.shapes.shape
    flat, rows = registered_rows(db)
    t0 = time.perf_counter()
    if gram is None:
        _, gram = registered_gram(db)
        progress.log_timing(log, "completion: Gram matrix of %d registered shapes in %.1f s", rows.numel(), time.perf_counter() - t0)
    t1 = time.perf_counter()
    unknown, Wu = estimator.unknown_weights(db.registered, gram)
    progress.log_timing(log, "completion: %s weights of %d unknown slots in %.1f s", estimator, unknown.numel(),
              time.perf_counter() - t1)
    t1 = time.perf_counter()
    out = db.shapes.clone(memory_format=torch.contiguous_format)
    if unknown.numel():
        values = torch.empty(unknown.numel(), flat.shape[1], dtype=db.shapes.dtype)
        out.view(d2 * d3, -1)[unknown] = apply_weights(Wu, flat, rows, values)
    progress.log_timing(log, "completion: %d shapes of %d vertices in %.1f s", unknown.numel(), n, time.perf_counter() - t1)
    return out
