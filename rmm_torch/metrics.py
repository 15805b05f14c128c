"""Model-quality and completion metrics (paper sections 5.1-5.3), vectorised.

* :func:`completion_errors`: per-vertex distances of estimated slots to the truth.
* :func:`compactness_curve`: cumulative share of variance per mode (paper's C(k)).
* :func:`generalization_curve`: leave-one-identity-out / leave-one-expression-out reconstruction
  error against the number of components.
* :func:`specificity_curve`: distance of random model samples to the closest training shape.

Generalization and specificity work on the N x N Gram matrix of the centred shapes, so no
per-sample or per-fold geometry is built (the cost is O(d1 N^2) once plus small matrix algebra).
"""
from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from .model import sorted_eigh, streamed_mode_covariances
from .streaming import tensor_gram


def vertex_distances(estimate: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Per-vertex Euclidean distances [..., n] of two [..., n, 3] tensors (mm)."""
    return (estimate - truth).norm(dim=-1)


def completion_errors(estimate: torch.Tensor, truth: torch.Tensor, slots: torch.Tensor,
                      vertex_mask: Optional[torch.Tensor] = None) -> Dict[str, float]:
    """Errors of the estimated ``slots`` (bool [d2, d3]).

    Returns ``median`` (median over all vertices of all those slots, the paper's measure),
    ``mean`` (mean per-vertex distance) and ``per_shape_mean`` (list, slot order). ``vertex_mask``
    [d2, d3, n] restricts the vertices (e.g. valid regions of corrupt scans).
    """
    if not slots.any():
        return {"median": float("nan"), "mean": float("nan"), "per_shape_mean": [], "count": 0}
    dist = vertex_distances(estimate[slots], truth[slots])
    if vertex_mask is not None:
        m = vertex_mask[slots]
        per_shape = [float(d[mm].mean()) for d, mm in zip(dist, m)]
        flat = dist[m]
    else:
        per_shape = dist.mean(1).tolist()
        flat = dist.reshape(-1)
    return {"median": float(flat.median()), "mean": float(flat.mean()), "per_shape_mean": per_shape,
            "count": int(slots.sum())}


def spearman(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman rank correlation of two equally long sequences (ties by order; nan below 3 values)."""
    if len(a) < 3:
        return float("nan")
    ra, rb = (np.argsort(np.argsort(np.asarray(x, dtype=np.float64))) for x in (a, b))
    return float(np.corrcoef(ra, rb)[0, 1])


def estimate_agreement(estimates: Dict[Tuple[int, int], float], estimate: torch.Tensor, truth: torch.Tensor) -> dict:
    """The per-shape error estimates ({slot: mm}) against the completed shapes' true errors (mean
    per-vertex distance of ``estimate`` [d2, d3, n, 3] to ``truth``): ``spearman`` over the slots,
    the ``median_ratio`` of estimate / truth, and per slot both."""
    slots = sorted(estimates)
    true = [float(vertex_distances(estimate[s], truth[s]).mean()) for s in slots]
    est = [estimates[s] for s in slots]
    ratio = [e / max(t, 1e-12) for e, t in zip(est, true)]
    return {"spearman": spearman(est, true), "median_ratio": float(np.median(ratio)) if ratio else float("nan"),
            "per_shape": [{"slot": list(s), "estimated_mm": e, "true_mm": t} for s, e, t in zip(slots, est, true)]}


def surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, candidates: int = 4) -> np.ndarray:
    """Distance [m] of each point [m, 3] to a triangle mesh (vertices [n, 3], faces [f, 3]): exact
    point-triangle distances (``trimesh.triangles.closest_point``, one vectorised call) over the
    triangles incident to the ``candidates`` nearest vertices."""
    import trimesh
    from scipy.spatial import cKDTree

    _, near = cKDTree(vertices).query(points, k=candidates)
    valence = np.bincount(faces.ravel(), minlength=len(vertices))
    incident = np.full((len(vertices), valence.max()), -1)
    order = np.argsort(faces.ravel(), kind="stable")
    owner = faces.ravel()[order]
    slot = np.arange(len(order)) - np.searchsorted(owner, owner)
    incident[owner, slot] = order // 3
    incident = np.where(incident < 0, incident[:, :1], incident)  # pad with a repeat
    tris = incident[near].reshape(len(points), -1)  # [m, candidates * valence]
    pts = np.repeat(points, tris.shape[1], axis=0)
    cp = trimesh.triangles.closest_point(vertices[faces[tris.ravel()]], pts)
    return np.linalg.norm(cp - pts, axis=1).reshape(len(points), -1).min(1)


def correspondence_errors(estimate: torch.Tensor, inputs: torch.Tensor, truth: torch.Tensor,
                          slots: torch.Tensor, faces: Optional[torch.Tensor] = None) -> Dict[str, list]:
    """Vertex-correspondence errors of the ``slots`` (bool [d2, d3]) of [d2, d3, n, 3] tensors.

    Each estimate is first aligned rigidly to its input shape, which takes out a rigid move the
    method made: with ``faces``, to the input's *surface* (point-to-plane ICP,
    :func:`rmm_torch.scans.icp`), so a shape that only slid over its surface is not moved (a
    vertex-to-vertex Procrustes fit would turn it towards its old sampling and hide part of a
    correction); without, by vertex-to-vertex Procrustes. Per slot, slot order: ``before``/``after``:
    mean distance of the input / the estimate to the true corresponding vertex; ``moved``: mean
    distance of the estimate from its input (mm); with ``faces`` also ``surface`` and
    ``surface_max``: mean and largest distance of the estimate's vertices from the input's mesh
    surface (:func:`surface_distance`). A slot the method left as it was is not aligned: its numbers
    are exact (0 moved), not the ICP's rounding.
    """
    from .database import Scan
    from .geometry import Similarity, fit_similarity
    from .scans.alignment import PreparedScan, icp

    out = {"before": [], "after": [], "moved": []}
    if faces is not None:
        out["surface"], out["surface_max"] = [], []
    for i, e in slots.nonzero().tolist():
        if torch.equal(estimate[i, e], inputs[i, e]):  # not moved: nothing to align (the ICP's own rounding aside)
            v = inputs[i, e]
            if faces is not None:
                out["surface"].append(0.0)
                out["surface_max"].append(0.0)
        elif faces is None:
            v = fit_similarity(estimate[i, e], inputs[i, e], scale=False).apply(estimate[i, e])
        else:
            surface = PreparedScan(Scan(inputs[i, e], faces))
            v = icp(surface, estimate[i, e], Similarity.identity(), iterations=10)[0].apply(estimate[i, e])
            dist = surface_distance(v.numpy(), inputs[i, e].numpy(), np.asarray(faces))
            out["surface"].append(float(dist.mean()))
            out["surface_max"].append(float(dist.max()))
        out["before"].append(float((inputs[i, e] - truth[i, e]).norm(dim=1).mean()))
        out["after"].append(float((v - truth[i, e]).norm(dim=1).mean()))
        out["moved"].append(float((v - inputs[i, e]).norm(dim=1).mean()))
    return out


def compactness_curve(shapes: torch.Tensor) -> Dict[str, list]:
    """Cumulative explained variance C(k) per mode of a complete tensor [d2, d3, n, 3]."""
    d2, d3 = shapes.shape[:2]
    _, D2, D3 = streamed_mode_covariances(shapes.reshape(d2, d3, -1))
    out = {}
    for name, D in (("identity", D2), ("expression", D3)):
        ev = torch.linalg.eigvalsh(D).flip(0).clamp_min(0)
        out[name] = (torch.cumsum(ev, 0) / ev.sum().clamp_min(1e-300)).tolist()
    return out


def components_for(curve: Sequence[float], share: float = 0.9) -> int:
    """Fewest components whose cumulative variance reaches ``share`` (paper Fig. 11 uses 0.9)."""
    for k, c in enumerate(curve, start=1):
        if c >= share - 1e-12:
            return k
    return len(curve)


def _mode_basis(K4: torch.Tensor, mode: int, keep_i: torch.Tensor, keep_e: torch.Tensor):
    """Eigenvectors of the mode covariance of the sub-tensor (keep_i x keep_e) from its Gram."""
    sub = K4[keep_i][:, keep_e][:, :, keep_i][:, :, :, keep_e]
    if mode == 2:
        D = torch.einsum("aebe->ab", sub) / sub.shape[1]
    else:
        D = torch.einsum("iaib->ab", sub) / sub.shape[0]
    return sorted_eigh(D)


def generalization_curve(shapes: torch.Tensor, mode: str = "identity", components: Optional[Sequence[int]] = None,
                         ) -> Dict[str, list]:
    """Leave-one-out generalization error (mm) against the number of components of ``mode``.

    For ``mode='identity'`` each identity is left out in turn, a model is learned from the others
    (HOSVD of the rest, re-centred, all expression components kept), and each left-out shape
    (i, e) is reconstructed with the known expression coefficients of e and least-squares identity
    coefficients; the error is the RMS per-vertex distance averaged over the left-out shapes
    (``'expression'``: symmetric). All from the centred Gram matrix, no geometry per fold.
    """
    d2, d3, n, _ = shapes.shape
    G = tensor_gram(shapes)
    d_mode, d_other = (d2, d3) if mode == "identity" else (d3, d2)
    ks = list(components) if components is not None else list(range(1, d_mode))
    kmax = max(ks)
    errs = torch.zeros(len(ks), dtype=G.dtype)
    count = 0
    for out in range(d_mode):
        keep = torch.ones(d_mode, dtype=torch.bool)
        keep[out] = False
        full = torch.ones(d_other, dtype=torch.bool)
        keep_i, keep_e = (keep, full) if mode == "identity" else (full, keep)
        train = (keep_i[:, None] & keep_e[None, :]).reshape(-1)
        # Gram of all shapes re-centred at the training mean
        c = train.to(G.dtype) / train.sum()
        Gc = G @ c
        Gt = G - Gc[:, None] - Gc[None, :] + c @ Gc
        K4 = Gt.view(d2, d3, d2, d3)
        _, U2 = _mode_basis(K4, 2, keep_i, keep_e)
        _, U3 = _mode_basis(K4, 3, keep_i, keep_e)
        Um, Uo = (U2, U3) if mode == "identity" else (U3, U2)
        km = min(kmax, Um.shape[1])
        for other in range(d_other):
            test = out * d3 + other if mode == "identity" else other * d3 + out
            proj_other = Uo @ Uo[other]  # known coefficient of the other mode, as weights over it
            grid = torch.zeros(d2, d3, km, dtype=G.dtype)
            if mode == "identity":
                grid[keep] = torch.einsum("ap,f->afp", Um[:, :km], proj_other)
            else:
                grid[:, keep] = torch.einsum("ep,a->aep", Um[:, :km], proj_other)
            Wb = grid.reshape(d2 * d3, km)  # model basis vectors as shape-space weights
            GW = Gt @ Wb
            BtB, Bty = Wb.T @ GW, GW[test]
            for kk, k in enumerate(ks):
                k = min(k, km)
                coef = torch.linalg.lstsq(BtB[:k, :k], Bty[:k, None]).solution.squeeze(1)
                resid = Gt[test, test] - 2 * coef @ Bty[:k] + coef @ BtB[:k, :k] @ coef
                errs[kk] += (resid.clamp_min(0) / n).sqrt()
            count += 1
    return {"components": ks, "error": (errs / count).tolist()}


def specificity_curve(shapes: torch.Tensor, mode: str = "identity", components: Optional[Sequence[int]] = None,
                      samples: int = 10000, seed: int = 0) -> Dict[str, list]:
    """Specificity error (mm) against the number of components of ``mode`` (other mode full rank).

    ``samples`` random coefficient vectors are drawn from independent Gaussians fitted to the
    training coefficients (seeded), decoded (paper eq. 2) and compared with every training shape;
    the error is the root-mean-square per-vertex distance to the closest training shape,
    averaged over samples. Distances are exact and computed in coefficient space.
    """
    d2, d3, n, _ = shapes.shape
    G = tensor_gram(shapes)
    K4 = G.view(d2, d3, d2, d3)
    full2, full3 = torch.ones(d2, dtype=torch.bool), torch.ones(d3, dtype=torch.bool)
    _, U2 = _mode_basis(K4, 2, full2, full3)
    _, U3 = _mode_basis(K4, 3, full2, full3)
    d_mode = d2 if mode == "identity" else d3
    ks = list(components) if components is not None else list(range(1, d_mode + 1))
    gen = torch.Generator().manual_seed(seed)
    errs = []
    for k in ks:
        A = U2[:, :k] if mode == "identity" else U2
        B = U3 if mode == "identity" else U3[:, :k]
        # sample s = sum_{a,e} (A w_id)_a (B w_exp)_e x_ae  (the core's definition), as shape-space weights
        wa = A.mean(0) + A.std(0, unbiased=False) * torch.randn(samples, A.shape[1], generator=gen, dtype=G.dtype)
        wb = B.mean(0) + B.std(0, unbiased=False) * torch.randn(samples, B.shape[1], generator=gen, dtype=G.dtype)
        coef = torch.einsum("sa,sb->sab", wa @ A.T, wb @ B.T).reshape(samples, -1)  # [S, N]
        ss = torch.einsum("sn,nm,sm->s", coef, G, coef)
        st = coef @ G  # [S, N]
        d2_all = ss[:, None] - 2 * st + torch.diagonal(G)[None, :]
        errs.append(float((d2_all.min(1).values.clamp_min(0) / n).sqrt().mean()))
    return {"components": ks, "error": errs}


def model_quality(shapes: torch.Tensor, samples: int = 2000, seed: int = 0) -> Dict[str, dict]:
    """Compactness (every component), generalization and specificity (at 1, 2, 3, 5, 8, 12, 20, 30,
    50 and all components) of the model of ``shapes`` [d2, d3, n, 3], per mode (paper section 5;
    ``samples`` specificity samples, seeded by ``seed``)."""
    d2, d3 = shapes.shape[:2]
    comp = compactness_curve(shapes)
    out = {"compactness": comp, "components_for_90": {m: components_for(c) for m, c in comp.items()},
           "generalization": {}, "specificity": {}}
    for mode, d in (("identity", d2), ("expression", d3)):
        ks = sorted({1, 2, 3, 5, 8, 12, 20, 30, 50, d - 1} & set(range(1, d)))
        if ks:
            out["generalization"][mode] = generalization_curve(shapes, mode, ks)
        out["specificity"][mode] = specificity_curve(shapes, mode, ks + [d] if ks else [d], samples, seed)
    return out


def valid_region_mask(valid: Dict[Tuple[int, int], torch.Tensor], d2: int, d3: int, n: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """(slots bool [d2, d3], vertex mask bool [d2, d3, n]) from per-slot valid regions {(i, e): bool [n]}
    (paper Fig. 4: where the scan of a corrupt slot can be trusted)."""
    slots = torch.zeros(d2, d3, dtype=torch.bool)
    mask = torch.zeros(d2, d3, n, dtype=torch.bool)
    for (i, e), m in valid.items():
        slots[i, e] = True
        mask[i, e] = m
    return slots, mask


def valid_region_errors(estimate: torch.Tensor, truth: torch.Tensor,
                        valid: Dict[Tuple[int, int], torch.Tensor]) -> Dict[str, float]:
    """:func:`completion_errors` of the corrupt slots in ``valid``, restricted to their valid regions."""
    d2, d3, n, _ = truth.shape
    slots, mask = valid_region_mask(valid, d2, d3, n)
    return completion_errors(estimate, truth, slots, mask)


def restored_fraction(found: torch.Tensor, true_permutation: torch.Tensor,
                      registered: Optional[torch.Tensor] = None) -> float:
    """Share of identities whose labelling is exactly right, up to one global relabelling.

    ``true_permutation[i, u]``: the true expression of input slot (i, u); ``found[i, e]``: the input
    expression placed at position e; ``registered`` bool [d2, d3] (input order, optional): only
    these inputs are judged, since a missing input has no data that could tell its label (it
    takes whichever position is left). Position e of identity i holds true expression
    t[i, e] = true_permutation[i, found[i, e]]; an identity is restored when t[i] agrees with the
    most common full row (the global relabelling) on its judged positions.
    """
    t = torch.gather(true_permutation, 1, found)
    judged = torch.ones_like(t, dtype=torch.bool) if registered is None else torch.gather(registered, 1, found)
    full = judged.all(1)
    rows, counts = torch.unique(t[full] if full.any() else t, dim=0, return_counts=True)
    reference = rows[counts.argmax()]
    return float(((t == reference) | ~judged).all(1).double().mean())


def relabelling_outcome(found: torch.Tensor, true_permutation: torch.Tensor,
                        registered: Optional[torch.Tensor] = None) -> Dict[str, int]:
    """How a relabelling did against the truth, per identity (the input labels as the reference:
    a correct identity is one whose input labels were right).

    ``found`` [d2, d3]: the input expression at each position; ``true_permutation`` [d2, d3]: the
    true expression of each input slot; ``registered`` bool [d2, d3] (input order): only these inputs
    are judged (pass the registered and corrupt ones: a missing input has nothing to tell its
    label). Returns ``permuted`` (identities whose input labels were wrong), ``restored`` (of those,
    now right), ``correct`` (identities whose input labels were right) and ``correct_changed`` (of
    those, now wrong).
    """
    t = torch.gather(true_permutation, 1, found)  # true expression at each position
    judged = torch.ones_like(t, dtype=torch.bool) if registered is None else torch.gather(registered, 1, found)
    positions = torch.arange(t.shape[1]).expand_as(t)
    right_now = ((t == positions) | ~judged).all(1)
    inputs_judged = torch.ones_like(t, dtype=torch.bool) if registered is None else registered
    right_before = ((true_permutation == positions) | ~inputs_judged).all(1)
    return {"permuted": int((~right_before).sum()), "restored": int((~right_before & right_now).sum()),
            "correct": int(right_before.sum()), "correct_changed": int((right_before & ~right_now).sum())}
