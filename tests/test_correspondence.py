"""Vertex-correspondence optimisation: thin-plate splines, the local evaluator, constraints, the
registration to predictions (the default criterion) and the paper's criterion on planted drifts."""
import logging
import math

import numpy as np
import pytest
import torch

from rmm_torch import DataError, RMMConfig, RMMTrainer
from rmm_torch.correspondence import (CorrespondenceProblem, CorrespondenceSettings, LocalSpline, RegisteredShape,
                                      Reparametrisation, SplineBasis, interior_basis, optimise_correspondence,
                                      register_to_prediction, tangential_disagreement)
from rmm_torch.correspondence.prediction import surface_disagreement
from rmm_torch.correspondence.spline import NEIGHBOURS
from rmm_torch.geometry import boundary_loops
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
    problem = CorrespondenceProblem(db.texcoords, db.faces, db.shapes[0, 0], None, None)
    i, e = syn.drifted.nonzero()[0].tolist()
    state = problem.shape(db.shapes[i, e], operator)
    cache = GramCache(db.shapes.reshape(10, 5, -1))
    info = optimise_correspondence(state, problem, ShapeCompactness(cache, i, e), Smoothness(operator),
                                   cache.excluded_mean(i, e).view(n, 3), energy_scale=True,
                                   w_reg=CorrespondenceSettings().w_reg)
    assert info["energy_after"] < info["energy_before"]
    delta = problem.param(state.z)
    assert (delta[problem.outer].abs() <= 0.1).all()
    assert torch.allclose(state.R @ state.R.T, torch.eye(3, dtype=torch.float64), atol=1e-12)


def _low_rank_drifted(drift_mm=3.0):
    """A rank-(1, 1) database (one identity mode, one expression mode), 5 x 4, in which shape (1, 2)
    slid over its surface; (database, truth [d2, d3, n, 3])."""
    from rmm_torch import FaceDatabase
    from rmm_torch.synthetic import simulate_drift

    src = builtin_face_model()
    d2, d3 = 5, 4
    truth = np.stack([np.stack([src.mean + (i - 2) * 0.5 * src.identity_basis[0] + (e - 1.5) * 0.5 * src.blendshapes[0]
                                for e in range(d3)]) for i in range(d2)])
    shapes = truth.copy()
    shapes[1, 2] = simulate_drift(shapes[1:2, 2], src.texcoords, src.faces, np.random.default_rng(0), drift_mm)[0]
    db = FaceDatabase(torch.from_numpy(shapes), torch.ones(d2, d3, dtype=torch.bool), torch.from_numpy(src.faces),
                      texcoords=torch.from_numpy(src.texcoords))
    return db, torch.from_numpy(truth)


def test_tangential_disagreement_splits_along_the_normals():
    """Known answer on a plane z = 0: an offset (3, 4, 0) is tangential, (0, 0, 2) normal."""
    g = torch.stack(torch.meshgrid(torch.arange(6.0), torch.arange(6.0), indexing="ij"), -1).reshape(-1, 2)
    v = torch.cat([g, torch.zeros(36, 1)], 1).to(torch.float64)
    faces = torch.tensor([[a, a + 1, a + 6] for a in range(36) if a % 6 < 5 and a < 30] +
                         [[a + 1, a + 7, a + 6] for a in range(36) if a % 6 < 5 and a < 30])
    t, n = tangential_disagreement(v, v + torch.tensor([3.0, 4.0, 2.0], dtype=torch.float64), faces)
    assert t == pytest.approx(5.0) and n == pytest.approx(2.0)


def _cylinder(radius=10.0, rows=41, cols=21):
    """[rows * cols, 3] a grid on the cylinder x^2 + z^2 = radius^2 (angles -1..1 rad, y 0..10), its faces."""
    a, y = torch.meshgrid(torch.linspace(-1.0, 1.0, rows, dtype=torch.float64),
                          torch.linspace(0.0, 10.0, cols, dtype=torch.float64), indexing="ij")
    v = torch.stack([radius * a.sin(), y, radius * a.cos()], -1).reshape(-1, 3)
    idx = torch.arange(rows * cols).reshape(rows, cols)
    a0, a1, b0, b1 = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    faces = torch.cat([torch.stack([a0, a1, b0], -1).reshape(-1, 3), torch.stack([a1, b1, b0], -1).reshape(-1, 3)])
    return v, faces, a.reshape(-1), y.reshape(-1)


