"""Completion beyond the paper: additive fit + low-rank multilinear interaction, self-validated.

Model (per coordinate, shared by all 3n coordinates)::

    x_ie = mu + a_i + b_e + T_ie,    T = Z x2 P2 P2^T x3 P3 P3^T

i.e. the least-squares additive estimate plus an identity x expression interaction of mode ranks
(r2, r3) (a Tucker model of the double-centred tensor). ``(0, 0)`` is the additive fit itself.

Why this estimator (measured on Surrey-model sets, see ``scripts/bench_completion.py``): the
additive fit already beats AVS, HaLRTC and the shape-wise E_C minimisation on full-rank data,
because it uses every registered shape, not just the slot's row and column; what it cannot
represent is how expressions depend on the person. The interaction term captures exactly that
when the data support it, and self-validation decides whether they do (ranks (0, 0) stay a
candidate, so the choice can only fall back to the additive fit, never below it in validated
error). Minimising E_C instead is the profile likelihood of a separable Gaussian model and
over-shrinks missing shapes on full-rank data (paper section 5.1 calls it over-compensation).

Fitting is EM with an exact inner step: for fixed subspaces P2, P3 the model is a linear
projector L on the N = d2 d3 slot index, and the EM fixed point x_u = (L x)_u solves
(I - L_uu) x_u = L_uo x_o directly; P2, P3 are then re-estimated from the filled residual (as in
HOOI) until they settle. Everything is linear in the registered shapes, so the whole fit runs on
their N_obs x N_obs Gram matrix: the result is a weight matrix W [N, N_obs] with
completed = W @ registered, and costs O(N^2 N_obs) per outer step, independent of n.

Self-validation hides random registered shapes (seeded folds that keep every identity and
expression observed), completes them from the rest, and measures the error against what it hid;
it never reads the hidden values while completing them.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import torch

from . import baselines
from .baselines import additive_design, additive_weights, avs_weights, two_way_weights
from .database import FaceDatabase
from .model import sorted_eigh
from . import progress
from .streaming import centred_gram, column_blocks

log = logging.getLogger(__name__)

Ranks = Tuple[int, int]


def _centring(d: int, dtype=torch.float64) -> torch.Tensor:
    return torch.eye(d, dtype=dtype) - 1.0 / d


def interaction_weights(registered: torch.Tensor, gram: torch.Tensor, ranks, max_outer: int = 20,
                        tol: float = 1e-7) -> torch.Tensor:
    """Completion weights W [N, N_obs] of the additive + rank-(r2, r3) interaction model.

    Args:
        registered: bool [d2, d3]; gram: [N_obs, N_obs] inner products of the registered shapes
            (any common offset removed), in slot order (k = i * d3 + e).
        ranks: (r2, r3) or (r2, r3, r1) interaction ranks of the identity, expression and
            coordinate modes; 0 in r2 or r3 gives the additive fit; r1 omitted = no coordinate truncation.
    """
    registered = registered.to(torch.bool)
    d2, d3 = registered.shape
    W = additive_weights(registered)
    r2, r3 = int(ranks[0]), int(ranks[1])
    r1 = int(ranks[2]) if len(ranks) > 2 else 0
    if r2 <= 0 or r3 <= 0:
        return W
    r2, r3 = min(r2, d2 - 1), min(r3, d3 - 1)
    if r1 <= 0:
        return _interaction_weights_kron(registered, gram, W, r2, r3, max_outer, tol)
    obs = registered.reshape(-1)
    u = (~obs).nonzero().squeeze(1)
    H = torch.kron(_centring(d2), _centring(d3))
    M_add = torch.eye(d2 * d3, dtype=torch.float64) - H
    scale = torch.diagonal(gram).mean().clamp_min(1e-300)
    prev_change = math.inf
    for it in range(max_outer):
        R = H @ W
        Kf = R @ gram @ R.T
        K = Kf.view(d2, d3, d2, d3)
        _, P2 = sorted_eigh(torch.einsum("aebe->ab", K))
        _, P3 = sorted_eigh(torch.einsum("iaib->ab", K))
        P2, P3 = P2[:, :r2], P3[:, :r3]
        proj = torch.kron(P2 @ P2.T, P3 @ P3.T)
        if r1 > 0:  # coordinate-mode projection, expressed on the slot side through the residual Gram
            _, V = sorted_eigh(Kf)
            proj = proj @ (V[:, :r1] @ V[:, :r1].T)
        L = M_add + proj @ H
        if u.numel() == 0:
            return W
        A = torch.eye(u.numel(), dtype=torch.float64) - L[u][:, u]
        rhs = L[u][:, obs]
        try:
            Wu = torch.linalg.solve(A, rhs)
        except RuntimeError:  # not identifiable at these ranks: minimum-norm solution
            Wu = torch.linalg.lstsq(A, rhs, driver="gelsd").solution
        delta = Wu - W[u]
        change = float(torch.einsum("ua,ab,ub->", delta, gram, delta) / (scale * u.numel()))
        W = W.clone()
        W[u] = Wu
        if change < tol or (change >= prev_change and it > 10):
            break
        prev_change = change
    return W


def _double_centre(M: torch.Tensor, d2: int, d3: int) -> torch.Tensor:
    """H M for M [N, k] with H = kron(C_d2, C_d3) (centring over identities and expressions), O(N k)."""
    V = M.reshape(d2, d3, -1)
    V = V - V.mean(0, keepdim=True)
    V = V - V.mean(1, keepdim=True)
    return V.reshape(d2 * d3, -1)


def _interaction_weights_kron(registered, gram, W, r2: int, r3: int, max_outer: int, tol: float) -> torch.Tensor:
    """The EM of :func:`interaction_weights` without N x N matrices; [N, N_obs] (see
    :func:`interaction_unknown_weights`, which does the work)."""
    u, Wu = interaction_unknown_weights(registered, gram, r2, r3, max_outer, tol, W)
    W = W.clone()
    W[u] = Wu
    return W


def _additive_unknown_rows(registered: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Rows ``u`` [U] of :func:`additive_weights` (U x N_obs), without the N x N_obs matrix."""
    design = additive_design(*registered.shape)
    return design[u] @ torch.linalg.pinv(design[registered.reshape(-1)])


