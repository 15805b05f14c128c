"""Stage 3, the corrupt slots' scans: landmark alignment, ICP, the overlap check and the fit of
each slot's estimate to its scan, by the subspace fit or the model fit as self-validation on the
database's own faces chooses (:func:`choose_fit_method`; :mod:`rmm_torch.scans` holds the math).

All transforms map model coordinates to scan coordinates; the scan itself is never moved.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import torch

from ..database import LANDMARK_NAMES, FaceDatabase
from ..energies.data_term import DataTerm
from ..errors import DataError
from ..fitting import Fit, fit_scan
from ..geometry import Similarity, mean_motion
from ..model import MultilinearModel
from .alignment import PreparedScan, icp, landmark_alignment, landmark_residuals, overlap
from .subspace import fit_subspace, residual_subspace
from .surface import fit_surface, scan_noise, smooth_basis

log = logging.getLogger(__name__)

Slot = Tuple[int, int]


FIT_METHODS = ("subspace", "model", "both")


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
        fit_method: ``"subspace"``: the fit above; ``"model"``: the multilinear model learned from
            the estimate (corrupt slots completed as missing; one more tensor of the data's size) is
            fitted to the scan (:func:`rmm_torch.fitting.fit_scan`: landmarks, truncated
            point-to-plane pairs, pose and coefficients jointly), starting at the slot's own
            coefficients and pose, its prior centred there; ``"both"``: the model fit, then the
            subspace fit from it; ``"auto"`` (default): chosen per database among
            ``auto_candidates`` by self-validation on simulated scans of ``auto_probes`` of its
            registered shapes (:func:`choose_fit_method`, on at most ``auto_max_shapes`` slots).
            Which fit pays depends on the faces (README, measured): the subspace fit on the plain
            Surrey-model generator (30 x 7, 10% corrupt: 0.139 mm against 0.211 for ``both``) and
            the built-in faces (0.015 against 0.35), the model fit on real faces (the example's
            corrupt slot, covered region: 0.907 against 1.165) and on the harder Surrey-model
            variant (30 x 7, 25%: 2.23 against 3.34); its many coefficients follow the scan's noise
            where the subspace's few directions explain the faces.
        model_prior_weight: the model fit's prior weight (:func:`rmm_torch.fitting.fit_scan`'s
            ``prior_weight``, the prior centred at the slot's own coefficients). 1, the Bayesian
            weight for the estimated noise (10 until 2026-12-21). Measured on the harder
            Surrey-model variant, 30 x 7, seed 1 (README): the corrupt slots' median error at 1 /
            5 / 10 / 25 / 50% corrupt 2.50 / 2.15 / 2.57 / 2.09 / 2.28 mm against 2.36 / 2.07 /
            2.82 / 2.23 / 2.42 at 10; seed 2, 10%: 2.11 against 2.10; the example's real slot
            0.906 against 0.907. Offered to the self-validation as further candidates, 0.1, 1 and
            10 tied on its probes (median log-ratios 0.006-0.015) at four times its cost, so the
            weight is not chosen automatically.
        surface: after the subspace fit (or from the completion where there is none), fit the
            slot's surface to the scan by a smooth displacement field that keeps the estimate's
            correspondence (:func:`rmm_torch.scans.fit_surface`: truncated point-to-plane, robust
            landmarks, bending stiffness lowered step by step while the fit stays above the scan's
            noise, a tangential prior). Not in the paper. Off by default: it brings the surface
            onto the scan (normal error 0.17-0.22 -> 0.06 mm in a prototype on scans simulated in
            the model frame) but not the correspondence, and with the noise rule it changed
            nothing on the real-face self-validation, the harder Surrey generator or the real slot
            (README).
        surface_components, surface_stiffness, surface_tangential, landmark_sigma: the
            displacement basis' size, the stiffness schedule, the tangential prior's weight and the
            landmarks' noise (mm).
        surface_noise: the noise (mm) below which the surface fit's residual must not go (the
            discrepancy rule); None (default) estimates it from each scan
            (:func:`rmm_torch.scans.scan_noise`), 0 turns the rule off. Off, the fit follows a
            sparse scan's sampling (Surrey-model 30x7: 0.123 -> 0.233 mm) but reaches 1.06 mm on
            the example's noise-free real scan, where the estimate (0.12 mm, the mesh's
            curvature) stops it at once (README).
        frame: where the scan's coordinates are. ``"scan"``: the scan has its own frame, and the
            fitted shape is mapped back by the inverse of the estimated model -> scan transform.
            ``"model"``: the scan is already in the database's frame (as the original example's
            scan, and any scan a database's registrations were made on), and the fitted shape is
            kept where the scan puts it: the transform estimated from the completion only finds
            the correspondences, since its error is the completion's own rigid error (1.3 mm on
            the original example). ``"auto"`` (default): ``"model"`` when the transform moves the
            estimate by at most ``same_frame_mm`` on average, else ``"scan"``. The threshold is
            about twice the completion's rigid error measured by leave-one-out Procrustes on the
            example (0.4-0.9 mm); a scan misjudged either way carries a rigid error of that size.
            Measured (README): on the example's real scan the alignment moves the subspace fit by
            0.69 mm (the scan-free completion by 1.29 mm), and ``"model"`` makes the covered
            region's mean error 1.16 mm instead of 1.56 (scans ignored: 1.50). ``RMMConfig.paper()`` uses ``"scan"``, as the original does.
        refine: after the fit, also run the shape-wise E_C + w_D E_D + w_R E_R pass on the corrupt
            slots (they always get it when they were not fitted: ``fit`` and ``surface`` off, or no
            residual subspace without ``surface``). Off by default: on Surrey-model data it drags
            the fit away (README).
    """

    rho: float = 5.0
    scale: bool = False
    icp_iterations: int = 20
    min_overlap: float = 0.2
    fit: bool = True
    fit_components: int = 50
    fit_iterations: int = 10
    fit_method: str = "auto"
    auto_candidates: List[str] = field(default_factory=lambda: ["subspace", "both"])
    model_prior_weight: float = 1.0
    auto_probes: int = 6
    auto_max_shapes: int = 400
    surface: bool = False
    surface_components: int = 200
    surface_stiffness: List[float] = field(default_factory=lambda: [100.0, 30.0, 10.0, 3.0, 1.0, 0.3, 0.1, 0.03, 0.01])
    surface_tangential: float = 1.0
    landmark_sigma: float = 1.0
    surface_noise: Optional[float] = None
    frame: str = "auto"
    same_frame_mm: float = 1.5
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
        if self.surface_components < 1:
            raise ValueError(f"scans.surface_components must be >= 1, got {self.surface_components}")
        if not self.surface_stiffness or any(a < 0 for a in self.surface_stiffness):
            raise ValueError(f"scans.surface_stiffness must be a non-empty list of values >= 0, "
                             f"got {list(self.surface_stiffness)}")
        if self.surface_tangential < 0:
            raise ValueError(f"scans.surface_tangential must be >= 0, got {self.surface_tangential}")
        if self.surface_noise is not None and self.surface_noise < 0:
            raise ValueError(f"scans.surface_noise must be >= 0 (mm) or null, got {self.surface_noise}")
        if self.landmark_sigma <= 0:
            raise ValueError(f"scans.landmark_sigma must be > 0 (mm), got {self.landmark_sigma}")
        if self.fit_method not in FIT_METHODS + ("auto",):
            raise ValueError(f"scans.fit_method must be 'auto', 'subspace', 'model' or 'both', got '{self.fit_method}'")
        if not self.auto_candidates or any(m not in FIT_METHODS for m in self.auto_candidates):
            raise ValueError(f"scans.auto_candidates must be a non-empty list of {FIT_METHODS}, "
                             f"got {list(self.auto_candidates)}")
        if self.model_prior_weight < 0:
            raise ValueError(f"scans.model_prior_weight must be >= 0, got {self.model_prior_weight}")
        if self.auto_probes < 1:
            raise ValueError(f"scans.auto_probes must be >= 1, got {self.auto_probes}")
        if self.auto_max_shapes < 6:
            raise ValueError(f"scans.auto_max_shapes must be >= 6, got {self.auto_max_shapes}")
        if self.frame not in ("auto", "model", "scan"):
            raise ValueError(f"scans.frame must be 'auto', 'model' or 'scan', got '{self.frame}'")
        if self.same_frame_mm < 0:
            raise ValueError(f"scans.same_frame_mm must be >= 0 (mm), got {self.same_frame_mm}")


