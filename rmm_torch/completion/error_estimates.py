"""Per-shape error estimates of the completed slots, with no ground truth (docs/error_estimates.md).

Every registered shape is predicted from the others (:func:`.validation.fold_predictions`, the
fit's own estimator), and its mean per-vertex error taken. Those errors are modelled as
multiplicative in identity and expression, ``log m(i, e) = mu + a_i + b_e`` (median polish, so a
failed registration does not set its identity's effect): an unusual face is predicted badly in
every expression, an extreme expression for every face. A missing slot (i, e) then gets
``exp(mu + a_i + b_e)``, and a per-vertex map: that figure times expression e's error profile (the
median over its registered shapes of each vertex's error over the shape's mean).

A corrupt slot fitted to its scan: where its vertices reach the scan (within rho) the scan fit's own
self-validated error (the scan choice's simulated scans; without them the fit's median distance to
the scan), elsewhere the prediction's map. Its estimate is that map's mean.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import torch

from ..database import FaceDatabase, Slot
from .estimators import Estimator
from .validation import VALIDATION_MAX_SHAPES, SelfValidator, fold_predictions, validation_identities

#: median-polish sweeps of the log errors (the effects settle in two or three on 12 x 6 - 50 x 7)
POLISH_SWEEPS = 4
#: the estimates need at least this many judged registered shapes (the audit's minimum)
MIN_SHAPES = 8


@dataclass
class ErrorEstimates:
    """The estimated error of every completed slot, keyed by input slot (identity, input expression).

    estimates: mm, the estimated mean per-vertex distance of the completed shape to the truth;
    maps: [n] mm per vertex; kinds: "missing" or "corrupt"; names: input slot names;
    median: exp(mu) in mm; expression_effect: exp(b_e), the current labelling's expression e;
    judged: how many registered shapes were predicted; skipped: why there are none (empty when
    there are).
    """

    estimates: Dict[Slot, float] = field(default_factory=dict)
    maps: Dict[Slot, torch.Tensor] = field(default_factory=dict, repr=False)
    kinds: Dict[Slot, str] = field(default_factory=dict)
    names: Dict[Slot, str] = field(default_factory=dict)
    median: float = float("nan")
    expression_effect: List[float] = field(default_factory=list)
    judged: int = 0
    skipped: str = ""

    def as_dict(self) -> dict:
        out = {"completed_slots": [{"slot": list(s), "name": self.names.get(s, str(s)), "kind": self.kinds[s],
                                    "estimated_error_mm": v} for s, v in sorted(self.estimates.items())],
               "registered_shapes_predicted": self.judged, "median_prediction_error_mm": self.median,
               "expression_effect": self.expression_effect}
        if self.skipped:
            out["skipped"] = self.skipped
        return out

    def scalars(self) -> List[Tuple[str, float, int]]:
        if not self.estimates:
            return []
        values = sorted(self.estimates.values())
        return [("error_estimates/median_mm", values[len(values) // 2], 0),
                ("error_estimates/max_mm", values[-1], 0)]


def _median_polish(log_m: torch.Tensor, identity: torch.Tensor, expression: torch.Tensor, d2: int, d3: int
                   ) -> Tuple[float, torch.Tensor, torch.Tensor]:
    """(mu, a [d2], b [d3]) with log_m[k] ~ mu + a[identity[k]] + b[expression[k]], by median polish
    (an identity or expression without values gets effect 0)."""
    a, b = torch.zeros(d2, dtype=torch.float64), torch.zeros(d3, dtype=torch.float64)
    mu = float(log_m.median())
    residual = log_m - mu
    for _ in range(POLISH_SWEEPS):
        for effect, index, size in ((a, identity, d2), (b, expression, d3)):
            for j in range(size):
                members = index == j
                if members.any():
                    shift = residual[members].median()
                    effect[j] += shift
                    residual[members] -= shift
        shift = float(b.median())  # keep the expression effects centred, the median in mu
        b -= shift
        mu += shift
    return mu, a, b


def _registered_errors(db: FaceDatabase, estimator: Estimator, seed: int):
    """(per-vertex errors [J, n] of the J registered shapes the others predict, their identities and
    expressions long [J], the identities predicted long [S]) on a seeded subset of a large database."""
    validator = SelfValidator(db, identities=validation_identities(db.registered, VALIDATION_MAX_SHAPES, seed))
    slots = [tuple(s) for s in validator.registered.nonzero().tolist()]  # (position in the subset, e)
    predictions, judged = fold_predictions(validator, estimator, slots, set())
    ids = validator.identities
    truth = torch.stack([db.shapes[int(ids[k]), e].to(torch.float64) for k, e in slots])
    per_vertex = (predictions - truth).norm(dim=-1)[judged]
    identity = ids[torch.tensor([k for k, _ in slots])[judged]]
    return per_vertex, identity, torch.tensor([e for _, e in slots])[judged], ids


def _profiles(relative: torch.Tensor, expression: torch.Tensor, d3: int) -> torch.Tensor:
    """[d3, n] each expression's error profile, mean 1: the median over its shapes of each vertex's
    error over the shape's mean (``relative`` [J, n]); an expression without shapes gets all shapes'."""
    overall = relative.median(0).values
    profiles = torch.stack([relative[expression == e].median(0).values if (expression == e).any() else overall
                            for e in range(d3)])
    return profiles / profiles.mean(1, keepdim=True).clamp_min(1e-12)


def estimate_errors(db: FaceDatabase, estimator: Optional[Estimator], permutation: torch.Tensor,
                    covered: Optional[Dict[Slot, Tuple[torch.Tensor, float]]] = None, seed: int = 0
                    ) -> ErrorEstimates:
    """The error estimates of ``db``'s unknown slots (module docstring) under ``estimator``.

    ``permutation`` [d2, d3]: slot (i, e) of ``db`` is input slot (i, permutation[i, e]);
    ``covered``: per corrupt slot fitted to a scan (``db``'s labelling), (bool [n] the vertices
    within rho of the scan, the scan fit's estimated error there in mm). On a large database the
    predictions run on a seeded subset of identities (:func:`validation_identities`), and an
    identity outside it gets effect 0, the median identity's. Cost: one Gram matrix of the subset and
    :data:`~.validation.PREDICTION_FOLDS` estimator solves."""
    covered = covered or {}
    d2, d3, n, _ = db.shapes.shape
    out = ErrorEstimates()
    unknown = [tuple(s) for s in (~db.registered).nonzero().tolist()]
    if not unknown:
        out.skipped = "no slot was completed"
        return out
    if estimator is None:
        out.skipped = "the completion has no linear estimator to validate (HaLRTC)"
        return out
    per_vertex, identity, expression, ids = _registered_errors(db, estimator, seed)
    out.judged = per_vertex.shape[0]
    if out.judged < MIN_SHAPES:
        out.skipped = (f"{out.judged} registered shapes could be predicted from the others; the estimates need "
                       f"at least {MIN_SHAPES}")
        return out
    mean_error = per_vertex.mean(1).clamp_min(1e-9)
    mu, a, b = _median_polish(mean_error.log(), identity, expression, d2, d3)
    profiles = _profiles(per_vertex / mean_error[:, None], expression, d3)
    in_subset = torch.zeros(d2, dtype=torch.bool)
    in_subset[ids] = True
    out.median, out.expression_effect = math.exp(mu), [math.exp(float(x)) for x in b]
    for i, e in unknown:
        effect = float(a[i]) if in_subset[i] else 0.0
        vertex_map = math.exp(mu + effect + float(b[e])) * profiles[e]
        kind = "corrupt" if (i, e) in covered else "missing"
        if kind == "corrupt":
            near, scan_error = covered[(i, e)]
            vertex_map = torch.where(near, torch.full_like(vertex_map, scan_error), vertex_map)
        key = (i, int(permutation[i, e]))
        out.estimates[key], out.maps[key], out.kinds[key] = float(vertex_map.mean()), vertex_map, kind
        out.names[key] = db.names[i][e]  # the names travel with the shapes
    return out
