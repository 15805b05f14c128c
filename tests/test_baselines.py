import torch

from rmm_torch import FaceDatabase
from rmm_torch.completion import baselines
from rmm_torch.metrics import completion_errors
from rmm_torch.synthetic import make_database


def grid_db(values, registered):
    """A database whose shapes are single points carrying the given scalar values (plus 2 fixed points)."""
    d2, d3 = values.shape
    shapes = torch.zeros(d2, d3, 3, 3)
    shapes[:, :, 0, 0] = values
    shapes[:, :, 1, 1] = 100.0
    shapes[:, :, 2, 2] = 100.0
    return FaceDatabase(shapes, registered, torch.tensor([[0, 1, 2]]))


def test_avs_hand_computed():
    vals = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    reg = torch.tensor([[True, False, True], [True, True, True]])
    out = baselines.avs(grid_db(vals, reg))
    # identity 0 mean = (1 + 3) / 2 = 2; expression 1 mean = 5; AVS = 0.5 (2 + 5)
    assert float(out[0, 1, 0, 0]) == 3.5
    assert torch.equal(out[reg], grid_db(vals, reg).shapes[reg])


def test_two_way_hand_computed():
    vals = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    reg = torch.tensor([[True, False, True], [True, True, True]])
    out = baselines.two_way(grid_db(vals, reg))
    grand = (1 + 3 + 4 + 5 + 6) / 5
    assert abs(float(out[0, 1, 0, 0]) - (2 + 5 - grand)) < 1e-12


def test_additive_exact_on_additive_data():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(6, generator=g) * 10, torch.randn(5, generator=g) * 10
    vals = 50 + a[:, None] + b[None, :]
    reg = torch.ones(6, 5, dtype=torch.bool)
    reg[0, 1] = reg[2, 3] = reg[3, 0] = reg[5, 4] = reg[1, 1] = False
    out = baselines.additive(grid_db(vals, reg))
    assert torch.allclose(out[:, :, 0, 0], vals, atol=1e-10)


def test_halrtc_recovers_low_rank_better_than_avs():
    g = torch.Generator().manual_seed(1)
    d2, d3, n = 10, 6, 30
    U2, U3 = torch.randn(d2, 2, generator=g), torch.randn(d3, 2, generator=g)
    core = torch.randn(2, 2, n * 3, generator=g) * 20
    X = (100 + torch.einsum("pqd,ip,eq->ied", core, U2, U3)).reshape(d2, d3, n, 3)
    reg = torch.rand(d2, d3, generator=g) > 0.2
    reg[:, 0] = True
    reg[0] = True
    db = FaceDatabase(torch.where(reg[:, :, None, None], X, torch.nan), reg, torch.tensor([[0, 1, 2]]))
    e_avs = completion_errors(baselines.avs(db), X, ~reg)["median"]
    e_hal = completion_errors(baselines.halrtc(db), X, ~reg)["median"]
    assert e_hal < 0.5 * e_avs


def _dense_interaction_weights(registered, gram, ranks, max_outer=20, tol=1e-7):
    """Deliberately dense reference of the EM (N x N kron matrices), as the code first had it."""
    import math

    from rmm_torch.completion.baselines import additive_weights
    from rmm_torch.model import sorted_eigh

    d2, d3 = registered.shape
    W = additive_weights(registered)
    r2, r3 = min(ranks[0], d2 - 1), min(ranks[1], d3 - 1)
    C = lambda d: torch.eye(d) - 1.0 / d
    obs = registered.reshape(-1)
    u = (~obs).nonzero().squeeze(1)
    H = torch.kron(C(d2), C(d3))
    M_add = torch.eye(d2 * d3) - H
    scale = torch.diagonal(gram).mean()
    prev = math.inf
    for it in range(max_outer):
        R = H @ W
        K = (R @ gram @ R.T).view(d2, d3, d2, d3)
        _, P2 = sorted_eigh(torch.einsum("aebe->ab", K))
        _, P3 = sorted_eigh(torch.einsum("iaib->ab", K))
        proj = torch.kron(P2[:, :r2] @ P2[:, :r2].T, P3[:, :r3] @ P3[:, :r3].T)
        L = M_add + proj @ H
        Wu = torch.linalg.solve(torch.eye(u.numel()) - L[u][:, u], L[u][:, obs])
        delta = Wu - W[u]
        change = float(torch.einsum("ua,ab,ub->", delta, gram, delta) / (scale * u.numel()))
        W = W.clone()
        W[u] = Wu
        if change < tol or (change >= prev and it > 10):
            break
        prev = change
    return W