#: above this many registered shapes and from LOW_RANK_EM_UNKNOWN unknown slots, the interaction
#: EM uses the Gram matrix's top eigenpairs (:func:`gram_factor`) for the unknown rows' products
#: instead of the whole matrix. The factorisation, O(N_obs^2 k) once, costs by flop count about as
#: much as 8 EM iterations with the whole matrix when U = k, so with fewer unknown slots it may not pay; at U = k
#: it did (scripts/bench_em.py, 200 x 20 x 3600, 400 unknown: 2.3-3.3 s against 3.9-10.2 s)
LOW_RANK_EM_ABOVE = 3000
LOW_RANK_EM_UNKNOWN = 400
#: how many eigenpairs it keeps
LOW_RANK_EM_COMPONENTS = 400


def gram_factor(gram: torch.Tensor, components: int = LOW_RANK_EM_COMPONENTS, seed: int = 0
                ) -> Tuple[torch.Tensor, torch.Tensor, float]:
    """(V [N_obs, k], eigenvalues [k], the share of the trace they leave out) of the Gram matrix's
    top k eigenpairs, by a seeded randomised range finder with power iterations (torch.svd_lowrank):
    O(N_obs^2 k), against the EM's O(U N_obs^2) per iteration with the whole matrix."""
    k = min(int(components), gram.shape[0])
    state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        V, lam, _ = torch.svd_lowrank(gram, q=k, niter=3)
    finally:
        torch.random.set_rng_state(state)
    total = float(torch.diagonal(gram).sum())
    left_out = max(0.0, 1.0 - float(lam.sum()) / total) if total > 0 else 0.0
    return V, lam, left_out


