"""How far each registered shape is from what the database says it should be, two ways, each in
units of what is usual for the database (docs/audit.md measures them):

- **off the span**: its distance from the principal subspace of the other shapes, along its normals
  (a region pushed in, flattened or folded is no combination of faces);
- **off its prediction**: its distance from what the other shapes predict for its slot (another
  person's face, a head moved, is a face, but not this slot's).

Each is the share-quantile of a shape's per-vertex distances over the usual distance at that vertex
for that expression, and then a robust z-score of its logarithm over the database. All functions
are pure tensor functions of stacked shapes X [N, n, 3] (float64).
"""
from __future__ import annotations

import torch

#: the principal subspace keeps this share of the reference shapes' variance
SPAN_VARIANCE = 0.99
#: a shape's leave-one-out correction divides its residual by 1 - leverage, at least this
MIN_LEAVE_OUT = 0.05
#: the usual per-vertex distance is at least this (mm): on exactly low-rank data it is ~0
VERTEX_FLOOR_MM = 0.05
#: the robust spread of the log scores is at least this: on exactly low-rank data every clean shape's
#: score sits at the vertex floor, the spread is ~0, and rounding alone made shapes suspect (a rank-(1, 1)
#: 5 x 4 database: 3 of 19 clean shapes at z > 3 with a spread floor of 1e-9)
MIN_LOG_SPREAD = 0.05
#: a shape's score is this quantile of its vertices' ratios: a fault worth finding moves 10% of them
VERTEX_QUANTILE = 0.9


def span_residuals(X: torch.Tensor, reference: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """[N, n] each shape's distance (mm, along ``normals`` [N, n, 3]) from the principal subspace
    (:data:`SPAN_VARIANCE`) of the ``reference`` shapes (bool [N]) about their mean. A reference
    shape's own residual is divided by 1 - its leverage (as if it had been left out). Gram space:
    O(N^2 d1 + N^3), no d1 x d1 matrix."""
    N, n, _ = X.shape
    flat = X.reshape(N, -1).to(torch.float64)
    centred = flat - flat[reference].mean(0)
    kept = centred[reference]
    values, vectors = torch.linalg.eigh(kept @ kept.T)
    values, vectors = values.flip(0).clamp_min(0), vectors.flip(1)
    share = values.cumsum(0) / values.sum().clamp_min(1e-300)
    k = min(int((share < SPAN_VARIANCE).sum()) + 1, int((values > 1e-12 * values[0]).sum()))
    components = kept.T @ (vectors[:, :k] / values[:k].sqrt())  # [d1, k] orthonormal
    residual = centred - (centred @ components) @ components.T
    leverage = torch.zeros(N, dtype=torch.float64)
    leverage[reference] = (vectors[:, :k] ** 2).sum(1)
    residual = residual / (1 - leverage).clamp_min(MIN_LEAVE_OUT)[:, None]
    return (residual.view(N, n, 3) * normals).sum(2).abs()


def usual_ratio(distances: torch.Tensor, reference: torch.Tensor, expressions: torch.Tensor,
                num_expressions: int) -> torch.Tensor:
    """[N] the :data:`VERTEX_QUANTILE` of each shape's ``distances`` [N, n] over the usual distance
    at each vertex for its expression (``expressions`` long [N]): the median over that expression's
    ``reference`` shapes (over all reference shapes where it has fewer than 3)."""
    overall = distances[reference].median(0).values
    usual = torch.empty(num_expressions, distances.shape[1], dtype=distances.dtype)
    for e in range(num_expressions):
        rows = reference & (expressions == e)
        usual[e] = distances[rows].median(0).values if int(rows.sum()) >= 3 else overall
    return torch.quantile(distances / usual[expressions].clamp_min(VERTEX_FLOOR_MM), VERTEX_QUANTILE, dim=1)


def robust_z(values: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """[N] robust z-scores of log ``values``: (log v - median) / (1.4826 x median absolute
    deviation) over the ``reference`` entries, so that the faulty few set neither the centre nor
    the spread."""
    logs = torch.log(values.clamp_min(1e-12))
    centre = logs[reference].median()
    spread = 1.4826 * (logs[reference] - centre).abs().median()
    return (logs - centre) / float(spread.clamp_min(MIN_LOG_SPREAD))
