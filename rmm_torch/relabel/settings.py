"""Settings of relabelling (threshold accepting, the evidence rules; see :mod:`rmm_torch.relabel.passes`)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Sequence

NEIGHBOURS = ("current", "best")


STAND_INS = ("consistent", "additive")


@dataclass
class RelabelSettings:
    """Threshold accepting and evidence rule (defaults: the original tool's schedule).

    Attributes:
        levels: N_t threshold levels, tau_t = tau_0 / 2^t.
        candidates: N_s, the cap on candidates per level (level t tries min(20 * 2^t, N_s)).
        patience: a level ends after more than this many consecutive rejections.
        neighbours: ``current`` (paper Algorithm 2: a neighbour of the last accepted labelling; the
            default, because it lets an accepted uphill move lead somewhere) or ``best`` (the
            original tool: always a neighbour of the best labelling, a random local search).
        margin_factor: evidence rule, see the module docstring (0 accepts any improvement).
        min_identities: fewest identities for which relabelling is attempted.
        missing_margin_factor: the further margin (same scale) for a labelling that puts missing
            inputs at other positions than the input labels (see the module docstring).
        stand_ins: what a missing input stands for: ``consistent`` (default: the prediction refitted
            for each candidate, :class:`ConsistentIdentityEnergy`, and a change moving missing inputs
            must also lower the registered shapes' residual) or ``additive`` (the additive
            prediction fitted once to the current labels, :func:`virtual_shapes`, and such a change
            must also gain with the mean shape standing in; with ``missing_margin_factor=0.5``,
            the behaviour before 2026-12-15).
        group_moves: end each pass with :func:`group_moves` (two positions exchanged in a whole
            group of identities at once).
        sweeps: at most this many sweeps of assignment-problem moves (:func:`assignment_candidates`)
            before the threshold-accepting search, until no identity moves; also the most rounds of
            least-misfit labellings at the end of a pass.
        delta: delta_2 = delta_3 of E_C.
        relative_delta: added to ``delta`` as a share of the mean squared norm of the centred
            shapes (the mean eigenvalue of D2 and of D3). With coordinates in mm that mean is
            2-3e5 on the Surrey-model sets, so ``delta`` = 0.01 alone leaves the log-determinants
            to the smallest eigenvalues, which are performance noise; a floor at 0.1% of the mean (the default) makes E_C prefer
            the true labels where the noise alone decided before (Surrey-model 30x17 at 100%
            permuted: 0.90 restored with 0, 1.00 with 1e-3; see the README). 0 is the original.
        misfit_drop: the misfit rule (module docstring): the least relative drop of the expression
            misfit of the inputs a change moves for the change to stand; 0 turns the rule off (E_C alone, as the paper).
            Needs the shapes (``relabel_pass(shapes=...)``).
        misfit_candidates: offer each identity its least-misfit labelling at the end of a pass
            (taken where the evidence rule, E_C against the pass's start, and the misfit rule hold).
        misfit_coordinates: the misfit is measured on at most this many coordinates (a fixed
            random subset), which keeps it O(d2 d3 misfit_coordinates) on large meshes.
        misfit_shrinkage: the misfit's shrinkage candidates (:mod:`.misfit`: 1 weights each
            coordinate by the identities' spread there, below 1 a Mahalanobis distance under the
            identities' own ways of performing an expression). With several, each pass takes the
            candidate under which the most identities' least-misfit labelling is their labelling
            at the start of the pass (:func:`~.misfit.choose_shrinkage`). Default ``[0.5]``: that
            count is one or two identities either way at 12 identities, and the choice from
            ``[1, 0.5, 0.2, 0.1]`` (the default until 2026-12-21) took 1 where 0.5 restores more;
            in none of the 12 cells of ``scripts/bench_relabel_small.py`` (3 Surrey-model databases
            each) did 0.5 alone restore fewer or change more (README). ``[1.0]`` is the rule before 2026-12-17.
        misfit_covariance_rows: the covariance of the shrunk misfit is estimated from at most this
            many residuals (a seeded subset), so each identity costs O(rows^2 (rows + k)).
        missing_by_residual: a least-misfit labelling that puts missing inputs at other positions
            than the pass's start does may stand on the misfit's drop and a lower residual of the
            identity's registered shapes alone, without E_C's gain (consistent stand-ins only):
            a stand-in is the most compact shape a position can hold, so E_C favours labellings
            that leave the identity's most idiosyncratic positions to stand-ins. Surrey-model
            20x6 harder, seed 1, 10% missing + 5% corrupt: 4 -> 5 of 5 restored (README).
        misfit_override: a least-misfit labelling whose misfit drop against the pass's start
            reaches this stands without E_C's gain (0: never). At small sizes E_C can prefer wrong
            labels where the misfit is clear (Surrey-model 20x6 harder, held-out seed 6: E_C kept an
            identity's wrong input labels whose true labelling dropped its misfit by 0.67).
    """

    levels: int = 10
    candidates: int = 200
    patience: int = 50
    neighbours: str = "current"
    margin_factor: float = 0.01
    min_identities: int = 5
    missing_margin_factor: float = 0.1
    sweeps: int = 10
    delta: float = 0.01
    relative_delta: float = 1e-3
    stand_ins: str = "consistent"
    group_moves: bool = True
    misfit_drop: float = 0.3
    misfit_candidates: bool = True
    misfit_coordinates: int = 3000
    misfit_shrinkage: List[float] = field(default_factory=lambda: [0.5])
    misfit_covariance_rows: int = 400
    missing_by_residual: bool = True
    misfit_override: float = 0.5

    def validate(self) -> None:
        if self.neighbours not in NEIGHBOURS:
            raise ValueError(f"relabel neighbours must be one of {NEIGHBOURS}, got '{self.neighbours}'")
        if self.levels < 1 or self.candidates < 1 or self.patience < 0:
            raise ValueError("relabel levels and candidates must be >= 1 and patience >= 0")
        if self.stand_ins not in STAND_INS:
            raise ValueError(f"relabel stand_ins must be one of {STAND_INS}, got '{self.stand_ins}'")
        if self.margin_factor < 0:
            raise ValueError(f"relabel margin_factor must be >= 0, got {self.margin_factor}")
        if not 0 <= self.misfit_drop < 1:
            raise ValueError(f"relabel misfit_drop must be in [0, 1), got {self.misfit_drop}")
        if self.misfit_coordinates < 1:
            raise ValueError(f"relabel misfit_coordinates must be >= 1, got {self.misfit_coordinates}")
        shrinkage = self.misfit_shrinkage
        is_list = isinstance(shrinkage, Sequence) and not isinstance(shrinkage, str)
        numbers = is_list and all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in shrinkage)
        if not numbers or not shrinkage or not all(0 < a <= 1 for a in shrinkage):
            raise ValueError(f"relabel misfit_shrinkage must be a non-empty list of numbers in (0, 1], "
                             f"got {shrinkage!r}")
        if not 0 <= self.misfit_override <= 1:
            raise ValueError(f"relabel misfit_override must be in [0, 1], got {self.misfit_override}")
        if self.misfit_covariance_rows < 2:
            raise ValueError(f"relabel misfit_covariance_rows must be >= 2, got {self.misfit_covariance_rows}")
