"""Settings of relabelling: the paper's threshold-accepting schedule (N_t levels, N_s candidates)
and the thresholds of the evidence rules (:mod:`rmm_torch.relabel.passes`, docs/relabelling.md)."""
from __future__ import annotations

from dataclasses import dataclass

from ..settings import setting


@dataclass
class RelabelSettings:
    """Relabelling passes (paper Algorithm 2 and the evidence rules; defaults: the original tool's schedule)."""

    levels: int = setting(10, "N_t threshold levels of threshold accepting, tau_t = tau_0 / 2^t", ge=1)
    candidates: int = setting(200, "N_s, the most candidates per level (level t tries min(20 * 2^t, N_s))", ge=1)
    margin_factor: float = setting(0.01, "evidence rule: a change must gain this share of the data's label-error "
                                         "scale in E_C (0: any gain)", ge=0.0)
    misfit_drop: float = setting(0.3, "misfit rule: a change must lower the expression misfit of the inputs it "
                                      "moves by this share (0: E_C alone, as the paper)", ge=0.0, lt=1.0)
