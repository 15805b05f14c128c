"""One relabelling pass and its evidence rules: threshold-accepting relabelling of each identity's
expressions (paper Algorithm 2, rmm-spec section 7), evaluated on the Gram matrix of the centred shapes.

A labelling ``perm`` [d2, d3] says which of identity i's input expressions sits at tensor position
e: position (i, e) holds input slot (i, perm[i, e]). Relabelling moves no geometry, so with the
Gram matrix G of the centred shapes (in input-slot order) the mode covariances of any labelling are

    D2[a, b] = (1/d3) sum_e G[(a, perm[a, e]), (b, perm[b, e])],
    D3[e, f] = (1/d2) sum_a G[(a, perm[a, e]), (a, perm[a, f])].

Changing identity i's labelling changes only row/column i of D2 (its diagonal is invariant) and
identity i's own term of D3, so one candidate costs O(d2 d3 + d2^2 + d3^3): a determinant-lemma
update of D2 and a [d3, d3] Cholesky factorisation (:class:`IdentityEnergy`), instead of the
original's O(d1 N (d2 + d3)).

The search runs in numpy: a candidate touches only matrices of size d2 and d3, where numpy's
per-call overhead (about 1 us) is several times lower than torch's, and candidates are evaluated
one after another.

**Evidence rule** (not in the paper or the original): an identity's labelling is changed only when
the E_C gain of the best permutation found exceeds ``margin`` = ``margin_factor`` x the median
|E_C change| that a random neighbour move causes on the identities' current labellings, a scale
measured on the data in every pass. A mislabelled identity gains about what a label error costs a
correct one; a correct identity gains nothing or, on small noisy databases, a fraction of it. With
too few identities to estimate that scale (:data:`MIN_IDENTITIES`) the pass changes nothing and says so.

**Misfit rule** (not in the paper): at small sizes E_C alone moves correctly labelled identities
(Surrey-model 12x6, expressions varying per identity in space: 12 of 27 correct identities moved,
some onto labellings whose shapes fit the others' expressions *worse*). So at the end of a pass
every change must also lower the expression misfit of the inputs it moves
(:class:`~.misfit.ExpressionMisfit`: the weighted mean squared distance of their expression
offsets to the per-coordinate median of the other identities' offsets at each position, the others
at their final labels; a Mahalanobis distance where identities perform expressions their own way,
:data:`~.misfit.MISFIT_SHRINKAGE`) by at least ``misfit_drop`` of its value; a change that does not is undone and reported
(``PassReport.left_alone``): E_C prefers it, but the identity's shapes give no independent sign of
a label error. Then, in rounds until none moves, each identity is offered its least-misfit labelling
(an assignment problem), taken where it clears the misfit rule and E_C's evidence rule against the
pass's start, or where its misfit drop reaches :data:`MISFIT_OVERRIDE` whatever E_C says
(:data:`MISFIT_CANDIDATES`, ``PassReport.misfit_moves``): where E_C's own search lands on a
wrong labelling of a mislabelled identity, or a group move relabels most identities at once, the
misfit's labelling is more often right (harder variant, 20x6, seeds 1-3: 6 -> 13 of 15 restored).

**Missing inputs** have no data that could tell their label. By default
(:class:`ConsistentIdentityEnergy`) each candidate's missing inputs stand for the shapes predicted
from the identity's registered inputs *in that candidate's positions* (the completion's additive +
interaction model, the other identities held fixed), so the stand-ins never carry the old labels. A
change that puts missing inputs at other positions than the input labels do needs a further
:data:`MISSING_MARGIN_FACTOR` of the scale (charged against the input labels, so an identity moved by an
early pass can move on or back without paying it twice), and it must also lower the least-squares
residual of the identity's registered shapes about that prediction: E_C alone barely tells a missing
input from a registered one at a similar position, because a misplaced shape's error lies along the
expression mode, which the log-determinant charges little. For the same reason E_C's gain is no
evidence for the least-misfit labelling of an identity with missing inputs where it moves them
(:data:`MISSING_BY_RESIDUAL`): the stand-ins, the most compact shapes a position can hold, make E_C
favour labellings that leave the identity's most idiosyncratic positions to them, so there the
misfit's drop and a lower residual decide.

**One relabelling shared by every identity** changes none of these energies, so a pass ends in the
input labels up to one (:func:`anchor_to_inputs`): of those equivalent labellings it keeps the one
that leaves the most inputs at their input labels, and each identity's missing inputs in a fixed
order over the positions they hold (:func:`settle_missing`).
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ..energies.compactness import DELTA
from ..settings import check_values
from .energy import ConsistentIdentityEnergy, IdentityEnergy, virtual_shapes
from .misfit import (COVARIANCE_ROWS, MISFIT_COORDINATES, MISFIT_SHRINKAGE, MisfitTable, choose_shrinkage,
                     misfit_offsets)
from .search import neighbour, assignment_candidates, group_moves, threshold_accepting
from .settings import RelabelSettings

log = logging.getLogger(__name__)

# The evidence rules' internal constants (measured in docs/relabelling.md).
#: fewest identities for which relabelling is attempted: below it the data's scale of a label error
#: (the median |E_C change| of random neighbour moves) cannot be told from sampling noise
MIN_IDENTITIES = 5
#: the further margin, in the same scale, for a labelling that puts missing inputs at other positions
#: than the input labels do
MISSING_MARGIN_FACTOR = 0.1
#: delta's floor as a share of the mean squared norm of the centred shapes: with mm coordinates
#: (mean 2-3e5 on Surrey-model sets) delta = 0.01 alone left E_C to the performance noise in the
#: smallest eigenvalues (30x17 at 100% permuted: 0.90 restored without the floor, 1.00 with it)
RELATIVE_DELTA = 1e-3
#: sweeps of assignment-problem moves before threshold accepting (until none moves), and the most
#: rounds of least-misfit labellings at the end of a pass
SWEEPS = 10
#: what a missing input stands for: "consistent" (the prediction refitted for each candidate;
#: ConsistentIdentityEnergy) or "additive" (the additive prediction fitted once to the current labels)
STAND_INS = "consistent"
#: end each pass with group moves (two positions exchanged in a whole group of identities at once)
GROUP_MOVES = True
#: offer each identity its least-misfit labelling at the end of a pass
MISFIT_CANDIDATES = True
#: a least-misfit labelling that moves missing inputs stands on the misfit's drop and a lower residual
#: of the registered shapes alone, without E_C's gain (Surrey 20x6 harder, seed 1: 4 -> 5 of 5 restored)
MISSING_BY_RESIDUAL = True
#: a least-misfit labelling whose misfit drop reaches this stands without E_C's gain (0: never):
#: Surrey 20x6 harder, held-out seed 6, E_C kept wrong labels whose true labelling dropped the misfit by 0.67
MISFIT_OVERRIDE = 0.5


@dataclass
class IdentityChange:
    """What one pass did to one identity: ``before``/``after`` input expression per position,
    E_C before and after (``gain`` = before - after), and
    whether it changed. For a changed identity both energies are measured at the end of the pass,
    with every other identity at its final labels, so ``gain`` is the whole pass's gain for it."""

    identity: int
    before: List[int]
    after: List[int]
    energy_before: float
    energy_found: float
    margin: float
    accepted: bool
    evaluations: int

    @property
    def gain(self) -> float:
        return self.energy_before - self.energy_found


