"""Stage 2, relabelling: passes over all identities (:func:`rmm_torch.relabel.relabel_pass`) until
one changes nothing, the unknown slots estimated again in each new labelling.

The paper interleaves one pass with every outer iteration instead; there the estimate of a
missing shape would not follow its identity's corrected labels until the shape-wise pass reached it.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import torch

from ..completion.stage import InitialEstimate
from ..database import FaceDatabase
from ..energies.compactness import DELTA
from ..errors import DataError
from ..logger import RunLogger
from ..streaming import tensor_gram
from .passes import PassReport, relabel_pass
from .settings import RelabelSettings

log = logging.getLogger(__name__)


@dataclass
class Relabelled:
    """Outcome of the stage: the relabelled database and its estimate (``shapes`` [d2, d3, n, 3]),
    ``permutation`` long [d2, d3] (input expression at each position) and one report per pass."""

    database: FaceDatabase
    shapes: torch.Tensor
    permutation: torch.Tensor
    passes: List[PassReport] = field(default_factory=list)

    @property
    def changed(self) -> bool:
        return any(rep.changed for rep in self.passes)


def relabel(db: FaceDatabase, estimate: InitialEstimate, settings: RelabelSettings, max_passes: int, seed: int,
            logger: RunLogger, scanned: Optional[Dict[Tuple[int, int], torch.Tensor]] = None,
            delta: float = DELTA) -> Relabelled:
    """At most ``max_passes`` passes (at least one) on the complete current tensor; after a pass
    that changed labels the unknown slots are estimated again in the new labelling with the same
    estimator. A pass whose labelling would leave the database unusable is not taken.

    A corrupt slot's scan is evidence of its label. ``scanned``: {input slot (i, e): [n, 3]} the
    corrupt slots' shapes fitted to their scans, which relabelling judges like registered shapes;
    corrupt inputs without such a shape keep their positions (pinned), since E_C would see only a
    stand-in there.

    Memory: ``estimate.shapes`` is worked on in place (permuted and given the fits during a pass,
    restored after it); when the labels change, it is released before the new estimate is made
    and ``estimate.shapes`` becomes the result's ``shapes``.
    """
    d2, d3 = db.num_identities, db.num_expressions
    scanned = scanned or {}
    judged = torch.zeros_like(db.registered)
    for slot in scanned:
        judged[slot] = True
    out = Relabelled(db, estimate.shapes, torch.arange(d3).repeat(d2, 1))
    for it in range(max(max_passes, 1)):
        # relabelling re-indexes input slots: the current estimate, permuted in place to the input
        # labelling (no copy of the data's size), the corrupt slots' fits written in; both undone
        # after the pass unless the labels change
        inputs = _permute_identities(out.shapes, out.permutation.argsort(1))
        stand_ins = {slot: inputs[slot].clone() for slot in scanned}
        try:
            for slot, fitted in scanned.items():
                inputs[slot] = fitted.to(inputs.dtype)
            gram = tensor_gram(inputs)
            rep = relabel_pass(gram, out.permutation, d2, d3, seed=seed * 1000003 + it, settings=settings,
                               registered=db.registered | judged, interaction_rank=estimate.interaction_rank,
                               pinned=db.corrupt & ~judged, shapes=inputs.reshape(d2, d3, -1), delta=delta)
        finally:
            for slot, before in stand_ins.items():
                inputs[slot] = before
        del gram
        out.passes.append(rep)
        logger.relabel_pass(it + 1, rep, db)
        candidate = None
        if rep.skipped:
            log.warning("relabelling skipped for %s: %s", db.source, rep.skipped)
        elif rep.changed:
            try:
                candidate = db.relabelled(rep.permutation)
            except DataError as exc:
                log.warning("relabelling pass %d would leave the database unusable (%s); keeping the previous "
                            "labelling", it + 1, exc)
        if candidate is None:
            _permute_identities(inputs, out.permutation)  # back to the current labelling
            break
        out.database, out.permutation = candidate, rep.permutation
        # the old estimate goes before the new one is made: at most three tensors of the data's
        # size (the input, the relabelled database, the estimate); the caller's estimate follows
        del inputs
        out.shapes = estimate.shapes = None
        out.shapes = estimate.shapes = estimate.again(candidate)
    return out


def _permute_identities(shapes: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """``shapes`` [d2, d3, ...] with identity i's expressions reordered in place,
    shapes[i] <- shapes[i][order[i]] (one identity's copy at a time); returns ``shapes``."""
    arange = torch.arange(order.shape[1])
    for i in range(order.shape[0]):
        if not torch.equal(order[i], arange):
            shapes[i] = shapes[i][order[i]]
    return shapes
