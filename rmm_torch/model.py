"""Multilinear (identity x expression) face model: HOSVD of the centred data tensor (paper eq. 1-2)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Tuple

import numpy as np
import torch
from torch import nn

from .errors import DataError
from .landmarks import LandmarkSet, as_landmark_set
from . import progress
from .streaming import all_finite, column_blocks

FORMAT_VERSION = 1


def mode_covariances(centred: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Mode-2 and mode-3 covariances of a centred tensor.

    Args:
        centred: [d2, d3, d1] (d1 = 3n coordinates).
    Returns:
        D2 [d2, d2] = X(2) X(2)^T / d3 and D3 [d3, d3] = X(3) X(3)^T / d2.
    """
    d2, d3, _ = centred.shape
    D2 = torch.einsum("ied,jed->ij", centred, centred) / d3
    D3 = torch.einsum("ied,ifd->ef", centred, centred) / d2
    return D2, D3


def streamed_mode_covariances(flat: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(mean [d1], D2 [d2, d2], D3 [d3, d3]) of a complete tensor [d2, d3, d1], all float64, as
    :func:`mode_covariances` of the centred tensor, streamed over blocks of coordinates (no
    centred copy of the data)."""
    d2, d3, d1 = flat.shape
    mean = torch.zeros(d1, dtype=torch.float64)
    D2 = torch.zeros(d2, d2, dtype=torch.float64)
    D3 = torch.zeros(d3, d3, dtype=torch.float64)
    flops = float(d2 * d3) * d1 * (d2 + d3)
    for cols in progress.bar(list(column_blocks(d2 * d3, d1)), desc="mode covariances", unit="block", flops=flops):
        block = flat[:, :, cols].to(torch.float64)  # a view of the input when it is float64
        mean[cols] = block.mean(dim=(0, 1))
        block = block - mean[cols]
        D2 += torch.einsum("ied,jed->ij", block, block)
        D3 += torch.einsum("ied,ifd->ef", block, block)
    return mean, D2 / d3, D3 / d2


def sorted_eigh(sym: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Eigen-decomposition with eigenvalues descending and a deterministic sign per eigenvector
    (largest-magnitude entry positive), so that models are reproducible."""
    vals, vecs = torch.linalg.eigh(sym)
    vals, vecs = vals.flip(0), vecs.flip(1)
    idx = vecs.abs().argmax(dim=0)
    signs = torch.sign(vecs[idx, torch.arange(vecs.shape[1])])
    signs[signs == 0] = 1
    return vals.clamp_min(0), vecs * signs


def rank_for_variance(eigenvalues: torch.Tensor, variance: float) -> int:
    """Smallest number of components whose cumulative share of variance reaches ``variance``."""
    total = eigenvalues.sum()
    if total <= 0:
        return 1
    cum = torch.cumsum(eigenvalues, 0) / total
    return int(torch.searchsorted(cum, torch.tensor(variance - 1e-12, dtype=cum.dtype)).item()) + 1


def _ranks(var_id, var_exp, d2: int, d3: int, ranks, variance) -> Tuple[int, int]:
    if ranks is not None and variance is not None:
        raise ValueError("give ranks or variance, not both")
    if ranks is not None:
        m2, m3 = int(ranks[0]), int(ranks[1])
        if not (1 <= m2 <= d2 and 1 <= m3 <= d3):
            raise ValueError(f"ranks {tuple(ranks)} outside 1..{d2} x 1..{d3}")
        return m2, m3
    if variance is not None:
        if not 0 < variance <= 1:
            raise ValueError(f"variance must be in (0, 1], got {variance}")
        return rank_for_variance(var_id, variance), rank_for_variance(var_exp, variance)
    return d2, d3


class MultilinearModel(nn.Module):
    """f(w_id, w_exp) = mean + core x2 w_id x3 w_exp.

    Buffers:
        mean [n, 3]; core [m2, m3, n, 3]; U_id [d2, m2]; U_exp [d3, m3] (training coefficients:
        decoding (U_id[i], U_exp[e]) gives training shape (i, e) at full rank);
        var_id [d2], var_exp [d3]: eigenvalues of the mode covariances D2, D3 (all of them, mm^2);
        faces [F, 3]; landmark_indices [L] the landmark points' template vertices, or None.

    ``landmark_set``: the named template points (:class:`rmm_torch.landmarks.LandmarkSet`: the
    canonical 13, iBUG-68, or any set; given as one or as vertex ids) that
    :func:`rmm_torch.fitting.fit_scan` places the model on a scan's landmarks with.

    Truncation (the one place it is decided): :meth:`from_tensor` keeps ``ranks`` = (m2, m3)
    components, or per mode the fewest explaining ``variance`` of D2's / D3's eigenvalues, or all
    (full rank, every training shape reproduced exactly); :meth:`truncated` cuts a learned model
    down the same way. HOSVD truncation keeps the leading slices of the core: components are sorted
    by their eigenvalue, so a truncated model is a sub-model of the full one.
    """

    def __init__(self, mean, core, U_id, U_exp, var_id, var_exp, faces, landmark_indices=None):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean))
        self.register_buffer("core", torch.as_tensor(core))
        self.register_buffer("U_id", torch.as_tensor(U_id))
        self.register_buffer("U_exp", torch.as_tensor(U_exp))
        self.register_buffer("var_id", torch.as_tensor(var_id))
        self.register_buffer("var_exp", torch.as_tensor(var_exp))
        self.register_buffer("faces", torch.as_tensor(faces, dtype=torch.long))
        self.landmark_set = as_landmark_set(landmark_indices, self.mean.shape[0], "model: landmarks")
        self.register_buffer("landmark_indices", None if self.landmark_set is None else self.landmark_set.vertex_ids)

    @property
    def ranks(self) -> Tuple[int, int]:
        return self.core.shape[0], self.core.shape[1]

    @property
    def num_vertices(self) -> int:
        return self.mean.shape[0]

    @classmethod
    def from_tensor(cls, shapes: torch.Tensor, faces: torch.Tensor, ranks: Optional[Tuple[int, int]] = None,
                    variance: Optional[float] = None, landmark_indices=None) -> "MultilinearModel":
        """HOSVD of the centred tensor.

        Args:
            shapes: [d2, d3, n, 3] complete data tensor.
            faces: [F, 3] template triangles.
            ranks: (m2, m3) components kept; or
            variance: keep, per mode, the fewest components explaining this share (e.g. 0.95).
            With neither, full rank (exact reproduction of the training shapes).
        landmark_indices: the landmarks (a LandmarkSet, or [L] template vertex ids), kept with the model.
        """
        shapes = torch.as_tensor(shapes)
        if shapes.ndim != 4 or shapes.shape[-1] != 3:
            raise DataError(f"model: shapes must be [d2, d3, n, 3], got {tuple(shapes.shape)}")
        if not all_finite(shapes):
            raise DataError("model: the data tensor has NaN/inf entries (complete it first)")
        d2, d3, n, _ = shapes.shape
        dtype = shapes.dtype if shapes.dtype in (torch.float32, torch.float64) else torch.float64
        flat = shapes.reshape(d2, d3, 3 * n)
        mean, D2, D3 = streamed_mode_covariances(flat)
        var_id, U2 = sorted_eigh(D2)
        var_exp, U3 = sorted_eigh(D3)
        blocks = list(column_blocks(d2 * d3, 3 * n))
        flops = float(d2 * d3) * 3 * n * (d2 + d3)
        m2, m3 = _ranks(var_id, var_exp, d2, d3, ranks, variance)
        U2, U3 = U2[:, :m2], U3[:, :m3]
        core = torch.empty(m2, m3, 3 * n, dtype=dtype)
        for cols in progress.bar(blocks, desc="model: core", unit="block", flops=flops):
            block = flat[:, :, cols].to(torch.float64) - mean[cols]
            core[:, :, cols] = torch.einsum("ied,ip,eq->pqd", block, U2, U3)
        core = core.reshape(m2, m3, n, 3)
        mean, U2, U3, var_id, var_exp = (t.to(dtype) for t in (mean, U2, U3, var_id, var_exp))
        return cls(mean.reshape(n, 3), core, U2, U3, var_id, var_exp, faces, landmark_indices)

    def truncated(self, ranks: Optional[Tuple[int, int]] = None, variance: Optional[float] = None) -> "MultilinearModel":
        """The model cut down to ``ranks`` = (m2, m3) or per mode to the fewest components explaining
        ``variance`` (as :meth:`from_tensor`, which gives the same model from the data)."""
        if (ranks is None) == (variance is None):
            raise ValueError("give ranks or variance (one of them)")
        d2, d3 = self.U_id.shape[0], self.U_exp.shape[0]
        m2, m3 = _ranks(self.var_id, self.var_exp, d2, d3, ranks, variance)
        if m2 > self.ranks[0] or m3 > self.ranks[1]:
            raise ValueError(f"ranks ({m2}, {m3}) exceed this model's {self.ranks}")
        return MultilinearModel(self.mean, self.core[:m2, :m3].clone(), self.U_id[:, :m2], self.U_exp[:, :m3],
                                self.var_id, self.var_exp, self.faces, self.landmark_set)

    def forward(self, w_id: torch.Tensor, w_exp: torch.Tensor) -> torch.Tensor:
        """Decode coefficients (paper eq. 2).

        Args:
            w_id: [B, m2] (or [m2]); w_exp: [B, m3] (or [m3]).
        Returns:
            [B, n, 3] shapes (or [n, 3] for unbatched input).
        """
        m2, m3 = self.core.shape[:2]
        single = w_id.ndim == 1
        if w_id.ndim not in (1, 2) or w_id.shape[-1] != m2 or w_exp.ndim != w_id.ndim or w_exp.shape[-1] != m3 \
                or (not single and w_id.shape[0] != w_exp.shape[0]):
            raise ValueError(f"MultilinearModel(w_id, w_exp): w_id must be [B, {m2}] or [{m2}] and w_exp [B, {m3}] "
                             f"or [{m3}] (this model's ranks), got {tuple(w_id.shape)} and {tuple(w_exp.shape)}")
        w_id, w_exp = w_id.reshape(-1, m2), w_exp.reshape(-1, m3)
        out = self.mean + torch.einsum("pqvc,bp,bq->bvc", self.core, w_id.to(self.core.dtype),
                                       w_exp.to(self.core.dtype))
        return out[0] if single else out

    def coefficient_distribution(self) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mean and standard deviation of the training coefficients per component, per mode."""
        return (self.U_id.mean(0), self.U_id.std(0, unbiased=False), self.U_exp.mean(0),
                self.U_exp.std(0, unbiased=False))

    def sample_coefficients(self, k: int, generator: Optional[torch.Generator] = None):
        """k random coefficient pairs from independent Gaussians fitted to the training coefficients."""
        mi, si, me, se = self.coefficient_distribution()
        zi = torch.randn(k, mi.numel(), generator=generator, dtype=self.core.dtype)
        ze = torch.randn(k, me.numel(), generator=generator, dtype=self.core.dtype)
        return mi + si * zi, me + se * ze

    def sample(self, k: int, generator: Optional[torch.Generator] = None) -> torch.Tensor:
        """[k, n, 3] random faces of the model."""
        return self(*self.sample_coefficients(k, generator))

    def save(self, path) -> None:
        """Save as ``.npz`` with keys mean, core, U_id, U_exp, var_id, var_exp, faces, format_version
        and, when known, the landmark set (landmark_indices, landmark_names, landmark_triangles,
        landmark_barycentric)."""
        from .io.atomic import atomic_write

        with atomic_write(path) as fh:  # streamed: the core is as large as the data tensor
            np.savez(fh, format_version=FORMAT_VERSION,
                     **{k: getattr(self, k).detach().cpu().numpy()
                        for k in ("mean", "core", "U_id", "U_exp", "var_id", "var_exp", "faces", "landmark_indices")
                        if getattr(self, k) is not None},
                     **({} if self.landmark_set is None else self.landmark_set.to_arrays()))

    @classmethod
    def load(cls, path) -> "MultilinearModel":
        from .io.atomic import read_npz

        path = Path(path)
        arr = read_npz(path, "model file")
        keys = ("mean", "core", "U_id", "U_exp", "var_id", "var_exp", "faces")
        absent = [k for k in keys if k not in arr]
        if absent:
            raise DataError(f"{path}: not a rmm_torch model (keys {absent} absent)")
        try:
            landmarks = LandmarkSet.from_arrays(arr)
            if landmarks is None and "landmark_indices" in arr:
                landmarks = torch.from_numpy(arr["landmark_indices"])
            return cls(*(torch.from_numpy(arr[k]) for k in keys), landmarks)
        except DataError as exc:
            raise DataError(f"{path}: {exc}") from None