@dataclass
class PassReport:
    """One relabelling pass: the labelling after it, per-identity records, cost figures."""

    permutation: torch.Tensor  # long [d2, d3]
    changes: List[IdentityChange] = field(default_factory=list)
    tau0: float = 0.0
    margin: float = 0.0
    missing_margin: float = 0.0
    scale: float = 0.0  # median |dE| of one random neighbour move: the data's scale of a label error
    evaluations: int = 0
    seconds: float = 0.0
    skipped: str = ""
    acceptance_rate: float = 0.0  # threshold accepting: accepted / proposed moves
    group_moves: list = field(default_factory=list)  # (position a, position b, identities moved)
    undone: List[int] = field(default_factory=list)  # changes undone at the end (no gain left against the start)
    # changes E_C preferred that the misfit rule undid: (identity, relative misfit drop)
    left_alone: List[tuple] = field(default_factory=list)
    misfit_drop: float = 0.0  # the rule's threshold in this pass (0: not applied)
    misfit_moves: List[int] = field(default_factory=list)  # identities given their least-misfit labelling
    misfit_shrinkage: float = 1.0  # the misfit's shrinkage in this pass
    # per shrinkage candidate: identities whose least-misfit labelling was their start labelling
    misfit_agreement: Dict[float, int] = field(default_factory=dict)

    @property
    def changed(self) -> List[int]:
        return [c.identity for c in self.changes if c.accepted]

    @property
    def seconds_per_candidate(self) -> float:
        return self.seconds / max(self.evaluations, 1)

    def as_dict(self, names: Sequence[str]) -> dict:
        """The pass for metrics.json, identities by ``names`` [d2]: what changed (input expression
        per position before and after, E_C gain), what E_C preferred that the misfit rule left alone
        (the misfit's drop), the identities given their least-misfit labelling, and the misfit's
        shrinkage with, per candidate, how many identities it left at their labels."""
        return {"skipped": self.skipped, "margin": self.margin, "missing_margin": self.missing_margin,
                "candidates": self.evaluations, "seconds": self.seconds,
                "changed": {names[c.identity]: {"before": c.before, "after": c.after, "E_C_gain": c.gain}
                            for c in self.changes if c.accepted},
                "left_alone": {names[i]: drop for i, drop in self.left_alone},
                "least_misfit_labelling": [names[i] for i in self.misfit_moves],
                "misfit_shrinkage": self.misfit_shrinkage,
                "misfit_agreement": {str(a): n for a, n in self.misfit_agreement.items()}}

    def lines(self, index: int, names: Sequence[str]) -> List[str]:
        """What pass ``index`` (1-based) did, for the log."""
        if self.skipped:
            return []
        changed = self.changed
        out = [f"relabelling pass {index}: {len(changed)} identities relabelled "
               f"({', '.join(names[i] for i in changed[:8])}{'…' if len(changed) > 8 else ''}), {self.evaluations} "
               f"candidates in {self.seconds:.2f} s ({1e6 * self.seconds_per_candidate:.1f} us each), margin "
               f"{self.margin:.3g}"]
        if self.left_alone:
            held = ", ".join(f"{names[i]} ({drop:.2f})" for i, drop in self.left_alone[:8])
            out.append(f"relabelling pass {index}: E_C prefers other labels for {len(self.left_alone)} identities, "
                       f"but their shapes fit the other identities' expressions hardly better (misfit drop below "
                       f"{self.misfit_drop:.2f}: {held}{'…' if len(self.left_alone) > 8 else ''}); E_C cannot "
                       f"tell at this size, labels left alone")
        if self.misfit_moves:
            out.append(f"relabelling pass {index}: {len(self.misfit_moves)} identities took their least-misfit "
                       f"labelling ({', '.join(names[i] for i in self.misfit_moves[:8])})")
        return out

    def scalars(self, index: int) -> List[Tuple[str, float, int]]:
        """(tag, value, step) of pass ``index`` for the logger."""
        if self.skipped:
            return []
        return [("relabel/identities_changed", len(self.changed), index),
                ("relabel/identities_left_alone", len(self.left_alone), index),
                ("relabel/acceptance_rate", self.acceptance_rate, index),
                ("relabel/initial_threshold", self.tau0, index), ("relabel/margin", self.margin, index)]


