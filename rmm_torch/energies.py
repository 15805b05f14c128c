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

    With the shape's slot zeroed out, the mode covariances are the fixed part plus terms that
    depend on y only through 2(d2 + d3) + 1 inner products <v, y> and |y|^2 (one row/column of
    each Gram block and the rank-one mean shift). Construction costs O(d1 (d2 + d3) + N^2);
    each evaluation O(d1 (d2 + d3)) plus two small log-dets, independent of N. Differentiable
    in y (autograd gives the exact gradient of paper eq. 4 including the mean's dependence).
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
        self.D2_raw0 = torch.einsum("aebe->ab", G4) / d3
        self.D3_raw0 = torch.einsum("iaib->ab", G4) / d2
        row_sums = G0.sum(1).view(d2, d3)
        self.aS = row_sums.sum(1)  # <A0_a, S0>
        self.bS = row_sums.sum(0)  # <B0_e, S0>
        self.SS = G0.sum()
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
        self.V = torch.cat([col, row, A0, B0, S0[None]], dim=0)  # [2 d2 + 2 d3 + 1, d1]
        self.onehot_i = torch.zeros(d2, dtype=xk.dtype, device=xk.device)
        self.onehot_i[i] = 1
        self.onehot_j = torch.zeros(d3, dtype=xk.dtype, device=xk.device)
        self.onehot_j[j] = 1

    def covariances(self, y: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(D2 [d2, d2], D3 [d3, d3]) with shape (i, j) = y ([d1] or [n, 3])."""
        d2, d3, N = self.d2, self.d3, self.N
        yc = y.reshape(-1) - self.reference
        p = self.V @ yc
        c_col, c_row = p[:d2], p[d2:d2 + d3]
        pa, pb, ps = p[d2 + d3:2 * d2 + d3], p[2 * d2 + d3:2 * d2 + 2 * d3], p[-1]
        yy = yc @ yc
        ui, uj = self.onehot_i, self.onehot_j
        D2 = self.D2_raw0 + (torch.outer(ui, c_col) + torch.outer(c_col, ui) + yy * torch.outer(ui, ui)) / d3
        D3 = self.D3_raw0 + (torch.outer(uj, c_row) + torch.outer(c_row, uj) + yy * torch.outer(uj, uj)) / d2
        r2 = (self.aS + pa + ui * (ps + yy)) / N
        r3 = (self.bS + pb + uj * (ps + yy)) / N
        mm = (self.SS + 2 * ps + yy) / N ** 2
        D2 = D2 - (r2[:, None] + r2[None, :]) / d3 + mm
        D3 = D3 - (r3[:, None] + r3[None, :]) / d2 + mm
        return D2, D3

    def __call__(self, y: torch.Tensor) -> torch.Tensor:
        return compactness_from_covariances(*self.covariances(y), self.delta2, self.delta3)

    @torch.no_grad()
    def value_and_grad(self, y: torch.Tensor) -> Tuple[float, torch.Tensor]:
        """E_C and its analytic gradient (same shape as y), without autograd (the L-BFGS hot path).

        dE/dD_m = (D_m + delta I)^-1 / d_m, chained through the inner products p = V y and |y|^2:
        two [2 d2 + 2 d3 + 1, d1] mat-vecs per evaluation.
        """
        d2, d3, N = self.d2, self.d3, self.N
        i, j = self.i, self.j
        D2, D3 = self.covariances(y)
        I2 = torch.eye(d2, dtype=D2.dtype, device=D2.device)
        I3 = torch.eye(d3, dtype=D3.dtype, device=D3.device)
        L2 = torch.linalg.cholesky(D2 + self.delta2 * I2)
        L3 = torch.linalg.cholesky(D3 + self.delta3 * I3)
        value = 2 * torch.log(torch.diagonal(L2)).sum() / d2 + 2 * torch.log(torch.diagonal(L3)).sum() / d3
        S2 = torch.cholesky_inverse(L2) / d2
        S3 = torch.cholesky_inverse(L3) / d3
        g_col = 2 * S2[i] / d3
        g_row = 2 * S3[j] / d2
        g_r2 = -2 * S2.sum(1) / d3
        g_r3 = -2 * S3.sum(1) / d2
        g_mm = S2.sum() + S3.sum()
        g_pa, g_pb = g_r2 / N, g_r3 / N
        g_ps = (g_r2[i] + g_r3[j]) / N + 2 * g_mm / N ** 2
        g_yy = S2[i, i] / d3 + S3[j, j] / d2 + (g_r2[i] + g_r3[j]) / N + g_mm / N ** 2
        g_p = torch.cat([g_col, g_row, g_pa, g_pb, g_ps[None]])
        yc = y.reshape(-1) - self.reference
        grad = self.V.T @ g_p + 2 * g_yy * yc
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
