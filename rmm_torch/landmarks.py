"""Landmark sets: named points on the template, and the field's naming conventions.

A :class:`LandmarkSet` names L points of the template, each a vertex or a point of a triangle
(barycentric coordinates), so a model can be placed on a scan's landmarks whatever convention
they follow:

- ``canonical``: the original tool's 13 named landmarks (``.tlmk`` files, ``LANDMARK_NAMES``);
- ``ibug68``: the iBUG-68 numbering (names ``ibug01`` .. ``ibug68``), with its subsets ``ibug51``
  (the 51 inner points 18-68, as the FLAME tools use) and ``ibug_jaw`` (the 17 jawline points 1-17,
  optional: a jawline point slides with the head's pose in a photograph).

Left and right follow the template: "left" is the side of smaller x, as in the original example
database; iBUG point 37 (the outer corner of the eye iBUG calls the subject's right) lies there.
Each point has a mirror partner (its left/right counterpart, itself on the midline): the
convention tables for the built-in names, a "left" <-> "right" exchange in the name otherwise.
"""
from __future__ import annotations

import re
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from .errors import DataError

#: The 13 landmark names of the original tool's ``.tlmk`` files, in canonical order.
LANDMARK_NAMES: Tuple[str, ...] = (
    "Outer left eye corner",
    "Inner left eye corner",
    "Inner right eye corner",
    "Outer right eye corner",
    "Nose tip",
    "Left nose peak",
    "Right nose peak",
    "Subnasal point",
    "Left mouth corner",
    "Right mouth corner",
    "Upper lip outer middle",
    "Lower lip outer middle",
    "Chin middle",
)


def ibug_name(k: int) -> str:
    """The name of iBUG point k (1-based): ``ibug01`` .. ``ibug68``."""
    return f"ibug{k:02d}"


IBUG68: Tuple[str, ...] = tuple(ibug_name(k) for k in range(1, 69))
IBUG51: Tuple[str, ...] = IBUG68[17:]
IBUG_JAW: Tuple[str, ...] = IBUG68[:17]

#: iBUG point (1-based) of each canonical landmark (left = smaller x = iBUG's 37-42 eye).
CANONICAL_IBUG: Dict[str, int] = dict(zip(LANDMARK_NAMES, (37, 40, 43, 46, 31, 32, 36, 34, 49, 55, 52, 58, 9)))

# iBUG-68 left/right pairs (1-based); unlisted points lie on the midline
_IBUG_PAIRS = ([(k, 18 - k) for k in range(1, 9)] + [(18 + k, 27 - k) for k in range(5)]
               + [(32, 36), (33, 35), (37, 46), (38, 45), (39, 44), (40, 43), (41, 48), (42, 47),
                  (49, 55), (50, 54), (51, 53), (56, 60), (57, 59), (61, 65), (62, 64), (66, 68)])
_IBUG_MIRROR = {ibug_name(a): ibug_name(b) for a, b in _IBUG_PAIRS}
_IBUG_MIRROR.update({b: a for a, b in _IBUG_MIRROR.items()})

#: the built-in conventions a set can be narrowed to (:meth:`LandmarkSet.convention`)
CONVENTIONS: Dict[str, Tuple[str, ...]] = {"canonical": LANDMARK_NAMES, "ibug68": IBUG68, "ibug51": IBUG51,
                                           "ibug_jaw": IBUG_JAW}


def mirror_name(name: str) -> str:
    """The name of a landmark's left/right counterpart (itself on the midline)."""
    if name in _IBUG_MIRROR:
        return _IBUG_MIRROR[name]
    swap = {"left": "right", "right": "left", "Left": "Right", "Right": "Left", "LEFT": "RIGHT", "RIGHT": "LEFT"}
    return re.sub(r"left|right|Left|Right|LEFT|RIGHT", lambda m: swap[m.group(0)], name)


