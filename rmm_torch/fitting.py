"""Use a learned model: fit it to new faces, registered meshes (:func:`fit_registered`) and raw scans
(:func:`fit_scan`), and recombine what was fitted (:func:`transfer_expression`, :func:`retarget`).

Both fits minimise, over the coefficients (and a pose), a data term plus a Gaussian prior:

    E = sum (data residuals)^2 / noise^2 + prior_weight * (|(w_id - mu_id) / s_id|^2 + |(w_exp - mu_exp) / s_exp|^2)

mu, s the mean and standard deviation of the model's training coefficients per component
(:meth:`MultilinearModel.coefficient_distribution`; the HOSVD puts each component's share of the
variance, ``var_id`` / ``var_exp``, into the core, so the coefficients themselves all have a spread
of about 1/sqrt(d)). ``prior_weight`` = 1 is the Bayesian posterior for independent Gaussian noise of
``noise`` mm per coordinate; neighbouring vertices' residuals are not independent, so a larger
weight is often better for partial data.

The model is bilinear: with w_exp fixed, shapes are linear in w_id and the reverse. The registered
fit alternates exact solves of the two modes in the core's Gram space (O((m2 m3)^2) each,
independent of n; 0.08 s per Surrey-model face at m2 = 30, m3 = 7, n = 3448) from several starts
(the problem has local minima), and finishes a pose with joint Levenberg-Marquardt steps. The scan
fit takes one joint Levenberg-Marquardt step (coefficients and pose; O(k P^2) for k accepted
correspondences, P = m2 + m3 + 6) per round of correspondences.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from .database import LANDMARK_NAMES, Scan
from .energies import mesh_boundary_vertices
from .errors import DataError
from .model import MultilinearModel
from .scans import RHO, PreparedScan, Similarity, fit_similarity

log = logging.getLogger(__name__)

POSES = ("none", "rigid", "similarity")
LM_CAUCHY = 3.0


# ---------------------------------------------------------------------------------- result
@dataclass
class Fit:
    """A model fit of B targets.

    w_id [B, m2], w_exp [B, m3]: the coefficients; shapes [B, n, 3] = model(w_id, w_exp), in the
    model's frame. scale [B], rotation [B, 3, 3], translation [B, 3]: the pose, model -> target
    (y = scale R x + t; the identity without a pose). residuals [B, n]: per-vertex distance (mm)
    from the posed fit to the target, NaN where the target says nothing (masked vertices; for a
    scan, vertices with no accepted correspondence). energy [B]: E at the result. report: per-fit
    numbers for people (scan fits: distance to the scan, landmark residuals, coverage).
    """

    w_id: torch.Tensor
    w_exp: torch.Tensor
    shapes: torch.Tensor
    scale: torch.Tensor
    rotation: torch.Tensor
    translation: torch.Tensor
    residuals: torch.Tensor
    energy: torch.Tensor
    iterations: int
    report: List[dict] = field(default_factory=list)

    def transform(self, b: int = 0) -> Similarity:
        """Target ``b``'s pose as a :class:`rmm_torch.scans.Similarity` (model -> target)."""
        return Similarity(float(self.scale[b]), self.rotation[b].detach().to("cpu", torch.float64),
                          self.translation[b].detach().to("cpu", torch.float64))

    def posed(self) -> torch.Tensor:
        """[B, n, 3] the fitted shapes in the targets' frame (on the scan)."""
        return self.scale[:, None, None] * self.shapes @ self.rotation.transpose(1, 2) + self.translation[:, None]


# ---------------------------------------------------------------------------------- helpers
def _check_prior(prior_weight: float, noise: Optional[float]) -> None:
    if not (prior_weight >= 0 and np.isfinite(prior_weight)):
        raise ValueError(f"prior_weight must be a finite number >= 0, got {prior_weight}")
    if noise is not None and not (noise > 0 and np.isfinite(noise)):
        raise ValueError(f"noise must be a finite number > 0 (mm), got {noise}")


def _prior(model: MultilinearModel, dtype, device):
    """(mu_id, precision_id, mu_exp, precision_exp): the Gaussian prior on the coefficients."""
    mu_id, s_id, mu_exp, s_exp = (t.to(device, dtype) for t in model.coefficient_distribution())
    # a component all training shapes share exactly has s = 0: pin it to the mean
    floor = lambda s: s.clamp_min(1e-6 * float(s.max().clamp_min(1e-300)))  # noqa: E731
    return mu_id, 1.0 / floor(s_id) ** 2, mu_exp, 1.0 / floor(s_exp) ** 2


def _identity_rows(core: torch.Tensor, w_exp: torch.Tensor) -> torch.Tensor:
    """[B, m2, n, 3]: the shape's derivative along each identity coefficient at w_exp [B, m3]."""
    return torch.einsum("pqvc,bq->bpvc", core, w_exp)


def _expression_rows(core: torch.Tensor, w_id: torch.Tensor) -> torch.Tensor:
    """[B, m3, n, 3]: the shape's derivative along each expression coefficient at w_id [B, m2]."""
    return torch.einsum("pqvc,bp->bqvc", core, w_id)


