"""The subspace fit of a corrupt slot: the directions in which completed shapes are uncertain (the
residual subspace of the additive fit over the registered shapes) and the MAP fit of the slot's
estimate to its scan in that subspace, with the subspace's variances as the prior.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch
from scipy.sparse.linalg import eigsh

from ..completion.baselines import additive_design
from ..completion.estimators import apply_weights, registered_rows
from ..database import FaceDatabase
from ..energies.data_term import RHO
from ..geometry import Similarity
from ..model import sorted_eigh
from ..streaming import centred_gram
from .alignment import PreparedScan, icp


#: the residual subspace's size (its directions holding more than a 1e-9 share of the variation)
SUBSPACE_COMPONENTS = 50
#: the subspace fit's rounds (ICP + solve)
SUBSPACE_ROUNDS = 10


def residual_subspace(db: FaceDatabase, components: int = SUBSPACE_COMPONENTS, rel_tol: float = 1e-9, dense_up_to: int = 3000,
                      centred: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """Where completed shapes are uncertain: principal directions of what the least-squares
    additive fit leaves unexplained in the registered shapes (the identity x expression
    interaction, predictable or not), with their variances.

    R = P X_obs with P = I - Q Q^T the projector off the additive design's column space (Q its
    orthonormal basis [N_obs, d2 + d3 - 1]); from P G P, G the Gram matrix (O(N_obs^2 d1)),
    directions u_k = R^T v_k / s_k and variances s_k^2 / dof, dof = N_obs minus the additive
    fit's rank (so the variances are unbiased): the Gaussian prior of :func:`fit_subspace`.

    Memory: the one N_obs^2 Gram matrix, projected in place. Time beyond it: a dense
    eigendecomposition up to ``dense_up_to`` registered shapes, else the top ``components``
    eigenpairs by Lanczos (O(N_obs^2) per iteration). ``centred``: (mean, Gram matrix) from
    :func:`registered_gram` when already computed; the Gram matrix is then consumed.

    Returns (basis [K, n, 3] orthonormal over the 3n coordinates, variances [K] in mm^2): the
    directions holding more than ``rel_tol`` of the total variation, K <= ``components`` (0 on
    exactly additive data).
    """
    d2, d3, n, _ = db.shapes.shape
    registered = db.registered.reshape(-1)
    flat, rows = registered_rows(db)
    mean, gram = centred if centred is not None else centred_gram(flat, rows)
    total = float(gram.trace())
    A = additive_design(d2, d3)[registered]
    U, S, _ = torch.linalg.svd(A, full_matrices=False)
    Q = U[:, S > S.max() * max(A.shape) * torch.finfo(torch.float64).eps]
    dof = max(int(registered.sum()) - Q.shape[1], 1)
    GQ = gram @ Q
    # P G P = G - Q (G Q)^T - (G Q) Q^T + Q (Q^T G Q) Q^T, in place
    gram.addmm_(Q, GQ.T, alpha=-1.0).addmm_(GQ, Q.T, alpha=-1.0).addmm_(Q @ (Q.T @ GQ), Q.T)
    del GQ
    k = min(components, gram.shape[0])
    if gram.shape[0] <= dense_up_to or k >= gram.shape[0] - 1:
        vals, vecs = sorted_eigh(gram)
        vals, vecs = vals[:k], vecs[:, :k]
    else:
        w, v = eigsh(gram.numpy(), k=k, which="LA")
        order = torch.from_numpy(w).argsort(descending=True)
        vals, vecs = torch.from_numpy(w)[order].clamp_min(0), torch.from_numpy(v)[:, order]
        signs = torch.sign(vecs[vecs.abs().argmax(dim=0), torch.arange(k)])
        vecs = vecs * torch.where(signs == 0, torch.ones_like(signs), signs)
    del gram
    keep = vals > rel_tol * total
    vals, vecs = vals[keep], vecs[:, keep]
    vecs = vecs - Q @ (Q.T @ vecs)  # P v (v already lies in P's range up to rounding)
    weights = vecs.T / vals.sqrt()[:, None]
    basis = apply_weights(weights, flat, rows, torch.empty(weights.shape[0], flat.shape[1], dtype=torch.float64), mean)
    return basis.reshape(-1, n, 3), vals / dof


@dataclass
class SubspaceFit:
    """Result of :func:`fit_subspace`: ``shape`` [n, 3] (model coordinates), the refined
    model -> scan ``transform``, ``coefficients`` [K], the estimated point-to-plane noise
    ``sigma`` (mm), the ``inlier_share`` of template vertices within rho of the scan, and the
    mean vertex ``movement`` (mm) from the base shape."""

    shape: torch.Tensor
    transform: Similarity
    coefficients: torch.Tensor
    sigma: float
    inlier_share: float
    movement: float


def fit_subspace(scan: PreparedScan, base: torch.Tensor, basis: torch.Tensor, variances: torch.Tensor,
                 transform: Similarity, iterations: int = SUBSPACE_ROUNDS, rho: float = RHO,
                 icp_iterations: int = 3, tangential_weight: float = 0.0,
                 landmark_indices: Optional[torch.Tensor] = None, landmark_sigma: float = 1.0) -> SubspaceFit:
    """MAP fit of x = base + sum_k c_k basis_k, c ~ N(0, diag(variances)), to a scan.

    Each of ``iterations`` rounds: ``icp_iterations`` rigid ICP steps of the transform at the
    current shape, then nearest scan vertices (pairs farther than ``rho`` dropped, as E_D's
    truncation and ICP do), point-to-plane residuals r_k = m_k . (T(x_k) - q_k), which are linear
    in c, and the exact ridge solve of sum_k r_k^2 / sigma^2 + sum_j c_j^2 / variances_j with the
    noise sigma re-estimated robustly (1.4826 x median |r|, at least 0.01 mm) from the residuals.
    Point-to-plane data fix only the surface-normal part of each vertex: the prior's directions
    couple vertices, so the tangential part follows from the shape (a point-to-plane fit of free
    vertices would let them slide). ``tangential_weight`` w > 0 adds w times the squared tangential
    part of each pair's offset (w = 1: point-to-point), which pulls a start far from the scan (several
    mm, e.g. a model's mean face) in faster, at the price of the nearest scan point's sampling bias.
    With ``landmark_indices`` [L] (template vertex ids of the scan's landmarks, absent ones NaN in
    the scan) each present landmark adds |T(x_l) - p_l|^2 / ``landmark_sigma``^2: the only
    tangential evidence a point-to-plane fit has.
    Cost per round: one kd-tree query O(n log m) plus O(n K^2).

    Args:
        base: [n, 3] the start shape (model coordinates); basis: [K, n, 3]; variances: [K] (mm^2).
        transform: model -> scan, e.g. from :func:`landmark_alignment` and :func:`icp`.
    """
    base = base.detach().to("cpu", torch.float64).reshape(-1, 3)
    n, K = base.shape[0], basis.shape[0]
    B = basis.detach().to("cpu", torch.float64).reshape(K, n, 3).permute(1, 2, 0)  # [n, 3, K]
    inv_var = 1.0 / variances.detach().to("cpu", torch.float64).clamp_min(1e-12)
    c = torch.zeros(K, dtype=torch.float64)
    sigma, share = float("nan"), 0.0
    landmarks = None
    if landmark_indices is not None and scan.landmarks is not None:
        present = torch.isfinite(scan.landmarks).all(1)
        ids = landmark_indices[present]
        landmarks = scan.landmarks[present].to(torch.float64)
        B_landmarks, base_landmarks = B.index_select(0, ids), base.index_select(0, ids)
    x = base
    for _ in range(max(iterations, 1)):
        if icp_iterations > 0:
            transform, _ = icp(scan, x, transform, icp_iterations, rho)
        y = transform.apply(x)
        d, idx = scan.nearest(y)
        keep = torch.from_numpy(np.flatnonzero(d.numpy() <= rho))
        share = keep.numel() / n
        if keep.numel() < max(3, K // 4):
            break
        near = idx.index_select(0, keep)
        q, m = scan.vertices.index_select(0, near), scan.normals.index_select(0, near)
        # offset d = s R (base + B c) + t - q = J c + d0 (scan frame); r = m . d is its normal part
        J = transform.s * torch.einsum("ab,kbj->kaj", transform.R, B.index_select(0, keep))
        d0 = transform.apply(base.index_select(0, keep)) - q
        A = torch.einsum("ka,kaj->kj", m, J)
        b = (d0 * m).sum(1)
        r = A @ c + b
        sigma = max(1.4826 * float(r.abs().median()), 0.01)
        H, g = A.T @ A, A.T @ b
        if tangential_weight > 0:  # m m^T + w (I - m m^T) = (1 - w) m m^T + w I
            H = (1 - tangential_weight) * H + tangential_weight * torch.einsum("kaj,kal->jl", J, J)
            g = (1 - tangential_weight) * g + tangential_weight * torch.einsum("kaj,ka->j", J, d0)
        H, g = H / sigma ** 2, g / sigma ** 2
        if landmarks is not None:
            Jl = transform.s * torch.einsum("ab,kbj->kaj", transform.R, B_landmarks)
            dl = transform.apply(base_landmarks) - landmarks
            H = H + torch.einsum("kaj,kal->jl", Jl, Jl) / landmark_sigma ** 2
            g = g + torch.einsum("kaj,ka->j", Jl, dl) / landmark_sigma ** 2
        c = torch.linalg.solve(H + torch.diag(inv_var), -g)
        x = base + (B @ c)
    movement = float((x - base).norm(dim=1).mean())
    return SubspaceFit(x, transform, c, sigma, share, movement)
