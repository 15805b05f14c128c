"""The geometry every stage shares: similarity transforms and their least-squares fit, vertex
normals, and the template mesh's topology (boundary edges and loops, vertex adjacency).

All transforms map *model* coordinates to *scan* (target) coordinates, y = s R x + t.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


# ---------------------------------------------------------------------------------- transforms
@dataclass
class Similarity:
    """y = s R x + t (model -> scan). ``R`` [3, 3] float64, ``t`` [3]."""

    s: float
    R: torch.Tensor
    t: torch.Tensor

    @classmethod
    def identity(cls, dtype=torch.float64) -> "Similarity":
        return cls(1.0, torch.eye(3, dtype=dtype), torch.zeros(3, dtype=dtype))

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """[..., 3] model -> scan coordinates, in ``x``'s dtype."""
        return self.s * x @ self.R.T.to(x.dtype) + self.t.to(x.dtype)

    def inverse_apply(self, y: torch.Tensor) -> torch.Tensor:
        """[..., 3] scan -> model coordinates, in ``y``'s dtype."""
        return (y - self.t.to(y.dtype)) @ self.R.to(y.dtype) / self.s

    def then(self, other: "Similarity") -> "Similarity":
        """The transform x -> other(self(x))."""
        return Similarity(other.s * self.s, other.R @ self.R, other.s * self.t @ other.R.T + other.t)

    def as_dict(self) -> dict:
        return {"scale": self.s, "rotation": self.R.tolist(), "translation": self.t.tolist()}


def fit_similarity(source: torch.Tensor, target: torch.Tensor, scale: bool = True) -> Similarity:
    """Least-squares s, R, t with target ~ s R source + t (Umeyama 1991; reflections excluded).

    The original tool uses s = RMS(target) / RMS(source), which is biased when the point sets do
    not match exactly; the Umeyama scale is the least-squares optimum. Raises ``ValueError`` on
    fewer than 3 points or a degenerate (collinear) source.
    """
    source = source.to(torch.float64)
    target = target.to(torch.float64)
    if source.shape[0] < 3:
        raise ValueError(f"{source.shape[0]} point pairs, at least 3 are needed")
    mu_s, mu_t = source.mean(0), target.mean(0)
    a, b = source - mu_s, target - mu_t
    var_s = float((a * a).sum()) / a.shape[0]
    sv = torch.linalg.svdvals(a)
    if var_s <= 0 or float(sv[1]) <= 1e-9 * float(sv[0]):
        raise ValueError("the points are collinear or coincide")
    cov = b.T @ a / a.shape[0]
    U, S, Vh = torch.linalg.svd(cov)
    D = torch.ones(3, dtype=torch.float64)
    if float(torch.linalg.det(U) * torch.linalg.det(Vh)) < 0:
        D[2] = -1
    R = U @ torch.diag(D) @ Vh
    s = float((S * D).sum()) / var_s if scale else 1.0
    t = mu_t - s * mu_s @ R.T
    return Similarity(s, R, t)


def mean_motion(transform: Similarity, vertices: torch.Tensor) -> float:
    """Mean distance (mm) a transform moves the vertices [n, 3]."""
    v = vertices.detach().to("cpu", torch.float64).reshape(-1, 3)
    return float((transform.apply(v) - v).norm(dim=1).mean())