def _weighted_similarity(x: torch.Tensor, y: torch.Tensor, w: torch.Tensor, scale: bool):
    """Batched weighted Umeyama: (s [B], R [B, 3, 3], t [B, 3]) minimising sum_v w_v |s R x_v + t - y_v|^2.

    x, y [B, n, 3]; w [B, n] >= 0 with at least 3 non-collinear weighted points per batch item.
    """
    wsum = w.sum(1, keepdim=True).clamp_min(1e-300)
    mx = (w[..., None] * x).sum(1) / wsum
    my = (w[..., None] * y).sum(1) / wsum
    a, c = x - mx[:, None], y - my[:, None]
    cov = torch.einsum("bv,bvi,bvj->bij", w, c, a) / wsum[..., None]
    U, S, Vh = torch.linalg.svd(cov)
    d = torch.ones_like(S)
    d[:, 2] = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh))
    d[d == 0] = 1
    R = U @ torch.diag_embed(d) @ Vh
    if scale:
        var_x = (w * (a * a).sum(-1)).sum(1) / wsum[:, 0]
        s = (S * d).sum(1) / var_x.clamp_min(1e-300)
    else:
        s = torch.ones_like(S[:, 0])
    t = my - s[:, None] * torch.einsum("bij,bj->bi", R, mx)
    return s, R, t


