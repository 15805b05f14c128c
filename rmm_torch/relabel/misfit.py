"""The misfit rule's measure: how far one identity's expressions lie from the other identities'
expressions at the positions a labelling gives them (see :mod:`rmm_torch.relabel.passes`).

E_C judges a labelling through the log-determinants of the mode covariances, which at small sizes
can prefer a wrong labelling of a correctly labelled identity (its D3 term is its own, so
idiosyncratic expressions can fit "better" elsewhere). The misfit is a plain, robust, independent
measure: per position, the per-coordinate median of the other identities' expression offsets, and
the mean squared distance of identity i's offsets to those medians. A mislabelled identity's misfit
drops by most of its value when its labels are restored; a correct one has little to gain.

**Shrinkage** (``shrinkage`` alpha < 1): where identities perform an expression each in their own
way, their offsets differ from the medians along a few shared directions (a region moved further,
a per-person way of moving it), and the per-coordinate weights alone charge those differences as
if they were label errors. The distance is then Mahalanobis under the others' residual covariance
shrunk towards the per-coordinate weights, C = alpha c I + (1 - alpha) S in weighted coordinates
(S from the other identities' residuals about their medians, c its mean variance): directions along
which identities vary anyway count less. The default is alpha = 0.5; given several candidates,
the one the labels agree with best is taken (:func:`choose_shrinkage`).
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch

#: the misfit is measured on at most this many coordinates (a fixed random subset), which keeps it
#: O(d2 d3 k) on large meshes
MISFIT_COORDINATES = 3000
#: the misfit's shrinkage candidates (1: per-coordinate weights; below 1 a Mahalanobis distance under
#: the identities' own ways of performing an expression). With several, each pass takes the one the
#: labels agree with best (:func:`choose_shrinkage`); 0.5 alone restored as many or more in every cell
#: of scripts/bench_relabel_small.py, where the choice from (1, 0.5, 0.2, 0.1) took 1 (docs/relabelling.md)
MISFIT_SHRINKAGE = (0.5,)
#: the shrunk misfit's covariance is estimated from at most this many residuals (a seeded subset), so
#: each identity costs O(rows^2 (rows + k))
COVARIANCE_ROWS = 400


class MisfitTable:
    """All identities' expression offsets by position under one labelling, sorted per coordinate,
    so that each identity's leave-one-out medians (the others' median) cost one comparison pass
    (O(d2 d3 k)) instead of a median each; and the coordinate weights, from all identities.

    ``offsets`` [d2, d3, k] (input order, a subset of coordinates), ``judged`` bool [d2, d3] (input
    order: inputs with data of their own), ``labels`` [d2, d3] (the input at each position).
    """

    def __init__(self, offsets: np.ndarray, judged: np.ndarray, labels: np.ndarray, weighted: bool = True,
                 shrinkage: float = 1.0, covariance_rows: int = COVARIANCE_ROWS, seed: int = 0):
        d2, d3, k = offsets.shape
        self.shrinkage = float(shrinkage)
        self.offsets, self.judged = offsets, judged
        rows = np.arange(d2)[:, None]
        self.at = offsets[rows, labels]  # [d2, d3, k] by position
        self.has = judged[rows, labels]  # [d2, d3]
        self.sorted = np.sort(np.where(self.has[..., None], self.at, np.inf), axis=0)  # no data sorts last
        self.count = self.has.sum(0)  # [d3]
        self.weight = np.ones(k)
        if weighted:
            # coordinates where identities differ most (per-identity ways of moving a region) say
            # least about the label: weight each by 1 / its spread across the identities (MAD^2,
            # pooled over positions), floored at 0.1% of the mean spread
            median = _sorted_median(self.sorted, self.count)
            dev = np.sort(np.where(self.has[..., None], np.abs(self.at - median), np.inf), axis=0)
            spread = _sorted_median(dev, self.count) ** 2  # [d3, k]
            ok = self.count > 0
            pooled = spread[ok].mean(0) if ok.any() else np.ones(k)
            self.weight = 1.0 / (pooled + 1e-3 * max(float(pooled.mean()), 1e-12))
        self.covariance_rows, self.seed = int(covariance_rows), int(seed)

    def residuals_without(self, i: int, median: Optional[np.ndarray] = None) -> np.ndarray:
        """[m, k] the other identities' residuals about their own medians (:meth:`median_without`
        (i), so that nothing of identity i enters the covariance it is judged by; ``median``: it,
        already computed), in weighted coordinates, their farthest quarter trimmed, at most
        ``covariance_rows`` of them (a seeded draw of rows / 0.75 before the trim on large databases)."""
        median = self.median_without(i) if median is None else median
        has = self.has.copy()
        has[i] = False
        who, where = np.nonzero(has & np.isfinite(median).all(1)[None])
        drawn = int(np.ceil(self.covariance_rows / 0.75))
        if who.size > drawn:  # a seeded draw first: R of all N rows would be O(N k) per identity
            pick = np.sort(np.random.default_rng(self.seed).choice(who.size, drawn, replace=False))
            who, where = who[pick], where[pick]
        R = (self.at[who, where] - median[where]) * np.sqrt(self.weight)
        if R.shape[0] > 3:
            # a mislabelled identity's shapes sit far from the medians: they would teach the
            # covariance the differences *between* expressions, the very signal being measured
            norm = (R ** 2).sum(1)
            R = R[norm <= np.quantile(norm, 0.75)]
        if R.shape[0] > self.covariance_rows:  # bounds the eigenproblem at rows^2
            pick = np.random.default_rng(self.seed).choice(R.shape[0], self.covariance_rows, replace=False)
            R = R[np.sort(pick)]
        return R

    def low_rank(self, i: int, median: Optional[np.ndarray] = None):
        """(R [m, k], W [m, r], variances [r], c): the covariance of the residuals R =
        :meth:`residuals_without` (i) through its eigenvectors with non-zero variance, V = R' W
        [k, r] (orthonormal; kept as R and W, so that projecting costs O(m k) per offset and V is
        never formed), and c its mean variance per coordinate; None when fewer than two residuals
        are left or they are all zero. O(m^2 (m + k))."""
        R = self.residuals_without(i, median)
        if R.shape[0] < 2:
            return None
        lam, U = np.linalg.eigh(R @ R.T)
        ok = lam > 1e-10 * max(float(lam[-1]), 1e-300)
        if not ok.any():
            return None
        lam, U = lam[ok], U[:, ok]
        variances = lam / R.shape[0]
        return R, U / np.sqrt(lam), variances, float(variances.sum()) / R.shape[1]

    def misfit(self, i: int, shrinkage: Optional[float] = None, low_rank=None) -> "ExpressionMisfit":
        """Identity i's misfit against the others in this table (at the table's ``shrinkage``, or
        another; ``low_rank``: :meth:`low_rank` (i), reused)."""
        return ExpressionMisfit(self.offsets, self.judged, None, i, table=self, shrinkage=shrinkage,
                                low_rank=low_rank)

    def median_without(self, i: int) -> np.ndarray:
        """[d3, k] per-coordinate median over the identities other than i at each position (NaN
        where none of them has data)."""
        d2 = self.sorted.shape[0]
        own = self.has[i]
        rank = (self.sorted < self.at[i][None]).sum(0)  # identity i's place in each sorted column
        rank[~own] = d2 + 1  # nothing to remove where i has no data
        m = (self.count - own)[:, None]  # values left per position
        lo, hi = (m - 1) // 2, m // 2

        def value(j):  # the j-th smallest remaining value: sorted index j, or j + 1 past i's place
            idx = np.clip(j + (j >= rank), 0, d2 - 1)
            return np.take_along_axis(self.sorted, idx[None], axis=0)[0]

        with np.errstate(invalid="ignore"):
            out = 0.5 * (value(np.broadcast_to(lo, rank.shape)) + value(np.broadcast_to(hi, rank.shape)))
        out[np.broadcast_to(m == 0, out.shape)] = np.nan
        return out


def _sorted_median(sorted_values: np.ndarray, count: np.ndarray) -> np.ndarray:
    """[d3, k] median of the first ``count[e]`` values of each sorted column [m, d3, k]."""
    m = sorted_values.shape[0]
    lo = np.clip((count - 1) // 2, 0, m - 1)[None, :, None]
    hi = np.clip(count // 2, 0, m - 1)[None, :, None]
    idx = np.broadcast_to(lo, (1,) + sorted_values.shape[1:])
    a = np.take_along_axis(sorted_values, idx, axis=0)[0]
    b = np.take_along_axis(sorted_values, np.broadcast_to(hi, idx.shape), axis=0)[0]
    out = np.where((count % 2 == 1)[:, None], a, 0.5 * (a + b))
    out[count == 0] = np.nan
    return out


class ExpressionMisfit:
    """Identity i's expression misfit under a labelling: the mean over its judged inputs of the
    squared distance of the input's expression offset (shape minus the identity's mean shape) to the
    per-coordinate median of the other identities' offsets at the input's position, each coordinate
    weighted by the inverse of the identities' spread there (``weighted``); with ``shrinkage`` < 1 a
    Mahalanobis distance instead (module docstring), scaled so that both read in the same units.

    ``offsets`` [d2, d3, k] (input order, a subset of coordinates), ``judged`` bool [d2, d3] (input
    order: inputs with data of their own). The medians are the others' at ``labels`` [d2, d3]; a
    median is robust to the few others still mislabelled there. ``table``: a :class:`MisfitTable`
    of the same arguments, shared between identities (``table.misfit(i)``; ``labels`` then unused).
    """

    def __init__(self, offsets: np.ndarray, judged: np.ndarray, labels: Optional[np.ndarray], i: int,
                 weighted: bool = True, table: Optional[MisfitTable] = None, shrinkage: Optional[float] = None,
                 low_rank=None):
        table = table if table is not None else MisfitTable(offsets, judged, labels, weighted,
                                                            shrinkage if shrinkage is not None else 1.0)
        self.median = table.median_without(i)
        self.weight = table.weight
        self.offsets, self.judged = offsets[i], judged[i]
        self.shrinkage = table.shrinkage if shrinkage is None else float(shrinkage)
        self.projection = None  # (R, W, shrink [r], scale): the Mahalanobis part, shrinkage < 1
        if self.shrinkage < 1.0:
            low_rank = low_rank if low_rank is not None else table.low_rank(i, self.median)
            if low_rank is not None:
                R, W, variances, c = low_rank
                a = self.shrinkage
                shrink = (1 - a) * variances / (a * c + (1 - a) * variances)
                # (x' C^-1 x) c: alpha = 1 gives the weighted distance itself
                self.projection = (R, W, shrink, 1.0 / a)

    def distance(self, diff: np.ndarray) -> np.ndarray:
        """[...] the measure of offset differences ``diff`` [..., k]."""
        if self.projection is None:
            return ((diff ** 2) * self.weight).sum(-1)
        R, W, shrink, scale = self.projection
        x = diff * np.sqrt(self.weight)
        return scale * ((x ** 2).sum(-1) - ((((x @ R.T) @ W) ** 2) * shrink).sum(-1))

    def __call__(self, sigma: np.ndarray, positions: Optional[np.ndarray] = None) -> float:
        """The misfit of labelling ``sigma`` [d3] (input at each position), over the positions
        ``positions`` (bool [d3]; None: all)."""
        keep = self.judged[sigma] & np.isfinite(self.median).all(1)
        if positions is not None:
            keep = keep & positions
        if not keep.any():
            return float("nan")
        return float(self.distance(self.offsets[sigma[keep]] - self.median[keep]).mean())

    def best(self, keep: Optional[np.ndarray] = None) -> np.ndarray:
        """The labelling [d3] of least misfit (a linear assignment problem: input u at position e
        costs |offset_u - median_e|^2 weighted; positions no other identity has data at cost
        nothing). Inputs without data cost nothing where labelling ``keep`` [d3] puts them and a
        hair more elsewhere, so that they move only to make room (moving one is a change the
        evidence rules charge for)."""
        from scipy.optimize import linear_sum_assignment

        median = np.nan_to_num(self.median)
        cost = self.distance(self.offsets[:, None, :] - median[None])  # [input u, position e]
        cost[:, ~np.isfinite(self.median).all(1)] = 0.0
        hair = 1e-9 * max(float(cost[self.judged].mean()) if self.judged.any() else 1.0, 1e-30)
        cost[~self.judged] = hair
        if keep is not None:
            for e, u in enumerate(keep):
                if not self.judged[u]:
                    cost[u, e] = 0.0
        rows, cols = linear_sum_assignment(cost)
        out = np.empty(len(rows), dtype=np.int64)
        out[cols] = rows
        return out

    def drop(self, before: np.ndarray, after: np.ndarray) -> float:
        """The median over the inputs the change moves (where ``before`` [d3] and ``after`` differ)
        of each one's relative misfit drop (d_before - d_after) / d_before, its distance to the
        others' median at its position before and after; nan where nothing can be measured.

        Per input, not pooled: an input the others cannot predict for another reason (a drifted
        registration, an idiosyncratic shape) is far from every position's median, and pooled into
        one ratio it hid the drop of the inputs the change restores (Surrey plain 20 x 7, 20% drifted,
        a permuted identity with one drifted input: pooled 0.08, per input 0.21-0.24; docs/relabelling.md).
        Measured over every input, an identity with one input in a wrong place could not show the
        drop of restoring it (20 x 6 Surrey, 10% missing, one registered input misplaced by a
        missing one, 0.25 over all inputs)."""
        finite = np.isfinite(self.median).all(1)
        where_after = np.empty_like(after)
        where_after[after] = np.arange(len(after))
        positions = np.flatnonzero(before != after)
        inputs = before[positions]
        targets = where_after[inputs]
        keep = self.judged[inputs] & finite[positions] & finite[targets]
        if not keep.any():
            return float("nan")
        u, e0, e1 = inputs[keep], positions[keep], targets[keep]
        d0 = self.distance(self.offsets[u] - self.median[e0])
        d1 = self.distance(self.offsets[u] - self.median[e1])
        if not (d0 > 0).any():  # the moved inputs had no misfit to lose
            return float("nan")
        worse = np.where(d1 > 0, -np.inf, 0.0)
        drops = np.where(d0 > 0, (d0 - d1) / np.where(d0 > 0, d0, 1.0), worse)
        return float(np.median(drops))


def choose_shrinkage(offsets: np.ndarray, judged: np.ndarray, labels: np.ndarray, candidates,
                     covariance_rows: int = COVARIANCE_ROWS, seed: int = 0):
    """The shrinkage (of ``candidates``, each in (0, 1]) under which the labels ``labels`` [d2, d3]
    agree best with themselves: per candidate, how many identities (with data) have their
    least-misfit labelling equal to their current one, the others at theirs; ties go to the larger
    shrinkage (1: per-coordinate weights only, which need no covariance). Most identities of a
    database are labelled right, so a measure that sends many of them elsewhere is the wrong one.

    Returns (shrinkage, {candidate: identities agreeing})."""
    candidates = sorted({float(a) for a in candidates}, reverse=True)
    if not candidates:
        raise ValueError("choose_shrinkage needs at least one candidate")
    agree = {a: 0 for a in candidates}
    table = MisfitTable(offsets, judged, labels, covariance_rows=covariance_rows, seed=seed)
    for i in range(offsets.shape[0]):
        if not judged[i].any():
            continue
        low = table.low_rank(i) if candidates[-1] < 1 else None  # one eigenproblem for every candidate
        for a in candidates:
            best = table.misfit(i, shrinkage=a, low_rank=low).best(keep=labels[i])
            agree[a] += int(np.array_equal(best, labels[i]))
    chosen = max(candidates, key=lambda a: (agree[a], a))
    return chosen, agree


def misfit_offsets(shapes: torch.Tensor, coordinates: int, seed: int) -> np.ndarray:
    """[d2, d3, k] expression offsets (each shape minus its identity's mean over all expressions,
    a labelling-invariant reference) on a fixed random subset of k <= ``coordinates`` coordinates
    of ``shapes`` [d2, d3, d1] (complete: estimates in the unknown slots)."""
    shapes = shapes.detach()
    d1 = shapes.shape[2]
    if d1 > coordinates:  # the subset first: a float64 copy of the whole tensor would be 2-4 copies of the data
        cols = np.sort(np.random.default_rng(seed).choice(d1, coordinates, replace=False))
        shapes = shapes[:, :, torch.from_numpy(cols).to(shapes.device)]
    X = shapes.cpu().double().numpy()
    return X - X.mean(1, keepdims=True)
