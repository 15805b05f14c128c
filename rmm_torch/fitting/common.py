"""What both model fits share: the result (:class:`Fit`), the Gaussian prior on the coefficients,
the pose's parametrisation and the batched Levenberg-Marquardt step."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
import torch

from ..geometry import Similarity
from ..model import MultilinearModel

POSES = ("none", "rigid", "similarity")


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