def interaction_unknown_weights(registered: torch.Tensor, gram: torch.Tensor, r2: int, r3: int,
                                max_outer: int = 20, tol: float = 1e-7, start: Optional[torch.Tensor] = None,
                                low_rank_above: int = LOW_RANK_EM_ABOVE) -> Tuple[torch.Tensor, torch.Tensor]:
    """(unknown slots u long [U], their completion weights [U, N_obs]) of the additive + rank-(r2, r3)
    interaction model, by the EM of :func:`interaction_weights`.

    H and the projection are Kronecker products (kron(C2, C3), kron(Q2, Q3)), so H W is a double
    centring, the mode covariances of the fitted tensor come from (H W G) and H W, and only the
    unknown rows of the fixed-point map L are formed. W's registered rows are unit rows and are
    never stored: the mode covariances are summed over blocks of W's columns, so the memory is the
    Gram matrix plus O(U N_obs), and each iteration costs O(U N_obs^2 + d2 d3 N_obs (d2 + d3)).
    ``start``: full weights [N, N_obs] to start from (default: the additive fit's).

    Above ``low_rank_above`` registered shapes (and from LOW_RANK_EM_UNKNOWN unknown slots; 0:
    always), the Gram matrix is replaced by its top k eigenpairs (:func:`gram_factor`, once): it
    enters the EM only through the two mode covariances, whose leading subspaces the fit keeps, and
    with W G W' = (W V) diag(lam) (W V)' an iteration costs O(U N_obs k + d2 d3 k (d2 + d3)) instead
    of O(U N_obs^2 + d2 d3 N_obs (d2 + d3)); exact where the Gram matrix has rank <= k.
    """
    registered = registered.to(torch.bool)
    d2, d3 = registered.shape
    obs = registered.reshape(-1)
    u = (~obs).nonzero().squeeze(1)
    obs_rows = obs.nonzero().squeeze(1)
    n_obs = obs_rows.numel()
    dtype = torch.float64
    Wu = start[u].to(dtype) if start is not None else _additive_unknown_rows(registered, u)
    if u.numel() == 0:
        return u, Wu
    C2, C3 = _centring(d2, dtype), _centring(d3, dtype)
    a_u, e_u = u // d3, u % d3
    base = -(C2[a_u][:, :, None] * C3[e_u][:, None, :]).reshape(u.numel(), -1)  # rows u of -kron(C2, C3)
    base[torch.arange(u.numel()), u] += 1.0  # rows u of M_add = I - H
    low_rank = n_obs > low_rank_above and u.numel() >= min(LOW_RANK_EM_UNKNOWN, low_rank_above)
    if low_rank:
        t0 = time.perf_counter()
        V, lam, left_out = gram_factor(gram, LOW_RANK_EM_COMPONENTS)
        _log_long("interaction EM: top %d eigenpairs of the %d x %d Gram matrix (%.2g of its trace left out) "
                  "in %.1f s", lam.numel(), n_obs, n_obs, left_out, time.perf_counter() - t0)
        WuV = Wu @ V  # [U, k]: W G W' = (W V) diag(lam) (W V)', the registered rows of W V are V's
        flops = float(u.numel()) * n_obs * lam.numel() + float(d2 * d3) * lam.numel() * (d2 + d3)
    else:
        WGu = Wu @ gram
        flops = float(u.numel()) * n_obs ** 2 + float(d2 * d3) * n_obs * (d2 + d3)
    scale = torch.diagonal(gram).mean().clamp_min(1e-300)
    prev_change = math.inf
    for it in progress.bar(range(max_outer), desc=f"interaction EM ({r2}, {r3})", unit="iteration", flops=flops):
        if low_rank:
            WV = torch.zeros(d2 * d3, lam.numel(), dtype=dtype)
            WV[obs_rows] = V
            WV[u] = WuV
            Z = _double_centre(WV, d2, d3).view(d2, d3, -1)  # H W V
            Zl = Z * lam
            D2 = torch.einsum("aej,bej->ab", Zl, Z)
            D3 = torch.einsum("aej,afj->ef", Zl, Z)
        else:
            D2 = torch.zeros(d2, d2, dtype=dtype)
            D3 = torch.zeros(d3, d3, dtype=dtype)
            for cols in column_blocks(2 * d2 * d3, n_obs):
                width = cols.stop - cols.start
                Wc = torch.zeros(d2 * d3, width, dtype=dtype)
                Wc[obs_rows[cols], torch.arange(width)] = 1.0
                Wc[u] = Wu[:, cols]
                WGc = torch.zeros(d2 * d3, width, dtype=dtype)
                WGc[obs_rows] = gram[:, cols]
                WGc[u] = WGu[:, cols]
                R = _double_centre(Wc, d2, d3).view(d2, d3, -1)
                RG = _double_centre(WGc, d2, d3).view(d2, d3, -1)
                D2 += torch.einsum("aek,bek->ab", RG, R)
                D3 += torch.einsum("aek,afk->ef", RG, R)
        _, P2 = sorted_eigh(D2)
        _, P3 = sorted_eigh(D3)
        Q2 = P2[:, :r2] @ P2[:, :r2].T @ C2
        Q3 = P3[:, :r3] @ P3[:, :r3].T @ C3
        Lu = base + (Q2[a_u][:, :, None] * Q3[e_u][:, None, :]).reshape(u.numel(), -1)
        A = torch.eye(u.numel(), dtype=dtype) - Lu[:, u]
        rhs = Lu[:, obs]
        try:
            Wu_new = torch.linalg.solve(A, rhs)
        except RuntimeError:  # not identifiable at these ranks: minimum-norm solution
            Wu_new = torch.linalg.lstsq(A, rhs, driver="gelsd").solution
        if low_rank:
            WuV_new = Wu_new @ V
            step = WuV_new - WuV
            change = float((step * step * lam).sum() / (scale * u.numel()))
            WuV = WuV_new
        else:
            WGu_new = Wu_new @ gram
            change = float(torch.einsum("ua,ua->", Wu_new - Wu, WGu_new - WGu) / (scale * u.numel()))
            WGu = WGu_new
        Wu = Wu_new
        if change < tol or (change >= prev_change and it > 10):
            break
        prev_change = change
    return u, Wu


