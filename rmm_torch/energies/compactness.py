"""E_C, multilinear compactness (paper eq. 4): (1/d2) ln det(D2 + delta I) + (1/d3) ln det(D3 + delta I)
of the mode covariances of the centred data tensor.

- :func:`compactness`: of a whole tensor [d2, d3, d1], differentiable (O(d1 N (d2 + d3)));
- :class:`GramCache`: the inner products of the current shapes, updated shape by shape (O(d1 N));
- :class:`ShapeCompactness`: E_C as a function of one shape, the others fixed, with its analytic
  gradient (O(d1 (d2 + d3)) per evaluation, the shape-wise pass's hot path).
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import torch

from ..model import mode_covariances
from ..streaming import centred_gram, centred_matvec, column_blocks

DELTA = 0.01  #: delta_2 = delta_3 of paper eq. 4


def logdet_spd(matrix: torch.Tensor) -> torch.Tensor:
    """log det of a symmetric positive-definite matrix (Cholesky; slogdet fallback)."""
    chol, info = torch.linalg.cholesky_ex(matrix)
    if int(info) == 0:
        return 2.0 * torch.log(torch.diagonal(chol)).sum()
    return torch.linalg.slogdet(matrix)[1]


def logdet_spd_numpy(matrix: np.ndarray) -> float:
    """:func:`logdet_spd` of a numpy matrix (the relabelling's small matrices, where numpy's per-call
    overhead is several times lower than torch's)."""
    try:
        return 2.0 * float(np.log(np.diagonal(np.linalg.cholesky(matrix))).sum())
    except np.linalg.LinAlgError:
        return float(np.linalg.slogdet(matrix)[1])


def compactness_from_covariances(D2: torch.Tensor, D3: torch.Tensor, delta2: float = DELTA,
                                 delta3: float = DELTA) -> torch.Tensor:
    """E_C = ln det(D2 + delta2 I) / d2 + ln det(D3 + delta3 I) / d3 (paper eq. 4).

    Always normalised by d2 and d3 (the paper's formula). The original tool instead drops
    eigenvalues below 1e-6 and divides by the number kept; the two agree whenever D2 and D3 have
    full rank, which is the normal case for faces (eigenvalues ~1e4-1e5 mm^2). On a rank-deficient
    mode a zero eigenvalue contributes the constant ln(delta) here, and delta keeps E_C finite.
    """
    d2, d3 = D2.shape[0], D3.shape[0]
    eye2 = torch.eye(d2, dtype=D2.dtype, device=D2.device)
    eye3 = torch.eye(d3, dtype=D3.dtype, device=D3.device)
    return logdet_spd(D2 + delta2 * eye2) / d2 + logdet_spd(D3 + delta3 * eye3) / d3


def compactness(data: torch.Tensor, delta2: float = DELTA, delta3: float = DELTA) -> torch.Tensor:
    """E_C of a data tensor [d2, d3, d1], centred by the mean over all d2*d3 shapes.

    Full recompute: O(d1 N (d2 + d3)). Differentiable in ``data``.
    """
    centred = data - data.mean(dim=(0, 1))
    return compactness_from_covariances(*mode_covariances(centred), delta2, delta3)


class GramCache:
    """Inner products of the current shapes, kept up to date shape by shape, over shared storage.

    ``values`` [N, d1] is the data tensor itself ([d2, d3, d1] viewed flat, slot k = i*d3 + e): a
    contiguous ``data`` is not copied, so a :class:`rmm_torch.stages.shapewise.DataTensor` and its
    cache hold one tensor between them. Kept from it: the fixed ``reference`` (the initial mean),
    the Gram matrix G = X X^T [N, N] of X = values - reference, identity sums A [d2, d1],
    expression sums B [d3, d1], the total S [d1] and R = X S [N] (the Gram row sums), all of X.
    The reference changes no covariance but keeps the Gram entries free of the cancellation of raw
    inner products (|x|^2 ~ 1e8 mm^2 against covariances ~ 1e4). A shape's change costs one pass
    over ``values``, O(d1 N) (:meth:`update`, or :meth:`refresh` after an in-place write).
    """

    def __init__(self, data: torch.Tensor):
        data = data.detach()
        self.d2, self.d3, self.d1 = data.shape
        self.values = data.reshape(self.d2 * self.d3, self.d1)
        # streamed over coordinates (float64 sums): no centred copy of the data, ever
        rows = torch.arange(self.values.shape[0], device=self.values.device)
        self.reference = torch.zeros(self.d1, dtype=self.values.dtype, device=self.values.device)
        self.A = torch.zeros(self.d2, self.d1, dtype=torch.float64, device=self.values.device)
        self.B = torch.zeros(self.d3, self.d1, dtype=torch.float64, device=self.values.device)
        grid = self.values.view(self.d2, self.d3, self.d1)
        for cols in column_blocks(self.values.shape[0], self.d1):
            block = grid[:, :, cols].to(torch.float64)
            reference = block.mean(dim=(0, 1)).to(self.values.dtype)
            block = block - reference.to(torch.float64)
            self.reference[cols] = reference
            self.A[:, cols] = block.sum(1)
            self.B[:, cols] = block.sum(0)
        # the Gram matrix, its row sums and the identity / expression sums stay float64 whatever the
        # data's dtype: E_C's small covariances are differences of them (float32 ones made the
        # Cholesky factorisation fail at 60 x 10 and 200 x 20)
        self.G = centred_gram(self.values, rows, self.reference, float64_products=True)[1]
        self._reference64 = self.reference.to(torch.float64)
        self.S = self.A.sum(0)
        self.R = self.G.sum(1)

    def slot(self, i: int, e: int) -> int:
        return i * self.d3 + e

    def shape(self, i: int, e: int) -> torch.Tensor:
        """Current shape (i, e) as [d1] (a view of the storage, original coordinates)."""
        return self.values[self.slot(i, e)]

    def centred(self, rows: torch.Tensor, out: Optional[torch.Tensor] = None) -> torch.Tensor:
        """[len(rows), d1] the rows ``rows`` (slot indices) of X = values - reference."""
        out = torch.index_select(self.values, 0, rows, out=out)
        return out.sub_(self.reference)

    def excluded_mean(self, i: int, e: int) -> torch.Tensor:
        """[d1] mean of all shapes but (i, e) (original coordinates), O(d1)."""
        k = self.slot(i, e)
        return ((self.S - (self.values[k] - self.reference)) / (self.values.shape[0] - 1)
                + self.reference).to(self.values.dtype)

    def update(self, i: int, e: int, y: torch.Tensor) -> None:
        """Write shape (i, e) = y [d1] (original coordinates) and update the inner products."""
        k = self.slot(i, e)
        previous = self.values[k].clone()
        self.values[k] = y.detach().reshape(-1)
        self.refresh(i, e, previous)

    def refresh(self, i: int, e: int, previous: torch.Tensor) -> None:
        """Shape (i, e) was written in place in ``values`` (e.g. by L-BFGS through its parameter);
        ``previous`` [d1] is what it held before. Updates the inner products."""
        k = self.slot(i, e)
        # float32: exact differences in float64 (float32 ones round at 1e-7 of 100 mm)
        new = self.values[k].to(torch.float64) - self._reference64
        diff = new - (previous.reshape(-1).to(torch.float64) - self._reference64)
        self.A[i] += diff
        self.B[e] += diff
        self.S += diff
        row = centred_matvec(self.values, self.reference, new)  # the only pass over the data
        # R_l = <x_l, S>: S moved by diff, and <x_l, diff> = new Gram row - old one (l != k)
        self.R += row - self.G[k]
        self.G[k, :] = row
        self.G[:, k] = row
        self.R[k] = torch.dot(new.to(torch.float64), self.S)

    def compactness(self, delta2: float = DELTA, delta3: float = DELTA) -> torch.Tensor:
        """E_C of the current tensor (float64) from the inner products: the Gram matrix centred by
        the current mean, G - R 1^T / N - 1 R^T / N + sum(R) / N^2, then D2 and D3 by partial
        traces. O(N^2) and no copy of the data (:func:`compactness` centres a copy of it)."""
        N = self.values.shape[0]
        centred = self.G - self.R[:, None] / N - self.R[None, :] / N + self.R.sum() / N ** 2
        G4 = centred.view(self.d2, self.d3, self.d2, self.d3)
        return compactness_from_covariances(torch.einsum("aebe->ab", G4) / self.d3,
                                            torch.einsum("aeaf->ef", G4) / self.d2, delta2, delta3)

    def data(self) -> torch.Tensor:
        """[d2, d3, d1] current tensor (original coordinates; a view of the storage)."""
        return self.values.view(self.d2, self.d3, self.d1)

    def state_dict(self) -> dict:
        """The inner products (not ``values``, which belong to the data tensor), bit for bit."""
        return {key: getattr(self, key) for key in ("reference", "G", "A", "B", "S", "R")}

    def load_state_dict(self, state: dict) -> None:
        for key in ("reference", "G", "A", "B", "S", "R"):
            dtype = self.values.dtype if key == "reference" else torch.float64
            setattr(self, key, state[key].to(self.values.device, dtype).clone())
        self._reference64 = self.reference.to(torch.float64)


class ShapeCompactness:
    """E_C as a function of one shape y = x_(i, j), all other shapes fixed.

    With the slot's own shape taken out, D2 and D3 depend on y only through p = (V yc, |yc|^2),
    yc = y - reference: V [m, d1] holds the m = 2 (d2 + d3) - 4 independent vectors (the other
    shapes of expression j and of identity i, the other identities' and expressions' sums) whose
    inner products with y move row/column i of D2, row/column j of D3 and the rank-one mean shift.
    Both covariances sit in one block-diagonal D = blockdiag(D2, D3) [s, s], s = d2 + d3, and

        D = C + U^T W + W^T U,   W = (p @ M).view(4, s),

    with C constant (fixed shapes, delta I included), U [4, s] the indicator rows (e_i, e_(d2+j),
    block-2 ones, block-3 ones) and M [m + 1, 4 s] linear: a rank-4 symmetric update. One
    evaluation is two [m, d1] mat-vecs, one [s, s] Cholesky factorisation and O(m s + s^2) small
    products: O(d1 (d2 + d3)), independent of N. Building costs one O(d1 m) copy, O(N (d2 + d3))
    reads of the Gram matrix and O(m^2 s) for the map M.
    ``__call__`` is differentiable in y (autograd gives the exact gradient of paper eq. 4, including
    the mean's dependence on y); :meth:`value_and_grad` is the same gradient in closed form.
    """

    def __init__(self, cache: GramCache, i: int, j: int, delta2: float = DELTA, delta3: float = DELTA):
        d2, d3, N = cache.d2, cache.d3, cache.d2 * cache.d3
        self.i, self.j, self.d2, self.d3, self.N = i, j, d2, d3, N
        self.delta2, self.delta3 = delta2, delta3
        self.reference = cache.reference
        self._reference64 = cache._reference64  # the cache keeps it in step with its reference
        # float64 whatever the data's dtype (V is O(d1 m), one shape's worth of work): p = V yc feeds
        # covariances regularised by delta = 0.01, below float32's rounding of mm^2 inner products
        opts = dict(dtype=torch.float64, device=cache.values.device)
        k = cache.slot(i, j)
        others_i = torch.tensor([a for a in range(d2) if a != i], dtype=torch.long, device=cache.values.device)
        others_j = torch.tensor([b for b in range(d3) if b != j], dtype=torch.long, device=cache.values.device)
        # A[others] and B[others] do not contain the slot; A[i], B[j] and S are sums of stored rows
        # one more row than V: the hot path writes y - reference there, so one mat-vec gives (V yc, |yc|^2)
        self._V_ext = torch.empty(2 * (d2 + d3) - 3, cache.d1, **opts)
        self.V = V = self._V_ext[:-1]
        # gathered in place (one copy, not two): the other identities' shapes of expression j, then
        # identity i's other expressions
        if cache.values.dtype == torch.float64:
            cache.centred(others_i * d3 + j, out=V[:d2 - 1])
            cache.centred(i * d3 + others_j, out=V[d2 - 1:d2 + d3 - 2])
        else:  # centred in float64: float32 differences round at 1e-7 of 100 mm, far above delta
            torch.sub(cache.values[others_i * d3 + j].to(torch.float64), self._reference64, out=V[:d2 - 1])
            torch.sub(cache.values[i * d3 + others_j].to(torch.float64), self._reference64, out=V[d2 - 1:d2 + d3 - 2])
        torch.index_select(cache.A, 0, others_i, out=V[d2 + d3 - 2:2 * d2 + d3 - 3])
        torch.index_select(cache.B, 0, others_j, out=V[2 * d2 + d3 - 3:])
        # constant part: the covariances without the slot (its Gram row and column zeroed)
        G4 = cache.G.view(d2, d3, d2, d3)
        gkk = cache.G[k, k]
        g2, g3 = G4[:, j, i, j], G4[i, :, i, j]
        D2 = G4.diagonal(dim1=1, dim2=3).sum(-1)  # sum_e G[(a, e), (b, e)]
        D2[i] -= g2
        D2[:, i] -= g2
        D2[i, i] += gkk
        D3 = G4.diagonal(dim1=0, dim2=2).sum(-1)  # sum_i G[(i, a), (i, b)]
        D3[j] -= g3
        D3[:, j] -= g3
        D3[j, j] += gkk
        row_sums = (cache.R - cache.G[k]).view(d2, d3).clone()  # Gram row sums without the slot
        row_sums[i, j] = 0
        total = cache.R.sum() - 2 * cache.R[k] + gkk
        z2 = -row_sums.sum(1) / (N * d3) + total / (2 * N ** 2)
        z3 = -row_sums.sum(0) / (N * d2) + total / (2 * N ** 2)
        C = torch.zeros(d2 + d3, d2 + d3, **opts)
        C[:d2, :d2] = D2 / d3 + z2[:, None] + z2[None, :] + delta2 * torch.eye(d2, **opts)
        C[d2:, d2:] = D3 / d2 + z3[:, None] + z3[None, :] + delta3 * torch.eye(d3, **opts)
        self.C = C
        s = d2 + d3
        U = torch.zeros(4, s, **opts)
        U[0, i] = 1
        U[1, d2 + j] = 1
        U[2, :d2] = 1
        U[3, d2:] = 1
        self.U = U
        m = self.V.shape[0]
        self.M = self._low_rank_factor(torch.eye(m + 1, **opts)).reshape(m + 1, 4 * s).contiguous()
        # hot-path layout (value_and_grad): W is written into rows 4-7 of [U; W; U], so that
        # D = C + [U; W]^T [W; U] is one addmm; M^T makes p -> W one mat-vec into that buffer
        self._UWU = torch.cat([U, torch.zeros(4, s, **opts), U])
        self._MT = self.M.T.contiguous()
        # dE/dD = blockdiag(D2^-1 / d2, D3^-1 / d3); every row of U lies in one block, so the block
        # weights move onto U's rows: dE/dp = M_w vec(U D^-1), M_w = M with rows (1/d2, 1/d3, 1/d2, 1/d3)
        # and U D^-1 = (D^-1 U^T)^T is one cholesky_solve
        row_weights = torch.tensor([1.0 / d2, 1.0 / d3, 1.0 / d2, 1.0 / d3], **opts).repeat_interleave(s)
        self._M_weighted = (self.M * row_weights).contiguous()
        self._UT = U.T.contiguous()
        self._p = torch.empty(m + 1, **opts)  # evaluation buffers of the hot path, and views of them
        self._yc, self._W_out = self._V_ext[-1], self._UWU[4:8].view(-1)
        self._UW_left, self._UW_right, self._V_extT = self._UWU[:8].T, self._UWU[4:], self._V_ext.T
        # y's gradient V^T (2 dE/dp[:-1]) + (4 dE/dp[-1]) yc is one mat-vec over [V; yc]
        self._grad_scale = torch.full((m + 1,), 2.0, **opts)
        self._grad_scale[-1] = 4.0
        self.diag_weights = torch.cat([torch.full((d2,), 2.0 / d2, **opts), torch.full((d3,), 2.0 / d3, **opts)])

    def _low_rank_factor(self, p: torch.Tensor) -> torch.Tensor:
        """W [..., 4, s] of D = C + U^T W + W^T U from p [..., m + 1] (linear; built once into M).

        With N = d2 d3 and the slot's sums pa (identities), pb (expressions), ps (all):
        D2 = D2_0 + (e_i c^T + c e_i^T + |y|^2 e_i e_i^T) / d3 - (r 1^T + 1 r^T) / d3 + mu 1 1^T,
        r = (pa + e_i (ps + |y|^2)) / N, mu = (2 ps + |y|^2) / N^2 (variable parts), likewise D3.
        """
        d2, d3, N, i, j = self.d2, self.d3, self.N, self.i, self.j
        col, row = p[..., :d2 - 1], p[..., d2 - 1:d2 + d3 - 2]
        a0, b0, yy = p[..., d2 + d3 - 2:2 * d2 + d3 - 3], p[..., 2 * d2 + d3 - 3:-1], p[..., -1:]
        zero = torch.zeros_like(yy)

        def insert(v, at, value):
            return torch.cat([v[..., :at], value, v[..., at:]], -1)

        srow, scol = row.sum(-1, keepdim=True), col.sum(-1, keepdim=True)
        ps = a0.sum(-1, keepdim=True) + srow
        pa, pb = insert(a0, i, srow), insert(b0, j, scol)
        ui = torch.zeros(d2, dtype=p.dtype, device=p.device)
        ui[i] = 1
        uj = torch.zeros(d3, dtype=p.dtype, device=p.device)
        uj[j] = 1
        mu = (2 * ps + yy) / N ** 2
        w2 = insert(col, i, zero) / d3 + yy * ui / (2 * d3)
        w3 = insert(row, j, zero) / d2 + yy * uj / (2 * d2)
        z2 = -(pa + ui * (ps + yy)) / (N * d3) + mu / 2
        z3 = -(pb + uj * (ps + yy)) / (N * d2) + mu / 2
        pad2, pad3 = torch.zeros_like(w3), torch.zeros_like(w2)
        return torch.stack([torch.cat([w2, pad2], -1), torch.cat([pad3, w3], -1),
                            torch.cat([z2, pad2], -1), torch.cat([pad3, z3], -1)], -2)

    def _inner(self, y: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(p [m + 1] = (V yc, |yc|^2), yc [d1]) with yc = y - reference."""
        yc = y.reshape(-1).to(torch.float64) - self._reference64
        return torch.cat([self.V @ yc, (yc @ yc).reshape(1)]), yc

    def _regularised(self, p: torch.Tensor) -> torch.Tensor:
        """blockdiag(D2 + delta2 I, D3 + delta3 I) [s, s] from p."""
        UW = self.U.T @ (p @ self.M).view(4, -1)
        return self.C + UW + UW.T

    def covariances(self, y: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(D2 [d2, d2], D3 [d3, d3]) with shape (i, j) = y ([d1] or [n, 3])."""
        D = self._regularised(self._inner(y)[0])
        d2 = self.d2
        eye2 = torch.eye(d2, dtype=D.dtype, device=D.device)
        eye3 = torch.eye(self.d3, dtype=D.dtype, device=D.device)
        return D[:d2, :d2] - self.delta2 * eye2, D[d2:, d2:] - self.delta3 * eye3

    def __call__(self, y: torch.Tensor) -> torch.Tensor:
        D = self._regularised(self._inner(y)[0])
        return logdet_spd(D[:self.d2, :self.d2]) / self.d2 + logdet_spd(D[self.d2:, self.d2:]) / self.d3

    def value_and_grad(self, y: torch.Tensor) -> Tuple[float, torch.Tensor]:
        """E_C and its analytic gradient (same shape as y), without autograd (the L-BFGS hot path).

        dE/dD = blockdiag(D2 + delta2 I, D3 + delta3 I)^-1 weighted by 1/d2, 1/d3; through the
        rank-4 update dE/dW = 2 U dE/dD, then dE/dp = M vec(dE/dW), then y's gradient
        V^T dE/dp[:-1] + 2 dE/dp[-1] yc (with p's last entry |yc|^2), i.e. [V; yc]^T (dE/dp) in
        the buffers' scaling. About ten torch calls: in situ each small call costs 10-30 us because the
        two passes over V evict the caches, so the layout is chosen to save calls.
        """
        if y.requires_grad:  # no graph: the gradient is closed-form
            y = y.detach()
        yc = torch.sub(y.reshape(-1).to(torch.float64), self._reference64, out=self._yc)  # the last row of [V; yc]
        p = torch.mv(self._V_ext, yc, out=self._p)
        torch.mv(self._MT, p, out=self._W_out)
        L = torch.linalg.cholesky(torch.addmm(self.C, self._UW_left, self._UW_right))
        # LAPACK returns D^-1 U^T column-major, so its transpose flattens without a copy
        g_p = torch.mv(self._M_weighted, torch.cholesky_solve(self._UT, L).T.reshape(-1))
        value = float(torch.dot(L.diagonal().log_(), self.diag_weights))  # L is not needed after this
        # a fresh tensor: the buffers are reused by the next evaluation
        grad = torch.mv(self._V_extT, g_p.mul_(self._grad_scale))
        return value, grad.view(y.shape).to(y.dtype)
