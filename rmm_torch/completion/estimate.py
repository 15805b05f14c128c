"""The estimators of the unknown slots by name (the registry :data:`ESTIMATORS`) and
:class:`Estimate`, which the fit keeps of the one it used.

``auto`` (default) is the self-validated additive + interaction estimator
(:mod:`rmm_torch.completion.interaction`); ``interaction`` fixes its ranks; ``additive``,
``two_way``, ``avs`` and ``halrtc`` are the baselines (:mod:`rmm_torch.completion.baselines`);
``rmm`` is the paper's AVS, which the shape-wise pass then refines.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Dict, Optional, Tuple

import torch

from ..database import FaceDatabase
from . import baselines
from .estimators import Estimator, complete
from .settings import EstimateSettings
from .validation import MARGIN, VALIDATION_MAX_SHAPES, SelfValidator, ValidationReport, validation_identities

log = logging.getLogger(__name__)


@dataclass
class Estimate:
    """The estimator a fit completes the unknown slots with: its ``name``, the ``completion``
    setting that chose it, the self-validation ``report`` when one ran, and ``estimator``, the
    linear estimator :meth:`again` reuses (None for HaLRTC, which is rerun).

    ``pending_score``: with relabelling the first choice is made by the RMS error (every identity's
    shapes are judged against the others'), and the final one by the settings' score on the same
    folds (:meth:`rechoose`); ``validator`` keeps those folds between the two (not checkpointed: a
    resumed fit validates again, with the same seeded folds).
    """

    name: str
    completion: str
    report: Optional[ValidationReport] = None
    estimator: Optional[Estimator] = None
    pending_score: Optional[str] = None
    validator: Optional[SelfValidator] = field(default=None, repr=False, compare=False)

    @property
    def interaction_rank(self) -> tuple:
        """(r2, r3) of the interaction term ((0, 0): none), which relabelling's stand-ins use."""
        if self.estimator is not None and self.estimator.kind == "interaction":
            return tuple(int(r) for r in self.estimator.ranks[:2])
        return (0, 0)

    def again(self, db: FaceDatabase) -> torch.Tensor:
        """[d2, d3, n, 3] the same estimator (not chosen again) on ``db``, e.g. the database relabelled."""
        if self.estimator is not None:
            return complete(db, self.estimator)
        return ESTIMATORS[self.completion](db, EstimateSettings(), 0)[1]

    def rechoose(self, db: FaceDatabase, settings: EstimateSettings, seed: int) -> Optional["Estimate"]:
        """The choice made again by ``pending_score`` on the same folds (no second validation when
        the validator was kept): None when it is this estimate's estimator (its report is then that
        choice's), else the new Estimate. ``db``: the database the validation ran on (same labels)."""
        score, self.pending_score = self.pending_score, None
        validator, self.validator = self.validator or _validator(db, settings, seed), None
        report = validator.choose(score=score)  # the completion's own choice, guarded
        if report.chosen == self.estimator:
            self.report = report
            return None
        log.info("self-validation by the %s error: chose %s instead of %s", score, report.chosen, self.estimator)
        return Estimate(str(report.chosen), "auto", report, report.chosen)


def _validator(db: FaceDatabase, settings: EstimateSettings, seed: int) -> SelfValidator:
    identities = validation_identities(db.registered, VALIDATION_MAX_SHAPES, seed)
    return SelfValidator(db, settings.validation_folds, settings.validation_fraction, seed,
                         MARGIN, identities, settings.validation_score)


Estimator_ = Callable[[FaceDatabase, EstimateSettings, int], Tuple[Estimate, torch.Tensor]]


def _linear(kind: str) -> Estimator_:
    def run(db: FaceDatabase, settings: EstimateSettings, seed: int) -> Tuple[Estimate, torch.Tensor]:
        est = Estimator(kind)
        return Estimate(kind, kind, None, est), complete(db, est)
    return run


def _halrtc(db: FaceDatabase, settings: EstimateSettings, seed: int) -> Tuple[Estimate, torch.Tensor]:
    return Estimate("halrtc", "halrtc"), baselines.halrtc(db)


def _interaction(db: FaceDatabase, settings: EstimateSettings, seed: int) -> Tuple[Estimate, torch.Tensor]:
    est = Estimator("interaction", tuple(int(r) for r in settings.ranks))
    return Estimate(str(est), "interaction", None, est), complete(db, est)


def _auto(db: FaceDatabase, settings: EstimateSettings, seed: int, score: Optional[str] = None
          ) -> Tuple[Estimate, torch.Tensor]:
    validator = _validator(db, settings, seed)
    # a choice by another score than the settings' is relabelling's start (it judges every shape by
    # its prediction): the per-vertex guard is for the completion's own choice (rechoose)
    final = score is None or score == settings.validation_score
    report = validator.choose(score=score, guard=final)
    est = report.chosen
    subset = validator.identities.numel() < db.num_identities
    log.info("self-validation (%s error): chose %s, estimated median completion error %.2f mm (%d folds%s)",
             report.score, est, report.estimated_median_error, report.folds,
             f", on {validator.identities.numel()} of {db.num_identities} identities" if subset else "")
    gram = None if subset else validator.gram  # the whole database's: the completion reuses it
    out = Estimate(str(est), "auto", report, est)
    if score is not None and score != settings.validation_score:
        out.pending_score, out.validator = settings.validation_score, validator
    return out, complete(db, est, gram)


def _paper(db: FaceDatabase, settings: EstimateSettings, seed: int) -> Tuple[Estimate, torch.Tensor]:
    out, shapes = _linear("avs")(db, settings, seed)
    out.completion = "rmm"
    return out, shapes


#: completion name -> estimator(db, settings, seed) -> (Estimate, shapes [d2, d3, n, 3])
ESTIMATORS: Dict[str, Estimator_] = {
    "auto": _auto, "interaction": _interaction, "additive": _linear("additive"), "two_way": _linear("two_way"),
    "avs": _linear("avs"), "halrtc": _halrtc, "rmm": _paper,
}


def make_estimate(db: FaceDatabase, completion: str, settings: EstimateSettings, seed: int,
                  score: Optional[str] = None) -> Tuple[Estimate, torch.Tensor]:
    """(the Estimate, every slot of ``db`` [d2, d3, n, 3] with the unknown ones completed) by the
    estimator named ``completion``. ``score``: for ``auto``, rank by this self-validation score
    instead of the settings' (the settings' choice is then pending, :meth:`Estimate.rechoose`)."""
    if completion == "auto":
        return _auto(db, settings, seed, score)
    return ESTIMATORS[completion](db, settings, seed)