def _skew(omega: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] cross-product matrices [omega]x (omega [..., 3])."""
    o0, o1, o2 = omega.unbind(-1)
    z = torch.zeros_like(o0)
    return torch.stack([torch.stack([z, -o2, o1], -1), torch.stack([o2, z, -o0], -1),
                        torch.stack([-o1, o0, z], -1)], -2)


# ---------------------------------------------------------------------------------- Gauss-Newton
def _pose_size(pose: str) -> int:
    return {"none": 0, "rigid": 6, "similarity": 7}[pose]


def _jacobian(model: MultilinearModel, w_id, w_exp, s, R, y, centre, pose: str, ids=None) -> torch.Tensor:
    """[B, k, 3, P]: derivative of the posed vertices y = s R x + t (all n, or ``ids`` [k]) along
    the parameters (w_id, w_exp, then with a pose: rotation vector and translation of an increment
    about ``centre`` [B, 3], and log scale for ``"similarity"``; see :func:`_step`)."""
    A_id = _identity_rows(model.core, w_exp)
    A_exp = _expression_rows(model.core, w_id)
    if ids is not None:
        A_id, A_exp, y = A_id[:, :, ids], A_exp[:, :, ids], y[:, ids]
    cols = [s[:, None, None, None] * torch.einsum("bpvc,bac->bvap", A_id, R),
            s[:, None, None, None] * torch.einsum("bqvc,bac->bvaq", A_exp, R)]
    if pose != "none":
        z = y - centre[:, None]
        cols += [-_skew(z), torch.eye(3, dtype=y.dtype, device=y.device).expand(*z.shape[:2], 3, 3)]
        if pose == "similarity":
            cols.append(z[..., None])
    return torch.cat(cols, -1)


def _step(w_id, w_exp, s, R, t, delta, centre, pose: str):
    """Parameters after the increment delta [B, P]: coefficients added; the pose composed with
    z -> e^sigma R(omega) (z - c) + c + tau on the posed points (c = ``centre``)."""
    m2, m3 = w_id.shape[1], w_exp.shape[1]
    w_id, w_exp = w_id + delta[:, :m2], w_exp + delta[:, m2:m2 + m3]
    if pose != "none":
        omega, tau = delta[:, m2 + m3:m2 + m3 + 3], delta[:, m2 + m3 + 3:m2 + m3 + 6]
        Rw = torch.linalg.matrix_exp(_skew(omega))
        e = torch.exp(delta[:, -1]) if pose == "similarity" else torch.ones_like(s)
        t = e[:, None] * torch.einsum("bij,bj->bi", Rw, t - centre) + centre + tau
        R, s = Rw @ R, e * s
    return w_id, w_exp, s, R, t


def _normal_equations(J: torch.Tensor, r: torch.Tensor, weights: torch.Tensor):
    """(J^T W J [B, P, P], J^T W r [B, P]) for rows J [B, R, P], residuals r [B, R], weights [B, R]."""
    Jw = J * weights[..., None]
    return Jw.transpose(1, 2) @ J, (Jw.transpose(1, 2) @ r[..., None])[..., 0]


def _prior_terms(w_id, w_exp, prior, prior_weight: float, pose: str):
    """(diagonal Hessian [B, P], gradient [B, P], value [B]) of prior_weight * prior (halved Hessian
    convention: E = r^T W r + ..., H = J^T W J + diag, g = J^T W r + grad / 2)."""
    mu_id, p_id, mu_exp, p_exp = prior
    B, k = w_id.shape[0], _pose_size(pose)
    zeros = torch.zeros(B, k, dtype=w_id.dtype, device=w_id.device)
    hess = torch.cat([prior_weight * p_id.expand(B, -1), prior_weight * p_exp.expand(B, -1), zeros], 1)
    grad = torch.cat([prior_weight * p_id * (w_id - mu_id), prior_weight * p_exp * (w_exp - mu_exp), zeros], 1)
    value = prior_weight * ((p_id * (w_id - mu_id) ** 2).sum(1) + (p_exp * (w_exp - mu_exp) ** 2).sum(1))
    return hess, grad, value


def _lm_solve(H, g, prior_hess, damping):
    """Levenberg-Marquardt increment -(H + diag(prior) + damping diag(H + prior))^-1 g, batched."""
    A = H + torch.diag_embed(prior_hess)
    diag = A.diagonal(dim1=1, dim2=2).clamp_min(1e-12 * float(A.diagonal(dim1=1, dim2=2).abs().max().clamp_min(1e-300)))
    A = A + torch.diag_embed(damping[:, None] * diag)
    try:
        return -torch.linalg.solve(A, g)
    except RuntimeError:
        return -torch.linalg.lstsq(A, g[..., None]).solution[..., 0]


# ---------------------------------------------------------------------------------- registered fit
def _registered_energy(model, w_id, w_exp, s, R, t, y, weights, noise, prior_weight, prior):
    """[B] E of registered targets y [B, n, 3] with per-vertex weights [B, n]."""
    mu_id, p_id, mu_exp, p_exp = prior
    x = model(w_id, w_exp)
    r = s[:, None, None] * x @ R.transpose(1, 2) + t[:, None] - y
    data = (weights * (r * r).sum(-1)).sum(1) / noise ** 2
    reg = (p_id * (w_id - mu_id) ** 2).sum(1) + (p_exp * (w_exp - mu_exp) ** 2).sum(1)
    return data + prior_weight * reg


def fit_registered(model: MultilinearModel, targets: torch.Tensor, mask: Optional[torch.Tensor] = None, *,
                   pose: str = "none", prior_weight: float = 0.0, noise: float = 1.0, iterations: int = 500,
                   tolerance: float = 1e-9, starts: Optional[int] = None, chunk: int = 64) -> Fit:
    """Fit the model to targets in its own topology (vertex k of a target is template vertex k).

    Minimises sum_v mask_v |T(x_v) - y_v|^2 / noise^2 + prior_weight * prior (module docstring),
    x = model(w_id, w_exp), T the pose (``pose``: ``"none"``, ``"rigid"`` or ``"similarity"``).
    Starts: the model's mean expression and its ``starts`` first training expressions (default all),
    each improved by 3 alternations of exact mode solves (and a weighted Procrustes step for the
    pose); the best start then alternates until E changes by less than ``tolerance`` (relative), at
    most ``iterations`` times. The bilinear problem has local minima (measured on two held-out
    Surrey-model faces: one of 7 starts ended 6% above the best on one, one 1% on the other). The alternation runs in the core's
    Gram space (:class:`_GramSpace`), so an alternation costs O((m2 m3)^2), not O(m2 m3 n): many
    are cheap; joint Gauss-Newton steps were tried and converged no faster (the gauge w_id c,
    w_exp / c makes the joint Hessian singular without the prior).

    ``prior_weight`` is 0 by default: a registered target fixes every coordinate, and any prior
    moves the fit off the best least-squares one (measured on built-in faces: 0.01 -> up to 9%
    larger error, the data leave some directions nearly free); give it for noisy or heavily masked
    targets. Without it, the gauge and such free directions take the minimum-norm answer.

    Differentiable: when ``targets`` (or ``mask``) require grad, the result is differentiable with
    respect to them through the optimum (implicit function theorem: one Newton step with the exact
    Hessian at the solution, which leaves its value unchanged), so a loss on the fit can train
    whatever produced the targets. Works on the model's device and dtype, batched (``chunk``
    targets at a time bound the memory: with a non-uniform mask, chunk x (m2 m3)^2 numbers).

    Args:
        targets: [B, n, 3] (or [n, 3]) in mm.
        mask: [B, n] or [n] vertex weights (bool or >= 0): vertices to fit; default all.
    Returns:
        :class:`Fit` (unbatched input still gives B = 1).
    """
    if pose not in POSES:
        raise ValueError(f"pose must be one of {POSES}, got '{pose}'")
    _check_prior(prior_weight, noise)
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    device, dtype = model.core.device, model.core.dtype
    n = model.num_vertices
    y = torch.as_tensor(targets)
    if y.ndim == 2:
        y = y[None]
    if y.ndim != 3 or y.shape[1:] != (n, 3):
        raise DataError(f"fit_registered: targets must be [B, {n}, 3] (the model's {n} vertices), "
                        f"got {tuple(torch.as_tensor(targets).shape)}")
    y = y.to(device, dtype)
    if not torch.isfinite(y).all():
        raise DataError("fit_registered: targets contain NaN/inf (mask those vertices and give them any finite value)")
    B = y.shape[0]
    if mask is None:
        weights = torch.ones(B, n, dtype=dtype, device=device)
    else:
        weights = torch.as_tensor(mask).to(device)
        weights = weights.to(dtype)
        if weights.ndim == 1:
            weights = weights.expand(B, -1)
        if weights.shape != (B, n):
            raise DataError(f"fit_registered: mask must be [{B}, {n}] or [{n}], got {tuple(torch.as_tensor(mask).shape)}")
        if not torch.isfinite(weights).all() or bool((weights < 0).any()):
            raise DataError("fit_registered: mask weights must be finite and >= 0")
    least = 3 if pose != "none" else 1
    if bool((((weights > 0).sum(1)) < least).any()):
        raise DataError(f"fit_registered: a target has fewer than {least} vertices with weight > 0")
    prior = _prior(model, dtype, device)
    parts, done = [], 0
    M = model.ranks[0] * model.ranks[1]
    if mask is not None:  # a Gram matrix per target: at most ~200 MB of them at a time
        chunk = max(1, min(chunk, int(2.5e7 // (M * M))))
    with torch.no_grad():
        for lo in range(0, B, chunk):
            part, its = _fit_registered_chunk(model, y[lo:lo + chunk].detach(), weights[lo:lo + chunk].detach(),
                                              pose, prior_weight, noise, iterations, tolerance, starts, prior)
            parts.append(part)
            done = max(done, its)
    w_id, w_exp, s, R, t = (torch.cat(v) for v in zip(*parts))
    if torch.is_grad_enabled() and (y.requires_grad or weights.requires_grad):
        w_id, w_exp, s, R, t = _implicit_step(model, w_id, w_exp, s, R, t, y, weights, pose, noise,
                                              prior_weight, prior)
    E = _registered_energy(model, w_id, w_exp, s, R, t, y, weights, noise, prior_weight, prior)
    shapes = model(w_id, w_exp)
    posed = s[:, None, None] * shapes @ R.transpose(1, 2) + t[:, None]
    residuals = (posed - y).norm(dim=-1).masked_fill(weights <= 0, float("nan"))
    return Fit(w_id, w_exp, shapes, s, R, t, residuals, E, done)


class _GramSpace:
    """The registered data term in the core's Gram space: with c = vec(w_id w_exp^T) [M = m2 m3],
    sum_v W_v |mean_v + core_v c - y_v|^2 = e0 - 2 c . h + c^T K c, K = core^T W core [M, M] (one
    matrix for all targets when the weights are uniform), h = core^T W (y - mean) [M] and
    e0 = sum_v W_v |y_v - mean_v|^2. Built once per target (and per pose update): O(M n) per target
    plus O(M^2 n) for K; each exact mode solve is then O(M^2), independent of n."""

    def __init__(self, model: MultilinearModel, weights: torch.Tensor):
        m2, m3, n, _ = model.core.shape
        self.m2, self.m3, self.model = m2, m3, model
        self.flat = model.core.reshape(m2 * m3, n, 3)
        self.weights = weights
        self.uniform = bool((weights == weights[:, :1]).all())
        if self.uniform:  # one K for all targets, times each target's (uniform) weight
            flat = self.flat.reshape(m2 * m3, -1)
            self.K = (flat @ flat.T).reshape(m2, m3, m2, m3)
            self.scale = weights[:, 0]
        else:
            self.K = torch.einsum("mvc,bv,kvc->bmk", self.flat, weights, self.flat).reshape(-1, m2, m3, m2, m3)
            self.scale = torch.ones_like(weights[:, 0])

    def set_targets(self, local: torch.Tensor) -> None:
        """local [B, n, 3]: the targets in the model's frame."""
        d = local - self.model.mean
        self.h = ((self.weights[..., None] * d).flatten(1) @ self.flat.reshape(self.m2 * self.m3, -1).T
                  ).reshape(-1, self.m2, self.m3)
        self.e0 = (self.weights * (d * d).sum(-1)).sum(1)

    def _contract(self, u: torch.Tensor, identity: bool) -> torch.Tensor:
        """K contracted twice with u [B, m3] (identity: G [B, m2, m2]) or u [B, m2] (G [B, m3, m3])."""
        if self.uniform:
            half = torch.einsum("pqrs,bs->bpqr", self.K, u) if identity else torch.einsum("pqrs,br->bpqs", self.K, u)
        else:
            half = torch.einsum("bpqrs,bs->bpqr", self.K, u) if identity else torch.einsum("bpqrs,br->bpqs", self.K, u)
        G = torch.einsum("bpqr,bq->bpr", half, u) if identity else torch.einsum("bpqs,bp->bqs", half, u)
        return self.scale[:, None, None] * G

    def solve_identity(self, w_exp, scale2, mu, precision, prior_weight):
        G = self._contract(w_exp, True)
        h = (self.h @ w_exp[..., None])[..., 0]
        return self._solve(G, h, scale2, mu, precision, prior_weight)

    def solve_expression(self, w_id, scale2, mu, precision, prior_weight):
        G = self._contract(w_id, False)
        h = (w_id[:, None, :] @ self.h)[:, 0]
        return self._solve(G, h, scale2, mu, precision, prior_weight)

    @staticmethod
    def _solve(G, h, scale2, mu, precision, prior_weight):
        A = scale2[:, None, None] * G + torch.diag_embed((prior_weight * precision).expand(G.shape[0], -1))
        rhs = scale2[:, None] * h + prior_weight * precision * mu
        try:
            return torch.linalg.solve(A, rhs)
        except RuntimeError:  # prior_weight = 0 and a mode the target does not see
            return torch.linalg.lstsq(A, rhs[..., None]).solution[..., 0]

    def data(self, w_id, w_exp) -> torch.Tensor:
        """[B] sum_v W_v |x_v - local_v|^2."""
        quad = (self._contract(w_exp, True) * w_id[:, :, None] * w_id[:, None, :]).sum((1, 2))
        return self.e0 - 2 * ((self.h @ w_exp[..., None])[..., 0] * w_id).sum(1) + quad


