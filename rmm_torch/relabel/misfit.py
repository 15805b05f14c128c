"""The misfit rule's measure: how far one identity's expressions lie from the other identities'
expressions at the positions a labelling gives them (see :mod:`rmm_torch.relabel.passes`).

E_C judges a labelling through the log-determinants of the mode covariances, which at small sizes
can prefer a wrong labelling of a correctly labelled identity (its D3 term is its own, so
idiosyncratic expressions can fit "better" elsewhere). The misfit is a plain, robust, independent
measure: per position, the per-coordinate median of the other identities' expression offsets, and
the mean squared distance of identity i's offsets to those medians. A mislabelled identity's misfit
drops by most of its value when its labels are restored; a correct one has little to gain.
"""
from __future__ import annotations

import numpy as np
import torch


class ExpressionMisfit:
    """Identity i's expression misfit under a labelling: the mean over its judged inputs of the
    squared distance of the input's expression offset (shape minus the identity's mean shape) to the
    per-coordinate median of the other identities' offsets at the input's position.

    ``offsets`` [d2, d3, k] (input order, a subset of coordinates), ``judged`` bool [d2, d3] (input
    order: inputs with data of their own). The medians are the others' at ``labels`` [d2, d3]; a
    median is robust to the few others still mislabelled there.
    """

    def __init__(self, offsets: np.ndarray, judged: np.ndarray, labels: np.ndarray, i: int):
        d2, d3, _ = offsets.shape
        others = [b for b in range(d2) if b != i]
        at = np.stack([offsets[b][labels[b]] for b in others])  # [d2 - 1, d3, k] by position
        at[~np.stack([judged[b][labels[b]] for b in others])] = np.nan
        self.median = np.nanmedian(at, axis=0)  # [d3, k]; NaN where no other has data
        self.offsets, self.judged = offsets[i], judged[i]

    def __call__(self, sigma: np.ndarray) -> float:
        keep = self.judged[sigma] & np.isfinite(self.median).all(1)
        if not keep.any():
            return float("nan")
        return float(((self.offsets[sigma[keep]] - self.median[keep]) ** 2).sum(1).mean())

    def best(self) -> np.ndarray:
        """The labelling [d3] of least misfit (a linear assignment problem: input u at position e
        costs |offset_u - median_e|^2; inputs without data, and positions no other identity has
        data at, cost nothing)."""
        from scipy.optimize import linear_sum_assignment

        median = np.nan_to_num(self.median)
        cost = ((self.offsets[:, None, :] - median[None]) ** 2).sum(-1)  # [input u, position e]
        cost[~self.judged] = 0.0
        cost[:, ~np.isfinite(self.median).all(1)] = 0.0
        rows, cols = linear_sum_assignment(cost)
        out = np.empty(len(rows), dtype=np.int64)
        out[cols] = rows
        return out

    def drop(self, before: np.ndarray, after: np.ndarray) -> float:
        """Relative drop (before - after) / before; nan where nothing can be measured."""
        m0, m1 = self(before), self(after)
        return (m0 - m1) / m0 if m0 > 0 else float("nan")


def misfit_offsets(shapes: torch.Tensor, coordinates: int, seed: int) -> np.ndarray:
    """[d2, d3, k] expression offsets (each shape minus its identity's mean over all expressions,
    a labelling-invariant reference) on a fixed random subset of k <= ``coordinates`` coordinates
    of ``shapes`` [d2, d3, d1] (complete: estimates in the unknown slots)."""
    X = shapes.detach().cpu().double().numpy()
    d1 = X.shape[2]
    if d1 > coordinates:
        X = X[:, :, np.sort(np.random.default_rng(seed).choice(d1, coordinates, replace=False))]
    return X - X.mean(1, keepdims=True)
