"""The searches over one identity's labellings: assignment-problem candidates, transposition
descent, threshold accepting (paper Algorithm 2) and group moves over many identities at once."""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from .energy import IdentityEnergy
from .settings import RelabelSettings

#: threshold accepting: a level ends after more than this many consecutive rejections (the original's)
PATIENCE = 50
#: where a candidate comes from: "current" (paper Algorithm 2, a neighbour of the last accepted
#: labelling, so an accepted uphill move can lead somewhere) or "best" (the original tool: always a
#: neighbour of the best labelling, a random local search)
NEIGHBOURS_OF = "current"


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


def neighbour(sigma: np.ndarray, swaps: int, rng: np.random.Generator) -> np.ndarray:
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
            base = cur if NEIGHBOURS_OF == "current" else best
            cand = neighbour(base, swaps, rng)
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
                if rejections > PATIENCE:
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
            # every identity moved must clear the single-identity margin; a descent back to the
            # start moves no one, and its rounding-level "gain" is no move (seen with numpy 2.4)
            moved = int((trial != perm).any(1).sum())
            net = energy - e_trial - margin * moved
            if moved and net > 0 and (best is None or net > best[0]):
                best = (net, a, b, trial)
        if best is None:
            break
        _, a, b, trial = best
        moved = np.flatnonzero((trial != perm).any(1))
        perm = trial
        moves.append((a, b, moved.tolist()))
    return perm, moves, evaluations
