"""The stage protocol of :meth:`rmm_torch.RMMTrainer.fit`.

A fit is a list of stages, each with a ``name`` and ``run(state) -> state`` on one :class:`FitState`;
the trainer builds the list from the settings (:func:`rmm_torch.trainer.build_stages`), runs it in
order and checkpoints the state between stages. Every stage appends its report to
``state.reports``; a report has ``as_dict()`` (metrics.json) and ``scalars()``, which the trainer
hands to the logger when the stage is done.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Protocol, Tuple

import torch

from .audit.audit import withdraw
from .completion.estimate import Estimate
from .data_tensor import DataTensor
from .database import FaceDatabase, Slot, key_slot, slot_key
from .scans.state import ScanState


class Report(Protocol):
    """What a stage reports (each stage's report class)."""

    def as_dict(self) -> dict: ...

    def scalars(self) -> List[Tuple[str, float, int]]: ...


@dataclass
class FitState:
    """What the stages of one fit share and hand on; everything is in the current labelling.

    database: the database (its registered shapes as the correspondence stage left them);
    permutation: long [d2, d3], the input expression at each position;
    estimate: the completion's estimator (None before the estimate stage);
    data: the data tensor of the current shapes and its masks (None before the estimate stage);
    scans: the used corrupt slots' scans, transforms and fits, for the current estimate (None: not
        fitted yet, or fitted to an estimate since replaced);
    evidence: {slot: [n, 3]} the corrupt slots fitted to their scans in the input labelling, which
        relabelling judges them by;
    labels_changed: whether relabelling changed a label;
    corrected: {input slot: [n, 3]} the registered shapes the correspondence stage moved;
    withdrawn: {input slot: "missing" | "corrupt"} the registered shapes the audit withdrew;
    reports: (stage name, report) in the order the stages ran;
    seconds: {stage name: seconds it ran} (a resumed fit: the time since the resume);
    peak_mb: {stage name: the process's peak resident memory while it ran, MB} (:mod:`rmm_torch.memory`).
    """

    database: FaceDatabase
    permutation: torch.Tensor
    estimate: Optional[Estimate] = None
    data: Optional[DataTensor] = None
    scans: Optional[ScanState] = None
    evidence: Dict[Slot, torch.Tensor] = field(default_factory=dict)
    labels_changed: bool = False
    corrected: Dict[Slot, torch.Tensor] = field(default_factory=dict)
    withdrawn: Dict[Slot, str] = field(default_factory=dict)
    reports: List[Tuple[str, Report]] = field(default_factory=list)
    seconds: Dict[str, float] = field(default_factory=dict)
    peak_mb: Dict[str, float] = field(default_factory=dict)

    @classmethod
    def start(cls, db: FaceDatabase) -> "FitState":
        """The state before the first stage: the input database in its own labelling."""
        return cls(db, torch.arange(db.num_expressions).repeat(db.num_identities, 1))

    @property
    def shapes(self) -> torch.Tensor:
        """[d2, d3, n, 3] the current shapes, a view of the data tensor."""
        return self.data.shapes

    def report(self, name: str) -> Optional[Report]:
        """The latest report of the stage ``name``, or None."""
        return next((rep for stage, rep in reversed(self.reports) if stage == name), None)

    def state_dict(self) -> dict:
        """What a resumed fit needs (tensors, numbers, strings and the report classes): the input
        database is given again and checked by its fingerprint, so only what the stages changed is kept."""
        estimate = None if self.estimate is None else dataclasses.replace(self.estimate, validator=None)
        return {"permutation": self.permutation, "estimate": estimate, "labels_changed": self.labels_changed,
                "values": None if self.data is None else self.data.values,
                "scans": None if self.scans is None else self.scans.state_dict(),
                "evidence": {slot_key(s): v for s, v in self.evidence.items()},
                "corrected": {slot_key(s): v for s, v in self.corrected.items()},
                "withdrawn": {slot_key(s): v for s, v in self.withdrawn.items()},
                "reports": list(self.reports)}

    @classmethod
    def from_state_dict(cls, state: dict, db: FaceDatabase) -> "FitState":
        """The state :meth:`state_dict` kept, on the input database ``db`` it was made from."""
        corrected = {key_slot(k): v for k, v in state["corrected"].items()}
        if corrected:
            shapes = db.shapes.clone()
            for slot, shape in corrected.items():
                shapes[slot] = shape.to(shapes.dtype)
            db = dataclasses.replace(db, shapes=shapes)
        withdrawn = {key_slot(k): v for k, v in state.get("withdrawn", {}).items()}
        if withdrawn:
            db = withdraw(db, withdrawn)
        permutation = state["permutation"]
        if not torch.equal(permutation, torch.arange(db.num_expressions).expand_as(permutation)):
            db = db.relabelled(permutation)
        out = cls(db, permutation, state["estimate"], labels_changed=state["labels_changed"], corrected=corrected,
                  withdrawn=withdrawn,
                  evidence={key_slot(k): v for k, v in state["evidence"].items()}, reports=list(state["reports"]))
        if state["values"] is not None:
            out.data = DataTensor(state["values"], db.registered, db.corrupt, copy=False)
        if state["scans"] is not None:
            out.scans = ScanState.from_state_dict(state["scans"], db)
        return out


class Stage(Protocol):
    """One step of a fit."""

    name: str

    def run(self, state: FitState) -> FitState: ...
