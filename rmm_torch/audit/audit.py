"""The registered-shape audit: every registered shape judged against what the others say it
should be (:mod:`.scores`), with one verdict each (docs/audit.md):

- ``suspect``: off the other shapes' span, or off its prediction, by more than :data:`SUSPECT_Z`
  robust standard deviations of what is usual in this database: a failed registration (a region
  pushed or flattened, a fold, a moved head, another person's face);
- ``drifted``: off its prediction mostly along its surface: the tangential part exceeds the
  correspondence stage's threshold times its expression's prediction error, and in those units the
  normal part by far (:func:`rmm_torch.correspondence.prediction.looks_drifted`; for a shape the
  z-scores call suspect, by :data:`SUSPECT_DRIFT_EXCESS`): what sliding over its own surface can
  mend, the correspondence stage's business, and the only shapes it may move first;
- ``ok``.

Up to :data:`ROUNDS` rounds: each round's most suspect shape of every identity is left out of the
next round's subspace, predictions and usual distances, so that a failed shape neither hides itself
nor makes its siblings look odd.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Dict, List, Optional, Tuple

import torch

from ..completion.estimators import Estimator
from ..completion.validation import SelfValidator, fold_predictions
from ..correspondence.prediction import gap_floor, looks_drifted, prediction_errors, surface_disagreement
from ..database import FaceDatabase, Scan, Slot, input_names
from ..geometry import batched_vertex_normals
from .regions import FaceRegions, face_regions
from .scores import robust_z, span_residuals, usual_ratio

#: a shape is suspect above this robust z-score of either test: with it, at most 0.5% of the clean
#: shapes are flagged on Surrey 12 x 6 - 50 x 7, plain and harder, and 93-95% of the plain variant's
#: faults are found from 20 identities (docs/audit.md)
SUSPECT_Z = 3.0
#: rounds of the tests, each leaving out of the references the most suspect shape of every identity
#: so far: a failed shape makes its identity's other shapes look odd too (their predictions lean on
#: it), so only the worst of an identity is certainly at fault
ROUNDS = 3
#: the predictions' interaction has at most this identity rank: a slot's identity coefficients come
#: from its few siblings, and with more of them one failed sibling throws the prediction far off
#: (Surrey 20 x 7: interaction(4, 6) predicted a clean sibling of another person's face 68 mm off;
#: docs/audit.md)
MAX_IDENTITY_RANK = 1
#: the audit needs at least this many registered shapes, 3 identities and 2 expressions
MIN_SHAPES = 8
VERDICTS = ("ok", "drifted", "suspect")
#: a shape whose z-scores make it suspect is ``drifted`` where its tangential disagreement, in units of
#: its expression's prediction error, exceeds this multiple of its normal one: a large drift is off
#: its prediction by far more than usual, so the z-scores flag it (Surrey 50 x 7 and 40 x 10, a 14 mm
#: peak drift: 68 of 70 and 93 of 120 drifted shapes, ratios 1.4-11, median 3.8 plain and 0.9-7,
#: median 1.6-2.3 harder), while a failed registration's ratio stays below it (another person's
#: face 1.3-1.9, a moved head 1.35, on the audit benchmark's 20 x 7 and 50 x 7 sets; docs/audit.md)
SUSPECT_DRIFT_EXCESS = 2.5


@dataclass
class AuditReport:
    """What the audit found, keyed by slot in the *input* labelling.

    verdicts: {slot: "ok" | "drifted" | "suspect"} for every registered slot;
    scores: {slot: mm} the 90% quantile of the shape's per-vertex distance from its prediction;
    tangential, normal: {slot: mm} the mean per-vertex disagreement with its prediction along its
        surface and off it after the best slide over it (a drift is the first without the second;
        :func:`~rmm_torch.correspondence.prediction.surface_disagreement`);
    findings: {suspect slot: {"test": "span" | "prediction", "region", "mm" (the region's mean
        distance), "times" (the shape's score over the database's usual one), "z"}};
    action: what was done with the suspects (``audit.suspects``); skipped: why nothing ran.
    """

    verdicts: Dict[Slot, str] = field(default_factory=dict)
    scores: Dict[Slot, float] = field(default_factory=dict)
    tangential: Dict[Slot, float] = field(default_factory=dict)
    normal: Dict[Slot, float] = field(default_factory=dict)
    findings: Dict[Slot, dict] = field(default_factory=dict)
    action: str = "report"
    skipped: str = ""
    names: List[List[str]] = field(default_factory=list, repr=False)
    maps: Dict[Slot, torch.Tensor] = field(default_factory=dict, repr=False)  # suspect -> [n] its test's distances (mm)

    @property
    def suspects(self) -> List[Slot]:
        """The suspect slots, the most suspect first."""
        return sorted(self.findings, key=lambda s: -self.findings[s]["z"])

    def describe(self, slot: Slot) -> str:
        """One line for a suspect, e.g. "Id_7_Exp3, mouth, 6.2 mm, 9x what its prediction's error allows"."""
        f = self.findings[slot]
        what = "its prediction's error" if f["test"] == "prediction" else "the other faces' span"
        return f"{self.names[slot[0]][slot[1]]}, {f['region']}, {f['mm']:.1f} mm, {f['times']:.0f}x what {what} allows"

    def as_dict(self) -> dict:
        name = lambda s: self.names[s[0]][s[1]]  # noqa: E731
        counts = {v: sum(1 for x in self.verdicts.values() if x == v) for v in VERDICTS}
        return {"skipped": self.skipped, "action": self.action, "counts": counts,
                "suspects": [{"slot": name(s), **self.findings[s]} for s in self.suspects],
                "drifted": sorted(name(s) for s, v in self.verdicts.items() if v == "drifted"),
                "scores_mm": {name(s): v for s, v in self.scores.items()}}

    def scalars(self) -> List[Tuple[str, float, int]]:
        return [(f"audit/{v}", float(sum(1 for x in self.verdicts.values() if x == v)), 0) for v in VERDICTS]


def _round(X: torch.Tensor, normals: torch.Tensor, slots: List[Slot], left_out: set, validator: SelfValidator,
           estimator: Estimator, num_expressions: int):
    """One round of both tests with ``left_out`` slots out of every reference: (z [N, 2], the
    distances (span [N, n], prediction [N, n]) in mm, the shapes less their predictions [N, n, 3])."""
    reference = torch.tensor([s not in left_out for s in slots])
    expressions = torch.tensor([s[1] for s in slots])
    span = span_residuals(X, reference, normals)
    predictions, judged = fold_predictions(validator, estimator, slots, left_out)
    residual = X - predictions
    predicted = residual.norm(dim=2)
    z_span = robust_z(usual_ratio(span, reference, expressions, num_expressions), reference)
    judged_reference = reference & judged
    z_pred = robust_z(usual_ratio(predicted, judged_reference, expressions, num_expressions), judged_reference)
    return torch.stack([z_span, torch.where(judged, z_pred, torch.zeros_like(z_pred))], 1), (span, predicted), residual


def _finding(distances: torch.Tensor, test: int, z: float, regions: FaceRegions, usual_mm: float) -> dict:
    """A suspect's finding from its test's per-vertex ``distances`` [n] (mm): the region farthest
    off on average, by how much, and the shape's score over the database's usual one."""
    by_region = torch.stack([distances[m].mean() if m.any() else distances.new_zeros(()) for m in regions.masks()])
    worst = int(by_region.argmax())
    return {"test": ("span", "prediction")[test], "region": regions.names[worst], "mm": float(by_region[worst]),
            "z": z, "times": float(torch.quantile(distances, 0.9)) / usual_mm}


def _audit_estimator(estimator: Optional[Estimator]) -> Estimator:
    """The predictions' estimator: the fit's, with its identity rank at most
    :data:`MAX_IDENTITY_RANK` (the additive fit where the fit has no linear estimator)."""
    if estimator is None or estimator.kind != "interaction" or not estimator.ranks or estimator.ranks[0] == 0:
        return Estimator("additive")
    return Estimator("interaction", (min(int(estimator.ranks[0]), MAX_IDENTITY_RANK),) + tuple(estimator.ranks[1:]))


def audit_registered(db: FaceDatabase, estimator: Optional[Estimator], permutation: torch.Tensor,
                     drift_threshold: float, regions: Optional[FaceRegions] = None) -> AuditReport:
    """The audit of ``db``'s registered shapes (module docstring), the predictions by ``estimator``
    (the additive fit when None); ``permutation`` [d2, d3] maps the database's labelling to the
    input's (slot (i, e) is input slot (i, permutation[i, e])). ``drift_threshold``: the
    correspondence stage's ``threshold``. Cost per round (at most :data:`ROUNDS`): a Gram
    eigendecomposition O(N^2 d1 + N^3) and :data:`~rmm_torch.completion.validation.PREDICTION_FOLDS` estimator solves."""
    report = AuditReport(names=input_names(db, permutation))
    slots = [tuple(s) for s in db.registered.nonzero().tolist()]
    if len(slots) < MIN_SHAPES or db.num_identities < 3 or db.num_expressions < 2:
        report.skipped = (f"{len(slots)} registered shapes of {db.num_identities} x {db.num_expressions} are too "
                          f"few to judge one by the others (at least {MIN_SHAPES}, 3 identities, 2 expressions)")
        return report
    estimator = _audit_estimator(estimator)
    validator = SelfValidator(db)  # its Gram matrix and predictions; the audit's folds are its own
    X = torch.stack([db.shapes[s].to(torch.float64) for s in slots])
    normals = batched_vertex_normals(X, db.faces)
    left_out: set = set()
    for _ in range(ROUNDS):
        z, distances, residual = _round(X, normals, slots, left_out, validator, estimator, db.num_expressions)
        worst: Dict[int, Tuple[float, Slot]] = {}
        for s, row in zip(slots, z):
            if s not in left_out and float(row.max()) > SUSPECT_Z:
                worst[s[0]] = max(worst.get(s[0], (0.0, s)), (float(row.max()), s))
        if not worst:
            break
        left_out |= {s for _, s in worst.values()}
    regions = regions or face_regions(X.mean(0), db.landmark_set)
    along, off = surface_disagreement(X, X - residual, normals)
    tangential = {s: float(t) for s, t in zip(slots, along)}
    normal = {s: float(t) for s, t in zip(slots, off)}
    suspect = {s for s, row in zip(slots, z) if float(row.max()) > SUSPECT_Z}
    keep = torch.tensor([s not in suspect for s in slots])
    usual = [max(float(torch.quantile(d[keep], 0.9, dim=1).median()), 1e-9) for d in distances]
    errors = [prediction_errors(part, suspect, drift_threshold, db.num_expressions)[1] for part in (tangential, normal)]
    floor = gap_floor(X[0], db.faces)
    for k, s in enumerate(slots):
        key = (s[0], int(permutation[s[0], s[1]]))
        report.scores[key] = float(torch.quantile(distances[1][k], 0.9))
        report.tangential[key], report.normal[key] = tangential[s], normal[s]
        units = (tangential[s] / max(errors[0][s[1]], floor), normal[s] / max(errors[1][s[1]], floor))
        drifted = looks_drifted(tangential[s], normal[s], errors[0][s[1]], errors[1][s[1]], drift_threshold, floor)
        if s in suspect and not (drifted and units[0] > SUSPECT_DRIFT_EXCESS * units[1]):
            test = int(z[k].argmax())
            report.verdicts[key], report.maps[key] = "suspect", distances[test][k].clone()
            report.findings[key] = _finding(distances[test][k], test, float(z[k, test]), regions, usual[test])
        else:
            report.verdicts[key] = "drifted" if drifted else "ok"
    return report


def withdraw(db: FaceDatabase, slots: Dict[Slot, str]) -> FaceDatabase:
    """``db`` with registered ``slots`` (in ``db``'s labelling) withdrawn: ``"missing"`` hides the
    shape; ``"corrupt"`` makes it its slot's scan (its own mesh, its landmarks at the template's
    landmark vertices), so the scan stage fits the slot to what of it agrees with the model."""
    registered, scans = db.registered.clone(), dict(db.scans)
    for (i, e), action in slots.items():
        if action == "corrupt":
            landmarks = None if db.landmark_indices is None else db.shapes[i, e][db.landmark_indices]
            scans[(i, e)] = Scan(db.shapes[i, e].to(torch.float64), db.faces, landmarks,
                                 name=f"{db.names[i][e]} (its registration, as a scan)")
        registered[i, e] = False
    return replace(db.with_registered(registered), scans=scans)
