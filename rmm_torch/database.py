"""The face database: a (identity x expression) grid of registered shapes, scans and holes.

A slot ``(i, e)`` holds identity ``i`` in expression ``e``. It is either

* **registered**: ``shapes[i, e]`` is a mesh in full vertex correspondence with the template;
* **corrupt**: only an unregistered scan (``scans[(i, e)]``) exists;
* **missing**: nothing exists.

Values of ``shapes`` in unregistered slots are never read by any algorithm. Readers and writers of
the file formats are in :mod:`rmm_torch.io` (:func:`rmm_torch.io.load_database`).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from .errors import DataError
from .landmarks import LandmarkSet, as_landmark_set

log = logging.getLogger(__name__)

Slot = Tuple[int, int]


def slot_key(slot: Slot) -> str:
    """``"i,e"``: a slot as a string key (checkpoints keep dicts by it)."""
    return f"{slot[0]},{slot[1]}"


def key_slot(key: str) -> Slot:
    """The slot of a :func:`slot_key`."""
    i, e = key.split(",")
    return int(i), int(e)



def _as_tensor(value, dtype, what: str) -> torch.Tensor:
    try:
        if isinstance(value, torch.Tensor):  # no copy through numpy (and none at all if dtype matches)
            return value.to(dtype)
        return torch.as_tensor(np.asarray(value), dtype=dtype)
    except Exception as exc:  # numpy/torch conversion errors are opaque
        raise DataError(f"{what}: cannot be read as a {dtype} array ({exc})") from None


def _shape_dtype(value) -> torch.dtype:
    """float32 shapes stay float32 (half the memory of a large database); everything else is float64."""
    dtype = getattr(value, "dtype", None)
    return torch.float32 if dtype in (torch.float32, np.float32) else torch.float64


@dataclass
class Scan:
    """An unregistered scan of a corrupt slot.

    Args:
        vertices: [m, 3] scan points (mm).
        faces: [k, 3] triangles or ``None`` (a point cloud; normals then come from neighbours).
        landmarks: [L, 3] landmark positions matching ``FaceDatabase.landmark_indices``;
            NaN rows mark absent landmarks.
        name: file name, used in messages.
    """

    vertices: torch.Tensor
    faces: Optional[torch.Tensor] = None
    landmarks: Optional[torch.Tensor] = None
    name: str = "scan"

    def __post_init__(self):
        self.vertices = _as_tensor(self.vertices, torch.float64, f"scan {self.name}: vertices")
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise DataError(f"scan {self.name}: vertices must be [m, 3], got {tuple(self.vertices.shape)}")
        if self.vertices.shape[0] == 0:
            raise DataError(f"scan {self.name}: the scan has no vertices")
        if not torch.isfinite(self.vertices).all():
            raise DataError(f"scan {self.name}: vertices contain NaN or inf")
        if self.faces is not None:
            self.faces = _as_tensor(self.faces, torch.long, f"scan {self.name}: faces")
            if self.faces.ndim != 2 or self.faces.shape[1] != 3:
                raise DataError(f"scan {self.name}: faces must be triangles [k, 3], got {tuple(self.faces.shape)}")
            if self.faces.numel() and (self.faces.min() < 0 or self.faces.max() >= self.vertices.shape[0]):
                raise DataError(f"scan {self.name}: a face index is outside 0..{self.vertices.shape[0] - 1}")
        if self.landmarks is not None:
            self.landmarks = _as_tensor(self.landmarks, torch.float64, f"scan {self.name}: landmarks")
            if self.landmarks.ndim != 2 or self.landmarks.shape[1] != 3:
                raise DataError(f"scan {self.name}: landmarks must be [L, 3], got {tuple(self.landmarks.shape)}")

    @property
    def present_landmarks(self) -> torch.Tensor:
        """bool [L]: landmarks given (not NaN)."""
        if self.landmarks is None:
            return torch.zeros(0, dtype=torch.bool)
        return torch.isfinite(self.landmarks).all(dim=1)


@dataclass
class FaceDatabase:
    """Shapes of d2 identities in d3 expressions, n vertices each (mm).

    Args:
        shapes: [d2, d3, n, 3] float64 or float32 (kept as given, so a large database is not
            copied to double; any other dtype becomes float64); only registered slots are meaningful.
        registered: bool [d2, d3].
        faces: long [F, 3] template triangles.
        scans: {(i, e): Scan} for corrupt slots.
        landmark_indices: long [L] template vertex ids (optional).
        texcoords: [n, 2] texture coordinates of the template (optional).
        names: d2 x d3 nested list of file names (default ``Id_{i+1}_Exp{e+1}.off``).
        source: where the database came from, used in messages.
        outer_boundary, inner_boundary: long template vertex ids of the outer boundary and of the
            holes (mouth), used by vertex-correspondence optimisation (optional; derived from the
            mesh topology when absent).
        landmarks: further named points on the template (a :class:`rmm_torch.landmarks.LandmarkSet`,
            e.g. iBUG-68) that the learned model carries for fitting new scans (optional).
        landmark_names: the names of ``landmark_indices``' points (default: the canonical 13 for
            13 of them). ``landmark_indices`` may also be a LandmarkSet of template vertices, which
            gives both.
    """

    shapes: torch.Tensor
    registered: torch.Tensor
    faces: torch.Tensor
    scans: Dict[Slot, Scan] = field(default_factory=dict)
    landmark_indices: Optional[torch.Tensor] = None
    texcoords: Optional[torch.Tensor] = None
    names: Optional[List[List[str]]] = None
    source: str = "database"
    outer_boundary: Optional[torch.Tensor] = None
    inner_boundary: Optional[torch.Tensor] = None
    landmarks: Optional[LandmarkSet] = None
    landmark_names: Optional[Tuple[str, ...]] = None

    def __post_init__(self):
        src = self.source
        # contiguous, so that every stage reads slot rows as views [d2 * d3, 3n] without a copy
        self.shapes = _as_tensor(self.shapes, _shape_dtype(self.shapes), f"{src}: shapes").contiguous()
        if self.shapes.ndim != 4 or self.shapes.shape[3] != 3:
            raise DataError(f"{src}: shapes must be [identities, expressions, vertices, 3], got {tuple(self.shapes.shape)}")
        d2, d3, n, _ = self.shapes.shape
        if d2 < 1 or d3 < 1 or n < 3:
            raise DataError(f"{src}: empty database (shape {tuple(self.shapes.shape)})")
        self.registered = _as_tensor(self.registered, torch.bool, f"{src}: registered")
        if tuple(self.registered.shape) != (d2, d3):
            raise DataError(f"{src}: registered mask must be [{d2}, {d3}], got {tuple(self.registered.shape)}")
        self._check_names(d2, d3)
        self.faces = _as_tensor(self.faces, torch.long, f"{src}: faces")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise DataError(f"{src}: template faces must be triangles [F, 3], got {tuple(self.faces.shape)}")
        if self.faces.numel() and (self.faces.min() < 0 or self.faces.max() >= n):
            raise DataError(f"{src}: a template face index is outside 0..{n - 1}")
        for i, e in self.registered.nonzero().tolist():
            if not torch.isfinite(self.shapes[i, e]).all():
                raise DataError(f"{self.names[i][e]}: registered shape contains NaN or inf coordinates")
        self._check_scans(d2, d3, n)
        if self.texcoords is not None:
            self.texcoords = _as_tensor(self.texcoords, torch.float64, f"{src}: texcoords")
            if tuple(self.texcoords.shape) != (n, 2):
                raise DataError(f"{src}: texcoords must be [{n}, 2], got {tuple(self.texcoords.shape)}")
            if not torch.isfinite(self.texcoords).all():
                raise DataError(f"{src}: texcoords contain NaN or inf")
        for attr in ("outer_boundary", "inner_boundary"):
            value = getattr(self, attr)
            if value is not None:
                value = _as_tensor(value, torch.long, f"{src}: {attr}").reshape(-1)
                bad = (value < 0) | (value >= n)
                if bad.any():
                    raise DataError(f"{src}: {attr} indices {value[bad][:5].tolist()} are outside 0..{n - 1}")
                setattr(self, attr, value)
        self.landmarks = as_landmark_set(self.landmarks, n, f"{src}: landmarks")
        self._check_coverage()
        self._check_units()

    def _check_names(self, d2: int, d3: int) -> None:
        if self.names is None:
            self.names = [[f"Id_{i + 1}_Exp{e + 1}.off" for e in range(d3)] for i in range(d2)]
        if len(self.names) != d2 or any(len(row) != d3 for row in self.names):
            raise DataError(f"{self.source}: names must be a {d2} x {d3} nested list")
        flat = [nm for row in self.names for nm in row]
        dup = sorted({nm for nm in flat if flat.count(nm) > 1})
        if dup:
            raise DataError(f"{self.source}: duplicate slot names {dup}")

    def _check_scans(self, d2: int, d3: int, n: int) -> None:
        """The scans' slots and the template landmarks their landmarks refer to."""
        src = self.source
        for slot, scan in self.scans.items():
            i, e = slot
            if not (0 <= i < d2 and 0 <= e < d3):
                raise DataError(f"{src}: scan slot {slot} is outside the {d2} x {d3} grid")
            if not isinstance(scan, Scan):
                raise DataError(f"{self.names[i][e]}: scan must be a rmm_torch.Scan")
            if self.registered[i, e]:
                raise DataError(f"{self.names[i][e]}: slot is registered and also has a corrupt scan")
        if self.landmark_indices is None:
            return
        if isinstance(self.landmark_indices, LandmarkSet):
            if not self.landmark_indices.is_vertices:
                raise DataError(f"{src}: the scans' landmarks must be template vertices (the scan stage places "
                                "vertices); give points inside triangles as FaceDatabase.landmarks")
            self.landmark_names = self.landmark_indices.names
            self.landmark_indices = self.landmark_indices.vertex_ids
        self.landmark_indices = _as_tensor(self.landmark_indices, torch.long, f"{src}: landmark_indices").reshape(-1)
        bad = (self.landmark_indices < 0) | (self.landmark_indices >= n)
        if bad.any():
            raise DataError(f"{src}: landmark indices {self.landmark_indices[bad].tolist()} are outside 0..{n - 1}")
        if self.landmark_names is not None and len(self.landmark_names) != self.landmark_indices.numel():
            raise DataError(f"{src}: {len(self.landmark_names)} landmark names for {self.landmark_indices.numel()} "
                            "landmark indices")
        for scan in self.scans.values():
            if scan.landmarks is not None and scan.landmarks.shape[0] != self.landmark_indices.numel():
                raise DataError(f"{scan.name}: {scan.landmarks.shape[0]} landmark slots but the template has "
                                f"{self.landmark_indices.numel()} landmark indices")

    @property
    def landmark_set(self) -> Optional[LandmarkSet]:
        """The template points a model learned from this database carries: the scans' landmarks
        (``landmark_indices``, canonical names for 13), then ``landmarks``' other points."""
        own = (None if self.landmark_indices is None
               else LandmarkSet.from_vertices(self.landmark_indices, self.landmark_names))
        if own is None or self.landmarks is None:
            return own if own is not None else self.landmarks
        return own.union(self.landmarks)

    # ------------------------------------------------------------------ derived masks
    @property
    def num_identities(self) -> int:
        return self.shapes.shape[0]

    @property
    def num_expressions(self) -> int:
        return self.shapes.shape[1]

    @property
    def num_vertices(self) -> int:
        return self.shapes.shape[2]

    @property
    def corrupt(self) -> torch.Tensor:
        """bool [d2, d3]: slots with a scan."""
        mask = torch.zeros_like(self.registered)
        for i, e in self.scans:
            mask[i, e] = True
        return mask

    @property
    def missing(self) -> torch.Tensor:
        """bool [d2, d3]: slots with neither a registered shape nor a scan."""
        return ~self.registered & ~self.corrupt

    @property
    def unknown(self) -> torch.Tensor:
        """bool [d2, d3]: slots whose shape is to be estimated (missing or corrupt)."""
        return ~self.registered

    def slot_name(self, i: int, e: int) -> str:
        return self.names[i][e]

    def identity_name(self, i: int) -> str:
        """Identity i named by its slots' file names, e.g. ``Id_3_Exp*``."""
        return _pattern(self.names[i])

    def describe(self) -> str:
        d2, d3, n, _ = self.shapes.shape
        return (f"{d2} identities x {d3} expressions, {n} vertices: {int(self.registered.sum())} registered, "
                f"{int(self.corrupt.sum())} corrupt, {int(self.missing.sum())} missing")

    # ------------------------------------------------------------------ validation helpers
    def _check_coverage(self):
        """Every identity and expression needs at least one registered or corrupt shape.

        An identity with none could only be filled with other people's averages, which would be
        silently wrong; we refuse instead.
        """
        d2, d3 = self.registered.shape
        known = self.registered | self.corrupt
        if d2 < 2:
            raise DataError(f"{self.source}: a multilinear model needs at least 2 identities, got {d2}")
        for i in range(d2):
            if not known[i].any():
                raise DataError(f"{self.source}: identity {i + 1} ({self.identity_name(i)}) has no registered "
                                "or corrupt shape")
        for e in range(d3):
            if not known[:, e].any():
                col = [self.names[i][e] for i in range(d2)]
                raise DataError(f"{self.source}: expression {e + 1} ({_pattern(col)}) has no registered "
                                "or corrupt shape")

    def _check_units(self):
        slots = self.registered.nonzero()
        slots = slots[torch.linspace(0, slots.shape[0] - 1, min(slots.shape[0], 100)).long()]  # a sample, not a copy
        reg = self.shapes[slots[:, 0], slots[:, 1]].to(torch.float64)
        extent = (reg.amax(dim=1) - reg.amin(dim=1)).norm(dim=-1).median().item()
        if not (20.0 <= extent <= 2000.0):
            log.warning("%s: faces are %.3g units across; rmm_torch expects millimetres (a face is about "
                        "150-300 mm across). Constants such as the 5 mm truncation assume mm.", self.source, extent)

    # ------------------------------------------------------------------ conversions
    def to(self, dtype=torch.float64) -> "FaceDatabase":
        """The database with its shapes in ``dtype`` (float64 or float32; itself when it already is)."""
        if dtype not in (torch.float64, torch.float32):
            raise ValueError(f"a database holds float64 or float32 shapes, not {dtype}")
        if self.shapes.dtype == dtype:
            return self
        return replace(self, shapes=self.shapes.to(dtype), scans=dict(self.scans))

    def with_registered(self, registered: torch.Tensor, source: Optional[str] = None) -> "FaceDatabase":
        """A copy in which only ``registered`` (a subset of the current registered slots) stay registered;
        the others become missing (their values are replaced by NaN, so nothing can read them)."""
        registered = registered.to(torch.bool)
        if (registered & ~self.registered).any():
            raise DataError(f"{self.source}: with_registered can only hide registered slots")
        shapes = self.shapes.clone()
        shapes[~registered] = float("nan")
        return replace(self, shapes=shapes, registered=registered, scans=dict(self.scans),
                       source=source or self.source)

    def relabelled(self, permutation: torch.Tensor) -> "FaceDatabase":
        """The database with identity i's expressions reordered: slot (i, e) of the result is input
        slot (i, permutation[i, e]); shapes, masks, names and scans travel together."""
        d2, d3 = self.num_identities, self.num_expressions
        perm = torch.as_tensor(permutation, dtype=torch.long)
        if tuple(perm.shape) != (d2, d3) or not (perm.sort(1).values == torch.arange(d3)).all():
            raise DataError(f"{self.source}: a relabelling must hold a permutation of 0..{d3 - 1} per identity")
        shapes = torch.gather(self.shapes, 1, perm[:, :, None, None].expand_as(self.shapes))
        registered = torch.gather(self.registered, 1, perm)
        names = [[self.names[i][int(perm[i, e])] for e in range(d3)] for i in range(d2)]
        position = perm.argsort(1)  # position[i, u]: where input expression u goes
        scans = {(i, int(position[i, u])): scan for (i, u), scan in self.scans.items()}
        return replace(self, shapes=shapes, registered=registered, scans=scans, names=names)


