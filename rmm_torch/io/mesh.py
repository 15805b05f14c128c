"""Mesh files (OFF / OBJ / PLY) through trimesh, vertex order preserved.

Vertex order *is* the correspondence between shapes, so meshes are always loaded with
``process=False`` (no merging, no reordering). trimesh silently triangulates polygons; the
original tool accepts triangles only, so we compare the face count against the file's own
header (OFF, PLY) or face lines (OBJ) and refuse polygon meshes.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from ..errors import DataError

SUPPORTED = (".off", ".obj", ".ply")


def _declared_face_count(path: Path) -> Optional[int]:
    """Number of faces the file declares (None if it does not say)."""
    ext = path.suffix.lower()
    try:
        if ext == ".off":
            with open(path, "r", errors="replace") as fh:
                tokens = []
                for line in fh:
                    line = line.split("#", 1)[0].strip()
                    if not line:
                        continue
                    tokens.extend(line.split())
                    if len(tokens) >= 4:
                        break
            if tokens and tokens[0].upper().endswith("OFF"):
                tokens = tokens[1:]
            return int(tokens[1])
        if ext == ".ply":
            with open(path, "rb") as fh:
                for raw in fh:
                    line = raw.decode("ascii", "replace").strip()
                    m = re.match(r"element\s+face\s+(\d+)", line)
                    if m:
                        return int(m.group(1))
                    if line == "end_header":
                        return 0
        if ext == ".obj":
            with open(path, "r", errors="replace") as fh:
                return sum(1 for line in fh if line.startswith("f "))
    except (OSError, ValueError, IndexError):
        raise DataError(f"{path}: not a readable {ext[1:].upper()} mesh (bad header)") from None
    return None


def _check_polygons_off(path: Path, n_faces: int):
    """OFF face lines start with their arity; refuse anything but 3."""
    with open(path, "r", errors="replace") as fh:
        lines = [ln.split("#", 1)[0].strip() for ln in fh]
    lines = [ln for ln in lines if ln]
    header = lines[0].split()
    start = 1 if header[0].upper().endswith("OFF") and len(header) == 1 else 0
    counts = lines[start].split() if start else header[1:]
    nv = int(counts[0])
    face_lines = lines[start + 1 + nv:start + 1 + nv + n_faces]
    arity = np.array([int(ln.split()[0]) for ln in face_lines]) if face_lines else np.zeros(0, int)
    if (arity != 3).any():
        k = int(np.flatnonzero(arity != 3)[0])
        raise DataError(f"{path}: face {k} has {arity[k]} vertices; only triangle meshes are supported")


def read_mesh(path) -> Tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh.

    Returns:
        vertices [n, 3] float64, faces [F, 3] int64 (0-based), in file order.
    Raises:
        DataError naming the file on any problem (absent, unreadable, polygons, NaN/inf).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in SUPPORTED:
        raise DataError(f"{path}: unsupported mesh format '{ext}' (use one of {', '.join(SUPPORTED)})")
    if not path.is_file():
        raise DataError(f"{path}: file does not exist")
    if path.stat().st_size == 0:
        raise DataError(f"{path}: file is empty")
    declared = _declared_face_count(path)
    try:
        import trimesh

        mesh = trimesh.load(str(path), process=False, force="mesh", maintain_order=True)
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    except DataError:
        raise
    except Exception as exc:  # trimesh raises many types on corrupt files
        raise DataError(f"{path}: not a readable {ext[1:].upper()} mesh ({type(exc).__name__}: {exc})") from None
    if vertices.ndim != 2 or vertices.shape[0] == 0:
        raise DataError(f"{path}: mesh has no vertices")
    if declared is not None and declared != faces.shape[0]:
        if ext == ".off":
            _check_polygons_off(path, declared)
        raise DataError(f"{path}: file declares {declared} faces but {faces.shape[0]} triangles were read "
                        "(polygon faces or a truncated file; only triangle meshes are supported)")
    if not np.isfinite(vertices).all():
        bad = int(np.flatnonzero(~np.isfinite(vertices).all(axis=1))[0])
        raise DataError(f"{path}: vertex {bad} has a NaN or inf coordinate")
    return vertices, faces


def write_mesh(path, vertices, faces) -> None:
    """Write a triangle mesh; OFF with 7 decimals as the original tool does, else via trimesh."""
    path = Path(path)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    ext = path.suffix.lower()
    if ext == ".off":
        with open(path, "w") as fh:
            fh.write(f"OFF\n{len(vertices)} {len(faces)} 0\n")
            np.savetxt(fh, vertices, fmt="%.7f")
            np.savetxt(fh, np.hstack([np.full((len(faces), 1), 3), faces]), fmt="%d")
        return
    if ext not in SUPPORTED:
        raise DataError(f"{path}: unsupported mesh format '{ext}'")
    import trimesh

    trimesh.Trimesh(vertices, faces, process=False).export(str(path))
