"""Databases outside the original layout: a CSV manifest.

Manifest (CSV with a header row; paths relative to the manifest's folder)::

    identity,expression,shape,scan,landmarks
    alice,neutral,alice_neutral.obj,,
    alice,smile,,alice_smile_scan.ply,alice_smile.tlmk
    bob,neutral,bob_neutral.obj,,

* ``identity`` / ``expression``: labels; grid order is order of first appearance.
* ``shape``: a registered mesh (OFF/OBJ/PLY, template vertex order); or empty.
* ``scan`` + ``landmarks``: a corrupt slot's scan and its landmarks (``.tlmk``, or a text file of
  L rows ``x y z`` with ``nan nan nan`` for absent ones). Grid cells not listed are missing.

Template landmark indices and texture coordinates are passed as file paths.
"""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch

from ..database import FaceDatabase, Scan
from ..errors import DataError
from .mesh import read_mesh
from .reference_layout import read_index_file, read_texcoords, read_tlmk


def _read_landmark_points(path: Path) -> np.ndarray:
    if path.suffix.lower() == ".tlmk":
        return read_tlmk(path)
    if not path.is_file():
        raise DataError(f"{path}: landmark file does not exist")
    try:
        pts = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DataError(f"{path}: landmarks must be rows of 'x y z' ({exc})") from None
    if pts.shape[1] != 3:
        raise DataError(f"{path}: landmarks must be rows of 'x y z', got {pts.shape[1]} columns")
    return pts


def _cells(path: Path, rows: List[dict]) -> Tuple[List[str], List[str], Dict[Tuple[int, int], Tuple[int, dict]]]:
    """(identity names, expression names in first-seen order, {slot: (line number, row)})."""
    need = {"identity", "expression", "shape"}
    if not rows or not need.issubset(rows[0].keys()):
        raise DataError(f"{path}: needs a header with columns identity, expression, shape[, scan, landmarks]")
    ids = list(dict.fromkeys(r["identity"] for r in rows))
    exps = list(dict.fromkeys(r["expression"] for r in rows))
    cells = {}
    for k, r in enumerate(rows, start=2):
        key = (ids.index(r["identity"]), exps.index(r["expression"]))
        if key in cells:
            raise DataError(f"{path}:{k}: ({r['identity']}, {r['expression']}) is listed twice")
        cells[key] = (k, r)
    return ids, exps, cells


def load_manifest(path, landmark_indices: Optional[str] = None, texcoords: Optional[str] = None) -> FaceDatabase:
    """Read a database from a CSV manifest (see module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: manifest does not exist")
    root = path.parent
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    ids, exps, cells = _cells(path, rows)
    d2, d3 = len(ids), len(exps)
    names = [[f"{ids[i]}_{exps[e]}.off" for e in range(d3)] for i in range(d2)]
    vertices, scans = {}, {}
    faces = template_from = None
    for (i, e), (k, r) in cells.items():
        shape, scan = (r.get("shape") or "").strip(), (r.get("scan") or "").strip()
        if shape and scan:
            raise DataError(f"{path}:{k}: a slot is either registered (shape) or corrupt (scan), not both")
        if shape:
            v, f = read_mesh(root / shape)
            names[i][e] = Path(shape).name
            if faces is None:
                faces, template_from, n = f, shape, v.shape[0]
            elif v.shape[0] != n:
                raise DataError(f"{root / shape}: {v.shape[0]} vertices but the template ({template_from}) has {n}")
            elif not np.array_equal(f, faces):
                raise DataError(f"{root / shape}: face list differs from the template ({template_from})")
            vertices[(i, e)] = v
        elif scan:
            lm = (r.get("landmarks") or "").strip()
            if not lm:
                raise DataError(f"{path}:{k}: scan '{scan}' needs a landmarks file")
            sv, sf = read_mesh(root / scan)
            scans[(i, e)] = Scan(sv, sf, _read_landmark_points(root / lm), name=scan)
            names[i][e] = Path(scan).stem + ".off"
    if faces is None:
        raise DataError(f"{path}: no registered shape is listed")
    shapes = np.full((d2, d3, n, 3), np.nan)
    registered = np.zeros((d2, d3), dtype=bool)
    for (i, e), v in vertices.items():
        shapes[i, e], registered[i, e] = v, True
    lmk = None if landmark_indices is None else read_index_file(Path(landmark_indices))
    tex = None if texcoords is None else read_texcoords(Path(texcoords), n)
    return FaceDatabase(torch.from_numpy(shapes), torch.from_numpy(registered), torch.from_numpy(faces), scans,
                        None if lmk is None else torch.from_numpy(lmk), None if tex is None else torch.from_numpy(tex),
                        names, source=str(path))