def _pattern(names: Sequence[str]) -> str:
    """A short label for a row/column of names, e.g. ``Id_3_Exp*``."""
    stems = [nm.rsplit(".", 1)[0] for nm in names]
    if len(stems) == 1:
        return stems[0]
    prefix = stems[0]
    for s in stems[1:]:
        while not s.startswith(prefix):
            prefix = prefix[:-1]
    suffix = stems[0]
    for s in stems[1:]:
        while not s.endswith(suffix):
            suffix = suffix[1:]
    if len(prefix) + len(suffix) >= min(len(s) for s in stems):
        suffix = ""
    return f"{prefix}*{suffix}" if prefix or suffix else ", ".join(stems)


def to_input_order(shapes: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """[d2, d3, ...] tensor in a labelling -> the input labelling: slot (i, perm[i, e]) = shapes[i, e]."""
    index = perm.reshape(perm.shape + (1,) * (shapes.dim() - 2)).expand_as(shapes)
    return torch.empty_like(shapes).scatter_(1, index, shapes)


def input_names(db: FaceDatabase, perm: torch.Tensor) -> List[List[str]]:
    """The slot names of ``db`` (in a labelling, its names travelling with its shapes) back in the
    input labelling: ``out[i][perm[i, e]] = db.names[i][e]``."""
    out = [list(row) for row in db.names]
    for i, row in enumerate(db.names):
        for e, name in enumerate(row):
            out[i][int(perm[i, e])] = name
    return out