def test_a_slide_over_a_curved_surface_counts_as_tangential():
    """Known answer on a cylinder of radius 10 mm: every vertex slid 0.3 rad round it (3 mm of arc,
    a chord of 2.99 mm) is off the surface by nothing, though 0.45 mm of each chord lies along the
    own vertex's normal; a radial offset of 2 mm is all normal."""
    v, faces, angle, y = _cylinder()
    turned = angle + torch.where(angle < 0.7, 0.3, -0.3)  # every slide stays on the grid
    slid = torch.stack([10.0 * turned.sin(), y, 10.0 * turned.cos()], -1)
    normals = torch.stack([angle.sin(), torch.zeros_like(y), angle.cos()], -1)
    t, n = (float(x) for x in surface_disagreement(v[None], slid[None], normals[None]))
    assert n < 0.02 and t == pytest.approx(20.0 * math.sin(0.15), rel=0.02)
    own_plane = float(((slid - v) * normals).sum(1).abs().mean())
    assert own_plane == pytest.approx(20.0 * math.sin(0.15) ** 2, rel=0.01)  # what the own vertex's plane says
    t, n = tangential_disagreement(v, v + 2.0 * normals, faces)
    assert n == pytest.approx(2.0, rel=1e-3) and t < 0.05


def test_registration_to_a_true_prediction_restores_the_correspondence_on_the_surface():
    """Known answer: a drifted shape registered to its own true correspondence comes back to it,
    and its vertices stay on its surface (the spline's; measured against the mesh's tangent planes)."""
    db, truth = _low_rank_drifted()
    from rmm_torch.correspondence.stage import MODES

    problem = CorrespondenceProblem(db.texcoords, db.faces, db.shapes[0, 0], None, None)
    fixed = torch.zeros(db.num_vertices, dtype=torch.bool)
    fixed[torch.cat([problem.outer, problem.inner])] = True
    basis = interior_basis(db.faces, db.num_vertices, MODES, fixed)
    assert basis[fixed].abs().max() == 0.0 and basis.pow(2).mean(0).sub(1).abs().max() < 1e-9
    state = RegisteredShape(problem.basis.fit(db.shapes[1, 2]), problem.basis.tree, NEIGHBOURS)
    info = register_to_prediction(state, problem, truth[1, 2], basis)
    after = state.vertices(problem.param)
    before_err = float((db.shapes[1, 2] - truth[1, 2]).norm(dim=1).mean())
    after_err = float((after - truth[1, 2]).norm(dim=1).mean())
    assert before_err > 0.5 and after_err < 0.3 * before_err
    assert info["distance_after"] < 0.3 * info["distance_before"] and info["accepted"] >= 1
    shapes = db.shapes.clone()
    shapes[1, 2] = after
    corr = correspondence_errors(shapes, db.shapes, truth, db.registered, db.faces)
    # the measure (distance to the nearest vertex's tangent plane) errs by the surface's curvature on
    # this coarse mesh: the true shape, on the drifted shape's surface by construction, reads the same
    exact = correspondence_errors(truth[None, None, ...][:, :, 1, 2], db.shapes[1:2, 2:3], truth[1:2, 2:3],
                                  torch.ones(1, 1, dtype=torch.bool), db.faces)["surface"][0]
    assert corr["surface"][1 * 4 + 2] < 1.2 * exact + 0.005 and max(corr["moved"][:6]) < 1e-9


def test_default_criterion_moves_the_drifted_shape_and_leaves_the_others(capsys):
    """Known answer: in the rank-(1, 1) database the other shapes predict the drifted one exactly;
    it alone is moved, back towards its true correspondence. With bars on, the predictions show one."""
    from rmm_torch import progress
    from rmm_torch.completion.stage import EstimateSettings
    from rmm_torch.correspondence.stage import register_to_predictions

    db, truth = _low_rank_drifted(4.0)
    progress.enable(True)
    try:
        out, rep = register_to_predictions(db, CorrespondenceSettings(), EstimateSettings())
    finally:
        progress.enable(False)
    assert "correspondence 1: predictions" in capsys.readouterr().err
    assert set(rep.moved) == {(1, 2)} and rep.skipped == ""
    corr = correspondence_errors(out.shapes, db.shapes, truth, db.registered, db.faces)
    assert corr["after"][1 * 4 + 2] < 0.3 * corr["before"][1 * 4 + 2]
    assert max(m for k, m in enumerate(corr["moved"]) if k != 1 * 4 + 2) < 1e-9


