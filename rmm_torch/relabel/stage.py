"""The relabelling stage: passes over all identities (:func:`rmm_torch.relabel.relabel_pass`) until
one changes nothing, the unknown slots estimated again in each new labelling.

The paper interleaves one pass with every outer iteration instead; there the estimate of a
missing shape would not follow its identity's corrected labels until the shape-wise pass reached it.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import torch

from ..data_tensor import DataTensor
from ..database import FaceDatabase
from ..energies.compactness import DELTA
from ..errors import DataError
from ..logger import RunLogger
from ..pipeline import FitState
from ..streaming import tensor_gram
from .passes import PassReport, relabel_pass
from .settings import RelabelSettings

log = logging.getLogger(__name__)



@dataclass
class RelabelReport:
    """The stage's passes (:class:`~.passes.PassReport`, one per pass), the labelling they left
    (``permutation`` long [d2, d3], the input expression at each position) and the identities' names."""

    passes: List[PassReport] = field(default_factory=list)
    permutation: Optional[torch.Tensor] = None
    identities: List[str] = field(default_factory=list)

    @property
    def changed(self) -> bool:
        return any(rep.changed for rep in self.passes)

    def as_dict(self) -> dict:
        return {"passes": [rep.as_dict(self.identities) for rep in self.passes],
                "permutation": None if self.permutation is None else self.permutation.tolist()}

    def scalars(self) -> List[Tuple[str, float, int]]:
        return [("relabel/passes", float(len(self.passes)), 0)]


class RelabelStage:
    """Relabelling passes on the complete current tensor, at most ``max_passes`` (at least one),
    until one changes nothing (:func:`relabel`)."""

    name = "relabel"

    def __init__(self, settings: RelabelSettings, max_passes: int, seed: int, delta: float, logger: RunLogger):
        self.settings, self.max_passes, self.seed, self.delta, self.logger = settings, max_passes, seed, delta, logger

    def run(self, state: FitState) -> FitState:
        names = [state.database.identity_name(i) for i in range(state.database.num_identities)]
        passes = relabel(state, self.settings, self.max_passes, self.seed, self.logger, self.delta)
        report = RelabelReport(passes, state.permutation.clone(), names)
        state.reports.append((self.name, report))
        return state


def relabel(state: FitState, settings: RelabelSettings, max_passes: int, seed: int, logger: RunLogger,
            delta: float = DELTA) -> List[PassReport]:
    """At most ``max_passes`` passes (at least one) on ``state``'s complete tensor; after a pass that
    changed labels the unknown slots are estimated again in the new labelling with the same
    estimator, and ``state`` (database, permutation, data tensor) holds the new labelling. A pass
    whose labelling would leave the database unusable is not taken. Returns one report per pass.

    A corrupt slot's scan is evidence of its label: ``state.evidence`` {input slot: [n, 3]} holds the
    corrupt slots' shapes fitted to their scans, which relabelling judges like registered shapes;
    corrupt inputs without such a shape keep their positions (pinned), since E_C would see only a
    stand-in there.

    Memory: the data tensor is worked on in place (permuted and given the fits during a pass, restored
    after it); when the labels change, it is released before the new estimate is made.
    """
    db = state.database  # the input labelling: relabelling runs once, from it
    names = [db.identity_name(i) for i in range(db.num_identities)]
    judged = torch.zeros_like(db.registered)
    for slot in state.evidence:
        judged[slot] = True
    passes: List[PassReport] = []
    for it in range(max(max_passes, 1)):
        rep = _pass(state, db, judged, settings, seed * 1000003 + it, delta)
        passes.append(rep)
        logger.event(rep.lines(it + 1, names), rep.scalars(it + 1))
        candidate = _new_labelling(db, rep, it + 1)
        if candidate is None:
            _permute_identities(state.shapes, state.permutation)  # back to the current labelling
            break
        state.database, state.permutation, state.labels_changed, state.scans = candidate, rep.permutation, True, None
        # the old estimate goes before the new one is made: at most three tensors of the data's size
        # (the input, the relabelled database, the estimate)
        state.data = None
        state.data = DataTensor(state.estimate.again(candidate), candidate.registered, candidate.corrupt, copy=False)
    return passes


def _pass(state: FitState, db: FaceDatabase, judged: torch.Tensor, settings: RelabelSettings, seed: int,
          delta: float) -> PassReport:
    """One pass on the current tensor, permuted in place to the input labelling (no copy of the data's
    size) with the corrupt slots' fits written in; the fits are undone after the pass, the permutation
    by the caller unless the labels change."""
    d2, d3 = db.num_identities, db.num_expressions
    inputs = _permute_identities(state.shapes, state.permutation.argsort(1))
    stand_ins = {slot: inputs[slot].clone() for slot in state.evidence}
    try:
        for slot, fitted in state.evidence.items():
            inputs[slot] = fitted.to(inputs.dtype)
        return relabel_pass(tensor_gram(inputs), state.permutation, d2, d3, seed=seed, settings=settings,
                            registered=db.registered | judged, interaction_rank=state.estimate.interaction_rank,
                            pinned=db.corrupt & ~judged, shapes=inputs.reshape(d2, d3, -1), delta=delta)
    finally:
        for slot, before in stand_ins.items():
            inputs[slot] = before


def _new_labelling(db: FaceDatabase, rep: PassReport, index: int) -> Optional[FaceDatabase]:
    """The database relabelled by pass ``index``'s labelling, or None where the pass changed nothing,
    was skipped, or would leave the database unusable."""
    if rep.skipped:
        log.warning("relabelling skipped for %s: %s", db.source, rep.skipped)
        return None
    if not rep.changed:
        return None
    try:
        return db.relabelled(rep.permutation)
    except DataError as exc:
        log.warning("relabelling pass %d would leave the database unusable (%s); keeping the previous labelling",
                    index, exc)
        return None


def _permute_identities(shapes: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """``shapes`` [d2, d3, ...] with identity i's expressions reordered in place,
    shapes[i] <- shapes[i][order[i]] (one identity's copy at a time); returns ``shapes``."""
    arange = torch.arange(order.shape[1])
    for i in range(order.shape[0]):
        if not torch.equal(order[i], arange):
            shapes[i] = shapes[i][order[i]]
    return shapes
