"""The registered-shape audit: its scores on tensors of known rank, its verdicts on databases with
known failed registrations, and what it does with suspects."""
import dataclasses

import numpy as np
import pytest
import torch

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.audit import audit_registered, face_regions, robust_z, span_residuals
from rmm_torch.audit.audit import withdraw
from rmm_torch.pipeline import FitState
from rmm_torch.synthetic import builtin_face_model, make_database, simulate_bad_registration


@pytest.fixture(scope="module")
def faulty():
    """A built-in 12 x 6 database (performance noise) with one region of one shape pushed 9 mm along
    its normals (the simulator's regional failure, seeded)."""
    source = builtin_face_model()
    syn = make_database(source, 12, 6, missing_rate=0.1, seed=3, performance_noise=0.25)
    db = syn.database
    slot = (4, 2)
    assert bool(db.registered[slot])
    shapes = db.shapes.clone()
    shapes[slot] = torch.from_numpy(simulate_bad_registration(db.shapes[slot].numpy(), source.faces,
                                                              np.random.default_rng(3), "regional"))
    return dataclasses.replace(db, shapes=shapes), syn.truth, slot


def test_span_residuals_vanish_in_the_span_and_find_the_outlier():
    gen = torch.Generator().manual_seed(0)
    N, n = 30, 50
    X = (torch.randn(N, 3, generator=gen, dtype=torch.float64) @ torch.randn(3, n * 3, generator=gen,
                                                                            dtype=torch.float64)).view(N, n, 3)
    X[7, 10:20] += 5.0  # one shape off the rank-3 span
    normals = torch.zeros(N, n, 3, dtype=torch.float64)
    normals[..., 2] = 1.0
    reference = torch.ones(N, dtype=torch.bool)
    reference[7] = False
    r = span_residuals(X, reference, normals)
    assert float(r[reference].max()) < 1e-8
    assert float(r[7, 10:20].min()) > 4.0 and float(r[7, 20:].max()) < 1.0  # least squares spreads a little


def test_robust_z_ignores_the_outliers_it_scores():
    values = torch.tensor([1.0, 1.1, 0.9, 1.05, 0.95, 100.0], dtype=torch.float64)
    z = robust_z(values, torch.ones(6, dtype=torch.bool))
    assert float(z[-1]) > 20 and float(z[:-1].abs().max()) < 2


def test_regions_are_named_from_landmarks_or_patches(faulty):
    db = faulty[0]
    template = db.shapes[db.registered].mean(0)
    regions = face_regions(template, db.landmark_set)
    assert regions.names[0] == "forehead" and len(set(regions.labels.tolist())) == len(regions.names)
    patches = face_regions(template, None)
    assert patches.names[0] == "patch 1" and regions.labels.shape == patches.labels.shape


def test_audit_flags_the_failed_registration_and_few_clean_shapes(faulty):
    db, _, slot = faulty
    report = audit_registered(db, None, torch.arange(6).repeat(12, 1), 2.0)
    assert report.verdicts[slot] == "suspect" and report.suspects[0] == slot
    assert sum(v == "suspect" for v in report.verdicts.values()) <= 2
    assert set(report.verdicts) == {tuple(s) for s in db.registered.nonzero().tolist()}
    assert "Id_5_Exp3" in report.describe(slot) and " mm, " in report.describe(slot)


@pytest.mark.parametrize("slot", [(4, 2), (7, 3)])
def test_a_large_drift_is_drifted_not_suspect(slot, monkeypatch):
    """A shape slid over its surface by up to 8 mm is far off its prediction, so the z-scores flag
    it; its disagreement lies along its surface (2.4 mm against 0.3 mm off it), so it is drifted,
    the correspondence stage's business, not a failed registration."""
    import rmm_torch.audit.audit as audit_module
    from rmm_torch.synthetic import simulate_drift
    source = builtin_face_model()
    db = make_database(source, 12, 6, missing_rate=0.1, seed=3, performance_noise=0.25).database
    shapes = db.shapes.clone()
    shapes[slot] = torch.from_numpy(simulate_drift(db.shapes[slot].numpy()[None], source.texcoords, source.faces,
                                                   np.random.default_rng(5), 8.0)[0])
    db = dataclasses.replace(db, shapes=shapes)
    report = audit_registered(db, None, torch.arange(6).repeat(12, 1), 2.0)
    assert report.verdicts[slot] == "drifted" and report.tangential[slot] > 5 * report.normal[slot]
    assert not report.suspects
    monkeypatch.setattr(audit_module, "SUSPECT_DRIFT_EXCESS", float("inf"))
    assert audit_registered(db, None, torch.arange(6).repeat(12, 1), 2.0).verdicts[slot] == "suspect"


