"""Stage 1, the initial estimate of every unregistered slot: one registry maps completion names to
estimators.

``auto`` (default) is the self-validated additive + interaction estimator
(:mod:`rmm_torch.completion`); ``interaction`` fixes its ranks; ``additive``, ``two_way``, ``avs``
and ``halrtc`` are the baselines (:mod:`rmm_torch.baselines`); ``rmm`` is the paper's AVS, which
the shape-wise pass then refines.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional

import torch

from ..database import FaceDatabase
from ..settings import setting
from . import baselines
from .estimators import Estimator, complete
from .validation import (VALIDATION_MAX_SHAPES, VALIDATION_SCORES, SelfValidator, ValidationReport,
                         validation_identities)

log = logging.getLogger(__name__)


@dataclass
class EstimateSettings:
    """Settings of the initial estimate and of the self-validation that chooses it (docs/completion.md)."""

    ranks: Optional[List[int]] = setting(None, "(r2, r3) interaction ranks for completion=interaction")
    validation_folds: int = setting(5, "self-validation folds", ge=1)
    validation_fraction: float = setting(0.05, "share of the slots each fold hides", gt=0.0, lt=1.0)
    validation_margin: float = setting(0.05, "an interaction must beat the additive fit's validated error by "
                                             "this share to be chosen", ge=0.0, lt=1.0)
    validation_score: str = setting("typical", "what ranks the estimators: typical (the best-predicted 3/4 of "
                                                "hidden shapes) or rms (all of them)", choices=VALIDATION_SCORES)


@dataclass
class InitialEstimate:
    """shapes [d2, d3, n, 3] (registered slots are the input), the estimator's ``name``, the
    self-validation ``report`` when one ran, and ``estimator``, the linear estimator that
    :meth:`again` reuses (None for HaLRTC, which is rerun)."""

    shapes: torch.Tensor
    name: str
    report: Optional[ValidationReport] = None
    estimator: Optional[Estimator] = None
    completion: str = ""
    validator: Optional[SelfValidator] = field(default=None, repr=False)  # kept for rechoose()

    def rechoose(self, db: FaceDatabase, score: str) -> "InitialEstimate":
        """The estimate again with the estimator the kept self-validation chooses by ``score``
        (its folds' errors reused, no second validation); itself when the choice is the same or
        no validator was kept. ``db``: the database the validation ran on (same labels)."""
        if self.validator is None:
            return self
        report = self.validator.choose(score=score)
        self.validator = None
        if report.chosen == self.estimator:
            self.report = report
            return self
        log.info("self-validation by the %s error: chose %s instead of %s", score, report.chosen, self.estimator)
        self.shapes = None  # released before the new estimate is made
        return InitialEstimate(complete(db, report.chosen), str(report.chosen), report, report.chosen, "auto")

    @property
    def interaction_rank(self) -> tuple:
        """(r2, r3) of the interaction term ((0, 0): none), which relabelling's stand-ins use."""
        if self.estimator is not None and self.estimator.kind == "interaction":
            return tuple(int(r) for r in self.estimator.ranks[:2])
        return (0, 0)

    def again(self, db: FaceDatabase) -> torch.Tensor:
        """The same estimator (not chosen again) on ``db``, e.g. the database relabelled."""
        if self.estimator is not None:
            return complete(db, self.estimator)
        return ESTIMATORS[self.completion](db, EstimateSettings(), 0).shapes


def _linear(kind: str) -> Callable[[FaceDatabase, EstimateSettings, int], InitialEstimate]:
    def run(db: FaceDatabase, settings: EstimateSettings, seed: int) -> InitialEstimate:
        est = Estimator(kind)
        return InitialEstimate(complete(db, est), kind, None, est, kind)
    return run


def _halrtc(db: FaceDatabase, settings: EstimateSettings, seed: int) -> InitialEstimate:
    return InitialEstimate(baselines.halrtc(db), "halrtc", completion="halrtc")


def _interaction(db: FaceDatabase, settings: EstimateSettings, seed: int) -> InitialEstimate:
    est = Estimator("interaction", tuple(int(r) for r in settings.ranks))
    return InitialEstimate(complete(db, est), str(est), None, est, "interaction")


def _auto(db: FaceDatabase, settings: EstimateSettings, seed: int, score: Optional[str] = None) -> InitialEstimate:
    identities = validation_identities(db.registered, VALIDATION_MAX_SHAPES, seed)
    validator = SelfValidator(db, settings.validation_folds, settings.validation_fraction, seed,
                              settings.validation_margin, identities, settings.validation_score)
    report = validator.choose(score=score)
    est = report.chosen
    log.info("self-validation (%s error): chose %s, estimated median completion error %.2f mm (%d folds%s)",
             report.score, est, report.estimated_median_error, report.folds,
             "" if identities is None else f", on {identities.numel()} of {db.num_identities} identities")
    gram = validator.gram if identities is None else None
    out = InitialEstimate(complete(db, est, gram), str(est), report, est, "auto")
    if score is not None and score != settings.validation_score:
        out.validator = validator
    return out


def _paper(db: FaceDatabase, settings: EstimateSettings, seed: int) -> InitialEstimate:
    out = _linear("avs")(db, settings, seed)
    out.completion = "rmm"
    return out


#: completion name -> estimator(db, settings, seed) -> InitialEstimate
ESTIMATORS: Dict[str, Callable[[FaceDatabase, EstimateSettings, int], InitialEstimate]] = {
    "auto": _auto, "interaction": _interaction, "additive": _linear("additive"), "two_way": _linear("two_way"),
    "avs": _linear("avs"), "halrtc": _halrtc, "rmm": _paper,
}


def initial_estimate(db: FaceDatabase, completion: str, settings: EstimateSettings, seed: int,
                     score: Optional[str] = None) -> InitialEstimate:
    """Estimate every unregistered slot of ``db`` with the estimator named ``completion``.

    ``score``: for ``auto``, rank by this self-validation score instead of the settings'; the
    validator is then kept on the result, so :meth:`InitialEstimate.rechoose` can choose by the
    settings' score later without validating again."""
    if completion == "auto":
        return _auto(db, settings, seed, score)
    return ESTIMATORS[completion](db, settings, seed)
