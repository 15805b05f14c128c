"""The one L-BFGS driver of the shape-wise pass (vertex-space shapes and correspondence sub-runs).

Two implementations of the same algorithm, chosen by ``implementation``:

* ``"torch"``: ``torch.optim.LBFGS`` itself (strong-Wolfe line search, zero tolerances).
* ``"lean"`` (default): the same iteration written for one flat tensor, with torch's own
  strong-Wolfe line search (``torch.optim.lbfgs._strong_wolfe``). It evaluates exactly the points
  ``torch.optim.LBFGS`` evaluates (tested bit for bit), but keeps the scalars of the two-loop
  recursion as Python floats and does not copy parameters in and out of an optimizer around
  every evaluation. Why: at 3n = 10,344 variables and with a trivial closure,
  ``torch.optim.LBFGS`` costs 0.53-0.67 ms of its own per evaluation, about as much as E_C; the
  lean driver costs 0.29 ms. The paper-mode completion makes 44,000 evaluations (50 x 7, 25 %
  missing); in paired runs it is about 10% faster with the lean driver (less than the overhead
  difference suggests: in situ the energies' memory traffic dominates).

Falls back to ``torch.optim.LBFGS`` when torch no longer provides ``_strong_wolfe``.
"""
from __future__ import annotations

import math
from typing import Callable, Optional, Tuple

import torch

try:  # torch's own line search, so both implementations search identically
    from torch.optim.lbfgs import _strong_wolfe
except ImportError:  # pragma: no cover - depends on the torch version
    _strong_wolfe = None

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
    if implementation == "lean" and _strong_wolfe is not None:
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


def _lean(energy, start, max_eval, history, scale, initial, best_value):
    """``torch.optim.LBFGS.step`` with lr = 1, max_iter = max_eval and zero tolerances, for one
    flat tensor; the statement order and arithmetic follow torch's so the iterates agree."""
    best = [best_value, start]
    shape = start.shape  # torch.optim.LBFGS works on the flattened parameter; so does this

    def evaluate(x, value_grad=None):
        value, grad = energy(x.view(shape)) if value_grad is None else value_grad
        if value < best[0]:
            best[0], best[1] = value, x.view(shape)
        grad = grad.reshape(-1)
        grad = grad / scale if scale != 1.0 else grad
        return value / scale, grad

    def along(x, t, d):  # the line search's objective: evaluate at x + t d
        return evaluate(x.add(d, alpha=t))

    x = start.reshape(-1).clone()
    loss, g = evaluate(x, initial)
    evals = 1
    if g.abs().max() <= 0.0:
        return best[1], best[0]
    dirs, steps, rho = [], [], []
    d = t = prev_g = None
    h_diag = 1.0
    for n_iter in range(1, max_eval + 1):
        if n_iter == 1:
            d = g.neg()
        else:
            y = g.sub(prev_g)
            s = d.mul(t)
            ys = float(y.dot(s))
            if ys > 1e-10:
                if len(dirs) == history:
                    dirs.pop(0)
                    steps.pop(0)
                    rho.pop(0)
                dirs.append(y)
                steps.append(s)
                rho.append(1.0 / ys)
                h_diag = ys / float(y.dot(y))
            q = g.neg()
            al = [0.0] * len(dirs)
            for k in range(len(dirs) - 1, -1, -1):
                al[k] = float(steps[k].dot(q)) * rho[k]
                q.add_(dirs[k], alpha=-al[k])
            d = r = torch.mul(q, h_diag)
            for k in range(len(dirs)):
                be = float(dirs[k].dot(r)) * rho[k]
                r.add_(steps[k], alpha=al[k] - be)
        prev_g = g
        t = min(1.0, 1.0 / float(g.abs().sum())) if n_iter == 1 else 1.0
        gtd = g.dot(d)
        if gtd > 0.0:
            break
        loss, g, t, ls_evals = _strong_wolfe(along, x, t, d, loss, g, gtd, max_ls=max_eval - evals)
        x = x.add(d, alpha=t)
        evals += ls_evals
        if evals >= max_eval or g.abs().max() <= 0.0 or d.mul(t).abs().max() <= 0.0:
            break
    return best[1], best[0]
