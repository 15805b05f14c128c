import pytest
import torch

from rmm_torch.completion import baselines
from rmm_torch.completion import Estimator, SelfValidator, complete
from rmm_torch.metrics import completion_errors
from rmm_torch.synthetic import make_database
from rmm_torch.trainer import RMMConfig, RMMTrainer


def low_rank_db(d2=8, d3=6, n=30, missing=0.2, seed=0):
    """Synthetic tensor of known multilinear rank (2, 2) around a mean, with missing slots."""
    g = torch.Generator().manual_seed(seed)
    U2, U3 = torch.randn(d2, 2, generator=g), torch.randn(d3, 2, generator=g)
    core = torch.randn(2, 2, n * 3, generator=g) * 15
    mean = torch.randn(n * 3, generator=g) * 60
    X = (mean + torch.einsum("pqd,ip,eq->ied", core, U2, U3)).reshape(d2, d3, n, 3)
    syn = make_database(None, d2, d3, missing_rate=missing, seed=seed)  # only for its mask
    reg = syn.database.registered
    from rmm_torch import FaceDatabase
    faces = torch.tensor([[k, k + 1, k + 2] for k in range(n - 2)])
    db = FaceDatabase(torch.where(reg[:, :, None, None], X, torch.nan), reg, faces)
    return db, X


def test_paper_rmm_beats_avs_on_low_rank_and_keeps_registered():
    db, X = low_rank_db()
    res = RMMTrainer(RMMConfig.paper(outer_iterations=3, shape_wise={"energy_scale": "gradient"})).fit(db)
    e_rmm = completion_errors(res.shapes, X, db.missing)["median"]
    e_avs = completion_errors(baselines.avs(db), X, db.missing)["median"]
    assert e_rmm < 0.7 * e_avs
    assert torch.equal(res.shapes[db.registered], db.shapes[db.registered])
    assert len(res.history) == 3 and res.history[-1]["E_C"] <= res.history[0]["E_C"] + 1e-9


def test_fixed_seed_reproduces_exactly():
    db, _ = low_rank_db(seed=4)
    cfg = RMMConfig.paper(outer_iterations=2, shape_wise={"energy_scale": "gradient"}, seed=7,
                          runtime={"threads": 1})  # bit-identical at one thread count
    a = RMMTrainer(cfg).fit(db).shapes
    b = RMMTrainer(cfg).fit(db).shapes
    assert torch.equal(a, b)


def test_default_estimator_beats_baselines_on_multilinear_data():
    db, X = low_rank_db(d2=12, d3=8, missing=0.2, seed=2)
    res = RMMTrainer(RMMConfig()).fit(db)
    e_def = completion_errors(res.shapes, X, db.missing)["median"]
    for base in (baselines.avs, baselines.additive):
        assert e_def < 0.5 * completion_errors(base(db), X, db.missing)["median"]
    assert res.validation is not None and res.validation.estimated_median_error > 0
    assert torch.equal(res.shapes[db.registered], db.shapes[db.registered])


def test_additive_estimator_exact_on_additive_data():
    syn = make_database(None, 8, 5, missing_rate=0.25, seed=1, identity_dependence=0.0)
    # builtin expressions are additive when identity_dependence=0: x_ie = id_i + expr_e
    est = complete(syn.database, Estimator("additive"))
    assert completion_errors(est, syn.truth, syn.database.missing)["median"] < 1e-8


def test_self_validation_never_reads_hidden_shapes():
    db, _ = low_rank_db(seed=5)
    sv = SelfValidator(db, folds=3, seed=1)
    est = Estimator("interaction", (2, 2))
    errs = sv.vertex_errors(est)
    for k, hide in enumerate(sv.folds):
        blind = db.with_registered(db.registered & ~hide)  # hidden values replaced by NaN
        pred = complete(blind, est)
        assert torch.isfinite(pred[hide]).all()
        truth = db.shapes[hide]
        direct = (pred[hide] - truth).norm(dim=-1)
        start = sum(int(f.sum()) for f in sv.folds[:k])
        assert torch.allclose(errs[start:start + int(hide.sum())], direct, atol=1e-8)


def test_config_rejects_unavailable_features():
    import pytest

    with pytest.raises(ValueError, match="completion must be one of"):
        RMMTrainer(RMMConfig(completion="magic"))
    with pytest.raises(ValueError, match="scans.fit_method must be one of"):
        RMMTrainer(RMMConfig(scans={"fit_method": "nearest"}))
    with pytest.raises(ValueError, match="float64"):
        RMMTrainer(RMMConfig(vertex_correspondence=True, dtype="float32"))


def test_float32_runs_end_to_end():
    """dtype=float32 is honoured end to end (missing and corrupt slots, relabelling, the shape-wise
    pass): shapes and model come back float32, registered slots are the input's values."""
    syn = make_database(None, 8, 4, missing_rate=0.1, corrupt_rate=0.1, permuted_rate=0.25, seed=6)
    cfg = RMMConfig(dtype="float32", relabel=True, outer_iterations=1,
                    shape_wise={"refine_missing": True, "lbfgs": {"max_eval": 5}})
    res = RMMTrainer(cfg).fit(syn.database)
    assert res.shapes.dtype == torch.float32 and torch.isfinite(res.shapes).all()
    assert res.model.core.dtype == torch.float32 and res.model.mean.dtype == torch.float32
    reg = syn.database.registered
    assert torch.equal(res.in_input_order()[reg], syn.database.shapes[reg].float())


