"""Self-validation: seeded folds hide random registered shapes (every identity and expression keeps
one), complete them from the rest, and measure the error against what was hidden; it never reads
the hidden values while completing them. It ranks the estimators and estimates the chosen one's
completion error, with no ground truth.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import torch

from .. import progress
from ..database import FaceDatabase, Slot
from ..streaming import centred_gram, column_blocks
from .estimators import Estimator, apply_weights

log = logging.getLogger(__name__)

# The self-validation's defaults (the settings estimate.validation_* take them; docs/completion.md):
#: folds, each hiding FRACTION of the registered slots: 5 x 5% hides a quarter of them in all
FOLDS = 5
FRACTION = 0.05
#: an interaction must beat the additive fit's validated error by this share to be chosen
MARGIN = 0.05
#: a slot's prediction keeps at least this many registered shapes of its identity and of its expression
MIN_KEPT = 2
#: the predictions come from this many folds (at least d3), not one solve per shape: an estimator
#: solve costs about as much for a fold as for one shape (Surrey 50 x 7, interaction(1, 6): 175 ms
#: for one shape, 218 ms for 43), so 10 solves replace 315 (docs/audit.md);
#: fold_predictions' folds, which the audit and the per-shape error estimates use
PREDICTION_FOLDS = 10
#: what the self-validation can rank estimators by (SelfValidator.score)
VALIDATION_SCORES = ("typical", "rms")


#: the missing slots are *structured* when at least this share of them forms one block: identities
#: that all lack the same two or more expressions (a database joined from one with fewer
#: expressions, as BU-3DFE with Bosphorus); the folds then hide such blocks
#: (:func:`missing_block`; measured in docs/completion.md)
BLOCK_SHARE = 0.5


def missing_block(registered: torch.Tensor) -> Optional[torch.Tensor]:
    """bool [d3] the expressions a group of identities all lack, when those identities' missing
    slots are at least :data:`BLOCK_SHARE` of all missing slots (at least two identities, two
    expressions); else None. Random holes seldom repeat one identity's exact set of two or more."""
    unknown = ~registered.to(torch.bool)
    total = int(unknown.sum())
    if total == 0:
        return None
    patterns: Dict[Tuple[bool, ...], int] = {}
    for row in unknown.tolist():
        if sum(row) >= 2:
            patterns[tuple(row)] = patterns.get(tuple(row), 0) + 1
    if not patterns:
        return None
    pattern, count = max(patterns.items(), key=lambda kv: (kv[1] * sum(kv[0]), kv[0]))
    if count < 2 or count * sum(pattern) < BLOCK_SHARE * total:
        return None
    return torch.tensor(pattern)


def validation_folds(registered: torch.Tensor, folds: int = FOLDS, fraction: float = FRACTION, seed: int = 0,
                     holes: str = "auto") -> List[torch.Tensor]:
    """Seeded folds of registered slots to hide (bool [d2, d3] each).

    Each fold hides about ``fraction`` of all slots (at least one), drawn so that every identity
    and expression keeps a registered shape; folds are disjoint while slots remain. The hidden
    shapes resemble the real holes: random slots, or, where the missing slots are structured
    (:func:`missing_block`; ``holes="auto"``), the block's expressions in whole identities that show
    them, so the validated error is that of completing such a block (``holes="random"``: never).
    """
    registered = registered.to(torch.bool)
    return _folds(registered, missing_block(registered) if holes == "auto" else None, folds, fraction, seed)


def _folds(registered: torch.Tensor, block: Optional[torch.Tensor], folds: int, fraction: float, seed: int
           ) -> List[torch.Tensor]:
    """:func:`validation_folds` given the block (bool [d3], or None: random slots)."""
    d2, d3 = registered.shape
    gen = torch.Generator().manual_seed(seed)
    if block is None:
        pool = [tuple(x) for x in registered.nonzero().tolist()]
        units = [[pool[k]] for k in torch.randperm(len(pool), generator=gen).tolist()]
        return _disjoint_folds(registered, units, folds, max(1, int(round(fraction * d2 * d3))))
    width = int(block.sum())
    columns = block.nonzero().squeeze(1).tolist()
    # identities that show every block expression and something besides (an identity keeps a shape)
    units = [[(i, e) for e in columns] for i in torch.randperm(d2, generator=gen).tolist()
             if bool(registered[i, block].all()) and int(registered[i].sum()) > width]
    return _disjoint_folds(registered, units, folds, max(1, int(round(fraction * d2 * d3 / width))) * width)