def _fit_registered_chunk(model, y, weights, pose, prior_weight, noise, iterations, tolerance, starts, prior):
    """Alternating exact solves in Gram space (:class:`_GramSpace`), from several starts."""
    device, dtype = y.device, y.dtype
    mu_id, p_id, mu_exp, p_exp = prior
    B = y.shape[0]
    d3 = model.U_exp.shape[0]
    candidates = [mu_exp[None]] + [model.U_exp[e:e + 1].to(device, dtype)
                                   for e in range(d3 if starts is None else min(int(starts), d3))]
    S = len(candidates)

    def run(w_id, w_exp, y, weights, rounds, tol):
        B = y.shape[0]
        gram = _GramSpace(model, weights)
        s = torch.ones(B, dtype=dtype, device=device)
        R = torch.eye(3, dtype=dtype, device=device).expand(B, 3, 3).clone()
        t = torch.zeros(B, 3, dtype=dtype, device=device)
        gram.set_targets(y)
        E = torch.full((B,), float("inf"), dtype=dtype, device=device)
        done = 0
        for done in range(1, rounds + 1):
            if pose != "none":
                s, R, t = _weighted_similarity(model(w_id, w_exp), y, weights, pose == "similarity")
                gram.set_targets((y - t[:, None]) @ R / s[:, None, None])
            scale2 = s ** 2 / noise ** 2
            w_id = gram.solve_identity(w_exp, scale2, mu_id, p_id, prior_weight)
            w_exp = gram.solve_expression(w_id, scale2, mu_exp, p_exp, prior_weight)
            E_new = scale2 * gram.data(w_id, w_exp) + prior_weight * (
                (p_id * (w_id - mu_id) ** 2).sum(1) + (p_exp * (w_exp - mu_exp) ** 2).sum(1))
            change = float(((E - E_new).abs() / E_new.abs().clamp_min(1e-300)).max()) if done > 1 else float("inf")
            E = E_new
            if change < tol:
                break
        if pose != "none":  # the pose that goes with the final coefficients
            s, R, t = _weighted_similarity(model(w_id, w_exp), y, weights, pose == "similarity")
        return (w_id, w_exp, s, R, t), done

    w_exp = torch.cat(candidates).repeat(B, 1)                          # [B*S, m3], target-major
    w_id = mu_id.expand(B * S, -1).clone()
    (w_id, w_exp, *_), _ = run(w_id, w_exp, y.repeat_interleave(S, 0), weights.repeat_interleave(S, 0), 3, 0.0)
    E_starts = _registered_energy(model, w_id, w_exp, *_initial_pose(model, w_id, w_exp, y, weights, pose, S),
                                  y.repeat_interleave(S, 0), weights.repeat_interleave(S, 0), noise, prior_weight,
                                  prior).reshape(B, S)
    best = torch.arange(B, device=device) * S + E_starts.argmin(1)
    result, done = run(w_id[best], w_exp[best], y, weights, iterations, tolerance)
    if pose != "none":  # pose and shape are coupled: alternation creeps, joint steps finish (measured: 3e-4 rad left)
        parts = [_joint_steps(model, *(v[lo:lo + 16] for v in result), y[lo:lo + 16], weights[lo:lo + 16], pose,
                              noise, prior_weight, prior, 20) for lo in range(0, B, 16)]
        result = tuple(torch.cat(v) for v in zip(*parts))
    return result, done