def relabel_pass(gram: torch.Tensor, perm: torch.Tensor, d2: int, d3: int, seed: int,
                 settings: Optional[RelabelSettings] = None,
                 registered: Optional[torch.Tensor] = None, interaction_rank=(0, 0),
                 pinned: Optional[torch.Tensor] = None, shapes: Optional[torch.Tensor] = None,
                 delta: float = DELTA) -> PassReport:
    """One pass over all identities in a fresh seeded random order (each sees the labelling as
    updated by those before it).

    Args:
        gram: centred Gram matrix [N, N] of the complete current tensor, input-slot order.
        perm: current labelling long [d2, d3].
        registered: bool [d2, d3] in input order (None: all); the other inputs' shapes are
            estimates, which the energies replace by stand-ins (see :data:`STAND_INS`).
        interaction_rank: (r2, r3) of the completion's interaction term, used by the consistent
            stand-ins ((0, 0): additive).
        pinned: bool [d2, d3] in input order (None: none): inputs that keep their input position,
            e.g. corrupt slots, whose scan is evidence of their label that E_C (which sees only a
            stand-in there) cannot weigh.
        shapes: [d2, d3, d1] the complete current tensor in input order (the shapes behind
            ``gram``), for the misfit rule (None: the rule is not applied).
    Returns a :class:`PassReport`; ``permutation`` is the new labelling. The steps, in order, are
    :class:`_Pass`'s methods (the evidence rules: the module docstring).
    """
    settings = settings or RelabelSettings()
    check_values(settings, "relabelling")
    t0 = time.perf_counter()
    report = PassReport(perm.clone())
    if d3 < 2:
        report.skipped = "a single expression has nothing to relabel"
        return report
    if d2 < MIN_IDENTITIES:
        report.skipped = (f"{d2} identities are too few to tell a label error from sampling noise "
                          f"(relabelling needs at least {MIN_IDENTITIES})")
        return report
    search = _Pass(gram, perm, seed, settings, registered, interaction_rank, pinned, delta, report)
    search.measure_scale()
    search.sweeps()
    search.threshold_accepting()
    if GROUP_MOVES:  # only identities with no missing (or pinned) input take part
        search.current, report.group_moves, n_eval = group_moves(search.G4, search.current,
                                                                 search.has_data & ~search.pinned, search.delta,
                                                                 search.margin)
        search.evaluations += n_eval
    search.undo_unsupported()
    if shapes is not None and settings.misfit_drop > 0:
        search.misfit_rules(shapes)
    search.finish()
    report.seconds = time.perf_counter() - t0
    return report


