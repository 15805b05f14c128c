"""The fit of a learned model to targets in its own topology (registered meshes), batched and
differentiable through the optimum."""
from __future__ import annotations

from typing import Optional

import torch

from ..errors import DataError
from ..model import MultilinearModel
from .common import (POSES, Fit, _check_prior, _jacobian, _lm_solve, _normal_equations, _pose_size, _prior,
                     _prior_terms, _skew, _step, _weighted_similarity)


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