def _joint_steps(model, w_id, w_exp, s, R, t, y, weights, pose, noise, prior_weight, prior, steps):
    """Levenberg-Marquardt steps in all parameters at once (coefficients and pose), each kept only
    where it lowers E. Cost per step O(n P^2) per target, P = m2 + m3 + 6 (7)."""
    E = _registered_energy(model, w_id, w_exp, s, R, t, y, weights, noise, prior_weight, prior)
    damping = torch.full_like(E, 1e-3)
    vw = (weights / noise ** 2).repeat_interleave(3, 1)
    for _ in range(steps):
        posed = s[:, None, None] * model(w_id, w_exp) @ R.transpose(1, 2) + t[:, None]
        centre = (weights[..., None] * posed).sum(1) / weights.sum(1, keepdim=True)
        J = _jacobian(model, w_id, w_exp, s, R, posed, centre, pose).flatten(1, 2)
        H, g = _normal_equations(J, (posed - y).flatten(1), vw)
        ph, pg, _ = _prior_terms(w_id, w_exp, prior, prior_weight, pose)
        cand = _step(w_id, w_exp, s, R, t, _lm_solve(H, g + pg, ph, damping), centre, pose)
        E_new = _registered_energy(model, *cand, y, weights, noise, prior_weight, prior)
        better = E_new <= E
        w_id, w_exp, s, R, t = (torch.where(better.reshape(-1, *[1] * (a.ndim - 1)), a, b)
                                for a, b in zip(cand, (w_id, w_exp, s, R, t)))
        E = torch.where(better, E_new, E)
        damping = torch.where(better, (damping / 10).clamp_min(1e-9), damping * 10)
    return w_id, w_exp, s, R, t


