"""The fit of a learned model to a raw, partial scan in its own frame and sampling, and the plain
nearest-neighbour fit it is measured against.

:func:`fit_scan`:

1. **Alignment**: a rigid (``scale``: similarity) transform from the mean face's landmarks to the
   scan's present landmarks (at least 3; or a given ``transform``, model -> scan), then
   Levenberg-Marquardt steps on the landmarks alone (coefficients and pose).
2. **Rounds**: correspondences, each model vertex's nearest scan point, kept only if within ``rho``
   mm, its normal agrees with the model's (|cos| >= ``normal_agreement``), it is not on the scan's
   border or a hole's (meshes), and its point-to-plane residual is within ``outlier_sigmas``
   robust standard deviations (occluders in front of the face, spikes, holes); then one
   Levenberg-Marquardt step, jointly in the coefficients and the pose, of

       sum_k (m_k . (T(x_k) - q_k))^2 / noise^2 + sum_l c_l |T(x_l) - p_l|^2 / landmark_sigma^2
       + prior_weight * prior

   with the landmarks' Cauchy weights c_l = 1 / (1 + (|res_l| / 3 landmark_sigma)^2) and ``noise``
   estimated each round (1.4826 x the median |residual|, at least 0.05 mm) unless given.

Point-to-plane data say nothing along the surface: the coefficients' coupling of vertices and the
landmarks carry that. Shapes come back in the model's frame; ``transform()`` and ``posed()`` place
them on the scan. Cost per round: one kd-tree query of the n vertices, O(n log m), plus O(k P^2)
for k pairs and P = m2 + m3 + 6 parameters.
"""
from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from ..database import LANDMARK_NAMES, Scan
from ..energies.data_term import RHO
from ..errors import DataError
from ..geometry import Similarity, fit_similarity, mesh_boundary_vertices
from ..model import MultilinearModel
from ..scans.alignment import PreparedScan
from .common import Fit, _check_prior, _jacobian, _lm_solve, _normal_equations, _prior, _prior_terms, _step
from .registered import fit_registered

# The coefficient prior's weight of a fit from the mean face (the training coefficients' spread):
# strong, since a new face's scan alone lets the coefficients wander where it has holes (docs/fitting.md);
# the corrupt-scan stage, which starts at a slot's own coefficients, uses scans.fit.MODEL_PRIOR_WEIGHT.
PRIOR_WEIGHT = 10.0
# The landmarks' Cauchy scale, in landmark_sigma: a landmark 3 sigma off counts half, a wrong one little.
LM_CAUCHY = 3.0


def _model_landmarks(model: MultilinearModel, landmark_indices) -> Optional[torch.Tensor]:
    ids = landmark_indices if landmark_indices is not None else getattr(model, "landmark_indices", None)
    if ids is None:
        return None
    ids = torch.as_tensor(ids).to("cpu", torch.long).reshape(-1)
    if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= model.num_vertices):
        raise DataError(f"landmark_indices: a vertex id is outside 0..{model.num_vertices - 1}")
    return ids


