"""E_R, bi-Laplacian smoothness (paper eq. 6-7): (1/n) sum_k |U^2(v_k) - mu U^2(v~_k)|^2, relative to a
reference shape v~ (the AVS initial estimate, or the input shape for vertex correspondence).

Cost per evaluation with its gradient: two sparse products with the [n, n] operator (int32 CSR).
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import scipy.sparse as sp
import torch

from ..geometry import mesh_boundary_vertices, vertex_adjacency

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


def _int32_csr(matrix: torch.Tensor) -> torch.Tensor:
    """CSR copy of a sparse [n, n] tensor with int32 indices (20-25% faster products than int64 here)."""
    csr = matrix.to_sparse_csr()
    if max(csr.shape) >= 2 ** 31 or csr.values().numel() >= 2 ** 31:  # indices would not fit
        return csr
    return torch.sparse_csr_tensor(csr.crow_indices().to(torch.int32), csr.col_indices().to(torch.int32),
                                   csr.values(), csr.shape)


class Smoothness:
    """E_R^mu with value and analytic gradient (the L-BFGS hot path); built once per mesh.

    E = |L v - t|^2 / n with t = mu L v~ (the reference's bi-Laplacian), dE/dv = 2 L^T (L v - t) / n;
    L and 2 L^T / n are kept as CSR (two sparse products per evaluation).
    """

    def __init__(self, operator: torch.Tensor):
        import warnings

        self.n = operator.shape[0]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
            self.L = _int32_csr(operator)
            self.LT_scaled = _int32_csr(operator.t().coalesce() * (2.0 / self.n))

    def value_and_grad(self, vertices: torch.Tensor, target: Optional[torch.Tensor] = None,
                       add_to: Optional[torch.Tensor] = None, weight: float = 1.0) -> Tuple[float, torch.Tensor]:
        """(E, dE/dv) at ``vertices`` ([n, 3] or [3n]); ``target`` [n, 3] (None: zero).

        With ``add_to`` (a gradient of vertices' shape) the second result is
        ``add_to + weight * dE/dv``, a new tensor made by the same sparse call (one call fewer
        per evaluation for the caller that sums energies).
        """
        if vertices.requires_grad:  # no graph: the gradient is closed-form
            vertices = vertices.detach()
        v = vertices.reshape(-1, 3)
        if target is not None and target.requires_grad:
            target = target.detach()
        r = self.L @ v if target is None else torch.addmm(target, self.L, v, beta=-1.0)
        flat = r.view(-1)
        value = float(torch.dot(flat, flat)) / self.n
        if add_to is None:
            return value, (self.LT_scaled @ r).view(vertices.shape)
        return value, torch.addmm(add_to.view(-1, 3), self.LT_scaled, r, alpha=weight).view(vertices.shape)


class SmoothnessTerm:
    """E_R with its reference's bi-Laplacian ``target`` [n, 3] bound, as an energy term
    (:class:`rmm_torch.optim.Objective`): ``value_and_grad(v)``, and ``accumulate(v, grad, w)``, which
    adds w dE/dv to ``grad`` in the sparse product itself."""

    def __init__(self, smoothness: Smoothness, target: Optional[torch.Tensor] = None):
        self.smoothness, self.target = smoothness, target

    def value_and_grad(self, vertices: torch.Tensor) -> Tuple[float, torch.Tensor]:
        return self.smoothness.value_and_grad(vertices, self.target)

    def accumulate(self, vertices: torch.Tensor, grad: torch.Tensor, weight: float) -> Tuple[float, torch.Tensor]:
        return self.smoothness.value_and_grad(vertices, self.target, add_to=grad, weight=weight)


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