def _initial_pose(model, w_id, w_exp, y, weights, pose, S):
    """(s, R, t) of every start, for comparing the starts' energies."""
    B = w_id.shape[0]
    if pose == "none":
        dtype, device = w_id.dtype, w_id.device
        return (torch.ones(B, dtype=dtype, device=device), torch.eye(3, dtype=dtype, device=device).expand(B, 3, 3),
                torch.zeros(B, 3, dtype=dtype, device=device))
    return _weighted_similarity(model(w_id, w_exp), y.repeat_interleave(S, 0), weights.repeat_interleave(S, 0),
                                pose == "similarity")


def _implicit_step(model, w_id, w_exp, s, R, t, y, weights, pose, noise, prior_weight, prior):
    """One Newton step from the (detached) optimum theta* with the exact, detached Hessian H:
    theta = theta* - H^-1 g(theta*, y). Its value is theta* (g = 0 there); its derivative with
    respect to y is -H^-1 d g / d y, the implicit function theorem's. The pose enters as increments
    (rotation vector omega with R(omega) = (I + [omega] + [omega]^2 / 2) R*, exact to second order,
    which is all the step needs; translation; log scale)."""
    m2, m3 = w_id.shape[1], w_exp.shape[1]
    P = m2 + m3 + _pose_size(pose)
    base = (w_id.detach(), w_exp.detach(), s.detach(), R.detach(), t.detach())

    def posed_params(theta, wi0, we0, s0, R0, t0):
        wi, we = wi0 + theta[..., :m2], we0 + theta[..., m2:m2 + m3]
        sb, Rb, tb = s0, R0, t0
        if pose != "none":
            K = _skew(theta[..., m2 + m3:m2 + m3 + 3])
            Rb = (torch.eye(3, dtype=theta.dtype, device=theta.device) + K + K @ K / 2) @ R0
            tb = t0 + theta[..., m2 + m3 + 3:m2 + m3 + 6]
            if pose == "similarity":
                sb = s0 * torch.exp(theta[..., -1])
        return wi, we, sb, Rb, tb

    def energy(theta, y_b, w_b, *b):
        p = posed_params(theta[None], *(v[None] for v in b))
        return _registered_energy(model, *p, y_b[None], w_b[None], noise, prior_weight, prior)[0]

    theta0 = torch.zeros(w_id.shape[0], P, dtype=w_id.dtype, device=w_id.device)
    H = torch.func.vmap(torch.func.hessian(energy))(theta0, y.detach(), weights.detach(), *base)
    H = H + torch.diag_embed(torch.full_like(theta0, 1e-12) * H.diagonal(dim1=1, dim2=2).abs().amax(1, keepdim=True))
    theta = theta0.clone().requires_grad_(True)
    E = _registered_energy(model, *posed_params(theta, *base), y, weights, noise, prior_weight, prior).sum()
    g, = torch.autograd.grad(E, theta, create_graph=True)
    return posed_params(-torch.linalg.solve(H, g), *base)