class _ScanTerms:
    """The scan fit's energy with frozen correspondences, its rows and its value."""

    def __init__(self, model, prior, prior_weight, pose, landmarks, landmark_sigma):
        self.model, self.prior, self.prior_weight, self.pose = model, prior, prior_weight, pose
        self.landmarks, self.landmark_sigma = landmarks, landmark_sigma

    def posed(self, w_id, w_exp, s, R, t):
        return s[:, None, None] * self.model(w_id, w_exp) @ R.transpose(1, 2) + t[:, None]

    def residuals(self, params, pairs, lm_weights):
        """(rows' residuals [1, R], weights [1, R]) of the point-to-plane pairs and the landmarks."""
        y = self.posed(*params)[0]
        parts, weights = [], []
        if pairs is not None:
            keep, q, frame, pair_weights = pairs
            parts.append(torch.einsum("kac,kc->ka", frame, y[keep] - q).reshape(-1))
            weights.append(pair_weights.reshape(-1))
        if self.landmarks is not None:
            lid, lpos = self.landmarks
            parts.append((y[lid] - lpos).reshape(-1))
            weights.append((lm_weights / self.landmark_sigma ** 2).repeat_interleave(3))
        if not parts:
            return y.new_zeros(1, 0), y.new_zeros(1, 0)
        return torch.cat(parts)[None], torch.cat(weights)[None]

    def energy(self, params, pairs, lm_weights) -> torch.Tensor:
        r, w = self.residuals(params, pairs, lm_weights)
        return (w * r * r).sum(1) + _prior_terms(params[0], params[1], self.prior, self.prior_weight, self.pose)[2]

    def step(self, params, pairs, lm_weights, damping):
        """One Levenberg-Marquardt step; returns (params, energy, damping), the step undone if E rose."""
        w_id, w_exp, s, R, t = params
        y = self.posed(*params)
        centre = y[0].mean(0)[None]
        ids = []
        if pairs is not None:
            ids.append(pairs[0])
        if self.landmarks is not None:
            ids.append(self.landmarks[0])
        J = _jacobian(self.model, w_id, w_exp, s, R, y, centre, self.pose, torch.cat(ids))  # [1, k, 3, P]
        rows = []
        if pairs is not None:
            k = pairs[0].numel()
            rows.append(torch.einsum("kac,kcp->kap", pairs[2], J[0, :k]).reshape(3 * k, -1))
            J = J[:, k:]
        if self.landmarks is not None:
            rows.append(J[0].reshape(-1, J.shape[-1]))
        r, w = self.residuals(params, pairs, lm_weights)
        H, g = _normal_equations(torch.cat(rows)[None], r, w)
        ph, pg, prior_value = _prior_terms(w_id, w_exp, self.prior, self.prior_weight, self.pose)
        E = (w * r * r).sum(1) + prior_value  # the energy at params, from the rows already built
        for _ in range(8):
            cand = _step(w_id, w_exp, s, R, t, _lm_solve(H, g + pg, ph, damping), centre, self.pose)
            E_new = self.energy(cand, pairs, lm_weights)
            if bool(E_new <= E):
                return cand, E_new, (damping / 10).clamp_min(1e-12)
            damping = damping * 10
        return params, E, damping


