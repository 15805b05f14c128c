"""Energy terms and the one optimiser of the package: ``torch.optim.LBFGS`` with a closure built
from terms.

A *term* is a small object with ``value_and_grad(x) -> (float, gradient of x's shape)``: the value
as a Python float and the analytic gradient as a fresh tensor (no autograd graph: the closure sets
``.grad`` itself). :class:`Objective` sums weighted terms; :func:`lbfgs_minimise` runs one
``torch.optim.LBFGS.step`` on one leaf tensor with that objective.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Protocol, Sequence, Tuple

import torch

from .settings import setting


class Term(Protocol):
    """An energy term: value (float) and gradient (a fresh tensor of x's shape) at x.

    A term may also have ``accumulate(x, grad, weight) -> (value, grad + weight * gradient)``, a
    new tensor made in the term's own last call (saves a torch call per evaluation in a sum)."""

    def value_and_grad(self, x: torch.Tensor) -> Tuple[float, torch.Tensor]: ...


@dataclass
class LBFGSSettings:
    """One ``torch.optim.LBFGS.step`` per shape visit (strong-Wolfe line search, zero tolerances, so the
    evaluation budget is what stops it)."""

    max_eval: int = setting(50, "energy evaluations per shape visit (original: 50)", ge=1)
    history: int = setting(5, "L-BFGS memory (original: 5)", ge=1)


class FunctionTerm:
    """A function ``f(x) -> (value, gradient)`` as a term."""

    def __init__(self, function: Callable[[torch.Tensor], Tuple[float, torch.Tensor]]):
        self.function = function

    def value_and_grad(self, x: torch.Tensor) -> Tuple[float, torch.Tensor]:
        return self.function(x)


class Objective:
    """sum_k w_k term_k(x) as a term. The first term's gradient tensor is reused as the sum's
    (terms return fresh tensors); later terms add theirs with ``accumulate`` where they have it."""

    def __init__(self, terms: Sequence[Tuple[float, Term]]):
        self.terms = [(float(w), t) for w, t in terms if w != 0.0]
        if not self.terms:
            raise ValueError("an objective needs at least one term with a non-zero weight")

    def value_and_grad(self, x: torch.Tensor) -> Tuple[float, torch.Tensor]:
        value, grad = 0.0, None
        for w, term in self.terms:
            if grad is None:
                v, grad = term.value_and_grad(x)
                if w != 1.0:
                    grad.mul_(w)
            elif hasattr(term, "accumulate"):
                v, grad = term.accumulate(x, grad, w)
            else:
                v, g = term.value_and_grad(x)
                grad.add_(g, alpha=w)
            value += w * v
        return value, grad


def lbfgs_minimise(objective: Term, x: torch.Tensor, settings: LBFGSSettings, scale: float = 1.0,
                   initial: Optional[Tuple[float, torch.Tensor]] = None,
                   best_value: float = math.inf) -> Tuple[float, int]:
    """Minimise ``objective`` over the leaf tensor ``x`` in place with one ``torch.optim.LBFGS.step``.

    The objective L-BFGS sees is divided by ``scale`` (a constant, so the minimiser is unchanged;
    see :class:`rmm_torch.stages.shapewise.ShapeWisePass` for why). ``initial``: (value, gradient)
    at ``x`` when the caller already has them; the first evaluation then reuses them. On return
    ``x`` holds the best evaluated point (as VNL's L-BFGS-B does; L-BFGS itself ends at its last
    iterate), or is unchanged when no evaluation beats ``best_value``. Returns (its value,
    evaluations made).
    """
    needed_grad = x.requires_grad
    x.requires_grad_(True)
    start = x.detach().clone()
    best = [best_value, start]
    pending = [initial]
    evaluations = [0]
    opt = torch.optim.LBFGS([x], lr=1.0, max_iter=settings.max_eval, max_eval=settings.max_eval,
                            history_size=settings.history, line_search_fn="strong_wolfe",
                            tolerance_grad=0.0, tolerance_change=0.0)

    def closure():
        if pending[0] is not None:
            (value, grad), pending[0] = pending[0], None
        else:
            value, grad = objective.value_and_grad(x.detach())
            evaluations[0] += 1
        x.grad = grad.div_(scale) if scale != 1.0 else grad
        if value < best[0]:
            # a copy per improvement, not per evaluation: the best point is usually the latest
            best[0], best[1] = value, x.detach().clone()
        return value / scale  # LBFGS takes float(loss): a Python float builds no tensor

    opt.step(closure)
    with torch.no_grad():
        x.copy_(best[1])
    x.grad = None
    x.requires_grad_(needed_grad)
    return best[0], evaluations[0]
