"""Vertex-correspondence optimisation: thin-plate-spline re-parametrisation of registered shapes
(paper section 4.2, rmm-spec section 6).

Each registered shape s gets a thin-plate spline Phi_s : R^2 -> R^3 from the template's texture
coordinates p [n, 2] (shared by all shapes) to its vertices (kernel phi(r) = r^2 ln r, exact
interpolation). Vertex k then sits at Phi_s(alpha_k); moving alpha_k slides the vertex over the
shape's own surface, changing its correspondence but not its geometry. 

Cost (n vertices, K near control points):

* :class:`SplineBasis`: the (n+3)^2 interpolation system depends only on p, so it is LU-factorised
  **once per database** (2/3 (n+3)^3 flops: 1.4 s measured at n = 3448 on 2 cores; n^3 scaling) and
  each shape's spline is two triangular solves, O(n^2). The original solves the whole system per shape.
* :class:`LocalSpline`: an evaluation of all n vertices with its gradient costs O(n K), not O(n^2)
  (n = 3448: 2.5 ms against 304 ms dense, ``scripts/bench_correspondence.py``). Vertex k's sum over
  control points is split into its K nearest control points, summed exactly (this holds the
  kernel's log singularity), and the far rest, a smooth function of alpha_k, replaced by its
  second-order Taylor expansion at a centre c_k (one O(n) far-field sum per vertex). After every
  L-BFGS sub-run the vertices that slid farther than ``TRUST_MM`` from their centre are re-expanded
  at their new parameters, so they are exact; the others carry the third-order error (measured on
  the Surrey-model mean, n = 3448: median 3e-6 mm, max 3e-4 mm at 0.1 mm of sliding, the default;
  median 3e-4 mm, max 0.03 mm at 0.5 mm).
  A sub-run's result is kept only if the energy went down.
* :class:`Reparametrisation`: the box constraints of rmm-spec 6.3 as a smooth bounded map of free
  variables (torch's L-BFGS has no bounds).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..errors import DataError

#: kernel cut-off: phi(r) = 0 for r < 1e-6 (as the original)
KERNEL_EPS = 1e-6


def _masked_log(s: torch.Tensor, keep: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """ln s for squared distances s, and the mask ``keep`` (default: s above the kernel cut-off)
    outside which phi = s ln s / 2 and the gradient factor ln s + 1 are taken as 0 (the gradient's
    limit d ln s -> 0 there)."""
    if keep is None:
        keep = s > KERNEL_EPS * KERNEL_EPS
    return torch.log(torch.where(keep, s, 1.0)), keep


def kernel_matrix(points: torch.Tensor, control: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
    """[m, n] phi(|points_r - control_i|) (dense, O(m n)), phi(r) = r^2 ln r = s ln s / 2 for s = r^2."""
    out = torch.empty(points.shape[0], control.shape[0], dtype=torch.float64)
    for r0 in range(0, points.shape[0], chunk):
        a = points[r0:r0 + chunk]
        du = a[:, :1] - control[:, 0]
        dv = a[:, 1:] - control[:, 1]
        s = du * du + dv * dv
        log_s, keep = _masked_log(s)
        out[r0:r0 + a.shape[0]] = torch.where(keep, 0.5 * s * log_s, 0.0)
    return out


@dataclass
class ThinPlateSpline:
    """Phi(alpha) = offset + alpha @ linear + sum_i phi(|alpha - p_i|) weights_i.

    control [n, 2] (p), weights [n, 3], offset [3], linear [2, 3].
    """

    control: torch.Tensor
    weights: torch.Tensor
    offset: torch.Tensor
    linear: torch.Tensor

    def _blocks(self, alpha: torch.Tensor, chunk: int):
        """Yield (rows, d_u, d_v, s) for row chunks of ``alpha`` [m, 2]: offsets to every control
        point as two [b, n] planes (built by broadcasting, no [b, n, 2] tensor) and s = |d|^2."""
        for r0 in range(0, alpha.shape[0], chunk):
            a = alpha[r0:r0 + chunk]
            du = a[:, :1] - self.control[:, 0]
            dv = a[:, 1:] - self.control[:, 1]
            yield slice(r0, r0 + a.shape[0]), du, dv, du * du + dv * dv

    def evaluate(self, alpha: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
        """Dense O(m n) evaluation: [m, 2] -> [m, 3]."""
        out = torch.empty(alpha.shape[0], self.weights.shape[1], dtype=torch.float64)
        for rows, du, dv, s in self._blocks(alpha, chunk):
            log_s, keep = _masked_log(s)
            phi = torch.where(keep, 0.5 * s * log_s, 0.0)
            out[rows] = self.offset + alpha[rows] @ self.linear + phi @ self.weights
        return out

    def jacobian(self, alpha: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
        """Dense O(m n) per-point Jacobian d Phi / d alpha: [m, 2] -> [m, 3, 2]."""
        out = torch.empty(alpha.shape[0], 3, 2, dtype=torch.float64)
        for rows, du, dv, s in self._blocks(alpha, chunk):
            log_s, keep = _masked_log(s)
            factor = torch.where(keep, log_s + 1.0, 0.0)
            out[rows, :, 0] = (factor * du) @ self.weights
            out[rows, :, 1] = (factor * dv) @ self.weights
        return out + self.linear.T

    def far_expansion(self, centres: torch.Tensor, near: torch.Tensor, chunk: int = 512):
        """Value [m, 3], gradient [m, 3, 2] and Hessian [m, 3, 2, 2] at ``centres`` [m, 2] of the
        kernel sum without the control points ``near`` [m, K] (the affine part excluded). O(m n)
        with three [b, n] @ [n, 3 k] products per chunk.

        phi = s ln s / 2, grad = (ln s + 1) d, hess = (ln s + 1) I + 2 d d^T / s (d = alpha - p_i)."""
        m = centres.shape[0]
        value = torch.empty(m, 3, dtype=torch.float64)
        grad = torch.empty(m, 3, 2, dtype=torch.float64)
        hess = torch.empty(m, 3, 2, 2, dtype=torch.float64)
        W = self.weights
        for rows, du, dv, s in self._blocks(centres, chunk):
            far = s > KERNEL_EPS * KERNEL_EPS
            far.scatter_(1, near[rows], False)
            log_s, _ = _masked_log(s, far)
            factor = torch.where(far, log_s + 1.0, 0.0)
            two_over_s = torch.where(far, 2.0 / torch.where(far, s, 1.0), 0.0)
            value[rows] = torch.where(far, 0.5 * s * log_s, 0.0) @ W
            grad[rows, :, 0] = (factor * du) @ W
            grad[rows, :, 1] = (factor * dv) @ W
            q = two_over_s * du
            huu = (q * du) @ W
            huv = (q * dv) @ W
            hvv = (two_over_s * dv * dv) @ W
            fw = factor @ W
            hess[rows, :, 0, 0] = huu + fw
            hess[rows, :, 0, 1] = huv
            hess[rows, :, 1, 0] = huv
            hess[rows, :, 1, 1] = hvv + fw
        return value, grad, hess


class SplineBasis:
    """The interpolation system of n shared control points, LU-factorised once.

    [[K, P], [P^T, 0]] [W; a] = [Y; 0] with K_ij = phi(|p_i - p_j|), P = [1, p]. Raises
    :class:`DataError` (naming ``what``) on duplicate control points or a singular system.
    """

    def __init__(self, control: torch.Tensor, what: str = "texcoords"):
        control = control.to(torch.float64)
        n = control.shape[0]
        self.control = control
        tree = cKDTree(control.numpy())
        pairs = tree.query_pairs(KERNEL_EPS, output_type="ndarray")
        if len(pairs):
            raise DataError(f"{what}: vertices {pairs[0].tolist()} (and {len(pairs) - 1} more pairs) have the "
                            "same texture coordinates; a thin-plate spline needs distinct control points")
        if n < 4 or float(torch.linalg.svdvals(control - control.mean(0))[1]) < 1e-9:
            raise DataError(f"{what}: the texture coordinates are collinear; they cannot parametrise a surface")
        system = torch.zeros(n + 3, n + 3, dtype=torch.float64)
        system[:n, :n] = kernel_matrix(control, control)  # K
        P = torch.cat([torch.ones(n, 1, dtype=torch.float64), control], 1)
        system[:n, n:] = P
        system[n:, :n] = P.T
        self.lu, self.pivots, info = torch.linalg.lu_factor_ex(system)
        if int(info) != 0:
            raise DataError(f"{what}: the thin-plate-spline system is singular")
        self.tree = tree

    def fit(self, targets: torch.Tensor) -> ThinPlateSpline:
        """The spline through ``targets`` [n, 3] (O(n^2))."""
        n = self.control.shape[0]
        rhs = torch.zeros(n + 3, 3, dtype=torch.float64)
        rhs[:n] = targets.to(torch.float64)
        sol = torch.linalg.lu_solve(self.lu, self.pivots, rhs)
        return ThinPlateSpline(self.control, sol[:n].clone(), sol[n].clone(), sol[n + 1:].clone())


#: K of :class:`LocalSpline`: the control points summed exactly per vertex (the rest is a Taylor expansion)
NEIGHBOURS = 16


class LocalSpline:
    """O(n K) evaluation of one spline at n moving parameters (see the module docstring).

    The ``neighbours`` K nearest control points of each vertex's centre are summed exactly; the
    rest is a second-order Taylor expansion at the centre. ``recentre(alpha)`` moves every centre to
    the current alpha (one dense far-field pass, O(n^2)); at its centre a vertex is exact.
    """

    def __init__(self, spline: ThinPlateSpline, tree: cKDTree, neighbours: int = NEIGHBOURS):
        self.spline = spline
        self.tree = tree
        n = spline.control.shape[0]
        self.K = min(neighbours, n)
        self.recentre(spline.control)

    def recentre(self, alpha: torch.Tensor, trust: Optional[float] = None) -> int:
        """Expand the vertices at alpha [n, 2] (near set: the K control points nearest to alpha):
        all of them, or with ``trust`` (texture units) only those that moved farther than that from
        their centre, O(n) each. Returns how many were expanded."""
        alpha = alpha.detach()
        n = alpha.shape[0]
        if trust is None or not hasattr(self, "centres"):
            which = torch.arange(n)
            self.centres = alpha.clone()
            self.near = torch.zeros(n, self.K, dtype=torch.long)
            self.far_value = torch.zeros(n, 3, dtype=torch.float64)
            self.far_grad = torch.zeros(n, 3, 2, dtype=torch.float64)
            self.far_hess = torch.zeros(n, 3, 2, 2, dtype=torch.float64)
        else:
            which = ((alpha - self.centres).norm(dim=1) > trust).nonzero().flatten()
            if len(which) == 0:
                return 0
            # copies: a state_dict() taken before must stay valid
            for k in ("centres", "near", "far_value", "far_grad", "far_hess"):
                setattr(self, k, getattr(self, k).clone())
        centres = alpha[which]
        _, idx = self.tree.query(centres.numpy(), k=self.K)
        idx = torch.from_numpy(np.asarray(idx, dtype=np.int64).reshape(-1, self.K))
        self.centres[which] = centres
        self.near[which] = idx
        v, g, h = self.spline.far_expansion(centres, idx)
        self.far_value[which], self.far_grad[which], self.far_hess[which] = v, g, h
        self.release()
        return len(which)

    _STATE = ("centres", "near", "far_value", "far_grad", "far_hess")

    def release(self) -> None:
        """Drop the gathered near-field arrays (rebuilt on the next evaluation): between visits a
        slot keeps only O(n K) indices and the O(n) expansions."""
        self.__dict__.pop("near_points", None)
        self.__dict__.pop("near_weights", None)

    def state_dict(self) -> dict:
        """The expansion state (references; :meth:`recentre` never writes into them)."""
        return {k: getattr(self, k) for k in self._STATE}

    def load_state_dict(self, state: dict) -> None:
        for k in self._STATE:
            setattr(self, k, state[k].clone())
        self.release()

    def value_and_vjp(self, alpha: torch.Tensor):
        """v [n, 3] at alpha [n, 2], and a function g [n, 3] -> dot(g, dv/dalpha) [n, 2]."""
        if "near_points" not in self.__dict__:
            self.near_points = self.spline.control[self.near]  # [n, K, 2]
            self.near_weights = self.spline.weights[self.near]  # [n, K, 3]
        d = alpha[:, None, :] - self.near_points
        s = (d * d).sum(-1)
        log_s, keep = _masked_log(s)
        phi = torch.where(keep, 0.5 * s * log_s, 0.0)
        factor = torch.where(keep, log_s + 1.0, 0.0)
        h = alpha - self.centres
        hess_h = torch.einsum("ncuv,nv->ncu", self.far_hess, h)
        v = (self.spline.offset + alpha @ self.spline.linear + torch.einsum("nk,nkc->nc", phi, self.near_weights)
             + self.far_value + torch.einsum("ncu,nu->nc", self.far_grad + 0.5 * hess_h, h))

        def vjp(g: torch.Tensor) -> torch.Tensor:
            wg = torch.einsum("nkc,nc->nk", self.near_weights, g)
            near = torch.einsum("nk,nku->nu", factor * wg, d)
            jac_far = self.far_grad + hess_h
            return g @ self.spline.linear.T + near + torch.einsum("ncu,nc->nu", jac_far, g)

        return v, vjp

    def __call__(self, alpha: torch.Tensor) -> torch.Tensor:
        return self.value_and_vjp(alpha)[0]


#: the parameter box of rmm-spec 6.3 (texture units): ordinary vertices stay in [DOMAIN],
#: outer-boundary vertices within OUTER_SLACK of their place, and no offset is longer than MAX_OFFSET
DOMAIN = (-0.2, 1.2)
OUTER_SLACK = 0.1
MAX_OFFSET = 1.0


class Reparametrisation:
    """Free variables z [n, 2] (in mm, see ``mm_per_unit``) -> parameter offsets delta [n, 2] within
    the box constraints of rmm-spec 6.3, smoothly:

    per axis delta = b tanh(z u / b) with u = 1 / mm_per_unit and b the bound on that side (upper
    bound for z >= 0, lower for z < 0), so delta ~ z u near 0 (the unconstrained problem where the
    bounds are far) and can never leave the open box; fixed vertices (bound 0) have delta = 0.
    Bounds: ordinary vertices keep alpha in [domain_min, domain_max], outer-boundary vertices
    |delta_u|, |delta_v| <= outer_slack (and inside the domain), inner-boundary vertices are fixed.
    Then, as the original, a delta longer than ``max_offset`` is scaled to that length.
    """

    def __init__(self, control: torch.Tensor, outer: Optional[torch.Tensor], inner: Optional[torch.Tensor],
                 mm_per_unit: float, domain: Tuple[float, float] = DOMAIN, outer_slack: float = OUTER_SLACK,
                 max_offset: float = MAX_OFFSET):
        lower = (domain[0] - control).clamp_max(0.0)
        upper = (domain[1] - control).clamp_min(0.0)
        if outer is not None and len(outer):
            lower[outer] = lower[outer].clamp_min(-outer_slack)
            upper[outer] = upper[outer].clamp_max(outer_slack)
        if inner is not None and len(inner):
            lower[inner] = 0.0
            upper[inner] = 0.0
        self.lower, self.upper = -lower, upper  # both >= 0
        self.unit = 1.0 / mm_per_unit
        self.max_offset = max_offset

    def __call__(self, z: torch.Tensor) -> torch.Tensor:
        b = torch.where(z >= 0, self.upper, self.lower)
        safe = torch.where(b > 0, b, torch.ones_like(b))
        delta = torch.where(b > 0, safe * torch.tanh(z * self.unit / safe), torch.zeros_like(z))
        length = delta.norm(dim=1, keepdim=True)
        return delta * (self.max_offset / length.clamp_min(self.max_offset))

    @property
    def fixed(self) -> torch.Tensor:
        """bool [n]: vertices that cannot move."""
        return (self.lower == 0).all(1) & (self.upper == 0).all(1)


def mm_per_texture_unit(vertices: torch.Tensor, texcoords: torch.Tensor, faces: torch.Tensor) -> float:
    """Median ratio of 3D to texture-space edge length: parameters are optimised in mm so that
    L-BFGS steps and the energy scale are those of the vertex-space problems."""
    f = faces.long()
    e = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    tex = (texcoords[e[:, 0]] - texcoords[e[:, 1]]).norm(dim=1)
    geo = (vertices[e[:, 0]] - vertices[e[:, 1]]).norm(dim=1)
    ok = tex > 1e-12
    if not ok.any():
        raise DataError("texcoords: all template edges have zero length in texture space")
    return float((geo[ok] / tex[ok]).median())
