"""Corrupt scans: preparation, landmark similarity alignment, ICP and the data term E_D (paper eq. 5).

All transforms map *model* coordinates to *scan* coordinates, y = s R v + t; the scan itself is
never moved. Distances and the truncation radius are in scan units (mm).

Cost per E_D evaluation: one exact kd-tree query of the n model vertices into the scan
(``scipy.spatial.cKDTree``, O(n log m)) plus O(n) arithmetic.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from .database import Scan
from .errors import DataError

log = logging.getLogger(__name__)

RHO = 5.0  #: truncation radius of E_D and ICP rejection distance (mm), rmm-spec section 3
ICP_ITERATIONS = 20  #: fixed ICP count (rmm-spec section 3.3)


# ---------------------------------------------------------------------------------- transforms
@dataclass
class Similarity:
    """y = s R x + t (model -> scan). ``R`` [3, 3] float64, ``t`` [3]."""

    s: float
    R: torch.Tensor
    t: torch.Tensor

    @classmethod
    def identity(cls, dtype=torch.float64) -> "Similarity":
        return cls(1.0, torch.eye(3, dtype=dtype), torch.zeros(3, dtype=dtype))

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """[..., 3] model -> scan coordinates, in ``x``'s dtype."""
        return self.s * x @ self.R.T.to(x.dtype) + self.t.to(x.dtype)

    def inverse_apply(self, y: torch.Tensor) -> torch.Tensor:
        """[..., 3] scan -> model coordinates, in ``y``'s dtype."""
        return (y - self.t.to(y.dtype)) @ self.R.to(y.dtype) / self.s

    def then(self, other: "Similarity") -> "Similarity":
        """The transform x -> other(self(x))."""
        return Similarity(other.s * self.s, other.R @ self.R, other.s * self.t @ other.R.T + other.t)

    def as_dict(self) -> dict:
        return {"scale": self.s, "rotation": self.R.tolist(), "translation": self.t.tolist()}


def fit_similarity(source: torch.Tensor, target: torch.Tensor, scale: bool = True) -> Similarity:
    """Least-squares s, R, t with target ~ s R source + t (Umeyama 1991; reflections excluded).

    The original tool uses s = RMS(target) / RMS(source), which is biased when the point sets do
    not match exactly; the Umeyama scale is the least-squares optimum. Raises ``ValueError`` on
    fewer than 3 points or a degenerate (collinear) source.
    """
    source = source.to(torch.float64)
    target = target.to(torch.float64)
    if source.shape[0] < 3:
        raise ValueError(f"{source.shape[0]} point pairs, at least 3 are needed")
    mu_s, mu_t = source.mean(0), target.mean(0)
    a, b = source - mu_s, target - mu_t
    var_s = float((a * a).sum()) / a.shape[0]
    sv = torch.linalg.svdvals(a)
    if var_s <= 0 or float(sv[1]) <= 1e-9 * float(sv[0]):
        raise ValueError("the points are collinear or coincide")
    cov = b.T @ a / a.shape[0]
    U, S, Vh = torch.linalg.svd(cov)
    D = torch.ones(3, dtype=torch.float64)
    if float(torch.linalg.det(U) * torch.linalg.det(Vh)) < 0:
        D[2] = -1
    R = U @ torch.diag(D) @ Vh
    s = float((S * D).sum()) / var_s if scale else 1.0
    t = mu_t - s * mu_s @ R.T
    return Similarity(s, R, t)


