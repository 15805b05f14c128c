"""The original RMM tool's folder format (rmm-spec section 1.3).

* ``FileCollection.txt``: ``#expressions #identities`` then d2*d3 file names, expression-major
  (``Id_1_Exp1 ... Id_I_Exp1, Id_1_Exp2, ...``); ``#`` starts a comment; listed files that do not
  exist are *missing* shapes.
* ``CorrFileCollection.txt``: triples ``geometryName scanFile landmarkFile`` for corrupt slots.
* ``.tlmk``: header line, ``K landmarks:``, then K pairs of (name line, ``x y z`` line) using the
  13 canonical names of :data:`rmm_torch.database.LANDMARK_NAMES`; absent names become NaN rows.
* ``LmksAll_Indices.txt``: 0-based template vertex ids of the 13 landmarks, canonical order.
* ``TextureCoordinates.txt``: n lines ``u v`` in template vertex order.
* ``OuterBoundaryIndices.txt`` / ``InnerBoundaryIndices.txt``: 0-based template vertex ids of the
  outer boundary and of the mouth (optional; used by vertex-correspondence optimisation).
"""
from __future__ import annotations

import logging
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from .. import progress
from ..database import FaceDatabase, Scan
from ..landmarks import LANDMARK_NAMES
from ..errors import DataError
from .atomic import atomic_directory
from .mesh import read_mesh, write_mesh

log = logging.getLogger(__name__)