# ---------------------------------------------------------------------------------- scan fit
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
             prior_weight: float = 10.0, noise: Optional[float] = None, iterations: int = 15, rho: float = RHO,
             landmark_sigma: float = 2.0, scale: bool = False, transform: Optional[Similarity] = None,
             normal_agreement: float = 0.5, outlier_sigmas: float = 3.0, tangential_weight: float = 0.0,
             start: Optional[Fit] = None, refine_pose: bool = True, tolerance_mm: float = 0.01,
             prior_mean: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> Fit:
    """Fit the model to a raw, partial scan in its own frame and sampling.

    1. **Alignment**: a rigid (``scale``: similarity) transform from the mean face's landmarks to
       the scan's present landmarks (at least 3; or give ``transform``, model -> scan), then
       Levenberg-Marquardt steps on the landmarks alone (coefficients and pose).
    2. **Rounds** (``iterations``; stops early when the shape moves less than ``tolerance_mm`` on average):
       correspondences, each model vertex's nearest scan point, kept only if within ``rho`` mm, its
       normal agrees with the model's (|cos| >= ``normal_agreement``), it is not on the scan's
       border or a hole's (meshes), and its point-to-plane residual is within ``outlier_sigmas``
       robust standard deviations (occluders in front of the face, spikes, holes); then one
       Levenberg-Marquardt step, jointly in the coefficients and the pose, of

           sum_k (m_k . (T(x_k) - q_k))^2 / noise^2 + sum_l c_l |T(x_l) - p_l|^2 / landmark_sigma^2
           + prior_weight * prior

       with the landmarks' Cauchy weights c_l = 1 / (1 + (|res_l| / 3 landmark_sigma)^2) (a wrong
       landmark counts little) and ``noise`` estimated each round (1.4826 x the median |residual|,
       at least 0.05 mm) unless given.

    Point-to-plane data say nothing along the surface: the coefficients' coupling of vertices and the
    landmarks carry that. Shapes come back in the model's frame; ``transform()`` and ``posed()``
    place them on the scan. Cost per round: one kd-tree query of the n vertices, O(n log m), plus
    O(k P^2) for k pairs and P = m2 + m3 + 6 parameters.

    Args:
        scan: the scan (vertices [m, 3], optional faces, landmarks [13, 3] with NaN rows absent).
        landmark_indices: [13] template vertex ids of the landmarks (default: the model's own).
        start: a previous :class:`Fit` (its coefficients and pose) to start from, e.g. the last
            frame's when tracking; no landmark-only start then.
        refine_pose: False keeps the pose (``transform`` or the landmarks') fixed: a scan already
            in the model's frame.
        prior_mean: (w_id [m2], w_exp [m3]) the prior's centre instead of the training
            coefficients' mean, e.g. a known identity's coefficients and an estimated expression's
            (the prior then keeps that estimate where the scan says nothing).
        tangential_weight: w > 0 adds w times the tangential part of each pair's offset (w = 1:
            point-to-point). Off by default: measured worse on held-out Surrey-model scans (README,
            "Using a learned model").
    Returns:
        :class:`Fit` with B = 1 and ``report[0]``: ``scan_distance_mm`` (median point-to-plane
        distance over accepted pairs), ``coverage`` (share of model vertices with an accepted pair), ``noise_mm``,
        ``landmark_residuals_mm`` (by name; None where absent), ``rounds``.
    """
    _check_prior(prior_weight, noise)
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    for name, value in (("rho", rho), ("landmark_sigma", landmark_sigma), ("outlier_sigmas", outlier_sigmas)):
        if not value > 0:
            raise ValueError(f"{name} must be > 0, got {value}")
    if not 0 <= normal_agreement <= 1:
        raise ValueError(f"normal_agreement must be in [0, 1], got {normal_agreement}")
    device, dtype = model.core.device, model.core.dtype
    pose = ("similarity" if scale else "rigid") if refine_pose else "none"
    ids = _model_landmarks(model, landmark_indices)
    prepared = PreparedScan(scan)
    landmarks = None
    if prepared.landmarks is not None and ids is not None:
        if prepared.landmarks.shape[0] != ids.numel():
            raise DataError(f"{scan.name}: {prepared.landmarks.shape[0]} landmarks but {ids.numel()} landmark vertex ids")
        present = torch.isfinite(prepared.landmarks).all(1)
        if bool(present.any()):
            landmarks = (ids[present].to(device), prepared.landmarks[present].to(device, dtype))
    prior = _prior(model, dtype, device)
    if prior_mean is not None:
        prior = (prior_mean[0].reshape(-1).to(device, dtype), prior[1], prior_mean[1].reshape(-1).to(device, dtype),
                 prior[3])
        if prior[0].numel() != prior[1].numel() or prior[2].numel() != prior[3].numel():
            raise ValueError(f"prior_mean must have {prior[1].numel()} identity and {prior[3].numel()} expression "
                             f"coefficients, got {prior[0].numel()} and {prior[2].numel()}")
    mu_id, _, mu_exp, _ = prior
    w_id, w_exp = mu_id[None].clone(), mu_exp[None].clone()
    faces = model.faces.cpu().numpy()
    border = (mesh_boundary_vertices(scan.faces.numpy(), len(prepared.vertices))
              if scan.faces is not None and len(scan.faces) else None)
    if transform is None and start is not None:
        transform = start.transform(0)
    if transform is None:
        if landmarks is None or landmarks[0].numel() < 3:
            got = 0 if landmarks is None else landmarks[0].numel()
            why = "the model has no landmark ids (give landmark_indices)" if ids is None else f"{got} usable landmarks"
            raise DataError(f"{scan.name}: cannot place the model on the scan: {why}; at least 3 landmarks, "
                            "or an initial transform, are needed")
        x = model(w_id, w_exp)[0].detach().to("cpu", torch.float64)
        try:
            transform = fit_similarity(x[landmarks[0].cpu()], landmarks[1].cpu().to(torch.float64), scale=scale)
        except ValueError as exc:
            raise DataError(f"{scan.name}: cannot align the landmarks ({exc})") from None
    params = (w_id, w_exp, torch.tensor([transform.s], dtype=dtype, device=device),
              transform.R[None].to(device, dtype), transform.t[None].to(device, dtype))
    if start is not None:
        params = tuple(v[:1].detach().to(device, dtype) for v in (start.w_id, start.w_exp, start.scale, start.rotation,
                                                                    start.translation))
    terms = _ScanTerms(model, prior, prior_weight, pose, landmarks, landmark_sigma)
    damping = torch.full((1,), 1e-4, dtype=dtype, device=device)

    def landmark_weights(params):
        if landmarks is None:
            return None
        res = (terms.posed(*params)[0][landmarks[0]] - landmarks[1]).norm(dim=1)
        return 1.0 / (1.0 + (res / (LM_CAUCHY * landmark_sigma)) ** 2)

    def pairs_of(params):
        T = Similarity(float(params[2][0]), params[3][0].detach().to("cpu", torch.float64),
                       params[4][0].detach().to("cpu", torch.float64))
        x = model(params[0], params[1])[0].detach().to("cpu", torch.float64)
        return _pairs(prepared, x, faces, T, rho, normal_agreement, outlier_sigmas, border, noise)

    with torch.no_grad():
        if landmarks is not None and landmarks[0].numel() >= 3 and start is None:
            for _ in range(3):
                params, _, damping = terms.step(params, None, landmark_weights(params), damping)
        state, rounds, sigma = None, 0, float("nan")
        for rounds in range(1, iterations + 1):
            state = pairs_of(params)
            if state is None:
                raise DataError(f"{scan.name}: no model vertex is within {rho} mm of the scan after the alignment "
                                "(wrong landmarks, or a scan of something else?)")
            sigma = state["sigma"]
            pairs = _pair_terms(state, sigma, tangential_weight, device, dtype)
            before = model(params[0], params[1])
            params, _, damping = terms.step(params, pairs, landmark_weights(params), damping)
            if float((model(params[0], params[1]) - before).norm(dim=-1).mean()) < tolerance_mm:
                break
        state = pairs_of(params)
        if state is not None:
            sigma = state["sigma"]
        w_id, w_exp, s, R, t = params
        energy = terms.energy(params, None if state is None else
                              _pair_terms(state, sigma, tangential_weight, device, dtype), landmark_weights(params))
    shapes = model(w_id, w_exp)
    n = model.num_vertices
    residuals = torch.full((1, n), float("nan"), dtype=dtype, device=device)
    report = {"rounds": rounds, "noise_mm": float(sigma), "coverage": 0.0, "scan_distance_mm": None}
    if state is not None:
        keep = state["keep"]
        residuals[0, keep.to(device)] = state["d"][keep].to(device, dtype)
        report.update(coverage=keep.numel() / n, scan_distance_mm=float(state["r"][keep].abs().median()))
    lm = {}
    if ids is not None and prepared.landmarks is not None:
        names = LANDMARK_NAMES if ids.numel() == len(LANDMARK_NAMES) else [f"landmark {k}" for k in range(ids.numel())]
        res = (terms.posed(*params)[0].cpu().to(torch.float64)[ids] - prepared.landmarks).norm(dim=1)
        lm = {name: (None if r != r else float(r)) for name, r in zip(names, res.tolist())}
    report["landmark_residuals_mm"] = lm
    return Fit(w_id, w_exp, shapes, s, R, t, residuals, energy, rounds, [report])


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
                     prior_weight: float = 10.0, iterations: int = 15) -> Fit:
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