# ---------------------------------------------------------------------------------- scans
def vertex_normals(vertices: np.ndarray, faces: Optional[np.ndarray] = None, k: int = 12) -> np.ndarray:
    """Unit normals [m, 3] of a scan (sign arbitrary: E_D and ICP only use the normal's line).

    With faces: per incident face (e1 x e2) / (|e1|^2 |e2|^2), e1, e2 the edges leaving the vertex
    (Max 1999, as the original). Without faces, or at vertices no face touches: the normal of the
    least-squares plane through the k nearest neighbours.
    """
    v = np.asarray(vertices, dtype=np.float64)
    normals = np.zeros_like(v)
    if faces is not None and len(faces):
        f = np.asarray(faces, dtype=np.int64)
        for c in range(3):
            p, q, r = f[:, c], f[:, (c + 1) % 3], f[:, (c + 2) % 3]
            e1, e2 = v[q] - v[p], v[r] - v[p]
            w = np.cross(e1, e2) / np.maximum((e1 * e1).sum(1) * (e2 * e2).sum(1), 1e-300)[:, None]
            np.add.at(normals, p, w)
    length = np.linalg.norm(normals, axis=1)
    bad = length <= 1e-12
    if bad.any():
        kk = min(k, len(v))
        _, idx = cKDTree(v).query(v[bad], k=kk)
        nb = v[np.atleast_2d(idx)] - v[np.atleast_2d(idx)].mean(1, keepdims=True)
        # the plane's normal: the 3 x 3 scatter's least eigenvector (eigh of [m, 3, 3], not an SVD of [m, k, 3])
        _, vecs = np.linalg.eigh(np.einsum("mki,mkj->mij", nb, nb))
        normals[bad] = vecs[:, :, 0]
        length = np.linalg.norm(normals, axis=1)
    return normals / np.maximum(length, 1e-300)[:, None]


