"""Semantic correspondence: threshold-accepting relabelling of each identity's expressions (paper
Algorithm 2, rmm-spec section 7), evaluated on the Gram matrix of the centred shapes.

A labelling ``perm`` [d2, d3] says which of identity i's input expressions sits at tensor position
e: position (i, e) holds input slot (i, perm[i, e]). Relabelling moves no geometry, so with the
Gram matrix G of the centred shapes (in input-slot order) the mode covariances of any labelling are

    D2[a, b] = (1/d3) sum_e G[(a, perm[a, e]), (b, perm[b, e])],
    D3[e, f] = (1/d2) sum_a G[(a, perm[a, e]), (a, perm[a, f])].

Changing identity i's labelling changes only row/column i of D2 (its diagonal is invariant) and
identity i's own term of D3, so one candidate costs O(d2 d3 + d2^2 + d3^3): a determinant-lemma
update of D2 and a [d3, d3] Cholesky factorisation (:class:`IdentityEnergy`), instead of the
original's O(d1 N (d2 + d3)).

The search runs in numpy: a candidate touches only matrices of size d2 and d3, where numpy's
per-call overhead (about 1 us) is several times lower than torch's, and candidates are evaluated
one after another.

**Evidence rule** (not in the paper or the original): an identity's labelling is changed only when
the E_C gain of the best permutation found exceeds ``margin`` = ``margin_factor`` x the median
|E_C change| that a random neighbour move causes on the identities' current labellings, a scale
measured on the data in every pass. A mislabelled identity gains about what a label error costs a
correct one; a correct identity gains nothing or, on small noisy databases, a fraction of it. With
too few identities to estimate that scale (``min_identities``) the pass changes nothing and says so.

**Missing inputs** have no data that could tell their label. By default
(:class:`ConsistentIdentityEnergy`) each candidate's missing inputs stand for the shapes predicted
from the identity's registered inputs *in that candidate's positions* (the completion's additive +
interaction model, the other identities held fixed), so the stand-ins never carry the old labels. A
change that puts missing inputs at other positions than the input labels do needs a further
``missing_margin_factor`` of the scale (charged against the input labels, so an identity moved by an
early pass can move on or back without paying it twice), and it must also lower the least-squares
residual of the identity's registered shapes about that prediction: E_C alone barely tells a missing
input from a registered one at a similar position, because a misplaced shape's error lies along the
expression mode, which the log-determinant charges little.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
import torch

from .baselines import additive_design

log = logging.getLogger(__name__)

NEIGHBOURS = ("current", "best")
STAND_INS = ("consistent", "additive")


@dataclass
class RelabelSettings:
    """Threshold accepting and evidence rule (defaults: the original tool's schedule).

    Attributes:
        levels: N_t threshold levels, tau_t = tau_0 / 2^t.
        candidates: N_s, the cap on candidates per level (level t tries min(20 * 2^t, N_s)).
        patience: a level ends after more than this many consecutive rejections.
        neighbours: ``current`` (paper Algorithm 2: a neighbour of the last accepted labelling; the
            default, because it lets an accepted uphill move lead somewhere) or ``best`` (the
            original tool: always a neighbour of the best labelling, a random local search).
        margin_factor: evidence rule, see the module docstring (0 accepts any improvement).
        min_identities: fewest identities for which relabelling is attempted.
        missing_margin_factor: the further margin (same scale) for a labelling that puts missing
            inputs at other positions than the input labels (see the module docstring).
        stand_ins: what a missing input stands for: ``consistent`` (default: the prediction refitted
            for each candidate, :class:`ConsistentIdentityEnergy`, and a change moving missing inputs
            must also lower the registered shapes' residual) or ``additive`` (the additive
            prediction fitted once to the current labels, :func:`virtual_shapes`, and such a change
            must also gain with the mean shape standing in; with ``missing_margin_factor=0.5``,
            the behaviour before 2026-12-15).
        group_moves: end each pass with :func:`group_moves` (two positions exchanged in a whole
            group of identities at once).
        sweeps: at most this many sweeps of assignment-problem moves (:func:`assignment_candidates`)
            before the threshold-accepting search, until no identity moves.
        delta: delta_2 = delta_3 of E_C.
        relative_delta: added to ``delta`` as a share of the mean squared norm of the centred
            shapes (the mean eigenvalue of D2 and of D3). With coordinates in mm that mean is
            2-3e5 on the Surrey-model sets, so ``delta`` = 0.01 alone leaves the log-determinants
            to the smallest eigenvalues, which are performance noise; a floor at 0.1% of the mean (the default) makes E_C prefer
            the true labels where the noise alone decided before (Surrey-model 30x17 at 100%
            permuted: 0.90 restored with 0, 1.00 with 1e-3; see the README). 0 is the original.
    """

    levels: int = 10
    candidates: int = 200
    patience: int = 50
    neighbours: str = "current"
    margin_factor: float = 0.01
    min_identities: int = 5
    missing_margin_factor: float = 0.1
    sweeps: int = 10
    delta: float = 0.01
    relative_delta: float = 1e-3
    stand_ins: str = "consistent"
    group_moves: bool = True

    def validate(self) -> None:
        if self.neighbours not in NEIGHBOURS:
            raise ValueError(f"relabel neighbours must be one of {NEIGHBOURS}, got '{self.neighbours}'")
        if self.levels < 1 or self.candidates < 1 or self.patience < 0:
            raise ValueError("relabel levels and candidates must be >= 1 and patience >= 0")
        if self.stand_ins not in STAND_INS:
            raise ValueError(f"relabel stand_ins must be one of {STAND_INS}, got '{self.stand_ins}'")
        if self.margin_factor < 0:
            raise ValueError(f"relabel margin_factor must be >= 0, got {self.margin_factor}")


@dataclass
class IdentityChange:
    """What one pass did to one identity: ``before``/``after`` input expression per position,
    E_C before and after (``gain`` = before - after), and whether it cleared ``margin``."""

    identity: int
    before: List[int]
    after: List[int]
    energy_before: float
    energy_found: float
    margin: float
    accepted: bool
    evaluations: int

    @property
    def gain(self) -> float:
        return self.energy_before - self.energy_found


@dataclass
class PassReport:
    """One relabelling pass: the labelling after it, per-identity records, cost figures."""

    permutation: torch.Tensor  # long [d2, d3]
    changes: List[IdentityChange] = field(default_factory=list)
    tau0: float = 0.0
    margin: float = 0.0
    missing_margin: float = 0.0
    scale: float = 0.0  # median |dE| of one random neighbour move: the data's scale of a label error
    evaluations: int = 0
    seconds: float = 0.0
    skipped: str = ""
    acceptance_rate: float = 0.0  # threshold accepting: accepted / proposed moves
    group_moves: list = field(default_factory=list)  # (position a, position b, identities moved)

    @property
    def changed(self) -> List[int]:
        return [c.identity for c in self.changes if c.accepted]

    @property
    def seconds_per_candidate(self) -> float:
        return self.seconds / max(self.evaluations, 1)


def centred_gram(data: torch.Tensor) -> torch.Tensor:
    """G [N, N] of the shapes [d2, d3, d1] centred by the mean over all N = d2 d3 (slot i*d3 + e)."""
    d2, d3, d1 = data.shape
    X = (data - data.mean(dim=(0, 1))).reshape(d2 * d3, d1)
    return X @ X.T


def labelled_covariances(gram: torch.Tensor, perm: torch.Tensor, d2: int, d3: int):
    """(D2 [d2, d2], D3 [d3, d3]) of labelling ``perm`` [d2, d3] from the centred Gram [N, N]."""
    slots = (torch.arange(d2, device=perm.device)[:, None] * d3 + perm).reshape(-1)
    G = gram[slots][:, slots].view(d2, d3, d2, d3)
    return torch.einsum("aebe->ab", G) / d3, torch.einsum("aiaj->ij", G) / d2


def labelled_compactness(gram: torch.Tensor, perm: torch.Tensor, d2: int, d3: int, delta: float = 0.01) -> float:
    """E_C (paper eq. 4) of labelling ``perm`` from the centred Gram matrix."""
    D2, D3 = labelled_covariances(gram, perm, d2, d3)
    eye2 = torch.eye(d2, dtype=D2.dtype, device=D2.device)
    eye3 = torch.eye(d3, dtype=D3.dtype, device=D3.device)
    return float(torch.logdet(D2 + delta * eye2) / d2 + torch.logdet(D3 + delta * eye3) / d3)


def _logdet(matrix: np.ndarray) -> float:
    try:
        return 2.0 * float(np.log(np.diagonal(np.linalg.cholesky(matrix))).sum())
    except np.linalg.LinAlgError:
        return float(np.linalg.slogdet(matrix)[1])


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

    def __init__(self, G4: np.ndarray, perm: np.ndarray, i: int, delta: float = 0.01,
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
        self.logdet2 = _logdet(D2)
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
            logdet2 = _logdet(D2)
        return logdet2 / self.d2 + _logdet(self.D3_rest + self.own[np.ix_(k, k)] / self.d2) / self.d3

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
            R = gram[np.ix_(flat, flat)].reshape(m, d3, m, d3)
            for axes in ((0,), (1,), (2,), (3,)):  # double centring of both sides, O(N^2)
                R = R - R.mean(axis=axes, keepdims=True)
            P2 = np.linalg.eigh(np.einsum("aebe->ab", R))[1][:, ::-1][:, :r2]
            P3 = np.linalg.eigh(np.einsum("aeaf->ef", R))[1][:, ::-1][:, :r3]
            C2, C3 = np.eye(m) - 1.0 / m, np.eye(d3) - 1.0 / d3
            blocks.append(np.kron((C2 @ P2).T, P3 @ P3.T @ C3))  # [r2 d3, m d3]: row (s, e) is Y_se
        B = np.concatenate(blocks, 0)
        own_slots = i * d3 + np.arange(d3)
        # Z: inner products of [identity i's inputs; t; Y] with every input slot
        self.Z = np.concatenate([gram[own_slots], B @ gram[flat]], 0)  # [K, N]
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


def assignment_candidates(energy: IdentityEnergy, start: np.ndarray, steps: int = 10):
    """Start points for the search from two linear assignment problems (each a jump over many
    transpositions at once); returns the best of them and ``start`` by E_C as (sigma, E, evaluations).

    * matching: place input u at position e to maximise sum_b <x_(i,u), x_(b, perm[b, e])>, the
      correlation with the other identities' shapes at that position (row and column constants,
      e.g. identity i's offset, do not change an assignment);
    * descent: linearise E_C in the assignment matrix, solve, repeat while E_C drops (Frank-Wolfe).
    """
    from scipy.optimize import linear_sum_assignment

    def solve(cost):
        rows, cols = linear_sum_assignment(cost)
        out = np.empty_like(start)
        out[cols] = rows
        return out

    best, e_best, evaluations = start.copy(), energy(start), 1
    cand = solve(energy.matching_cost_at(start))
    if not np.array_equal(cand, best):
        e = energy(cand)
        evaluations += 1
        if e < e_best:
            best, e_best = cand, e
    sigma, e_sigma = best.copy(), e_best
    for _ in range(steps if energy.missing is None else 0):
        cand = solve(energy.assignment_cost(sigma))
        if np.array_equal(cand, sigma):
            break
        e = energy(cand)
        evaluations += 1
        if e >= e_sigma:
            break
        sigma, e_sigma = cand, e
    if e_sigma < e_best:
        best, e_best = sigma, e_sigma
    return best, e_best, evaluations


def transposition_descent(energy, sigma: np.ndarray, e_sigma: float, max_rounds: int = 100):
    """Steepest descent over single transpositions: try all d3 (d3 - 1) / 2 swaps, take the best
    improving one, repeat. Fixes what a move of several random transpositions rarely hits (two
    expressions swapped). Returns (sigma, E, evaluations)."""
    d3 = len(sigma)
    pairs = [(a, b) for a in range(d3) for b in range(a + 1, d3)]
    evaluations = 0
    for _ in range(max_rounds):
        best_pair, best_e = None, e_sigma
        for a, b in pairs:
            cand = sigma.copy()
            cand[a], cand[b] = cand[b], cand[a]
            e = energy(cand)
            if e < best_e:
                best_pair, best_e = (a, b), e
        evaluations += len(pairs)
        if best_pair is None:
            break
        a, b = best_pair
        sigma = sigma.copy()
        sigma[a], sigma[b] = sigma[b], sigma[a]
        e_sigma = best_e
    return sigma, e_sigma, evaluations


def _neighbour(sigma: np.ndarray, swaps: int, rng: np.random.Generator) -> np.ndarray:
    out = sigma.copy()
    for _ in range(swaps):
        a, b = rng.choice(len(out), size=2, replace=False)
        out[a], out[b] = out[b], out[a]
    return out


def threshold_accepting(energy, start: np.ndarray, tau0: float, rng: np.random.Generator,
                        settings: RelabelSettings, stats: Optional[dict] = None):
    """Paper Algorithm 2 for one identity, started from :func:`assignment_candidates` and finished
    by :func:`transposition_descent`. Returns (best sigma, E(start), E(best), evaluations)."""
    d3 = len(start)
    swaps = max(1, int(math.floor(0.1 * d3 + 0.5)))
    e0 = energy(start)
    # start the search where the linearised assignment problem leads (a jump over many transpositions)
    first, e_first, evaluations = assignment_candidates(energy, start)
    cur, e_cur = first.copy(), e_first
    best, e_best = first.copy(), e_first
    evaluations += 1
    if d3 < 2:
        return best, e0, e_best, evaluations
    for t in range(settings.levels):
        tau = tau0 * 0.5 ** t
        rejections = 0
        for _ in range(min(int(math.floor(0.1 * settings.candidates * 2 ** t + 0.5)), settings.candidates)):
            base = cur if settings.neighbours == "current" else best
            cand = _neighbour(base, swaps, rng)
            e = energy(cand)
            evaluations += 1
            if stats is not None:
                stats["proposed"] = stats.get("proposed", 0) + 1
            if e - e_cur < tau:
                cur, e_cur, rejections = cand, e, 0
                if stats is not None:
                    stats["accepted"] = stats.get("accepted", 0) + 1
                if e < e_best:
                    best, e_best = cand.copy(), e
            else:
                rejections += 1
                if rejections > settings.patience:
                    break
    best, e_best, n_eval = transposition_descent(energy, best, e_best)
    return best, e0, e_best, evaluations + n_eval


def group_moves(G4: np.ndarray, perm: np.ndarray, registered: np.ndarray, delta: float, margin: float,
                pairs: int = 5, sweeps: int = 5, rounds: int = 3):
    """Exchange two positions a, b in a whole group of identities at once: the move that reunites
    a group agreeing on a different global labelling from the rest (e.g. after a search from
    100% permuted labels, 18 of 50 identities with two expressions exchanged), which no
    single-identity move makes, because each member alone fits its own group better.

    The ``pairs`` pairs (a, b) that are cheapest to exchange (lowest median single-identity cost)
    are tried. For each, the cheaper half of the identities starts exchanged, and a descent over
    the binary choice (exchanged or not) per identity follows, ``sweeps`` times at most; the result
    that lowers E_C most, by more than ``margin`` per identity it moves (the single-identity
    evidence rule, for each member), is kept, for at most ``rounds`` rounds. Only
    identities without missing inputs take part (``registered`` [d2, d3]): with estimates in the
    tensor, a group of identities exchanging labels is judged on shapes fitted to the old labels.
    Returns (labelling, [(a, b, identities moved)], evaluations).
    """
    d2, d3 = perm.shape
    perm = perm.copy()
    rows = np.arange(d2)
    pair_list = [(a, b) for a in range(d3) for b in range(a + 1, d3)]
    moves, evaluations = [], 0

    def exchanged(sigma, a, b):
        out = sigma.copy()
        out[a], out[b] = sigma[b], sigma[a]
        return out

    complete = registered.all(1)
    for _ in range(rounds if complete.sum() >= 2 else 0):
        singles = [IdentityEnergy(G4, perm, i, delta) for i in range(d2)]
        energy = singles[0](perm[0])
        cost = np.array([[f(exchanged(perm[i], a, b)) for a, b in pair_list] for i, f in enumerate(singles)])
        evaluations += cost.size + 1
        cost -= energy
        best = None
        for k in np.argsort(np.median(cost, 0), kind="stable")[:pairs]:
            a, b = pair_list[k]
            able = complete.copy()
            if able.sum() < 2:
                continue
            flip = able & (cost[:, k] < np.median(cost[able, k]))
            trial = perm.copy()
            trial[flip] = [exchanged(trial[i], a, b) for i in np.flatnonzero(flip)]
            e_trial = None
            for _ in range(sweeps):
                changed = False
                for i in np.flatnonzero(able):
                    f = IdentityEnergy(G4, trial, i, delta)
                    e_here, e_other = f(trial[i]), f(exchanged(trial[i], a, b))
                    evaluations += 2
                    e_trial = e_here
                    if e_other < e_here:
                        trial[i], e_trial, changed = exchanged(trial[i], a, b), e_other, True
                if not changed:
                    break
            if e_trial is None:
                continue
            # every identity moved must clear the single-identity margin
            net = energy - e_trial - margin * int((trial != perm).any(1).sum())
            if net > 0 and (best is None or net > best[0]):
                best = (net, a, b, trial)
        if best is None:
            break
        _, a, b, trial = best
        moved = np.flatnonzero((trial != perm).any(1))
        perm = trial
        moves.append((a, b, moved.tolist()))
    return perm, moves, evaluations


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


def relabel_pass(gram: torch.Tensor, perm: torch.Tensor, d2: int, d3: int, seed: int,
                 settings: Optional[RelabelSettings] = None,
                 registered: Optional[torch.Tensor] = None, interaction_rank=(0, 0)) -> PassReport:
    """One pass over all identities in a fresh seeded random order (each sees the labelling as
    updated by those before it).

    Args:
        gram: centred Gram matrix [N, N] of the complete current tensor, input-slot order.
        perm: current labelling long [d2, d3].
        registered: bool [d2, d3] in input order (None: all); the other inputs' shapes are
            estimates, which the energies replace by stand-ins (see ``RelabelSettings.stand_ins``).
        interaction_rank: (r2, r3) of the completion's interaction term, used by the consistent
            stand-ins ((0, 0): additive).
    Returns a :class:`PassReport`; ``permutation`` is the new labelling.
    """
    settings = settings or RelabelSettings()
    settings.validate()
    t0 = time.perf_counter()
    G = gram.detach().cpu().double().numpy()
    G4 = G.reshape(d2, d3, d2, d3)
    delta = settings.delta + settings.relative_delta * float(np.trace(G)) / (d2 * d3)
    current = perm.cpu().numpy().astype(np.int64).copy()
    has_data = np.ones((d2, d3), bool) if registered is None else registered.cpu().numpy().astype(bool)

    def energy(i):
        missing = ~has_data[i]
        if not missing.any():
            return IdentityEnergy(G4, current, i, delta)
        if settings.stand_ins == "consistent":
            return ConsistentIdentityEnergy(G, current, i, delta, missing, interaction_rank)
        return IdentityEnergy(G4, current, i, delta, missing, virtual_shapes(G, current, has_data, i))

    def evidence(i, sigma):
        """The extra E_C gain labelling ``sigma`` of identity i must show for putting missing
        inputs at other positions than the input labels do: ``missing_margin`` or nothing."""
        missing = ~has_data[i]
        return missing_margin if missing.any() and not np.array_equal(missing[sigma], missing) else 0.0

    def supported(i, f, cand, e0, e_cand):
        """The evidence rule: ``cand`` replaces identity i's current labelling when it lowers
        E_C + evidence by more than ``margin``. The missing inputs' evidence is charged against the
        input labels, not the current ones, so an identity whose missing inputs an early pass moved
        (while others were still mislabelled) can move on or back without paying it again. A change
        that moves missing inputs must also fit identity i's registered shapes better."""
        if np.array_equal(cand, current[i]):
            return False
        if not (e0 + evidence(i, current[i])) - (e_cand + evidence(i, cand)) > margin:
            return False
        missing = ~has_data[i]
        if np.array_equal(missing[cand], missing[current[i]]):
            return True
        if settings.stand_ins == "consistent":
            # E_C barely tells a missing input from a registered one at a similar position (a
            # stand-in fits wherever it goes, and a misplaced shape's error lies along the
            # expression mode, which log-det charges little); least squares does
            return f.residual(cand) < f.residual(current[i])
        # additive stand-ins: the gain must also hold with the mean shape standing in
        zero = (np.zeros((d3, d2 * d3)), np.zeros((d3, d3)))
        plain = IdentityEnergy(G4, current, i, delta, missing, zero)
        return (plain(current[i]) + evidence(i, current[i])) - (plain(cand) + evidence(i, cand)) > margin

    rng = np.random.default_rng(seed)
    report = PassReport(perm.clone())
    if d3 < 2:
        report.skipped = "a single expression has nothing to relabel"
        return report
    if d2 < settings.min_identities:
        report.skipped = (f"{d2} identities are too few to tell a label error from sampling noise "
                          f"(relabelling needs at least {settings.min_identities})")
        return report
    swaps = max(1, int(math.floor(0.1 * d3 + 0.5)))
    # tau_0 as the original: half the sum of |dE| under full random permutations of ~10% of identities
    tau_ids = rng.choice(d2, size=min(max(int(math.floor(0.1 * d2 + 0.5)), 1), d2), replace=False)
    tau0, evaluations, moves = 0.0, 0, []
    for i in range(d2):
        f = energy(i)
        e0 = f(current[i])
        if i in tau_ids:
            tau0 += 0.5 * abs(f(rng.permutation(current[i])) - e0)
            evaluations += 1
        # the data's scale of one label error: |dE| of random neighbour moves on every identity
        for _ in range(3):
            moves.append(abs(f(_neighbour(current[i], swaps, rng)) - e0))
        evaluations += 4
    scale = float(np.median(moves))
    margin = settings.margin_factor * scale
    missing_margin = settings.missing_margin_factor * scale
    report.tau0, report.margin, report.scale = tau0, margin, scale
    report.missing_margin = missing_margin
    start = current.copy()
    stats: dict = {}
    # cheap sweeps first: each identity to its best assignment-problem labelling, repeated until no
    # identity moves, so that mislabelled identities agree on a consensus before the slow search
    for _ in range(settings.sweeps):
        moved = False
        for i in rng.permutation(d2).tolist():
            f = energy(i)
            e0 = f(current[i])
            cand, e_cand, n_eval = assignment_candidates(f, current[i])
            evaluations += n_eval + 1
            if supported(i, f, cand, e0, e_cand):
                current[i], moved = cand, True
        if not moved:
            break
    for i in rng.permutation(d2).tolist():
        f = energy(i)
        best, e0, e_best, n_eval = threshold_accepting(f, current[i], tau0, rng, settings, stats)
        evaluations += n_eval
        accepted = supported(i, f, best, e0, e_best)
        if accepted:
            current[i] = best
        report.changes.append(IdentityChange(i, start[i].tolist(), current[i].tolist(), e0, e_best, margin,
                                             not np.array_equal(current[i], start[i]), n_eval))
    if settings.group_moves:
        current, report.group_moves, n_eval = group_moves(G4, current, has_data, delta, margin)
        evaluations += n_eval
        for change in report.changes:
            change.after = current[change.identity].tolist()
            change.accepted = change.after != change.before
    report.acceptance_rate = stats.get("accepted", 0) / max(stats.get("proposed", 0), 1)
    report.permutation = torch.from_numpy(current).to(perm.device)
    report.evaluations = evaluations
    report.seconds = time.perf_counter() - t0
    return report


def to_input_order(shapes: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """[d2, d3, ...] tensor in a labelling -> the input labelling: slot (i, perm[i, e]) = shapes[i, e]."""
    index = perm.reshape(perm.shape + (1,) * (shapes.dim() - 2)).expand_as(shapes)
    return torch.empty_like(shapes).scatter_(1, index, shapes)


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
