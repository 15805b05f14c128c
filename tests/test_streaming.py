"""Streaming over coordinates and float32 databases (issue: scale): every streamed quantity
against its direct computation, the validation subset, and that nothing copies the data."""
import dataclasses

import pytest
import torch

from rmm_torch import FaceDatabase, streaming
from rmm_torch.completion import Estimator, SelfValidator, complete, registered_gram, validation_identities
from rmm_torch.streaming import centred_gram
from rmm_torch.model import MultilinearModel, mode_covariances
from rmm_torch.synthetic import make_database


@pytest.fixture
def small_blocks(monkeypatch):
    """Blocks of a few coordinates, so that every streamed loop runs many times."""
    monkeypatch.setattr(streaming, "BLOCK_BYTES", 8 * 40 * 7)


def _db(seed=1, d2=9, d3=5, missing=0.2):
    return make_database(None, d2, d3, missing_rate=missing, seed=seed, performance_noise=0.25)


def test_centred_gram_equals_direct(small_blocks):
    db = _db().database
    flat = db.shapes.reshape(-1, db.shapes.shape[2] * 3)
    rows = db.registered.reshape(-1).nonzero().squeeze(1)
    mean, gram = centred_gram(flat, rows)
    centred = flat[rows] - flat[rows].mean(0)
    assert torch.allclose(mean, flat[rows].mean(0), atol=1e-12)
    assert torch.allclose(gram, centred @ centred.T, rtol=1e-12, atol=1e-9)


def test_float32_gram_keeps_mm_differences():
    """float32 coordinates of ~100 mm: centring each block in float64 before its product keeps the
    Gram matrix to float32's relative precision of the *differences*, not of the coordinates."""
    db = _db().database
    mean64, gram64 = registered_gram(db)
    mean32, gram32 = registered_gram(db.to(torch.float32))
    assert gram32.dtype == torch.float64
    assert (gram32 - gram64).abs().max() < 1e-5 * gram64.abs().max()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_centred_matvec_equals_direct(small_blocks, dtype):
    """(flat - offset) @ v in float64, a block of rows at a time for float32 data: the mm-sized
    differences survive a 500 mm offset (raw float32 inner products less the offset's lose them:
    5e-6 relative error here, against 1.2e-7)."""
    db = _db().database
    flat64 = db.shapes[db.registered].reshape(-1, db.shapes.shape[2] * 3) + 500.0  # missing slots hold NaN
    offset = flat64.mean(0)
    vector = flat64[3] - offset
    direct = (flat64 - offset) @ vector
    got = streaming.centred_matvec(flat64.to(dtype), offset.to(dtype), vector)
    assert got.dtype == torch.float64
    tol = 1e-10 if dtype == torch.float64 else 1e-6
    assert (got - direct).abs().max() < tol * direct.abs().max()


def test_unknown_weights_are_rows_of_weights():
    syn = _db(seed=4, missing=0.25)
    _, gram = registered_gram(syn.database)
    reg = syn.database.registered
    for est in [Estimator("avs"), Estimator("two_way"), Estimator("additive"), Estimator("interaction", (2, 3)),
                Estimator("interaction", (8, 4))]:
        u, Wu = est.unknown_weights(reg, gram)
        assert torch.equal(u, (~reg).reshape(-1).nonzero().squeeze(1))
        assert torch.allclose(Wu, est.weights(reg, gram)[u], atol=1e-9), est


def test_complete_streamed_equals_weights_product(small_blocks):
    syn = _db(seed=5)
    db = syn.database
    est = Estimator("interaction", (2, 2))
    _, gram = registered_gram(db)
    flat = db.shapes.reshape(db.shapes.shape[0] * db.shapes.shape[1], -1)
    direct = (est.weights(db.registered, gram) @ flat[db.registered.reshape(-1)]).reshape(db.shapes.shape)
    out = complete(db, est)
    assert torch.allclose(out[~db.registered], direct[~db.registered], atol=1e-9)
    assert torch.equal(out[db.registered], db.shapes[db.registered])
    assert db.shapes[~db.registered].isnan().all()  # the input is not written


def test_model_streamed_equals_direct_and_keeps_float32(small_blocks):
    X = _db(missing=0.0).truth
    d2, d3, n, _ = X.shape
    m = MultilinearModel.from_tensor(X, torch.tensor([[0, 1, 2]]))
    flat = X.reshape(d2, d3, -1)
    D2, D3 = mode_covariances(flat - flat.mean((0, 1)))
    assert torch.allclose(m.var_id, torch.linalg.eigvalsh(D2).flip(0), rtol=1e-10, atol=1e-8)
    assert torch.allclose(m(m.U_id, m.U_exp[:1].expand(d2, -1)), X[:, 0], atol=1e-8)
    m32 = MultilinearModel.from_tensor(X.float(), torch.tensor([[0, 1, 2]]))
    assert m32.core.dtype == torch.float32 and m32.U_id.dtype == torch.float32
    assert (m32(m32.U_id, m32.U_exp[:1].expand(d2, -1)).double() - X[:, 0]).abs().max() < 1e-3