class PreparedScan:
    """A scan with its normals and kd-tree, built once (rmm-spec section 3.1)."""

    def __init__(self, scan: Scan):
        self.name = scan.name
        self.vertices = scan.vertices.to(torch.float64)
        v = self.vertices.numpy()
        faces = scan.faces.numpy() if scan.faces is not None else None
        self.normals = torch.from_numpy(vertex_normals(v, faces))
        self.tree = cKDTree(v)
        self.landmarks = scan.landmarks

    def nearest(self, points: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(distance [k], index [k]) of the nearest scan vertex of each point [k, 3] (exact)."""
        d, idx = self.tree.query(points.detach().cpu().numpy(), k=1)
        return torch.from_numpy(d), torch.from_numpy(idx.astype(np.int64))


def landmark_alignment(scan: PreparedScan, model_landmarks: torch.Tensor, slot: str, scale: bool = True) -> Similarity:
    """Similarity (``scale``) or rigid transform from the template landmarks of the current
    estimate [L, 3] to the scan's present landmarks (absent ones skipped). Fewer than 3 usable
    landmarks -> ``DataError``."""
    if scan.landmarks is None:
        raise DataError(f"{slot} ({scan.name}): the scan has no landmarks; at least 3 are needed to align it")
    present = torch.isfinite(scan.landmarks).all(1)
    if int(present.sum()) < 3:
        raise DataError(f"{slot} ({scan.name}): {int(present.sum())} usable landmarks, at least 3 are needed")
    try:
        return fit_similarity(model_landmarks[present], scan.landmarks[present], scale=scale)
    except ValueError as exc:
        raise DataError(f"{slot} ({scan.name}): cannot align the landmarks ({exc})") from None


def overlap(scan: PreparedScan, vertices: torch.Tensor, transform: Similarity, rho: float = RHO) -> float:
    """Share of the model vertices [n, 3] within ``rho`` of the scan after ``transform``."""
    d, _ = scan.nearest(transform.apply(vertices))
    return float((d <= rho).double().mean())


def icp(scan: PreparedScan, vertices: torch.Tensor, transform: Similarity, iterations: int = ICP_ITERATIONS,
        reject: float = RHO) -> Tuple[Similarity, bool]:
    """Rigid point-to-plane ICP refinement of ``transform`` (rmm-spec section 3.3).

    Each of the fixed ``iterations``: nearest scan vertex of every mapped model vertex, pairs
    farther than ``reject`` dropped, targets = projections onto the neighbours' tangent planes, a
    rigid (no scale) Procrustes increment composed into the transform. Returns (transform, ok);
    on failure (fewer than 3 pairs, degenerate) the input transform comes back with ok False.
    """
    current = transform
    vertices = vertices.detach().to("cpu", torch.float64)  # the scan and its kd-tree live on the CPU
    for _ in range(iterations):
        y = current.apply(vertices)
        d, idx = scan.nearest(y)
        # index with explicit long tensors: boolean-mask indexing costs milliseconds here
        keep = torch.from_numpy(np.flatnonzero(d.numpy() <= reject))
        if keep.numel() < 3:
            return transform, False
        near = idx.index_select(0, keep)
        q, m = scan.vertices.index_select(0, near), scan.normals.index_select(0, near)
        yk = y.index_select(0, keep)
        targets = yk - ((yk - q) * m).sum(1, keepdim=True) * m
        try:
            step = fit_similarity(yk, targets, scale=False)
        except ValueError:
            return transform, False
        current = current.then(step)
    return current, True


# ---------------------------------------------------------------------------------- E_D
def point_to_plane_energy(vertices: torch.Tensor, closest: torch.Tensor, normals: torch.Tensor,
                          factors: torch.Tensor, transform: Similarity) -> torch.Tensor:
    """E_D / w_D = (1/n) sum_k |c_k r_k|^2 with frozen correspondences (differentiable in vertices).

    r_k = (1/s) R^T ((y_k - q_k) . m_k) m_k, y_k = s R v_k + t: the point-to-plane residual mapped
    back to model units; c_k the frozen truncation factors.
    """
    y = transform.apply(vertices.reshape(-1, 3))
    rho = ((y - closest) * normals).sum(1, keepdim=True) * normals
    r = factors[:, None] * (rho @ transform.R) / transform.s
    return (r * r).sum() / y.shape[0]


class DataTerm:
    """E_D of one corrupt slot (paper eq. 5, rmm-spec section 3.4), without the weight w_D.

    At each evaluation the nearest scan vertex of every mapped model vertex is found on detached
    coordinates; the residual is point-to-plane. Truncation: where the point-to-point distance
    d_k exceeds s rho, the residual is scaled by c_k = s rho / d_k, so each vertex costs at most
    rho^2. Unlike the original (which pulls truncated vertices with the force of the scaled
    residual, 2 r_k), c_k is treated as a constant of the energy and the gradient is exact for
    it, 2 c_k r_k: a far outlier pulls ever less (robust), and value and gradient agree (a
    gradient check with frozen correspondences passes).
    """

    def __init__(self, scan: PreparedScan, transform: Similarity, rho: float = RHO):
        self.scan, self.transform, self.rho = scan, transform, rho

    def correspondences(self, vertices: torch.Tensor):
        """(closest [n, 3], normals [n, 3], factors [n]) for the current vertices [n, 3]."""
        y = self.transform.apply(vertices.detach().reshape(-1, 3))
        d, idx = self.scan.nearest(y)
        cap = self.transform.s * self.rho
        factors = torch.where(d > cap, cap / d.clamp_min(1e-300), torch.ones_like(d))
        return self.scan.vertices.index_select(0, idx), self.scan.normals.index_select(0, idx), factors

    @torch.no_grad()
    def value_and_grad(self, vertices: torch.Tensor) -> Tuple[float, torch.Tensor]:
        """(E_D, dE_D/dvertices) for vertices [n, 3] (or [3n]) on any device and dtype; the scan
        side (kd-tree, normals) is CPU float64, and the gradient comes back like ``vertices``."""
        device, dtype = vertices.device, vertices.dtype
        v = vertices.reshape(-1, 3).to("cpu", torch.float64)
        q, m, c = self.correspondences(v)
        T = self.transform
        y = T.apply(v)
        r = c[:, None] * ((((y - q) * m).sum(1, keepdim=True) * m) @ T.R) / T.s
        n = v.shape[0]
        grad = (2.0 / n * c[:, None] * r).reshape(vertices.shape)
        return float((r * r).sum()) / n, grad.to(device, dtype)


# ---------------------------------------------------------------------------------- subspace fit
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
                 transform: Similarity, iterations: int = 10, rho: float = RHO,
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


# ---------------------------------------------------------------------------------- surface fit
_SMOOTH_BASES: dict = {}


def smooth_basis(faces, n: int, components: int = 200) -> Tuple[np.ndarray, np.ndarray]:
    """(basis [n, K], eigenvalues [K]): the K smoothest eigenvectors of the template's graph
    Laplacian (random-walk normalised; columns scaled to mean square 1, so a unit coefficient moves
    vertices by about 1 mm), the basis of :func:`fit_surface`'s displacement field.

    Cost: one shift-invert Lanczos run (about 4 s at n = 5996, K = 200; 1.3 s at K = 100), cached
    per mesh. Raises ``ValueError`` on a mesh with fewer than 4 vertices.
    """
    import hashlib

    import scipy.sparse as sp
    from scipy.sparse.linalg import eigsh

    from .energies import vertex_adjacency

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


def mean_motion(transform: Similarity, vertices: torch.Tensor) -> float:
    """Mean distance (mm) a transform moves the vertices [n, 3]."""
    v = vertices.detach().to("cpu", torch.float64).reshape(-1, 3)
    return float((transform.apply(v) - v).norm(dim=1).mean())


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
                stiffness: Tuple[float, ...] = (1.0, 0.1, 0.01), rounds: int = 3, rho: float = RHO,
                landmark_sigma: float = 1.0, tangential: float = 1.0, normal_agreement: float = 0.5,
                noise: Optional[float] = None) -> SurfaceFit:
    """Non-rigid fit of ``start`` [n, 3] (model coordinates, placed on the scan by ``transform``)
    to the scan's surface by a smooth displacement field U = Phi C (Phi [n, K], C [K, 3]):

        E(C) = sum_k w_k (m_k . (y_k - q_k))^2 / sigma^2                 surface, point-to-plane
             + sum_l v_l |y_l - p_l|^2 / landmark_sigma^2                landmarks
             + a n sum_j lambda_j^2 |C_j|^2                              bending (stiffness a)
             + tangential sum_v |P_v U_v|^2                              keep the correspondence

    y = T(start) + U in scan coordinates, q_k / m_k the nearest scan vertex and its normal (pairs
    farther than ``rho`` or whose normals differ by more than acos(``normal_agreement``) dropped:
    occluders, holes, the scan's border), w_k, v_l Cauchy weights at 3 sigma (spikes, wrong
    landmarks), sigma re-estimated robustly each round, P_v = I - n_v n_v^T the projector onto the
    start's tangent plane at vertex v. The last term is the prior where the scan says nothing
    along the surface: point-to-plane data fix the normal part of each vertex only, and without it
    the fit slides the correspondence (measured on real faces: tangential error 0.94 -> 1.62 mm
    at weight 0.01, kept at 0.93 at 1). The stiffness is lowered step by step (optimal-step
    non-rigid ICP, Amberg et al. 2007), ``rounds`` correspondence updates per step, each an exact
    solve of the 3K x 3K normal equations.

    Discrepancy principle: with ``noise`` (mm; e.g. :func:`scan_noise`), the stiffness is lowered
    only while the fit's robust point-to-plane residual stays above it; the level whose fit
    explains the scan better than its noise does is undone (a start that already does so is
    returned unchanged). Without it, the fit of a sparse scan follows its sampling (measured on the
    built-in 576-vertex face: 0.03 -> 0.43 mm). K is also capped at m / 20 for a scan of m points.

    Cost per round: one kd-tree query O(n log m) plus O(n K^2): about 0.3 s at n = 5996, K = 200,
    so 6 s per slot for the stage's 9 stiffness levels x 2 rounds when the noise rule does not stop it.
    """
    start = start.detach().to("cpu", torch.float64).reshape(-1, 3)
    n = start.shape[0]
    Phi, lam = basis
    K = max(1, min(Phi.shape[1], scan.vertices.shape[0] // 20))
    Phi, lam = Phi[:, :K], lam[:K]
    y0 = transform.apply(start).numpy()
    normals = vertex_normals(start.numpy(), faces.cpu().numpy()) @ transform.R.numpy().T
    lm_ids = lm_pos = None
    if landmark_indices is not None and scan.landmarks is not None:
        present = torch.isfinite(scan.landmarks).all(1)
        if bool(present.any()):
            lm_ids = landmark_indices[present].numpy()
            lm_pos = scan.landmarks[present].numpy()
    # coefficient order: index 3 j + a is coordinate a of basis function j (C.reshape(-1))
    tangent_plane = np.kron(Phi.T @ Phi, np.eye(3))
    normal_part = (Phi[:, :, None] * normals[:, None, :]).reshape(n, 3 * K)
    tangent_plane -= normal_part.T @ normal_part
    bending = np.diag(np.repeat(lam ** 2, 3) * n)
    sv, sn = scan.vertices.numpy(), scan.normals.numpy()

    def pairs(C):
        """Residuals, weights and report numbers of the current field C."""
        y = y0 + Phi @ C
        d, idx = scan.tree.query(y, k=1)
        q, m = sv[idx], sn[idx]
        r = ((y - q) * m).sum(1)
        keep = (d <= rho) & (np.abs((normals * m).sum(1)) >= normal_agreement)
        if not keep.any():
            return None
        sigma = max(1.4826 * float(np.median(np.abs(r[keep]))), 0.05)
        return y, q, m, r, keep, sigma, float(keep.mean()), float(np.median(d[keep]))

    C = C_before = np.zeros((K, 3))
    state = pairs(C)
    for a in stiffness:
        if state is None:
            break
        if noise is not None and state[5] < noise:  # the previous level fits better than the noise allows
            C = C_before
            state = pairs(C)
            break
        C_before = C
        for _ in range(rounds):
            if state is None:
                break
            y, q, m, r, keep, sigma, _, _ = state
            w = keep / (1.0 + (r / (3.0 * sigma)) ** 2) / sigma ** 2
            J = (m[:, None, :] * Phi[:, :, None]).reshape(n, 3 * K)  # r = J C + r0
            r0 = ((y0 - q) * m).sum(1)
            H = J.T @ (w[:, None] * J) + a * bending + tangential * tangent_plane
            g = J.T @ (w * r0)
            if lm_ids is not None:
                res = np.linalg.norm(y[lm_ids] - lm_pos, axis=1)
                v = 1.0 / (1.0 + (res / (3.0 * landmark_sigma)) ** 2) / landmark_sigma ** 2
                Pl = Phi[lm_ids]
                H += np.kron(Pl.T @ (v[:, None] * Pl), np.eye(3))
                g += (Pl.T @ (v[:, None] * (y0[lm_ids] - lm_pos))).reshape(-1)
            C = np.linalg.solve(H, -g).reshape(K, 3)
            state = pairs(C)
    else:
        if noise is not None and state is not None and state[5] < noise:
            C = C_before
            state = pairs(C)
    sigma, share, distance = (state[5], state[6], state[7]) if state is not None else (float("nan"), 0.0, float("nan"))
    y = y0 + Phi @ C
    residuals = landmark_residuals(scan, torch.from_numpy(y), landmark_indices)
    movement = float(np.linalg.norm(y - y0, axis=1).mean())
    return SurfaceFit(torch.from_numpy(y), share, sigma, residuals, distance, movement)


def landmark_residuals(scan: PreparedScan, on_scan: torch.Tensor, landmark_indices) -> torch.Tensor:
    """[L] distances (mm) of a shape's landmark vertices (``on_scan`` [n, 3], scan coordinates)
    to the scan's landmarks, NaN where absent; empty without landmarks."""
    if scan.landmarks is None or landmark_indices is None:
        return torch.zeros(0, dtype=torch.float64)
    return (on_scan.reshape(-1, 3)[landmark_indices] - scan.landmarks).norm(dim=1)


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
