"""Where a run's database comes from: :class:`DataSettings` (also the Hydra ``data`` schema) and
:func:`load_data`.

Kinds: ``synthetic`` (built-in faces, no files), ``sfm`` (databases drawn from the Surrey Face
Model at ``path``), both with known truth; ``reference_layout`` (the original tool's folder at
``root``; no truth).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from .database import FaceDatabase
from .io.reference_layout import load_reference_layout

KINDS = ("synthetic", "sfm", "reference_layout")


@dataclass
class DataSettings:
    """Attributes:
        kind: ``synthetic``, ``sfm`` or ``reference_layout``.
        root, collection, corrupt_collection, landmarks, texcoords: the folder of a
            ``reference_layout`` database and its file names (empty or null: not read).
        path: the Surrey Face Model ``.npz`` for ``sfm``.
        identities, expressions: size of a drawn database.
        missing_rate, corrupt_rate: shares of the slots hidden / replaced by simulated scans.
        permuted_rate: share of the identities whose expression labels are permuted.
        drifted_rate, drift_mm: share of the registered shapes slid over their surface, and by how much.
        identity_dependence, performance_noise: how expressions depend on the person, and a
            per-shape performance term (:func:`rmm_torch.synthetic.draw_tensor`).
        spatial_variation: > 0 draws the harder variant, expressions that differ per identity in
            space, out of the blendshapes' span (1.0: the benchmarks' harder sets).
        seed: seeds the draw.
    """

    kind: str = "synthetic"
    root: Optional[str] = None
    collection: str = "FileCollection.txt"
    corrupt_collection: Optional[str] = "CorrFileCollection.txt"
    landmarks: Optional[str] = "LmksAll_Indices.txt"
    texcoords: Optional[str] = "TextureCoordinates.txt"
    path: Optional[str] = None
    identities: int = 12
    expressions: int = 6
    missing_rate: float = 0.2
    corrupt_rate: float = 0.0
    permuted_rate: float = 0.0
    drifted_rate: float = 0.0
    drift_mm: float = 3.0
    identity_dependence: float = 1.0
    performance_noise: float = 0.25
    spatial_variation: float = 0.0
    seed: int = 0

    def validate(self) -> None:
        """Raise ValueError naming the first setting that is out of range."""
        if self.kind not in KINDS:
            raise ValueError(f"data.kind must be one of {KINDS}, got '{self.kind}'")
        if self.kind == "reference_layout":
            if not self.root:
                raise ValueError("data.root must name the database folder for data=reference_layout "
                                 "(e.g. data.root=../shared/data/rmm_example)")
            return
        if self.kind == "sfm" and not self.path:
            raise ValueError("data.path must name the Surrey Face Model .npz for data=sfm")
        if self.identities < 2 or self.expressions < 2:
            raise ValueError(f"data.identities and data.expressions must be >= 2, got {self.identities} and "
                             f"{self.expressions}")
        for name in ("missing_rate", "corrupt_rate", "permuted_rate", "drifted_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"data.{name} must lie in [0, 1], got {value}")
        if self.missing_rate + self.corrupt_rate >= 1.0:
            raise ValueError(f"data.missing_rate + data.corrupt_rate must be < 1 (some shapes must stay "
                             f"registered), got {self.missing_rate} + {self.corrupt_rate}")
        if min(self.drift_mm, self.performance_noise, self.identity_dependence, self.spatial_variation) < 0:
            raise ValueError("data.drift_mm, data.performance_noise, data.identity_dependence and "
                             "data.spatial_variation must be >= 0")


@dataclass
class LoadedData:
    """A database and, for drawn ones, its truth: ``truth`` [d2, d3, n, 3] in the database's
    labelling and ``true_permutation`` [d2, d3] (slot (i, e) holds true expression
    ``true_permutation[i, e]``)."""

    database: FaceDatabase
    truth: Optional[torch.Tensor] = None
    true_permutation: Optional[torch.Tensor] = None


def load_data(settings: DataSettings, dtype: str = "float64") -> LoadedData:
    """Read or draw the database ``settings`` describe (validated first), shapes in ``dtype``."""
    settings.validate()
    if settings.kind == "reference_layout":
        db = load_reference_layout(settings.root, settings.collection, settings.corrupt_collection or None,
                                   settings.landmarks or None, settings.texcoords or None, dtype=dtype)
        return LoadedData(db)
    from .synthetic import builtin_face_model, load_sfm, make_database

    source = builtin_face_model() if settings.kind == "synthetic" else load_sfm(settings.path)
    syn = make_database(source, settings.identities, settings.expressions, missing_rate=settings.missing_rate,
                        seed=settings.seed, identity_dependence=settings.identity_dependence,
                        performance_noise=settings.performance_noise, permuted_rate=settings.permuted_rate,
                        corrupt_rate=settings.corrupt_rate, drifted_rate=settings.drifted_rate,
                        drift_mm=settings.drift_mm, spatial_variation=settings.spatial_variation)
    db = syn.database.to(torch.float32 if dtype == "float32" else torch.float64)
    return LoadedData(db, syn.truth, syn.true_permutation)

