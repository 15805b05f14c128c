"""Settings of the initial estimate and of the self-validation that chooses it (docs/completion.md)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

from ..settings import setting
from .validation import FOLDS, FRACTION, VALIDATION_SCORES


@dataclass
class EstimateSettings:
    """The initial estimate: the interaction's ranks where they are fixed, and the self-validation."""

    ranks: Optional[List[int]] = setting(None, "(r2, r3) interaction ranks for completion=interaction")
    validation_folds: int = setting(FOLDS, "self-validation folds", ge=1)
    validation_fraction: float = setting(FRACTION, "share of the slots each fold hides", gt=0.0, lt=1.0)
    validation_score: str = setting(VALIDATION_SCORES[0], "what ranks the estimators: typical (the best-predicted 3/4 of "
                                                "hidden shapes) or rms (all of them)", choices=VALIDATION_SCORES)