def test_input_order_without_relabelling_is_the_result_itself():
    """No label changed: the shapes in the input labelling are the result's tensor, not a copy of
    the data's size; with a change, a new tensor with the moved slots back in place."""
    from rmm_torch.trainer import RMMResult

    res = RMMTrainer(RMMConfig()).fit(make_database(None, 6, 3, missing_rate=0.1, seed=2).database)
    assert res.in_input_order() is res.shapes
    swapped = res.permutation.clone()
    swapped[0] = torch.tensor([1, 0, 2])
    moved = RMMResult(**{**res.__dict__, "permutation": swapped}).in_input_order()
    assert moved is not res.shapes
    assert torch.equal(moved[0, 1], res.shapes[0, 0]) and torch.equal(moved[0, 0], res.shapes[0, 1])
    assert torch.equal(moved[1:], res.shapes[1:])


def test_float32_completion_matches_float64():
    """The default completion in float32 (a float32 database, not copied to double) chooses the
    same estimator as in float64 and agrees with it to rounding (1e-3 mm on 100 mm coordinates)."""
    syn = make_database(None, 10, 5, missing_rate=0.15, seed=3, performance_noise=0.25)
    db32 = syn.database.to(torch.float32)
    assert db32.shapes.dtype == torch.float32 and db32.to(torch.float32) is db32
    res64 = RMMTrainer(RMMConfig()).fit(syn.database)
    res32 = RMMTrainer(RMMConfig(dtype="float32")).fit(db32)
    assert res32.estimator == res64.estimator and res32.shapes.dtype == torch.float32
    assert (res32.shapes.double() - res64.shapes).norm(dim=-1).max() < 1e-3


def test_threads_follow_the_machines_load(monkeypatch, tmp_path):
    """runtime.threads=None: torch's count on an idle machine, one less per other running process
    (busy neighbours made 2 threads 10x slower), at least one; the caller's setting is restored."""
    import builtins
    import os

    from rmm_torch.config import auto_threads

    proc = tmp_path / "proc"
    real_open, real_listdir = builtins.open, os.listdir

    def make(states):
        for child in proc.glob("*"):
            (child / "stat").unlink()
            child.rmdir()
        proc.mkdir(exist_ok=True)
        for pid, state in enumerate(states, start=100):
            (proc / str(pid)).mkdir()
            (proc / str(pid) / "stat").write_text(f"{pid} (odd name) x) {state} 1 1 1\n")

    monkeypatch.setattr(os, "listdir", lambda p: real_listdir(proc) if p == "/proc" else real_listdir(p))
    monkeypatch.setattr(builtins, "open", lambda p, *a, **k: real_open(
        str(p).replace("/proc", str(proc), 1) if str(p).startswith("/proc/") else p, *a, **k))
    for states, expected in (("SS", 2), ("RS", 1), ("RRS", 1), ("RRRRR", 1), ("", 2)):
        make(states)
        assert auto_threads(2) == expected, states
    monkeypatch.undo()
    before = torch.get_num_threads()
    syn = make_database(None, 5, 3, missing_rate=0.2, seed=1)
    RMMTrainer(RMMConfig(runtime={"threads": 1})).fit(syn.database)
    assert torch.get_num_threads() == before


def test_float32_shape_wise_pass_matches_float64():
    """The float32 shape-wise pass on 60 x 10 stopped with a non-positive-definite Cholesky
    factorisation: its Gram cache had float32 products, whose 1e-7 relative rounding of mm^2 inner
    products lies above E_C's delta = 0.01. With float64 Gram-space sums it runs and agrees."""
    syn = make_database(None, 60, 10, missing_rate=0.1, seed=2, performance_noise=0.25)
    cfg = dict(completion="additive", outer_iterations=1, shape_wise={"refine_missing": True, "lbfgs": {"max_eval": 20}})
    res64 = RMMTrainer(RMMConfig(**cfg)).fit(syn.database)
    res32 = RMMTrainer(RMMConfig(dtype="float32", **cfg)).fit(syn.database.to(torch.float32))
    missing = syn.database.missing
    err64 = completion_errors(res64.shapes, syn.truth, missing)["median"]
    err32 = completion_errors(res32.shapes.double(), syn.truth, missing)["median"]
    assert res32.shapes.dtype == torch.float32 and abs(err32 - err64) < 0.05 * err64


@pytest.mark.slow
def test_everything_on_the_correspondence_stage_makes_no_registered_shape_worse():
    """Every stage on (built-in 12 x 6: 10% missing, 5% corrupt, 25% permuted, 20% drifted by up to
    3 mm; relabelling, scans, audit, vertex correspondence): the stage runs after relabelling and the
    audit, the registered shapes' true correspondence error ends below where it started, and the
    undrifted ones stay within 0.1 mm. (Relabelling with the drift restores 1 of these 3 permuted
    identities, 3 of 3 without it: docs/correspondence.md, "Only drifted shapes move".)"""
    import numpy as np

    from rmm_torch.metrics import correspondence_errors
    from rmm_torch.synthetic import builtin_face_model, make_database

    syn = make_database(builtin_face_model(), 12, 6, missing_rate=0.1, corrupt_rate=0.05, permuted_rate=0.25,
                        drifted_rate=0.2, drift_mm=3.0, seed=1)
    db = syn.database
    result = RMMTrainer(RMMConfig(relabel=True, vertex_correspondence=True, outer_iterations=2, seed=1)).fit(db)
    names = [name for name, _ in result.stages]
    assert names.index("relabel") < names.index("audit") < names.index("correspondence") < names.index("scans")
    corr = correspondence_errors(result.in_input_order(), db.shapes, syn.truth, db.registered, db.faces)
    drifted = syn.drifted[db.registered].numpy()
    assert np.mean(corr["after"]) < 0.8 * np.mean(corr["before"])
    assert np.mean(np.array(corr["moved"])[~drifted]) < 0.1
    assert result.correspondence.moved and all(syn.drifted[s] for s in result.correspondence.moved)
