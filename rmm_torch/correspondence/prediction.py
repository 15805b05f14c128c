"""Registration of a registered shape to what the other shapes predict for it: the pieces of the
default criterion (:mod:`.stage` runs them over a database).

A shape whose vertices slid over its surface still has the right surface; only its correspondence
is wrong. What the other shapes predict for its slot carries the correspondence the database agrees
on, so the shape slides over its own surface (a thin-plate spline in texture space) towards that
prediction, within smooth fields that vanish on the mesh boundaries.
"""
from __future__ import annotations

import math
import statistics
from typing import Dict, List, Tuple

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.linalg import eigsh
from scipy.spatial import cKDTree

from ..database import Slot
from ..errors import DataError
from ..geometry import vertex_adjacency, vertex_normals
from ..optim import FunctionTerm, LBFGSSettings, lbfgs_minimise
from .problem import CorrespondenceProblem, RegisteredShape
from .spline import Reparametrisation, SplineBasis


#: L-BFGS runs per registration and evaluations per run, each run followed by re-expansion
REGISTRATION_RUNS = 2
REGISTRATION_EVALS = 30
#: the predictions' error is estimated per expression where it has at least this many unmoved registered
#: shapes (else over the database): from fewer, a third of them drifted, the robust median is itself too
#: uncertain (20 x 7: per-expression errors moved fewer drifted shapes; docs/correspondence.md)
MIN_COLUMN = 30
#: a shape moves only if its tangential disagreement also exceeds this share of the template's median
#: edge (:func:`gap_floor`)
MIN_GAP_EDGES = 0.05


def interior_basis(faces, n: int, modes: int, fixed: torch.Tensor) -> torch.Tensor:
    """[n, k] the k = min(modes, free vertices - 2) smoothest vertex fields that vanish on the
    ``fixed`` vertices (bool [n], the mesh boundaries): eigenvectors of the graph Laplacian with
    Dirichlet conditions there, each scaled to unit RMS over all n. Across a boundary (the outer
    one, the mouth, the eyes) the spline only extrapolates, so a vertex that slides over it leaves
    the surface: a basis free at the boundary let outer vertices slide 13-19 mm off the surface
    (12 x 7 Surrey-model sets). Shift-invert Lanczos with a fixed start."""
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