# ---------------------------------------------------------------------------------- estimators
@dataclass(frozen=True)
class Estimator:
    """A linear completion method: ``kind`` in {avs, two_way, additive, interaction}."""

    kind: str
    ranks: Ranks = (0, 0)

    def weights(self, registered: torch.Tensor, gram: torch.Tensor) -> torch.Tensor:
        if self.kind == "avs":
            return avs_weights(registered)
        if self.kind == "two_way":
            return two_way_weights(registered)
        if self.kind == "additive" or (self.kind == "interaction" and min(self.ranks) == 0):
            return additive_weights(registered)
        if self.kind == "interaction":
            return interaction_weights(registered, gram, self.ranks)
        raise ValueError(f"unknown estimator kind '{self.kind}'")

    def unknown_weights(self, registered: torch.Tensor, gram: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(unknown slots u long [U] in slot order, their rows of :meth:`weights` [U, N_obs]); the
        interaction model never forms the N x N_obs matrix."""
        registered = registered.to(torch.bool)
        if self.kind == "interaction" and min(self.ranks) > 0:
            d2, d3 = registered.shape
            r2, r3 = min(int(self.ranks[0]), d2 - 1), min(int(self.ranks[1]), d3 - 1)
            if r2 > 0 and r3 > 0:
                if len(self.ranks) > 2 and int(self.ranks[2]) > 0:
                    W = interaction_weights(registered, gram, self.ranks)
                    u = (~registered).reshape(-1).nonzero().squeeze(1)
                    return u, W[u]
                return interaction_unknown_weights(registered, gram, r2, r3)
        u = (~registered).reshape(-1).nonzero().squeeze(1)
        if self.kind in ("additive", "interaction"):
            baselines.check_connected(registered)
            return u, _additive_unknown_rows(registered, u)
        return u, self.weights(registered, gram)[u]

    def __str__(self):
        return f"interaction{self.ranks}" if self.kind == "interaction" and min(self.ranks) > 0 else (
            "additive" if self.kind == "interaction" else self.kind)


def registered_rows(db: FaceDatabase) -> Tuple[torch.Tensor, torch.Tensor]:
    """(the shapes as a view [N, d1] in slot order k = i * d3 + e, the registered rows long [N_obs])."""
    d2, d3 = db.registered.shape
    return db.shapes.reshape(d2 * d3, -1), db.registered.reshape(-1).nonzero().squeeze(1)


def registered_gram(db: FaceDatabase) -> Tuple[torch.Tensor, torch.Tensor]:
    """(mean [d1] of the registered shapes, their centred Gram matrix [N_obs, N_obs]), both float64,
    streamed over coordinates (:func:`centred_gram`)."""
    return centred_gram(*registered_rows(db))


def apply_weights(weights: torch.Tensor, flat: torch.Tensor, rows: torch.Tensor, out: torch.Tensor,
                  offset: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``out`` [H, d1] = weights [H, R] @ (flat[rows] - offset), block by block over coordinates
    (no copy of ``flat[rows]``); float64 arithmetic, written in ``out``'s dtype."""
    weights = weights.to(torch.float64)
    shift = None if offset is None else weights.sum(1, keepdim=True)
    blocks = list(column_blocks(rows.numel(), flat.shape[1]))
    flops = float(weights.shape[0]) * rows.numel() * flat.shape[1]
    for cols in progress.bar(blocks, desc="completing", unit="block", flops=flops):
        block = weights @ flat[rows, cols].to(torch.float64)
        if shift is not None:
            block -= shift * offset[cols]
        out[:, cols] = block
    return out


def _log_long(message: str, *args) -> None:
    """Log a step's time (its last argument) at INFO when it took more than 5 s, else at DEBUG."""
    log.log(logging.INFO if args[-1] > 5 else logging.DEBUG, message, *args)


def complete(db: FaceDatabase, estimator: Estimator, gram: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Complete every unregistered slot with a linear estimator; [d2, d3, n, 3] in the database's
    dtype, registered slots unchanged (bit for bit).

    ``gram``: the registered shapes' Gram matrix from :func:`registered_gram`, if already computed.
    Memory: the result plus the weights; the unknown rows are computed block by block.
    """
    d2, d3, n, _ = db.shapes.shape
    flat, rows = registered_rows(db)
    t0 = time.perf_counter()
    if gram is None:
        _, gram = registered_gram(db)
        _log_long("completion: Gram matrix of %d registered shapes in %.1f s", rows.numel(), time.perf_counter() - t0)
    t1 = time.perf_counter()
    unknown, Wu = estimator.unknown_weights(db.registered, gram)
    _log_long("completion: %s weights of %d unknown slots in %.1f s", estimator, unknown.numel(),
              time.perf_counter() - t1)
    t1 = time.perf_counter()
    out = db.shapes.clone(memory_format=torch.contiguous_format)
    if unknown.numel():
        values = torch.empty(unknown.numel(), flat.shape[1], dtype=db.shapes.dtype)
        out.view(d2 * d3, -1)[unknown] = apply_weights(Wu, flat, rows, values)
    _log_long("completion: %d shapes of %d vertices in %.1f s", unknown.numel(), n, time.perf_counter() - t1)
    return out


def residual_subspace(db: FaceDatabase, components: int = 50, rel_tol: float = 1e-9, dense_up_to: int = 3000,
                      centred: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """Where completed shapes are uncertain: principal directions of what the least-squares
    additive fit leaves unexplained in the registered shapes (the identity x expression
    interaction, predictable or not), with their variances.

    R = P X_obs with P = I - Q Q^T the projector off the additive design's column space (Q its
    orthonormal basis [N_obs, d2 + d3 - 1]); from P G P, G the Gram matrix (O(N_obs^2 d1)),
    directions u_k = R^T v_k / s_k and variances s_k^2 / dof, dof = N_obs minus the additive
    fit's rank (the residuals' degrees of freedom, so the variances are unbiased). Used as the
    Gaussian prior of a scan fit (:func:`rmm_torch.scans.fit_subspace`).

    Memory: the one N_obs^2 Gram matrix, projected in place (rank-r updates, never the N_obs^2
    projector). Time beyond the Gram matrix: a dense eigendecomposition up to ``dense_up_to``
    registered shapes, else the top ``components`` eigenpairs by Lanczos (scipy ``eigsh``,
    O(N_obs^2) per iteration instead of O(N_obs^3)). ``centred``: (mean, Gram matrix) of the
    registered shapes from :func:`registered_gram`, when already computed; the Gram matrix is
    consumed (projected in place).

    Returns:
        (basis [K, n, 3] orthonormal over the 3n coordinates, variances [K] in mm^2), K <= ``components``,
        only directions holding more than ``rel_tol`` of the registered shapes' total variation (the
        rest is rounding); K = 0 when nothing is left (e.g. exactly additive data).
    """
    d2, d3, n, _ = db.shapes.shape
    registered = db.registered.reshape(-1)
    flat, rows = registered_rows(db)
    mean, gram = centred if centred is not None else centred_gram(flat, rows)
    total = float(gram.trace())
    A = additive_design(d2, d3)[registered]
    U, S, _ = torch.linalg.svd(A, full_matrices=False)
    Q = U[:, S > S.max() * max(A.shape) * torch.finfo(torch.float64).eps]
    dof = max(int(registered.sum()) - Q.shape[1], 1)
    GQ = gram @ Q
    # P G P = G - Q (G Q)^T - (G Q) Q^T + Q (Q^T G Q) Q^T, in place
    gram.addmm_(Q, GQ.T, alpha=-1.0).addmm_(GQ, Q.T, alpha=-1.0).addmm_(Q @ (Q.T @ GQ), Q.T)
    del GQ
    k = min(components, gram.shape[0])
    if gram.shape[0] <= dense_up_to or k >= gram.shape[0] - 1:
        vals, vecs = sorted_eigh(gram)
        vals, vecs = vals[:k], vecs[:, :k]
    else:
        from scipy.sparse.linalg import eigsh

        w, v = eigsh(gram.numpy(), k=k, which="LA")
        order = torch.from_numpy(w).argsort(descending=True)
        vals, vecs = torch.from_numpy(w)[order].clamp_min(0), torch.from_numpy(v)[:, order]
        signs = torch.sign(vecs[vecs.abs().argmax(dim=0), torch.arange(k)])
        vecs = vecs * torch.where(signs == 0, torch.ones_like(signs), signs)
    del gram
    keep = vals > rel_tol * total
    vals, vecs = vals[keep], vecs[:, keep]
    vecs = vecs - Q @ (Q.T @ vecs)  # P v (v already lies in P's range up to rounding)
    weights = vecs.T / vals.sqrt()[:, None]
    basis = apply_weights(weights, flat, rows, torch.empty(weights.shape[0], flat.shape[1], dtype=torch.float64), mean)
    return basis.reshape(-1, n, 3), vals / dof


# ---------------------------------------------------------------------------------- self-validation
def validation_folds(registered: torch.Tensor, folds: int = 10, fraction: float = 0.05, seed: int = 0
                     ) -> List[torch.Tensor]:
    """Seeded folds of registered slots to hide (bool [d2, d3] each).

    Each fold hides about ``fraction`` of all slots (at least one), drawn so that every identity
    and expression keeps a registered shape; folds are disjoint while slots remain.
    """
    registered = registered.to(torch.bool)
    d2, d3 = registered.shape
    gen = torch.Generator().manual_seed(seed)
    size = max(1, int(round(fraction * d2 * d3)))
    pool = [tuple(x) for x in registered.nonzero().tolist()]
    pool = [pool[k] for k in torch.randperm(len(pool), generator=gen).tolist()]
    out = []
    used = set()
    for _ in range(folds):
        hide = torch.zeros_like(registered)
        keep = registered.clone()
        for slot in pool:
            if hide.sum() >= size:
                break
            i, e = slot
            if slot in used or keep[i].sum() <= 1 or keep[:, e].sum() <= 1:
                continue
            hide[i, e], keep[i, e] = True, False
            used.add(slot)
        if not hide.any():
            break
        out.append(hide)
    return out


def validation_identities(registered: torch.Tensor, max_shapes: int, seed: int = 0) -> Optional[torch.Tensor]:
    """The identities self-validation runs on: None (all) when the database has at most
    ``max_shapes`` slots; otherwise a seeded random subset of max(3, max_shapes // d3) identities
    (sorted), grown until every expression has a registered shape in it.

    Why a subset: the validation's EM costs O(|hidden + missing| N_obs^2) per fold, rank and
    iteration, cubic in N = d2 d3, while what it decides (two ranks) needs a few thousand shapes,
    not all of them; the chosen ranks then apply to the whole database (README, Scale).
    """
    registered = registered.to(torch.bool)
    d2, d3 = registered.shape
    if d2 * d3 <= max_shapes or d2 <= 3:
        return None
    size = max(3, max_shapes // d3)
    # its own stream (offset from the folds' seed), so the subset does not follow the fold draws
    order = torch.randperm(d2, generator=torch.Generator().manual_seed(seed + 65537)).tolist()
    chosen = order[:size]
    covered = registered[chosen].any(0)
    for i in order[size:]:
        if covered.all():
            break
        if (registered[i] & ~covered).any():
            chosen.append(i)
            covered |= registered[i]
    return torch.tensor(sorted(chosen), dtype=torch.long)


def rank_grid(d2: int, d3: int, max_rank: int = 24) -> Tuple[List[int], List[int]]:
    """The interaction ranks self-validation searches: r2 on a doubling grid up to ``max_rank``
    (and d2 - 1), r3 = 1 .. d3 - 1."""
    grid2 = sorted({r for r in [1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64] if r < d2 - 1 and r <= max_rank} | {d2 - 1})
    return grid2, list(range(1, d3))


#: what the self-validation can rank estimators by (SelfValidator.score)
VALIDATION_SCORES = ("typical", "rms")
#: the share of hidden shapes, best predicted first, whose errors make the typical error
TYPICAL_SHARE = 0.75


@dataclass
class ValidationReport:
    """What self-validation measured."""

    chosen: Estimator
    estimated_median_error: float  # mm, median per-vertex error of the chosen estimator on hidden shapes
    estimated_mean_error: float
    scores: Dict[str, float] = field(default_factory=dict)  # per candidate: its score (mm, SelfValidator.score)
    folds: int = 0
    hidden_per_fold: float = 0.0
    identities: int = 0  # identities it ran on (0: all of them)
    score: str = "typical"  # what the candidates were ranked by

    def as_dict(self) -> dict:
        return {"chosen": str(self.chosen), "estimated_median_error_mm": self.estimated_median_error,
                "estimated_mean_error_mm": self.estimated_mean_error, "candidate_score_mm": self.scores,
                "folds": self.folds, "hidden_per_fold": self.hidden_per_fold,
                "identities_validated": self.identities or "all", "score": self.score}


class SelfValidator:
    """k-fold hide-and-complete validation of linear estimators on one database."""

    def __init__(self, db: FaceDatabase, folds: int = 5, fraction: float = 0.05, seed: int = 0, margin: float = 0.05,
                 identities: Optional[torch.Tensor] = None, score: str = "typical"):
        """``identities``: long [S] the identities to validate on (all their expressions), e.g. a
        subset of a large database (:func:`validation_identities`); default all. Slots (i, e)
        in ``hide`` masks, ``registered`` and ``obs_index`` are then positions in that subset.
        ``score``: what estimators are ranked by, ``"typical"`` or ``"rms"`` (:meth:`score`)."""
        if score not in VALIDATION_SCORES:
            raise ValueError(f"self-validation score must be one of {VALIDATION_SCORES}, got {score!r}")
        self.db = db
        self.margin = margin
        self.score_name = score
        d2, d3, n, _ = db.shapes.shape
        self.n = n
        self.identities = (torch.arange(d2) if identities is None
                           else torch.as_tensor(identities, dtype=torch.long).reshape(-1))
        self.registered = db.registered[self.identities]
        slots = self.registered.nonzero()
        # no copy of the data: the shapes stay in db (replace writes there), the Gram matrix is streamed
        self.flat = db.shapes.reshape(d2 * d3, -1)
        self.rows = self.identities[slots[:, 0]] * d3 + slots[:, 1]
        self.mean, self.gram = centred_gram(self.flat, self.rows)  # mean: the offset of every prediction
        self.obs_index = torch.full(tuple(self.registered.shape), -1, dtype=torch.long)
        self.obs_index[self.registered] = torch.arange(slots.shape[0])
        self.folds = validation_folds(self.registered, folds, fraction, seed)
        self._cache: Dict[Tuple[str, Estimator], float] = {}  # (score name, estimator) -> score
        self._errors: Dict[Estimator, torch.Tensor] = {}  # per-hidden-shape errors

    def _fold_weights(self, est: Estimator, hide: torch.Tensor):
        keep = self.registered & ~hide
        kept_idx = self.obs_index[keep]
        u, Wu = est.unknown_weights(keep, self.gram[kept_idx][:, kept_idx])
        position = torch.full((keep.numel(),), -1, dtype=torch.long)
        position[u] = torch.arange(u.numel())
        return Wu[position[hide.reshape(-1).nonzero().squeeze(1)]], kept_idx, self.obs_index[hide]

    def hidden_errors(self, est: Estimator) -> torch.Tensor:
        """[H] float64 each hidden shape's RMS per-vertex error (mm) under ``est``, fold by fold,
        from Gram blocks: |W x_kept - x_hidden|^2 = W G_kk W' - 2 W G_kh + G_hh, no coordinates."""
        if est in self._errors:
            return self._errors[est]
        per = []
        for hide in self.folds:
            Wh, kept_idx, hid_idx = self._fold_weights(est, hide)
            Gkk = self.gram[kept_idx][:, kept_idx]
            Gkh = self.gram[kept_idx][:, hid_idx]
            sq = torch.einsum("ha,ab,hb->h", Wh, Gkk, Wh) - 2 * torch.einsum("ha,ah->h", Wh, Gkh) \
                + torch.diagonal(self.gram)[hid_idx]
            per.append((sq.clamp_min(0) / self.n).sqrt())
        errors = torch.cat(per) if per else torch.zeros(0, dtype=torch.float64)
        self._errors[est] = errors
        return errors

    def rms_error(self, est: Estimator) -> float:
        """Root-mean-square per-vertex error (mm) over all hidden shapes."""
        errors = self.hidden_errors(est)
        return math.sqrt(float((errors ** 2).mean())) if errors.numel() else 0.0

    def typical_error(self, est: Estimator) -> float:
        """Mean RMS per-vertex error (mm) of the three quarters of hidden shapes ``est`` predicts
        best: the typical shape's error, without the quarter that decides an RMS (below)."""
        errors = self.hidden_errors(est).sort().values
        keep = max(1, math.ceil(TYPICAL_SHARE * errors.numel()))
        return float(errors[:keep].mean()) if errors.numel() else 0.0

    def score(self, est: Estimator, score: Optional[str] = None) -> float:
        """What :meth:`choose` ranks by (mm): :meth:`typical_error` (``score="typical"``) or
        :meth:`rms_error` (``"rms"``). A few shapes that every estimator predicts badly (an
        unusual face, an idiosyncratic expression) dominate an RMS and hide an interaction's gain on
        the others: Surrey-model 20 x 17, harder variant, 25% missing, seeds 1-3, the RMS chose ranks
        at 0.99 / 1.68 / 1.87 mm, the typical error 0.70 / 0.79 / 0.68 (the best rank: 0.70 / 0.79 /
        0.68). The RMS is for stages that compare *every* shape with its prediction.
        ``score``: the validator's own (``score=`` at construction) by default."""
        name = score or self.score_name
        if (name, est) not in self._cache:
            self._cache[name, est] = self.rms_error(est) if name == "rms" else self.typical_error(est)
        return self._cache[name, est]

    def centred(self, positions: torch.Tensor) -> torch.Tensor:
        """[R, d1] float64 registered shapes number ``positions`` (long [R], registered order) minus ``mean``."""
        return self.flat[self.rows[positions]].to(torch.float64) - self.mean

    def replace(self, i: int, e: int, shape: torch.Tensor) -> None:
        """Put ``shape`` [n, 3] into registered slot (i, e) of the validator's database (in place)
        and its row and column of the Gram matrix, O(N d1) instead of a new O(N^2 d1) Gram matrix.
        The offset ``mean`` is kept; the estimators are shift-equivariant (their weights sum to one
        per slot), so the predictions equal those of a validator built afresh (tested)."""
        position = (self.identities == i).nonzero()
        r = int(self.obs_index[int(position[0, 0]), e]) if position.numel() else -1
        if r < 0:
            raise ValueError(f"slot ({i}, {e}) is not a registered slot of this validator")
        row_index = int(self.rows[r])
        self.flat[row_index] = shape.reshape(-1).to(self.flat.dtype)
        x = self.flat[row_index].to(torch.float64) - self.mean
        row = torch.zeros(self.rows.numel(), dtype=torch.float64)
        for cols in column_blocks(self.rows.numel(), self.flat.shape[1]):
            row += (self.flat[self.rows, cols].to(torch.float64) - self.mean[cols]) @ x[cols]
        self.gram[r, :] = row
        self.gram[:, r] = row
        self._cache.clear()
        self._errors.clear()

    def predict_hidden(self, est: Estimator, hide: torch.Tensor) -> torch.Tensor:
        """[H, d1] float64 the registered shapes in ``hide`` (bool [d2, d3], slot order) completed by
        ``est`` from the other registered shapes, centred by ``mean`` (add it for coordinates)."""
        Wh, kept_idx, _ = self._fold_weights(est, hide)
        return apply_weights(Wh, self.flat, self.rows[kept_idx],
                             torch.empty(Wh.shape[0], self.flat.shape[1], dtype=torch.float64), self.mean)

    def vertex_errors(self, est: Estimator) -> torch.Tensor:
        """Per-vertex distances (mm) of all hidden shapes completed by ``est`` [H, n]."""
        out = []
        for hide in self.folds:
            pred = self.predict_hidden(est, hide)
            out.append((pred - self.centred(self.obs_index[hide])).view(pred.shape[0], -1, 3).norm(dim=-1))
        return torch.cat(out) if out else torch.zeros(0, self.n)

    def choose(self, candidates: Optional[Sequence[Estimator]] = None, max_rank: int = 24,
               score: Optional[str] = None) -> ValidationReport:
        """Pick the estimator with the lowest validated :meth:`score` (``score``: which one; the
        validator's own by default; a second choice by another score reuses the folds' errors).

        Without explicit candidates: the additive fit, then a coordinate search over interaction
        ranks (r3 = 1..d3-1, r2 on a doubling grid up to ``max_rank``), stopping along a direction
        once the validated error rises.
        """
        name = score or self.score_name
        if name not in VALIDATION_SCORES:
            raise ValueError(f"self-validation score must be one of {VALIDATION_SCORES}, got {name!r}")
        if not self.folds:
            est = Estimator("additive")
            return ValidationReport(est, float("nan"), float("nan"), {}, 0, 0.0, score=name)
        if candidates is None:
            best = self._search(max_rank, name)
        else:
            best = min(candidates, key=lambda est: self.score(est, name))
        dist = self.vertex_errors(best)
        scores = {str(k): v for (n, k), v in sorted(self._cache.items(), key=lambda kv: kv[1]) if n == name}
        subset = self.identities.numel() < self.db.num_identities
        if subset and best.kind == "interaction" and best.ranks[0] >= self.identities.numel() - 1:
            best = Estimator("interaction", (self.db.num_identities - 1,) + tuple(best.ranks[1:]))  # full mode
        return ValidationReport(best, float(dist.median()), float(dist.mean()), scores, len(self.folds),
                                sum(int(f.sum()) for f in self.folds) / len(self.folds),
                                self.identities.numel() if subset else 0, name)

    def identifiable_core(self) -> int:
        """Interaction ranks (r2, r3) with r2 r3 below this are offered: per coordinate the rank-(r2,
        r3) interaction has an r2 x r3 core, which the fold with the fewest kept shapes determines
        only if it has more interaction residuals than that (its kept shapes less the additive fit's
        d2 + d3 - 1 parameters). At or above it the hidden shapes are not determined: on Surrey 12 x 6
        (10% missing) the ranks (11, 5) and (11, 4) validated at 7e5 and 2e5 mm."""
        d2, d3 = self.registered.shape
        kept = min(int((self.registered & ~hide).sum()) for hide in self.folds)
        return kept - (d2 + d3 - 1)

    def _search(self, max_rank: int, score: str) -> Estimator:
        """Additive fit, then the two edges of the rank grid (full identity mode with r3 = 1..d3-1,
        full expression mode with r2 on a doubling grid), then a local coordinate search around
        the best of those."""
        d2, d3 = self.registered.shape
        grid2, grid3 = rank_grid(d2, d3, max_rank)
        best = Estimator("interaction", (0, 0))
        best_err = self.score(best, score)
        if d2 < 2 or d3 < 2:
            return best
        limit = self.identifiable_core()

        def determined(a, b):
            return grid2[a] * grid3[b] < limit

        edge = [(len(grid2) - 1, b) for b in range(len(grid3))] + [(a, len(grid3) - 1) for a in range(len(grid2))]
        edge = [ab for ab in edge if determined(*ab)]
        if not edge:
            return best
        n_obs = self.rows.numel()
        flops = 10.0 * len(self.folds) * len(edge) * (0.1 * n_obs) * n_obs ** 2
        scored = {(a, b): self.score(Estimator("interaction", (grid2[a], grid3[b])), score)
                  for a, b in progress.bar(edge, desc="self-validation", unit="ranks", flops=flops)}
        (a, b), err = min(scored.items(), key=lambda kv: kv[1])
        improved = True
        while improved:
            improved = False
            for da, db_ in ((-1, 0), (0, -1), (-1, -1), (1, 0), (0, 1)):
                na, nb = a + da, b + db_
                if 0 <= na < len(grid2) and 0 <= nb < len(grid3) and determined(na, nb):
                    e = self.score(Estimator("interaction", (grid2[na], grid3[nb])), score)
                    if e < err - 1e-9:
                        a, b, err, improved = na, nb, e, True
                        break
        # The interaction must clear a margin over the additive fit: with few folds the validated
        # errors are noisy, and the simpler model is the safer choice on a near tie.
        return Estimator("interaction", (grid2[a], grid3[b])) if err < (1 - self.margin) * best_err else best
