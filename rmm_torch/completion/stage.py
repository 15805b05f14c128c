"""The estimate stage: every unknown slot completed by the estimator the settings name
(:mod:`rmm_torch.completion.estimate`), the data tensor's first values; with relabelling, again
after it (the estimator chosen again in the new labels, or by the configured score on the same folds);
and the last stage of every fit, the completed slots' error estimates (:mod:`.error_estimates`)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import torch

from ..data_tensor import DataTensor
from ..pipeline import FitState
from .error_estimates import estimate_errors
from .estimate import make_estimate
from .settings import EstimateSettings
from .validation import ValidationReport


@dataclass
class EstimateReport:
    """The estimator the stage left (``estimator``) and its self-validation (``validation``) when one ran."""

    estimator: str
    validation: Optional[ValidationReport] = None
    step: int = 0  # 0 for the first estimate, 1 for the one made again after relabelling

    def as_dict(self) -> dict:
        out = {"estimator": self.estimator}
        if self.validation is not None:
            out["self_validation"] = self.validation.as_dict()
        return out

    def scalars(self) -> List[Tuple[str, float, int]]:
        if self.validation is None:
            return []
        return [("validation/estimated_median_error_mm", self.validation.estimated_median_error, self.step)]


class EstimateStage:
    """The initial estimate (``again=False``), or the estimate after relabelling (``again=True``).

    ``score``: rank the self-validation by this score instead of the settings' (relabelling starts
    from the RMS choice); the settings' choice is then pending, and made by the stage again."""

    def __init__(self, completion: str, settings: EstimateSettings, seed: int, score: Optional[str] = None,
                 again: bool = False):
        self.completion, self.settings, self.seed = completion, settings, seed
        self.score, self.again = score, again
        self.name = "estimate_again" if again else "estimate"

    def run(self, state: FitState) -> FitState:
        if not self.again:
            self._estimate(state, self.score)
        elif state.labels_changed:
            state.estimate.pending_score, state.estimate.validator = None, None
            if (~state.database.registered).any():  # chosen under the old labels: choose again
                self._estimate(state, None)
        elif state.estimate.pending_score is not None:
            chosen = state.estimate.rechoose(state.database, self.settings, self.seed)
            if chosen is not None:  # another estimator: the old estimate goes before the new one is made
                state.data, state.scans, state.evidence = None, None, {}
                state.estimate = chosen
                self._set_data(state, chosen.again(state.database))
        report = EstimateReport(state.estimate.name, state.estimate.report, int(self.again))
        state.reports.append((self.name, report))
        return state

    def _estimate(self, state: FitState, score: Optional[str]) -> None:
        estimate_unknown(state, self.completion, self.settings, self.seed, score)

    @staticmethod
    def _set_data(state: FitState, shapes) -> None:
        db = state.database
        state.data = DataTensor(shapes.to(db.shapes.dtype), db.registered, db.corrupt, copy=False)


def estimate_unknown(state: FitState, completion: str, settings: EstimateSettings, seed: int,
                     score: Optional[str] = None) -> None:
    """Estimate every unknown slot of ``state.database`` anew (its registered shapes changed: the
    labels, the audit's withdrawals, the correspondence stage's moves), the data tensor's new values;
    what was fitted to the old estimate (scans, relabelling's evidence) goes first."""
    state.data, state.scans, state.evidence = None, None, {}
    state.estimate, shapes = make_estimate(state.database, completion, settings, seed, score)
    EstimateStage._set_data(state, shapes)


class ErrorEstimateStage:
    """The last stage: every completed slot's estimated error (:mod:`.error_estimates`), from the
    fit's own estimator and, for a corrupt slot, where its shape reaches its scan (within ``rho``)."""

    name = "error_estimates"

    def __init__(self, rho: float, seed: int):
        self.rho, self.seed = rho, seed

    def run(self, state: FitState) -> FitState:
        covered = {}
        scans = state.scans
        if scans is not None:
            scan_error = None
            if scans.choice and scans.choice.get("median_mm"):
                scan_error = scans.choice["median_mm"].get(scans.choice["chosen"])
            for slot, transform in scans.transforms.items():
                distance, _ = scans.scans[slot].nearest(transform.apply(state.shapes[slot].to(torch.float64)))
                fitted = scans.fits.get(slot, {}).get("scan_distance_mm")
                error = scan_error if scan_error is not None else fitted
                if error is not None:
                    covered[slot] = (distance <= self.rho, float(error))
        report = estimate_errors(state.database, state.estimate.estimator, state.permutation, covered, self.seed)
        state.reports.append((self.name, report))
        return state