def test_in_a_fit_only_the_shapes_the_audit_calls_drifted_move_first():
    """Known drift (built-in face, 10 x 5, 30% drifted): the stage runs after the audit, its first
    iteration moves only shapes the audit called drifted and never a suspect; the drifted shapes'
    error falls, the undrifted ones stay within 0.1 mm, and the unknown slots are estimated again."""
    import dataclasses
    from rmm_torch.completion.estimate import make_estimate
    from rmm_torch.completion.stage import EstimateSettings

    syn = make_database(builtin_face_model(), 10, 5, missing_rate=0.1, drifted_rate=0.3, drift_mm=3.0, seed=4)
    db = syn.database
    result = RMMTrainer(RMMConfig(vertex_correspondence=True, outer_iterations=0)).fit(db)
    names = [name for name, _ in result.stages]
    assert names.index("audit") < names.index("correspondence") and names.count("estimate") == 1
    rep, verdicts = result.correspondence, result.audit.verdicts
    assert rep.iterations[0]["moved"] and all(verdicts[s] == "drifted" for s in rep.iterations[0]["moved"])
    assert not any(verdicts[s] == "suspect" for s in rep.moved)
    corr = correspondence_errors(result.shapes, db.shapes, syn.truth, db.registered, db.faces)
    drifted = syn.drifted[db.registered].numpy()
    after, before, moved = (np.array(corr[k]) for k in ("after", "before", "moved"))
    assert after[drifted].mean() < 0.7 * before[drifted].mean() and moved[~drifted].mean() < 0.1
    # the missing slots are what the estimator makes of the corrected shapes
    corrected = dataclasses.replace(db, shapes=torch.where(db.registered[:, :, None, None], result.shapes, db.shapes))
    _, again = make_estimate(corrected, "auto", EstimateSettings(), 0)
    assert torch.allclose(result.shapes[~db.registered], again[~db.registered])


def test_default_criterion_moves_nothing_without_drift_or_when_moves_are_too_long(caplog, monkeypatch):
    """Undrifted shapes disagree with their predictions only by the predictions' error: nothing
    moves. A drifted shape whose registration would move it farther than MAX_MOVE x its gap is
    left as it is and named."""
    import rmm_torch.correspondence.stage as stage
    from rmm_torch.correspondence.stage import register_to_predictions
    from rmm_torch.completion.stage import EstimateSettings

    syn = make_database(builtin_face_model(), 10, 5, seed=3)
    with caplog.at_level(logging.INFO):
        out, rep = register_to_predictions(syn.database, CorrespondenceSettings(), EstimateSettings())
    assert rep.moved == {} and torch.equal(out.shapes, syn.database.shapes)
    assert "correspondence left as it is" in caplog.text and len(rep.iterations) == 1
    db, _ = _low_rank_drifted(4.0)
    monkeypatch.setattr(stage, "MAX_MOVE", 0.05)
    out, rep = register_to_predictions(db, CorrespondenceSettings(), EstimateSettings())
    assert rep.moved == {} and rep.iterations[0]["rejected"] == [(1, 2)] and torch.equal(out.shapes, db.shapes)


def test_default_criterion_on_a_tiny_database_says_so_and_moves_nothing(caplog):
    from rmm_torch import FaceDatabase

    db, _ = _low_rank_drifted()
    tiny = FaceDatabase(db.shapes[:2, :2], torch.ones(2, 2, dtype=torch.bool), db.faces, texcoords=db.texcoords)
    with caplog.at_level(logging.WARNING):
        result = RMMTrainer(RMMConfig(vertex_correspondence=True, outer_iterations=0)).fit(tiny)
    assert "too few to judge one by the others" in caplog.text and "too few" in result.correspondence.skipped
    assert torch.equal(result.shapes, tiny.shapes)


def test_validator_replace_equals_a_validator_built_afresh():
    """The registration writes each moved shape back into the self-validation's Gram matrix; the
    predictions must equal those of a validator built on the changed database."""
    import dataclasses

    from rmm_torch.completion import Estimator, SelfValidator

    db = make_database(None, 8, 5, seed=1, missing_rate=0.1).database
    validator = SelfValidator(db, seed=0)
    slot = tuple(db.registered.nonzero()[3].tolist())
    new = db.shapes[slot] + torch.randn(db.shapes[slot].shape, generator=torch.Generator().manual_seed(0),
                                        dtype=torch.float64)
    validator.replace(*slot, new)
    shapes = db.shapes.clone()
    shapes[slot] = new
    fresh = SelfValidator(dataclasses.replace(db, shapes=shapes), seed=0)
    hide = torch.zeros_like(db.registered)
    hide[tuple(db.registered.nonzero()[10].tolist())] = True
    for est in (Estimator("interaction", (0, 0)), Estimator("interaction", (2, 2)), Estimator("interaction", (3, 4))):
        a = validator.predict_hidden(est, hide) + validator.mean
        b = fresh.predict_hidden(est, hide) + fresh.mean
        assert (a - b).abs().max() < 1e-9
        assert validator.rms_error(est) == pytest.approx(fresh.rms_error(est), rel=1e-9)


