"""A scan's preparation (normals and kd-tree, rmm-spec section 3.1), the landmark similarity
alignment, rigid point-to-plane ICP (rmm-spec section 3.3) and the overlap check.

All transforms map *model* coordinates to *scan* coordinates, y = s R v + t; the scan itself is
never moved. Distances and the truncation radius are in scan units (mm).
"""
from __future__ import annotations

from typing import Tuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..database import Scan
from ..energies.data_term import RHO
from ..errors import DataError
from ..geometry import Similarity, fit_similarity, vertex_normals

ICP_ITERATIONS = 20  #: fixed ICP count (rmm-spec section 3.3)


class PreparedScan:
    """A scan with its normals and kd-tree, built once (rmm-spec section 3.1)."""

    def __init__(self, scan: Scan):
        self.name = scan.name
        self.vertices = scan.vertices.to(torch.float64)
        v = self.vertices.numpy()
        faces = scan.faces.numpy() if scan.faces is not None else None
        self.normals = torch.from_numpy(vertex_normals(v, faces))
        self.tree = cKDTree(v)
        self.landmarks = scan.landmarks
        self._faces = faces
        self._outward = None

    def outward_normals(self) -> torch.Tensor:
        """[m, 3] the normals, signed to point out of the face: away from the scan's centroid (a
        face's surface curves back round it), per vertex for a point cloud, for the whole mesh by
        the majority where triangles fix a consistent orientation."""
        if self._outward is None:
            side = ((self.vertices - self.vertices.mean(0)) * self.normals).sum(1)
            if self._faces is not None and len(self._faces):
                self._outward = self.normals * (1.0 if float(torch.sign(side).sum()) >= 0 else -1.0)
            else:
                self._outward = self.normals * torch.where(side >= 0, 1.0, -1.0)[:, None]
        return self._outward

    def nearest(self, points: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(distance [k], index [k]) of the nearest scan vertex of each point [k, 3] (exact)."""
        d, idx = self.tree.query(points.detach().cpu().numpy(), k=1)
        return torch.from_numpy(d), torch.from_numpy(idx.astype(np.int64))


def landmark_alignment(scan: PreparedScan, model_landmarks: torch.Tensor, slot: str, scale: bool = True) -> Similarity:
    """Similarity (``scale``) or rigid transform from the template landmarks of the current
    estimate [L, 3] to the scan's present landmarks (absent ones skipped). Fewer than 3 usable
    landmarks -> ``DataError``."""
    if scan.landmarks is None:
        raise DataError(f"{slot} ({scan.name}): the scan has no landmarks; at least 3 are needed to align it")
    present = torch.isfinite(scan.landmarks).all(1)
    if int(present.sum()) < 3:
        raise DataError(f"{slot} ({scan.name}): {int(present.sum())} usable landmarks, at least 3 are needed")
    try:
        return fit_similarity(model_landmarks[present], scan.landmarks[present], scale=scale)
    except ValueError as exc:
        raise DataError(f"{slot} ({scan.name}): cannot align the landmarks ({exc})") from None


def overlap(scan: PreparedScan, vertices: torch.Tensor, transform: Similarity, rho: float = RHO) -> float:
    """Share of the model vertices [n, 3] within ``rho`` of the scan after ``transform``."""
    d, _ = scan.nearest(transform.apply(vertices))
    return float((d <= rho).double().mean())


def icp(scan: PreparedScan, vertices: torch.Tensor, transform: Similarity, iterations: int = ICP_ITERATIONS,
        reject: float = RHO) -> Tuple[Similarity, bool]:
    """Rigid point-to-plane ICP refinement of ``transform`` (rmm-spec section 3.3).

    Each of the fixed ``iterations``: nearest scan vertex of every mapped model vertex, pairs
    farther than ``reject`` dropped, targets = projections onto the neighbours' tangent planes, a
    rigid (no scale) Procrustes increment composed into the transform. Returns (transform, ok);
    on failure (fewer than 3 pairs, degenerate) the input transform comes back with ok False.
    """
    current = transform
    vertices = vertices.detach().to("cpu", torch.float64)  # the scan and its kd-tree live on the CPU
    for _ in range(iterations):
        y = current.apply(vertices)
        d, idx = scan.nearest(y)
        # index with explicit long tensors: boolean-mask indexing costs milliseconds here
        keep = torch.from_numpy(np.flatnonzero(d.numpy() <= reject))
        if keep.numel() < 3:
            return transform, False
        near = idx.index_select(0, keep)
        q, m = scan.vertices.index_select(0, near), scan.normals.index_select(0, near)
        yk = y.index_select(0, keep)
        targets = yk - ((yk - q) * m).sum(1, keepdim=True) * m
        try:
            step = fit_similarity(yk, targets, scale=False)
        except ValueError:
            return transform, False
        current = current.then(step)
    return current, True


def landmark_residuals(scan: PreparedScan, on_scan: torch.Tensor, landmark_indices) -> torch.Tensor:
    """[L] distances (mm) of a shape's landmark vertices (``on_scan`` [n, 3], scan coordinates)
    to the scan's landmarks, NaN where absent; empty without landmarks."""
    if scan.landmarks is None or landmark_indices is None:
        return torch.zeros(0, dtype=torch.float64)
    return (on_scan.reshape(-1, 3)[landmark_indices] - scan.landmarks).norm(dim=1)
