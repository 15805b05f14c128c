"""Vertex-correspondence optimisation: thin-plate splines, the local evaluator, constraints, the
trainer step on a planted drift."""
import logging

import numpy as np
import pytest
import torch

from rmm_torch import DataError, RMMConfig, RMMTrainer
from rmm_torch.correspondence import (CorrespondenceProblem, CorrespondenceSettings, LocalSpline, Reparametrisation,
                                      SplineBasis, boundary_loops, optimise_correspondence)
from rmm_torch.energies import GramCache, ShapeCompactness, Smoothness, bilaplacian_operator
from rmm_torch.metrics import correspondence_errors
from rmm_torch.synthetic import builtin_face_model, make_database


def _scattered(n=150, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(n, 2, generator=g, dtype=torch.float64)
    y = torch.stack([p[:, 0] * 100, p[:, 1] * 120, 30 * torch.sin(3 * p[:, 0]) * torch.cos(2 * p[:, 1])], 1)
    return p, y + 0.5 * torch.randn(n, 3, generator=g, dtype=torch.float64)


def test_spline_interpolates_its_control_points():
    p, y = _scattered()
    tps = SplineBasis(p).fit(y)
    assert (tps.evaluate(p) - y).abs().max() < 1e-8
    # the affine part is reproduced exactly: a plane is its own spline with zero kernel weights
    plane = torch.stack([p[:, 0], p[:, 1], 2 * p[:, 0] - p[:, 1] + 3], 1)
    flat = SplineBasis(p).fit(plane)
    assert flat.weights.abs().max() < 1e-8


def test_jacobian_matches_finite_differences():
    p, y = _scattered()
    tps = SplineBasis(p).fit(y)
    a = p[:20] + 0.013
    J = tps.jacobian(a)
    h = 1e-6
    for u in range(2):
        da = torch.zeros_like(a)
        da[:, u] = h
        fd = (tps.evaluate(a + da) - tps.evaluate(a - da)) / (2 * h)
        assert torch.allclose(J[:, :, u], fd, rtol=1e-6, atol=1e-6)


def test_local_spline_is_exact_at_its_centres_and_close_nearby():
    p, y = _scattered(400)
    basis = SplineBasis(p)
    tps = basis.fit(y)
    local = LocalSpline(tps, basis.tree, neighbours=16)
    a = p + 0.02 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    local.recentre(a)
    v, vjp = local.value_and_vjp(a)
    assert (v - tps.evaluate(a)).abs().max() < 1e-8
    g = torch.randn(v.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    assert torch.allclose(vjp(g), torch.einsum("ncu,nc->nu", tps.jacobian(a), g), atol=1e-7)
    # third-order error away from the centre: shrinking the step by 10 shrinks it by ~1000
    step = torch.randn(p.shape, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    step = step / step.norm(dim=1, keepdim=True)
    e1 = (local(a + 1e-3 * step) - tps.evaluate(a + 1e-3 * step)).norm(dim=1).max()
    e2 = (local(a + 1e-4 * step) - tps.evaluate(a + 1e-4 * step)).norm(dim=1).max()
    assert e2 < e1 / 300
    # partial re-expansion touches only the vertices that moved beyond the trust distance
    b = a.clone()
    b[:5] += 0.01
    assert local.recentre(b, trust=1e-3) == 5
    assert (local(b) - tps.evaluate(b)).abs().max() < 1e-8


def test_duplicate_or_collinear_texcoords_are_refused():
    p, _ = _scattered(20)
    p[7] = p[3]
    with pytest.raises(DataError, match="same texture coordinates"):
        SplineBasis(p, "db: texcoords")
    line = torch.stack([torch.linspace(0, 1, 10), torch.linspace(0, 1, 10)], 1).double()
    with pytest.raises(DataError, match="collinear"):
        SplineBasis(line)


def test_reparametrisation_respects_the_box():
    g = torch.Generator().manual_seed(0)
    control = torch.rand(50, 2, generator=g, dtype=torch.float64)
    outer, inner = torch.arange(0, 10), torch.arange(10, 15)
    param = Reparametrisation(control, outer, inner, mm_per_unit=150.0)
    for scale in (1.0, 1e3, 1e6):
        delta = param(scale * torch.randn(50, 2, generator=g, dtype=torch.float64))
        alpha = control + delta
        assert (alpha >= -0.2 - 1e-12).all() and (alpha <= 1.2 + 1e-12).all()
        assert (delta[outer].abs() <= 0.1 + 1e-12).all()
        assert (delta[inner] == 0).all()
        assert (delta.norm(dim=1) <= 1.0 + 1e-12).all()
    z = 1e-3 * torch.randn(50, 2, generator=g, dtype=torch.float64)
    assert torch.allclose(param(z)[15:], z[15:] / 150.0, rtol=1e-6)  # identity (in mm) near 0
    assert param.fixed[inner].all() and not param.fixed[15:].any()


def test_boundary_loops_of_the_builtin_face():
    src = builtin_face_model(grid=12)
    loops = boundary_loops(src.faces, src.mean.shape[0])
    assert len(loops) == 1 and len(loops[0]) == 4 * 11


def _drifted(seed=3, drift=3.0):
    return make_database(builtin_face_model(), 10, 5, drifted_rate=0.3, drift_mm=drift, seed=seed)


def _errors(shapes, syn):
    """(mean error to the true corresponding vertex, mean movement from the input) of the drifted
    and of the undrifted registered shapes."""
    db, out = syn.database, {}
    for name, mask in (("drifted", syn.drifted), ("undrifted", db.registered & ~syn.drifted)):
        corr = correspondence_errors(shapes, db.shapes, syn.truth, mask)
        out[name] = (float(np.mean(corr["after"])), float(np.mean(corr["moved"])))
    return out


def test_simulated_drift_keeps_the_surface_and_breaks_correspondence():
    syn = _drifted()
    before = _errors(syn.database.shapes, syn)
    assert before["drifted"][0] > 0.3 and before["undrifted"][0] < 1e-9
    assert int(syn.drifted.sum()) == 15


def test_one_visit_lowers_the_energy_and_keeps_constraints():
    syn = _drifted()
    db = syn.database
    n = db.num_vertices
    operator = bilaplacian_operator(db.faces, n)
    problem = CorrespondenceProblem(db.texcoords, db.faces, db.shapes[0, 0], None, None, CorrespondenceSettings())
    i, e = syn.drifted.nonzero()[0].tolist()
    state = problem.shape(db.shapes[i, e], operator)
    cache = GramCache(db.shapes.reshape(10, 5, -1))
    info = optimise_correspondence(state, problem, ShapeCompactness(cache, i, e), Smoothness(operator),
                                   cache.excluded_mean(i, e).view(n, 3))
    assert info["energy_after"] < info["energy_before"]
    delta = problem.param(state.z)
    assert (delta[problem.outer].abs() <= 0.1).all()
    assert torch.allclose(state.R @ state.R.T, torch.eye(3, dtype=torch.float64), atol=1e-12)


def test_trainer_reduces_planted_drift_in_a_low_rank_database():
    """Known answer: a rank-(1, 1) database (one identity mode, one expression mode) in which one
    shape slid over its surface; E_C is lowest when its correspondence is restored."""
    from rmm_torch import FaceDatabase
    from rmm_torch.synthetic import simulate_drift

    src = builtin_face_model()
    d2, d3 = 5, 4
    truth = np.stack([np.stack([src.mean + (i - 2) * 0.5 * src.identity_basis[0] + (e - 1.5) * 0.5 * src.blendshapes[0]
                                for e in range(d3)]) for i in range(d2)])
    shapes = truth.copy()
    shapes[1, 2] = simulate_drift(shapes[1:2, 2], src.texcoords, src.faces, np.random.default_rng(0), 3.0)[0]
    db = FaceDatabase(torch.from_numpy(shapes), torch.ones(d2, d3, dtype=torch.bool), torch.from_numpy(src.faces),
                      texcoords=torch.from_numpy(src.texcoords))
    result = RMMTrainer(RMMConfig(vertex_correspondence=True, outer_iterations=2)).fit(db)

    corr = correspondence_errors(result.shapes, db.shapes, torch.from_numpy(truth), db.registered)
    before, after = corr["before"][1 * d3 + 2], corr["after"]
    assert before > 0.5
    assert after[1 * d3 + 2] < 0.7 * before
    undrifted = [a for k, a in enumerate(after) if k != 1 * d3 + 2]
    assert max(undrifted) < 0.3
    assert len(result.history) == 2 and result.history[0]["correspondence_shapes"] == d2 * d3


def test_correspondence_off_or_without_texcoords_leaves_registered_shapes_unchanged(caplog):
    syn = _drifted()
    db = syn.database
    off = RMMTrainer(RMMConfig(outer_iterations=1)).fit(db)
    assert torch.equal(off.shapes[db.registered], db.shapes[db.registered])
    import dataclasses

    bare = dataclasses.replace(db, texcoords=None)
    with caplog.at_level(logging.WARNING):
        res = RMMTrainer(RMMConfig(vertex_correspondence=True, outer_iterations=1)).fit(bare)
    assert "texture coordinates" in caplog.text
    assert torch.equal(res.shapes[db.registered], db.shapes[db.registered])


def test_bad_correspondence_settings_are_refused():
    with pytest.raises(ValueError, match="reference"):
        RMMTrainer(RMMConfig(vertex_correspondence=True, correspondence={"reference": "mean"}))
    with pytest.raises(ValueError, match="sub_runs"):
        RMMTrainer(RMMConfig(correspondence={"sub_runs": 0}))