def _disjoint_folds(registered: torch.Tensor, units: List[List[Slot]], folds: int, size: int) -> List[torch.Tensor]:
    """Up to ``folds`` masks, each hiding whole units (lists of registered slots, in the order
    given) until at least ``size`` slots are hidden; a unit is skipped where hiding it would leave an
    identity or expression without a registered shape, or where an earlier fold hid it."""
    out, used = [], set()
    for _ in range(folds):
        hide = torch.zeros_like(registered)
        rows, cols = registered.sum(1).tolist(), registered.sum(0).tolist()  # registered shapes kept
        hidden = 0
        for k, unit in enumerate(units):
            if hidden >= size:
                break
            if k in used or any(rows[i] <= sum(1 for j, _ in unit if j == i) for i, _ in unit) \
                    or any(cols[e] <= sum(1 for _, f in unit if f == e) for _, e in unit):
                continue
            for i, e in unit:
                hide[i, e] = True
                rows[i] -= 1
                cols[e] -= 1
            hidden += len(unit)
            used.add(k)
        if not hidden:
            break
        out.append(hide)
    return out


#: above this many slots self-validation runs on a seeded subset of about this many shapes (whole
#: identities): what it decides (two ranks) needs a few thousand shapes, and its EM is cubic in the
#: database size (docs/scale.md)
VALIDATION_MAX_SHAPES = 2500