class LandmarkSet:
    """L named points on the template: point l = sum_k barycentric[l, k] * x[triangles[l, k]].

    names: L distinct names; triangles: long [L, 3] vertex ids (a vertex point repeats its id);
    barycentric: [L, 3] non-negative weights summing to 1.
    """

    def __init__(self, names: Sequence[str], triangles, barycentric=None):
        self.names = tuple(str(n) for n in names)
        tri = torch.as_tensor(np.asarray(triangles), dtype=torch.long)
        if tri.ndim == 1:
            tri = tri[:, None].expand(-1, 3)
        if tri.ndim != 2 or tri.shape[1] != 3:
            raise DataError(f"landmark set: triangles must be [L, 3] (or vertex ids [L]), got {tuple(tri.shape)}")
        bary = (torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).expand(len(tri), 3) if barycentric is None
                else torch.as_tensor(np.asarray(barycentric), dtype=torch.float64))
        if tuple(bary.shape) != tuple(tri.shape):
            raise DataError(f"landmark set: barycentric must be [{len(tri)}, 3], got {tuple(bary.shape)}")
        if len(self.names) != len(tri):
            raise DataError(f"landmark set: {len(self.names)} names for {len(tri)} points")
        dup = sorted({n for n in self.names if self.names.count(n) > 1})
        if dup:
            raise DataError(f"landmark set: duplicate names {dup[:5]}")
        if not torch.isfinite(bary).all() or bool((bary < -1e-9).any()) or \
                bool(((bary.sum(1) - 1).abs() > 1e-6).any()):
            raise DataError("landmark set: barycentric coordinates must be >= 0 and sum to 1 per point")
        self.triangles, self.barycentric = tri.contiguous(), bary.contiguous()

    @classmethod
    def from_vertices(cls, ids, names: Optional[Sequence[str]] = None) -> "LandmarkSet":
        """A set of template vertices; names default to the canonical 13 for 13 ids, else ``landmark k``."""
        ids = torch.as_tensor(np.asarray(ids), dtype=torch.long).reshape(-1)
        if names is None:
            names = LANDMARK_NAMES if ids.numel() == len(LANDMARK_NAMES) else [f"landmark {k}" for k in range(ids.numel())]
        return cls(names, ids)

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return f"LandmarkSet({len(self)} points: {', '.join(self.names[:3])}{', ...' if len(self) > 3 else ''})"

    @property
    def is_vertices(self) -> bool:
        """True when every point is a template vertex."""
        return bool((self.barycentric[:, 0] == 1).all())

    @property
    def vertex_ids(self) -> torch.Tensor:
        """long [L]: each point's vertex (its largest barycentric weight's for a triangle point)."""
        return self.triangles.gather(1, self.barycentric.argmax(1, keepdim=True))[:, 0]

    def check(self, num_vertices: int, what: str = "landmark set") -> "LandmarkSet":
        """Raise a :class:`DataError` if a vertex id is outside 0..num_vertices-1; returns self."""
        if len(self) and (int(self.triangles.min()) < 0 or int(self.triangles.max()) >= num_vertices):
            raise DataError(f"{what}: a vertex id is outside the template's 0..{num_vertices - 1}")
        return self

    def positions(self, x: torch.Tensor) -> torch.Tensor:
        """[..., L, 3] the points on shapes x [..., n, 3]."""
        tri = self.triangles.to(x.device)
        w = self.barycentric.to(x.device, x.dtype)
        return (x[..., tri, :] * w[..., None]).sum(-2)

    def subset(self, names: Sequence[str], what: str = "landmark set") -> "LandmarkSet":
        """The points ``names``, in that order; a name the set lacks is a :class:`DataError`."""
        index = {n: k for k, n in enumerate(self.names)}
        absent = [n for n in names if n not in index]
        if absent:
            raise DataError(f"{what}: has no point {', '.join(absent[:6])}{' ...' if len(absent) > 6 else ''} "
                            f"({len(absent)} of {len(names)} absent)")
        k = torch.tensor([index[n] for n in names], dtype=torch.long)
        return LandmarkSet(names, self.triangles[k], self.barycentric[k])

    def convention(self, name: str, what: str = "landmark set") -> "LandmarkSet":
        """The subset in a built-in convention (``CONVENTIONS``): ``canonical`` also reads iBUG points."""
        if name not in CONVENTIONS:
            raise DataError(f"unknown landmark convention '{name}' (known: {', '.join(CONVENTIONS)})")
        wanted = CONVENTIONS[name]
        if name != "canonical":
            return self.subset(wanted, what)
        ibug = [ibug_name(CANONICAL_IBUG[n]) for n in wanted]
        if name == "canonical" and not set(wanted) <= set(self.names) and set(ibug) <= set(self.names):
            return self.subset(ibug, what).renamed(wanted)
        return self.subset(wanted, what)

    def renamed(self, names: Sequence[str]) -> "LandmarkSet":
        return LandmarkSet(names, self.triangles, self.barycentric)

    def union(self, other: "LandmarkSet") -> "LandmarkSet":
        """This set's points, then ``other``'s whose names this set lacks."""
        extra = [k for k, n in enumerate(other.names) if n not in set(self.names)]
        k = torch.tensor(extra, dtype=torch.long)
        return LandmarkSet(self.names + tuple(other.names[j] for j in extra),
                           torch.cat([self.triangles, other.triangles[k]]),
                           torch.cat([self.barycentric, other.barycentric[k]]))

    def mirror_index(self) -> torch.Tensor:
        """long [L]: the index of each point's mirror partner in this set, -1 where the set lacks it."""
        index = {n: k for k, n in enumerate(self.names)}
        return torch.tensor([index.get(mirror_name(n), -1) for n in self.names], dtype=torch.long)

    def to_arrays(self) -> Dict[str, np.ndarray]:
        """The set as arrays (``landmark_names``, ``landmark_triangles``, ``landmark_barycentric``)."""
        return {"landmark_names": np.array(self.names), "landmark_triangles": self.triangles.numpy(),
                "landmark_barycentric": self.barycentric.numpy()}

    @classmethod
    def from_arrays(cls, arrays) -> Optional["LandmarkSet"]:
        """The set :meth:`to_arrays` wrote, or None where ``arrays`` has none."""
        if "landmark_names" not in arrays:
            return None
        return cls([str(n) for n in np.asarray(arrays["landmark_names"]).tolist()], arrays["landmark_triangles"],
                   arrays["landmark_barycentric"])


