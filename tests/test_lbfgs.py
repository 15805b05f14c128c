"""The lean L-BFGS driver against torch.optim.LBFGS: the same evaluated points, bit for bit."""
import pytest
import torch

from rmm_torch.lbfgs import minimise
from rmm_torch.trainer import RMMConfig, RMMTrainer

from test_trainer import low_rank_db


def _energy(n=200, seed=0):
    """A non-quadratic, ill-conditioned energy with a closed-form gradient, on [n // 2, 2] tensors."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, n, generator=g, dtype=torch.float64)
    A = A @ A.T / n + 0.01 * torch.eye(n, dtype=torch.float64)
    b = torch.randn(n, generator=g, dtype=torch.float64)

    def energy(x):
        x = x.reshape(-1)
        Ax = A @ x
        value = 0.5 * x @ Ax - b @ x + 0.1 * (x ** 4).sum() + torch.log(torch.cosh(3 * x)).sum()
        return float(value), (Ax - b + 0.4 * x ** 3 + 3 * torch.tanh(3 * x)).reshape(n // 2, 2)

    return energy, torch.full((n // 2, 2), 0.5, dtype=torch.float64)


@pytest.mark.parametrize("scale, with_initial", [(1.0, False), (7.3, True)])
def test_lean_driver_evaluates_what_torch_lbfgs_evaluates(scale, with_initial):
    energy, start = _energy()
    runs = {}
    for impl in ("torch", "lean"):
        seen = []

        def recorded(x, seen=seen):
            seen.append(x.clone())
            return energy(x)

        initial = energy(start) if with_initial else None
        best, value = minimise(recorded, start, 40, 5, scale=scale, initial=initial, implementation=impl)
        runs[impl] = (torch.stack(seen), best, value)
    (pts_t, best_t, val_t), (pts_l, best_l, val_l) = runs["torch"], runs["lean"]
    assert pts_t.shape == pts_l.shape and pts_t.shape[0] >= 20
    assert torch.equal(pts_t, pts_l)
    assert torch.equal(best_t, best_l) and val_t == val_l and best_l.shape == start.shape
    assert val_l < energy(start)[0]


def test_lean_driver_keeps_start_when_nothing_beats_best_value():
    energy, start = _energy()
    best, value = minimise(energy, start, 10, 5, best_value=-1e300)
    assert best is start and value == -1e300


def test_paper_pass_identical_with_either_driver():
    db, _ = low_rank_db(seed=2)
    shapes = {impl: RMMTrainer(RMMConfig.paper(outer_iterations=2, lbfgs_max_eval=20, lbfgs_impl=impl)).fit(db).shapes
              for impl in ("lean", "torch")}
    assert torch.equal(shapes["lean"], shapes["torch"])


def test_unknown_driver_refused():
    energy, start = _energy()
    with pytest.raises(ValueError, match="implementation"):
        minimise(energy, start, 5, 5, implementation="scipy")
    with pytest.raises(ValueError, match="lbfgs_impl"):
        RMMTrainer(RMMConfig(lbfgs_impl="scipy"))
