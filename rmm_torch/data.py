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
from .settings import check_values, setting

KINDS = ("synthetic", "sfm", "reference_layout")


@dataclass
class DataSettings:
    """Where a run's database comes from (the Hydra ``data`` schema): read from files, or drawn with
    known truth and damaged at given rates."""

    kind: str = setting("synthetic", "synthetic (built-in faces), sfm (drawn from the Surrey Face Model at path) or "
                                     "reference_layout (the original tool's folder at root)", choices=KINDS)
    root: Optional[str] = setting(None, "reference_layout: the database folder")
    collection: str = setting("FileCollection.txt", "reference_layout: the file collection")
    corrupt_collection: Optional[str] = setting("CorrFileCollection.txt", "reference_layout: the corrupt scans' "
                                                                           "collection (empty or null: none)")
    landmarks: Optional[str] = setting("LmksAll_Indices.txt", "reference_layout: the template landmark indices")
    texcoords: Optional[str] = setting("TextureCoordinates.txt", "reference_layout: the template texture coordinates")
    path: Optional[str] = setting(None, "sfm: the Surrey Face Model .npz")
    identities: int = setting(12, "drawn: identities", ge=2)
    expressions: int = setting(6, "drawn: expressions", ge=2)
    missing_rate: float = setting(0.2, "drawn: share of the slots hidden", ge=0.0, le=1.0)
    corrupt_rate: float = setting(0.0, "drawn: share of the slots replaced by simulated scans", ge=0.0, le=1.0)
    permuted_rate: float = setting(0.0, "drawn: share of the identities whose expression labels are permuted",
                                   ge=0.0, le=1.0)
    drifted_rate: float = setting(0.0, "drawn: share of the registered shapes slid over their surface", ge=0.0,
                                  le=1.0)
    drift_mm: float = setting(3.0, "drawn: how far a drifted shape slides at most (mm)", ge=0.0)
    identity_dependence: float = setting(1.0, "drawn: how much expressions depend on the person", ge=0.0)
    performance_noise: float = setting(0.25, "drawn: a per-shape performance term (unpredictable)", ge=0.0)
    spatial_variation: float = setting(0.0, "drawn: > 0 the harder variant, expressions that differ per identity "
                                            "in space (1: the benchmarks' harder sets)", ge=0.0)
    seed: int = setting(0, "drawn: seeds the draw")

    def validate(self) -> None:
        """ValueError naming the first setting that is out of range."""
        check_values(self, "data")

    def rules(self, path: str = "data") -> None:
        """The rules between settings."""
        if self.kind == "reference_layout" and not self.root:
            raise ValueError("data.root must name the database folder for data=reference_layout "
                             "(e.g. data.root=../shared/data/rmm_example)")
        if self.kind == "sfm" and not self.path:
            raise ValueError("data.path must name the Surrey Face Model .npz for data=sfm")
        if self.kind != "reference_layout" and self.missing_rate + self.corrupt_rate >= 1.0:
            raise ValueError(f"data.missing_rate + data.corrupt_rate must be < 1 (some shapes must stay "
                             f"registered), got {self.missing_rate} + {self.corrupt_rate}")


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