def test_database_keeps_float32_without_a_copy():
    shapes = _db().database.shapes.float()
    db = FaceDatabase(shapes, ~shapes[:, :, 0, 0].isnan(), _db().database.faces)
    assert db.shapes.dtype == torch.float32 and db.shapes.data_ptr() == shapes.data_ptr()
    assert FaceDatabase(shapes.half(), db.registered, db.faces).shapes.dtype == torch.float64
    with pytest.raises(ValueError, match="float64 or float32"):
        db.to(torch.float16)


def test_validation_identities_subset():
    reg = torch.ones(40, 6, dtype=torch.bool)
    assert validation_identities(reg, 240) is None
    ids = validation_identities(reg, 60, seed=3)
    assert ids.numel() == 10 and torch.equal(ids, ids.sort().values) and len(set(ids.tolist())) == 10
    assert torch.equal(ids, validation_identities(reg, 60, seed=3))
    # expression 5 is registered only for identity 39: the subset grows to include it
    reg[:, 5] = False
    reg[39, 5] = True
    ids = validation_identities(reg, 60, seed=3)
    assert 39 in ids.tolist()


def test_validator_on_identities_equals_validator_on_that_subdatabase():
    syn = _db(seed=7, d2=12, d3=4, missing=0.1)
    db = syn.database
    ids = torch.tensor([0, 2, 3, 5, 8, 9, 11])
    sub = FaceDatabase(db.shapes[ids], db.registered[ids], db.faces)
    a = SelfValidator(db, folds=3, seed=2, identities=ids)
    b = SelfValidator(sub, folds=3, seed=2)
    for est in [Estimator("additive"), Estimator("interaction", (2, 2))]:
        assert a.rms_error(est) == pytest.approx(b.rms_error(est), rel=1e-10)
    report = a.choose()
    assert report.identities == 7 and report.as_dict()["identities_validated"] == 7
    if report.chosen.kind == "interaction" and report.chosen.ranks[0] >= 6:
        assert report.chosen.ranks[0] == 11  # the subset's full identity mode is the database's


def test_large_database_validates_on_a_subset(monkeypatch):
    import rmm_torch.completion.estimate as stage
    from rmm_torch import RMMConfig, RMMTrainer

    syn = _db(seed=8, d2=30, d3=4, missing=0.1)
    monkeypatch.setattr(stage, "VALIDATION_MAX_SHAPES", 40)
    res = RMMTrainer(RMMConfig()).fit(syn.database)
    assert res.validation.identities == 10
    assert torch.isfinite(res.shapes).all()


def test_progress_bars_pass_items_through_and_stay_off_for_short_loops(capsys):
    from rmm_torch import progress

    assert progress.bar(range(3), desc="x") == range(3)  # off: the iterable itself
    progress.enable(True)
    try:
        assert list(progress.bar(range(5), desc="long")) == list(range(5))
        assert progress.bar(range(3), desc="short", flops=1.0) == range(3)
    finally:
        progress.enable(False)
    assert "long" in capsys.readouterr().err


def test_all_finite_in_blocks(small_blocks):
    from rmm_torch.streaming import all_finite

    x = torch.zeros(50, 4, 3)
    assert all_finite(x)
    x[37, 2, 1] = float("inf")
    assert not all_finite(x)
    assert not all_finite(torch.tensor([0.0, float("nan")]))


def test_fingerprint_hashes_slot_by_slot_like_all_at_once():
    """The checkpoint fingerprint reads registered shapes one slot at a time (no copy of the data);
    its digest is that of all of them at once, so checkpoints written before still resume."""
    import hashlib

    from rmm_torch.checkpoint import database_fingerprint

    db = _db(seed=9).database
    h = hashlib.sha256()
    h.update(repr(tuple(db.shapes.shape)).encode())
    h.update(db.registered.numpy().tobytes())
    h.update(db.shapes[db.registered].double().contiguous().numpy().tobytes())
    h.update(db.faces.numpy().tobytes())
    for extra in (db.landmark_indices, db.texcoords, db.outer_boundary, db.inner_boundary):
        if extra is not None:
            h.update(extra.contiguous().numpy().tobytes())
    without = h.copy()
    h.update(repr(db.landmarks.names).encode())
    h.update(db.landmarks.triangles.numpy().tobytes())
    h.update(db.landmarks.barycentric.numpy().tobytes())
    assert database_fingerprint(db) == h.hexdigest()
    assert database_fingerprint(dataclasses.replace(db, landmarks=None)) == without.hexdigest()
    assert database_fingerprint(db.to(torch.float32)) != database_fingerprint(db)  # float32 rounding shows