def _tokens(path: Path) -> List[str]:
    """Whitespace tokens of a text file with ``#`` comments removed (CRLF tolerant)."""
    if not path.is_file():
        raise DataError(f"{path}: file does not exist")
    try:
        text = path.read_text(errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not a readable text file ({exc})") from None
    out: List[str] = []
    for line in text.splitlines():
        out.extend(line.split("#", 1)[0].split())
    return out


def read_file_collection(path) -> Tuple[int, int, List[str]]:
    """Returns (d2 identities, d3 expressions, names in file order (expression-major))."""
    path = Path(path)
    tok = _tokens(path)
    try:
        d3, d2 = int(tok[0]), int(tok[1])
    except (IndexError, ValueError):
        raise DataError(f"{path}: must start with '#expressions #identities' as two integers") from None
    if d2 < 1 or d3 < 1:
        raise DataError(f"{path}: {d3} expressions x {d2} identities is not a grid")
    names = tok[2:]
    if len(names) != d2 * d3:
        raise DataError(f"{path}: {d3} expressions x {d2} identities need {d2 * d3} file names, found {len(names)}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise DataError(f"{path}: file names listed more than once: {dup}")
    return d2, d3, names


def _numbers(path: Path, parse, dtype, what: str) -> np.ndarray:
    """The file's tokens parsed by ``parse`` into a flat array; else a DataError saying it ``what``."""
    try:
        return np.array([parse(t) for t in _tokens(path)], dtype=dtype)
    except ValueError:
        raise DataError(f"{path}: {what}") from None


def read_index_file(path) -> np.ndarray:
    path = Path(path)
    idx = _numbers(path, int, np.int64, "must contain whitespace-separated non-negative integers")
    if (idx < 0).any():
        raise DataError(f"{path}: negative vertex index {int(idx[idx < 0][0])}")
    return idx


def read_texcoords(path, n: int) -> np.ndarray:
    path = Path(path)
    vals = _numbers(path, float, np.float64, "must contain numbers 'u v' per line")
    if vals.size != 2 * n:
        raise DataError(f"{path}: {vals.size} numbers for {n} vertices (need 2 per vertex)")
    return vals.reshape(n, 2)


def read_tlmk(path) -> np.ndarray:
    """Read a ``.tlmk`` file into [13, 3] with NaN rows for absent landmarks."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: landmark file does not exist")
    try:
        lines = [ln.strip() for ln in path.read_text().splitlines()]
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not a readable text file ({exc})") from None
    lines = [ln for ln in lines if ln]
    if len(lines) < 2 or not lines[1].lower().endswith("landmarks:"):
        raise DataError(f"{path}: line 2 must read 'K landmarks:'")
    try:
        k = int(lines[1].split()[0])
    except ValueError:
        raise DataError(f"{path}: line 2 must read 'K landmarks:'") from None
    body = lines[2:]
    if len(body) != 2 * k:
        raise DataError(f"{path}: declares {k} landmarks but has {len(body)} lines after the header (need {2 * k})")
    out = np.full((len(LANDMARK_NAMES), 3), np.nan)
    for j in range(k):
        name, coords = body[2 * j], body[2 * j + 1]
        if name not in LANDMARK_NAMES:
            raise DataError(f"{path}: unknown landmark name '{name}' (known: {', '.join(LANDMARK_NAMES)})")
        slot = LANDMARK_NAMES.index(name)
        if np.isfinite(out[slot]).all():
            raise DataError(f"{path}: landmark '{name}' is given twice")
        try:
            xyz = np.array([float(v) for v in coords.split()])
        except ValueError:
            xyz = np.zeros(0)
        if xyz.shape != (3,) or not np.isfinite(xyz).all():
            raise DataError(f"{path}: landmark '{name}' needs three finite coordinates, got '{coords}'")
        out[slot] = xyz
    return out


def read_corrupt_collection(path) -> List[Tuple[str, str, str]]:
    path = Path(path)
    tok = _tokens(path)
    if len(tok) % 3:
        raise DataError(f"{path}: expects triples 'geometryName scanFile landmarkFile', found {len(tok)} names")
    return [tuple(tok[k:k + 3]) for k in range(0, len(tok), 3)]


def load_reference_layout(folder, collection: str = "FileCollection.txt",
                          corrupt_collection: Optional[str] = "CorrFileCollection.txt",
                          landmarks: Optional[str] = "LmksAll_Indices.txt",
                          texcoords: Optional[str] = "TextureCoordinates.txt",
                          outer_boundary: Optional[str] = "OuterBoundaryIndices.txt",
                          inner_boundary: Optional[str] = "InnerBoundaryIndices.txt",
                          dtype: str = "float64", threads: Optional[int] = None) -> FaceDatabase:
    """Read a database in the original tool's folder layout (see module docstring).

    Optional files (corrupt collection, landmarks, texture coordinates) may be absent; the landmark
    file is required when corrupt scans exist. ``dtype``: the shapes' (``float64`` or ``float32``);
    meshes are read by ``threads`` threads (default min(8, cores)) into the shape tensor.
    """
    if dtype not in ("float64", "float32"):
        raise ValueError(f"dtype must be 'float64' or 'float32', got '{dtype}'")
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: database folder does not exist")
    d2, d3, flat = read_file_collection(folder / collection)
    names = [[flat[e * d2 + i] for e in range(d3)] for i in range(d2)]
    corr_path = folder / corrupt_collection if corrupt_collection else None
    corrupt_slots = _corrupt_slots(corr_path, collection, flat, d2) if corr_path and corr_path.is_file() else {}
    files = _registered_files(folder, flat, d2, corrupt_slots, corrupt_collection)
    if not files:
        raise DataError(f"{folder / collection}: none of the listed shape files exists")
    shapes, registered, faces = _read_registered(files, d2, d3, np.float32 if dtype == "float32" else np.float64,
                                                 threads)
    n = shapes.shape[2]
    lmk_idx = None
    if landmarks and (folder / landmarks).is_file():
        lmk_idx = _indices(folder / landmarks, n)
    scans = {}
    for (i, e), (scan_file, lmk_file) in corrupt_slots.items():
        if lmk_idx is None:
            raise DataError(f"{corr_path}: corrupt scans need the template landmark file "
                            f"'{landmarks}' in {folder}, which is absent")
        if lmk_idx.size != len(LANDMARK_NAMES):
            raise DataError(f"{folder / landmarks}: {lmk_idx.size} indices, but .tlmk scans need "
                            f"{len(LANDMARK_NAMES)} (one per canonical landmark)")
        sv, sf = read_mesh(folder / scan_file)
        scans[(i, e)] = Scan(sv, sf, read_tlmk(folder / lmk_file), name=scan_file)
    tex = None
    if texcoords and (folder / texcoords).is_file():
        tex = torch.from_numpy(read_texcoords(folder / texcoords, n))
    boundaries = {attr: torch.from_numpy(_indices(folder / file, n))
                  for attr, file in (("outer_boundary", outer_boundary), ("inner_boundary", inner_boundary))
                  if file and (folder / file).is_file()}
    return FaceDatabase(torch.from_numpy(shapes), torch.from_numpy(registered), torch.from_numpy(faces),
                        scans, None if lmk_idx is None else torch.from_numpy(lmk_idx), tex, names,
                        source=str(folder), **boundaries)


def _indices(path: Path, n: int) -> np.ndarray:
    """A vertex index file, every index checked against the n template vertices."""
    idx = read_index_file(path)
    if idx.size and (idx >= n).any():
        raise DataError(f"{path}: vertex index {int(idx.max())} is outside 0..{n - 1}")
    return idx


def _corrupt_slots(corr_path: Path, collection: str, flat: List[str],
                   d2: int) -> Dict[Tuple[int, int], Tuple[str, str]]:
    """{(identity, expression): (scan file, landmark file)} of the corrupt collection's entries."""
    corrupt_slots = {}
    for geom, scan_file, lmk_file in read_corrupt_collection(corr_path):
        if geom not in flat:
            raise DataError(f"{corr_path}: '{geom}' is not a name in {collection}")
        s = flat.index(geom)
        if (s % d2, s // d2) in corrupt_slots:
            raise DataError(f"{corr_path}: '{geom}' is listed twice")
        corrupt_slots[(s % d2, s // d2)] = (scan_file, lmk_file)
    return corrupt_slots


def _registered_files(folder: Path, flat: List[str], d2: int, corrupt_slots, corrupt_collection) -> list:
    """[(slot, path)] of every registered file on disk, in file order."""
    files = []
    for s, name in enumerate(flat):
        i, e = s % d2, s // d2
        path = folder / name
        if (i, e) in corrupt_slots:
            if path.exists():
                log.warning("%s: listed in %s as corrupt; the registered file is ignored", path, corrupt_collection)
            continue
        if not path.exists():
            log.info("%s: not on disk, treated as a missing shape", path)
            continue
        files.append(((i, e), path))
    return files


def _read_registered(files, d2: int, d3: int, np_dtype, threads: Optional[int]):
    """(shapes [d2, d3, n, 3], registered [d2, d3], faces [F, 3]) read by threads, the first file the template."""
    template = files[0][1]
    first, faces = read_mesh(template)
    n = first.shape[0]
    shapes = np.full((d2, d3, n, 3), np.nan, dtype=np_dtype)  # read straight into the database tensor
    registered = np.zeros((d2, d3), dtype=bool)

    def read_into(item) -> None:
        (i, e), path = item
        v, f = (first, faces) if path == template else read_mesh(path)
        if v.shape[0] != n:
            raise DataError(f"{path}: {v.shape[0]} vertices but the template ({template.name}) has {n}")
        if f.shape != faces.shape or not np.array_equal(f, faces):
            raise DataError(f"{path}: face list differs from the template ({template.name}); "
                            "all registered shapes must share one triangulation")
        shapes[i, e] = v
        registered[i, e] = True

    workers = threads or min(8, os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        # results in file order, so the first bad file in the collection is the one reported
        for _ in progress.bar(pool.map(read_into, files), total=len(files), desc="reading shapes", unit="file"):
            pass
    return shapes, registered, faces


def write_file_collection(path, names: Sequence[Sequence[str]], permutation=None) -> None:
    """Write ``FileCollection.txt``; line (e, i) names input slot (i, permutation[i, e])."""
    d2, d3 = len(names), len(names[0])
    perm = np.tile(np.arange(d3), (d2, 1)) if permutation is None else np.asarray(permutation)
    lines = [f"{d3} #Expressions", f"{d2} #Identities"]
    for e in range(d3):
        for i in range(d2):
            lines.append(names[i][int(perm[i, e])])
    Path(path).write_text("\n".join(lines) + "\n")


def write_shapes(folder, shapes, faces, names, permutation=None) -> None:
    """Write every slot as a mesh under its input file name (into an existing folder).

    ``shapes[i, e]`` is the shape of input slot ``(i, permutation[i, e])`` and is written to that
    slot's name, so relabelling shows in the file collection only (as in the original tool).
    """
    folder = Path(folder)
    shapes = shapes.detach().cpu().numpy() if torch.is_tensor(shapes) else np.asarray(shapes)
    faces = faces.cpu().numpy() if torch.is_tensor(faces) else np.asarray(faces)
    d2, d3 = shapes.shape[:2]
    perm = np.tile(np.arange(d3), (d2, 1)) if permutation is None else np.asarray(permutation)
    slots = [(i, e) for i in range(d2) for e in range(d3)]
    for i, e in progress.bar(slots, desc="writing shapes", unit="file"):
        write_mesh(folder / names[i][int(perm[i, e])], shapes[i, e], faces)


def write_reference_layout(folder, shapes, faces, names, permutation=None) -> None:
    """Write a result as a folder in the original layout, atomically (all or nothing)."""
    with atomic_directory(folder) as tmp:
        write_shapes(tmp, shapes, faces, names, permutation)
        write_file_collection(tmp / "FileCollection.txt", names, permutation)