class _Pass:
    """One pass's state (the labelling ``current`` [d2, d3] as it goes, the start, the data's label-error
    scale and margins) and its steps, in the order :func:`relabel_pass` runs them."""

    def __init__(self, gram, perm, seed, settings, registered, interaction_rank, pinned, delta, report):
        self.G = gram.detach().cpu().double().numpy()
        d2, d3 = perm.shape
        self.d2, self.d3 = d2, d3
        self.G4 = self.G.reshape(d2, d3, d2, d3)
        self.delta = delta + RELATIVE_DELTA * float(np.trace(self.G)) / (d2 * d3)
        self.current = perm.cpu().numpy().astype(np.int64).copy()
        self.start = self.current.copy()
        self.has_data = np.ones((d2, d3), bool) if registered is None else registered.cpu().numpy().astype(bool)
        self.pinned = np.zeros((d2, d3), bool) if pinned is None else pinned.cpu().numpy().astype(bool)
        self.pins = [np.flatnonzero(row) for row in self.pinned]  # input u pinned: position u holds input u
        self.settings, self.interaction_rank, self.seed, self.report = settings, interaction_rank, seed, report
        self.device = perm.device
        self.rng = np.random.default_rng(seed)
        self.evaluations, self.stats = 0, {}
        self.margin = self.missing_margin = self.tau0 = 0.0

    # ------------------------------------------------------------------ energies and evidence rules
    def energy(self, i: int):
        """E_C as a function of identity i's labelling, the others at their current labels."""
        missing = ~self.has_data[i]
        if not missing.any():
            return IdentityEnergy(self.G4, self.current, i, self.delta)
        if STAND_INS == "consistent":
            return ConsistentIdentityEnergy(self.G, self.current, i, self.delta, missing, self.interaction_rank)
        return IdentityEnergy(self.G4, self.current, i, self.delta, missing,
                              virtual_shapes(self.G, self.current, self.has_data, i))

    def evidence(self, i: int, sigma: np.ndarray) -> float:
        """The extra E_C gain labelling ``sigma`` of identity i must show for putting missing inputs at
        other positions than the input labels do: ``missing_margin`` or nothing."""
        missing = ~self.has_data[i]
        return self.missing_margin if missing.any() and not np.array_equal(missing[sigma], missing) else 0.0

    def supported(self, i, f, base, cand, e_base, e_cand) -> bool:
        """The evidence rule: ``cand`` replaces identity i's labelling ``base`` when it lowers E_C +
        evidence by more than ``margin`` and keeps the pinned inputs in place. The missing inputs'
        evidence is charged against the input labels, not the current ones, so an identity whose missing
        inputs an early pass moved (while others were still mislabelled) can move on or back without
        paying it again. A change that moves missing inputs must also fit identity i's registered
        shapes better."""
        pins = self.pins[i]
        if np.array_equal(cand, base) or not np.array_equal(cand[pins], pins):
            return False
        if not (e_base + self.evidence(i, base)) - (e_cand + self.evidence(i, cand)) > self.margin:
            return False
        missing = ~self.has_data[i]
        if np.array_equal(missing[cand], missing[base]):
            return True
        if STAND_INS == "consistent":
            # E_C barely tells a missing input from a registered one at a similar position (a stand-in
            # fits wherever it goes, and a misplaced shape's error lies along the expression mode,
            # which log-det charges little); least squares does
            return f.residual(cand) < f.residual(base)
        # additive stand-ins: the gain must also hold with the mean shape standing in
        zero = (np.zeros((self.d3, self.d2 * self.d3)), np.zeros((self.d3, self.d3)))
        plain = IdentityEnergy(self.G4, self.current, i, self.delta, missing, zero)
        return (plain(base) + self.evidence(i, base)) - (plain(cand) + self.evidence(i, cand)) > self.margin

    def misfit_move_stands(self, i, f, base, cand, drop) -> bool:
        """The least-misfit labelling ``cand`` (misfit drop ``drop`` against ``base``, at least
        ``misfit_drop``) replaces identity i's labels where E_C's evidence rule supports it; pins always
        hold. Without E_C's gain it stands where it moves missing inputs and their registered shapes'
        residual drops (:data:`MISSING_BY_RESIDUAL`): a stand-in is the most compact shape a position
        can hold, so E_C prefers the labellings that put the stand-ins where the identity's registered
        shapes are most its own (Surrey-model 20x6 harder, seed 1, identity 0: with its true missing
        shapes E_C ranks the true labelling first of 720, with stand-ins 245th); or where the drop
        reaches :data:`MISFIT_OVERRIDE` (moved missing inputs still need the lower residual): at small
        sizes E_C can prefer wrong labels where the misfit is clear (Surrey-model 20x6 harder, seed 6,
        identity 2, fully registered: E_C preferred its wrong input labels by 0.011, 56-113x the
        margin, while its true labelling was its least-misfit one, a drop of 0.67)."""
        if self.supported(i, f, base, cand, f(base), f(cand)):
            return True
        if not np.array_equal(cand[self.pins[i]], self.pins[i]):
            return False
        decides = bool(MISFIT_OVERRIDE) and drop >= MISFIT_OVERRIDE
        missing = ~self.has_data[i]
        if np.array_equal(missing[cand], missing[base]):
            return decides
        # the residual needs the consistent stand-ins' least-squares fit
        if STAND_INS != "consistent" or not f.residual(cand) < f.residual(base):
            return False
        return MISSING_BY_RESIDUAL or decides

    # ------------------------------------------------------------------ the steps of a pass
    def measure_scale(self) -> None:
        """tau_0 as the original (half the sum of |dE| under full random permutations of ~10% of
        identities) and the data's scale of one label error (the median |dE| of random neighbour moves
        on every identity), which sets the margins."""
        d2, d3, rng = self.d2, self.d3, self.rng
        swaps = max(1, int(math.floor(0.1 * d3 + 0.5)))
        tau_ids = rng.choice(d2, size=min(max(int(math.floor(0.1 * d2 + 0.5)), 1), d2), replace=False)
        moves = []
        for i in range(d2):
            f = self.energy(i)
            e0 = f(self.current[i])
            if i in tau_ids:
                self.tau0 += 0.5 * abs(f(rng.permutation(self.current[i])) - e0)
                self.evaluations += 1
            for _ in range(3):
                moves.append(abs(f(neighbour(self.current[i], swaps, rng)) - e0))
            self.evaluations += 4
        scale = float(np.median(moves))
        self.margin = self.settings.margin_factor * scale
        self.missing_margin = MISSING_MARGIN_FACTOR * scale
        report = self.report
        report.tau0, report.margin, report.scale, report.missing_margin = self.tau0, self.margin, scale, self.missing_margin

    def sweeps(self) -> None:
        """Cheap sweeps first: each identity to its best assignment-problem labelling, repeated until
        no identity moves, so that mislabelled identities agree on a consensus before the slow search."""
        for _ in range(SWEEPS):
            moved = False
            for i in self.rng.permutation(self.d2).tolist():
                f = self.energy(i)
                e0 = f(self.current[i])
                cand, e_cand, n_eval = assignment_candidates(f, self.current[i])
                self.evaluations += n_eval + 1
                if self.supported(i, f, self.current[i], cand, e0, e_cand):
                    self.current[i], moved = cand, True
            if not moved:
                break

    def threshold_accepting(self) -> None:
        """Paper Algorithm 2 for every identity, in a random order."""
        current, start = self.current, self.start
        for i in self.rng.permutation(self.d2).tolist():
            f = self.energy(i)
            best, e0, e_best, n_eval = threshold_accepting(f, current[i], self.tau0, self.rng, self.settings,
                                                           self.stats)
            self.evaluations += n_eval
            if self.supported(i, f, current[i], best, e0, e_best):
                current[i] = best
            self.report.changes.append(IdentityChange(i, start[i].tolist(), current[i].tolist(), e0, e_best,
                                                      self.margin, not np.array_equal(current[i], start[i]), n_eval))

    def undo_unsupported(self) -> None:
        """Every change must hold against the start of the pass with the others at their final labels
        (a sweep's or group's move can lose its gain once others moved): undo the weakest that does not,
        one at a time."""
        for _ in range(self.d2):
            weakest = None
            for i in np.flatnonzero((self.current != self.start).any(1)).tolist():
                f = self.energy(i)
                e_start, e_now = f(self.start[i]), f(self.current[i])
                self.evaluations += 2
                if not self.supported(i, f, self.start[i], self.current[i], e_start, e_now):
                    gain = e_start - e_now
                    if weakest is None or gain < weakest[0]:
                        weakest = (gain, i)
            if weakest is None:
                break
            self.current[weakest[1]] = self.start[weakest[1]]
            self.report.undone.append(weakest[1])

    def misfit_rules(self, shapes: torch.Tensor) -> None:
        """The misfit rule (module docstring): undo what E_C changed without the misfit's support, then
        offer each identity its least-misfit labelling in rounds."""
        report, seed = self.report, self.seed
        offsets = misfit_offsets(shapes, MISFIT_COORDINATES, seed)
        report.misfit_drop = self.settings.misfit_drop
        alpha, report.misfit_agreement = choose_shrinkage(offsets, self.has_data, self.start, MISFIT_SHRINKAGE,
                                                          COVARIANCE_ROWS, seed)
        report.misfit_shrinkage = alpha

        def table(labels):
            return MisfitTable(offsets, self.has_data, labels, shrinkage=alpha, covariance_rows=COVARIANCE_ROWS,
                               seed=seed)

        self._undo_without_misfit(table)
        self._least_misfit_rounds(table)

    def _undo_without_misfit(self, table) -> None:
        """A wrong group move can relabel most identities, and the medians would follow it: undo all
        failing changes at once, then again with the medians of what is left, until every change left holds."""
        current, start = self.current, self.start
        for _ in range(self.d2):
            misfits = table(current)
            failing = []
            for i in np.flatnonzero((current != start).any(1)).tolist():
                drop = misfits.misfit(i).drop(start[i], current[i])
                if not drop >= self.settings.misfit_drop:  # nan (nothing to measure) counts as no drop
                    failing.append((i, drop))
            if not failing:
                break
            for i, drop in failing:
                current[i] = start[i]
                self.report.left_alone.append((i, drop))

    def _least_misfit_rounds(self, table) -> None:
        """Rounds until none moves: each restored identity sharpens the medians the others are judged by."""
        current, start, report = self.current, self.start, self.report
        for _ in range(SWEEPS if MISFIT_CANDIDATES else 0):
            moved = False
            misfits = table(current)
            for i in self.rng.permutation(self.d2).tolist():
                misfit = misfits.misfit(i)
                cand = misfit.best(keep=start[i])
                if np.array_equal(cand, current[i]) or not misfit(cand) < misfit(current[i]):
                    continue
                f = self.energy(i)
                self.evaluations += 2
                drop = misfit.drop(start[i], cand)
                if drop >= self.settings.misfit_drop and self.misfit_move_stands(i, f, start[i], cand, drop):
                    current[i], moved = cand, True
                    misfits = table(current)
                    if i not in report.misfit_moves:
                        report.misfit_moves.append(i)
            if not moved:
                break

    def finish(self) -> None:
        """The labelling anchored to the inputs and its missing inputs settled; what the pass did to
        each identity, measured with every other identity at its final labels (sweeps, threshold
        accepting and group moves together)."""
        self.current = settle_missing(anchor_to_inputs(self.current, self.has_data, self.pinned), self.has_data)
        report = self.report
        for change in report.changes:
            i = change.identity
            change.after = self.current[i].tolist()
            change.accepted = change.after != change.before
            if change.accepted:
                f = self.energy(i)
                change.energy_before, change.energy_found = f(self.start[i]), f(self.current[i])
                self.evaluations += 2
        report.acceptance_rate = self.stats.get("accepted", 0) / max(self.stats.get("proposed", 0), 1)
        report.permutation = torch.from_numpy(self.current).to(self.device)
        report.evaluations = self.evaluations


