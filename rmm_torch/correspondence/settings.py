"""Settings of the vertex-correspondence step (docs/correspondence.md)."""
from __future__ import annotations

from dataclasses import dataclass

from ..settings import setting

CRITERIA = ("prediction", "paper")


@dataclass
class CorrespondenceSettings:
    """Vertex correspondence: which criterion slides registered shapes over their surfaces, and how far."""

    criterion: str = setting("prediction", "prediction: a shape slides towards what the other shapes predict for "
                                           "it, when it disagrees clearly; paper: E_C + w_R E_R in the shape-wise pass",
                             choices=CRITERIA)
    iterations: int = setting(3, "prediction: rounds of predictions from the corrected shapes", ge=1)
    threshold: float = setting(2.0, "prediction: a shape moves when its tangential disagreement exceeds this "
                                    "multiple of the prediction's own error", gt=1.0)
    w_reg: float = setting(20.0, "paper: w_R of E_R (original code 20, paper 0.5)", ge=0.0)