def test_paper_criterion_reduces_planted_drift_in_a_low_rank_database():
    """Known answer: the rank-(1, 1) database; E_C is lowest when the correspondence is restored."""
    db, truth = _low_rank_drifted()
    d2, d3 = 5, 4
    result = RMMTrainer(RMMConfig(vertex_correspondence=True, outer_iterations=2,
                                  correspondence={"criterion": "paper"})).fit(db)
    corr = correspondence_errors(result.shapes, db.shapes, truth, db.registered)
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
    with pytest.raises(ValueError, match="criterion"):
        RMMTrainer(RMMConfig(correspondence={"criterion": "energy"}))
    with pytest.raises(ValueError, match="threshold"):
        RMMTrainer(RMMConfig(correspondence={"threshold": 1.0}))
    with pytest.raises(ValueError, match="iterations"):
        RMMTrainer(RMMConfig(correspondence={"iterations": 0}))
    with pytest.raises(ValueError, match="w_reg"):
        RMMTrainer(RMMConfig(correspondence={"w_reg": -1.0}))


def test_prediction_error_per_expression(monkeypatch):
    """Known answer: expression 0 is predicted to ~1 mm (one drifted shape at 5 mm), expression 1
    to ~3 mm, expression 2 has too few shapes and takes the database's error. A shape of expression
    1 at 5 mm is within twice its expression's error, though above twice the database's."""
    import rmm_torch.correspondence.prediction as prediction
    from rmm_torch.correspondence import expression_errors, prediction_error

    rng = np.random.default_rng(0)
    disagreement = {(i, 0): float(v) for i, v in enumerate(rng.uniform(0.9, 1.1, 8))}
    disagreement[(8, 0)] = 5.0
    disagreement.update({(i, 1): float(v) for i, v in enumerate(rng.uniform(2.8, 3.2, 9))})
    disagreement.update({(i, 2): 2.0 for i in range(3)})
    threshold = CorrespondenceSettings().threshold
    overall = prediction_error(list(disagreement.values()), threshold)
    # by default an expression needs 30 shapes: these columns are too small, the database's error holds
    assert expression_errors(disagreement, set(), overall, threshold, 3) == [overall] * 3
    monkeypatch.setattr(prediction, "MIN_COLUMN", 6)
    errors = expression_errors(disagreement, set(), overall, threshold, 3)
    assert 0.9 < errors[0] < 1.1 and 2.8 < errors[1] < 3.2 and errors[2] == overall
    assert 5.0 > threshold * overall and 5.0 < threshold * errors[1]
    assert 5.0 > threshold * errors[0]  # the drifted shape of expression 0 still stands out
    # moved shapes do not count, and a column left with too few falls back
    moved = {(i, 1) for i in range(4)}
    assert expression_errors(disagreement, moved, overall, threshold, 3)[1] == overall


def test_predictions_without_the_suspects_are_not_pulled_by_their_drift():
    """Known answer: rank-(1, 1) data with two drifted shapes of one identity. Predicted with the
    other drifted shape hidden, a drifted shape's prediction is the truth (the data are exactly
    low-rank), so both come back closer than when each is registered to a prediction the other pulls."""
    from rmm_torch.completion import Estimator, SelfValidator
    from rmm_torch.completion import predict_slot
    from rmm_torch.synthetic import simulate_drift

    db, truth = _low_rank_drifted(4.0)
    shapes = db.shapes.clone()
    shapes[1, 0] = torch.from_numpy(simulate_drift(truth[1:2, 0].numpy(), db.texcoords.numpy(), db.faces.numpy(),
                                                   np.random.default_rng(1), 4.0)[0])
    import dataclasses

    db = dataclasses.replace(db, shapes=shapes)
    validator = SelfValidator(db, seed=0)
    est = Estimator("interaction", (1, 1))
    pulled = predict_slot(validator, est, (1, 2))
    clean = predict_slot(validator, est, (1, 2), ((1, 0),))
    err = lambda v: float((v - truth[1, 2]).norm(dim=1).mean())
    assert err(clean) < 1e-6 < 0.05 < err(pulled)
    # the row of the slot among several hidden ones
    assert torch.allclose(predict_slot(validator, est, (1, 0), ((1, 2), (0, 3))), truth[1, 0], atol=1e-6)