def surface_disagreement(shapes: torch.Tensor, predictions: torch.Tensor,
                         normals: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """(tangential [N], normal [N]): the mean distances (mm) of ``predictions`` [N, n, 3] from
    ``shapes`` [N, n, 3] (unit vertex ``normals`` [N, n, 3]) that lie along and off each shape's
    surface. The normal part of a predicted vertex is its distance to the tangent plane of the
    shape's vertex nearest to it, i.e. what is left after the best slide over the surface; the
    tangential part is the rest of its distance to its own vertex. Measured against the own vertex's
    plane instead, a slide over a curved region (the nose, the mouth corners) of a few mm counts as
    largely normal: the 40 x 10 Surrey-model sets with a 3.9 mm mean drift (docs/correspondence.md).
    One KD-tree query per shape, O(N n log n)."""
    X = shapes.detach().to(torch.float64)
    Q = predictions.detach().to(torch.float64)
    x, q = X.numpy(), Q.numpy()
    workers = torch.get_num_threads()
    nearest = torch.from_numpy(np.stack([cKDTree(x[k]).query(q[k], workers=workers)[1] for k in range(len(x))]))
    rows = torch.arange(len(x))[:, None]
    normal = ((Q - X[rows, nearest]) * normals.to(torch.float64)[rows, nearest]).sum(2).abs()
    tangential = ((Q - X).square().sum(2) - normal.square()).clamp_min(0.0).sqrt()
    return tangential.mean(1), normal.mean(1)


def tangential_disagreement(vertices: torch.Tensor, prediction: torch.Tensor, faces) -> Tuple[float, float]:
    """(tangential, normal) mean distance (mm) of ``prediction`` [n, 3] from ``vertices`` [n, 3] along
    and off the shape's surface (:func:`surface_disagreement`). Sliding over the surface changes only
    the tangential part, so that is the part of a disagreement a correspondence error can explain."""
    faces = faces.cpu().numpy() if torch.is_tensor(faces) else np.asarray(faces)
    normals = torch.from_numpy(vertex_normals(vertices.detach().to(torch.float64).cpu().numpy(), faces))
    t, n = surface_disagreement(vertices[None], prediction[None], normals[None])
    return float(t[0]), float(n[0])


def register_to_prediction(state: RegisteredShape, problem: CorrespondenceProblem, prediction: torch.Tensor,
                           basis: torch.Tensor) -> dict:
    """Slide a registered shape over its own surface towards ``prediction`` [n, 3]: minimise the
    mean squared distance |Phi(p + delta(z0 + B c)) - q|^2 / n over the coefficients c [k, 2] (mm)
    of the smooth fields ``basis`` B [n, k] (:func:`interior_basis`), z0 the state's current free
    variables. :data:`REGISTRATION_RUNS` L-BFGS runs of :data:`REGISTRATION_EVALS` evaluations, each followed
    by re-expansion of the local spline where the parameters moved (:class:`LocalSpline`), and kept
    only if the exactly re-evaluated distance went down. No rigid move: the surface stays where it is.

    Cost per evaluation O(n K + n k). Updates ``state.z`` in place; returns {"distance_before",
    "distance_after" (RMS, mm), "accepted", "evaluations"}.
    """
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

    term, lbfgs = FunctionTerm(energy), LBFGSSettings(REGISTRATION_EVALS, 10)
    c = torch.zeros(basis.shape[1], 2, dtype=torch.float64)
    before = current = energy(c, False)[0]
    accepted = 0
    for _ in range(REGISTRATION_RUNS):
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


#: median / lower quartile of the undrifted shapes' tangential disagreements, measured (seed 1):
#: 1.30 / 1.50 on the harder Surrey-model generator (20 x 7 / 12 x 7, no drift), 1.4 beside 30%
#: drifted shapes (Surrey 20 x 7), 1.45 / 1.88 on the built-in face (10 x 5 / 20 x 7), 1.9-2.9 on
#: exactly low-rank plain Surrey sets, whose disagreements are ~0.04 mm (below the edge floor)
LOWER_QUARTILE_TO_MEDIAN = 1.5


def blend_share(disagreement: float, prediction_error: float) -> float:
    """The share of the way from a shape to its prediction that it slides: 1 - (P / d)^2, for its
    tangential disagreement d and the prediction's own tangential error P (0 where d <= P).

    Two independent estimates of where the shape's vertices belong: its input, off by its drift a,
    and the prediction, off by P; their disagreement is then d^2 = a^2 + P^2, and the combination
    with the least expected error takes a^2 / (a^2 + P^2) = 1 - P^2 / d^2 of the prediction. Sliding
    all the way leaves the prediction's error P; where the drift is of P's size, that is no gain."""
    if not disagreement > prediction_error:
        return 0.0
    return 1.0 - (prediction_error / disagreement) ** 2


def prediction_error(values: List[float], threshold: float) -> float:
    """The predictions' typical tangential error from the shapes' disagreements ``values``, robust to
    drifted shapes (which only add to theirs): the median without those above ``threshold`` x it (to
    a fixed point), and at most :data:`LOWER_QUARTILE_TO_MEDIAN` x the lower quartile, which still
    holds when half the shapes drifted (a trimmed median does not: 12 x 7 with 50% drifted, 2.6 mm
    against about 1.5 mm)."""
    kept = sorted(values)
    while True:
        m = statistics.median(kept)
        inside = [v for v in kept if v <= threshold * m]
        if len(inside) == len(kept) or not inside:
            break
        kept = inside
    quartile = statistics.quantiles(values, n=4, method="inclusive")[0] if len(values) > 1 else values[0]
    return min(m, LOWER_QUARTILE_TO_MEDIAN * quartile)


#: a shape counts as drifted only where its disagreement with its prediction lies mostly along its
#: surface: its tangential disagreement over its expression's tangential prediction error exceeds this
#: multiple of its normal disagreement over the normal error. A drift slides vertices over the surface
#: and adds less to the normal part; a shape the others predict badly for another reason (an
#: idiosyncratic expression, another person's face) is off both ways. The audit's verdicts on Surrey
#: 12 x 7 - 50 x 7, plain and harder, 20-50% drifted (scripts/bench_drift_verdicts.py): the tangential
#: test alone called up to 22 undrifted shapes of a set drifted, 1.0 up to 17, 1.25 up to 7 (one set;
#: at most 2 in the others), 1.5 up to 2 but a third to a half fewer drifted ones (docs/correspondence.md;
#: measured with the normal part along the own vertex's normal, re-measured at 1.25 with the surface split
#: of :func:`surface_disagreement`)
TANGENTIAL_EXCESS = 1.25


def looks_drifted(tangential: float, normal: float, tangential_error: float, normal_error: float,
                  threshold: float, floor: float) -> bool:
    """The drift test: a shape's (tangential, normal) disagreement (mm) with its prediction against
    the predictions' own errors (mm) for its expression. Drifted when the tangential part exceeds
    ``threshold`` x its error (and ``floor``, mm) and, in units of the errors (each at least ``floor``),
    :data:`TANGENTIAL_EXCESS` x the normal part."""
    if tangential <= max(threshold * tangential_error, floor):
        return False
    return tangential / max(tangential_error, floor) > TANGENTIAL_EXCESS * normal / max(normal_error, floor)


def gap_floor(shape: torch.Tensor, faces) -> float:
    """The least tangential disagreement (mm) that can count as a drift: :data:`MIN_GAP_EDGES` of
    ``shape``'s median edge. On exactly low-rank data the predictions' error is ~1e-3 mm, and
    twice that is no drift."""
    f = faces if torch.is_tensor(faces) else torch.as_tensor(np.asarray(faces))
    edges = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).long()
    return MIN_GAP_EDGES * float((shape[edges[:, 0]] - shape[edges[:, 1]]).norm(dim=1).median())


def prediction_errors(values: Dict[Slot, float], excluded, threshold: float,
                      num_expressions: int) -> Tuple[float, List[float]]:
    """The predictions' error (mm) over the database (:func:`prediction_error`) and per expression
    (:func:`expression_errors`), from one part (tangential or normal) of the registered shapes'
    disagreements ``values``, without the ``excluded`` slots (all of them where that leaves none)."""
    kept = [d for s, d in values.items() if s not in excluded] or list(values.values())
    error = prediction_error(kept, threshold)
    return error, expression_errors(values, excluded, error, threshold, num_expressions)


def expression_errors(disagreement: Dict[Slot, float], moved, error: float, threshold: float,
                      num_expressions: int) -> List[float]:
    """[d3] the predictions' tangential error per expression: :func:`prediction_error` (with
    ``threshold``) over the expression's registered shapes not in ``moved``, where there are at least
    :data:`MIN_COLUMN` of them; ``error`` (the database's) elsewhere. How well the others predict a
    shape depends on its expression: on the harder Surrey variant, 40 x 10 with 30% drifted, one
    database-wide error flagged 27 drifted and 19 undrifted shapes, per-expression errors 29 and 2."""
    out = [error] * num_expressions
    for e in range(num_expressions):
        column = [d for s, d in disagreement.items() if s[1] == e and s not in moved]
        if len(column) >= MIN_COLUMN:
            out[e] = prediction_error(column, threshold)
    return out
