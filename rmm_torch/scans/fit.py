"""The per-slot work of the scan stage: each corrupt slot's scan prepared (normals, kd-tree), aligned
by its landmarks and ICP and checked for overlap, then its estimate fitted to it by the subspace
fit, the model fit, or both, as the settings or the self-validation (:mod:`.choice`) say, and
optionally the surface fit.

All transforms map model coordinates to scan coordinates; the scan itself is never moved.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional, Tuple

import torch

from ..database import FaceDatabase
from ..landmarks import LANDMARK_NAMES
from ..energies.data_term import DataTerm
from ..errors import DataError
from ..fitting import Fit, fit_scan
from ..geometry import Similarity, mean_motion
from ..model import MultilinearModel
from .alignment import PreparedScan, icp, landmark_alignment, landmark_residuals, overlap
from .settings import ScanSettings
from .state import ScanState
from .subspace import fit_subspace, residual_subspace
from .surface import fit_surface, scan_noise, smooth_basis

log = logging.getLogger(__name__)

#: a scan whose share of template vertices within rho after the alignment is below this is not used
#: (a warning; the slot is completed as missing)
MIN_OVERLAP = 0.2
#: the model fit's prior weight (:func:`rmm_torch.fitting.fit_scan`, the prior centred at the slot's
#: own coefficients): 1 is the Bayesian weight for the fit's estimated noise; harder Surrey 30x7 at
#: 1-50% corrupt, 2.09-2.57 mm against 2.07-2.82 at 10 (docs/scans.md)
MODEL_PRIOR_WEIGHT = 1.0
#: frame auto: the scan is in the model's frame when the alignment moves the estimate by at most this
#: (mm) on average, about twice the completion's rigid error by leave-one-out Procrustes on the real example
SAME_FRAME_MM = 1.5


def prepare_scans(db: FaceDatabase, initial: torch.Tensor, settings: ScanSettings, quiet: bool = False) -> ScanState:
    """Normals and kd-tree once per scan, the landmark alignment of the initial estimate
    [d2, d3, n, 3], one ICP, and the overlap check (a scan that does not overlap is not used;
    ``quiet``: said at DEBUG, not as a warning)."""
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
        if share < MIN_OVERLAP:
            log.log(logging.DEBUG if quiet else logging.WARNING,
                    "%s (%s): only %.0f%% of the template lies within %.1f mm of the scan after alignment; "
                    "the scan is not used and the slot is completed as missing", slot, scan.name,
                    100 * share, settings.rho)
            continue
        state.scans[(i, e)], state.transforms[(i, e)] = prepared, transform
    return state


@dataclass
class FitTools:
    """What every slot's scan fit shares: the residual subspace (``basis`` [K, n, 3], ``variances``
    [K]), the multilinear ``model`` of the estimate, the surface fit's ``smooth`` basis; None where
    the settings do not use it."""

    basis: Optional[torch.Tensor] = None
    variances: Optional[torch.Tensor] = None
    model: Optional[MultilinearModel] = None
    smooth: Optional[tuple] = None

    @property
    def empty(self) -> bool:
        return self.basis is None and self.model is None and self.smooth is None


def fit_tools(db: FaceDatabase, initial: torch.Tensor, settings: ScanSettings, quiet: bool = False,
              centred: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> FitTools:
    """The :class:`FitTools` of ``settings`` (``fit_method`` resolved, not ``"auto"``) on ``db`` and its
    estimate ``initial`` [d2, d3, n, 3]; ``centred``: the registered shapes' (mean, Gram matrix)
    if already computed, consumed by the residual subspace."""
    tools = FitTools()
    if settings.fit and settings.fit_method in ("model", "both"):
        tools.model = MultilinearModel.from_tensor(initial, db.faces, landmark_indices=db.landmark_indices)
    if settings.fit and settings.fit_method != "model":
        tools.basis, tools.variances = residual_subspace(db, centred=centred)
        if tools.basis.shape[0] == 0:
            if not quiet:
                log.warning("%s: the registered shapes leave no residual subspace (too few of them, or exactly "
                            "additive); %s", db.source, "the subspace fit is skipped" if settings.surface else
                            "the corrupt slots go through the shape-wise E_C + E_D + E_R pass instead")
            tools.basis = tools.variances = None
    if settings.surface:
        tools.smooth = smooth_basis(db.faces, db.num_vertices)
    return tools


def fit_slot(db: FaceDatabase, shape: torch.Tensor, i: int, e: int, scan: PreparedScan, transform: Similarity,
             settings: ScanSettings, tools: FitTools) -> Tuple[torch.Tensor, Similarity, dict]:
    """Fit slot (i, e)'s estimate ``shape`` [n, 3] to its prepared ``scan`` from the model -> scan
    ``transform``: the model fit, the subspace fit, the surface fit, as ``tools`` hold them.
    Returns (the fitted shape [n, 3] float64 in the frame ``settings.frame`` judges, the transform
    from then on (the identity when the scan's frame is the model's), the slot's report)."""
    slot = db.slot_name(i, e)
    shape, report = shape.to(torch.float64), {}
    if tools.model is not None:
        shape, transform, report["model"] = _model_fit(db, i, e, shape, transform, settings, tools.model)
    if tools.basis is not None:
        fit = fit_subspace(scan, shape, tools.basis, tools.variances, transform, rho=settings.rho)
        shape, transform = fit.shape, fit.transform
        report["subspace"] = {"sigma_mm": fit.sigma, "inlier_share": fit.inlier_share,
                              "movement_mm": fit.movement, "components": int(tools.basis.shape[0])}
        log.debug("%s: subspace fit to %s (%d components): moved %.2f mm on average, noise %.2f mm, "
                  "%.0f%% of the template within %.1f mm", slot, scan.name, tools.basis.shape[0],
                  fit.movement, fit.sigma, 100 * fit.inlier_share, settings.rho)
    motion = mean_motion(transform, shape)
    frame = settings.frame if settings.frame != "auto" else \
        ("model" if motion <= SAME_FRAME_MM else "scan")
    if tools.smooth is not None:
        noise = scan_noise(scan)  # the discrepancy rule's floor: the fit must not explain the scan's noise
        surf = fit_surface(scan, shape, db.faces, transform, tools.smooth, db.landmark_indices, rho=settings.rho,
                           noise=noise or None)
        on_scan = surf.shape
        report["surface"] = {"sigma_mm": surf.sigma, "scan_noise_mm": noise, "inlier_share": surf.inlier_share,
                             "movement_mm": surf.movement, "components": int(tools.smooth[0].shape[1])}
        log.debug("%s: surface fit to %s: moved %.2f mm on average, noise %.2f mm, %.0f%% of the template "
                  "paired with the scan", slot, scan.name, surf.movement, surf.sigma, 100 * surf.inlier_share)
    else:
        on_scan = transform.apply(shape)
    if frame == "model":
        shape, transform = on_scan, Similarity.identity()
    else:
        shape = transform.inverse_apply(on_scan)
    report.update({"frame": frame, "alignment_motion_mm": motion})
    return shape, transform, report


def _model_fit(db: FaceDatabase, i: int, e: int, shape: torch.Tensor, transform: Similarity, settings: ScanSettings,
               model: MultilinearModel) -> Tuple[torch.Tensor, Similarity, dict]:
    """The multilinear model's fit to slot (i, e)'s scan from its own coefficients: (shape, transform, report)."""
    start = Fit(model.U_id[i:i + 1], model.U_exp[e:e + 1], None,
                torch.tensor([float(transform.s)], dtype=model.core.dtype), transform.R[None].to(model.core.dtype),
                transform.t[None].to(model.core.dtype), None, None, 0)
    scan = db.scans[(i, e)]
    fit = fit_scan(model, scan, db.landmark_indices, start=start, rho=settings.rho, scale=settings.scale,
                   prior_mean=(model.U_id[i], model.U_exp[e]), prior_weight=MODEL_PRIOR_WEIGHT)
    movement = float((fit.shapes[0].to(torch.float64) - shape).norm(dim=1).mean())
    report = {"movement_mm": movement, "ranks": list(model.ranks),
              **{k: fit.report[0][k] for k in ("scan_distance_mm", "coverage", "noise_mm", "rounds")
                 if k in fit.report[0]}}
    log.debug("%s: model fit to %s (ranks %s): moved %.2f mm on average, median distance to the scan %.2f mm",
              db.slot_name(i, e), scan.name, tuple(model.ranks), movement,
              fit.report[0].get("scan_distance_mm", float("nan")))
    return fit.shapes[0].to(torch.float64), fit.transform(0), report


def fit_scans(db: FaceDatabase, initial: torch.Tensor, state: ScanState, settings: ScanSettings,
              inplace: bool = False) -> torch.Tensor:
    """Fit every used corrupt slot to its scan (:func:`fit_slot`; ``settings.fit_method`` resolved,
    not ``"auto"``). Returns ``initial`` [d2, d3, n, 3] with those slots replaced by their fits (a
    new tensor, or ``initial`` itself with ``inplace``: no copy of the data's size); transforms, E_D
    and reports go into ``state``. A slot kept in the scan's frame (``settings.frame``) gets the
    identity transform from then on."""
    if settings.fit_method == "auto":
        raise ValueError("fit_scans needs a resolved scans.fit_method; choose_fit_method resolves 'auto'")
    tools = fit_tools(db, initial, settings)
    if tools.empty:
        return initial
    if not inplace:
        initial = initial.clone()
    for (i, e), scan in sorted(state.scans.items()):
        slot = db.slot_name(i, e)
        shape, transform, report = fit_slot(db, initial[i, e], i, e, scan, state.transforms[(i, e)], settings, tools)
        for part in ("model", "subspace", "surface"):
            if part in report:
                log.info("%s: %s fit to %s moved the estimate by %.2f mm on average", slot, part, scan.name,
                         report[part]["movement_mm"])
        d, _ = scan.nearest(transform.apply(shape))
        residuals = landmark_residuals(scan, transform.apply(shape), db.landmark_indices)
        report.update({
            "scan_distance_mm": float(d.median()),
            "coverage": float((d <= settings.rho).double().mean()),
            "landmark_residuals_mm": {name: (None if r != r else float(r))
                                      for name, r in zip(landmark_names(residuals.numel()), residuals.tolist())}})
        state.transforms[(i, e)] = transform
        initial[i, e] = shape.to(initial.dtype)
        state.data_energy[(i, e)] = DataTerm(scan, transform, settings.rho).value_and_grad(shape)[0]
        state.fits[(i, e)] = report
        log.info("%s: %s frame (the alignment moves the estimate by %.2f mm), median distance to the scan "
                 "%.2f mm, %.0f%% of the template within %.1f mm of it", slot, report["frame"],
                 report["alignment_motion_mm"], report["scan_distance_mm"], 100 * report["coverage"], settings.rho)
    return initial


def landmark_names(count: int):
    """The original tool's landmark names when there are 13 of them, else 'landmark_<k>'."""

    return LANDMARK_NAMES if count == len(LANDMARK_NAMES) else [f"landmark_{k}" for k in range(count)]
