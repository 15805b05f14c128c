"""What the scan stage hands on: the used corrupt slots' prepared scans, transforms, fits and E_D."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional

from ..database import FaceDatabase, Slot, key_slot, slot_key
from ..geometry import Similarity
from .alignment import PreparedScan


@dataclass
class ScanState:
    """The used corrupt slots (current labelling): per slot its prepared scan and current model ->
    scan transform, E_D (mm^2, without w_D) of its current shape and its fit's report (fitted slots
    only); ``choice``: the self-validation that chose the scan fit (``scans.fit_method: auto``)."""

    scans: Dict[Slot, PreparedScan] = field(default_factory=dict)
    transforms: Dict[Slot, Similarity] = field(default_factory=dict)
    data_energy: Dict[Slot, float] = field(default_factory=dict)
    fits: Dict[Slot, dict] = field(default_factory=dict)
    choice: Optional[dict] = None

    def state_dict(self) -> dict:
        """Everything but the prepared scans, which are rebuilt from the database's scans."""
        return {"transforms": {slot_key(s): {"s": float(t.s), "R": t.R, "t": t.t} for s, t in self.transforms.items()},
                "data_energy": {slot_key(s): v for s, v in self.data_energy.items()},
                "fits": {slot_key(s): v for s, v in self.fits.items()}, "choice": self.choice}

    @classmethod
    def from_state_dict(cls, state: dict, db: FaceDatabase) -> "ScanState":
        """The state :meth:`state_dict` kept, the used slots' scans prepared again from ``db``."""
        out = cls(choice=state["choice"])
        for key, val in state["transforms"].items():
            slot = key_slot(key)
            out.scans[slot] = PreparedScan(db.scans[slot])
            out.transforms[slot] = Similarity(val["s"], val["R"], val["t"])
        out.data_energy = {key_slot(k): float(x) for k, x in state["data_energy"].items()}
        out.fits = {key_slot(k): v for k, v in state["fits"].items()}
        return out
