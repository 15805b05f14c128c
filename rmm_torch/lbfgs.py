"""The one L-BFGS driver of the shape-wise pass (vertex-space shapes and correspondence sub-runs)."""
from __future__ import annotations

import math
from typing import Callable, Optional, Tuple

import torch

Energy = Callable[[torch.Tensor], Tuple[float, torch.Tensor]]


def minimise(energy: Energy, start: torch.Tensor, max_eval: int, history: int, scale: float = 1.0,
             initial: Optional[Tuple[float, torch.Tensor]] = None,
             best_value: float = math.inf) -> Tuple[torch.Tensor, float]:
    """``torch.optim.LBFGS`` (strong-Wolfe line search, zero tolerances, so the evaluation budget
    ``max_eval`` is what stops it) on ``energy(x) -> (value, gradient)`` from ``start``.

    The objective L-BFGS sees is divided by ``scale`` (a constant, so the minimiser is unchanged).
    ``initial``: (value, gradient) at ``start`` when the caller already has them (e.g. to choose
    ``scale``); the first evaluation then reuses them. Returns the best evaluated point and its value
    (as VNL's L-BFGS-B does); ``start`` itself when no evaluation beats ``best_value``.
    """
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
