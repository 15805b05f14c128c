"""The scan stage, the corrupt slots' scans: landmark alignment, ICP, the overlap check and the fit of
each slot's estimate to its scan, by the subspace fit or the model fit as self-validation on the
database's own faces chooses (:func:`choose_fit_method`; :mod:`rmm_torch.scans` holds the math).

All transforms map model coordinates to scan coordinates; the scan itself is never moved.
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import torch

from ..completion.estimators import Estimator
from ..database import FaceDatabase
from ..pipeline import FitState
from .choice import choose_fit_method
from .fit import fit_scans, prepare_scans
from .settings import ScanSettings
from .state import ScanState

log = logging.getLogger(__name__)


@dataclass
class ScanReport:
    """What the scan stage did, per used corrupt slot by name: its E_D (mm^2, without w_D), its model ->
    scan transform and, where it was fitted, its fit's report; and the self-validation that chose
    the fit (``scans.fit_method: auto``)."""

    corrupt_scans: Dict[str, dict] = field(default_factory=dict)
    choice: Optional[dict] = None

    @classmethod
    def of(cls, scans: ScanState, db: FaceDatabase) -> "ScanReport":
        return cls({db.slot_name(*s): {"E_D_mm2": scans.data_energy.get(s), "model_to_scan": scans.transforms[s].as_dict(),
                                       **({"fit": scans.fits[s]} if s in scans.fits else {})}
                    for s in sorted(scans.transforms)}, scans.choice)

    def as_dict(self) -> dict:
        out = {"corrupt_scans": self.corrupt_scans}
        if self.choice is not None:
            out["scan_fit_choice"] = self.choice
        return out

    def scalars(self) -> List[Tuple[str, float, int]]:
        return [("scans/used", float(len(self.corrupt_scans)), 0)]


def fit_corrupt_slots(db: FaceDatabase, shapes: torch.Tensor, estimator: Optional[Estimator], settings: ScanSettings,
                      seed: int) -> ScanState:
    """The scan stage's work on the estimate ``shapes`` [d2, d3, n, 3] of ``estimator``, in place:
    every corrupt slot's scan prepared and aligned, and the used ones fitted (``settings.fit_method:
    auto`` resolved here, per database, :func:`~.choice.choose_fit_method`). Returns their state."""
    scans = prepare_scans(db, shapes, settings)
    if settings.fit and settings.fit_method == "auto" and scans.scans:
        scans.choice = choose_fit_method(db, estimator, settings, seed)
        settings = dataclasses.replace(settings, fit_method=scans.choice["fit_method"])
    if (settings.fit or settings.surface) and scans.scans:
        fit_scans(db, shapes, scans, settings, inplace=True)
    return scans


class ScanStage:
    """The corrupt slots' scans on the current estimate (:func:`fit_corrupt_slots`).

    ``for_relabelling``: in the input labelling before relabelling, for the evidence of the corrupt
    slots' labels (``state.evidence``, the fits); the data tensor keeps its estimates there, which
    relabelling compares labellings with. The later stage puts those fits in place when the labels
    and the estimate stayed, and fits again otherwise."""

    def __init__(self, settings: ScanSettings, use_scans: bool, seed: int, for_relabelling: bool = False):
        self.settings, self.use_scans, self.seed = settings, use_scans, seed
        self.for_relabelling = for_relabelling
        self.name = "relabel_evidence" if for_relabelling else "scans"

    def run(self, state: FitState) -> FitState:
        db, shapes = state.database, state.shapes
        if db.corrupt.any() and not self.use_scans and not self.for_relabelling:
            log.info("%s: use_scans=False, %d corrupt slots are completed like missing ones", db.source,
                     int(db.corrupt.sum()))
        if not self.for_relabelling and state.scans is not None:
            for slot, fitted in state.evidence.items():  # fitted before relabelling, for this estimate
                shapes[slot] = fitted
        elif not (self.use_scans and db.corrupt.any()):
            state.scans = ScanState()
        else:
            stand_ins = ({tuple(s): shapes[tuple(s)].clone() for s in db.corrupt.nonzero().tolist()}
                         if self.for_relabelling else {})
            state.scans = fit_corrupt_slots(db, shapes, state.estimate.estimator, self.settings, self.seed)
            if self.for_relabelling:
                state.evidence = {s: shapes[s].clone() for s in state.scans.fits}
                for slot, before in stand_ins.items():
                    shapes[slot] = before
        report = ScanReport.of(state.scans, db)
        state.reports.append((self.name, report))
        return state
