"""Stage 0, vertex correspondence by registration to predictions (``correspondence.criterion =
"prediction"``, the default when ``vertex_correspondence`` is on).

A registered shape whose vertices slid over its surface still has the right surface; only its
correspondence is wrong. What the other shapes predict for its slot (the self-validated completion
estimator, leave-one-out, :class:`rmm_torch.completion.SelfValidator`) carries the correspondence
the database agrees on. Each outer iteration:

1. predicts every registered shape from all the others and splits its disagreement with the
   prediction along the shape's normals (:func:`rmm_torch.correspondence.tangential_disagreement`);
2. estimates the prediction's own tangential error from the shapes not moved yet (a moved shape's
   disagreement is small by construction), robustly to the drifted ones (:func:`prediction_error`),
   per expression where it has enough shapes (:func:`expression_errors`);
3. visits the registered shapes in a seeded order; a shape whose tangential disagreement with its
   current prediction exceeds ``threshold`` times its expression's error (and :data:`MIN_GAP_EDGES` of an edge)
   slides over its own surface (:func:`rmm_torch.correspondence.register_to_prediction`, a
   thin-plate spline in texture space, so the surface is kept) towards the prediction made without
   the *suspects*, the unmoved shapes whose disagreement exceeds :data:`SUSPECT` times the error (their
   drift would pull it), and is written back at once, so later predictions use it.

Undrifted shapes disagree with their predictions only by the prediction's error, so they stay; when
no shape disagrees clearly (a database too small to predict its shapes well, or no drift), nothing
moves and the report says why. Runs before the initial estimate: every later stage sees the
corrected shapes.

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
from typing import Dict, List, Tuple

import torch

from ..completion.settings import EstimateSettings
from ..completion.validation import MARGIN, SelfValidator, predict_slot
from ..database import FaceDatabase, Slot
from ..pipeline import FitState
from .problem import CorrespondenceProblem, RegisteredShape
from .prediction import (blend_share, expression_errors, interior_basis, keep_on_the_surface,
                         prediction_error, register_to_prediction, tangential_disagreement, unfaithful_vertices)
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
#: a shape moves only if its tangential disagreement also exceeds this share of the template's median
#: edge: on exactly low-rank data the predictions' error is ~1e-3 mm, and twice that is no drift
MIN_GAP_EDGES = 0.05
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
    :data:`MAX_MOVE` x their first tangential disagreement, undone), ``seconds``. moved: per moved slot, the mean
    distance (mm) of its final vertices from its input.
    disagreement: per registered slot, the tangential disagreement (mm) with its prediction when
    the stage began. skipped: why nothing ran (empty when it ran).
    """

    iterations: List[dict] = field(default_factory=list)
    moved: Dict[Slot, float] = field(default_factory=dict)
    disagreement: Dict[Slot, float] = field(default_factory=dict)
    skipped: str = ""
    names: List[List[str]] = field(default_factory=list, repr=False)  # the slots' names, for as_dict

    def as_dict(self) -> dict:
        name = lambda s: self.names[s[0]][s[1]]  # noqa: E731
        return {"criterion": "prediction", "skipped": self.skipped,
                "iterations": [{**it, "moved": [name(s) for s in it["moved"]],
                                "rejected": [name(s) for s in it["rejected"]]} for it in self.iterations],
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
    (:func:`register_to_predictions`), before every other stage: they all see the corrected shapes."""

    name = "correspondence"

    def __init__(self, settings: CorrespondenceSettings, estimate: EstimateSettings, seed: int):
        self.settings, self.estimate, self.seed = settings, estimate, seed

    def run(self, state: FitState) -> FitState:
        db = state.database
        if db.texcoords is None:
            log.warning("%s: vertex_correspondence needs texture coordinates, which the database lacks; "
                        "registered shapes are kept as they are", db.source)
        state.database, report = register_to_predictions(db, self.settings, self.estimate, self.seed)
        state.corrected = {s: state.database.shapes[s].clone() for s in report.moved}
        state.reports.append((self.name, report))
        return state


def register_to_predictions(db: FaceDatabase, settings: CorrespondenceSettings, estimate: EstimateSettings,
                            seed: int = 0) -> Tuple[FaceDatabase, CorrespondenceReport]:
    """The database with its drifted registered shapes re-parametrised (see the module docstring),
    and the report. ``estimate``: the self-validation's folds and margin; ``seed``: folds and order."""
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
    registration = _Registration(db, shapes, settings, report)
    generator = torch.Generator().manual_seed(seed)
    for iteration in range(settings.iterations):
        if iteration:
            validator = _validator(replace(db, shapes=shapes), estimate, seed)
        if not registration.iteration(iteration, validator, torch.randperm(len(registration.slots),
                                                                           generator=generator).tolist()):
            break
    if not report.moved:
        log.info("vertex correspondence: no registered shape disagrees with its prediction by more than %.1f x "
                 "the prediction's own error; correspondence left as it is", settings.threshold)
    return replace(db, shapes=shapes), report


def _validator(db: FaceDatabase, estimate: EstimateSettings, seed: int) -> SelfValidator:
    # ranked by the RMS error, not the typical one: every shape is compared with its prediction
    # here, and an estimator that predicts a few shapes badly would flag them as drifted
    return SelfValidator(db, estimate.validation_folds, estimate.validation_fraction, seed,
                         MARGIN, score="rms")


class _Registration:
    """The spline problem of one database and its outer iterations, writing moved shapes into ``shapes``."""

    def __init__(self, db: FaceDatabase, shapes: torch.Tensor, settings: CorrespondenceSettings,
                 report: CorrespondenceReport):
        self.db, self.shapes, self.settings, self.report = db, shapes, settings, report
        self.slots = [tuple(s) for s in db.registered.nonzero().tolist()]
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
        edges = torch.cat([db.faces[:, [0, 1]], db.faces[:, [1, 2]], db.faces[:, [2, 0]]]).long()
        self.floor = MIN_GAP_EDGES * float((template[edges[:, 0]] - template[edges[:, 1]]).norm(dim=1).median())
        self.states: Dict[Slot, RegisteredShape] = {}

    def iteration(self, iteration: int, validator: SelfValidator, order: List[int]) -> bool:
        """One outer iteration, visiting the slots in ``order``; True if a shape moved."""
        t0 = time.perf_counter()
        db, shapes, settings, report = self.db, self.shapes, self.settings, self.report
        estimator = validator.choose(guard=False).chosen  # every shape is compared with its prediction
        predictions = {s: predict_slot(validator, estimator, s) for s in self.slots}
        disagreement = {s: tangential_disagreement(shapes[s], predictions[s], db.faces)[0] for s in self.slots}
        if iteration == 0:
            report.disagreement = dict(disagreement)
        unmoved = [d for s, d in disagreement.items() if s not in report.moved] or list(disagreement.values())
        error = prediction_error(unmoved, settings.threshold)
        by_expression = expression_errors(disagreement, report.moved, error, settings.threshold,
                                          db.num_expressions)
        limits = [max(settings.threshold * p, self.floor) for p in by_expression]
        moved: List[Slot] = []
        rejected: List[Slot] = []
        suspects = {s for s in self.slots if s not in report.moved
                    and disagreement[s] > max(SUSPECT * by_expression[s[1]], self.floor)}
        for k in order:
            s = self.slots[k]
            prediction = predictions[s] if not moved else predict_slot(validator, estimator, s)
            tangential = disagreement[s] if not moved else tangential_disagreement(shapes[s], prediction, db.faces)[0]
            if tangential <= limits[s[1]]:
                continue
            if SUSPECT > 0 and suspects - {s}:
                prediction = predict_slot(validator, estimator, s, tuple(sorted(suspects - {s})))
            if BLEND:
                current = shapes[s].to(prediction.dtype)
                prediction = current + blend_share(tangential, by_expression[s[1]]) * (prediction - current)
            if not self.visit(s, prediction, validator, tangential, limits[s[1]]):
                rejected.append(s)
                continue
            suspects.discard(s)
            moved.append(s)
        seconds = time.perf_counter() - t0
        report.iterations.append({"iteration": iteration + 1, "estimator": str(estimator),
                                  "prediction_error_mm": error, "prediction_error_by_expression_mm": by_expression,
                                  "threshold_mm": max(settings.threshold * error, self.floor),
                                  "threshold_by_expression_mm": limits, "moved": moved,
                                  "rejected": rejected, "seconds": seconds})
        log.info("vertex correspondence, iteration %d/%d: predictions by %s, their tangential error %.2f mm "
                 "(per expression %.2f-%.2f); %d of %d registered shapes disagreed by more than %.1f x their "
                 "expression's and slid over their surface (%.1f s)", iteration + 1, settings.iterations, estimator,
                 error, min(by_expression), max(by_expression), len(moved), len(self.slots), settings.threshold,
                 seconds)
        return bool(moved)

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
