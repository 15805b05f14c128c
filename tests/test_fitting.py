"""rmm_torch.fitting: registered and scan fits against known answers, gradients, bad input, rmm-fit."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from rmm_torch.io import load_database
from rmm_torch import DataError, MultilinearModel, Scan
from rmm_torch.fitting import fit_registered, fit_scan, fit_scan_nearest, retarget, transfer_expression
from rmm_torch.geometry import Similarity
from rmm_torch.synthetic import _random_rotation, builtin_face_model, draw_tensor, simulate_scan

from conftest import EXAMPLE, needs_example


@pytest.fixture(scope="module")
def faces_and_model():
    """Built-in faces, 12 identities x 5 expressions; the model learned on the first 9 identities."""
    src = builtin_face_model()
    X = torch.from_numpy(draw_tensor(src, 12, 5, seed=4))
    model = MultilinearModel.from_tensor(X[:9], torch.from_numpy(src.faces), landmark_indices=src.landmark_indices)
    return src, X, model


def test_registered_fit_recovers_training_faces_and_their_coefficients(faces_and_model):
    _, X, model = faces_and_model
    fit = fit_registered(model, X[2:4, 1], prior_weight=0.0)
    assert float((fit.shapes - X[2:4, 1]).norm(dim=-1).max()) < 1e-6
    # the coefficients are the training ones up to the bilinear gauge (w_id c, w_exp / c)
    decoded = model(model.U_id[2:4], model.U_exp[1:2].expand(2, -1))
    assert torch.allclose(fit.shapes, decoded, atol=1e-6)
    assert torch.isfinite(fit.residuals).all() and float(fit.residuals.max()) < 1e-6


def test_registered_fit_finds_a_known_rigid_pose(faces_and_model):
    _, X, model = faces_and_model
    R = torch.from_numpy(_random_rotation(np.random.default_rng(1), 4.0))
    t = torch.tensor([2.0, -3.0, 1.5])
    fit = fit_registered(model, X[5, 3] @ R.T + t, pose="rigid", prior_weight=0.0)
    # the model's own components hold a little of a rotation, so the pose is exact only to ~1e-3
    assert torch.allclose(fit.rotation[0], R, atol=1e-3) and torch.allclose(fit.translation[0], t, atol=0.05)
    assert float(fit.residuals.mean()) < 0.1
    assert float((fit.shapes[0] - X[5, 3]).norm(dim=-1).mean()) < 0.1
    sim = fit_registered(model, 1.1 * (X[5, 3] @ R.T) + t, pose="similarity", prior_weight=0.0)
    assert abs(float(sim.scale[0]) - 1.1) < 1e-3 and float(sim.residuals.mean()) < 0.1


def test_registered_fit_of_unseen_faces_is_the_best_the_model_allows(faces_and_model):
    """Within 5% (here 1%) of the best bilinear least-squares fit: many more steps, every start."""
    _, X, model = faces_and_model
    targets = X[9:].reshape(-1, *X.shape[2:])
    default = fit_registered(model, targets)
    best = fit_registered(model, targets, prior_weight=0.0, iterations=300, tolerance=0.0)
    e_default = (default.shapes - targets).norm(dim=-1).mean(1)
    e_best = (best.shapes - targets).norm(dim=-1).mean(1)
    assert float((e_default / e_best).max()) < 1.01
    assert float(e_best.mean()) > 0.05  # unseen: not in the model exactly, or the test would be empty


def test_a_mask_fits_only_the_vertices_it_keeps(faces_and_model):
    _, X, model = faces_and_model
    target = X[1, 2].clone()
    keep = torch.zeros(model.num_vertices, dtype=torch.bool)
    keep[: model.num_vertices // 2] = True
    target[~keep] += 50.0  # garbage where masked
    fit = fit_registered(model, target, mask=keep, prior_weight=0.0)
    assert float((fit.shapes[0] - X[1, 2]).norm(dim=-1).max()) < 1e-5
    assert torch.isnan(fit.residuals[0, ~keep]).all()


def test_registered_fit_is_differentiable_through_the_optimum(faces_and_model):
    """d loss(fit(y)) / d y by autograd equals central finite differences of the converged fit."""
    _, X, model = faces_and_model
    y0 = X[10, 2].clone()
    probe = torch.randn(model.num_vertices, 3, generator=torch.Generator().manual_seed(0))

    def loss(y, grad=True):
        with torch.set_grad_enabled(grad):
            fit = fit_registered(model, y, pose="rigid", prior_weight=1.0, iterations=200, tolerance=0.0)
            return (fit.shapes[0] * probe).sum() + fit.w_exp.square().sum()

    y = y0.clone().requires_grad_(True)
    g, = torch.autograd.grad(loss(y), y)
    direction = torch.randn(model.num_vertices, 3, generator=torch.Generator().manual_seed(1))
    h = 1e-4
    fd = (loss(y0 + h * direction, False) - loss(y0 - h * direction, False)) / (2 * h)
    assert abs(float((g * direction).sum()) - float(fd)) < 1e-4 * max(1.0, abs(float(fd)))
    assert float(g.abs().max()) > 0


def test_scan_fit_of_a_face_in_the_model_recovers_it_and_its_pose(faces_and_model):
    src, X, model = faces_and_model
    scan, valid, motion = simulate_scan(X[3, 2].numpy(), src.faces, src.landmark_indices,
                                        np.random.default_rng(0), occluder="hand", density=4.0, noise=0.1,
                                        return_motion=True)
    fit = fit_scan(model, scan)
    valid = torch.from_numpy(valid)
    error = (fit.posed()[0] - motion.apply(X[3, 2])).norm(dim=-1)[valid]
    assert float(error.mean()) < 0.3, float(error.mean())
    assert float((fit.shapes[0] - X[3, 2]).norm(dim=-1)[valid].mean()) < 0.5
    rep = fit.report[0]
    assert 0.5 < rep["coverage"] <= 1 and rep["scan_distance_mm"] < 0.2
    assert sum(v is None for v in rep["landmark_residuals_mm"].values()) == int((~scan.present_landmarks).sum())


def test_scan_fit_beats_the_plain_nearest_neighbour_fit_on_occluded_noisy_scans(faces_and_model):
    src, X, model = faces_and_model
    rng = np.random.default_rng(5)
    ours, plain = [], []
    for i, e in ((9, 1), (10, 3), (11, 4)):  # unseen identities
        scan, valid, motion = simulate_scan(X[i, e].numpy(), src.faces, src.landmark_indices, rng, return_motion=True)
        truth, valid = motion.apply(X[i, e]), torch.from_numpy(valid)
        ours.append(float((fit_scan(model, scan).posed()[0] - truth).norm(dim=-1)[valid].mean()))
        plain.append(float((fit_scan_nearest(model, scan).posed()[0] - truth).norm(dim=-1)[valid].mean()))
    assert np.mean(ours) < 0.8 * np.mean(plain), (ours, plain)


def test_scan_fit_with_an_initial_transform_needs_no_landmarks(faces_and_model):
    src, X, model = faces_and_model
    scan, valid, motion = simulate_scan(X[2, 0].numpy(), src.faces, src.landmark_indices, np.random.default_rng(2),
                                        occluder="none", outlier_rate=0.0, return_motion=True)
    bare = Scan(scan.vertices, None, None, "bare")
    fit = fit_scan(model, bare, transform=motion)
    assert float((fit.posed()[0] - motion.apply(X[2, 0])).norm(dim=-1).mean()) < 0.5
    assert fit.report[0]["landmark_residuals_mm"] == {}


def test_scan_fit_prior_mean_holds_a_known_face_where_the_prior_dominates(faces_and_model):
    """prior_mean centres the prior: with a dominant prior weight at a training face's own
    coefficients the fit stays that face, with the default (the training mean) it does not."""
    src, X, model = faces_and_model
    scan, _ = simulate_scan(X[3, 2].numpy(), src.faces, src.landmark_indices, np.random.default_rng(0),
                            occluder="none")
    own = (model.U_id[3], model.U_exp[2])
    held = fit_scan(model, scan, prior_weight=1e8, prior_mean=own, refine_pose=False, transform=Similarity.identity())
    assert torch.allclose(held.w_id[0], own[0], atol=1e-4) and torch.allclose(held.w_exp[0], own[1], atol=1e-4)
    mean = fit_scan(model, scan, prior_weight=1e8, refine_pose=False, transform=Similarity.identity())
    assert not torch.allclose(mean.w_id[0], own[0], atol=1e-2)
    with pytest.raises(ValueError, match="prior_mean must have 9 identity and 5 expression"):
        fit_scan(model, scan, prior_mean=(own[0][:4], own[1]))


def test_scan_fit_bad_input_is_named(faces_and_model):
    src, X, model = faces_and_model
    scan, _ = simulate_scan(X[0, 0].numpy(), src.faces, src.landmark_indices, np.random.default_rng(0),
                            occluder="none")
    with pytest.raises(DataError, match="bare.*at least 3 landmarks"):
        fit_scan(model, Scan(scan.vertices, None, None, "bare"))
    few = scan.landmarks.clone()
    few[2:] = float("nan")
    with pytest.raises(DataError, match="2 usable landmarks"):
        fit_scan(model, Scan(scan.vertices, None, few, "few"))
    with pytest.raises(DataError, match="13 landmarks but the landmark set has 4 points"):
        fit_scan(model, scan, landmarks=[0, 1, 2, 3])
    with pytest.raises(DataError, match="outside"):
        fit_scan(model, scan, landmarks=[10 ** 6] * 13)
    with pytest.raises(DataError, match="unknown landmark convention 'ibug99'"):
        fit_scan(model, scan, landmarks="ibug99")
    with pytest.raises(DataError, match="hold_out names.*not in the landmark set"):
        fit_scan(model, scan, hold_out=["Nose tipp"])
    far = Scan(scan.vertices + 500.0, None, None, "far")
    with pytest.raises(DataError, match="far.*within 5.0 mm"):
        fit_scan(model, far, transform=Similarity.identity())
    with pytest.raises(DataError, match="far: the given transform puts the model's landmarks .* from the scan's"):
        fit_scan(model, Scan(far.vertices, None, scan.landmarks + 500.0, "far"), transform=Similarity.identity())
    for bad in (dict(prior_weight=-1.0), dict(rho=0.0), dict(normal_agreement=2.0), dict(iterations=-1),
                dict(noise=0.0), dict(landmark_sigma=float("nan"))):
        with pytest.raises(ValueError):
            fit_scan(model, scan, **bad)


def test_registered_fit_bad_input_is_named(faces_and_model):
    _, X, model = faces_and_model
    n = model.num_vertices
    with pytest.raises(DataError, match=rf"targets must be \[B, {n}, 3\]"):
        fit_registered(model, torch.zeros(2, n + 1, 3))
    bad = X[0, 0].clone()
    bad[3, 1] = float("nan")
    with pytest.raises(DataError, match="NaN"):
        fit_registered(model, bad)
    with pytest.raises(DataError, match="mask must be"):
        fit_registered(model, X[0, 0], mask=torch.ones(n + 2))
    with pytest.raises(DataError, match=">= 0"):
        fit_registered(model, X[0, 0], mask=-torch.ones(n))
    with pytest.raises(DataError, match="fewer than 3 vertices"):
        fit_registered(model, X[0, 0], mask=torch.arange(n) < 2, pose="rigid")
    with pytest.raises(ValueError, match="pose must be one of"):
        fit_registered(model, X[0, 0], pose="affine")


def test_transfer_and_retarget_recombine_fitted_coefficients(faces_and_model):
    _, X, model = faces_and_model
    a = fit_registered(model, X[0, 0], prior_weight=0.0)   # identity 0, neutral
    b = fit_registered(model, X[4, 3], prior_weight=0.0)   # identity 4, expression 3
    moved = transfer_expression(model, a, b)
    assert torch.allclose(moved, X[0, 3][None], atol=1e-5)  # a training pair: exact
    seq = fit_registered(model, X[4, :], prior_weight=0.0)
    frames = retarget(model, a.w_id, seq.w_exp)
    assert torch.allclose(frames, X[0], atol=1e-5)
    with pytest.raises(ValueError, match="one identity"):
        retarget(model, seq.w_id, seq.w_exp)


def test_model_keeps_landmarks_and_truncation_matches_learning(tmp_path, faces_and_model):
    src, X, model = faces_and_model
    path = tmp_path / "m.npz"
    model.save(path)
    back = MultilinearModel.load(path)
    assert torch.equal(back.landmark_indices, model.landmark_indices)
    cut = model.truncated(ranks=(4, 3))
    direct = MultilinearModel.from_tensor(X[:9], model.faces, ranks=(4, 3))
    assert torch.allclose(cut.core, direct.core) and cut.ranks == (4, 3)
    with pytest.raises(ValueError, match="ranks or variance"):
        model.truncated()


def _rmm_fit(*args, cwd):
    return subprocess.run([sys.executable, "-m", "rmm_torch.cli.fit", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd)


def test_rmm_fit_writes_the_fit_of_a_scan_and_of_a_registered_mesh(tmp_path, faces_and_model):
    from rmm_torch.io.mesh import write_mesh

    src, X, model = faces_and_model
    model.save(tmp_path / "model.npz")
    scan, _ = simulate_scan(X[3, 1].numpy(), src.faces, src.landmark_indices, np.random.default_rng(3),
                            occluder="none")
    # the same mesh fitted twice: as registered (auto-detected topology) and, with --as-scan, as a
    # raw scan placed by its landmarks
    write_mesh(tmp_path / "face.off", X[3, 1].numpy(), src.faces)
    lines = ["face.off", f"{int(scan.present_landmarks.sum())} landmarks:"]
    from rmm_torch import LANDMARK_NAMES
    for name, p, ok in zip(LANDMARK_NAMES, scan.landmarks.numpy(), scan.present_landmarks.numpy()):
        if ok:
            lines += [name, " ".join(f"{v:.6f}" for v in p)]
    (tmp_path / "face.tlmk").write_text("\n".join(lines) + "\n")
    r = _rmm_fit(tmp_path / "model.npz", tmp_path / "face.off", "--out", tmp_path / "reg", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "fitted as registered" in r.stdout
    out = json.loads((tmp_path / "reg" / "fit.json").read_text())
    assert out["fitted_as"] == "registered" and out["mean_residual_mm"] < 0.01
    r = _rmm_fit(tmp_path / "model.npz", tmp_path / "face.off", "--as-scan", "--landmarks", tmp_path / "face.tlmk",
                 "--out", tmp_path / "scan", "--figure", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "scan" / "fit.png").stat().st_size > 1000
    z = np.load(tmp_path / "scan" / "fit.npz")
    assert z["w_id"].shape == (model.ranks[0],) and z["rotation"].shape == (3, 3)
    from rmm_torch.io.mesh import read_mesh
    v, f = read_mesh(tmp_path / "scan" / "fit.off")
    assert v.shape == (model.num_vertices, 3) and np.array_equal(f, src.faces)
    assert float(np.linalg.norm(v - X[3, 1].numpy(), axis=1).mean()) < 0.5


def test_rmm_fit_bad_input_is_one_line_and_exit_2(tmp_path, faces_and_model, capsys):
    from rmm_torch.io.mesh import write_mesh

    src, X, model = faces_and_model
    model.save(tmp_path / "model.npz")
    write_mesh(tmp_path / "face.off", X[1, 1].numpy(), src.faces)
    cases = [
        ((tmp_path / "absent.npz", tmp_path / "face.off"), "absent.npz: model file does not exist"),
        ((tmp_path / "model.npz", tmp_path / "absent.off"), "absent.off: file does not exist"),
        ((tmp_path / "model.npz", tmp_path / "face.off", "--as-scan"), "at least 3 landmarks"),
        ((tmp_path / "model.npz", tmp_path / "face.off", "--as-scan", "--landmarks", tmp_path / "no.tlmk"),
         "no.tlmk: landmark file does not exist"),
        ((tmp_path / "model.npz", tmp_path / "face.off", "--prior-weight", "-2"), "--prior-weight"),
    ]
    from rmm_torch.cli.fit import main

    dtype = torch.get_default_dtype()
    try:  # in this process: the entry point's own start-up is tested by the runs above and below
        for args, message in cases:
            with pytest.raises(SystemExit) as exit_info:
                main([str(a) for a in (*args, "--out", tmp_path / "out")])
            err = capsys.readouterr().err
            assert exit_info.value.code == 2, (args, err)
            assert message in err and len(err.strip().splitlines()) == 1, err
            assert not (tmp_path / "out").exists()
    finally:
        torch.set_default_dtype(dtype)  # main sets the process's default, as a CLI may


@needs_example
def test_rmm_fit_on_the_real_example_scan(tmp_path):
    """The example's corrupt scan, fitted with a model learned from the example (scan ignored)."""
    from rmm_torch import RMMConfig, RMMTrainer

    db = load_database(EXAMPLE)
    RMMTrainer(RMMConfig(use_scans=False)).fit(db).model.save(tmp_path / "model.npz")
    r = _rmm_fit(tmp_path / "model.npz", EXAMPLE / "Id_4_Exp2_Corr.off", "--landmarks", EXAMPLE / "Id_4_Exp2_Corr.tlmk",
                 "--out", tmp_path / "fit", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert out["fitted_as"] == "scan" and out["coverage"] > 0.6 and out["scan_distance_mm"] < 1.0
