"""Checkpoints of the shape-wise pass: written atomically after every outer iteration, read to
resume a killed run with exactly the result of an uninterrupted one.

A checkpoint holds only tensors, numbers and strings (``torch.load(weights_only=True)`` reads it):
the shape-wise pass's ``state_dict`` (:class:`rmm_torch.stages.shapewise.ShapeWisePass`: the Gram
cache's inner products bit for bit, so the resumed run does not re-accumulate them differently, the
data tensor, the corrupt slots' transforms, with vertex correspondence each registered shape's
parameters, pose and spline expansion, the shape-order generator, the history),
plus the settings and a fingerprint of the database, which must match on resume.
"""
from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import torch

from .errors import DataError
from .io.atomic import atomic_write

FORMAT_VERSION = 2
#: settings (dotted paths of RMMConfig) that may differ between the killed run and its resumption
RESUMABLE = ("outer_iterations", "device", "runtime.checkpoint", "runtime.threads")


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
