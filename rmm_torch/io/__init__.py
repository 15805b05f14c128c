"""Readers and writers: meshes, the original tool's folder layout, CSV manifests and ``.npz``
databases, and :func:`load_database`, which reads any of them (the format registry :data:`READERS`).
The database itself (:class:`rmm_torch.FaceDatabase`) knows none of them."""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Dict, Optional

from ..database import FaceDatabase
from ..errors import DataError
from .atomic import atomic_directory, atomic_write, atomic_write_bytes
from .manifest import load_manifest
from .mesh import read_mesh, write_mesh
from .npz import load_npz, save_npz
from .reference_layout import (load_reference_layout, read_file_collection, read_tlmk, write_file_collection,
                               write_reference_layout, write_shapes)

#: database formats: name -> reader(path, **options) -> FaceDatabase
READERS: Dict[str, Callable[..., FaceDatabase]] = {
    "reference_layout": load_reference_layout,  # a folder with FileCollection.txt (the original tool's)
    "manifest": load_manifest,  # a CSV file, one slot per row
    "npz": load_npz,  # a database written by save_npz
}


def database_format(path) -> str:
    """The format of ``path`` by its kind: a folder is the original tool's layout, ``.csv`` a manifest,
    ``.npz`` a saved database; anything else is a DataError."""
    path = Path(path)
    if path.is_dir():
        return "reference_layout"
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return "manifest"
    if suffix == ".npz":
        return "npz"
    if not path.exists():
        raise DataError(f"{path}: does not exist")
    raise DataError(f"{path}: not a database (a folder in the original layout, a .csv manifest or a .npz)")


def load_database(path, format: Optional[str] = None, **options) -> FaceDatabase:
    """Read a database in any format of :data:`READERS` (``format``: its name; default: by the path,
    :func:`database_format`). ``options`` go to the reader, e.g. ``dtype="float32"`` for the
    original layout, ``landmark_indices=...`` for a manifest."""
    format = format or database_format(path)
    if format not in READERS:
        raise DataError(f"{path}: unknown database format '{format}' (formats: {', '.join(READERS)})")
    return READERS[format](path, **options)


__all__ = ["READERS", "database_format", "load_database", "atomic_directory", "atomic_write", "atomic_write_bytes",
           "load_manifest", "load_npz", "save_npz", "read_mesh", "write_mesh", "load_reference_layout",
           "read_file_collection", "read_tlmk", "write_file_collection", "write_reference_layout", "write_shapes"]