def as_landmark_set(value, num_vertices: int, what: str = "landmarks") -> Optional[LandmarkSet]:
    """A :class:`LandmarkSet` from a set, vertex ids [L] or None, checked against the template."""
    if value is None or isinstance(value, LandmarkSet):
        return None if value is None else value.check(num_vertices, what)
    return LandmarkSet.from_vertices(value).check(num_vertices, what)


def locate_on_height_field(points_xy: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    """(triangles [L, 3], barycentric [L, 3]) of 2-D points on a template seen along z (its
    triangles' projections; a point outside every triangle takes the nearest vertex)."""
    tri = vertices[faces][:, :, :2]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    out_t, out_w = [], []
    for p in np.asarray(points_xy, np.float64):
        v0, v1, v2 = b - a, c - a, p - a
        den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
            l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
        inside = np.flatnonzero((l1 >= -1e-9) & (l2 >= -1e-9) & (l1 + l2 <= 1 + 1e-9) & (np.abs(den) > 1e-12))
        if len(inside):
            f = inside[0]
            out_t.append(faces[f])
            out_w.append([1 - l1[f] - l2[f], l1[f], l2[f]])
        else:
            v = int(np.argmin(((vertices[:, :2] - p) ** 2).sum(1)))
            out_t.append([v, v, v])
            out_w.append([1.0, 0.0, 0.0])
    return np.array(out_t, np.int64), np.clip(np.array(out_w), 0, None)
