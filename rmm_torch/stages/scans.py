"""Stage 3, the corrupt slots' scans: landmark alignment, ICP, the overlap check and (by default)
the subspace fit of each slot's estimate to its scan (:mod:`rmm_torch.scans` holds the math).

All transforms map model coordinates to scan coordinates; the scan itself is never moved.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Dict, Tuple

import torch

from ..completion import residual_subspace
from ..database import FaceDatabase
from ..errors import DataError
from ..scans import DataTerm, PreparedScan, Similarity, fit_subspace, icp, landmark_alignment, overlap

log = logging.getLogger(__name__)

Slot = Tuple[int, int]


@dataclass
class ScanSettings:
    """How corrupt slots use their scans.

    Attributes:
        rho: E_D truncation radius and ICP rejection distance (mm).
        scale: fit a scale in the landmark alignment (a similarity, as the paper and original;
            ``RMMConfig.paper()`` sets it). False (default) fits a rigid transform, for model and
            scans both in mm: ICP refines no scale, and a scale from landmarks with 1 mm noise is
            off by 1-3% (measured), i.e. 1-3 mm across a face.
        icp_iterations: fixed ICP count after the alignment and before each shape-wise
            optimisation of a corrupt slot (original: 20).
        min_overlap: a scan whose share of template vertices within ``rho`` after alignment is
            below this is not used (warning; the slot is completed as missing).
        fit: fit each corrupt slot's estimate to its scan in the subspace where completions are
            uncertain, with that subspace's variances as the prior
            (:func:`rmm_torch.completion.residual_subspace`, :func:`rmm_torch.scans.fit_subspace`);
            the fit becomes the slot's start and E_R reference. Not in the paper (``paper()`` turns
            it off): point-to-plane E_D only informs the surface-normal part of a vertex's error,
            a third of it on Surrey-model data (README), and the prior recovers the rest.
        fit_components, fit_iterations: the subspace's size and the fit's rounds (ICP + solve).
        refine: after the fit, also run the shape-wise E_C + w_D E_D + w_R E_R pass on the corrupt
            slots (they always get it when they were not fitted: ``fit`` off, or no residual
            subspace). Off by default: on Surrey-model data it drags the fit away (README).
    """

    rho: float = 5.0
    scale: bool = False
    icp_iterations: int = 20
    min_overlap: float = 0.2
    fit: bool = True
    fit_components: int = 50
    fit_iterations: int = 10
    refine: bool = False

    def validate(self) -> None:
        if self.rho <= 0:
            raise ValueError(f"scans.rho must be > 0 (mm), got {self.rho}")
        if self.icp_iterations < 0:
            raise ValueError(f"scans.icp_iterations must be >= 0, got {self.icp_iterations}")
        if not 0.0 <= self.min_overlap <= 1.0:
            raise ValueError(f"scans.min_overlap must lie in [0, 1], got {self.min_overlap}")
        if self.fit_components < 1 or self.fit_iterations < 1:
            raise ValueError("scans.fit_components and scans.fit_iterations must be >= 1")


@dataclass
class ScanState:
    """The used corrupt slots: per slot its prepared scan and current model -> scan transform, E_D
    (mm^2, without w_D) of its current shape, and the subspace fit's report (fitted slots only)."""

    scans: Dict[Slot, PreparedScan] = field(default_factory=dict)
    transforms: Dict[Slot, Similarity] = field(default_factory=dict)
    data_energy: Dict[Slot, float] = field(default_factory=dict)
    fits: Dict[Slot, dict] = field(default_factory=dict)

    def state_dict(self) -> dict:
        return {"transforms": {f"{i},{e}": {"s": float(t.s), "R": t.R, "t": t.t}
                               for (i, e), t in self.transforms.items()},
                "data_energy": {f"{i},{e}": v for (i, e), v in self.data_energy.items()}}

    def load_state_dict(self, state: dict) -> None:
        for key, val in state["transforms"].items():
            slot = tuple(int(v) for v in key.split(","))
            if slot in self.scans:
                self.transforms[slot] = Similarity(val["s"], val["R"], val["t"])
        self.data_energy.update({tuple(int(v) for v in k.split(",")): float(x)
                                 for k, x in state["data_energy"].items()})


def prepare_scans(db: FaceDatabase, initial: torch.Tensor, settings: ScanSettings) -> ScanState:
    """Normals and kd-tree once per scan, the landmark alignment of the initial estimate
    [d2, d3, n, 3], one ICP, and the overlap check (a scan that does not overlap is not used)."""
    if db.landmark_indices is None:
        raise DataError(f"{db.source}: corrupt scans need template landmark indices to be aligned")
    state = ScanState()
    for (i, e), scan in sorted(db.scans.items()):
        slot = db.slot_name(i, e)
        prepared = PreparedScan(scan)
        v = initial[i, e].reshape(-1, 3)
        transform = landmark_alignment(prepared, v[db.landmark_indices], slot, settings.scale)
        transform, _ = icp(prepared, v, transform, settings.icp_iterations, settings.rho)
        share = overlap(prepared, v, transform, settings.rho)
        if share < settings.min_overlap:
            log.warning("%s (%s): only %.0f%% of the template lies within %.1f mm of the scan after alignment; "
                        "the scan is not used and the slot is completed as missing", slot, scan.name,
                        100 * share, settings.rho)
            continue
        state.scans[(i, e)], state.transforms[(i, e)] = prepared, transform
    return state


def fit_scans(db: FaceDatabase, initial: torch.Tensor, state: ScanState, settings: ScanSettings) -> torch.Tensor:
    """The subspace fit of every used corrupt slot: returns ``initial`` [d2, d3, n, 3] with those
    slots replaced by their fits (a new tensor); their transforms, E_D and reports go into ``state``."""
    basis, variances = residual_subspace(db, settings.fit_components)
    if basis.shape[0] == 0:
        log.warning("%s: the registered shapes leave no residual subspace (too few of them, or exactly "
                    "additive); the corrupt slots go through the shape-wise E_C + E_D + E_R pass instead",
                    db.source)
        return initial
    initial = initial.clone()
    for (i, e), scan in sorted(state.scans.items()):
        fit = fit_subspace(scan, initial[i, e], basis, variances, state.transforms[(i, e)],
                           settings.fit_iterations, settings.rho)
        state.transforms[(i, e)] = fit.transform
        initial[i, e] = fit.shape.to(initial.dtype)
        state.data_energy[(i, e)] = DataTerm(scan, fit.transform, settings.rho).value_and_grad(fit.shape)[0]
        state.fits[(i, e)] = {"sigma_mm": fit.sigma, "inlier_share": fit.inlier_share,
                              "movement_mm": fit.movement, "components": int(basis.shape[0])}
        log.info("%s: subspace fit to %s (%d components): moved %.2f mm on average, noise %.2f mm, "
                 "%.0f%% of the template within %.1f mm", db.slot_name(i, e), scan.name, basis.shape[0],
                 fit.movement, fit.sigma, 100 * fit.inlier_share, settings.rho)
    return initial
