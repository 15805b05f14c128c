"""The surface fit of a corrupt slot: a non-rigid fit of its estimate to the scan's surface by a
smooth displacement field that keeps the estimate's correspondence, and the scan noise estimate
that stops it.

:func:`fit_surface` minimises, over the field U = Phi C (Phi [n, K] the smoothest eigenvectors of
the template's graph Laplacian, C [K, 3]),

    E(C) = sum_k w_k (m_k . (y_k - q_k))^2 / sigma^2                 surface, point-to-plane
         + sum_l v_l |y_l - p_l|^2 / landmark_sigma^2                landmarks
         + a n sum_j lambda_j^2 |C_j|^2                              bending (stiffness a)
         + tangential sum_v |P_v U_v|^2                              keep the correspondence

with y = T(start) + U in scan coordinates, q_k / m_k the nearest scan vertex and its normal (pairs
farther than ``rho`` or whose normals differ by more than acos(``normal_agreement``) dropped:
occluders, holes, the scan's border), w_k, v_l Cauchy weights at 3 sigma (spikes, wrong
landmarks), sigma re-estimated robustly each round and P_v = I - n_v n_v^T the projector onto the
start's tangent plane at vertex v. The last term is the prior where the scan says nothing along the
surface: point-to-plane data fix the normal part of each vertex only. The stiffness is lowered
step by step (optimal-step non-rigid ICP, Amberg et al. 2007), ``rounds`` correspondence updates
per step, each an exact solve of the 3K x 3K normal equations.

Discrepancy principle: given the scan's noise, the stiffness is lowered only while the fit's robust
point-to-plane residual stays above it; the level whose fit explains the scan better than its noise
does is undone (a start that already does so is returned unchanged). Without it, the fit of a
sparse scan follows its sampling (docs/scans.md).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.linalg import eigsh

from ..energies.data_term import RHO
from ..geometry import Similarity, vertex_adjacency, vertex_normals
from .alignment import PreparedScan, landmark_residuals


_SMOOTH_BASES: dict = {}


#: the displacement basis' size: the smoothest eigenvectors of the template's graph Laplacian
SURFACE_COMPONENTS = 200
#: the bending stiffness schedule, lowered step by step (optimal-step non-rigid ICP, Amberg et al. 2007)
SURFACE_STIFFNESS = (100.0, 30.0, 10.0, 3.0, 1.0, 0.3, 0.1, 0.03, 0.01)
#: correspondence updates per stiffness level
SURFACE_ROUNDS = 2
#: the tangential prior's weight: without it the fit slides the correspondence (real faces: tangential
#: error 0.94 -> 1.62 mm at weight 0.01, 0.93 at 1; docs/scans.md)
SURFACE_TANGENTIAL = 1.0
#: the scans' landmark noise (mm): the simulated scans' is 1 mm
LANDMARK_SIGMA = 1.0


def smooth_basis(faces, n: int, components: int = SURFACE_COMPONENTS) -> Tuple[np.ndarray, np.ndarray]:
    """(basis [n, K], eigenvalues [K]): the K smoothest eigenvectors of the template's graph
    Laplacian (random-walk normalised; columns scaled to mean square 1, so a unit coefficient moves
    vertices by about 1 mm), the basis of :func:`fit_surface`'s displacement field.

    Cost: one shift-invert Lanczos run (about 4 s at n = 5996, K = 200; 1.3 s at K = 100), cached
    per mesh. Raises ``ValueError`` on a mesh with fewer than 4 vertices.
    """
    faces = faces.cpu().numpy() if torch.is_tensor(faces) else np.asarray(faces)
    if n < 4:
        raise ValueError(f"a smooth basis needs at least 4 vertices, got {n}")
    key = (hashlib.sha1(np.ascontiguousarray(faces, dtype=np.int64).tobytes()).hexdigest(), n, components)
    if key not in _SMOOTH_BASES:
        adj = vertex_adjacency(faces, n)
        deg = np.asarray(adj.sum(1)).ravel()
        inv_sqrt = 1.0 / np.sqrt(np.maximum(deg, 1.0))
        L = sp.identity(n) - sp.diags(inv_sqrt) @ adj @ sp.diags(inv_sqrt)
        k = min(components, n - 2)
        # shift-invert just below 0: the smallest eigenvalues, fast and deterministic (fixed v0)
        vals, vecs = eigsh(L.tocsc(), k=k, sigma=-1e-3, which="LM", v0=np.full(n, 1.0 / np.sqrt(n)))
        order = np.argsort(vals)
        vals, vecs = np.clip(vals[order], 0.0, None), vecs[:, order]
        basis = inv_sqrt[:, None] * vecs
        basis *= np.sqrt(n) / np.linalg.norm(basis, axis=0, keepdims=True)
        if len(_SMOOTH_BASES) > 8:
            _SMOOTH_BASES.clear()
        _SMOOTH_BASES[key] = (basis, vals)
    return _SMOOTH_BASES[key]


@dataclass
class SurfaceFit:
    """Result of :func:`fit_surface`: the fitted ``shape`` [n, 3] in *scan* coordinates, the
    ``inlier_share`` of template vertices paired with the scan in the last round, the data noise
    ``sigma`` (mm), the landmark residuals [L] (mm, NaN where absent), the median distance of
    the paired vertices to their nearest scan vertex ``scan_distance`` (mm) and the mean
    ``movement`` (mm) from the start."""

    shape: torch.Tensor
    inlier_share: float
    sigma: float
    landmark_residuals: torch.Tensor
    scan_distance: float
    movement: float


def fit_surface(scan: PreparedScan, start: torch.Tensor, faces: torch.Tensor, transform: Similarity,
                basis: Tuple[np.ndarray, np.ndarray], landmark_indices: Optional[torch.Tensor] = None,
                stiffness: Tuple[float, ...] = SURFACE_STIFFNESS, rounds: int = SURFACE_ROUNDS, rho: float = RHO,
                landmark_sigma: float = LANDMARK_SIGMA, tangential: float = SURFACE_TANGENTIAL,
                normal_agreement: float = 0.5,
                noise: Optional[float] = None) -> SurfaceFit:
    """Non-rigid fit of ``start`` [n, 3] (model coordinates, placed on the scan by ``transform``)
    to the scan's surface by a smooth displacement field U = Phi C (Phi [n, K] = ``basis``, C [K, 3]);
    the energy, the stiffness schedule and the noise rule are in the module docstring.

    ``noise`` (mm; e.g. :func:`scan_noise`): the stiffness is lowered only while the fit's robust
    point-to-plane residual stays above it. K is capped at m / 20 for a scan of m points.
    Cost per round: one kd-tree query O(n log m) plus O(n K^2): about 0.3 s at n = 5996, K = 200.
    """
    problem = _SurfaceProblem(scan, start, faces, transform, basis, landmark_indices, rho, landmark_sigma,
                              tangential, normal_agreement)
    C = C_before = np.zeros((problem.K, 3))
    state = problem.pairs(C)
    for a in stiffness:
        if state is None:
            break
        if noise is not None and state[5] < noise:  # the previous level fits better than the noise allows
            C = C_before
            state = problem.pairs(C)
            break
        C_before = C
        for _ in range(rounds):
            if state is None:
                break
            C = problem.solve(state, a)
            state = problem.pairs(C)
    else:
        if noise is not None and state is not None and state[5] < noise:
            C = C_before
            state = problem.pairs(C)
    sigma, share, distance = (state[5], state[6], state[7]) if state is not None else (float("nan"), 0.0, float("nan"))
    y = problem.y0 + problem.Phi @ C
    residuals = landmark_residuals(scan, torch.from_numpy(y), landmark_indices)
    movement = float(np.linalg.norm(y - problem.y0, axis=1).mean())
    return SurfaceFit(torch.from_numpy(y), share, sigma, residuals, distance, movement)


class _SurfaceProblem:
    """The surface fit's fixed parts (basis, start in scan coordinates, its normals, the priors' matrices),
    its pairs of a field C [K, 3] and the solve of one stiffness level's normal equations."""

    def __init__(self, scan, start, faces, transform, basis, landmark_indices, rho, landmark_sigma, tangential,
                 normal_agreement):
        start = start.detach().to("cpu", torch.float64).reshape(-1, 3)
        self.n = n = start.shape[0]
        Phi, lam = basis
        self.K = K = max(1, min(Phi.shape[1], scan.vertices.shape[0] // 20))
        self.Phi, lam = Phi[:, :K], lam[:K]
        self.y0 = transform.apply(start).numpy()
        self.normals = vertex_normals(start.numpy(), faces.cpu().numpy()) @ transform.R.numpy().T
        self.lm_ids = self.lm_pos = None
        if landmark_indices is not None and scan.landmarks is not None:
            present = torch.isfinite(scan.landmarks).all(1)
            if bool(present.any()):
                self.lm_ids = landmark_indices[present].numpy()
                self.lm_pos = scan.landmarks[present].numpy()
        # coefficient order: index 3 j + a is coordinate a of basis function j (C.reshape(-1))
        tangent_plane = np.kron(self.Phi.T @ self.Phi, np.eye(3))
        normal_part = (self.Phi[:, :, None] * self.normals[:, None, :]).reshape(n, 3 * K)
        tangent_plane -= normal_part.T @ normal_part
        self.tangent_plane = tangent_plane
        self.bending = np.diag(np.repeat(lam ** 2, 3) * n)
        self.sv, self.sn, self.tree = scan.vertices.numpy(), scan.normals.numpy(), scan.tree
        self.rho, self.landmark_sigma, self.tangential = rho, landmark_sigma, tangential
        self.normal_agreement = normal_agreement

    def pairs(self, C):
        """(y, q, m, r, keep, sigma, inlier share, median distance) of the field C, or None."""
        y = self.y0 + self.Phi @ C
        d, idx = self.tree.query(y, k=1)
        q, m = self.sv[idx], self.sn[idx]
        r = ((y - q) * m).sum(1)
        keep = (d <= self.rho) & (np.abs((self.normals * m).sum(1)) >= self.normal_agreement)
        if not keep.any():
            return None
        sigma = max(1.4826 * float(np.median(np.abs(r[keep]))), 0.05)
        return y, q, m, r, keep, sigma, float(keep.mean()), float(np.median(d[keep]))

    def solve(self, state, a: float) -> np.ndarray:
        """The field C [K, 3] minimising the energy at stiffness ``a`` with the pairs of ``state``."""
        n, K, Phi, y0 = self.n, self.K, self.Phi, self.y0
        y, q, m, r, keep, sigma, _, _ = state
        w = keep / (1.0 + (r / (3.0 * sigma)) ** 2) / sigma ** 2
        J = (m[:, None, :] * Phi[:, :, None]).reshape(n, 3 * K)  # r = J C + r0
        r0 = ((y0 - q) * m).sum(1)
        H = J.T @ (w[:, None] * J) + a * self.bending + self.tangential * self.tangent_plane
        g = J.T @ (w * r0)
        if self.lm_ids is not None:
            res = np.linalg.norm(y[self.lm_ids] - self.lm_pos, axis=1)
            v = 1.0 / (1.0 + (res / (3.0 * self.landmark_sigma)) ** 2) / self.landmark_sigma ** 2
            Pl = Phi[self.lm_ids]
            H += np.kron(Pl.T @ (v[:, None] * Pl), np.eye(3))
            g += (Pl.T @ (v[:, None] * (y0[self.lm_ids] - self.lm_pos))).reshape(-1)
        return np.linalg.solve(H, -g).reshape(K, 3)


def scan_noise(scan: PreparedScan, k: int = 12, sample: int = 2000, seed: int = 0) -> float:
    """Robust noise level (mm) of a scan's points about their local planes: 1.4826 x the median
    distance of a point to the least-squares plane of its k nearest neighbours (itself excluded),
    divided by sqrt(1 + 1/k), on up to ``sample`` random points. On a sparse scan it includes the
    sampling's curvature bias, which a fit to the scan's nearest vertices also sees."""
    v = scan.vertices.numpy()
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(v), size=min(sample, len(v)), replace=False)
    _, idx = scan.tree.query(v[pick], k=min(k + 1, len(v)))
    nb = v[idx[:, 1:]]
    centre = nb.mean(1, keepdims=True)
    _, _, vt = np.linalg.svd(nb - centre, full_matrices=False)
    normal = vt[:, -1]
    # a point's offset from the plane of k noisy neighbours has variance sigma^2 (1 + 1/k)
    kk = idx.shape[1] - 1
    return 1.4826 * float(np.median(np.abs(((v[pick] - centre[:, 0]) * normal).sum(1)))) / np.sqrt(1 + 1 / kk)
