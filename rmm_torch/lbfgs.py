"""The one L-BFGS driver of the shape-wise pass (vertex-space shapes and correspondence sub-runs).

Two implementations of the same algorithm, chosen by ``implementation``:

* ``"torch"``: ``torch.optim.LBFGS`` itself (strong-Wolfe line search, zero tolerances).
* ``"lean"`` (default): ``torch.optim.LBFGS.step``'s iteration (lr 1, zero tolerances, the same
  history rule, first step, stopping tests and strong-Wolfe line search with its constants) for one
  flat tensor, with two changes of *arithmetic*, not of algorithm:

  - the two-loop recursion runs on inner products: the stored pairs (s_k, y_k) are rows of one
    buffer, so one mat-vec gives every s_k.g and y_k.g, one [2, 2(m+1)] product the new pair's
    inner products with the others, and the direction is one ``addmv`` (written straight into the
    next pair's row). With g.d that is 6 torch calls on [3n] vectors per iteration instead of about 4m + 6;
  - the line search keeps its function values, slopes and brackets as Python floats, not 0-dim
    tensors, and copies no gradients (the energy returns a fresh gradient tensor per call).

  Its iterates agree with ``torch.optim.LBFGS``'s to rounding (tested; rounding differences grow
  along a run as in any two BLAS orderings). Why: at 3n = 10,344 variables ``torch.optim.LBFGS``
  costs 0.43-0.6 ms of its own per evaluation, a statement-by-statement port of it 0.33-0.36 ms and
  this driver 0.12-0.15 ms (measured with a 20 us energy), against about 1 ms for E_C + E_R; the
  paper-mode completion makes 44,000 evaluations (50 x 7, 25 % missing), and in situ every torch
  call costs 2-3 times more than in isolation (E_C's passes evict the caches).

Energy contract: ``energy(x) -> (value: float, gradient)``, the gradient a tensor of x's shape that
the energy does not modify afterwards.
"""
from __future__ import annotations

import math
from typing import Callable, List, Optional, Tuple

import numpy as np
import torch

Energy = Callable[[torch.Tensor], Tuple[float, torch.Tensor]]
IMPLEMENTATIONS = ("lean", "torch")


def minimise(energy: Energy, start: torch.Tensor, max_eval: int, history: int, scale: float = 1.0,
             initial: Optional[Tuple[float, torch.Tensor]] = None,
             best_value: float = math.inf, implementation: str = "lean") -> Tuple[torch.Tensor, float]:
    """L-BFGS (strong-Wolfe line search, zero tolerances, so the evaluation budget ``max_eval`` is
    what stops it) on ``energy(x) -> (value, gradient)`` from ``start``.

    The objective L-BFGS sees is divided by ``scale`` (a constant, so the minimiser is unchanged).
    ``initial``: (value, gradient) at ``start`` when the caller already has them (e.g. to choose
    ``scale``); the first evaluation then reuses them. Returns the best evaluated point and its value
    (as VNL's L-BFGS-B does); ``start`` itself when no evaluation beats ``best_value``.
    """
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"L-BFGS implementation must be one of {IMPLEMENTATIONS}, got '{implementation}'")
    if history < 1 or max_eval < 1:
        raise ValueError(f"L-BFGS needs history >= 1 and max_eval >= 1, got {history} and {max_eval}")
    if implementation == "lean":
        return _lean(energy, start, max_eval, history, scale, initial, best_value)
    return _torch(energy, start, max_eval, history, scale, initial, best_value)


def _torch(energy, start, max_eval, history, scale, initial, best_value):
    x = start.clone().requires_grad_(True)
    opt = torch.optim.LBFGS([x], lr=1.0, max_iter=max_eval, max_eval=max_eval, history_size=history,
                            line_search_fn="strong_wolfe", tolerance_grad=0.0, tolerance_change=0.0)
    best = [best_value, start]
    pending = [initial]

    def closure():
        # LBFGS only needs float(loss): a Python float avoids a tensor per evaluation
        if pending[0] is not None:
            (value, grad), pending[0] = pending[0], None
        else:
            value, grad = energy(x.detach())
        x.grad = grad / scale if scale != 1.0 else grad
        if value < best[0]:
            best[0], best[1] = value, x.detach().clone()
        return value / scale

    opt.step(closure)
    return best[1], best[0]


