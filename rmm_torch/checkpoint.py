"""Checkpoints of a fit: written atomically between stages and after every outer iteration of the
shape-wise pass, read to resume a killed run with exactly the result of an uninterrupted one.

A checkpoint holds the stage to run next, the fit's state (:meth:`rmm_torch.pipeline.FitState.state_dict`:
the data tensor, the labelling, the estimator, the scans' transforms and fits, the corrected
registered shapes, the stages' reports), within the shape-wise pass the pass's own state
(:class:`rmm_torch.shapewise.ShapeWisePass`: the Gram cache's inner products bit for bit, so the
resumed run does not re-accumulate them differently, E_R's references, with vertex correspondence
each registered shape's parameters, pose and spline expansion, the shape-order generator, the
history), and the settings and a fingerprint of the database, which must match on resume. Only
tensors, numbers, strings and the report classes are unpickled (``torch.load(weights_only=True)``
with :data:`SAFE_CLASSES`).
"""
from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import torch

from .completion.estimate import Estimate
from .completion.estimators import Estimator
from .completion.stage import EstimateReport
from .completion.validation import ValidationReport
from .correspondence.stage import CorrespondenceReport
from .errors import DataError
from .io.atomic import atomic_write
from .relabel.passes import IdentityChange, PassReport
from .relabel.stage import RelabelReport
from .scans.stage import ScanReport
from .shapewise import ShapeWiseReport

FORMAT_VERSION = 3
#: settings (dotted paths of RMMConfig) that may differ between the killed run and its resumption
RESUMABLE = ("outer_iterations", "device", "runtime.checkpoint", "runtime.threads", "runtime.progress")


def database_fingerprint(db) -> str:
    """sha256 of what the result depends on: sizes, masks, registered shapes, scans, landmarks,
    texture coordinates and boundaries."""
    h = hashlib.sha256()
    h.update(repr(tuple(db.shapes.shape)).encode())
    h.update(db.registered.numpy().tobytes())
    for i, e in db.registered.nonzero().tolist():  # slot by slot (the same digest as all at once): no copy of the data
        h.update(db.shapes[i, e].double().contiguous().numpy().tobytes())
    h.update(db.faces.numpy().tobytes())
    for (i, e), scan in sorted(db.scans.items()):
        h.update(f"{i},{e},{scan.name}".encode())
        h.update(scan.vertices.double().contiguous().numpy().tobytes())
    for extra in (db.landmark_indices, db.texcoords, db.outer_boundary, db.inner_boundary):
        if extra is not None:
            h.update(extra.contiguous().numpy().tobytes())
    if db.landmarks is not None:  # last: a database without them keeps the digest it had before them
        h.update(repr(db.landmarks.names).encode())
        h.update(db.landmarks.triangles.numpy().tobytes())
        h.update(db.landmarks.barycentric.numpy().tobytes())
    return h.hexdigest()


def _flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = list(value) if isinstance(value, tuple) else value
    return out


def settings_of(config) -> dict:
    """The settings that must match on resume, as {dotted path: value}."""
    return {k: v for k, v in _flat(dataclasses.asdict(config)).items() if k not in RESUMABLE}


#: the classes a checkpoint may hold besides tensors and builtins: the stages' reports and what they contain
SAFE_CLASSES = [Estimate, Estimator, EstimateReport, ValidationReport, CorrespondenceReport, IdentityChange, PassReport,
                RelabelReport, ScanReport, ShapeWiseReport]


def save(path, state: dict) -> None:
    """Write ``state`` atomically (a killed write leaves the previous checkpoint intact)."""
    with atomic_write(path) as fh:
        torch.save({"format_version": FORMAT_VERSION, **state}, fh)


def load(path, config, fingerprint: str, source: str) -> dict:
    """Read a checkpoint and check that it belongs to the database with ``fingerprint``
    (:func:`database_fingerprint`; ``source`` names it in messages) and to these settings."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no checkpoint to resume from")
    try:
        with torch.serialization.safe_globals(SAFE_CLASSES):
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, not a torch file, or foreign objects inside
        raise DataError(f"{path}: not a readable rmm_torch checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or state.get("format_version") != FORMAT_VERSION:
        raise DataError(f"{path}: not an rmm_torch checkpoint of format version {FORMAT_VERSION}")
    if state.get("fingerprint") != fingerprint:
        raise DataError(f"{path}: the checkpoint was written for a different database than {source}")
    saved, now = state.get("settings", {}), settings_of(config)
    diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
    if diff:
        raise DataError(f"{path}: the checkpoint was written with other settings ({', '.join(diff)})")
    return state
