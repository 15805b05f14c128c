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
        missing_margin_factor: the margin (same scale) for a change that moves missing inputs to
            other positions, which must also clear it with them imputed by the mean shape: an
            imputed shape fits wherever it is put, so such a change needs stronger evidence.
        sweeps: at most this many sweeps of assignment-problem moves (:func:`assignment_candidates`)
            before the threshold-accepting search, until no identity moves.
        delta: delta_2 = delta_3 of E_C.
    """

    levels: int = 10
    candidates: int = 200
    patience: int = 50
    neighbours: str = "current"
    margin_factor: float = 0.01
    min_identities: int = 5
    missing_margin_factor: float = 0.5
    sweeps: int = 10
    delta: float = 0.01

    def validate(self) -> None:
        if self.neighbours not in NEIGHBOURS:
            raise ValueError(f"relabel neighbours must be one of {NEIGHBOURS}, got '{self.neighbours}'")
        if self.levels < 1 or self.candidates < 1 or self.patience < 0:
            raise ValueError("relabel levels and candidates must be >= 1 and patience >= 0")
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
    scale: float = 0.0  # median |dE| of one random neighbour move: the data's scale of a label error
    evaluations: int = 0
    seconds: float = 0.0
    skipped: str = ""
    acceptance_rate: float = 0.0  # threshold accepting: accepted / proposed moves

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
    cand = solve(energy.matching_cost())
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
                 registered: Optional[torch.Tensor] = None) -> PassReport:
    """One pass over all identities in a fresh seeded random order (each sees the labelling as
    updated by those before it).

    Args:
        gram: centred Gram matrix [N, N] of the complete current tensor, input-slot order.
        perm: current labelling long [d2, d3].
        registered: bool [d2, d3] in input order (None: all); the other inputs' shapes are
            estimates, which :class:`IdentityEnergy` replaces by each position's virtual shape.
    Returns a :class:`PassReport`; ``permutation`` is the new labelling.
    """
    settings = settings or RelabelSettings()
    settings.validate()
    t0 = time.perf_counter()
    G = gram.detach().cpu().double().numpy()
    G4 = G.reshape(d2, d3, d2, d3)
    current = perm.cpu().numpy().astype(np.int64).copy()
    has_data = np.ones((d2, d3), bool) if registered is None else registered.cpu().numpy().astype(bool)

    def energy(i):
        missing = ~has_data[i]
        if not missing.any():
            return IdentityEnergy(G4, current, i, settings.delta)
        return IdentityEnergy(G4, current, i, settings.delta, missing, virtual_shapes(G, current, has_data, i))

    def supported(i, f, cand, e0, e_cand):
        """The evidence rule. With missing inputs, the gain must also hold when they stand for the
        mean shape instead of the additive prediction: an imputed shape fits its position better
        than real data would, so moving it around must not be what makes a labelling look better."""
        if not e0 - e_cand > margin or np.array_equal(cand, current[i]):
            return False
        missing = ~has_data[i]
        if not missing.any() or np.array_equal(missing[cand], missing[current[i]]):
            return True
        if not e0 - e_cand > settings.missing_margin_factor * scale:
            return False
        zero = (np.zeros((d3, d2 * d3)), np.zeros((d3, d3)))
        plain = IdentityEnergy(G4, current, i, settings.delta, missing, zero)
        return plain(current[i]) - plain(cand) > settings.missing_margin_factor * scale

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
    report.tau0, report.margin, report.scale = tau0, margin, scale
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
