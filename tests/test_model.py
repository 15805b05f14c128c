import pytest
import torch

from rmm_torch import MultilinearModel
from rmm_torch.metrics import compactness_curve, components_for, generalization_curve, specificity_curve


def low_rank_tensor(d2=7, d3=5, n=40, r2=2, r3=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    core = torch.randn(r2, r3, n * 3, generator=g) * 10
    U2, U3 = torch.randn(d2, r2, generator=g), torch.randn(d3, r3, generator=g)
    U2, U3 = U2 - U2.mean(0), U3 - U3.mean(0)  # centring then keeps the mode ranks
    flat = 100 + torch.einsum("pqd,ip,eq->ied", core, U2, U3)
    return flat.reshape(d2, d3, n, 3)


def test_hosvd_exact_at_full_rank(small_db):
    X = small_db.truth
    m = MultilinearModel.from_tensor(X, small_db.database.faces)
    rec = m(m.U_id[:, None, :].expand(-1, X.shape[1], -1).reshape(-1, m.U_id.shape[1]),
            m.U_exp[None].expand(X.shape[0], -1, -1).reshape(-1, m.U_exp.shape[1]))
    assert (rec.reshape(X.shape) - X).abs().max() <= 1e-5


def test_truncation_by_rank_and_variance():
    X = low_rank_tensor()
    m = MultilinearModel.from_tensor(X, torch.tensor([[0, 1, 2]]), variance=0.999999)
    assert m.ranks == (2, 2)
    m2 = MultilinearModel.from_tensor(X, torch.tensor([[0, 1, 2]]), ranks=(1, 2))
    assert m2.core.shape[:2] == (1, 2)


def test_save_load_round_trip(tmp_path, small_db):
    m = MultilinearModel.from_tensor(small_db.truth, small_db.database.faces, ranks=(3, 2))
    m.save(tmp_path / "m.npz")
    m2 = MultilinearModel.load(tmp_path / "m.npz")
    for k in ("mean", "core", "U_id", "U_exp", "var_id", "var_exp", "faces"):
        assert torch.equal(getattr(m, k), getattr(m2, k))
    g = torch.Generator().manual_seed(1)
    assert m2.sample(4, generator=g).shape == (4, small_db.truth.shape[2], 3)


def test_decoder_gradcheck():
    X = low_rank_tensor(d2=4, d3=3, n=5)
    m = MultilinearModel.from_tensor(X, torch.tensor([[0, 1, 2]]))
    w_id = torch.randn(2, 4, requires_grad=True)
    w_exp = torch.randn(2, 3, requires_grad=True)
    assert torch.autograd.gradcheck(m, (w_id, w_exp))


def test_compactness_reaches_one_at_true_rank():
    curve = compactness_curve(low_rank_tensor(r2=2, r3=3))
    assert curve["identity"][0] < 0.999 and curve["identity"][1] > 1 - 1e-9
    assert curve["expression"][1] < 0.999 and curve["expression"][2] > 1 - 1e-9
    assert components_for(curve["identity"], 0.9999) == 2


def test_generalization_and_specificity_shapes(small_db):
    X = small_db.truth
    gen = generalization_curve(X, "identity")
    assert len(gen["error"]) == X.shape[0] - 1
    assert gen["error"][-1] <= gen["error"][0] + 1e-9  # more components generalise better
    spec = specificity_curve(X, "identity", [1, 3], samples=200)
    assert all(e > 0 for e in spec["error"])


def test_generalization_matches_explicit_refit():
    """Gram-based leave-one-identity-out equals an explicit refit + least squares on geometry."""
    X = low_rank_tensor(d2=5, d3=3, n=6, r2=3, r3=2, seed=2) + 0.1 * torch.randn(5, 3, 6, 3)
    d2, d3, n, _ = X.shape
    got = generalization_curve(X, "identity", [2])["error"][0]
    total = 0.0
    for out in range(d2):
        keep = [i for i in range(d2) if i != out]
        m = MultilinearModel.from_tensor(X[keep], torch.tensor([[0, 1, 2]]), ranks=(2, d3))
        for e in range(d3):
            B = torch.einsum("pqvc,q->vcp", m.core, m.U_exp[e]).reshape(-1, 2)
            y = (X[out, e] - m.mean).reshape(-1)
            w = torch.linalg.lstsq(B, y[:, None]).solution.squeeze(1)
            total += ((B @ w - y).pow(2).sum() / n).sqrt()
    assert abs(got - total / (d2 * d3)) < 1e-8


def test_wrong_coefficient_shapes_are_named():
    X = torch.randn(4, 3, 2, 3, dtype=torch.float64)
    m = MultilinearModel.from_tensor(X, torch.tensor([[0, 1, 2]]), ranks=(2, 2))
    assert m(torch.zeros(2), torch.zeros(2)).shape == (2, 3)
    for w_id, w_exp in ((torch.zeros(3), torch.zeros(2)), (torch.zeros(5, 2), torch.zeros(4, 2)),
                        (torch.zeros(2), torch.zeros(1, 2))):
        with pytest.raises(ValueError, match=r"w_id must be \[B, 2\]"):
            m(w_id, w_exp)


def test_saved_model_is_readable_by_others(tmp_path):
    import os
    import stat

    X = torch.randn(4, 3, 2, 3, dtype=torch.float64)
    old = os.umask(0o022)
    try:
        MultilinearModel.from_tensor(X, torch.tensor([[0, 1, 2]])).save(tmp_path / "m.npz")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "m.npz").stat().st_mode) == 0o644