def validation_identities(registered: torch.Tensor, max_shapes: int = VALIDATION_MAX_SHAPES, seed: int = 0
                          ) -> Optional[torch.Tensor]:
    """The identities self-validation runs on: None (all) when the database has at most
    ``max_shapes`` slots; otherwise a seeded random subset of max(3, max_shapes // d3) identities
    (sorted), grown until every expression has a registered shape in it.

    Why a subset: the validation's EM costs O(|hidden + missing| N_obs^2) per fold, rank and
    iteration, cubic in N = d2 d3, while what it decides (two ranks) needs a few thousand shapes,
    not all of them; the chosen ranks then apply to the whole database (docs/scale.md).
    """
    registered = registered.to(torch.bool)
    d2, d3 = registered.shape
    if d2 * d3 <= max_shapes or d2 <= 3:
        return None
    size = max(3, max_shapes // d3)
    # its own stream (offset from the folds' seed), so the subset does not follow the fold draws
    order = torch.randperm(d2, generator=torch.Generator().manual_seed(seed + 65537)).tolist()
    chosen = order[:size]
    covered = registered[chosen].any(0)
    for i in order[size:]:
        if covered.all():
            break
        if (registered[i] & ~covered).any():
            chosen.append(i)
            covered |= registered[i]
    return torch.tensor(sorted(chosen), dtype=torch.long)


def rank_grid(d2: int, d3: int, max_rank: int = 24) -> Tuple[List[int], List[int]]:
    """The interaction ranks self-validation searches: r2 on a doubling grid up to ``max_rank``
    (and d2 - 1), r3 = 1 .. d3 - 1."""
    grid2 = sorted({r for r in [1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64] if r < d2 - 1 and r <= max_rank} | {d2 - 1})
    return grid2, list(range(1, d3))



#: the share of hidden shapes, best predicted first, whose errors make the typical error
TYPICAL_SHARE = 0.75


@dataclass
class ValidationReport:
    """What self-validation measured."""

    chosen: Estimator
    estimated_median_error: float  # mm, median per-vertex error of the chosen estimator on hidden shapes
    estimated_mean_error: float
    scores: Dict[str, float] = field(default_factory=dict)  # per candidate: its score (mm, SelfValidator.score)
    folds: int = 0
    hidden_per_fold: float = 0.0
    identities: int = 0  # identities it ran on (0: all of them)
    score: str = "typical"  # what the candidates were ranked by
    additive_median_error: float = float("nan")  # mm, the additive fit's, where an interaction scored best
    block_folds: bool = False  # the folds hid blocks like the database's structured holes (missing_block)

    def as_dict(self) -> dict:
        return {"chosen": str(self.chosen), "estimated_median_error_mm": self.estimated_median_error,
                "estimated_mean_error_mm": self.estimated_mean_error, "candidate_score_mm": self.scores,
                "folds": self.folds, "hidden_per_fold": self.hidden_per_fold,
                "identities_validated": self.identities or "all", "score": self.score,
                "additive_median_error_mm": self.additive_median_error, "block_folds": self.block_folds}


class SelfValidator:
    """k-fold hide-and-complete validation of linear estimators on one database."""

    def __init__(self, db: FaceDatabase, folds: int = FOLDS, fraction: float = FRACTION, seed: int = 0,
                 margin: float = MARGIN, identities: Optional[torch.Tensor] = None, score: str = VALIDATION_SCORES[0],
                 holes: str = "auto"):
        """``identities``: long [S] the identities to validate on (all their expressions), e.g. a
        subset of a large database (:func:`validation_identities`); default all. Slots (i, e)
        in ``hide`` masks, ``registered`` and ``obs_index`` are then positions in that subset.
        ``score``: what estimators are ranked by, ``"typical"`` or ``"rms"`` (:meth:`score`).
        ``holes``: what the folds hide, :func:`validation_folds`' (``"random"``: the random
        holes of earlier versions, for comparisons)."""
        if score not in VALIDATION_SCORES:
            raise ValueError(f"self-validation score must be one of {VALIDATION_SCORES}, got {score!r}")
        self.db = db
        self.margin = margin
        self.score_name = score
        d2, d3, n, _ = db.shapes.shape
        self.n = n
        self.identities = (torch.arange(d2) if identities is None
                           else torch.as_tensor(identities, dtype=torch.long).reshape(-1))
        self.registered = db.registered[self.identities]
        slots = self.registered.nonzero()
        # no copy of the data: the shapes stay in db (replace writes there), the Gram matrix is streamed
        self.flat = db.shapes.reshape(d2 * d3, -1)
        self.rows = self.identities[slots[:, 0]] * d3 + slots[:, 1]
        self.mean, self.gram = centred_gram(self.flat, self.rows)  # mean: the offset of every prediction
        self.obs_index = torch.full(tuple(self.registered.shape), -1, dtype=torch.long)
        self.obs_index[self.registered] = torch.arange(slots.shape[0])
        self.block = missing_block(self.registered) if holes == "auto" else None
        self.folds = _folds(self.registered, self.block, folds, fraction, seed)
        self._cache: Dict[Tuple[str, Estimator], float] = {}  # (score name, estimator) -> score
        self._errors: Dict[Estimator, torch.Tensor] = {}  # per-hidden-shape errors

    def _fold_weights(self, est: Estimator, hide: torch.Tensor):
        keep = self.registered & ~hide
        kept_idx = self.obs_index[keep]
        u, Wu = est.unknown_weights(keep, self.gram[kept_idx][:, kept_idx])
        position = torch.full((keep.numel(),), -1, dtype=torch.long)
        position[u] = torch.arange(u.numel())
        return Wu[position[hide.reshape(-1).nonzero().squeeze(1)]], kept_idx, self.obs_index[hide]

    def hidden_errors(self, est: Estimator) -> torch.Tensor:
        """[H] float64 each hidden shape's RMS per-vertex error (mm) under ``est``, fold by fold,
        from Gram blocks: |W x_kept - x_hidden|^2 = W G_kk W' - 2 W G_kh + G_hh, no coordinates."""
        if est in self._errors:
            return self._errors[est]
        per = []
        for hide in self.folds:
            Wh, kept_idx, hid_idx = self._fold_weights(est, hide)
            Gkk = self.gram[kept_idx][:, kept_idx]
            Gkh = self.gram[kept_idx][:, hid_idx]
            sq = torch.einsum("ha,ab,hb->h", Wh, Gkk, Wh) - 2 * torch.einsum("ha,ah->h", Wh, Gkh) \
                + torch.diagonal(self.gram)[hid_idx]
            per.append((sq.clamp_min(0) / self.n).sqrt())
        errors = torch.cat(per) if per else torch.zeros(0, dtype=torch.float64)
        self._errors[est] = errors
        return errors

    def rms_error(self, est: Estimator) -> float:
        """Root-mean-square per-vertex error (mm) over all hidden shapes."""
        errors = self.hidden_errors(est)
        return math.sqrt(float((errors ** 2).mean())) if errors.numel() else 0.0

    def typical_error(self, est: Estimator) -> float:
        """Mean RMS per-vertex error (mm) of the three quarters of hidden shapes ``est`` predicts
        best: the typical shape's error, without the quarter that decides an RMS (below)."""
        errors = self.hidden_errors(est).sort().values
        keep = max(1, math.ceil(TYPICAL_SHARE * errors.numel()))
        return float(errors[:keep].mean()) if errors.numel() else 0.0

    def score(self, est: Estimator, score: Optional[str] = None) -> float:
        """What :meth:`choose` ranks by (mm): :meth:`typical_error` (``score="typical"``) or
        :meth:`rms_error` (``"rms"``). A few shapes that every estimator predicts badly (an
        unusual face, an idiosyncratic expression) dominate an RMS and hide an interaction's gain on
        the others: Surrey-model 20 x 17, harder variant, 25% missing, seeds 1-3, the RMS chose ranks
        at 0.99 / 1.68 / 1.87 mm, the typical error 0.70 / 0.79 / 0.68 (the best rank: 0.70 / 0.79 /
        0.68). The RMS is for stages that compare *every* shape with its prediction.
        ``score``: the validator's own (``score=`` at construction) by default."""
        name = score or self.score_name
        if (name, est) not in self._cache:
            self._cache[name, est] = self.rms_error(est) if name == "rms" else self.typical_error(est)
        return self._cache[name, est]

    def centred(self, positions: torch.Tensor) -> torch.Tensor:
        """[R, d1] float64 registered shapes number ``positions`` (long [R], registered order) minus ``mean``."""
        return self.flat[self.rows[positions]].to(torch.float64) - self.mean

    def replace(self, i: int, e: int, shape: torch.Tensor) -> None:
        """Put ``shape`` [n, 3] into registered slot (i, e) of the validator's database (in place)
        and its row and column of the Gram matrix, O(N d1) instead of a new O(N^2 d1) Gram matrix.
        The offset ``mean`` is kept; the estimators are shift-equivariant (their weights sum to one
        per slot), so the predictions equal those of a validator built afresh (tested)."""
        position = (self.identities == i).nonzero()
        r = int(self.obs_index[int(position[0, 0]), e]) if position.numel() else -1
        if r < 0:
            raise ValueError(f"slot ({i}, {e}) is not a registered slot of this validator")
        row_index = int(self.rows[r])
        self.flat[row_index] = shape.reshape(-1).to(self.flat.dtype)
        x = self.flat[row_index].to(torch.float64) - self.mean
        row = torch.zeros(self.rows.numel(), dtype=torch.float64)
        for cols in column_blocks(self.rows.numel(), self.flat.shape[1]):
            row += (self.flat[self.rows, cols].to(torch.float64) - self.mean[cols]) @ x[cols]
        self.gram[r, :] = row
        self.gram[:, r] = row
        self._cache.clear()
        self._errors.clear()

    def predict_hidden(self, est: Estimator, hide: torch.Tensor) -> torch.Tensor:
        """[H, d1] float64 the registered shapes in ``hide`` (bool [d2, d3], slot order) completed by
        ``est`` from the other registered shapes, centred by ``mean`` (add it for coordinates)."""
        Wh, kept_idx, _ = self._fold_weights(est, hide)
        return apply_weights(Wh, self.flat, self.rows[kept_idx],
                             torch.empty(Wh.shape[0], self.flat.shape[1], dtype=torch.float64), self.mean)

    def vertex_errors(self, est: Estimator) -> torch.Tensor:
        """Per-vertex distances (mm) of all hidden shapes completed by ``est`` [H, n]."""
        out = []
        for hide in self.folds:
            pred = self.predict_hidden(est, hide)
            out.append((pred - self.centred(self.obs_index[hide])).view(pred.shape[0], -1, 3).norm(dim=-1))
        return torch.cat(out) if out else torch.zeros(0, self.n)

    def choose(self, candidates: Optional[Sequence[Estimator]] = None, max_rank: int = 24,
               score: Optional[str] = None, guard: bool = True) -> ValidationReport:
        """Pick the estimator with the lowest validated :meth:`score` (``score``: which one; the
        validator's own by default; a second choice by another score reuses the folds' errors).

        Without explicit candidates: the additive fit, then a coordinate search over interaction
        ranks (r3 = 1..d3-1, r2 on a doubling grid up to ``max_rank``), stopping along a direction
        once the validated error rises. ``guard``: the completion's choice; the interaction found
        is kept only if its validated per-vertex median beats the additive fit's too (stages that
        compare every shape with its prediction choose by the score alone: ``guard=False``).
        """
        name = score or self.score_name
        if name not in VALIDATION_SCORES:
            raise ValueError(f"self-validation score must be one of {VALIDATION_SCORES}, got {name!r}")
        if not self.folds:
            est = Estimator("additive")
            return ValidationReport(est, float("nan"), float("nan"), {}, 0, 0.0, score=name)
        additive = Estimator("interaction", (0, 0))
        additive_median = float("nan")
        if candidates is None:
            best = self._search(max_rank, name)
            dist = self.vertex_errors(best)
            if guard and best != additive:
                # the guard: what a user is judged by is the per-vertex error, and a score over
                # whole shapes (either) can prefer an interaction that is worse there
                additive_errors = self.vertex_errors(additive)
                additive_median = float(additive_errors.median())
                if float(dist.median()) > additive_median:
                    log.info("self-validation: %s scored best (%s error) but its per-vertex median %.3f mm is "
                             "above the additive fit's %.3f mm; kept the additive fit", best, name,
                             float(dist.median()), additive_median)
                    best, dist = additive, additive_errors
        else:
            best = min(candidates, key=lambda est: self.score(est, name))
            dist = self.vertex_errors(best)
        scores = {str(k): v for (n, k), v in sorted(self._cache.items(), key=lambda kv: kv[1]) if n == name}
        subset = self.identities.numel() < self.db.num_identities
        if subset and best.kind == "interaction" and best.ranks[0] >= self.identities.numel() - 1:
            best = Estimator("interaction", (self.db.num_identities - 1,) + tuple(best.ranks[1:]))  # full mode
        return ValidationReport(best, float(dist.median()), float(dist.mean()), scores, len(self.folds),
                                sum(int(f.sum()) for f in self.folds) / len(self.folds),
                                self.identities.numel() if subset else 0, name, additive_median,
                                self.block is not None)

    def identifiable_core(self) -> int:
        """Interaction ranks (r2, r3) with r2 r3 below this are offered: per coordinate the rank-(r2,
        r3) interaction has an r2 x r3 core, which the fold with the fewest kept shapes determines
        only if it has more interaction residuals than that (its kept shapes less the additive fit's
        d2 + d3 - 1 parameters). At or above it the hidden shapes are not determined: on Surrey 12 x 6
        (10% missing) the ranks (11, 5) and (11, 4) validated at 7e5 and 2e5 mm."""
        d2, d3 = self.registered.shape
        kept = min(int((self.registered & ~hide).sum()) for hide in self.folds)
        return kept - (d2 + d3 - 1)

    def _search(self, max_rank: int, score: str) -> Estimator:
        """Additive fit, then the two edges of the rank grid (full identity mode with r3 = 1..d3-1,
        full expression mode with r2 on a doubling grid), then a local coordinate search around
        the best of those."""
        d2, d3 = self.registered.shape
        grid2, grid3 = rank_grid(d2, d3, max_rank)
        best = Estimator("interaction", (0, 0))
        best_err = self.score(best, score)
        if d2 < 2 or d3 < 2:
            return best
        limit = self.identifiable_core()

        def determined(a, b):
            return grid2[a] * grid3[b] < limit

        edge = [(len(grid2) - 1, b) for b in range(len(grid3))] + [(a, len(grid3) - 1) for a in range(len(grid2))]
        edge = [ab for ab in edge if determined(*ab)]
        if not edge:
            return best
        n_obs = self.rows.numel()
        flops = 10.0 * len(self.folds) * len(edge) * (0.1 * n_obs) * n_obs ** 2
        scored = {(a, b): self.score(Estimator("interaction", (grid2[a], grid3[b])), score)
                  for a, b in progress.bar(edge, desc="self-validation", unit="ranks", flops=flops)}
        (a, b), err = min(scored.items(), key=lambda kv: kv[1])
        improved = True
        while improved:
            improved = False
            for da, db_ in ((-1, 0), (0, -1), (-1, -1), (1, 0), (0, 1)):
                na, nb = a + da, b + db_
                if 0 <= na < len(grid2) and 0 <= nb < len(grid3) and determined(na, nb):
                    e = self.score(Estimator("interaction", (grid2[na], grid3[nb])), score)
                    if e < err - 1e-9:
                        a, b, err, improved = na, nb, e, True
                        break
        # The interaction must clear a margin over the additive fit: with few folds the validated
        # errors are noisy, and the simpler model is the safer choice on a near tie.
        return Estimator("interaction", (grid2[a], grid3[b])) if err < (1 - self.margin) * best_err else best


def predict_slot(validator: "SelfValidator", estimator, slot: Slot, suspects: Tuple[Slot, ...] = ()
                 ) -> torch.Tensor:
    """[n, 3] the slot predicted from the other registered shapes but the ``suspects``."""
    hide = torch.zeros_like(validator.registered)
    for s in suspects:
        hide[s] = True
    hide[slot] = True
    row = int(hide[:slot[0]].sum() + hide[slot[0], :slot[1]].sum())  # the slot's row among the hidden
    return (validator.predict_hidden(estimator, hide)[row] + validator.mean).view(-1, 3)


def fold_predictions(validator: SelfValidator, estimator: Estimator, slots: List[Slot], left_out: set
                     ) -> Tuple[torch.Tensor, torch.Tensor]:
    """([N, n, 3] every slot predicted from the other registered shapes but the ``left_out`` ones,
    bool [N] whether its prediction is determined). Fold f predicts the slots with (i + e) mod F = f,
    F = max(:data:`PREDICTION_FOLDS`, d3): no two shapes of one identity in a fold, a tenth of each
    expression.
    A left-out shape stays in where hiding it would leave a line (identity or expression) fewer than
    :data:`MIN_KEPT` registered shapes; a slot whose identity or expression keeps none is not
    determined (a single-shape identity cannot be judged by the others)."""
    registered = validator.registered
    d3 = registered.shape[1]
    folds = max(PREDICTION_FOLDS, d3)
    n = validator.n
    out = torch.zeros(len(slots), n, 3, dtype=torch.float64)
    judged = torch.ones(len(slots), dtype=torch.bool)
    for f in range(folds):
        members = [k for k, s in enumerate(slots) if (s[0] + s[1]) % folds == f]
        if not members:
            continue
        hide = torch.zeros_like(registered)
        for k in members:
            hide[slots[k]] = True
        for i, e in sorted(left_out):
            if not hide[i, e] and int((registered[i] & ~hide[i]).sum()) > MIN_KEPT \
                    and int((registered[:, e] & ~hide[:, e]).sum()) > MIN_KEPT:
                hide[i, e] = True
        row = {tuple(s): r for r, s in enumerate(hide.nonzero().tolist())}  # predict_hidden's row order
        predicted = validator.predict_hidden(estimator, hide)
        for k in members:
            i, e = slots[k]
            out[k] = (predicted[row[(i, e)]] + validator.mean).view(n, 3)
            judged[k] = bool((registered[i] & ~hide[i]).any()) and bool((registered[:, e] & ~hide[:, e]).any())
    return out, judged