def test_blend_share_is_the_least_error_combination_of_input_and_prediction():
    """Known answer: a shape's input is off by its drift a, its prediction by P, independently; their
    disagreement is d = sqrt(a^2 + P^2). Sliding the share 1 - P^2 / d^2 of the way minimises the
    expected error of the result (checked on random fields over a grid of shares); no drift, no
    move; a large drift, nearly all the way."""
    from rmm_torch.correspondence import blend_share

    gen = torch.Generator().manual_seed(0)
    a, P = 4.0, 3.0
    drift = a * torch.randn(20000, 3, generator=gen, dtype=torch.float64) / 3 ** 0.5
    pred_err = P * torch.randn(20000, 3, generator=gen, dtype=torch.float64) / 3 ** 0.5
    d = float((drift - pred_err).pow(2).sum(1).mean().sqrt())
    share = blend_share(d, P)
    assert abs(share - a ** 2 / (a ** 2 + P ** 2)) < 0.02
    grid = torch.linspace(0, 1, 101, dtype=torch.float64)
    errors = [float(((1 - s) * drift + s * pred_err).pow(2).sum(1).mean()) for s in grid]
    assert abs(float(grid[int(np.argmin(errors))]) - share) <= 0.02
    assert blend_share(P, P) == 0.0 and blend_share(0.5 * P, P) == 0.0 and blend_share(100 * P, P) > 0.999


def test_the_drift_test_wants_a_disagreement_mostly_along_the_surface():
    """Known answers: prediction errors 1 mm (tangential) and 0.5 mm (normal), threshold 2, floor
    0.1 mm. A 3 mm tangential disagreement with a usual normal one is a drift; with a normal one as
    far above its error (1.5 mm: another shape, not a slide) it is not; below 2 x the error never;
    on exact data (errors below the floor) the floor is the unit."""
    from rmm_torch.correspondence.prediction import TANGENTIAL_EXCESS, looks_drifted

    assert looks_drifted(3.0, 0.5, 1.0, 0.5, 2.0, 0.1)
    assert not looks_drifted(3.0, 1.5, 1.0, 0.5, 2.0, 0.1)
    assert not looks_drifted(1.9, 0.0, 1.0, 0.5, 2.0, 0.1)
    assert looks_drifted(3.0, 3.0 / TANGENTIAL_EXCESS * 0.5 - 1e-9, 1.0, 0.5, 2.0, 0.1)
    assert not looks_drifted(3.0, 3.0 / TANGENTIAL_EXCESS * 0.5 + 1e-9, 1.0, 0.5, 2.0, 0.1)
    assert looks_drifted(1.0, 0.05, 1e-6, 1e-6, 2.0, 0.1) and not looks_drifted(0.09, 0.0, 1e-6, 1e-6, 2.0, 0.1)


def test_without_drift_the_stage_moves_nothing_and_says_why(caplog):
    """No drift in built-in 10 x 5 databases: where the audit calls no shape drifted (seed 2) the
    stage moves nothing and its report and the log say why; where it calls a few (seeds 1, 3: the
    built-in predictions are 0.3 mm off, mostly tangentially) the stage may move one of those, and
    the registered shapes move less than 0.02 mm on average."""
    for seed in (1, 2, 3):
        syn = make_database(builtin_face_model(), 10, 5, missing_rate=0.1, seed=seed)
        db = syn.database
        caplog.clear()
        with caplog.at_level(logging.INFO):
            result = RMMTrainer(RMMConfig(vertex_correspondence=True, outer_iterations=0)).fit(db)
        verdicts, rep = result.audit.verdicts, result.correspondence
        assert (not any(v == "drifted" for v in verdicts.values())) == (seed == 2)
        if seed == 2:
            assert rep.moved == {} and "calls no registered shape drifted" in rep.skipped
            assert "calls no registered shape drifted" in caplog.text
        else:
            assert all(verdicts[s] == "drifted" for s in rep.iterations[0]["moved"])
        movement = (result.shapes - db.shapes).norm(dim=-1).mean(-1)[db.registered]
        assert float(movement.mean()) < 0.02 and (seed != 2 or float(movement.max()) == 0.0)
