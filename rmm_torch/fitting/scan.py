"""The fit of a learned model to a raw, partial scan in its own frame and sampling, and the plain
nearest-neighbour fit it is measured against.

:func:`fit_scan`:

1. **Landmarks**: the scan's landmark rows are points of a :class:`rmm_torch.landmarks.LandmarkSet`
   (the canonical 13, iBUG-68 or its 51 inner points, or any set; default: the model's set,
   narrowed to the scan's row count). Before anything moves, the landmarks are checked against
   the mean face with and without left and right exchanged: where the mirror fits far better, the
   fit stops with a one-line :class:`DataError` (``mirror_landmarks=True`` exchanges them).
2. **Alignment**: a rigid (``scale``: similarity) transform from the mean face's landmarks to the
   scan's present ones (at least 3; or a given ``transform``, model -> scan), then
   Levenberg-Marquardt steps on the landmarks alone (coefficients and pose): the landmark-only fit.
   Its leave-one-out residuals give the landmarks' noise, unless ``landmark_sigma`` is given
   (:mod:`.scan_landmarks`).
3. **Rounds**: correspondences, each model vertex's nearest scan point, kept only if within ``rho``
   mm, its normal agrees with the model's (|cos| >= ``normal_agreement``), it is not on the scan's
   border or a hole's (meshes), and its point-to-plane residual is within ``outlier_sigmas``
   robust standard deviations (occluders in front of the face, spikes, holes); then one
   Levenberg-Marquardt step, jointly in the coefficients and the pose, of

       sum_k (m_k . (T(x_k) - q_k))^2 / noise^2 + sum_l c_l |T(x_l) - p_l|^2 / landmark_sigma^2
       + sum_v |P_v (T(x_v) - a_v)|^2 / anchor_scale^2 + prior_weight * prior

   with the landmarks' Cauchy weights c_l = 1 / (1 + (|res_l| / 3 landmark_sigma)^2), ``noise``
   estimated each round (1.4826 x the median |residual|, at least 0.05 mm) unless given, and the
   tangential anchor: P_v projects onto the tangent plane at a_v, the landmark-only fit's vertex,
   and C_v is that vertex's tangential covariance under the linearised landmark-only posterior
   (pose included). Point-to-plane data say nothing along the surface, so without the anchor the
   face slides along it (docs/fitting.md: the oracle bound); the anchor keeps the landmarks'
   correspondence where they know it. It needs ``NOISE_MIN_LANDMARKS`` landmarks.
4. **The placement check**: a fit from scratch whose normals mostly disagree with the scan's (a
   face placed backwards), or that reaches too little of the scan, ends in :class:`FitError`.

Shapes come back in the model's frame; ``transform()`` and ``posed()`` place them on the scan.
Cost per round: one kd-tree query of the n vertices, O(n log m), plus O(k P^2) for k pairs and
P = m2 + m3 + 6 parameters (k = n with the anchor).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from ..database import Scan
from ..energies.data_term import RHO
from ..errors import DataError, FitError
from ..geometry import Similarity, fit_similarity, mesh_boundary_vertices
from ..landmarks import LandmarkSet
from ..model import MultilinearModel
from ..scans.alignment import PreparedScan
from .common import Fit, _check_prior, _jacobian, _lm_solve, _normal_equations, _prior, _prior_terms, _step
from .registered import fit_registered
from .scan_landmarks import (MIRROR_RATIO, ScanLandmarks, leave_one_out_noise, mirror_check, mirror_error, mirrored,
                             resolve_set, split_landmarks)

# The coefficient prior's weight of a fit from the mean face (the training coefficients' spread):
# strong, since a new face's scan alone lets the coefficients wander where it has holes (docs/fitting.md);
# the corrupt-scan stage, which starts at a slot's own coefficients, uses scans.fit.MODEL_PRIOR_WEIGHT.
PRIOR_WEIGHT = 10.0
# The landmarks' Cauchy scale, in landmark_sigma: a landmark 3 sigma off counts half, a wrong one little.
LM_CAUCHY = 3.0
#: the landmark noise (mm) where it cannot be estimated (a fit from ``start``, fewer than 4 landmarks)
LANDMARK_SIGMA = 2.0
#: the tangential anchor's looseness: a vertex may slide along the surface by this many standard
#: deviations of the landmark-only fit's own uncertainty there at the cost of one noise sigma; 2 holds
#: the surface 12-25% off it, 8 lets the face slide (docs/fitting.md, "Sliding")
ANCHOR_SCALE = 4.0
#: the landmarks' noise is estimated from at least this many (fewer: LANDMARK_SIGMA): with fewer, each
#: landmark's leverage is near 1 and its leave-one-out residual says little (docs/fitting.md)
NOISE_MIN_LANDMARKS = 10
#: the anchor's smallest tangential standard deviation (mm), where the landmark-only fit is sure
ANCHOR_FLOOR_MM = 0.5
#: a fit from scratch fails where fewer than this share of its paired normals face the scan's way
#: (good fits to point clouds: 0.91 and more; turned-round placements: 0.05-0.6; docs/fitting.md)
MIN_NORMAL_AGREEMENT = 0.75
#: ... or where fewer than this share of the model's vertices found a pair (docs/fitting.md)
MIN_COVERAGE = 0.1
#: ... or where its landmarks end, by the median, this many landmark sigmas and at least
#: LANDMARK_FAIL_MM from the scan's (good fits: 1.2-1.5 sigmas, up to 9 mm with 6 landmarks of an
#: expression the model lacks; a placement that slid off the face: 30 mm and more)
LANDMARK_FAIL_SIGMAS = 4.0
LANDMARK_FAIL_MM = 15.0
#: a given transform may place the landmarks this many times as far as their own landmark-only fit,
#: plus the slack (mm), before it is refused: a turned-round face puts them 40-70 mm off
TRANSFORM_AGREEMENT = 3.0
TRANSFORM_SLACK_MM = 10.0


class _ScanTerms:
    """The scan fit's energy with frozen correspondences, its rows and its value.

    landmarks: (LandmarkSet [l], positions [l, 3]) or None; anchor: (positions a [n, 3] on the
    scan, tangent frames [n, 2, 3]) or None."""

    def __init__(self, model, prior, prior_weight, pose, landmarks, landmark_sigma, anchor_scale):
        self.model, self.prior, self.prior_weight, self.pose = model, prior, prior_weight, pose
        self.landmarks, self.landmark_sigma, self.anchor_scale = landmarks, landmark_sigma, anchor_scale
        self.anchor = None

    def posed(self, w_id, w_exp, s, R, t):
        return s[:, None, None] * self.model(w_id, w_exp) @ R.transpose(1, 2) + t[:, None]

    def residuals(self, params, pairs, lm_weights):
        """(rows' residuals [1, R], weights [1, R]) of the point-to-plane pairs, the landmarks and the anchor."""
        y = self.posed(*params)[0]
        parts, weights = [], []
        if pairs is not None:
            keep, q, frame, pair_weights = pairs
            parts.append(torch.einsum("kac,kc->ka", frame, y[keep] - q).reshape(-1))
            weights.append(pair_weights.reshape(-1))
        if self.landmarks is not None:
            points, lpos = self.landmarks
            parts.append((points.positions(y) - lpos).reshape(-1))
            weights.append((lm_weights / self.landmark_sigma ** 2).repeat_interleave(3))
        if self.anchor is not None and pairs is not None:
            a, tangents = self.anchor  # tangents [n, 2, 3], whitened by the landmark-only fit's covariance
            parts.append(torch.einsum("vkc,vc->vk", tangents, y - a).reshape(-1))
            weights.append(y.new_full((2 * len(a),), 1.0 / self.anchor_scale ** 2))
        if not parts:
            return y.new_zeros(1, 0), y.new_zeros(1, 0)
        return torch.cat(parts)[None], torch.cat(weights)[None]

    def energy(self, params, pairs, lm_weights) -> torch.Tensor:
        r, w = self.residuals(params, pairs, lm_weights)
        return (w * r * r).sum(1) + _prior_terms(params[0], params[1], self.prior, self.prior_weight, self.pose)[2]

    def landmark_jacobian(self, J_vertices: torch.Tensor) -> torch.Tensor:
        """[l, 3, P] the landmarks' rows from the rows of their triangles' vertices [3l, 3, P]."""
        l = len(self.landmarks[0])
        bary = self.landmarks[0].barycentric.to(J_vertices.device, J_vertices.dtype)
        return torch.einsum("lk,lkap->lap", bary, J_vertices.reshape(l, 3, 3, -1))

    def rows(self, params, pairs):
        """[1, R, P] the Jacobian of :meth:`residuals`' rows, and the posed centre the pose turns about."""
        w_id, w_exp, s, R, t = params
        y = self.posed(*params)
        centre = y[0].mean(0)[None]
        anchor = self.anchor is not None and pairs is not None
        ids = [pairs[0]] if pairs is not None else []
        if self.landmarks is not None:
            ids.append(self.landmarks[0].triangles.reshape(-1).to(y.device))  # each point's triangle
        if anchor:
            ids.append(torch.arange(y.shape[1], device=y.device))
        J = _jacobian(self.model, w_id, w_exp, s, R, y, centre, self.pose, torch.cat(ids))[0]  # [k, 3, P]
        rows, at = [], 0
        if pairs is not None:
            k = pairs[0].numel()
            rows.append(torch.einsum("kac,kcp->kap", pairs[2], J[:k]).reshape(3 * k, -1))
            at = k
        if self.landmarks is not None:
            l3 = 3 * len(self.landmarks[0])
            rows.append(self.landmark_jacobian(J[at:at + l3]).reshape(-1, J.shape[-1]))
            at += l3
        if anchor:
            rows.append(torch.einsum("vkc,vcp->vkp", self.anchor[1], J[at:]).reshape(-1, J.shape[-1]))
        return torch.cat(rows)[None], centre

    def step(self, params, pairs, lm_weights, damping):
        """One Levenberg-Marquardt step; returns (params, energy, damping), the step undone if E rose."""
        w_id, w_exp, s, R, t = params
        J, centre = self.rows(params, pairs)
        r, w = self.residuals(params, pairs, lm_weights)
        H, g = _normal_equations(J, r, w)
        ph, pg, prior_value = _prior_terms(w_id, w_exp, self.prior, self.prior_weight, self.pose)
        E = (w * r * r).sum(1) + prior_value  # the energy at params, from the rows already built
        for _ in range(8):
            cand = _step(w_id, w_exp, s, R, t, _lm_solve(H, g + pg, ph, damping), centre, self.pose)
            E_new = self.energy(cand, pairs, lm_weights)
            if bool(E_new <= E):
                return cand, E_new, (damping / 10).clamp_min(1e-12)
            damping = damping * 10
        return params, E, damping


def fit_scan(model: MultilinearModel, scan: Scan, landmarks=None, *,
             prior_weight: float = PRIOR_WEIGHT, noise: Optional[float] = None, iterations: int = 15, rho: float = RHO,
             landmark_sigma: Optional[float] = None, scale: bool = False, transform: Optional[Similarity] = None,
             normal_agreement: float = 0.5, outlier_sigmas: float = 3.0, tangential_weight: float = 0.0,
             start: Optional[Fit] = None, refine_pose: bool = True, tolerance_mm: float = 0.01,
             prior_mean: Optional[Tuple[torch.Tensor, torch.Tensor]] = None, hold_out: Sequence[str] = (),
             mirror_landmarks: bool = False, anchor_scale: Optional[float] = ANCHOR_SCALE) -> Fit:
    """Fit the model to a raw, partial scan in its own frame and sampling (the algorithm: module docstring).

    Args:
        scan: the scan (vertices [m, 3], optional faces, landmarks [L, 3] with NaN rows absent).
        landmarks: the template points of the scan's landmark rows: a LandmarkSet, [L] vertex ids,
            or a convention name (``canonical``, ``ibug68``, ``ibug51``) of the model's set; default
            the model's set (narrowed to a convention with L points).
        hold_out: names of landmarks the fit does not use; ``report`` gives their errors.
        mirror_landmarks: exchange left and right labels first (a scan annotated the other way).
        transform: model -> scan placement to start from instead of the landmarks' (``scale``: similarity).
        iterations, tolerance_mm: at most that many rounds, fewer once the shape moves less than that.
        rho, normal_agreement, outlier_sigmas: a pair's acceptance (distance, |cos| of normals, robust sigmas).
        noise, landmark_sigma: the point-to-plane and landmark noise in mm (estimated when None).
        anchor_scale: the tangential anchor's looseness (None: off; off with ``start``, which has no
            landmark-only fit, and with fewer than ``NOISE_MIN_LANDMARKS`` landmarks, which place it badly).
        start: a previous :class:`Fit` to start from (tracking); refine_pose: False keeps the pose fixed.
        prior_mean: (w_id [m2], w_exp [m3]) the prior's centre instead of the training coefficients' mean.
        tangential_weight: w > 0 adds w times the tangential part of each pair's offset (w = 1:
            point-to-point); off by default, measured worse (docs/fitting.md).
    Returns:
        :class:`Fit` with B = 1 and ``report[0]``: ``scan_distance_mm`` (median point-to-plane
        distance over accepted pairs), ``coverage`` (share of model vertices with an accepted pair),
        ``noise_mm``, ``landmark_sigma_mm``, ``landmark_residuals_mm`` and
        ``held_out_errors_mm`` (by name; None where absent), ``normal_agreement``, ``rounds``.
    Raises:
        DataError: bad input, too few landmarks, mirrored landmark labels.
        FitError: a fit from scratch whose placement failed (see the module docstring).
    """
    _check_scan_options(prior_weight, noise, iterations, rho, landmark_sigma, outlier_sigmas, normal_agreement,
                        anchor_scale)
    device, dtype = model.core.device, model.core.dtype
    lset = resolve_set(model, scan, landmarks)
    if mirror_landmarks and lset is not None:
        scan = mirrored(scan, lset)
    lms = None if lset is None else split_landmarks(lset, scan, hold_out, device, dtype)
    prior = _centred_prior(model, prior_mean, dtype, device)
    pose = ("similarity" if scale else "rigid") if refine_pose else "none"
    lm_rms = lambda points, positions: _landmark_only_rms(model, prior, prior_weight, pose, points, positions,  # noqa: E731
                                                          scale, scan.name)
    verdict = mirror_check(lms, lm_rms, scan.name) if lms is not None and start is None else None
    if transform is None and start is not None:
        transform = start.transform(0)
    elif transform is not None and lms is not None and len(lms.points) >= 3 and start is None:
        _transform_check(model, prior, lms, transform, lm_rms, scan.name)
    plan = _Plan(model, lset, prior, pose, scale, transform, start, dict(
        prior_weight=prior_weight, landmark_sigma=landmark_sigma, anchor_scale=anchor_scale, rho=rho,
        normal_agreement=normal_agreement, outlier_sigmas=outlier_sigmas, noise=noise,
        tangential_weight=tangential_weight, iterations=iterations, tolerance_mm=tolerance_mm))
    return plan.fit(scan, lms, verdict, hold_out)


@dataclass
class _Plan:
    """One scan fit's fixed choices, to run with the landmarks as given or swapped."""

    model: MultilinearModel
    lset: Optional[LandmarkSet]
    prior: tuple
    pose: str
    scale: bool
    transform: Optional[Similarity]
    start: Optional[Fit]
    options: dict

    def fit(self, scan: Scan, lms, verdict: Optional[dict], hold_out: Sequence[str]) -> Fit:
        """The fit with the landmarks as given; where the mirror check was ambiguous or the fit
        failed, the swapped labels are fitted too, and a clearly better fit with them is the
        mirror's one-line error."""
        result, failure = self.attempt(scan, lms)
        lset = self.lset
        sided = lms is not None and self.start is None and bool((lset.mirror_index() != torch.arange(len(lset))).any())
        if sided and ((verdict is not None and verdict["ambiguous"]) or failure is not None):
            swapped = mirrored(scan, lset)
            alternative, _ = self.attempt(swapped, split_landmarks(lset, swapped, hold_out, lms.positions.device,
                                                                   lms.positions.dtype))
            if alternative is not None and (result is None or _landmark_median(alternative) < MIRROR_RATIO
                                            * _landmark_median(result)):
                raise mirror_error(scan.name, verdict or {"given_rms_mm": _landmark_median(result) if result else None,
                                                          "mirrored_rms_mm": _landmark_median(alternative)})
        if failure is not None:
            raise failure
        return result

    def attempt(self, scan: Scan, lms) -> Tuple[Optional[Fit], Optional[FitError]]:
        """(fit, None), or (None, the FitError) where the placement failed."""
        try:
            return self.run(scan, lms), None
        except FitError as exc:
            return None, exc

    def run(self, scan: Scan, lms) -> Fit:
        model, o, start = self.model, self.options, self.start
        device, dtype = model.core.device, model.core.dtype
        w_id, w_exp = self.prior[0][None].clone(), self.prior[2][None].clone()
        T = self.transform or _landmark_alignment(model, scan, self.lset, lms, w_id, w_exp, self.scale)
        params = (w_id, w_exp, torch.tensor([T.s], dtype=dtype, device=device), T.R[None].to(device, dtype),
                  T.t[None].to(device, dtype))
        if start is not None:
            params = tuple(v[:1].detach().to(device, dtype) for v in (start.w_id, start.w_exp, start.scale,
                                                                        start.rotation, start.translation))
        terms = _ScanTerms(model, self.prior, o["prior_weight"], self.pose,
                           None if lms is None else (lms.points, lms.positions),
                           o["landmark_sigma"] if o["landmark_sigma"] is not None else LANDMARK_SIGMA, o["anchor_scale"])
        fit = _ScanFit(model, scan, PreparedScan(scan), terms, o["rho"], o["normal_agreement"], o["outlier_sigmas"],
                       o["noise"], o["tangential_weight"])
        with torch.no_grad():
            if lms is not None and len(lms.points) >= 3 and start is None:
                params = fit.landmark_only(params, estimate_sigma=o["landmark_sigma"] is None)
                if o["anchor_scale"] is not None and len(lms.points) >= NOISE_MIN_LANDMARKS:
                    fit.set_anchor(params)
            params, state, sigma, rounds, energy = fit.rounds(params, o["iterations"], o["tolerance_mm"])
        result = fit.result(params, state, sigma, rounds, energy, self.lset, lms)
        if start is None:
            _placement_check(scan.name, result.report[0])
        return result


def _landmark_median(fit: Fit) -> float:
    used = [r for r in fit.report[0]["landmark_residuals_mm"].values() if r is not None]
    return float(np.median(used)) if used else float("inf")


def _check_scan_options(prior_weight, noise, iterations, rho, landmark_sigma, outlier_sigmas, normal_agreement,
                        anchor_scale):
    _check_prior(prior_weight, noise)
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    for name, value in (("rho", rho), ("landmark_sigma", landmark_sigma), ("outlier_sigmas", outlier_sigmas),
                        ("anchor_scale", anchor_scale)):
        if value is not None and not value > 0:
            raise ValueError(f"{name} must be > 0, got {value}")
    if not 0 <= normal_agreement <= 1:
        raise ValueError(f"normal_agreement must be in [0, 1], got {normal_agreement}")


def _landmark_only_rms(model, prior, prior_weight, pose, points, positions, scale, name) -> float:
    """RMS (mm) of the landmark-only fit of the model to ``positions`` [l, 3] of ``points``."""
    lms = ScanLandmarks(points, positions, None, None)
    w_id, w_exp = prior[0][None].clone(), prior[2][None].clone()
    T = _landmark_alignment(model, None, points, lms, w_id, w_exp, scale, name)
    dtype, device = positions.dtype, positions.device
    params = (w_id, w_exp, torch.tensor([T.s], dtype=dtype, device=device), T.R[None].to(device, dtype),
              T.t[None].to(device, dtype))
    terms = _ScanTerms(model, prior, prior_weight, pose, (lms.points, lms.positions), LANDMARK_SIGMA, None)
    damping = torch.full((1,), 1e-4, dtype=dtype, device=device)
    with torch.no_grad():
        for _ in range(3):
            params, _, damping = terms.step(params, None, torch.ones(len(points), dtype=dtype, device=device), damping)
        residual = lms.points.positions(terms.posed(*params)[0]) - lms.positions
    return float(residual.pow(2).sum(1).mean().sqrt())


def _transform_check(model, prior, lms, transform: Similarity, lm_rms, name: str) -> None:
    """A given ``transform`` must agree with the landmarks: a :class:`DataError` where it puts the
    mean face's landmarks far from the scan's (a flipped or stale placement)."""
    mean_face = model(prior[0][None], prior[2][None])[0].detach().to("cpu", torch.float64)
    given = float((transform.apply(lms.points.positions(mean_face)) - lms.positions.cpu().to(torch.float64))
                  .pow(2).sum(1).mean().sqrt())
    own = lm_rms(lms.points, lms.positions)
    if given > TRANSFORM_AGREEMENT * own + TRANSFORM_SLACK_MM:
        raise DataError(f"{name}: the given transform puts the model's landmarks {given:.1f} mm (RMS) from the scan's, "
                        f"against {own:.1f} mm when they place it themselves: the transform (flipped, or from "
                        "another scan?) or the landmarks are wrong")


def _placement_check(name: str, report: dict) -> None:
    agree, coverage = report["normal_agreement"], report["coverage"]
    used = [r for r in report["landmark_residuals_mm"].values() if r is not None]
    if used and float(np.median(used)) > max(LANDMARK_FAIL_SIGMAS * report["landmark_sigma_mm"], LANDMARK_FAIL_MM):
        raise FitError(f"{name}: the fit failed: its landmarks end {float(np.median(used)):.1f} mm (median) from the "
                       f"scan's, over {LANDMARK_FAIL_SIGMAS:g}x their noise ({report['landmark_sigma_mm']:.1f} mm; "
                       "check the landmarks or the transform)")
    if agree is not None and agree < MIN_NORMAL_AGREEMENT:
        raise FitError(f"{name}: the fit failed: only {100 * agree:.0f}% of its normals face the way the scan's do "
                       "(the face is placed backwards or through the scan; check the landmarks or the transform)")
    if coverage < MIN_COVERAGE:
        raise FitError(f"{name}: the fit failed: only {100 * coverage:.0f}% of the model's vertices reach the scan "
                       "(check the landmarks or the transform)")


def _centred_prior(model, prior_mean, dtype, device):
    """The coefficient prior (mu_id, precision_id, mu_exp, precision_exp), centred on ``prior_mean`` if given."""
    prior = _prior(model, dtype, device)
    if prior_mean is None:
        return prior
    prior = (prior_mean[0].reshape(-1).to(device, dtype), prior[1], prior_mean[1].reshape(-1).to(device, dtype),
             prior[3])
    if prior[0].numel() != prior[1].numel() or prior[2].numel() != prior[3].numel():
        raise ValueError(f"prior_mean must have {prior[1].numel()} identity and {prior[3].numel()} expression "
                         f"coefficients, got {prior[0].numel()} and {prior[2].numel()}")
    return prior


def _landmark_alignment(model, scan, lset, lms, w_id, w_exp, scale, name=None) -> Similarity:
    """The rigid (``scale``: similarity) transform of the mean face's landmarks onto the scan's."""
    name = name or scan.name
    if lms is None or len(lms.points) < 3:
        got = 0 if lms is None else len(lms.points)
        why = ("the model has no landmark points (give landmarks=)" if lset is None and scan.landmarks is not None
               else "the scan has no landmarks" if scan.landmarks is None else f"{got} usable landmarks")
        raise DataError(f"{name}: cannot place the model on the scan: {why}; at least 3 landmarks, "
                        "or an initial transform, are needed")
    x = model(w_id, w_exp)[0].detach().to("cpu", torch.float64)
    try:
        return fit_similarity(lms.points.positions(x), lms.positions.cpu().to(torch.float64), scale=scale)
    except ValueError as exc:
        raise DataError(f"{name}: cannot align the landmarks ({exc})") from None


class _ScanFit:
    """The rounds of one scan fit: pairs, landmark weights and Levenberg-Marquardt steps."""

    def __init__(self, model, scan, prepared, terms, rho, normal_agreement, outlier_sigmas, noise, tangential_weight):
        self.model, self.scan, self.prepared, self.terms = model, scan, prepared, terms
        self.rho, self.normal_agreement, self.outlier_sigmas = rho, normal_agreement, outlier_sigmas
        self.noise, self.tangential_weight = noise, tangential_weight
        self.faces = model.faces.cpu().numpy()
        self.border = (mesh_boundary_vertices(scan.faces.numpy(), len(prepared.vertices))
                       if scan.faces is not None and len(scan.faces) else None)
        self.device, self.dtype = model.core.device, model.core.dtype
        self.damping = torch.full((1,), 1e-4, dtype=self.dtype, device=self.device)
        self.fixed_weights = None
        mean = model.mean.detach().to("cpu", torch.float64)
        self.outward_sign = 1.0 if float(((mean - mean.mean(0)) * _mesh_normals(mean, self.faces)).sum()) >= 0 else -1.0

    def landmark_weights(self, params):
        """[l] the landmarks' weights: Cauchy weights of the current residuals (a wrong landmark
        counts little), or all 1 in a fit from scratch with fewer than ``NOISE_MIN_LANDMARKS``:
        too few to tell a wrong landmark, and the surface's thousands of pairs would discount
        the right ones (docs/fitting.md, "Noise")."""
        landmarks = self.terms.landmarks
        if landmarks is None:
            return None
        if self.fixed_weights is not None:
            return self.fixed_weights
        res = (landmarks[0].positions(self.terms.posed(*params)[0]) - landmarks[1]).norm(dim=1)
        return 1.0 / (1.0 + (res / (LM_CAUCHY * self.terms.landmark_sigma)) ** 2)

    def pairs(self, params):
        T = Similarity(float(params[2][0]), params[3][0].detach().to("cpu", torch.float64),
                       params[4][0].detach().to("cpu", torch.float64))
        x = self.model(params[0], params[1])[0].detach().to("cpu", torch.float64)
        return _pairs(self.prepared, x, self.faces, T, self.rho, self.normal_agreement, self.outlier_sigmas,
                      self.border, self.noise, self.outward_sign)

    def pair_terms(self, state, sigma):
        return _pair_terms(state, sigma, self.tangential_weight, self.device, self.dtype)

    def step(self, params, pairs):
        params, _, self.damping = self.terms.step(params, pairs, self.landmark_weights(params), self.damping)
        return params

    def landmark_only(self, params, estimate_sigma: bool):
        """The landmark-only fit: three steps, then (``estimate_sigma``, ``NOISE_MIN_LANDMARKS`` or
        more) the noise from its leave-one-out residuals and three more steps weighted by it. Once:
        re-estimating from the reweighted fit feeds back (a looser fit, larger residuals)."""
        for _ in range(3):
            params = self.step(params, None)
        count = len(self.terms.landmarks[0])
        if count < NOISE_MIN_LANDMARKS:  # too few to tell a wrong landmark: all count
            self.fixed_weights = torch.ones(count, dtype=self.dtype, device=self.device)
            return params
        if not estimate_sigma:
            return params
        self.terms.landmark_sigma, _ = self._landmark_noise(params)
        for _ in range(3):
            params = self.step(params, None)
        return params

    def _landmark_noise(self, params):
        J, _ = self.terms.rows(params, None)
        points, lpos = self.terms.landmarks
        r = points.positions(self.terms.posed(*params)[0]) - lpos
        ph = _prior_terms(params[0], params[1], self.terms.prior, self.terms.prior_weight, self.terms.pose)[0][0]
        w = self.landmark_weights(params).sqrt()  # the Cauchy weights scale the rows, as in the fit
        return leave_one_out_noise(J[0].reshape(len(points), 3, -1) * w[:, None, None], r * w[:, None],
                                   self.terms.landmark_sigma, ph)

    def set_anchor(self, params):
        """Anchor each vertex along the surface at the landmark-only fit's posed position, as
        firmly as that fit knows it: the tangent rows are whitened by the vertex's tangential
        covariance under the linearised landmark-only posterior (few or noisy landmarks: a loose
        anchor; the pose's uncertainty included)."""
        terms = self.terms
        y = terms.posed(*params)[0]
        x = self.model(params[0], params[1])[0].detach().to("cpu", torch.float64)
        m = (_mesh_normals(x, self.faces) @ params[3][0].detach().to("cpu", torch.float64).T)
        tangents = _frames(m)[:, 1:].to(self.device, self.dtype)  # [n, 2, 3]
        J_lm, _ = terms.rows(params, None)
        _, w = terms.residuals(params, None, self.landmark_weights(params))
        ph = _prior_terms(params[0], params[1], terms.prior, terms.prior_weight, terms.pose)[0][0]
        A = (J_lm[0] * w[0, :, None]).T @ J_lm[0] + torch.diag(ph)
        centre = y.mean(0)[None]
        J = _jacobian(self.model, params[0], params[1], params[2], params[3], y[None], centre, terms.pose)[0]
        tj = torch.einsum("vkc,vcp->vkp", tangents, J)                                   # [n, 2, P]
        cov = tj @ torch.linalg.solve(A, tj.reshape(-1, tj.shape[-1]).T).T.reshape(tj.shape).transpose(1, 2)
        cov = cov + ANCHOR_FLOOR_MM ** 2 * torch.eye(2, dtype=cov.dtype, device=cov.device)
        L = torch.linalg.cholesky(torch.linalg.inv(cov))                                 # cov^-1 = L L^T
        self.terms.anchor = (y.detach().clone(), L.transpose(1, 2) @ tangents)

    def rounds(self, params, iterations, tolerance_mm):
        """(params, last pairs, noise, rounds, energy) after the rounds of pairs and steps."""
        state, rounds, sigma = None, 0, float("nan")
        self.damping.fill_(1e-4)  # a new energy: the landmark-only steps' damping says nothing of it
        for rounds in range(1, iterations + 1):
            state = self.pairs(params)
            if state is None:
                raise DataError(f"{self.scan.name}: no model vertex is within {self.rho} mm of the scan after the "
                                "alignment (wrong landmarks, or a scan of something else?)")
            sigma = state["sigma"]
            before = self.model(params[0], params[1])
            params = self.step(params, self.pair_terms(state, sigma))
            if float((self.model(params[0], params[1]) - before).norm(dim=-1).mean()) < tolerance_mm:
                break
        state = self.pairs(params)
        if state is not None:
            sigma = state["sigma"]
        pairs = None if state is None else self.pair_terms(state, sigma)
        return params, state, sigma, rounds, self.terms.energy(params, pairs, self.landmark_weights(params))

    def result(self, params, state, sigma, rounds, energy, lset, lms) -> Fit:
        w_id, w_exp, s, R, t = params
        n = self.model.num_vertices
        residuals = torch.full((1, n), float("nan"), dtype=self.dtype, device=self.device)
        report = {"rounds": rounds, "noise_mm": float(sigma), "coverage": 0.0, "scan_distance_mm": None,
                  "normal_agreement": None, "landmark_sigma_mm": float(self.terms.landmark_sigma)}
        if state is not None:
            keep = state["keep"]
            residuals[0, keep.to(self.device)] = state["d"][keep].to(self.device, self.dtype)
            report.update(coverage=keep.numel() / n, scan_distance_mm=float(state["r"][keep].abs().median()),
                          normal_agreement=state["agreement"])
        posed = self.terms.posed(*params)[0].cpu().to(torch.float64)
        lm = {}
        if lset is not None and self.prepared.landmarks is not None:
            res = (lset.positions(posed) - self.prepared.landmarks).norm(dim=1)
            lm = {name: (None if r != r else float(r)) for name, r in zip(lset.names, res.tolist())}
        report["landmark_residuals_mm"] = lm
        held = {}
        if lms is not None and lms.held_points is not None:
            res = (lms.held_points.positions(posed) - lms.held_positions.cpu().to(torch.float64)).norm(dim=1)
            held = dict(zip(lms.held_points.names, res.tolist()))
            for name in held:
                lm.pop(name, None)
        report["held_out_errors_mm"] = held
        return Fit(w_id, w_exp, self.model(w_id, w_exp), s, R, t, residuals, energy, rounds, [report])


def _mesh_normals(x: torch.Tensor, faces: np.ndarray) -> torch.Tensor:
    """[n, 3] area-weighted unit vertex normals of the model mesh x [n, 3] (for the normal check)."""
    f = torch.from_numpy(faces)
    tri = x[f]
    fn = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = torch.zeros_like(x)
    for c in range(3):
        out.index_add_(0, f[:, c], fn)
    return out / out.norm(dim=1, keepdim=True).clamp_min(1e-300)


def _frames(m: torch.Tensor) -> torch.Tensor:
    """[k, 3, 3] orthonormal frames, rows: the unit normal m [k, 3], then two tangents."""
    helper = torch.zeros_like(m)
    helper[torch.arange(len(m)), m.abs().argmin(1)] = 1.0
    t1 = torch.linalg.cross(m, helper)
    t1 = t1 / t1.norm(dim=1, keepdim=True)
    return torch.stack([m, t1, torch.linalg.cross(m, t1)], 1)


def _pair_terms(state, sigma: float, tangential_weight: float, device, dtype):
    """(keep [k], q [k, 3], frame [k, 3, 3] rows normal, tangent, tangent; weights [k, 3])."""
    m = state["m"]
    frame = _frames(m)
    weights = torch.tensor([1.0, tangential_weight, tangential_weight], dtype=torch.float64).expand(len(m), 3) / sigma ** 2
    return (state["keep"].to(device), state["q"].to(device, dtype), frame.to(device, dtype), weights.to(device, dtype))


def _pairs(prepared: PreparedScan, x: torch.Tensor, faces: np.ndarray, T: Similarity, rho: float,
           normal_agreement: float, outlier_sigmas: float, border: Optional[np.ndarray],
           noise: Optional[float], outward_sign: float = 1.0) -> Optional[Dict[str, torch.Tensor]]:
    """Accepted nearest-point pairs of the model vertices x [n, 3] (model frame) on the scan;
    ``outward_sign``: +1 where the template's triangles wind outwards, -1 where inwards."""
    y = T.apply(x)
    d, idx = prepared.nearest(y)
    q, m = prepared.vertices.index_select(0, idx), prepared.normals.index_select(0, idx)
    normals = _mesh_normals(x, faces) @ T.R.T
    r = ((y - q) * m).sum(1)
    ok = (d <= rho) & ((normals * m).sum(1).abs() >= normal_agreement)
    if border is not None:
        ok &= ~torch.from_numpy(border[idx.numpy()])
    if not bool(ok.any()):
        return None
    sigma = noise if noise is not None else max(1.4826 * float(r[ok].abs().median()), 0.05)
    ok &= r.abs() <= outlier_sigmas * sigma
    keep = torch.from_numpy(np.flatnonzero(ok.numpy()))
    if keep.numel() < 3:
        return None
    # the placement check: the share of pairs whose model normal faces the scan's outward side
    facing = (normals.index_select(0, keep) * prepared.outward_normals().index_select(0, idx.index_select(0, keep))).sum(1)
    agreement = float((facing * outward_sign > 0).double().mean())
    return {"keep": keep, "q": q[keep], "m": m[keep], "r": r, "d": d, "sigma": sigma, "agreement": agreement}


def fit_scan_nearest(model: MultilinearModel, scan: Scan, landmarks=None, *,
                     prior_weight: float = PRIOR_WEIGHT, iterations: int = 15) -> Fit:
    """The plain baseline :func:`fit_scan` is measured against: landmark alignment, then rounds of a
    rigid point-to-point Procrustes step and alternating least-squares solves of the coefficients to
    each model vertex's nearest scan point, every pair kept (no truncation, no rejection), noise 1 mm."""
    device, dtype = model.core.device, model.core.dtype
    lset = resolve_set(model, scan, landmarks)
    prepared = PreparedScan(scan)
    if lset is None:
        raise DataError(f"{scan.name}: the nearest-neighbour fit needs landmarks and their template points")
    present = torch.isfinite(prepared.landmarks).all(1)
    mu_id, p_id, mu_exp, p_exp = _prior(model, dtype, device)
    w_id, w_exp = mu_id[None].clone(), mu_exp[None].clone()
    x = model(w_id, w_exp)[0].to("cpu", torch.float64)
    T = fit_similarity(lset.positions(x)[present], prepared.landmarks[present], scale=False)
    with torch.no_grad():
        for _ in range(iterations):
            _, idx = prepared.nearest(T.apply(x))
            target = T.inverse_apply(prepared.vertices[idx])
            fit = fit_registered(model, target.to(device, dtype), prior_weight=prior_weight, iterations=0, starts=0)
            w_id, w_exp = fit.w_id, fit.w_exp
            x = fit.shapes[0].to("cpu", torch.float64)
            step = fit_similarity(T.apply(x), prepared.vertices[prepared.nearest(T.apply(x))[1]], scale=False)
            T = T.then(step)
    shapes = model(w_id, w_exp)
    d, _ = prepared.nearest(T.apply(x))
    return Fit(w_id, w_exp, shapes, torch.tensor([T.s], dtype=dtype, device=device), T.R[None].to(device, dtype),
               T.t[None].to(device, dtype), d[None].to(device, dtype), torch.zeros(1, dtype=dtype, device=device),
               iterations, [{}])
