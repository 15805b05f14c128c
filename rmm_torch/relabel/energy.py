"""The energy of one identity's labelling: E_C of the whole database as a function of identity
i's permutation, on the Gram matrix of the centred shapes (see :mod:`rmm_torch.relabel`).

Changing identity i's labelling changes only row/column i of D2 (its diagonal is invariant) and
identity i's own term of D3, so one candidate costs O(d2 d3 + d2^2 + d3^3) (:class:`IdentityEnergy`);
:class:`ConsistentIdentityEnergy` also refits the stand-ins of identity i's missing inputs per
candidate. Runs in numpy: a candidate touches only matrices of size d2 and d3, where numpy's
per-call overhead (about 1 us) is several times lower than torch's.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch

from ..completion.baselines import additive_design
from ..energies.compactness import DELTA, compactness_from_covariances, logdet_spd_numpy


def labelled_covariances(gram: torch.Tensor, perm: torch.Tensor, d2: int, d3: int):
    """(D2 [d2, d2], D3 [d3, d3]) of labelling ``perm`` [d2, d3] from the centred Gram [N, N]."""
    slots = (torch.arange(d2, device=perm.device)[:, None] * d3 + perm).reshape(-1)
    G = gram[slots][:, slots].view(d2, d3, d2, d3)
    return torch.einsum("aebe->ab", G) / d3, torch.einsum("aiaj->ij", G) / d2


def labelled_compactness(gram: torch.Tensor, perm: torch.Tensor, d2: int, d3: int, delta: float = DELTA) -> float:
    """E_C (paper eq. 4) of labelling ``perm`` from the centred Gram matrix (the whole database: the
    reference :class:`IdentityEnergy` is checked against)."""
    return float(compactness_from_covariances(*labelled_covariances(gram, perm, d2, d3), delta, delta))


class IdentityEnergy:
    """E_C as a function of identity i's labelling sigma [d3] (input expression per position), all
    other identities' labellings fixed. Built in O(d2^2 d3 + d2 d3^2 + d2^3); one evaluation costs
    O(d2 d3 + d2^2 + d3^3): D2 changes by the symmetric rank-2 update of row/column i, whose
    log-det follows from the matrix determinant lemma with the current D2's inverse, and D3 is
    re-factorised ([d3, d3]).

    A missing input of identity i has no data of its own: wherever sigma puts it, it stands for
    the *virtual* shape of that position (the additive prediction for (i, e) from the registered
    shapes), so a labelling is never favoured because of estimates made for the old labels.

    Args:
        G4: centred Gram as a numpy array [d2, d3, d2, d3] (input-slot order).
        perm: current labelling, numpy int [d2, d3].
        missing: bool [d3], identity i's inputs without data (None: all have data).
        virtual: (VG [d3, N] inner products of the virtual shapes of identity i's positions with
            every input slot, VV [d3, d3] among themselves), centred; needed with ``missing``.
    """

    def __init__(self, G4: np.ndarray, perm: np.ndarray, i: int, delta: float = DELTA,
                 missing: Optional[np.ndarray] = None, virtual=None):
        d2, d3 = perm.shape
        self.i, self.d2, self.d3, self.delta = i, d2, d3, delta
        self.e = np.arange(d3)
        a = np.arange(d2)
        # the current labelling's covariances, gathering only the O(N (d2 + d3)) Gram entries they sum:
        # D2[a, b] = sum_e G[(a, perm[a, e]), (b, perm[b, e])], D3[e, f] = sum_a G[(a, perm[a, e]), (a, perm[a, f])]
        D2 = G4[a[:, None, None], perm[:, None, :], a[None, :, None], perm[None, :, :]].sum(2) / d3 + delta * np.eye(d2)
        D3 = G4[a[:, None, None], perm[:, :, None], a[:, None, None], perm[:, None, :]].sum(0) / d2
        self.D3_rest = D3 - G4[i, :, i, :][np.ix_(perm[i], perm[i])] / d2 + delta * np.eye(d3)
        self.missing = None if missing is None or not np.any(missing) else np.asarray(missing, bool)
        # own[k, l] and H[b, k, e] = <shape k, x_(b, perm[b, e])> / d3 over the identity's inputs
        # k < d3 and, with missing inputs, the virtual shapes d3 + e of its positions
        H = G4[i][:, np.arange(d2)[:, None], perm].transpose(1, 0, 2) / d3  # [d2, d3, d3]
        own = G4[i, :, i, :]
        if self.missing is not None:
            VG, VV = virtual
            slots = np.arange(d2)[:, None] * d3 + perm  # input slot at each position
            Hv = VG[:, slots].transpose(1, 0, 2) / d3  # [d2, d3 virtual, d3 positions]
            H = np.concatenate([H, Hv], 1)
            cross = VG[:, i * d3:(i + 1) * d3].T  # [inputs, virtual]
            own = np.block([[own, cross], [cross.T, VV]])
        self.H, self.own = H, own
        self.row = D2[i].copy()
        self.K = np.linalg.inv(D2)
        self.logdet2 = logdet_spd_numpy(D2)
        self.D2 = D2

    def _index(self, sigma: np.ndarray) -> np.ndarray:
        """Row of ``own`` / ``H`` used at each position: the input, or the position's virtual shape."""
        if self.missing is None:
            return sigma
        return np.where(self.missing[sigma], self.d3 + self.e, sigma)

    def _delta(self, k: np.ndarray) -> np.ndarray:
        """Change of row i of D2 (symmetric update e_i delta^T + delta e_i^T) for rows ``k``."""
        row = self.H[:, k, self.e].sum(1)
        delta = row - self.row
        # the diagonal is the mean squared norm of the identity's shapes: invariant unless virtual
        # shapes enter, and the update adds 2 delta_i there
        delta[self.i] = (float(self.own[k, k].sum()) / self.d3 + self.delta - self.row[self.i]) / 2
        return delta

    def __call__(self, sigma: np.ndarray) -> float:
        k = self._index(sigma)
        delta = self._delta(k)
        K_delta = self.K @ delta
        a = float(self.K[self.i] @ delta)
        ratio = (1.0 + a) ** 2 - float(delta @ K_delta) * float(self.K[self.i, self.i])
        if ratio > 1e-8:
            logdet2 = self.logdet2 + math.log(ratio)
        else:  # the lemma would lose precision: factorise
            D2 = self.D2.copy()
            D2[self.i, :] += delta
            D2[:, self.i] += delta
            logdet2 = logdet_spd_numpy(D2)
        return logdet2 / self.d2 + logdet_spd_numpy(self.D3_rest + self.own[np.ix_(k, k)] / self.d2) / self.d3

    def matching_cost_at(self, sigma: np.ndarray) -> np.ndarray:
        """:meth:`matching_cost` for a search starting at ``sigma`` (the stand-ins here do not
        depend on it)."""
        return self.matching_cost()

    def matching_cost(self) -> np.ndarray:
        """[d3, d3] cost of placing input u at position e: minus the correlation of that shape with
        the other identities' shapes at e (a missing input: the position's virtual shape)."""
        others = np.ones(self.d2, dtype=bool)
        others[self.i] = False
        H = self.H[others].sum(0)  # [rows, positions]
        cost = -H[:self.d3].copy()
        if self.missing is not None:
            cost[self.missing] = -H[self.d3 + self.e, self.e][None, :]
        return cost

    def assignment_cost(self, sigma: np.ndarray) -> Optional[np.ndarray]:
        """[d3, d3] gradient of E_C with respect to the assignment matrix P[u, e] = [sigma[e] == u],
        at sigma: the linearised cost of placing input expression u at position e (None when the
        identity has missing inputs, whose shape depends on the position)."""
        if self.missing is not None:
            return None
        i = self.i
        D2 = self.D2.copy()
        delta = self._delta(sigma)
        D2[i, :] += delta
        D2[:, i] += delta
        W2 = np.linalg.inv(D2) / self.d2
        W2[i, i] = 0.0
        P = np.zeros((self.d3, self.d3))
        P[sigma, self.e] = 1.0
        W3 = np.linalg.inv(self.D3_rest + self.own[np.ix_(sigma, sigma)] / self.d2) / self.d3
        return 2.0 * np.einsum("b,bue->ue", W2[i], self.H) + 2.0 * (self.own / self.d2) @ P @ W3


