"""The generator's harder variant: expressions that differ per identity in space, out of the
blendshapes' span; without it the draws are unchanged."""
import numpy as np
import torch
import pytest

from rmm_torch.synthetic import builtin_face_model, draw_tensor, make_database


def _out_of_span_share(source, shapes):
    """Share of the expression offsets (shape minus its identity's neutral) that no combination of
    the blendshapes explains, over all identities and expressions."""
    B = source.blendshapes.reshape(source.blendshapes.shape[0], -1).T  # [3n, B]
    offsets = (shapes[:, 1:] - shapes[:, :1]).reshape(-1, B.shape[0]).T  # [3n, d2 (d3 - 1)]
    coef, *_ = np.linalg.lstsq(B, offsets, rcond=None)
    return float(np.linalg.norm(offsets - B @ coef) / np.linalg.norm(offsets))


def test_harder_variant_leaves_the_blendshape_span_and_differs_per_identity():
    src = builtin_face_model()
    plain = draw_tensor(src, 8, 5, seed=3, performance_noise=0.25)
    harder = draw_tensor(src, 8, 5, seed=3, performance_noise=0.25, spatial_variation=1.0)
    assert _out_of_span_share(src, plain) < 1e-10  # everything lies in the 6 blendshapes' span
    assert _out_of_span_share(src, harder) > 0.2
    # the neutral faces (identities) are the same draws; only the expressions change
    assert np.array_equal(plain[:, 0], harder[:, 0]) and not np.allclose(plain[:, 1:], harder[:, 1:])
    # the identity-specific part varies over the face: per-vertex ratio of offsets is not constant
    ratio = np.linalg.norm(harder[:, 1:] - harder[:, :1], axis=-1) / np.maximum(
        np.linalg.norm(plain[:, 1:] - plain[:, :1], axis=-1), 1e-9)
    assert float(np.std(ratio[0, 0][np.linalg.norm(plain[0, 1] - plain[0, 0], axis=-1) > 0.5])) > 0.05


def test_variant_off_reproduces_the_database_and_is_seeded():
    a = make_database(None, 6, 4, missing_rate=0.2, seed=2)
    b = make_database(None, 6, 4, missing_rate=0.2, seed=2, spatial_variation=0.0)
    c = make_database(None, 6, 4, missing_rate=0.2, seed=2, spatial_variation=1.0)
    d = make_database(None, 6, 4, missing_rate=0.2, seed=2, spatial_variation=1.0)
    assert (a.truth == b.truth).all() and (c.truth == d.truth).all()
    assert (a.database.registered == c.database.registered).all()


def test_negative_variation_is_refused():
    from rmm_torch.data import DataSettings

    with pytest.raises(ValueError, match="spatial_variation"):
        DataSettings(spatial_variation=-1.0).validate()


def test_each_kind_of_failed_registration_is_what_it_says():
    from rmm_torch.synthetic import BAD_REGISTRATION_KINDS, registration_fault, simulate_bad_registration

    src = builtin_face_model()
    X = draw_tensor(src, 3, 2, seed=1)
    truth, other = X[0, 1], X[1, 1]
    made = {kind: simulate_bad_registration(truth, src.faces, np.random.default_rng(4), kind, other)
            for kind in BAD_REGISTRATION_KINDS}
    moved = {kind: np.linalg.norm(bad - truth, axis=1) for kind, bad in made.items()}
    for kind in ("regional", "collapsed"):  # a region moves, the rest of the face stays exactly
        assert 0 < (moved[kind] > 0).mean() < 0.6 and moved[kind].max() > 1.0, kind
    assert np.array_equal(made["other_identity"], other)
    pairwise = lambda v: np.linalg.norm(v[:, None] - v[None], axis=2)  # noqa: E731
    assert np.allclose(pairwise(made["rigid"]), pairwise(truth), atol=1e-9) and moved["rigid"].min() > 0
    left, right = truth[:, 0] < truth[:, 0].mean(), truth[:, 0] > truth[:, 0].mean()
    still = [bool((moved["fold"][side] == 0).all()) for side in (left, right)]
    assert sorted(still) == [False, True]  # one side sheared, the other exactly where it was
    assert (made["fold"][:, [0, 1]] == truth[:, [0, 1]]).all()  # sheared along the depth axis (z here)
    for kind in ("other_identity", "rigid", "fold"):
        assert registration_fault(made[kind], truth), kind
    assert not registration_fault(truth, truth)
    with pytest.raises(ValueError, match="kind must be one of"):
        simulate_bad_registration(truth, src.faces, np.random.default_rng(0), "melted")


def test_database_with_failed_registrations_keeps_the_truth_and_every_other_draw():
    plain = make_database(None, 12, 6, missing_rate=0.1, corrupt_rate=0.05, seed=3)
    bad = make_database(None, 12, 6, missing_rate=0.1, corrupt_rate=0.05, seed=3, bad_rate=0.1)
    registered = bad.database.registered
    assert len(bad.bad) == round(0.1 * int(registered.sum())) and plain.bad == {}
    assert set(bad.bad.values()) == {"regional", "collapsed", "other_identity", "rigid", "fold"}
    for (i, e) in bad.bad:
        assert registered[i, e] and not torch.equal(bad.database.shapes[i, e], bad.truth[i, e])
    clean = registered.clone()
    for slot in bad.bad:
        clean[slot] = False
    assert torch.equal(bad.database.shapes[clean], plain.database.shapes[clean])  # nothing else moved
    assert torch.equal(bad.truth, plain.truth) and torch.equal(bad.database.registered, plain.database.registered)


def test_a_joined_database_lacks_the_partial_groups_expressions_as_one_block():
    from rmm_torch.synthetic import make_joined_database

    syn = make_joined_database(None, (6, 5), (4, 2), missing_rate=0.1, seed=3)
    db = syn.database
    assert db.shapes.shape[:2] == (10, 5) and not db.registered[6:, 2:].any()
    assert db.registered[6:, :2].any(1).all() and db.registered.any(0).all()
    assert int((~db.registered[:6]).sum() + (~db.registered[6:, :2]).sum()) == round(0.1 * 38)
    assert not torch.isnan(syn.truth).any() and "joined 6x5 + 4x2" in db.source
    with pytest.raises(ValueError, match="partial group shows 5 of the 5"):
        make_joined_database(None, (6, 5), (4, 5))
