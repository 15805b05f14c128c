from pathlib import Path

import pytest
import torch

torch.set_default_dtype(torch.float64)

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
EXAMPLE = SHARED / "rmm_example"
SFM = SHARED / "sfm_face_3448.npz"

needs_example = pytest.mark.skipif(not EXAMPLE.is_dir(), reason="../shared/data/rmm_example absent")
needs_sfm = pytest.mark.skipif(not SFM.is_file(), reason="../shared/data/sfm_face_3448.npz absent")


@pytest.fixture
def small_db():
    from rmm_torch.synthetic import make_database

    return make_database(None, identities=6, expressions=4, missing_rate=0.2, seed=3)