class ConsistentIdentityEnergy(IdentityEnergy):
    """:class:`IdentityEnergy` whose missing inputs stand for shapes predicted *for each candidate*
    from identity i's registered inputs in that candidate's positions (the additive stand-ins of
    :func:`virtual_shapes` are fitted once, to the current labels, so a wrong current labelling
    shapes the stand-ins that judge it).

    The prediction holds the other identities fixed: position e's shape is modelled as
    alpha + t_e + sum_s u_s Y_se, t_e the mean of the other identities' shapes at e, Y_s [d3] the
    expression-mode profiles of the top ``rank[0]`` identity-mode components of the others'
    double-centred shapes (projected on their top ``rank[1]`` expression-mode components), the
    identity x expression interaction of :mod:`rmm_torch.completion`; alpha (a shape) and u [r2]
    are the least-squares fit to identity i's registered inputs at the positions the candidate
    gives them. ``rank[0] = 0`` is the additive prediction alpha + t_e. Every quantity is a linear
    combination of shapes, so all of it runs on Gram entries over the basis [inputs; t; Y] of
    K = (2 + r2) d3 vectors: set-up O(K N^2), one candidate O(r2 d3 K + n_missing K N) on top of
    the base energy (127-168 us at 50x7 and 30x17 with r2 = 4 and 2 missing inputs over three
    runs, 5-7x the base energy alone).

    Args: as :class:`IdentityEnergy`, with ``gram`` [N, N] the centred Gram in input-slot order
    and ``rank`` (r2, r3) the interaction ranks (clipped to d2 - 2, d3 - 1).
    """

    def __init__(self, gram: np.ndarray, perm: np.ndarray, i: int, delta: float, missing: np.ndarray,
                 rank=(0, 0)):
        d2, d3 = perm.shape
        N = d2 * d3
        zero = (np.zeros((d3, N)), np.zeros((d3, d3)))
        super().__init__(gram.reshape(d2, d3, d2, d3), perm, i, delta, missing, zero)
        others = np.array([a for a in range(d2) if a != i])
        slots = others[:, None] * d3 + perm[others]  # [d2 - 1, d3] input slot at each of their positions
        flat = slots.reshape(-1)
        m = len(others)
        # basis over the others' shapes (labelled order): t_e, then Y_se
        T = np.kron(np.full((1, m), 1.0 / m), np.eye(d3))  # [d3, m d3]
        r2, r3 = min(int(rank[0]), m - 1), min(int(rank[1]), d3 - 1)
        blocks = [T]
        if r2 > 0 and r3 > 0:
            # the one O(N^2) copy of the energy (N = d2 d3: 2.8 GB at 938 x 20), centred in place
            R = gram[np.ix_(flat, flat)].reshape(m, d3, m, d3)
            for axes in ((0,), (1,), (2,), (3,)):  # double centring of both sides, O(N^2)
                R -= R.mean(axis=axes, keepdims=True)
            P2 = np.linalg.eigh(np.einsum("aebe->ab", R))[1][:, ::-1][:, :r2]
            P3 = np.linalg.eigh(np.einsum("aeaf->ef", R))[1][:, ::-1][:, :r3]
            C2, C3 = np.eye(m) - 1.0 / m, np.eye(d3) - 1.0 / d3
            blocks.append(np.kron((C2 @ P2).T, P3 @ P3.T @ C3))  # [r2 d3, m d3]: row (s, e) is Y_se
        B = np.concatenate(blocks, 0)
        own_slots = i * d3 + np.arange(d3)
        # Z: inner products of [identity i's inputs; t; Y] with every input slot
        # B scattered over all N slots rather than gram[flat], which would copy the Gram matrix
        B_slots = np.zeros((B.shape[0], N))
        B_slots[:, flat] = B
        self.Z = np.concatenate([gram[own_slots], B_slots @ gram], 0)  # [K, N]
        BZ = self.Z[d3:, flat] @ B.T
        cross = self.Z[d3:, own_slots]  # [K - d3, inputs]
        self.Q = np.block([[gram[np.ix_(own_slots, own_slots)], cross.T], [cross, (BZ + BZ.T) / 2]])
        self.r2 = r2 if len(blocks) > 1 else 0
        self.labelled = (np.arange(d2)[:, None] * d3 + perm).reshape(-1)  # input slot of every position
        self.registered = ~self.missing

    def _fit(self, sigma: np.ndarray):
        """The least-squares fit to identity i's registered inputs in labelling ``sigma``: (their
        positions O, alpha as coefficients [K] over [inputs; t; Y], u [r2])."""
        d3, r2, K = self.d3, self.r2, self.Q.shape[0]
        O = np.flatnonzero(self.registered[sigma])
        n = len(O)
        # targets x_(i, sigma[e]) - t_e are unit vectors in these coordinates, so every inner
        # product below is a gather from Q
        alpha = np.zeros(K)
        alpha[sigma[O]] += 1.0 / max(n, 1)
        alpha[d3 + O] -= 1.0 / max(n, 1)
        u = np.zeros(r2)
        if r2 > 0 and n > 1:  # with one registered input only alpha is identifiable
            idx = 2 * d3 + np.arange(r2)[:, None] * d3 + O[None, :]  # Y_se at the registered positions
            QY = self.Q[idx]  # [r2, n, K]
            QY -= QY.mean(1, keepdims=True)  # centred over the positions: sum_e QY[s, e] = 0
            e = np.arange(n)
            A = QY[:, e, idx].sum(2)
            b = QY[:, e, sigma[O]].sum(1) - QY[:, e, d3 + O].sum(1)
            A += 1e-12 * np.trace(A) * np.eye(r2)
            u = np.linalg.solve(A, b)
            alpha[idx] -= u[:, None] / n
        return O, alpha, u

    def stand_ins(self, sigma: np.ndarray, positions: np.ndarray):
        """Coefficients [len(positions), K] over [inputs; t; Y] of the shapes predicted at
        ``positions`` when identity i is labelled ``sigma``."""
        d3, r2 = self.d3, self.r2
        _, alpha, u = self._fit(sigma)
        out = np.tile(alpha, (len(positions), 1))
        rows = np.arange(len(positions))
        out[rows, d3 + positions] += 1.0
        for s in range(r2):
            out[rows, 2 * d3 + s * d3 + positions] += u[s]
        return out

    def residual(self, sigma: np.ndarray) -> float:
        """Sum of squared residuals of identity i's registered inputs, in the positions ``sigma``
        gives them, about the prediction fitted to them (the least-squares fit behind the stand-ins)."""
        O, alpha, u = self._fit(sigma)
        d3 = self.d3
        R = np.tile(-alpha, (len(O), 1))
        rows = np.arange(len(O))
        R[rows, sigma[O]] += 1.0
        R[rows, d3 + O] -= 1.0
        for s in range(self.r2):
            R[rows, 2 * d3 + s * d3 + O] -= u[s]
        return float(np.einsum("ek,kl,el->", R, self.Q, R))

    def _set_virtual(self, sigma: np.ndarray, positions: np.ndarray) -> None:
        if len(positions) == 0:
            return
        C = self.stand_ins(sigma, positions)
        VG = C @ self.Z  # [p, N]
        d3 = self.d3
        self.H[:, d3 + positions, :] = VG[:, self.labelled].reshape(len(positions), self.d2, d3).transpose(1, 0, 2) / d3
        rows = d3 + positions
        self.own[rows, :d3] = VG[:, self.i * d3 + np.arange(d3)]
        self.own[:d3, rows] = self.own[rows, :d3].T
        VV = C @ self.Q @ C.T
        self.own[np.ix_(rows, rows)] = VV

    def __call__(self, sigma: np.ndarray) -> float:
        self._set_virtual(sigma, np.flatnonzero(self.missing[sigma]))
        return super().__call__(sigma)

    def matching_cost_at(self, sigma: np.ndarray) -> np.ndarray:
        """:meth:`matching_cost` with every position's stand-in fitted to labelling ``sigma``
        (of the identity's registered inputs in those positions)."""
        self._set_virtual(sigma, np.arange(self.d3))
        return self.matching_cost()



def virtual_shapes(gram: np.ndarray, perm: np.ndarray, registered: np.ndarray, i: int):
    """Inner products of identity i's virtual shapes (the least-squares additive prediction
    mu + a_i + b_e of every position e from the registered shapes, current labelling) with every
    input slot, VG [d3, N], and among themselves, VV [d3, d3]. The predictions are affine
    combinations of registered shapes (weights summing to one), so centring carries over and
    everything follows from the centred Gram ``gram`` [N, N] without touching coordinates."""
    d2, d3 = perm.shape
    observed = np.take_along_axis(registered, perm, 1).reshape(-1)  # positions holding data
    design = additive_design(d2, d3).numpy()
    weights = design[i * d3:(i + 1) * d3] @ np.linalg.pinv(design[observed])  # [d3, N_obs]
    inputs = (np.arange(d2)[:, None] * d3 + perm).reshape(-1)[observed]
    VG = weights @ gram[inputs]
    return VG, VG[:, inputs] @ weights.T
