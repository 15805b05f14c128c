"""Vertex-correspondence optimisation: thin-plate-spline re-parametrisation of registered shapes
(paper section 4.2, rmm-spec section 6).

Each registered shape s gets a thin-plate spline Phi_s : R^2 -> R^3 from the template's texture
coordinates p [n, 2] (shared by all shapes) to its vertices (kernel phi(r) = r^2 ln r, exact
interpolation). Vertex k then sits at Phi_s(alpha_k); moving alpha_k slides the vertex over the
shape's own surface, changing its correspondence but not its geometry. RMM minimises
E_C + w_R E_R over alpha, E_R relative to the input's bi-Laplacian by default (the original's
E_R^0 is an option; see :class:`CorrespondenceSettings` for why).

Cost (n vertices, K near control points):

* :class:`SplineBasis`: the (n+3)^2 interpolation system depends only on p, so it is LU-factorised
  **once per database** (2/3 (n+3)^3 flops: 1.4 s measured at n = 3448 on 2 cores; n^3 scaling) and
  each shape's spline is two triangular solves, O(n^2). The original solves the whole system per shape.
* :class:`LocalSpline`: an evaluation of all n vertices with its gradient costs O(n K), not O(n^2)
  (n = 3448: 2.5 ms against 304 ms dense, ``scripts/bench_correspondence.py``). Vertex k's sum over
  control points is split into its K nearest control points, summed exactly (this holds the
  kernel's log singularity), and the far rest, a smooth function of alpha_k, replaced by its
  second-order Taylor expansion at a centre c_k (one O(n) far-field sum per vertex). After every
  L-BFGS sub-run the vertices that slid farther than ``trust_mm`` from their centre are re-expanded
  at their new parameters, so they are exact; the others carry the third-order error (measured on
  the Surrey-model mean, n = 3448: median 3e-6 mm, max 3e-4 mm at 0.1 mm of sliding, the default;
  median 3e-4 mm, max 0.03 mm at 0.5 mm).
  A sub-run's result is kept only if the energy went down.
* :class:`Reparametrisation`: the box constraints of rmm-spec 6.3 as a smooth bounded map of free
  variables (torch's L-BFGS has no bounds).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .energies import boundary_edges
from .errors import DataError
from .optim import FunctionTerm, LBFGSSettings, lbfgs_minimise
from .scans import fit_similarity, vertex_normals

#: kernel cut-off: phi(r) = 0 for r < 1e-6 (as the original)
KERNEL_EPS = 1e-6


# ---------------------------------------------------------------------------------- boundaries
def boundary_loops(faces, n: int) -> List[np.ndarray]:
    """Vertex sets of the mesh-boundary components (edges used by exactly one triangle),
    largest first: for a face template the first is the outer boundary, the others are holes
    (mouth, eyes)."""
    edges = boundary_edges(faces)
    if len(edges) == 0:
        return []
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    on = np.unique(edges)
    loops = [on[label[on] == lab] for lab in np.unique(label[on])]
    return sorted(loops, key=len, reverse=True)


# ---------------------------------------------------------------------------------- kernel
def _masked_log(s: torch.Tensor, keep: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """ln s for squared distances s, and the mask ``keep`` (default: s above the kernel cut-off)
    outside which phi = s ln s / 2 and the gradient factor ln s + 1 are taken as 0 (the gradient's
    limit d ln s -> 0 there)."""
    if keep is None:
        keep = s > KERNEL_EPS * KERNEL_EPS
    return torch.log(torch.where(keep, s, 1.0)), keep


# ---------------------------------------------------------------------------------- splines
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
        zero = ThinPlateSpline(control, torch.eye(n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64),
                               torch.zeros(2, n, dtype=torch.float64))
        system[:n, :n] = zero.evaluate(control)  # K, through the kernel sum with identity weights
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


class LocalSpline:
    """O(n K) evaluation of one spline at n moving parameters (see the module docstring).

    The ``neighbours`` K nearest control points of each vertex's centre are summed exactly; the
    rest is a second-order Taylor expansion at the centre. ``recentre(alpha)`` moves every centre to
    the current alpha (one dense far-field pass, O(n^2)); at its centre a vertex is exact.
    """

    def __init__(self, spline: ThinPlateSpline, tree: cKDTree, neighbours: int = 32):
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


# ---------------------------------------------------------------------------------- constraints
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
                 mm_per_unit: float, domain: Tuple[float, float] = (-0.2, 1.2), outer_slack: float = 0.1,
                 max_offset: float = 1.0):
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


@dataclass
class CorrespondenceSettings:
    """Vertex-correspondence step.

    criterion: ``prediction`` (default, :mod:`rmm_torch.stages.correspondence`): each registered
    shape slides over its own surface towards what the other shapes predict for it, and only when
    it disagrees with that prediction by more than ``threshold`` times the prediction's own
    tangential error (estimated over the database); ``paper`` (rmm-spec 6.2 / 6.3): E_C + w_R E_R
    inside the shape-wise pass. Why the default: on full-rank data E_C's minimum is not at the true
    correspondence (it slides shapes towards lower variance; README, "Vertex correspondence").

    Settings of ``prediction``: iterations (outer iterations: predictions again from the corrected
    shapes), modes (the re-parametrisation is z = sum of the ``modes`` smoothest vertex fields of the
    template that vanish on its boundaries, :func:`interior_basis`: the smoothness prior, and a small L-BFGS problem),
    registration_runs x registration_evals (L-BFGS runs per visit, each followed by re-expansion),
    threshold, max_move (a registration that would leave the shape's vertices farther from the input
    on average than ``max_move`` x its tangential disagreement at the start is undone: sliding onto
    the prediction moves them by about that gap; a longer slide crosses features to meet a poor
    prediction, or follows its identity's other shapes, which slid: measured, an outlier identity's
    shapes slid 7-17 mm together over three iterations without it), min_gap_edges (a shape moves
    only if its tangential disagreement also exceeds this share of the template's median edge
    length: on exactly low-rank data the predictions' error is ~1e-3 mm, and twice that is no
    correspondence error), boundary_share (a vertex slides at most this share of its texture-space
    distance to the nearest mesh-boundary vertex: beyond a boundary the spline only extrapolates),
    spline_stretch_limit (vertices where the spline's Jacobian exceeds this multiple of the mesh's
    stretch do not slide, :func:`unfaithful_vertices`), suspect (a shape that moves slides towards
    a prediction made without the shapes whose disagreement exceeds ``suspect`` x the predictions'
    error and that have not moved yet: their drift would pull the prediction; 0 turns it off;
    measured on Surrey 20 x 7, 30% drifted by 2 mm: -44% instead of -17%), error_scope
    (``expression``, default: the prediction's error is estimated per expression, over that
    expression's unmoved registered shapes, where it has at least ``min_column`` of them, else over
    the database; ``database``: one error for all). Why per expression: how well the others predict
    a shape depends on its expression (an extreme or idiosyncratic expression is predicted worse
    for every identity); measured at iteration 0 on the harder Surrey variant, 40 x 10 with 30%
    drifted, one database-wide error flags 27 drifted and 19 undrifted shapes, per-expression errors
    29 and 2. Why ``min_column`` = 30: from fewer shapes, a third of them drifted, the robust
    median is itself too uncertain; at 20 x 7 (20 per expression) per-expression errors moved fewer
    drifted shapes (plain, 2 mm: -19% against -44% with the database's; harder: +5% against 0%)
    (README, "Vertex correspondence"). blend (off by default): a shape that moves slides only the
    share 1 - P^2 / d^2 of the way to its prediction (:func:`rmm_torch.stages.correspondence.blend_share`,
    d its tangential disagreement, P its expression's prediction error), the least-error
    combination of its input and the prediction if their errors are independent. Measured (Surrey,
    seed 1; README): better at 12 x 7 with half the shapes drifted (plain, 4 mm: -27% against -16%),
    mixed at 20 x 7 (plain, 2 mm: -50% against -44% but the undrifted shapes move 0.103 mm instead
    of 0.047; 4 mm: -64% against -69%), the same on the harder variant at 40 x 10 (-32%), so it
    is not the default.

    Settings of ``paper`` (rmm-spec 6.2 / 6.3):
    w_reg: w_R of E_R^0 (original code 20, paper 0.5). sub_runs x sub_run_evals: L-BFGS sub-runs
    per shape visit, with a rigid re-alignment to the mean of the other shapes after each (original
    5 x 10). neighbours: K of :class:`LocalSpline`. domain, outer_slack, max_offset: the box and
    length constraints. history: L-BFGS memory (original 5). trust_mm: after each sub-run the
    vertices that slid farther than this (mm) from their expansion centre are re-expanded (exact
    there); the others carry the expansion's third-order error (see :class:`LocalSpline`).
    reference: ``input`` (default) makes E_R penalise the change of the bi-Laplacian from the input
    shape's, |U^2(v) - R U^2(y)|^2 / n (mu = 1 with the input as reference, R the shape's rotation);
    ``none`` is the original's E_R^0 = |U^2(v)|^2 / n. Why the default: E_R^0 is not zero at the
    input, and with w_R = 20 it outweighs E_C (builtin face: 25 against 19), so minimising it slides
    every shape, correct or not, towards a sampling that flattens the bi-Laplacian (measured: the
    undrifted shapes moved 1.4 mm and the drifted ones got worse, 0.80 -> 1.77 mm). Relative to the
    input, E_R is zero for an untouched shape and E_C alone decides whether sliding pays.
    """

    w_reg: float = 20.0
    sub_runs: int = 5
    sub_run_evals: int = 10
    neighbours: int = 16
    domain: List[float] = field(default_factory=lambda: [-0.2, 1.2])
    outer_slack: float = 0.1
    max_offset: float = 1.0
    history: int = 5
    trust_mm: float = 0.1
    reference: str = "input"
    criterion: str = "prediction"
    iterations: int = 3
    modes: int = 100
    registration_runs: int = 2
    registration_evals: int = 30
    threshold: float = 2.0
    max_move: float = 1.5
    min_gap_edges: float = 0.05
    boundary_share: float = 0.5
    spline_stretch_limit: float = 1.5
    suspect: float = 1.5
    error_scope: str = "expression"
    min_column: int = 30
    blend: bool = False

    def validate(self) -> None:
        if self.criterion not in ("prediction", "paper"):
            raise ValueError(f"correspondence criterion must be 'prediction' or 'paper', got '{self.criterion}'")
        if self.iterations < 1 or self.modes < 1 or self.registration_runs < 1 or self.registration_evals < 1:
            raise ValueError("correspondence iterations, modes, registration_runs and registration_evals must be >= 1")
        if self.suspect < 0.0:
            raise ValueError(f"correspondence suspect must be >= 0, got {self.suspect}")
        if self.error_scope not in ("expression", "database"):
            raise ValueError(f"correspondence error_scope must be 'expression' or 'database', got '{self.error_scope}'")
        if self.min_column < 2:
            raise ValueError(f"correspondence min_column must be >= 2, got {self.min_column}")
        if not self.spline_stretch_limit > 1.0:
            raise ValueError(f"correspondence spline_stretch_limit must be > 1, got {self.spline_stretch_limit}")
        if not 0.0 < self.boundary_share < 1.0:
            raise ValueError(f"correspondence boundary_share must lie in (0, 1), got {self.boundary_share}")
        if self.min_gap_edges < 0.0:
            raise ValueError(f"correspondence min_gap_edges must be >= 0, got {self.min_gap_edges}")
        if not self.max_move > 0.0:
            raise ValueError(f"correspondence max_move must be > 0, got {self.max_move}")
        if not self.threshold > 1.0:
            raise ValueError(f"correspondence threshold must be > 1 (a shape moves only when it disagrees with its "
                             f"prediction by more than threshold x the prediction's error), got {self.threshold}")
        if self.sub_runs < 1 or self.sub_run_evals < 1 or self.neighbours < 3:
            raise ValueError("correspondence sub_runs and sub_run_evals must be >= 1, neighbours >= 3")
        if self.history < 1:
            raise ValueError(f"correspondence history must be >= 1, got {self.history}")
        if self.w_reg < 0 or self.trust_mm <= 0:
            raise ValueError("correspondence w_reg must be >= 0 and trust_mm > 0")
        if self.reference not in ("input", "none"):
            raise ValueError(f"correspondence reference must be 'input' or 'none', got '{self.reference}'")
        if len(self.domain) != 2 or not self.domain[0] < 0.0 < 1.0 < self.domain[1]:
            raise ValueError(f"correspondence domain must contain [0, 1], got {self.domain}")


class RegisteredShape:
    """State of one registered slot: its spline, the free variables z [n, 2] (mm), the rigid pose
    (v = R Phi(p + delta(z)) + t) and the local evaluator. At z = 0, R = I, t = 0 it reproduces the
    input shape (to the spline's interpolation accuracy, ~1e-9 mm)."""

    def __init__(self, spline: ThinPlateSpline, tree: cKDTree, neighbours: int,
                 reference_laplacian: Optional[torch.Tensor] = None):
        self.spline = spline
        self.reference_laplacian = reference_laplacian  # [n, 3] U^2 of the input, or None (E_R^0)
        self.local = LocalSpline(spline, tree, neighbours)
        n = spline.control.shape[0]
        self.z = torch.zeros(n, 2, dtype=torch.float64)
        self.R = torch.eye(3, dtype=torch.float64)
        self.t = torch.zeros(3, dtype=torch.float64)

    def vertices(self, param: "Reparametrisation") -> torch.Tensor:
        """[n, 3] current geometry."""
        return self.local(self.spline.control + param(self.z)) @ self.R.T + self.t


class CorrespondenceProblem:
    """Everything shared by the registered slots of one database: the spline basis (factorised
    once), the constraint map and the settings."""

    def __init__(self, texcoords: torch.Tensor, faces: torch.Tensor, reference: torch.Tensor,
                 outer: Optional[torch.Tensor], inner: Optional[torch.Tensor], settings: CorrespondenceSettings,
                 what: str = "texcoords"):
        settings.validate()
        n = texcoords.shape[0]
        if outer is None or inner is None:
            loops = boundary_loops(faces, n)
            if outer is None:
                outer = torch.from_numpy(loops[0]) if loops else torch.zeros(0, dtype=torch.long)
            if inner is None:
                inner = torch.from_numpy(np.concatenate(loops[1:])) if len(loops) > 1 else torch.zeros(0, dtype=torch.long)
        self.settings = settings
        self.basis = SplineBasis(texcoords, what)
        self.mm_per_unit = mm_per_texture_unit(reference, texcoords.to(torch.float64), faces)
        self.param = Reparametrisation(self.basis.control, outer, inner, self.mm_per_unit, settings.domain,
                                       settings.outer_slack, settings.max_offset)
        self.outer, self.inner = outer, inner
        self.trust = settings.trust_mm / self.mm_per_unit

    def shape(self, vertices: torch.Tensor, operator: Optional[torch.Tensor] = None) -> RegisteredShape:
        """The state of a registered shape [n, 3]; ``operator`` (sparse bi-Laplacian) is needed for
        ``reference="input"``."""
        ref = None
        if self.settings.reference == "input":
            if operator is None:
                raise ValueError("reference='input' needs the bi-Laplacian operator")
            ref = operator @ vertices.to(torch.float64)
        return RegisteredShape(self.basis.fit(vertices), self.basis.tree, self.settings.neighbours, ref)


def optimise_correspondence(state: RegisteredShape, problem: CorrespondenceProblem, compactness_term,
                            smoothness_term, excluded_mean: torch.Tensor, energy_scale: bool = True) -> dict:
    """One visit of a registered shape: ``sub_runs`` L-BFGS sub-runs of E_C + w_R E_R^0 over z,
    each followed by re-expansion of the local spline where the parameters moved, acceptance only
    if the energy went down, and a rigid re-alignment (rotation + translation) of the shape to
    ``excluded_mean`` [n, 3] (mean of the other shapes). Unlike the original, the re-alignment is
    also kept only if it lowers the energy: a Procrustes fit to the mean of the others is not an
    E_C step, and on the built-in database it raised E from 19.02 to 19.31 in one visit, undoing
    the sub-runs' gain.

    ``compactness_term``: object with ``value_and_grad(v [3n]) -> (float, [3n])`` (E_C with the other
    shapes fixed); ``smoothness_term``: :class:`rmm_torch.energies.Smoothness`. Updates ``state`` in
    place; returns {"energy_before", "energy_after", "accepted" (sub-runs kept), "realigned"
    (re-alignments kept), "evaluations"}. The energy never goes up.
    """
    cfg = problem.settings
    param, control = problem.param, problem.basis.control
    n = control.shape[0]
    evaluations = [0]
    target = [None]

    def energy(z: torch.Tensor, with_grad: bool = True):
        zt = z.detach().clone().requires_grad_(with_grad)
        alpha = control + param(zt)
        phi, vjp = state.local.value_and_vjp(alpha.detach())
        v = phi @ state.R.T + state.t
        ec, gc = compactness_term.value_and_grad(v.reshape(-1))
        er, gr = smoothness_term.value_and_grad(v, target[0])
        value = ec + cfg.w_reg * er
        evaluations[0] += 1
        if not with_grad:
            return value, None
        g_phi = (gc.view(n, 3) + cfg.w_reg * gr.view(n, 3)) @ state.R
        alpha.backward(vjp(g_phi))
        return value, zt.grad

    def set_target():
        if state.reference_laplacian is not None:  # the reference turns with the shape
            target[0] = state.reference_laplacian @ state.R.T

    term, lbfgs = FunctionTerm(energy), LBFGSSettings(cfg.sub_run_evals, cfg.history)
    set_target()
    before = energy(state.z, False)[0]
    current = before
    accepted = realigned = 0
    for _ in range(cfg.sub_runs):
        scale, initial = 1.0, None
        if energy_scale:
            initial = energy(state.z)
            scale = float(initial[1].abs().max().clamp_min(1e-300))
        z = state.z.clone()
        lbfgs_minimise(term, z, lbfgs, scale, initial, best_value=current)
        best_z = z.detach()
        # the sub-run saw the local model; re-expand at its result and check with the exact geometry
        previous = state.local.state_dict()
        state.local.recentre(control + param(best_z), problem.trust)
        value = energy(best_z, False)[0]
        if value < current:
            state.z, current = best_z, value
            accepted += 1
        else:
            state.local.load_state_dict(previous)
        v = state.vertices(param)
        rigid = fit_similarity(v, excluded_mean, scale=False)
        pose = state.R, state.t
        state.R, state.t = rigid.R @ state.R, rigid.R @ state.t + rigid.t
        set_target()
        aligned = energy(state.z, False)[0]
        if aligned < current:
            current, realigned = aligned, realigned + 1
        else:  # the alignment is a move like the others: kept only if E goes down
            state.R, state.t = pose
            set_target()
    return {"energy_before": before, "energy_after": current, "accepted": accepted, "realigned": realigned,
            "evaluations": evaluations[0]}


# ---------------------------------------------------------------------------------- registration to a prediction
def interior_basis(faces, n: int, modes: int, fixed: torch.Tensor) -> torch.Tensor:
    """[n, k] the k = min(modes, free vertices - 2) smoothest vertex fields that vanish on the
    ``fixed`` vertices (bool [n], the mesh boundaries): eigenvectors of the graph Laplacian with
    Dirichlet conditions there, each scaled to unit RMS over all n. Across a boundary (the outer
    one, the mouth, the eyes) the spline only extrapolates, so a vertex that slides over it leaves
    the surface: a basis free at the boundary let outer vertices slide 13-19 mm off the surface
    (12 x 7 Surrey-model sets). Shift-invert Lanczos with a fixed start."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import eigsh

    from .energies import vertex_adjacency

    faces = faces.cpu().numpy() if torch.is_tensor(faces) else np.asarray(faces)
    free = np.flatnonzero(~np.asarray(fixed, dtype=bool))
    if len(free) < 4:
        raise DataError("vertex correspondence: fewer than 4 vertices are off the mesh boundary")
    adj = vertex_adjacency(faces, n)
    laplacian = (sp.diags(np.asarray(adj.sum(1)).ravel()) - adj).tocsr()[free][:, free].tocsc()
    k = min(modes, len(free) - 2)
    values, vectors = eigsh(laplacian, k=k, sigma=-1e-2, which="LM", v0=np.full(len(free), 1.0 / np.sqrt(len(free))))
    out = np.zeros((n, k))
    out[free] = vectors[:, np.argsort(values)]
    out *= np.sqrt(n) / np.linalg.norm(out, axis=0, keepdims=True)
    return torch.from_numpy(out)


def keep_on_the_surface(param: "Reparametrisation", control: torch.Tensor, fixed: torch.Tensor, share: float,
                        unfaithful: torch.Tensor) -> None:
    """Narrow ``param``'s box in place: a vertex slides at most ``share`` of its texture-space
    distance to the nearest ``fixed`` (boundary) vertex, and ``unfaithful`` vertices
    (:func:`unfaithful_vertices`) do not slide."""
    p = control.cpu().numpy()
    distance = torch.from_numpy(cKDTree(p[fixed.numpy()]).query(p)[0]).to(param.lower.dtype)
    limit = (share * distance)[:, None].expand_as(param.lower).clone()
    limit[unfaithful] = 0.0
    param.lower = torch.minimum(param.lower, limit)
    param.upper = torch.minimum(param.upper, limit)


def unfaithful_vertices(basis: SplineBasis, reference: torch.Tensor, faces, limit: float) -> torch.Tensor:
    """bool [n]: vertices where the thin-plate spline through ``reference`` [n, 3] is not a faithful
    model of the mesh surface: the largest singular value of its Jacobian at the vertex exceeds
    ``limit`` x the mesh's own stretch there (mean 3D / texture length of the incident edges).
    On one Surrey-model face's spline 4% of the vertices exceed 3x (near the mouth and eyes), with
    Jacobians up to 6-25x the stretch, and vertices sliding 0.001 texture units there moved 2-7 mm
    off the surface; on the model's mean 35 of 3448 exceed 1.5x. O(n^2) once per database."""
    f = faces.cpu().numpy() if torch.is_tensor(faces) else np.asarray(faces)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    v, p = reference.to(torch.float64).cpu().numpy(), basis.control.numpy()
    ratio = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1) / np.maximum(np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1), 1e-12)
    n = len(p)
    total, count = np.zeros(n), np.zeros(n)
    for c in (0, 1):
        np.add.at(total, e[:, c], ratio)
        np.add.at(count, e[:, c], 1.0)
    stretch = torch.from_numpy(total / np.maximum(count, 1.0))
    jacobian = basis.fit(reference).jacobian(basis.control)
    return torch.linalg.svdvals(jacobian)[:, 0] > limit * stretch