# ---------------------------------------------------------------------------------- recombination
def transfer_expression(model: MultilinearModel, identity: Fit, expression: Fit) -> torch.Tensor:
    """[B, n, 3]: the identities of ``identity`` performing the expressions of ``expression``
    (Vlasic et al. 2005): model(identity.w_id, expression.w_exp). B is broadcast (1 with B)."""
    B = max(identity.w_id.shape[0], expression.w_exp.shape[0])
    if identity.w_id.shape[0] not in (1, B) or expression.w_exp.shape[0] not in (1, B):
        raise ValueError(f"transfer_expression: {identity.w_id.shape[0]} identities and "
                         f"{expression.w_exp.shape[0]} expressions do not broadcast")
    return model(identity.w_id.expand(B, -1), expression.w_exp.expand(B, -1))


def retarget(model: MultilinearModel, w_id: torch.Tensor, w_exp: torch.Tensor) -> torch.Tensor:
    """[T, n, 3]: one identity w_id [m2] performing an expression sequence w_exp [T, m3] (e.g. the
    ``w_exp`` of :func:`fit_scan` on each frame of another person's performance)."""
    w_id = torch.as_tensor(w_id)
    if w_id.ndim == 2 and w_id.shape[0] == 1:
        w_id = w_id[0]
    if w_id.ndim != 1:
        raise ValueError(f"retarget: w_id must be one identity [m2], got {tuple(w_id.shape)}")
    w_exp = torch.as_tensor(w_exp)
    if w_exp.ndim == 1:
        w_exp = w_exp[None]
    return model(w_id.expand(w_exp.shape[0], -1), w_exp)
