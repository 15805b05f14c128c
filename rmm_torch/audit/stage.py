"""The audit stage: after relabelling (a mislabelled shape is not a failed registration) and before
the scans, every registered shape gets a verdict (:func:`rmm_torch.audit.audit_registered`); with
``audit.suspects`` ``missing`` or ``corrupt`` the suspects are withdrawn from the registered shapes
and the unknown slots estimated again without them."""
from __future__ import annotations

import logging

import torch

from ..completion.settings import EstimateSettings
from ..completion.stage import estimate_unknown
from ..pipeline import FitState
from .audit import audit_registered, withdraw
from .settings import AuditSettings

log = logging.getLogger(__name__)


class AuditStage:
    """Judge every registered shape by the others; withdraw the suspects where the settings say so."""

    name = "audit"

    def __init__(self, settings: AuditSettings, completion: str, estimate: EstimateSettings, drift_threshold: float,
                 seed: int):
        self.settings, self.completion, self.estimate = settings, completion, estimate
        self.drift_threshold, self.seed = drift_threshold, seed

    def run(self, state: FitState) -> FitState:
        db = state.database
        estimator = state.estimate.estimator if state.estimate is not None else None
        report = audit_registered(db, estimator, state.permutation, self.drift_threshold)
        report.action = self.settings.suspects
        for slot in report.suspects:
            log.info("audit: suspect registration %s", report.describe(slot))
        if report.suspects and report.action in ("missing", "corrupt"):
            self._withdraw(state, report)
        state.reports.append((self.name, report))
        return state

    def _withdraw(self, state: FitState, report) -> None:
        """Withdraw the suspects (keeping any that is the last registered shape of its identity or
        expression) and estimate the unknown slots again."""
        db = state.database
        position = torch.argsort(state.permutation, dim=1)  # input expression -> position in db
        registered = db.registered.clone()  # every identity and expression keeps a registered shape
        action = {}
        if report.action == "corrupt" and db.landmark_indices is None:
            log.warning("audit: suspects=corrupt needs the template's landmark vertices, which %s lacks; the suspects "
                        "are completed as missing", db.source)
            report.action = "missing"
        for i, e_in in report.suspects:
            e = int(position[i, e_in])
            if int(registered[i].sum()) <= 1 or int(registered[:, e].sum()) <= 1:
                log.warning("audit: %s kept, the last registered shape of its identity or expression", db.names[i][e])
                continue
            action[(i, e)] = report.action
            registered[i, e] = False
        if not action:
            return
        state.database = withdraw(db, action)
        state.withdrawn.update({(i, int(state.permutation[i, e])): a for (i, e), a in action.items()})
        estimate_unknown(state, self.completion, self.estimate, self.seed)
        log.info("audit: %d suspect registrations withdrawn (%s); the unknown slots estimated again by %s",
                 len(action), report.action, state.estimate.name)
