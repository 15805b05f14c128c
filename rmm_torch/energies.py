"""RMM energies as pure tensor functions (float64), and the O(d1 (d2 + d3)) single-shape E_C.

Conventions: a data tensor is [d2, d3, d1] with d1 = 3n coordinates ordered x1, y1, z1, x2, ...
(``shapes.reshape(d2, d3, -1)`` of a [d2, d3, n, 3] tensor).
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import scipy.sparse as sp
import torch

from .model import mode_covariances

DELTA = 0.01  #: delta_2 = delta_3 of paper eq. 4


def logdet_spd(matrix: torch.Tensor) -> torch.Tensor:
    """log det of a symmetric positive-definite matrix (Cholesky; slogdet fallback)."""
    chol, info = torch.linalg.cholesky_ex(matrix)
    if int(info) == 0:
        return 2.0 * torch.log(torch.diagonal(chol)).sum()
    return torch.linalg.slogdet(matrix)[1]


def compactness_from_covariances(D2: torch.Tensor, D3: torch.Tensor, delta2: float = DELTA,
                                 delta3: float = DELTA) -> torch.Tensor:
    """E_C = ln det(D2 + delta2 I) / d2 + ln det(D3 + delta3 I) / d3 (paper eq. 4).

    Always normalised by d2 and d3 (the paper's formula). The original tool instead drops
    eigenvalues below 1e-6 and divides by the number kept; the two agree whenever D2 and D3 have
    full rank, which is the normal case for faces (eigenvalues ~1e4-1e5 mm^2). On a rank-deficient
    mode a zero eigenvalue contributes the constant ln(delta) here, and delta keeps E_C finite.
    """
    d2, d3 = D2.shape[0], D3.shape[0]
    eye2 = torch.eye(d2, dtype=D2.dtype, device=D2.device)
    eye3 = torch.eye(d3, dtype=D3.dtype, device=D3.device)
    return logdet_spd(D2 + delta2 * eye2) / d2 + logdet_spd(D3 + delta3 * eye3) / d3


def compactness(data: torch.Tensor, delta2: float = DELTA, delta3: float = DELTA) -> torch.Tensor:
    """E_C of a data tensor [d2, d3, d1], centred by the mean over all d2*d3 shapes.

    Full recompute: O(d1 N (d2 + d3)). Differentiable in ``data``.
    """
    centred = data - data.mean(dim=(0, 1))
    return compactness_from_covariances(*mode_covariances(centred), delta2, delta3)


class GramCache:
    """Inner products of the current shapes, kept up to date shape by shape.

    Holds X [N, d1] (shapes minus a fixed reference, slot k = i*d3 + e), the Gram matrix
    G = X X^T [N, N], identity sums A [d2, d1], expression sums B [d3, d1] and the total S [d1].
    Subtracting a fixed reference (the initial mean) changes no covariance but avoids the
    cancellation of raw inner products (|x|^2 ~ 1e8 mm^2 against covariances ~ 1e4).
    Updating one shape costs O(d1 N).
    """

    def __init__(self, data: torch.Tensor):
        data = data.detach()
        self.d2, self.d3, self.d1 = data.shape
        self.reference = data.mean(dim=(0, 1))
        self.X = (data - self.reference).reshape(self.d2 * self.d3, self.d1).clone()
        self.G = self.X @ self.X.T
        grid = self.X.view(self.d2, self.d3, self.d1)
        self.A = grid.sum(1)
        self.B = grid.sum(0)
        self.S = self.A.sum(0)

    def slot(self, i: int, e: int) -> int:
        return i * self.d3 + e

    def shape(self, i: int, e: int) -> torch.Tensor:
        """Current shape (i, e) as [d1] in original coordinates."""
        return self.X[self.slot(i, e)] + self.reference

    def update(self, i: int, e: int, y: torch.Tensor) -> None:
        """Write shape (i, e) = y [d1] (original coordinates)."""
        k = self.slot(i, e)
        new = y.detach().reshape(-1) - self.reference
        diff = new - self.X[k]
        self.X[k] = new
        row = self.X @ new
        self.G[k, :] = row
        self.G[:, k] = row
        self.A[i] += diff
        self.B[e] += diff
        self.S += diff

    def data(self) -> torch.Tensor:
        """[d2, d3, d1] current tensor (original coordinates)."""
        return (self.X + self.reference).view(self.d2, self.d3, self.d1)


class ShapeCompactness:
    """E_C as a function of one shape y = x_(i, j), all other shapes fixed.

    With the shape's slot zeroed out, D2 and D3 are *affine* in q = (V y, |y|^2): V [m, d1] holds
    the 2 (d2 + d3) - 4 independent vectors whose inner products with y move one row/column of
    each Gram block and the rank-one mean shift. The affine maps D_m = C_m + T_m q are built once
    (O(d1 (d2 + d3) + N^2)); an evaluation is then two [m, d1] mat-vecs plus two small Cholesky
    factorisations, O(d1 (d2 + d3)) independent of N. ``__call__`` is differentiable in y (autograd
    gives the exact gradient of paper eq. 4, including the mean's dependence on y);
    :meth:`value_and_grad` is the same gradient in closed form.
    """

    def __init__(self, cache: GramCache, i: int, j: int, delta2: float = DELTA, delta3: float = DELTA):
        d2, d3 = cache.d2, cache.d3
        self.i, self.j, self.d2, self.d3, self.N = i, j, d2, d3, d2 * d3
        self.delta2, self.delta3 = delta2, delta3
        self.reference = cache.reference
        k = cache.slot(i, j)
        xk = cache.X[k]
        G0 = cache.G.clone()
        G0[k, :] = 0
        G0[:, k] = 0
        G4 = G0.view(d2, d3, d2, d3)
        D2_raw0 = torch.einsum("aebe->ab", G4) / d3
        D3_raw0 = torch.einsum("iaib->ab", G4) / d2
        row_sums = G0.sum(1).view(d2, d3)
        grid = cache.X.view(d2, d3, -1)
        col = grid[:, j].clone()
        col[i] = 0
        row = grid[i].clone()
        row[j] = 0
        A0 = cache.A.clone()
        A0[i] -= xk
        B0 = cache.B.clone()
        B0[j] -= xk
        S0 = cache.S - xk
        # A0_i = sum(row), B0_j = sum(col) and S0 = sum(A0) are redundant: only the 2 (d2 + d3) - 3
        # independent vectors are stored, and the mat-vecs (memory-bound) shrink accordingly
        A0 = torch.cat([A0[:i], A0[i + 1:]])
        B0 = torch.cat([B0[:j], B0[j + 1:]])
        col = torch.cat([col[:i], col[i + 1:]])
        row = torch.cat([row[:j], row[j + 1:]])
        self.V = torch.cat([col, row, A0, B0], dim=0).contiguous()  # [2 (d2 + d3) - 4, d1]
        self.VT = self.V.T.contiguous()
        m = 2 * (d2 + d3) + 2  # full q = (p [2 (d2 + d3) + 1], |y|^2)
        # constant part (q = 0) and linear part (constants zeroed, evaluated on the unit vectors)
        zero = torch.zeros(m, dtype=xk.dtype, device=xk.device)
        self.C2, self.C3 = self._affine(zero, D2_raw0, D3_raw0, row_sums.sum(1), row_sums.sum(0), G0.sum())
        eye = torch.eye(m, dtype=xk.dtype, device=xk.device)
        T2, T3 = self._affine(eye, torch.zeros_like(D2_raw0), torch.zeros_like(D3_raw0),
                              torch.zeros(d2, dtype=xk.dtype, device=xk.device),
                              torch.zeros(d3, dtype=xk.dtype, device=xk.device), 0.0)
        # fold the expansion p -> q into the maps: D2.flatten() = C2.flatten() + p @ T2
        expand = self._expand(torch.eye(m - 5, dtype=xk.dtype, device=xk.device))  # [m - 5, m]
        self.T2 = (expand @ T2.reshape(m, d2 * d2)).contiguous()
        self.T3 = (expand @ T3.reshape(m, d3 * d3)).contiguous()
        self.C2_reg = self.C2 + delta2 * torch.eye(d2, dtype=xk.dtype, device=xk.device)
        self.C3_reg = self.C3 + delta3 * torch.eye(d3, dtype=xk.dtype, device=xk.device)

    def _affine(self, q, D2_raw0, D3_raw0, aS, bS, SS):
        """D2 [..., d2, d2], D3 [..., d3, d3] from q [..., m] = (p, |y|^2) and the fixed sums."""
        d2, d3, N, i, j = self.d2, self.d3, self.N, self.i, self.j
        c_col, c_row = q[..., :d2], q[..., d2:d2 + d3]
        pa, pb = q[..., d2 + d3:2 * d2 + d3], q[..., 2 * d2 + d3:2 * d2 + 2 * d3]
        ps, yy = q[..., -2:-1], q[..., -1:]
        ui = torch.zeros(d2, dtype=q.dtype, device=q.device)
        ui[i] = 1
        uj = torch.zeros(d3, dtype=q.dtype, device=q.device)
        uj[j] = 1
        r2 = (aS + pa + ui * (ps + yy)) / N
        r3 = (bS + pb + uj * (ps + yy)) / N
        mm = ((SS + 2 * ps + yy) / N ** 2)[..., None]

        def block(raw, u, c, r, d_other):
            uc = u[:, None] * c[..., None, :]
            return (raw + (uc + uc.transpose(-1, -2) + yy[..., None] * torch.outer(u, u)) / d_other
                    - (r[..., :, None] + r[..., None, :]) / d_other + mm)

        return block(D2_raw0, ui, c_col, r2, d3), block(D3_raw0, uj, c_row, r3, d2)

    def _expand(self, p: torch.Tensor) -> torch.Tensor:
        """Full q [..., m] from p [..., m - 5] = (stored inner products, |y|^2): the redundant ones
        re-summed, the slot's own zero. Linear; used once to fold itself into the affine maps."""
        d2, d3, i, j = self.d2, self.d3, self.i, self.j
        col, row = p[..., :d2 - 1], p[..., d2 - 1:d2 + d3 - 2]
        a0, b0, yy = p[..., d2 + d3 - 2:2 * d2 + d3 - 3], p[..., 2 * d2 + d3 - 3:-1], p[..., -1:]
        zero = torch.zeros_like(yy)
        pa = torch.cat([a0[..., :i], row.sum(-1, keepdim=True), a0[..., i:]], -1)
        return torch.cat([col[..., :i], zero, col[..., i:], row[..., :j], zero, row[..., j:], pa,
                          b0[..., :j], col.sum(-1, keepdim=True), b0[..., j:], pa.sum(-1, keepdim=True), yy], -1)

    def _inner(self, y: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(p [m - 5] = (V yc, |yc|^2), yc [d1]) with yc = y - reference."""
        yc = y.reshape(-1) - self.reference
        return torch.cat([self.V @ yc, (yc @ yc).reshape(1)]), yc

    def covariances(self, y: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(D2 [d2, d2], D3 [d3, d3]) with shape (i, j) = y ([d1] or [n, 3])."""
        q, _ = self._inner(y)
        return self.C2 + (q @ self.T2).view(self.d2, self.d2), self.C3 + (q @ self.T3).view(self.d3, self.d3)

    def __call__(self, y: torch.Tensor) -> torch.Tensor:
        return compactness_from_covariances(*self.covariances(y), self.delta2, self.delta3)

    @torch.no_grad()
    def value_and_grad(self, y: torch.Tensor) -> Tuple[float, torch.Tensor]:
        """E_C and its analytic gradient (same shape as y), without autograd (the L-BFGS hot path).

        dE/dD_m = (D_m + delta I)^-1 / d_m, pulled back through the affine maps to p and then
        through p = (V y, |y|^2): two [m - 6, d1] mat-vecs per evaluation.
        """
        d2, d3 = self.d2, self.d3
        q, yc = self._inner(y)
        L2 = torch.linalg.cholesky(self.C2_reg + (q @ self.T2).view(d2, d2))
        L3 = torch.linalg.cholesky(self.C3_reg + (q @ self.T3).view(d3, d3))
        value = 2 * torch.log(torch.diagonal(L2)).sum() / d2 + 2 * torch.log(torch.diagonal(L3)).sum() / d3
        g_q = self.T2 @ (torch.cholesky_inverse(L2).reshape(-1) / d2) + self.T3 @ (torch.cholesky_inverse(L3).reshape(-1) / d3)
        grad = torch.addmv(2 * g_q[-1] * yc, self.VT, g_q[:-1])
        return float(value), grad.reshape(y.shape)


# ---------------------------------------------------------------------------------- smoothness
def mesh_boundary_vertices(faces: np.ndarray, n: int) -> np.ndarray:
    """bool [n]: endpoints of edges used by exactly one triangle."""
    faces = np.asarray(faces)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    mask = np.zeros(n, dtype=bool)
    mask[uniq[counts == 1].ravel()] = True
    return mask


def vertex_adjacency(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """Binary symmetric 1-ring adjacency [n, n] (scipy CSR)."""
    faces = np.asarray(faces)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    adj.data[:] = 1.0
    return adj


def bilaplacian_operator(faces, n: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """Uniform bi-Laplacian U^2 (paper eq. 7) as a sparse [n, n] torch tensor.

    U(p) = mean of the 1-ring minus p; U^2 = U U. Rows of mesh-boundary vertices, of their 1-ring
    neighbours and of isolated vertices are zero (no term of their own), as in the original tool;
    those vertices still move through their neighbours' stencils.
    """
    faces = faces.cpu().numpy() if torch.is_tensor(faces) else np.asarray(faces)
    adj = vertex_adjacency(faces, n)
    deg = np.asarray(adj.sum(1)).ravel()
    inv = np.divide(1.0, deg, out=np.zeros(n), where=deg > 0)
    U = sp.diags(inv) @ adj - sp.identity(n)
    U2 = (U @ U).tocsr()
    boundary = mesh_boundary_vertices(faces, n)
    excluded = boundary | (adj @ boundary.astype(float) > 0) | (deg == 0)
    U2 = (sp.diags((~excluded).astype(float)) @ U2).tocoo()
    U2.eliminate_zeros()
    idx = torch.from_numpy(np.vstack([U2.row, U2.col]).astype(np.int64))
    return torch.sparse_coo_tensor(idx, torch.from_numpy(U2.data), (n, n), dtype=dtype, device=device,
                                   check_invariants=False).coalesce()


class Smoothness:
    """E_R^mu with value and analytic gradient (the L-BFGS hot path); built once per mesh.

    E = |L v - t|^2 / n with t = mu L v~ (the reference's bi-Laplacian), dE/dv = 2 L^T (L v - t) / n;
    L and L^T are kept as CSR.
    """

    def __init__(self, operator: torch.Tensor):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
            self.L = operator.to_sparse_csr()
            self.LT = operator.t().coalesce().to_sparse_csr()
        self.n = operator.shape[0]

    @torch.no_grad()
    def value_and_grad(self, vertices: torch.Tensor, target: Optional[torch.Tensor] = None) -> Tuple[float, torch.Tensor]:
        v = vertices.reshape(-1, 3)
        r = self.L @ v
        if target is not None:
            r = r - target
        return float((r * r).sum()) / self.n, (2.0 / self.n * (self.LT @ r)).reshape(vertices.shape)


def smoothness(vertices: torch.Tensor, operator: torch.Tensor, reference_laplacian: torch.Tensor = None,
               mu: float = 1.0) -> torch.Tensor:
    """E_R^mu = (1/n) sum_k |U^2(v_k) - mu U^2(v~_k)|^2 (paper eq. 6), without the weight w_R.

    Args:
        vertices: [n, 3] (or [3n]); operator: sparse [n, n] from :func:`bilaplacian_operator`;
        reference_laplacian: [n, 3] = operator @ reference shape (needed when mu != 0).
    """
    v = vertices.reshape(-1, 3)
    lap = torch.sparse.mm(operator, v)
    if mu != 0:
        lap = lap - mu * reference_laplacian
    return (lap * lap).sum() / v.shape[0]