def tangential_disagreement(vertices: torch.Tensor, prediction: torch.Tensor, faces) -> Tuple[float, float]:
    """(tangential, normal) mean distance (mm) of ``prediction`` [n, 3] from ``vertices`` [n, 3],
    split along the shape's vertex normals. Sliding over the surface changes only the tangential
    part, so that is the part of a disagreement a correspondence error can explain."""
    faces = faces.cpu().numpy() if torch.is_tensor(faces) else np.asarray(faces)
    normals = torch.from_numpy(vertex_normals(vertices.detach().cpu().numpy(), faces))
    normals = normals / normals.norm(dim=1, keepdim=True).clamp_min(1e-300)
    d = (prediction - vertices).to(torch.float64)
    along = (d * normals).sum(1)
    tangential = (d - along[:, None] * normals).norm(dim=1)
    return float(tangential.mean()), float(along.abs().mean())


def register_to_prediction(state: RegisteredShape, problem: CorrespondenceProblem, prediction: torch.Tensor,
                           basis: torch.Tensor) -> dict:
    """Slide a registered shape over its own surface towards ``prediction`` [n, 3]: minimise the
    mean squared distance |Phi(p + delta(z0 + B c)) - q|^2 / n over the coefficients c [k, 2] (mm)
    of the smooth fields ``basis`` B [n, k] (:func:`interior_basis`), z0 the state's current free
    variables. ``registration_runs`` L-BFGS runs of ``registration_evals`` evaluations, each followed
    by re-expansion of the local spline where the parameters moved (:class:`LocalSpline`), and kept
    only if the exactly re-evaluated distance went down. No rigid move: the surface stays where it is.

    Cost per evaluation O(n K + n k). Updates ``state.z`` in place; returns {"distance_before",
    "distance_after" (RMS, mm), "accepted", "evaluations"}.
    """
    cfg = problem.settings
    param, control = problem.param, problem.basis.control
    n = control.shape[0]
    q = prediction.to(torch.float64)
    z0 = state.z
    evaluations = [0]

    def energy(c: torch.Tensor, with_grad: bool = True):
        zt = (z0 + basis @ c).requires_grad_(with_grad)
        alpha = control + param(zt)
        phi, vjp = state.local.value_and_vjp(alpha.detach())
        d = phi @ state.R.T + state.t - q
        value = float((d * d).sum()) / n
        evaluations[0] += 1
        if not with_grad:
            return value, None
        alpha.backward(vjp((2.0 / n) * d @ state.R))
        return value, basis.T @ zt.grad

    term, lbfgs = FunctionTerm(energy), LBFGSSettings(cfg.registration_evals, 10)
    c = torch.zeros(basis.shape[1], 2, dtype=torch.float64)
    before = current = energy(c, False)[0]
    accepted = 0
    for _ in range(cfg.registration_runs):
        trial = c.clone()
        lbfgs_minimise(term, trial, lbfgs, best_value=current)
        trial = trial.detach()
        previous = state.local.state_dict()
        state.local.recentre(control + param(z0 + basis @ trial), problem.trust)
        value = energy(trial, False)[0]
        if value < current:
            c, current, accepted = trial, value, accepted + 1
        else:
            state.local.load_state_dict(previous)
            break
    state.z = z0 + basis @ c
    return {"distance_before": math.sqrt(before), "distance_after": math.sqrt(current), "accepted": accepted,
            "evaluations": evaluations[0]}