def _cubic_minimum(x1: float, f1: float, g1: float, x2: float, f2: float, g2: float,
                   bounds: Optional[Tuple[float, float]] = None) -> float:
    """Minimiser of the cubic through (x1, f1, slope g1) and (x2, f2, g2), clamped to ``bounds``
    (default: between x1 and x2); the midpoint when the cubic has no minimum (torch's formula)."""
    lo, hi = bounds if bounds is not None else ((x1, x2) if x1 <= x2 else (x2, x1))
    d1 = g1 + g2 - 3 * (f1 - f2) / (x1 - x2)
    d2_square = d1 * d1 - g1 * g2
    if d2_square < 0:
        return (lo + hi) / 2.0
    d2 = math.sqrt(d2_square)
    if x1 <= x2:
        at = x2 - (x2 - x1) * ((g2 + d2 - d1) / (g2 - g1 + 2 * d2))
    else:
        at = x1 - (x1 - x2) * ((g1 + d2 - d1) / (g1 - g2 + 2 * d2))
    return min(max(at, lo), hi)


def _strong_wolfe(along, d: torch.Tensor, t: float, f: float, g: torch.Tensor, gtd: float, max_ls: int,
                  c1: float = 1e-4, c2: float = 0.9, tolerance_change: float = 1e-9):
    """``torch.optim.lbfgs._strong_wolfe`` (bracketing, then zoom by safeguarded cubic interpolation)
    with float bookkeeping. ``along(t) -> (f, g, g.d)`` evaluates at x + t d.
    Returns (f, g, t, evaluations) of the accepted step."""
    f_new, g_new, gtd_new = along(t)
    evals, ls_iter, done = 1, 0, False
    t_prev, f_prev, g_prev, gtd_prev = 0.0, f, g, gtd
    while ls_iter < max_ls:
        if f_new > f + c1 * t * gtd or (ls_iter > 1 and f_new >= f_prev):
            bracket, b_f, b_g, b_gtd = [t_prev, t], [f_prev, f_new], [g_prev, g_new], [gtd_prev, gtd_new]
            break
        if abs(gtd_new) <= -c2 * gtd:
            bracket, b_f, b_g, done = [t], [f_new], [g_new], True
            break
        if gtd_new >= 0:
            bracket, b_f, b_g, b_gtd = [t_prev, t], [f_prev, f_new], [g_prev, g_new], [gtd_prev, gtd_new]
            break
        step = _cubic_minimum(t_prev, f_prev, gtd_prev, t, f_new, gtd_new, (t + 0.01 * (t - t_prev), t * 10))
        t_prev, f_prev, g_prev, gtd_prev = t, f_new, g_new, gtd_new
        t = step
        f_new, g_new, gtd_new = along(t)
        evals += 1
        ls_iter += 1
    if ls_iter == max_ls:
        bracket, b_f, b_g = [0.0, t], [f, f_new], [g, g_new]
    low, high = (0, 1) if b_f[0] <= b_f[-1] else (1, 0)
    insufficient, d_norm = False, None
    while not done and ls_iter < max_ls:
        if d_norm is None:
            d_norm = float(d.abs().max())
        if abs(bracket[1] - bracket[0]) * d_norm < tolerance_change:
            break
        t = _cubic_minimum(bracket[0], b_f[0], b_gtd[0], bracket[1], b_f[1], b_gtd[1])
        top, bottom = max(bracket), min(bracket)
        eps = 0.1 * (top - bottom)
        if min(top - t, t - bottom) < eps:  # too close to an end: step 0.1 of the bracket inside it
            if insufficient or t >= top or t <= bottom:
                t = top - eps if abs(t - top) < abs(t - bottom) else bottom + eps
                insufficient = False
            else:
                insufficient = True
        else:
            insufficient = False
        f_new, g_new, gtd_new = along(t)
        evals += 1
        ls_iter += 1
        if f_new > f + c1 * t * gtd or f_new >= b_f[low]:
            bracket[high], b_f[high], b_g[high], b_gtd[high] = t, f_new, g_new, gtd_new
            low, high = (0, 1) if b_f[0] <= b_f[1] else (1, 0)
        else:
            if abs(gtd_new) <= -c2 * gtd:
                done = True
            elif gtd_new * (bracket[high] - bracket[low]) >= 0:
                bracket[high], b_f[high], b_g[high], b_gtd[high] = bracket[low], b_f[low], b_g[low], b_gtd[low]
            bracket[low], b_f[low], b_g[low], b_gtd[low] = t, f_new, g_new, gtd_new
    return b_f[low], b_g[low], bracket[low], evals


