"""The lean L-BFGS driver against torch.optim.LBFGS: the same iteration, equal to rounding."""
import pytest
import torch

from rmm_torch.lbfgs import minimise
from rmm_torch.metrics import completion_errors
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


def _recorded_run(energy, start, impl, max_eval=40, history=5, scale=1.0, initial=None):
    seen = []

    def recorded(x):
        seen.append(x.clone())
        return energy(x)

    best, value = minimise(recorded, start, max_eval, history, scale=scale, initial=initial, implementation=impl)
    return torch.stack(seen), best, value


@pytest.mark.parametrize("scale, with_initial, history", [(1.0, False, 5), (7.3, True, 5), (1.0, False, 2)])
def test_lean_driver_follows_torch_lbfgs(scale, with_initial, history):
    """Same points as torch.optim.LBFGS while the run is far from converged (there, rounding
    differences of 1e-16 cannot grow), the same minimum at the end; history 2 exercises the ring."""
    energy, start = _energy()
    initial = energy(start) if with_initial else None
    pts_t, best_t, val_t = _recorded_run(energy, start, "torch", history=history, scale=scale, initial=initial)
    pts_l, best_l, val_l = _recorded_run(energy, start, "lean", history=history, scale=scale, initial=initial)
    assert pts_l.shape[0] >= 20 and best_l.shape == start.shape
    first = 12  # well before convergence: energies still fall by > 1e-6 per step
    rel = (pts_l[:first] - pts_t[:first]).flatten(1).norm(dim=1) / pts_t[:first].flatten(1).norm(dim=1)
    assert float(rel.max()) < 1e-12
    assert abs(val_l - val_t) <= 1e-12 * abs(val_t)
    assert float((best_l - best_t).abs().max()) < 1e-5
    assert val_l < energy(start)[0]


def test_lean_driver_solves_a_quadratic():
    """A convex quadratic with a known minimiser, condition number 100: found to the accuracy that
    function values allow (f resolves 1e-16 of its start, so |x - x*| ~ 1e-7)."""
    g = torch.Generator().manual_seed(3)
    Q, _ = torch.linalg.qr(torch.randn(60, 60, generator=g, dtype=torch.float64))
    A = Q @ torch.diag(torch.logspace(0, 2, 60, dtype=torch.float64)) @ Q.T
    x_star = torch.randn(60, generator=g, dtype=torch.float64)

    def energy(x):
        r = x - x_star
        return float(0.5 * r @ A @ r), A @ r

    best, value = minimise(energy, torch.zeros(60, dtype=torch.float64), 200, 5)
    assert float((best - x_star).abs().max()) < 1e-5 and value < 1e-10


def test_lean_driver_keeps_start_when_nothing_beats_best_value():
    energy, start = _energy()
    best, value = minimise(energy, start, 10, 5, best_value=-1e300)
    assert best is start and value == -1e300


def test_paper_energy_of_one_shape_same_run_with_either_driver():
    """One missing shape's paper-mode energy (E_C + 20 E_R, raw scale): the same points to rounding."""
    from rmm_torch.baselines import avs
    from rmm_torch.energies import GramCache, ShapeCompactness, Smoothness, bilaplacian_operator

    db, _ = low_rank_db(seed=2)
    initial = avs(db)
    d2, d3, n, _ = db.shapes.shape
    cache = GramCache(initial.reshape(d2, d3, -1).clone())
    i, e = (~db.registered).nonzero()[0].tolist()
    compact, smooth = ShapeCompactness(cache, i, e), Smoothness(bilaplacian_operator(db.faces, n))
    target = smooth.L @ initial[i, e]

    def energy(v):
        ec, grad = compact.value_and_grad(v)
        er, grad = smooth.value_and_grad(v, target, add_to=grad, weight=20.0)
        return ec + 20 * er, grad

    start = cache.shape(i, e).reshape(n, 3).clone()
    pts_t, _, val_t = _recorded_run(energy, start, "torch", max_eval=20)
    pts_l, _, val_l = _recorded_run(energy, start, "lean", max_eval=20)
    assert pts_l.shape == pts_t.shape
    moved = (pts_t - start).flatten(1).norm(dim=1).clamp_min(1e-300)
    assert float(((pts_l - pts_t).flatten(1).norm(dim=1) / moved).max()) < 1e-8
    assert abs(val_l - val_t) <= 1e-10 * abs(val_t)


def test_paper_pass_beats_avs_with_either_driver():
    """Over a whole pass the two drivers' rounding differences grow through the shapes' coupling
    (every shape sees the others), so the runs are compared by what they achieve."""
    db, truth = low_rank_db(seed=2)
    avs_error = completion_errors(RMMTrainer(RMMConfig.paper(outer_iterations=0)).fit(db).shapes, truth,
                                  ~db.registered)["median"]
    for impl in ("lean", "torch"):
        result = RMMTrainer(RMMConfig.paper(outer_iterations=2, lbfgs_max_eval=20, lbfgs_impl=impl)).fit(db)
        assert completion_errors(result.shapes, truth, ~db.registered)["median"] < 0.5 * avs_error
        assert torch.equal(result.shapes[db.registered], db.shapes[db.registered].to(result.shapes.dtype))


def test_unknown_driver_refused():
    energy, start = _energy()
    with pytest.raises(ValueError, match="implementation"):
        minimise(energy, start, 5, 5, implementation="scipy")
    with pytest.raises(ValueError, match="lbfgs_impl"):
        RMMTrainer(RMMConfig(lbfgs_impl="scipy"))
    with pytest.raises(ValueError, match="history"):
        minimise(energy, start, 5, 0)
    with pytest.raises(ValueError, match="lbfgs_history"):
        RMMTrainer(RMMConfig(lbfgs_history=0))