def fit_scan(model: MultilinearModel, scan: Scan, landmark_indices: Optional[Sequence[int]] = None, *,
             prior_weight: float = PRIOR_WEIGHT, noise: Optional[float] = None, iterations: int = 15, rho: float = RHO,
             landmark_sigma: float = 2.0, scale: bool = False, transform: Optional[Similarity] = None,
             normal_agreement: float = 0.5, outlier_sigmas: float = 3.0, tangential_weight: float = 0.0,
             start: Optional[Fit] = None, refine_pose: bool = True, tolerance_mm: float = 0.01,
             prior_mean: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> Fit:
    """Fit the model to a raw, partial scan in its own frame and sampling (the algorithm: module docstring).

    Args:
        scan: the scan (vertices [m, 3], optional faces, landmarks [13, 3] with NaN rows absent).
        landmark_indices: [13] template vertex ids of the landmarks (default: the model's own).
        transform: model -> scan placement to start from instead of the landmarks' (``scale``: similarity).
        iterations, tolerance_mm: at most that many rounds, fewer once the shape moves less than that.
        rho, normal_agreement, outlier_sigmas: a pair's acceptance (distance, |cos| of normals, robust sigmas).
        noise, landmark_sigma: the point-to-plane and landmark noise in mm (noise: estimated when None).
        start: a previous :class:`Fit` to start from (tracking); refine_pose: False keeps the pose fixed.
        prior_mean: (w_id [m2], w_exp [m3]) the prior's centre instead of the training coefficients' mean.
        tangential_weight: w > 0 adds w times the tangential part of each pair's offset (w = 1:
            point-to-point); off by default, measured worse (docs/fitting.md).
    Returns:
        :class:`Fit` with B = 1 and ``report[0]``: ``scan_distance_mm`` (median point-to-plane
        distance over accepted pairs), ``coverage`` (share of model vertices with an accepted pair),
        ``noise_mm``, ``landmark_residuals_mm`` (by name; None where absent), ``rounds``.
    """
    _check_scan_options(prior_weight, noise, iterations, rho, landmark_sigma, outlier_sigmas, normal_agreement)
    device, dtype = model.core.device, model.core.dtype
    ids = _model_landmarks(model, landmark_indices)
    prepared = PreparedScan(scan)
    landmarks = _present_landmarks(scan, prepared, ids, device, dtype)
    prior = _centred_prior(model, prior_mean, dtype, device)
    w_id, w_exp = prior[0][None].clone(), prior[2][None].clone()
    if transform is None and start is not None:
        transform = start.transform(0)
    if transform is None:
        transform = _landmark_alignment(model, scan, ids, landmarks, w_id, w_exp, scale)
    params = (w_id, w_exp, torch.tensor([transform.s], dtype=dtype, device=device),
              transform.R[None].to(device, dtype), transform.t[None].to(device, dtype))
    if start is not None:
        params = tuple(v[:1].detach().to(device, dtype) for v in (start.w_id, start.w_exp, start.scale, start.rotation,
                                                                    start.translation))
    pose = ("similarity" if scale else "rigid") if refine_pose else "none"
    fit = _ScanFit(model, scan, prepared, _ScanTerms(model, prior, prior_weight, pose, landmarks, landmark_sigma),
                   rho, normal_agreement, outlier_sigmas, noise, tangential_weight)
    with torch.no_grad():
        if landmarks is not None and landmarks[0].numel() >= 3 and start is None:
            params = fit.landmark_steps(params)
        params, state, sigma, rounds, energy = fit.rounds(params, iterations, tolerance_mm)
    return fit.result(params, state, sigma, rounds, energy, ids)


def _check_scan_options(prior_weight, noise, iterations, rho, landmark_sigma, outlier_sigmas, normal_agreement):
    _check_prior(prior_weight, noise)
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    for name, value in (("rho", rho), ("landmark_sigma", landmark_sigma), ("outlier_sigmas", outlier_sigmas)):
        if not value > 0:
            raise ValueError(f"{name} must be > 0, got {value}")
    if not 0 <= normal_agreement <= 1:
        raise ValueError(f"normal_agreement must be in [0, 1], got {normal_agreement}")


def _present_landmarks(scan, prepared, ids, device, dtype):
    """(vertex ids [l], scan positions [l, 3]) of the scan's present landmarks, or None."""
    if prepared.landmarks is None or ids is None:
        return None
    if prepared.landmarks.shape[0] != ids.numel():
        raise DataError(f"{scan.name}: {prepared.landmarks.shape[0]} landmarks but {ids.numel()} landmark vertex ids")
    present = torch.isfinite(prepared.landmarks).all(1)
    if not bool(present.any()):
        return None
    return ids[present].to(device), prepared.landmarks[present].to(device, dtype)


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


def _landmark_alignment(model, scan, ids, landmarks, w_id, w_exp, scale) -> Similarity:
    """The rigid (``scale``: similarity) transform of the mean face's landmarks onto the scan's."""
    if landmarks is None or landmarks[0].numel() < 3:
        got = 0 if landmarks is None else landmarks[0].numel()
        why = "the model has no landmark ids (give landmark_indices)" if ids is None else f"{got} usable landmarks"
        raise DataError(f"{scan.name}: cannot place the model on the scan: {why}; at least 3 landmarks, "
                        "or an initial transform, are needed")
    x = model(w_id, w_exp)[0].detach().to("cpu", torch.float64)
    try:
        return fit_similarity(x[landmarks[0].cpu()], landmarks[1].cpu().to(torch.float64), scale=scale)
    except ValueError as exc:
        raise DataError(f"{scan.name}: cannot align the landmarks ({exc})") from None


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

    def landmark_weights(self, params):
        """[l] Cauchy weights of the landmarks: a wrong landmark counts little."""
        landmarks = self.terms.landmarks
        if landmarks is None:
            return None
        res = (self.terms.posed(*params)[0][landmarks[0]] - landmarks[1]).norm(dim=1)
        return 1.0 / (1.0 + (res / (LM_CAUCHY * self.terms.landmark_sigma)) ** 2)

    def pairs(self, params):
        T = Similarity(float(params[2][0]), params[3][0].detach().to("cpu", torch.float64),
                       params[4][0].detach().to("cpu", torch.float64))
        x = self.model(params[0], params[1])[0].detach().to("cpu", torch.float64)
        return _pairs(self.prepared, x, self.faces, T, self.rho, self.normal_agreement, self.outlier_sigmas,
                      self.border, self.noise)

    def pair_terms(self, state, sigma):
        return _pair_terms(state, sigma, self.tangential_weight, self.device, self.dtype)

    def step(self, params, pairs):
        params, _, self.damping = self.terms.step(params, pairs, self.landmark_weights(params), self.damping)
        return params

    def landmark_steps(self, params):
        for _ in range(3):
            params = self.step(params, None)
        return params

    def rounds(self, params, iterations, tolerance_mm):
        """(params, last pairs, noise, rounds, energy) after the rounds of pairs and steps."""
        state, rounds, sigma = None, 0, float("nan")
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

    def result(self, params, state, sigma, rounds, energy, ids) -> Fit:
        w_id, w_exp, s, R, t = params
        n = self.model.num_vertices
        residuals = torch.full((1, n), float("nan"), dtype=self.dtype, device=self.device)
        report = {"rounds": rounds, "noise_mm": float(sigma), "coverage": 0.0, "scan_distance_mm": None}
        if state is not None:
            keep = state["keep"]
            residuals[0, keep.to(self.device)] = state["d"][keep].to(self.device, self.dtype)
            report.update(coverage=keep.numel() / n, scan_distance_mm=float(state["r"][keep].abs().median()))
        lm = {}
        scan_landmarks = self.prepared.landmarks
        if ids is not None and scan_landmarks is not None:
            names = (LANDMARK_NAMES if ids.numel() == len(LANDMARK_NAMES)
                     else [f"landmark {k}" for k in range(ids.numel())])
            res = (self.terms.posed(*params)[0].cpu().to(torch.float64)[ids] - scan_landmarks).norm(dim=1)
            lm = {name: (None if r != r else float(r)) for name, r in zip(names, res.tolist())}
        report["landmark_residuals_mm"] = lm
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


def _pair_terms(state, sigma: float, tangential_weight: float, device, dtype):
    """(keep [k], q [k, 3], frame [k, 3, 3] rows normal, tangent, tangent; weights [k, 3])."""
    m = state["m"]
    helper = torch.zeros_like(m)
    helper[torch.arange(len(m)), m.abs().argmin(1)] = 1.0
    t1 = torch.linalg.cross(m, helper)
    t1 = t1 / t1.norm(dim=1, keepdim=True)
    frame = torch.stack([m, t1, torch.linalg.cross(m, t1)], 1)
    weights = torch.tensor([1.0, tangential_weight, tangential_weight], dtype=torch.float64).expand(len(m), 3) / sigma ** 2
    return (state["keep"].to(device), state["q"].to(device, dtype), frame.to(device, dtype), weights.to(device, dtype))


def _pairs(prepared: PreparedScan, x: torch.Tensor, faces: np.ndarray, T: Similarity, rho: float,
           normal_agreement: float, outlier_sigmas: float, border: Optional[np.ndarray],
           noise: Optional[float]) -> Optional[Dict[str, torch.Tensor]]:
    """Accepted nearest-point pairs of the model vertices x [n, 3] (model frame) on the scan."""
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
    return {"keep": keep, "q": q[keep], "m": m[keep], "r": r, "d": d, "sigma": sigma}


def fit_scan_nearest(model: MultilinearModel, scan: Scan, landmark_indices: Optional[Sequence[int]] = None, *,
                     prior_weight: float = PRIOR_WEIGHT, iterations: int = 15) -> Fit:
    """The plain baseline :func:`fit_scan` is measured against: landmark alignment, then rounds of a
    rigid point-to-point Procrustes step and alternating least-squares solves of the coefficients to
    each model vertex's nearest scan point, every pair kept (no truncation, no rejection), noise 1 mm."""
    device, dtype = model.core.device, model.core.dtype
    ids = _model_landmarks(model, landmark_indices)
    prepared = PreparedScan(scan)
    if ids is None or prepared.landmarks is None:
        raise DataError(f"{scan.name}: the nearest-neighbour fit needs landmarks and their vertex ids")
    present = torch.isfinite(prepared.landmarks).all(1)
    mu_id, p_id, mu_exp, p_exp = _prior(model, dtype, device)
    w_id, w_exp = mu_id[None].clone(), mu_exp[None].clone()
    x = model(w_id, w_exp)[0].to("cpu", torch.float64)
    T = fit_similarity(x[ids[present]], prepared.landmarks[present], scale=False)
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