def _lean(energy, start, max_eval, history, scale, initial, best_value):
    """``torch.optim.LBFGS.step`` with lr = 1, max_iter = max_eval and zero tolerances, for one flat
    tensor, with the two-loop recursion on inner products (module docstring)."""
    best = [best_value, start]
    shape = start.shape

    def evaluate(x, value_grad=None):
        value, grad = energy(x.view(shape)) if value_grad is None else value_grad
        if value < best[0]:
            best[0], best[1] = value, x.view(shape)
        grad = grad.reshape(-1)
        return value / scale, (grad / scale if scale != 1.0 else grad)

    x = start.reshape(-1).clone()
    loss, g = evaluate(x, initial)
    evals = 1
    if not bool(g.abs().max() > 0.0):
        return best[1], best[0]
    m = history
    # pair slot p holds s in row 2p and y in row 2p + 1; m + 1 slots, so a new pair has a free one
    pairs = x.new_zeros(2 * (m + 1), x.numel())
    sy = [[0.0] * (m + 1) for _ in range(m + 1)]  # sy[a][b] = s_a . y_b
    yy = [[0.0] * (m + 1) for _ in range(m + 1)]  # yy[a][b] = y_a . y_b
    rho = [0.0] * (m + 1)
    active: List[int] = []  # slots of the stored pairs, oldest first
    h_diag, d, t, prev_g = 1.0, None, None, None
    # direction coefficients: on the CPU a numpy array shared with a tensor, so no tensor is built per iteration
    coef = np.zeros(2 * (m + 1), dtype=np.float64)
    shared = x.device.type == "cpu" and x.dtype == torch.float64
    coef_shared = torch.from_numpy(coef) if shared else None
    x_of = {}

    def along(step):
        trial = x.add(d, alpha=step)
        f_t, g_t = evaluate(trial)
        x_of[step] = trial
        return f_t, g_t, float(g_t.dot(d))

    for n_iter in range(1, max_eval + 1):
        if n_iter == 1:
            free = 0
            d = torch.neg(g, out=pairs[0])
        else:
            p = free  # d is already in row 2p: scale it into s in place
            pairs[2 * p].mul_(t)
            torch.sub(g, prev_g, out=pairs[2 * p + 1])
            # (s_new, y_new) . every row ([2, 2(m + 1)]; this orientation is the fast BLAS call)
            s_dot, y_dot = torch.matmul(pairs[2 * p:2 * p + 2], pairs.T).tolist()
            ys = y_dot[2 * p]
            if ys > 1e-10:
                if len(active) == m:
                    active.pop(0)
                for a in active:
                    sy[a][p], sy[p][a] = y_dot[2 * a], s_dot[2 * a + 1]
                    yy[a][p] = yy[p][a] = y_dot[2 * a + 1]
                sy[p][p], yy[p][p] = ys, y_dot[2 * p + 1]
                rho[p] = 1.0 / ys
                active.append(p)
                h_diag = ys / yy[p][p]
            k = len(active)
            coef.fill(0.0)
            if k:
                dots = torch.mv(pairs, g).tolist()  # s_a . g, y_a . g
                # q = -g - sum al_l y_l (backward); r = h q + sum (al_l - be_l) s_l (forward)
                al = [0.0] * k
                for idx in range(k - 1, -1, -1):
                    a = active[idx]
                    row, sq = sy[a], -dots[2 * a]
                    for l in range(idx + 1, k):
                        sq -= al[l] * row[active[l]]
                    al[idx] = sq * rho[a]
                c = [0.0] * k
                for idx in range(k):
                    a = active[idx]
                    row, yq = yy[a], -dots[2 * a + 1]
                    for l in range(k):
                        yq -= al[l] * row[active[l]]
                    yr = h_diag * yq
                    for l in range(idx):
                        yr += c[l] * sy[active[l]][a]
                    c[idx] = al[idx] - yr * rho[a]
                    coef[2 * a] = c[idx]
                    coef[2 * a + 1] = -h_diag * al[idx]
            free = next(slot for slot in range(m + 1) if slot not in active)
            # the direction goes straight into the next pair's s row (saves a copy per iteration); that
            # row is also a row of pairs.T, read with coefficient 0, so what it holds does not matter
            coef_t = coef_shared if shared else torch.tensor(coef, dtype=g.dtype, device=g.device)
            d = torch.addmv(g, pairs.T, coef_t, beta=-h_diag, out=pairs[2 * free])
        prev_g = g
        t = min(1.0, 1.0 / float(g.abs().sum())) if n_iter == 1 else 1.0
        gtd = float(g.dot(d))
        # torch stops on an uphill direction, and (after the line search) on a zero gradient
        if gtd > 0.0 or (gtd == 0.0 and not bool(g.abs().max() > 0.0)):
            break
        x_of.clear()
        loss, g, t, ls_evals = _strong_wolfe(along, d, t, loss, g, gtd, max_eval - evals)
        x = x_of[t] if t in x_of else x.add(d, alpha=t)
        evals += ls_evals
        if evals >= max_eval or t == 0.0:
            break
    return best[1], best[0]
