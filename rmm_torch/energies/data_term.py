"""E_D, the data term of a corrupt slot (paper eq. 5, rmm-spec section 3.4): the truncated
point-to-plane distance of the model vertices, mapped onto the scan, to the scan's surface.

Cost per evaluation: one exact kd-tree query of the n model vertices into the scan
(``scipy.spatial.cKDTree``, O(n log m)) plus O(n) arithmetic.
"""
from __future__ import annotations

from typing import Tuple

import torch

from ..geometry import Similarity

#: truncation radius of E_D, ICP's rejection distance and the scan fits' pairing radius (mm), rmm-spec section 3
RHO = 5.0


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

    ``scan``: a :class:`rmm_torch.scans.PreparedScan` (its kd-tree, vertices and normals).
    """

    def __init__(self, scan, transform: Similarity, rho: float = RHO):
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