# ---------------------------------------------------------------------------------- normals
def vertex_normals(vertices: np.ndarray, faces: Optional[np.ndarray] = None, k: int = 12) -> np.ndarray:
    """Unit normals [m, 3] of a scan (sign arbitrary: E_D and ICP only use the normal's line).

    With faces: per incident face (e1 x e2) / (|e1|^2 |e2|^2), e1, e2 the edges leaving the vertex
    (Max 1999, as the original). Without faces, or at vertices no face touches: the normal of the
    least-squares plane through the k nearest neighbours.
    """
    v = np.asarray(vertices, dtype=np.float64)
    normals = np.zeros_like(v)
    if faces is not None and len(faces):
        f = np.asarray(faces, dtype=np.int64)
        for c in range(3):
            p, q, r = f[:, c], f[:, (c + 1) % 3], f[:, (c + 2) % 3]
            e1, e2 = v[q] - v[p], v[r] - v[p]
            w = np.cross(e1, e2) / np.maximum((e1 * e1).sum(1) * (e2 * e2).sum(1), 1e-300)[:, None]
            np.add.at(normals, p, w)
    length = np.linalg.norm(normals, axis=1)
    bad = length <= 1e-12
    if bad.any():
        kk = min(k, len(v))
        _, idx = cKDTree(v).query(v[bad], k=kk)
        nb = v[np.atleast_2d(idx)] - v[np.atleast_2d(idx)].mean(1, keepdims=True)
        # the plane's normal: the 3 x 3 scatter's least eigenvector (eigh of [m, 3, 3], not an SVD of [m, k, 3])
        _, vecs = np.linalg.eigh(np.einsum("mki,mkj->mij", nb, nb))
        normals[bad] = vecs[:, :, 0]
        length = np.linalg.norm(normals, axis=1)
    return normals / np.maximum(length, 1e-300)[:, None]


def batched_vertex_normals(shapes: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Unit normals [N, n, 3] of N shapes [N, n, 3] on one template (``faces`` long [F, 3]): the face
    weighting of :func:`vertex_normals`, all shapes at once (the audit's hundreds of shapes); a shape
    with a vertex no face reaches goes through :func:`vertex_normals`' neighbour fallback."""
    N, n, _ = shapes.shape
    X = shapes.to(torch.float64).transpose(0, 1).contiguous()  # [n, N, 3]: a face's corners gather whole rows
    P0, P1, P2 = (X[faces[:, c]] for c in range(3))
    # every corner's (e1 x e2) is the face's cross product; only |e1|^2 |e2|^2 differs by corner
    cross = torch.linalg.cross(P1 - P0, P2 - P0)
    l01, l12, l20 = ((B - A).square().sum(-1) for A, B in ((P0, P1), (P1, P2), (P2, P0)))
    F = faces.shape[0]
    weights = torch.cat([cross / lengths.clamp_min(1e-300)[..., None]
                         for lengths in (l01 * l20, l01 * l12, l12 * l20)]).reshape(3 * F, N * 3)
    normals = torch.zeros(n, N * 3, dtype=torch.float64).index_add_(0, faces.T.reshape(-1), weights)
    normals = normals.reshape(n, N, 3).transpose(0, 1)
    length = normals.norm(dim=-1)
    for k in (length <= 1e-12).any(1).nonzero().squeeze(1).tolist():
        normals[k] = torch.from_numpy(vertex_normals(shapes[k].to(torch.float64).numpy(), faces.numpy()))
        length[k] = 1.0
    return normals / length.clamp_min(1e-300)[..., None]


# ---------------------------------------------------------------------------------- topology
def boundary_edges(faces) -> np.ndarray:
    """[m, 2] the mesh-boundary edges (used by exactly one triangle), vertex ids sorted per edge."""
    faces = faces.cpu().numpy() if torch.is_tensor(faces) else np.asarray(faces)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    return uniq[counts == 1]


def mesh_boundary_vertices(faces: np.ndarray, n: int) -> np.ndarray:
    """bool [n]: endpoints of edges used by exactly one triangle."""
    mask = np.zeros(n, dtype=bool)
    mask[boundary_edges(faces).ravel()] = True
    return mask


def vertex_adjacency(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """Binary symmetric 1-ring adjacency [n, n] (scipy CSR)."""
    faces = np.asarray(faces)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    adj.data[:] = 1.0
    return adj


def boundary_loops(faces, n: int) -> List[np.ndarray]:
    """Vertex sets of the mesh-boundary components (edges used by exactly one triangle),
    largest first: for a face template the first is the outer boundary, the others are holes
    (mouth, eyes)."""
    edges = boundary_edges(faces)
    if len(edges) == 0:
        return []
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    on = np.unique(edges)
    loops = [on[label[on] == lab] for lab in np.unique(label[on])]
    return sorted(loops, key=len, reverse=True)
