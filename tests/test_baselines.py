import torch

from rmm_torch import FaceDatabase, baselines
from rmm_torch.metrics import completion_errors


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
