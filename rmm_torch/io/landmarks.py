"""Landmark files: a scan's landmark positions, and a template's landmark set.

Scan landmarks (:func:`read_scan_landmarks`), in any of:

- ``.tlmk``: the original tool's format (the 13 canonical names);
- ``.npy``: an [L, 3] array in the landmark set's order, NaN rows absent;
- text (any other suffix): one landmark per line, ``name x y z`` (names of the set, any order, any
  subset; a name may hold spaces) or ``x y z`` (the set's order, all of them; ``nan nan nan`` for
  an absent one); ``#`` starts a comment.

A template's landmark set (:func:`read_landmark_set`, :func:`write_landmark_set`): text, one point
per line, ``name vertex`` or ``name v0 v1 v2 b0 b1 b2`` (a triangle's vertices and barycentric
coordinates); or bare vertex ids, whitespace-separated (canonical names for 13 of them).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from ..errors import DataError
from ..landmarks import LANDMARK_NAMES, LandmarkSet
from .atomic import atomic_write_bytes
from .reference_layout import read_tlmk


def _lines(path: Path):
    if not path.is_file():
        raise DataError(f"{path}: landmark file does not exist")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not a readable text file ({exc})") from None
    for k, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if line:
            yield k, line.split()


def read_scan_landmarks(path, landmark_set: Optional[LandmarkSet] = None) -> Tuple[np.ndarray, Optional[Tuple[str, ...]]]:
    """(positions [L, 3] with NaN rows absent, names or None) of a scan's landmark file.

    With named rows (``.tlmk``, ``name x y z``) ``names`` says which points they are, in the
    returned order, and ``landmark_set`` (if given) must hold them all. Unnamed rows (``.npy``,
    ``x y z``) come in ``landmark_set``'s order (names None) and must match its size when it is given.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".tlmk":
        return read_tlmk(path), LANDMARK_NAMES
    if suffix == ".npy":
        if not path.is_file():
            raise DataError(f"{path}: landmark file does not exist")
        try:
            pts = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise DataError(f"{path}: not a .npy array ({exc})") from None
        pts = _checked(pts, path)
        if landmark_set is not None and len(pts) != len(landmark_set):
            raise DataError(f"{path}: {len(pts)} landmarks but the landmark set has {len(landmark_set)} points")
        return pts, None
    names, rows = [], []
    for k, words in _lines(path):
        if len(words) < 3:
            raise DataError(f"{path}:{k}: a landmark line is 'name x y z' or 'x y z', got {len(words)} fields")
        try:
            rows.append([float(w) for w in words[-3:]])
        except ValueError:
            raise DataError(f"{path}:{k}: coordinates must be numbers, got '{' '.join(words[-3:])}'") from None
        names.append(" ".join(words[:-3]) if len(words) > 3 else None)
    if not rows:
        raise DataError(f"{path}: no landmarks")
    if any(n is None for n in names) != all(n is None for n in names):
        raise DataError(f"{path}: every line must be named ('name x y z') or none ('x y z')")
    pts = _checked(np.array(rows), path)
    if names[0] is None:
        if landmark_set is not None and len(pts) != len(landmark_set):
            raise DataError(f"{path}: {len(pts)} unnamed landmarks but the landmark set has {len(landmark_set)} points "
                            "(name them, 'name x y z', to give a subset)")
        return pts, None
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise DataError(f"{path}: landmark {dup[0]} is given twice")
    if landmark_set is not None:
        unknown = [n for n in names if n not in landmark_set.names]
        if unknown:
            raise DataError(f"{path}: landmark {unknown[0]} is not in the landmark set "
                            f"({len(landmark_set)} points: {', '.join(landmark_set.names[:4])}, ...)")
    return pts, tuple(names)


def _checked(pts: np.ndarray, path: Path) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DataError(f"{path}: landmarks must be [L, 3], got {pts.shape}")
    if np.isinf(pts).any():
        raise DataError(f"{path}: a landmark coordinate is infinite")
    partial = np.isnan(pts).any(1) & ~np.isnan(pts).all(1)
    if partial.any():
        raise DataError(f"{path}: landmark row {int(np.flatnonzero(partial)[0])} is partly NaN")
    return pts


def read_landmark_set(path, num_vertices: Optional[int] = None) -> LandmarkSet:
    """A template's landmark set from its text file (the format: module docstring)."""
    path = Path(path)
    entries = list(_lines(path))
    if not entries:
        raise DataError(f"{path}: no landmark points")
    words = [w for _, ws in entries for w in ws]
    try:  # bare vertex ids
        ids = [int(w) for w in words]
        lset = LandmarkSet.from_vertices(ids)
    except ValueError:
        names, tris, bary = [], [], []
        for k, ws in entries:
            try:
                tri, b = [int(w) for w in ws[-6:-3]], [float(w) for w in ws[-3:]]
                if len(ws) < 7 or any("." in w for w in ws[-6:-3]):
                    raise ValueError
                name = ws[:-6]
            except ValueError:
                try:
                    if len(ws) < 2:
                        raise ValueError(f"{len(ws)} field")
                    tri, b, name = [int(ws[-1])] * 3, [1.0, 0.0, 0.0], ws[:-1]
                except ValueError as exc:
                    raise DataError(f"{path}:{k}: a point is 'name vertex' or 'name v0 v1 v2 b0 b1 b2' "
                                    f"({exc})") from None
            names.append(" ".join(name))
            tris.append(tri)
            bary.append(b)
        try:
            lset = LandmarkSet(names, tris, bary)
        except DataError as exc:
            raise DataError(f"{path}: {exc}") from None
    if num_vertices is not None:
        lset.check(num_vertices, str(path))
    return lset


def write_landmark_set(lset: LandmarkSet, path) -> None:
    """Write a landmark set in the text format :func:`read_landmark_set` reads."""
    lines = []
    for name, tri, b in zip(lset.names, lset.triangles.tolist(), lset.barycentric.tolist()):
        lines.append(f"{name} {tri[0]}" if b[0] == 1 else f"{name} {' '.join(map(str, tri))} "
                     f"{' '.join(repr(float(x)) for x in b)}")
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
