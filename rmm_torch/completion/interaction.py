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

Large databases (:func:`interaction_unknown_weights`): H and the projection are Kronecker products
(kron(C2, C3), kron(Q2, Q3)), so H W is a double centring, the mode covariances of the fitted tensor
come from (H W G) and H W, and only the unknown rows of the fixed-point map L are formed. W's
registered rows are unit rows and are never stored: the mode covariances are summed over blocks of
W's columns, so the memory is the Gram matrix plus O(U N_obs), and each iteration costs
O(U N_obs^2 + d2 d3 N_obs (d2 + d3)). Above LOW_RANK_EM_ABOVE registered shapes (and from
LOW_RANK_EM_UNKNOWN unknown slots), the Gram matrix is replaced by its top k eigenpairs
(:func:`gram_factor`, once): it enters the EM only through the two mode covariances, whose leading
subspaces the fit keeps, and with W G W' = (W V) diag(lam) (W V)' an iteration costs
O(U N_obs k + d2 d3 k (d2 + d3)); exact where the Gram matrix has rank <= k.
"""
from __future__ import annotations

import logging
import math
import time
from typing import Optional, Tuple

import torch

from .. import progress
from ..model import sorted_eigh
from ..streaming import column_blocks
from .baselines import additive_design, additive_weights

log = logging.getLogger(__name__)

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
        # the coordinate-mode projection, expressed on the slot side through the residual Gram
        _, V = sorted_eigh(Kf)
        proj = torch.kron(P2 @ P2.T, P3 @ P3.T) @ (V[:, :r1] @ V[:, :r1].T)
        L = M_add + proj @ H
        if u.numel() == 0:
            return W
        Wu = _fixed_point(L[u], u, obs)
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
    interaction model, by the EM of :func:`interaction_weights` without N x N matrices (module
    docstring, "Large databases"). ``start``: full weights [N, N_obs] to start from (default: the
    additive fit's); ``low_rank_above``: from this many registered shapes the Gram factor is used.
    """
    registered = registered.to(torch.bool)
    d2, d3 = registered.shape
    obs = registered.reshape(-1)
    u = (~obs).nonzero().squeeze(1)
    obs_rows = obs.nonzero().squeeze(1)
    n_obs = obs_rows.numel()
    Wu = start[u].to(torch.float64) if start is not None else _additive_unknown_rows(registered, u)
    if u.numel() == 0:
        return u, Wu
    C2, C3 = _centring(d2), _centring(d3)
    a_u, e_u = u // d3, u % d3
    base = _unknown_rows_of_additive_map(C2, C3, u, d3)
    low_rank = n_obs > low_rank_above and u.numel() >= min(LOW_RANK_EM_UNKNOWN, low_rank_above)
    if low_rank:
        V, lam = _logged_gram_factor(gram)
        WuV = Wu @ V  # [U, k]: W G W' = (W V) diag(lam) (W V)', the registered rows of W V are V's
        flops = float(u.numel()) * n_obs * lam.numel() + float(d2 * d3) * lam.numel() * (d2 + d3)
    else:
        WGu = Wu @ gram
        flops = float(u.numel()) * n_obs ** 2 + float(d2 * d3) * n_obs * (d2 + d3)
    scale, prev_change = torch.diagonal(gram).mean().clamp_min(1e-300), math.inf
    for it in progress.bar(range(max_outer), desc=f"interaction EM ({r2}, {r3})", unit="iteration", flops=flops):
        if low_rank:
            D2, D3 = _low_rank_covariances(V, lam, WuV, u, obs_rows, d2, d3)
        else:
            D2, D3 = _blocked_covariances(gram, Wu, WGu, u, obs_rows, d2, d3)
        Q2, Q3 = (_top_projector(D, r) @ C for D, r, C in ((D2, r2, C2), (D3, r3, C3)))
        Wu_new = _fixed_point(base + (Q2[a_u][:, :, None] * Q3[e_u][:, None, :]).reshape(u.numel(), -1), u, obs)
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


def _unknown_rows_of_additive_map(C2: torch.Tensor, C3: torch.Tensor, u: torch.Tensor, d3: int) -> torch.Tensor:
    """Rows ``u`` [U, N] of M_add = I - kron(C2, C3), the additive fit's part of the fixed-point map."""
    base = -(C2[u // d3][:, :, None] * C3[u % d3][:, None, :]).reshape(u.numel(), -1)
    base[torch.arange(u.numel()), u] += 1.0
    return base


def _top_projector(D: torch.Tensor, r: int) -> torch.Tensor:
    """P P' of the top r eigenvectors P of the symmetric D."""
    P = sorted_eigh(D)[1][:, :r]
    return P @ P.T


def _logged_gram_factor(gram: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    t0 = time.perf_counter()
    V, lam, left_out = gram_factor(gram, LOW_RANK_EM_COMPONENTS)
    progress.log_timing(log, "interaction EM: top %d eigenpairs of the %d x %d Gram matrix (%.2g of its trace "
                        "left out) in %.1f s", lam.numel(), gram.shape[0], gram.shape[0], left_out,
                        time.perf_counter() - t0)
    return V, lam


def _fixed_point(Lu: torch.Tensor, u: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """The unknown rows' weights [U, N_obs] of the EM fixed point x_u = (L x)_u, from L's rows ``Lu`` [U, N]."""
    A = torch.eye(u.numel(), dtype=Lu.dtype) - Lu[:, u]
    rhs = Lu[:, obs]
    try:
        return torch.linalg.solve(A, rhs)
    except RuntimeError:  # not identifiable at these ranks: minimum-norm solution
        return torch.linalg.lstsq(A, rhs, driver="gelsd").solution


def _low_rank_covariances(V, lam, WuV, u, obs_rows, d2: int, d3: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Mode covariances (D2 [d2, d2], D3 [d3, d3]) of H W G W' H from the Gram factor G = V diag(lam) V'."""
    WV = torch.zeros(d2 * d3, lam.numel(), dtype=torch.float64)
    WV[obs_rows] = V
    WV[u] = WuV
    Z = _double_centre(WV, d2, d3).view(d2, d3, -1)  # H W V
    Zl = Z * lam
    return torch.einsum("aej,bej->ab", Zl, Z), torch.einsum("aej,afj->ef", Zl, Z)


def _blocked_covariances(gram, Wu, WGu, u, obs_rows, d2: int, d3: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """Mode covariances (D2, D3) of H W G W' H, summed over blocks of W's columns (W's registered
    rows are unit rows, never stored)."""
    dtype = torch.float64
    D2 = torch.zeros(d2, d2, dtype=dtype)
    D3 = torch.zeros(d3, d3, dtype=dtype)
    for cols in column_blocks(2 * d2 * d3, obs_rows.numel()):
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
    return D2, D3
