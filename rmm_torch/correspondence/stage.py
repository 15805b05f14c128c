"""Vertex correspondence by registration to predictions (``correspondence.criterion =
"prediction"``, the default when ``vertex_correspondence`` is on), after relabelling and the audit.

A registered shape whose vertices slid over its surface still has the right surface; only its
correspondence is wrong. What the other shapes predict for its slot (the self-validated completion
estimator, leave-one-out, :class:`rmm_torch.completion.SelfValidator`) carries the correspondence
the database agrees on. Each outer iteration:

1. predicts every registered shape from all the others and splits its disagreement with the
   prediction into the part along its surface and the part the best slide over it leaves
   (:func:`rmm_torch.correspondence.tangential_disagreement`);
2. estimates the predictions' own tangential and normal errors from the shapes not moved yet (a moved
   shape's disagreement is small by construction), robustly to the drifted ones (:func:`prediction_error`),
   per expression where it has enough shapes (:func:`expression_errors`);
3. visits the registered shapes it may move in a seeded order: in the first iteration the shapes the
   audit calls ``drifted``, later any but the audit's suspects. A shape the drift test calls drifted
   (:func:`~.prediction.looks_drifted`: its tangential disagreement exceeds ``threshold`` times its
   expression's error, and the normal part by far) slides over its own surface
   (:func:`rmm_torch.correspondence.register_to_prediction`, a thin-plate spline in texture space, so
   the surface is kept) towards the prediction made without the *suspects*, the unmoved shapes whose
   disagreement exceeds :data:`SUSPECT` times the error (their drift would pull it), and is written
   back at once, so later predictions use it.

Undrifted shapes disagree with their predictions only by the prediction's error, and a shape the
others predict badly for another reason is off along its normals too, so they stay; when the audit
calls no shape drifted (no drift, or predictions too weak to tell drift from an idiosyncratic shape),
nothing moves and the report says why.

Cost per visit at n = 3448 (Surrey model, 2 cores): one leave-one-out prediction (a Gram-space
estimator solve, milliseconds; two for a shape that moves); for a moved shape also its spline
(O(n^2)), three O(n^2) far-field expansions of its local evaluator and ~60 evaluations of
O(n K + n k): measured 0.05-0.17 s per visit at 20 x 7 and 0.40 s at 40 x 10, about 1.5 s per
moved shape (``scripts/bench_correspondence.py``).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Dict, List, Optional, Tuple

import torch

from .. import progress
from ..completion.settings import EstimateSettings
from ..completion.validation import MARGIN, SelfValidator, predict_slot
from ..audit.audit import audit_registered
from ..completion.stage import estimate_unknown
from ..database import FaceDatabase, Slot, input_names
from ..geometry import batched_vertex_normals
from ..pipeline import FitState
from .problem import CorrespondenceProblem, RegisteredShape
from .prediction import (blend_share, gap_floor, interior_basis, keep_on_the_surface,
                         looks_drifted, prediction_errors, register_to_prediction, surface_disagreement,
                         tangential_disagreement, unfaithful_vertices)
from .settings import CorrespondenceSettings
from .spline import NEIGHBOURS

log = logging.getLogger(__name__)


# The registration's internal constants (measured in docs/correspondence.md).
#: the re-parametrisation is z = a field of the MODES smoothest vertex fields of the template that
#: vanish on its boundaries (the smoothness prior, and a small L-BFGS problem)
MODES = 100
#: a registration that would leave a shape's vertices farther from its input on average than this
#: multiple of its first tangential disagreement is undone: sliding onto the prediction moves them by
#: about that gap; farther crosses features to meet a poor prediction, or follows its identity's
#: shapes that slid (an outlier identity's shapes slid 7-17 mm together over three iterations without it)
MAX_MOVE = 1.5
#: a vertex slides at most this share of its texture-space distance to the nearest boundary vertex:
#: beyond a boundary the spline only extrapolates
BOUNDARY_SHARE = 0.5
#: vertices where the spline's Jacobian exceeds this multiple of the mesh's stretch do not slide
#: (:func:`~.prediction.unfaithful_vertices`)
SPLINE_STRETCH_LIMIT = 1.5
#: a moving shape slides towards a prediction made without the unmoved shapes whose disagreement exceeds
#: this multiple of the predictions' error (their drift would pull it; 0: off): Surrey 20 x 7, 30%
#: drifted by 2 mm, -44% instead of -17%
SUSPECT = 1.5
#: a shape moves only if at least this share of the other registered shapes of its identity, and of
#: its expression, are not suspects of drift: its prediction without the suspects rests on them, and
#: from fewer it is too weak to follow (Surrey plain 12 x 7, every stage on: an identity with 4 of its
#: 6 registered shapes drifted slid two of them 3.4-4.5 mm, and its missing shape's error rose from
#: 3.8 to 10.7 mm; docs/correspondence.md)
MIN_TRUSTED_SHARE = 0.5
#: shapes whose disagreements are measured together: batched normals and gathers without copies of the
#: whole [N, n, 3] tensor (256 shapes of 26k vertices: 160 MB per float64 copy)
DISAGREEMENT_BLOCK = 256
#: slide only the share 1 - P^2 / d^2 of the way to the prediction (:func:`~.prediction.blend_share`);
#: off: better at 12 x 7 with half the shapes drifted, mixed at 20 x 7, the same at 40 x 10
BLEND = False


@dataclass
class CorrespondenceReport:
    """What the registration to predictions did.

    iterations: per outer iteration, ``estimator`` (the predicting estimator), ``prediction_error_mm``
    (the prediction's estimated tangential error over the database), ``prediction_error_by_expression_mm``
    ([d3], what decided), ``threshold_mm`` and ``threshold_by_expression_mm`` (the disagreements a shape
    had to exceed), ``moved`` (slots moved in it),
    ``rejected`` (slots whose registration would have moved them farther from their input than
    :data:`MAX_MOVE` x their first tangential disagreement, undone), ``weak`` (slots that looked drifted
    but whose identity or expression has less than :data:`MIN_TRUSTED_SHARE` of its other shapes free of
    drift suspicion: left as they are), ``movable`` (how many the iteration could move), ``seconds``. moved: per moved slot, the mean
    distance (mm) of its final vertices from its input.
    disagreement: per registered slot, the tangential disagreement (mm) with its prediction when
    the stage began. skipped: why nothing ran (empty when it ran). The stage's report is keyed by
    input slot (:meth:`relabelled`).
    """

    iterations: List[dict] = field(default_factory=list)
    moved: Dict[Slot, float] = field(default_factory=dict)
    disagreement: Dict[Slot, float] = field(default_factory=dict)
    skipped: str = ""
    names: List[List[str]] = field(default_factory=list, repr=False)  # the slots' names, for as_dict

    def relabelled(self, permutation: torch.Tensor, names: List[List[str]]) -> "CorrespondenceReport":
        """The report keyed by input slot: slot (i, e) of the labelling ``permutation`` [d2, d3] is
        input slot (i, permutation[i, e]); ``names`` in the input labelling."""
        key = lambda s: (s[0], int(permutation[s[0], s[1]]))  # noqa: E731
        iterations = [{**it, **{part: [key(s) for s in it.get(part, [])] for part in ("moved", "rejected", "weak")}}
                      for it in self.iterations]
        return CorrespondenceReport(iterations, {key(s): m for s, m in self.moved.items()},
                                    {key(s): d for s, d in self.disagreement.items()}, self.skipped, names)

    def as_dict(self) -> dict:
        name = lambda s: self.names[s[0]][s[1]]  # noqa: E731
        return {"criterion": "prediction", "skipped": self.skipped,
                "iterations": [{**it, "moved": [name(s) for s in it["moved"]],
                                "rejected": [name(s) for s in it["rejected"]],
                                "weak": [name(s) for s in it.get("weak", [])]} for it in self.iterations],
                "moved_mm": {name(s): m for s, m in self.moved.items()},
                "tangential_disagreement_mm": {name(s): d for s, d in self.disagreement.items()}}

    def scalars(self) -> List[Tuple[str, float, int]]:
        out = []
        for it in self.iterations:
            out += [("correspondence/shapes_moved", float(len(it["moved"])), it["iteration"]),
                    ("correspondence/prediction_error_mm", it["prediction_error_mm"], it["iteration"])]
        if self.moved:
            out.append(("correspondence/mean_movement_mm", sum(self.moved.values()) / len(self.moved), 0))
        return out


class CorrespondenceStage:
    """Registration of the drifted registered shapes to what the other shapes predict for them
    (:func:`register_to_predictions`), after relabelling and the audit: a mislabelled shape disagrees
    with its prediction most of all, and would slide towards the expression it is not. Only shapes the
    audit calls ``drifted`` may move first (the audit's verdicts, or the stage's own audit where the
    audit is off); what moved is the unknown slots' evidence, so they are estimated again."""

    name = "correspondence"

    def __init__(self, settings: CorrespondenceSettings, completion: str, estimate: EstimateSettings, seed: int):
        self.settings, self.completion, self.estimate, self.seed = settings, completion, estimate, seed

    def run(self, state: FitState) -> FitState:
        db = state.database
        if db.texcoords is None:
            log.warning("%s: vertex_correspondence needs texture coordinates, which the database lacks; "
                        "registered shapes are kept as they are", db.source)
        audit = state.report("audit")
        if audit is None:
            audit = audit_registered(db, state.estimate.estimator if state.estimate else None, state.permutation,
                                     self.settings.threshold)
        position = torch.argsort(state.permutation, dim=1)  # input expression -> position in db
        verdicts = {(i, int(position[i, e])): v for (i, e), v in audit.verdicts.items()}
        if audit.skipped:
            report = CorrespondenceReport(names=db.names, skipped=f"the audit judged no shape: {audit.skipped}")
            log.warning("%s: vertex correspondence: %s; correspondence left as it is", db.source, report.skipped)
        else:
            state.database, report = register_to_predictions(db, self.settings, self.estimate, self.seed, verdicts)
        state.corrected = {(i, int(state.permutation[i, e])): state.database.shapes[i, e].clone()
                           for i, e in report.moved}
        report = report.relabelled(state.permutation, input_names(state.database, state.permutation))
        if report.moved and state.estimate is not None:
            estimate_unknown(state, self.completion, self.estimate, self.seed)
        state.reports.append((self.name, report))
        return state


def register_to_predictions(db: FaceDatabase, settings: CorrespondenceSettings, estimate: EstimateSettings,
                            seed: int = 0, verdicts: Optional[Dict[Slot, str]] = None
                            ) -> Tuple[FaceDatabase, CorrespondenceReport]:
    """The database with its drifted registered shapes re-parametrised (see the module docstring),
    and the report (keyed by ``db``'s slots). ``estimate``: the self-validation's folds and margin;
    ``seed``: folds and order. ``verdicts``: the audit's verdict per registered slot of ``db``: the
    first iteration moves only ``drifted`` shapes, no iteration a ``suspect`` (None: any shape the
    drift test calls drifted)."""
    report = CorrespondenceReport(names=db.names)
    if db.texcoords is None:
        report.skipped = "the database has no texture coordinates"
        return db, report
    shapes = db.shapes.clone()  # the validator writes moved shapes here, never into the caller's database
    validator = _validator(replace(db, shapes=shapes), estimate, seed)
    if not validator.folds or db.num_identities < 3 or db.num_expressions < 2:
        report.skipped = (f"{db.num_identities} identities x {db.num_expressions} expressions are too few to "
                          "predict one shape from the others (at least 3 x 2); correspondence left as it is")
        log.warning("%s: vertex correspondence: %s", db.source, report.skipped)
        return db, report
    if verdicts is not None and not any(v == "drifted" for v in verdicts.values()):
        report.skipped = ("the audit calls no registered shape drifted (off its prediction mostly along its "
                          "surface): no drift, or predictions too weak to tell a drift from an idiosyncratic "
                          "shape; correspondence left as it is")
        log.info("vertex correspondence: %s", report.skipped)
        return db, report
    registration = _Registration(db, shapes, settings, report, verdicts)
    generator = torch.Generator().manual_seed(seed)
    for iteration in range(settings.iterations):
        if iteration:
            validator = _validator(replace(db, shapes=shapes), estimate, seed)
        if not registration.iteration(iteration, validator, torch.randperm(len(registration.slots),
                                                                           generator=generator).tolist()):
            break
    if not report.moved:
        log.info("vertex correspondence: no registered shape disagrees with its prediction mostly along its "
                 "surface by more than %.1f x the prediction's own error; correspondence left as it is",
                 settings.threshold)
    return replace(db, shapes=shapes), report


def _validator(db: FaceDatabase, estimate: EstimateSettings, seed: int) -> SelfValidator:
    # ranked by the RMS error, not the typical one: every shape is compared with its prediction
    # here, and an estimator that predicts a few shapes badly would flag them as drifted
    return SelfValidator(db, estimate.validation_folds, estimate.validation_fraction, seed,
                         MARGIN, score="rms")


class _Registration:
    """The spline problem of one database and its outer iterations, writing moved shapes into ``shapes``."""

    def __init__(self, db: FaceDatabase, shapes: torch.Tensor, settings: CorrespondenceSettings,
                 report: CorrespondenceReport, verdicts: Optional[Dict[Slot, str]] = None):
        self.db, self.shapes, self.settings, self.report = db, shapes, settings, report
        self.verdicts = verdicts
        self.slots = [tuple(s) for s in db.registered.nonzero().tolist()]
        # each slot's registered neighbours in its identity (axis 0) and its expression (axis 1)
        self.beside: Tuple[Dict[int, List[Slot]], Dict[int, List[Slot]]] = ({}, {})
        for s in self.slots:
            for axis in (0, 1):
                self.beside[axis].setdefault(s[axis], []).append(s)
        n = db.num_vertices
        t_start = time.perf_counter()
        template = db.shapes[self.slots[0]]
        self.problem = CorrespondenceProblem(db.texcoords, db.faces, template, db.outer_boundary,
                                             db.inner_boundary, what=f"{db.source}: texcoords")
        fixed = torch.zeros(n, dtype=torch.bool)
        fixed[self.problem.outer] = True
        fixed[self.problem.inner] = True
        self.basis = interior_basis(db.faces, n, MODES, fixed)
        reference = db.shapes[db.registered].mean(0)
        unfaithful = unfaithful_vertices(self.problem.basis, reference, db.faces, SPLINE_STRETCH_LIMIT)
        keep_on_the_surface(self.problem.param, self.problem.basis.control, fixed, BOUNDARY_SHARE, unfaithful)
        log.info("vertex correspondence: spline basis of %d control points and %d smooth fields in %.1f s; %d "
                 "vertices where the spline is not a faithful surface model do not slide", n, self.basis.shape[1],
                 time.perf_counter() - t_start, int(unfaithful.sum()))
        self.floor = gap_floor(template, db.faces)
        self.states: Dict[Slot, RegisteredShape] = {}

    def iteration(self, iteration: int, validator: SelfValidator, order: List[int]) -> bool:
        """One outer iteration, visiting the slots in ``order``; True if a shape moved."""
        t0 = time.perf_counter()
        db, shapes, settings, report = self.db, self.shapes, self.settings, self.report
        estimator = validator.choose(guard=False).chosen  # every shape is compared with its prediction
        predictions = self.predict_all(validator, estimator, iteration)
        disagreement = self.disagreements(predictions)
        if iteration == 0:
            report.disagreement = {s: d[0] for s, d in disagreement.items()}
        errors = [prediction_errors({s: d[k] for s, d in disagreement.items()}, report.moved, settings.threshold,
                                    db.num_expressions) for k in (0, 1)]  # tangential, normal
        by_expression, normal_by_expression = errors[0][1], errors[1][1]
        limits = [max(settings.threshold * p, self.floor) for p in by_expression]
        movable = self.movable(iteration)
        outcome: Dict[str, List[Slot]] = {"moved": [], "rejected": [], "weak": []}
        moved = outcome["moved"]
        suspects = {s for s in self.slots if s not in report.moved
                    and disagreement[s][0] > max(SUSPECT * by_expression[s[1]], self.floor)}
        for k in order:
            s = self.slots[k]
            if s not in movable:
                continue
            prediction = predictions[s] if not moved else predict_slot(validator, estimator, s)
            tangential, normal = (disagreement[s] if not moved
                                  else tangential_disagreement(shapes[s], prediction, db.faces))
            if not looks_drifted(tangential, normal, by_expression[s[1]], normal_by_expression[s[1]],
                                 settings.threshold, self.floor):
                continue
            if not self.trusted(s, suspects):
                outcome["weak"].append(s)
                continue
            target = self.target(s, prediction, validator, estimator, suspects, tangential, by_expression[s[1]])
            if not self.visit(s, target, validator, tangential, limits[s[1]]):
                outcome["rejected"].append(s)
                continue
            suspects.discard(s)
            moved.append(s)
        seconds = time.perf_counter() - t0
        report.iterations.append({"iteration": iteration + 1, "estimator": str(estimator),
                                  "prediction_error_mm": errors[0][0], "prediction_error_by_expression_mm": by_expression,
                                  "normal_error_by_expression_mm": normal_by_expression,
                                  "threshold_mm": max(settings.threshold * errors[0][0], self.floor),
                                  "threshold_by_expression_mm": limits, "movable": len(movable), **outcome,
                                  "seconds": seconds})
        log.info("vertex correspondence, iteration %d/%d: predictions by %s, their tangential error %.2f mm "
                 "(per expression %.2f-%.2f); %d of the %d registered shapes the drift test could move disagreed "
                 "mostly along their surface by more than %.1f x their expression's error and slid (%.1f s)",
                 iteration + 1, settings.iterations, estimator, errors[0][0], min(by_expression), max(by_expression),
                 len(moved), len(movable), settings.threshold, seconds)
        return bool(moved)

    def target(self, s: Slot, prediction: torch.Tensor, validator: SelfValidator, estimator, suspects: set,
               tangential: float, error: float) -> torch.Tensor:
        """[n, 3] where slot ``s`` slides: its prediction made without the other suspects (their drift
        would pull it), with :data:`BLEND` only the share :func:`~.prediction.blend_share` of the way."""
        if SUSPECT > 0 and suspects - {s}:
            prediction = predict_slot(validator, estimator, s, tuple(sorted(suspects - {s})))
        if BLEND:
            current = self.shapes[s].to(prediction.dtype)
            prediction = current + blend_share(tangential, error) * (prediction - current)
        return prediction

    def predict_all(self, validator: SelfValidator, estimator, iteration: int) -> Dict[Slot, torch.Tensor]:
        """{slot: [n, 3]} every registered shape predicted from all the others: one leave-one-out
        solve each, most of the stage's time on large databases (hence the progress bar)."""
        slots = progress.bar(self.slots, desc=f"correspondence {iteration + 1}: predictions", unit="shape")
        return {s: predict_slot(validator, estimator, s) for s in slots}

    def disagreements(self, predictions: Dict[Slot, torch.Tensor]) -> Dict[Slot, Tuple[float, float]]:
        """{slot: (tangential, normal) mm} every registered shape's disagreement with its prediction,
        :data:`DISAGREEMENT_BLOCK` shapes at a time (:func:`~.prediction.surface_disagreement`)."""
        out: Dict[Slot, Tuple[float, float]] = {}
        for start in range(0, len(self.slots), DISAGREEMENT_BLOCK):
            block = self.slots[start:start + DISAGREEMENT_BLOCK]
            X = torch.stack([self.shapes[s] for s in block]).to(torch.float64)
            P = torch.stack([predictions[s] for s in block]).to(torch.float64)
            along, off = surface_disagreement(X, P, batched_vertex_normals(X, self.db.faces))
            out.update({s: (float(t), float(n)) for s, t, n in zip(block, along, off)})
        return out

    def trusted(self, s: Slot, suspects: set) -> bool:
        """Whether at least :data:`MIN_TRUSTED_SHARE` of the registered shapes beside slot ``s`` in
        its identity, and in its expression, are not suspects of drift: what its prediction without
        the suspects rests on."""
        for axis in (0, 1):
            others = [t for t in self.beside[axis][s[axis]] if t != s]
            if sum(t not in suspects for t in others) < MIN_TRUSTED_SHARE * len(others):
                return False
        return True

    def movable(self, iteration: int) -> set:
        """The slots this iteration may move: never a suspect of the audit; in the first iteration only
        the shapes its drift test called drifted (every slot when no verdicts were given)."""
        verdicts = self.verdicts
        if verdicts is None:
            return set(self.slots)
        if iteration == 0:
            return {s for s in self.slots if verdicts.get(s) == "drifted"}
        return {s for s in self.slots if verdicts.get(s) != "suspect"}

    def visit(self, s: Slot, prediction: torch.Tensor, validator: SelfValidator, tangential: float,
              limit: float) -> bool:
        """Slide slot ``s`` towards ``prediction``; False (and nothing changed) if rejected."""
        db, problem = self.db, self.problem
        if s not in self.states:
            self.states[s] = RegisteredShape(problem.basis.fit(db.shapes[s]), problem.basis.tree, NEIGHBOURS)
        state = self.states[s]
        before_z, before_local = state.z, state.local.state_dict()
        info = register_to_prediction(state, problem, prediction, self.basis)
        vertices = state.vertices(problem.param).to(self.shapes.dtype)
        movement = float((vertices - db.shapes[s]).norm(dim=1).mean())
        # Sliding onto the prediction moves the vertices by about the tangential gap the stage
        # began with; farther means it slides across features to meet a poor prediction, or
        # follows siblings that slid (an identity's shapes sliding together barely change its
        # predictions: nothing else anchors that common mode).
        if info["accepted"] == 0 or movement > MAX_MOVE * self.report.disagreement[s]:
            state.z = before_z
            state.local.load_state_dict(before_local)
            return False
        self.shapes[s] = vertices
        validator.replace(*s, self.shapes[s])
        self.report.moved[s] = float((self.shapes[s] - db.shapes[s]).norm(dim=1).mean())
        log.debug("correspondence: %s tangential disagreement %.2f mm > %.2f: moved, distance to the "
                  "prediction %.2f -> %.2f mm", db.slot_name(*s), tangential, limit, info["distance_before"],
                  info["distance_after"])
        return True