def test_too_small_a_database_is_skipped_with_a_reason(faulty):
    db = faulty[0]
    small = dataclasses.replace(db, shapes=db.shapes[:2], registered=db.registered[:2], names=db.names[:2], scans={})
    report = audit_registered(small, None, torch.arange(6).repeat(2, 1), 2.0)
    assert report.skipped and not report.verdicts


def test_suspects_missing_completes_them_closer_to_the_truth(faulty):
    db, truth, slot = faulty
    cfg = dict(completion="additive", runtime={"threads": 1})
    kept = RMMTrainer(RMMConfig(**cfg)).fit(db)
    withdrawn = RMMTrainer(RMMConfig(audit={"suspects": "missing"}, **cfg)).fit(db)
    assert kept.audit.verdicts[slot] == "suspect" and withdrawn.audit.action == "missing"
    error = lambda r: float((r.shapes[slot] - truth[slot]).norm(dim=1).mean())  # noqa: E731
    assert error(withdrawn) < 0.5 * error(kept)
    unknown = ~db.registered
    completion = lambda r: float((r.shapes - truth).norm(dim=-1).mean(-1)[unknown].mean())  # noqa: E731
    assert completion(withdrawn) <= completion(kept)
    assert RMMTrainer(RMMConfig(audit={"suspects": "off"}, **cfg)).fit(db).audit is None


def test_withdrawn_slots_survive_a_checkpoint(faulty):
    db, _, slot = faulty
    state = FitState.start(db)
    state.withdrawn = {slot: "corrupt"}
    restored = FitState.from_state_dict(state.state_dict(), db)
    assert not bool(restored.database.registered[slot]) and slot in restored.database.scans
    assert torch.equal(restored.database.scans[slot].vertices, db.shapes[slot])
    assert not bool(withdraw(db, {slot: "missing"}).registered[slot])


def test_the_run_figures_show_the_suspects(faulty, tmp_path):
    from rmm_torch.evaluate import evaluate, summary
    from rmm_torch.report import run_figures
    db, _, slot = faulty
    result = RMMTrainer(RMMConfig(completion="additive", runtime={"threads": 1})).fit(db)
    audit = result.audit
    assert any(line.startswith("  suspect registration: Id_5_Exp3") for line in summary(result, db))
    suspects = [(audit.describe(s), db.shapes[s].numpy(), audit.maps[s].numpy()) for s in audit.suspects]
    written = run_figures(tmp_path, evaluate(result, db, samples=50), faces=db.faces.numpy(), suspects=suspects)
    assert tmp_path / "audit.png" in written and (tmp_path / "audit.png").stat().st_size > 0
    assert audit.maps[slot].shape == (db.num_vertices,) and float(audit.maps[slot].max()) > 3.0


def test_batched_normals_equal_the_per_shape_normals():
    from rmm_torch.geometry import batched_vertex_normals, vertex_normals
    source = builtin_face_model()
    gen = np.random.default_rng(0)
    X = np.stack([source.mean + gen.normal(0, 2.0, source.mean.shape) for _ in range(3)])
    faces = source.faces.copy()
    faces = faces[(faces != 5).all(1)]  # vertex 5 in no face: the neighbour fallback
    batched = batched_vertex_normals(torch.from_numpy(X), torch.from_numpy(faces).long())
    for k in range(3):
        assert np.allclose(batched[k].numpy(), vertex_normals(X[k], faces), atol=1e-10)