@dataclass
class ScanState:
    """The used corrupt slots: per slot its prepared scan and current model -> scan transform, E_D
    (mm^2, without w_D) of its current shape, and the subspace fit's report (fitted slots only)."""

    scans: Dict[Slot, PreparedScan] = field(default_factory=dict)
    transforms: Dict[Slot, Similarity] = field(default_factory=dict)
    data_energy: Dict[Slot, float] = field(default_factory=dict)
    fits: Dict[Slot, dict] = field(default_factory=dict)
    choice: Optional[dict] = None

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
        if share < settings.min_overlap:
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
        tools.basis, tools.variances = residual_subspace(db, settings.fit_components, centred=centred)
        if tools.basis.shape[0] == 0:
            if not quiet:
                log.warning("%s: the registered shapes leave no residual subspace (too few of them, or exactly "
                            "additive); %s", db.source, "the subspace fit is skipped" if settings.surface else
                            "the corrupt slots go through the shape-wise E_C + E_D + E_R pass instead")
            tools.basis = tools.variances = None
    if settings.surface:
        tools.smooth = smooth_basis(db.faces, db.num_vertices, settings.surface_components)
    return tools


def fit_slot(db: FaceDatabase, shape: torch.Tensor, i: int, e: int, scan: PreparedScan, transform: Similarity,
             settings: ScanSettings, tools: FitTools) -> Tuple[torch.Tensor, Similarity, dict]:
    """Fit slot (i, e)'s estimate ``shape`` [n, 3] to its prepared ``scan`` from the model -> scan
    ``transform``: the model fit, the subspace fit, the surface fit, as ``tools`` hold them.
    Returns (the fitted shape [n, 3] float64 in the frame ``settings.frame`` judges, the transform
    from then on (the identity when the scan's frame is the model's), the slot's report)."""
    slot = db.slot_name(i, e)
    shape, report = shape.to(torch.float64), {}
    model = tools.model
    if model is not None:
        start = Fit(model.U_id[i:i + 1], model.U_exp[e:e + 1], None,
                    torch.tensor([float(transform.s)], dtype=model.core.dtype), transform.R[None].to(model.core.dtype),
                    transform.t[None].to(model.core.dtype), None, None, 0)
        fit = fit_scan(model, db.scans[(i, e)], db.landmark_indices, start=start, rho=settings.rho,
                       scale=settings.scale, prior_mean=(model.U_id[i], model.U_exp[e]),
                       prior_weight=settings.model_prior_weight)
        movement = float((fit.shapes[0].to(torch.float64) - shape).norm(dim=1).mean())
        shape, transform = fit.shapes[0].to(torch.float64), fit.transform(0)
        report["model"] = {"movement_mm": movement, "ranks": list(model.ranks),
                           **{k: fit.report[0][k] for k in ("scan_distance_mm", "coverage", "noise_mm", "rounds")
                              if k in fit.report[0]}}
        log.debug("%s: model fit to %s (ranks %s): moved %.2f mm on average, median distance to the scan %.2f mm",
                  slot, scan.name, tuple(model.ranks), movement, fit.report[0].get("scan_distance_mm", float("nan")))
    if tools.basis is not None:
        fit = fit_subspace(scan, shape, tools.basis, tools.variances, transform, settings.fit_iterations, settings.rho)
        shape, transform = fit.shape, fit.transform
        report["subspace"] = {"sigma_mm": fit.sigma, "inlier_share": fit.inlier_share,
                              "movement_mm": fit.movement, "components": int(tools.basis.shape[0])}
        log.debug("%s: subspace fit to %s (%d components): moved %.2f mm on average, noise %.2f mm, "
                  "%.0f%% of the template within %.1f mm", slot, scan.name, tools.basis.shape[0],
                  fit.movement, fit.sigma, 100 * fit.inlier_share, settings.rho)
    motion = mean_motion(transform, shape)
    frame = settings.frame if settings.frame != "auto" else \
        ("model" if motion <= settings.same_frame_mm else "scan")
    if tools.smooth is not None:
        noise = scan_noise(scan) if settings.surface_noise is None else settings.surface_noise
        surf = fit_surface(scan, shape, db.faces, transform, tools.smooth, db.landmark_indices,
                           tuple(settings.surface_stiffness), rho=settings.rho,
                           landmark_sigma=settings.landmark_sigma, tangential=settings.surface_tangential,
                           noise=noise or None, rounds=2)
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
