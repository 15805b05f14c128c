"""A whole database (shapes, masks, scans, names) as one ``.npz`` file."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..database import FaceDatabase, Scan
from ..errors import DataError
from ..landmarks import LandmarkSet
from .atomic import atomic_write, read_npz


def save_npz(db: FaceDatabase, path) -> None:
    """Save a database as ``.npz`` (keys: shapes, registered, faces, names, optional landmark_indices,
    texcoords, outer_boundary, inner_boundary, the template landmark set (landmark_names,
    landmark_triangles, landmark_barycentric), and per scan ``scan_{i}_{e}_vertices|faces|landmarks``)."""
    arrays = {"shapes": db.shapes.numpy(), "registered": db.registered.numpy(), "faces": db.faces.numpy(),
              "names": np.array(db.names, dtype=object).astype(str)}
    if db.landmark_indices is not None:
        arrays["landmark_indices"] = db.landmark_indices.numpy()
    if db.texcoords is not None:
        arrays["texcoords"] = db.texcoords.numpy()
    for attr in ("outer_boundary", "inner_boundary"):
        if getattr(db, attr) is not None:
            arrays[attr] = getattr(db, attr).numpy()
    if db.landmarks is not None:
        arrays.update(db.landmarks.to_arrays())
    if db.landmark_names is not None:
        arrays["landmark_index_names"] = np.array(db.landmark_names)
    for (i, e), s in db.scans.items():
        arrays[f"scan_{i}_{e}_vertices"] = s.vertices.numpy()
        if s.faces is not None:
            arrays[f"scan_{i}_{e}_faces"] = s.faces.numpy()
        if s.landmarks is not None:
            arrays[f"scan_{i}_{e}_landmarks"] = s.landmarks.numpy()
    with atomic_write(path) as fh:
        np.savez_compressed(fh, **arrays)


def load_npz(path) -> FaceDatabase:
    """Load a database written by :func:`save_npz`."""
    path = Path(path)
    arr = read_npz(path, ".npz file")
    for key in ("shapes", "registered", "faces"):
        if key not in arr:
            raise DataError(f"{path}: key '{key}' is absent")
    scans = {}
    for k in arr:
        if k.startswith("scan_") and k.endswith("_vertices"):
            _, i, e, _ = k.split("_")
            pre = f"scan_{i}_{e}_"
            scans[(int(i), int(e))] = Scan(arr[k], arr.get(pre + "faces"), arr.get(pre + "landmarks"),
                                           name=f"{path.name}:{pre[:-1]}")
    names = arr["names"].tolist() if "names" in arr else None
    return FaceDatabase(arr["shapes"], arr["registered"], arr["faces"], scans, arr.get("landmark_indices"),
                        arr.get("texcoords"), names, source=str(path), outer_boundary=arr.get("outer_boundary"),
                        inner_boundary=arr.get("inner_boundary"), landmarks=LandmarkSet.from_arrays(arr),
                        landmark_names=(tuple(str(n) for n in arr["landmark_index_names"].tolist())
                                        if "landmark_index_names" in arr else None))
