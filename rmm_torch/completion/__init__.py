"""Completion of the unknown slots: the baselines (AVS, two-way, the least-squares additive fit,
HaLRTC), the additive + multilinear-interaction estimator and the self-validation that chooses
among them and estimates their error, and the stage that makes the initial estimate.

- :mod:`.baselines`: AVS (paper eq. 8), two-way and additive weights, HaLRTC;
- :mod:`.interaction`: the additive + rank-(r2, r3) interaction model, fitted by EM on the Gram matrix;
- :mod:`.estimators`: :class:`Estimator` (a linear completion method) and :func:`complete`;
- :mod:`.validation`: :class:`SelfValidator`, the hide-and-complete folds;
- :mod:`.stage`: the estimator registry and the initial-estimate stage.
"""
from .baselines import additive, additive_design, additive_weights, avs, avs_weights, halrtc, two_way, two_way_weights
from .estimators import Estimator, apply_weights, complete, registered_gram, registered_rows
from .interaction import gram_factor, interaction_unknown_weights, interaction_weights
from .validation import (VALIDATION_SCORES, SelfValidator, ValidationReport, predict_slot, rank_grid,
                         validation_folds, validation_identities)

__all__ = ["additive", "additive_design", "additive_weights", "avs", "avs_weights", "halrtc", "two_way",
           "two_way_weights", "Estimator", "apply_weights", "complete", "registered_gram", "registered_rows",
           "gram_factor", "interaction_unknown_weights", "interaction_weights", "VALIDATION_SCORES", "SelfValidator",
           "ValidationReport", "predict_slot", "rank_grid", "validation_folds", "validation_identities"]