def drift_field(texcoords: np.ndarray, rng: np.random.Generator, amplitude: float, fixed: np.ndarray,
                bumps: int = 6, width: float = 0.15, falloff: float = 0.08) -> np.ndarray:
    """A smooth random 2D displacement field [n, 2] in texture units: ``bumps`` Gaussian bumps of
    random direction and width ``width``, scaled so the largest displacement is ``amplitude``, and
    faded to zero within ``falloff`` (texture units) of the ``fixed`` vertices (bool [n], e.g. the
    mesh boundary), so drifted vertices stay inside the surface."""
    p = texcoords
    lo, hi = p.min(0), p.max(0)
    field = np.zeros_like(p)
    for _ in range(bumps):
        c = lo + rng.random(2) * (hi - lo)
        angle = rng.random() * 2 * math.pi
        g = np.exp(-((p - c) ** 2).sum(1) / (2 * width ** 2))
        field += g[:, None] * np.array([math.cos(angle), math.sin(angle)]) * rng.uniform(0.5, 1.0)
    if fixed.any():
        dist = cKDTree(p[fixed]).query(p)[0]
        x = np.clip(dist / falloff, 0, 1)
        field *= (x * x * (3 - 2 * x))[:, None]
    peak = np.linalg.norm(field, axis=1).max()
    return field * (amplitude / peak if peak > 0 else 0.0)
