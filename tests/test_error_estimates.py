"""Per-shape error estimates: the median polish on known effects, the estimates on tensors whose
per-identity error is known, corrupt slots' covered vertices, and the fit's estimated_errors."""
import dataclasses
import math

import pytest
import torch

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.completion.error_estimates import _median_polish, estimate_errors
from rmm_torch.completion.estimators import Estimator, complete
from rmm_torch.database import FaceDatabase, input_names
from rmm_torch.metrics import spearman
from rmm_torch.synthetic import make_database


def test_median_polish_recovers_known_effects():
    gen = torch.Generator().manual_seed(0)
    d2, d3 = 9, 5
    a, b = torch.randn(d2, generator=gen, dtype=torch.float64), torch.randn(d3, generator=gen, dtype=torch.float64)
    b -= b.median()
    identity, expression = torch.arange(d2).repeat_interleave(d3), torch.arange(d3).repeat(d2)
    keep = torch.rand(d2 * d3, generator=gen) > 0.15
    values = 0.7 + a[identity] + b[expression]
    values[3] += 5.0  # one outlier: the medians do not follow it
    mu, a_hat, b_hat = _median_polish(values[keep], identity[keep], expression[keep], d2, d3)
    fitted = mu + a_hat[identity] + b_hat[expression]
    good = keep.clone()
    good[3] = False
    assert torch.allclose(fitted[good], values[good], atol=1e-9)


def _noisy_additive(d2=24, d3=6, n=200, seed=0):
    """x(i, e) = m + a_i + b_e + s_i * noise, s_i spread over 0.2-3 mm: a slot's additive prediction
    error is about s_i times the noise, so its true error is known up to the draw."""
    gen = torch.Generator().manual_seed(seed)
    scale = torch.linspace(0.2, 3.0, d2, dtype=torch.float64)[torch.randperm(d2, generator=gen)]
    a = 10 * torch.randn(d2, 1, n, 3, generator=gen, dtype=torch.float64)
    b = 10 * torch.randn(1, d3, n, 3, generator=gen, dtype=torch.float64)
    truth = a + b + scale[:, None, None, None] * torch.randn(d2, d3, n, 3, generator=gen, dtype=torch.float64)
    registered = torch.ones(d2, d3, dtype=torch.bool)
    for k in range(d2):
        registered[k, (k * 5) % d3] = False  # one hole per identity, every expression keeps many shapes
    shapes = truth.clone()
    shapes[~registered] = float("nan")
    faces = torch.tensor([[0, 1, 2]])
    return FaceDatabase(shapes, registered, faces), truth


def test_estimates_rank_and_scale_the_true_errors():
    db, truth = _noisy_additive()
    perm = torch.arange(db.num_expressions).repeat(db.num_identities, 1)
    est = estimate_errors(db, Estimator("additive"), perm)
    assert not est.skipped and set(est.estimates) == {tuple(s) for s in (~db.registered).nonzero().tolist()}
    completed = complete(db, Estimator("additive"))
    slots = sorted(est.estimates)
    true = [float((completed[s] - truth[s]).norm(dim=-1).mean()) for s in slots]
    values = [est.estimates[s] for s in slots]
    assert spearman(values, true) > 0.8
    ratios = sorted(v / t for v, t in zip(values, true))
    assert 0.75 < ratios[len(ratios) // 2] < 1.33
    for s in slots:  # the map's mean is the estimate
        assert math.isclose(float(est.maps[s].mean()), est.estimates[s], rel_tol=1e-9)


def test_estimates_are_keyed_by_input_slot():
    db, _ = _noisy_additive()
    perm = torch.arange(db.num_expressions).repeat(db.num_identities, 1)
    perm[0] = torch.roll(perm[0], 1)
    est = estimate_errors(db, Estimator("additive"), perm)
    hole = int((~db.registered[0]).nonzero())
    assert (0, int(perm[0, hole])) in est.estimates and est.names[(0, int(perm[0, hole]))] == db.names[0][hole]


def test_a_corrupt_slot_takes_the_scan_error_where_it_reaches_the_scan():
    db, _ = _noisy_additive()
    perm = torch.arange(db.num_expressions).repeat(db.num_identities, 1)
    slot = tuple((~db.registered).nonzero()[0].tolist())
    near = torch.zeros(db.shapes.shape[2], dtype=torch.bool)
    near[: near.numel() // 2] = True
    plain = estimate_errors(db, Estimator("additive"), perm)
    est = estimate_errors(db, Estimator("additive"), perm, {slot: (near, 0.05)})
    assert est.kinds[slot] == "corrupt" and torch.all(est.maps[slot][near] == 0.05)
    assert torch.equal(est.maps[slot][~near], plain.maps[slot][~near])
    assert est.estimates[slot] < plain.estimates[slot]


def test_estimates_say_why_there_are_none():
    db, truth = _noisy_additive()
    perm = torch.arange(db.num_expressions).repeat(db.num_identities, 1)
    full = dataclasses.replace(db, shapes=truth, registered=torch.ones_like(db.registered))
    assert "no slot" in estimate_errors(full, Estimator("additive"), perm).skipped
    assert "HaLRTC" in estimate_errors(db, None, perm).skipped
    small = make_database(None, 3, 3, missing_rate=0.2, seed=0).database
    out = estimate_errors(small, Estimator("additive"), torch.arange(3).repeat(3, 1))
    assert "at least" in out.skipped and not out.estimates


def test_input_names_undo_a_relabelling():
    db = make_database(None, 3, 3, seed=0).database
    perm = torch.tensor([[0, 1, 2], [2, 0, 1], [1, 2, 0]])
    assert input_names(db.relabelled(perm), perm) == db.names


@pytest.mark.parametrize("completion", ["auto", "halrtc"])
def test_the_fit_estimates_every_completed_slot(completion):
    syn = make_database(None, 12, 6, missing_rate=0.1, corrupt_rate=0.05, seed=2, performance_noise=0.25)
    result = RMMTrainer(RMMConfig(completion=completion, use_scans=True)).fit(syn.database)
    if completion == "halrtc":  # no linear estimator to validate: none, and the report says why
        assert not result.estimated_errors and "HaLRTC" in result.error_estimates.skipped
        return
    db = syn.database
    assert set(result.estimated_errors) == {tuple(s) for s in (~db.registered).nonzero().tolist()}
    kinds = result.error_estimates.kinds
    assert {s for s, k in kinds.items() if k == "corrupt"} == {tuple(s) for s in db.corrupt.nonzero().tolist()}
    assert all(v > 0 for v in result.estimated_errors.values())