def anchor_to_inputs(labels: np.ndarray, judged: np.ndarray, pinned: Optional[np.ndarray] = None) -> np.ndarray:
    """``labels`` [d2, d3] under the one relabelling of the positions, applied to every identity,
    that leaves the most ``judged`` inputs at their input labels (``pinned`` ones first; ties keep
    the positions). E_C, the misfit and the stand-ins are all blind to such a relabelling, so a pass
    can end in the input labels up to one (Surrey-model 12x6, 25% permuted, seed 5: a group move
    exchanged Exp2 and Exp6 in 7 identities, the others followed, and every identity ended with them
    exchanged: 0 of 3 restored, 9 of 9 correct identities changed); the input labels' majority is
    the only evidence of which one is meant. An assignment problem of size d3. Returns a new array."""
    from scipy.optimize import linear_sum_assignment

    d2, d3 = labels.shape
    weight = judged.astype(float)
    if pinned is not None:
        weight = weight + pinned * float(d2 * d3 + 1)
    rows = np.arange(d2)[:, None]
    score = np.zeros((d3, d3))  # score[u, f]: weight of the inputs u that sit at position f
    np.add.at(score, (labels, np.broadcast_to(np.arange(d3), labels.shape)), weight[rows, labels])
    score += np.eye(d3) * (0.5 / d3)  # a tie keeps the positions (the bonus sums to < 1 input)
    inputs, positions = linear_sum_assignment(score, maximize=True)
    order = np.empty(d3, dtype=np.int64)
    order[inputs] = positions  # position order[u] becomes position u
    return labels[:, order].copy()


def settle_missing(labels: np.ndarray, has_data: np.ndarray) -> np.ndarray:
    """``labels`` [d2, d3] with each identity's missing inputs (``has_data`` False) put in a fixed
    order over the positions they hold: one whose own position is among them keeps it, the others
    fill the rest in ascending order. Inputs without data are interchangeable, every energy and
    rule here is blind to their order, so the searches leave it to floating-point ties (Surrey-model
    50x7, 10% missing, 50% permuted: the same fit run three times in one process gave two orders,
    completion errors against the truth 0.683 / 0.758 / 0.683 mm); this makes it a function of the
    positions alone. Returns a new array."""
    out = labels.copy()
    for i in range(labels.shape[0]):
        positions = np.flatnonzero(~has_data[i][labels[i]])
        if positions.size < 2:
            continue
        inputs = set(labels[i][positions].tolist())
        stay = [p for p in positions.tolist() if p in inputs]
        free = [p for p in positions.tolist() if p not in inputs]
        rest = sorted(inputs - set(stay))
        out[i][stay] = stay
        out[i][free] = rest
    return out
