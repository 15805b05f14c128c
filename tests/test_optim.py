"""The optimiser is torch.optim.LBFGS with closures built from energy terms; the data tensor is
parameters over one storage."""
import pytest
import torch

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.energies import (GramCache, ShapeCompactness, Smoothness, SmoothnessTerm, bilaplacian_operator,
                                compactness)
from rmm_torch.optim import FunctionTerm, LBFGSSettings, Objective, lbfgs_minimise
from rmm_torch.data_tensor import DataTensor
from rmm_torch.synthetic import builtin_face_model, make_database


def _quadratic(n=60, seed=3):
    g = torch.Generator().manual_seed(seed)
    Q, _ = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=torch.float64))
    A = Q @ torch.diag(torch.logspace(0, 2, n, dtype=torch.float64)) @ Q.T
    x_star = torch.randn(n, generator=g, dtype=torch.float64)

    def f(x):
        r = x - x_star
        return float(0.5 * r @ A @ r), A @ r

    return f, x_star


def test_lbfgs_minimise_finds_a_known_minimiser():
    f, x_star = _quadratic()
    x = torch.zeros(60, dtype=torch.float64)
    value, evaluations = lbfgs_minimise(FunctionTerm(f), x, LBFGSSettings(max_eval=200, history=5))
    assert 0 < evaluations <= 200 and float((x - x_star).abs().max()) < 1e-6 and value < 1e-12
    assert x.grad is None


def test_lbfgs_minimise_keeps_the_start_when_nothing_beats_best_value():
    f, _ = _quadratic()
    x = torch.zeros(60, dtype=torch.float64)
    value, _ = lbfgs_minimise(FunctionTerm(f), x, LBFGSSettings(max_eval=10), best_value=-1.0)
    assert value == -1.0 and torch.equal(x, torch.zeros(60, dtype=torch.float64))


def test_lbfgs_scale_does_not_move_the_minimiser():
    f, x_star = _quadratic(seed=4)
    a, b = torch.zeros(60, dtype=torch.float64), torch.zeros(60, dtype=torch.float64)
    lbfgs_minimise(FunctionTerm(f), a, LBFGSSettings(max_eval=300))
    lbfgs_minimise(FunctionTerm(f), b, LBFGSSettings(max_eval=300), scale=37.0, initial=f(b))
    assert float((a - x_star).abs().max()) < 1e-6 and float((b - x_star).abs().max()) < 1e-6


def test_objective_sums_weighted_terms_with_and_without_accumulate():
    src = builtin_face_model(grid=8)
    n = src.mean.shape[0]
    smooth = Smoothness(bilaplacian_operator(torch.from_numpy(src.faces), n))
    v = torch.from_numpy(src.mean) + 0.3 * torch.randn(n, 3, dtype=torch.float64)
    target = smooth.L @ torch.from_numpy(src.mean)
    term = SmoothnessTerm(smooth, target)
    plain = FunctionTerm(lambda x: smooth.value_and_grad(x, target))  # no accumulate
    quad = FunctionTerm(lambda x: (float((x * x).sum()), 2 * x))
    v1, g1 = Objective([(1.0, quad), (20.0, term)]).value_and_grad(v)
    v2, g2 = Objective([(1.0, quad), (20.0, plain)]).value_and_grad(v)
    er, gr = smooth.value_and_grad(v, target)
    assert v1 == pytest.approx(float((v * v).sum()) + 20 * er, rel=1e-13) and v1 == pytest.approx(v2, rel=1e-13)
    assert torch.allclose(g1, 2 * v + 20 * gr) and torch.allclose(g1, g2)
    with pytest.raises(ValueError, match="non-zero weight"):
        Objective([(0.0, quad)])


def test_data_tensor_parameters_are_the_tensor():
    """A step on a slot's parameter writes the tensor; the cache shares that storage; forward()
    is differentiable in the parameters; a dtype change keeps the parameters views."""
    syn = make_database(None, 5, 4, missing_rate=0.2, seed=1)
    db = syn.database
    from rmm_torch.completion.baselines import additive

    data = DataTensor(additive(db).reshape(5, 4, -1), db.registered, db.corrupt)
    assert len(list(data.parameters())) == int((~db.registered).sum())
    i, e = data.unknown_slots[0]
    p = data.parameter(i, e)
    cache = GramCache(data.values)
    assert cache.values.data_ptr() == data.values.data_ptr()
    previous = p.detach().clone()
    with torch.no_grad():
        p.add_(1.5)
    assert torch.equal(data.values[i, e], previous + 1.5)
    cache.refresh(i, e, previous)
    X = (data.values - cache.reference).reshape(20, -1)
    assert torch.allclose(cache.G, X @ X.T, rtol=1e-10, atol=1e-6) and torch.allclose(cache.R, X @ X.sum(0), rtol=1e-10)
    # the autograd path through forward() agrees with the closed-form gradient of the cached E_C
    energy = compactness(data())
    energy.backward()
    _, grad = ShapeCompactness(cache, i, e).value_and_grad(p.detach())
    assert torch.allclose(p.grad, grad, rtol=1e-8, atol=1e-14)
    data.float()
    assert data.values.dtype == torch.float32 and data.parameter(i, e).data_ptr() == data.values[i, e].data_ptr()


def test_paper_mode_makes_one_torch_lbfgs_step_per_shape_visit(monkeypatch):
    syn = make_database(None, 6, 4, missing_rate=0.25, seed=3)
    per_step = []
    step = torch.optim.LBFGS.step

    def counted(self, closure):
        per_step.append(0)

        def counting():
            per_step[-1] += 1
            return closure()

        return step(self, counting)

    monkeypatch.setattr(torch.optim.LBFGS, "step", counted)
    result = RMMTrainer(RMMConfig.paper(outer_iterations=3, shape_wise={"lbfgs": {"max_eval": 12}})).fit(syn.database)
    visits = int((~syn.database.registered).sum()) * 3
    assert len(per_step) == visits and len(result.history) == 3
    # the budget stops each step; torch's last line search may finish past it (at most 25 evaluations)
    assert all(1 < k < 12 + 25 for k in per_step) and sum(per_step) <= 1.1 * 12 * visits


def test_no_other_lbfgs_in_the_package():
    """torch.optim.LBFGS is the only L-BFGS: no module of the package implements a line search."""
    from pathlib import Path

    import rmm_torch

    root = Path(rmm_torch.__file__).parent
    sources = {p.relative_to(root): p.read_text() for p in root.rglob("*.py")}
    assert not any("strong_wolfe" in text.replace('line_search_fn="strong_wolfe"', "") for text in sources.values())
    assert not (root / "lbfgs.py").exists()
