"""The generator's harder variant: expressions that differ per identity in space, out of the
blendshapes' span; without it the draws are unchanged."""
import numpy as np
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