def test_kronecker_em_equals_dense_reference():
    from rmm_torch.completion import interaction_weights, registered_gram

    syn = make_database(None, 9, 6, missing_rate=0.25, seed=4, performance_noise=0.25)
    _, gram = registered_gram(syn.database)
    for ranks in [(1, 1), (2, 3), (4, 4)]:
        fast = interaction_weights(syn.database.registered, gram, ranks)
        dense = _dense_interaction_weights(syn.database.registered, gram, ranks)
        assert torch.allclose(fast, dense, atol=1e-9), ranks


def test_low_rank_gram_em_agrees_with_the_whole_gram_matrix(monkeypatch):
    """The EM with the Gram matrix's top eigenpairs for the unknown rows' products (large databases)
    gives the whole matrix's weights where the Gram matrix has that rank; with a third of the
    eigenpairs and a full-rank noise tail (0.2 mm per coordinate) left out, a completion as accurate
    (within 1%) and close to the whole matrix's (less than 10% of its error apart on average)."""
    import rmm_torch.completion.interaction as completion
    from rmm_torch.completion import (apply_weights, gram_factor, interaction_unknown_weights, registered_gram,
                                      registered_rows)
    from rmm_torch.metrics import completion_errors

    syn = make_database(None, 12, 8, missing_rate=0.25, seed=4, performance_noise=0.25)
    db = syn.database
    _, gram = registered_gram(db)
    monkeypatch.setattr(completion, "LOW_RANK_EM_COMPONENTS", gram.shape[0])  # the whole rank
    u, exact = interaction_unknown_weights(db.registered, gram, 3, 4, low_rank_above=10 ** 9)
    u2, low = interaction_unknown_weights(db.registered, gram, 3, 4, low_rank_above=0)
    assert torch.equal(u, u2) and torch.allclose(low, exact, atol=1e-8)

    syn = make_database(None, 40, 10, missing_rate=0.25, seed=4, performance_noise=0.25)
    db = syn.database
    u = (~db.registered).reshape(-1).nonzero().squeeze(1)
    g = torch.Generator().manual_seed(3)
    noisy = db.shapes.clone()
    noisy[db.registered] += 0.2 * torch.randn(noisy[db.registered].shape, generator=g, dtype=noisy.dtype)
    ndb = type(db)(noisy, db.registered, db.faces)
    _, gram = registered_gram(ndb)
    V, lam, left_out = gram_factor(gram, 100)
    assert V.shape == (gram.shape[0], 100) and 0.0 <= left_out < 1e-3
    flat, rows = registered_rows(ndb)

    def completed(weights):
        out = noisy.clone()
        out.view(-1, flat.shape[1])[u] = apply_weights(weights, flat, rows, torch.empty(u.numel(), flat.shape[1]))
        return out

    exact = completed(interaction_unknown_weights(db.registered, gram, 3, 4, low_rank_above=10 ** 9)[1])
    monkeypatch.setattr(completion, "LOW_RANK_EM_COMPONENTS", 100)  # of 300
    low = completed(interaction_unknown_weights(db.registered, gram, 3, 4, low_rank_above=0)[1])
    e_exact = completion_errors(exact, syn.truth, db.missing)["median"]
    e_low = completion_errors(low, syn.truth, db.missing)["median"]
    assert abs(e_low - e_exact) < 0.01 * e_exact
    assert float((low - exact).norm(dim=-1)[db.missing].mean()) < 0.1 * e_exact
