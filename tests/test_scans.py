import dataclasses
import logging

import numpy as np
import pytest
import torch

import rmm_torch
from rmm_torch import DataError, RMMConfig, RMMTrainer, Scan
from rmm_torch.completion import baselines
from rmm_torch.scans.baseline import halrtc_mm
from rmm_torch.metrics import valid_region_errors
from rmm_torch.energies import DataTerm, point_to_plane_energy
from rmm_torch.scans import PreparedScan, icp, landmark_alignment
from rmm_torch.geometry import Similarity, fit_similarity
from rmm_torch.synthetic import _random_rotation, builtin_face_model, make_database, simulate_scan

from conftest import SFM, needs_sfm


def dense_scan_of(vertices, faces, density=4.0, seed=0, motion=None):
    """A clean, densely resampled scan of a mesh (no noise, no occluder), optionally moved."""
    rng = np.random.default_rng(seed)
    scan, _ = simulate_scan(vertices, faces, np.arange(13), rng, occluder="none", density=density, noise=0.0,
                            outlier_rate=0.0, rotation_deg=0.0, translation=0.0, landmark_noise=0.0)
    pts = scan.vertices
    if motion is not None:
        pts = motion.apply(pts)
    return Scan(pts, None, None, "dense")


def test_fit_similarity_recovers_known_transform():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(13, 3, generator=g, dtype=torch.float64) * 40
    R = torch.from_numpy(_random_rotation(np.random.default_rng(1), 25.0))
    t = torch.tensor([3.0, -7.0, 12.0], dtype=torch.float64)
    y = Similarity(1.3, R, t).apply(x)
    est = fit_similarity(x, y)
    assert abs(est.s - 1.3) < 1e-10
    assert torch.allclose(est.R, R, atol=1e-10) and torch.allclose(est.t, t, atol=1e-8)
    assert torch.allclose(est.inverse_apply(y), x, atol=1e-8)


def test_landmark_alignment_needs_three_landmarks():
    lm = torch.full((13, 3), float("nan"), dtype=torch.float64)
    lm[:2] = torch.randn(2, 3, dtype=torch.float64)
    scan = PreparedScan(Scan(torch.randn(50, 3, dtype=torch.float64), None, lm, "Id_9_Exp2_scan.off"))
    with pytest.raises(DataError, match=r"Id_9_Exp2.*2 usable landmarks"):
        landmark_alignment(scan, torch.randn(13, 3, dtype=torch.float64), "Id_9_Exp2")


def test_icp_recovers_small_rigid_motion_of_known_surface():
    src = builtin_face_model()
    v = torch.from_numpy(src.mean)
    R = torch.from_numpy(_random_rotation(np.random.default_rng(3), 2.0))
    motion = Similarity(1.0, R, torch.tensor([1.5, -1.0, 2.0], dtype=torch.float64))
    scan = PreparedScan(dense_scan_of(src.mean, src.faces, motion=motion))
    est, ok = icp(scan, v, Similarity.identity(), iterations=30)
    assert ok
    angle = torch.rad2deg(torch.arccos((((est.R.T @ R).trace() - 1) / 2).clamp(-1, 1)))
    assert float(angle) < 0.3
    assert float((est.t - motion.t).norm()) < 0.5
    d, _ = scan.nearest(est.apply(v))
    d_true, _ = scan.nearest(motion.apply(v))  # the sampling spacing of the scan
    assert float(d.median()) < 1.05 * float(d_true.median())


def test_data_term_gradient_matches_autograd_and_gradcheck():
    src = builtin_face_model()
    v = torch.from_numpy(src.mean)
    R = torch.from_numpy(_random_rotation(np.random.default_rng(5), 4.0))
    T = Similarity(1.1, R, torch.tensor([2.0, 1.0, -3.0], dtype=torch.float64))
    scan = PreparedScan(dense_scan_of(src.mean + 3 * np.sin(src.mean / 20), src.faces, motion=T))
    term = DataTerm(scan, T, rho=5.0)
    q, m, c = term.correspondences(v)
    assert (c < 1).any() and (c == 1).any()  # both truncated and untruncated vertices present
    value, grad = term.value_and_grad(v)
    vv = v.clone().requires_grad_(True)
    ref = point_to_plane_energy(vv, q, m, c, T)
    g_ref, = torch.autograd.grad(ref, vv)
    assert abs(value - float(ref.detach())) < 1e-12 * max(1.0, abs(value))
    assert torch.allclose(grad, g_ref, rtol=1e-10, atol=1e-14)
    sub = slice(0, 20)
    q_, m_, c_ = q[sub], m[sub], c[sub]
    torch.autograd.gradcheck(lambda x: point_to_plane_energy(x, q_, m_, c_, T), (v[sub].clone().requires_grad_(True),))


def test_truncation_bounds_a_planted_outlier():
    src = builtin_face_model()
    v = torch.from_numpy(src.mean).clone()
    scan = PreparedScan(dense_scan_of(src.mean, src.faces))
    term = DataTerm(scan, Similarity.identity(), rho=5.0)
    base, _ = term.value_and_grad(v)
    v[100, 2] += 200.0  # one vertex 200 mm off the surface
    value, grad = term.value_and_grad(v)
    n = v.shape[0]
    assert value - base <= 25.0 / n + 1e-9  # at most rho^2 / n for the outlier
    d, _ = scan.nearest(v[100:101])
    assert float(d) > 150
    assert float(grad[100].norm()) <= 2 * 5.0 / n * (5.0 / float(d)) + 1e-12  # pulls ever less when far
    assert value - base > 0


def test_corrupt_slot_reconstructed_much_better_than_avs_and_than_ignoring_the_scan():
    syn = make_database(None, 10, 5, corrupt_rate=0.1, seed=2, performance_noise=0.25)
    db = syn.database
    assert db.corrupt.sum() == 5
    avs = valid_region_errors(baselines.avs(db).reshape(syn.truth.shape), syn.truth, syn.valid)["median"]
    cfg = dict(outer_iterations=3, estimate={"validation_folds": 3})
    ignored = valid_region_errors(RMMTrainer(RMMConfig(use_scans=False, **cfg)).fit(db).shapes, syn.truth,
                                  syn.valid)["median"]
    result = RMMTrainer(RMMConfig(**cfg)).fit(db)
    used = valid_region_errors(result.shapes, syn.truth, syn.valid)["median"]
    assert used < 0.5 * avs
    assert used < 0.6 * ignored  # the scans pay for themselves (measured 0.015 against 0.046 mm)
    assert set(result.transforms) == set(db.scans) and all(np.isfinite(list(result.data_energy.values())))
    assert set(result.scan_fits) == set(db.scans)
    assert all(f["subspace"]["inlier_share"] > 0.5 and f["subspace"]["components"] >= 1
               for f in result.scan_fits.values())
    assert torch.equal(result.shapes[db.registered], db.shapes[db.registered])
    # the paper's corrupt branch (E_C + w_D E_D + w_R E_R after the fit) runs when asked for
    refined = RMMTrainer(RMMConfig(scans={"refine": True}, **cfg)).fit(db)
    assert refined.history and "E_D_mean" in refined.history[-1]
    assert not torch.equal(refined.shapes[db.corrupt], result.shapes[db.corrupt])


@pytest.mark.parametrize("method", ["model", "both"])
def test_model_fit_of_the_estimate_reaches_the_scan(method):
    """``scans.fit_method`` "model" fits the multilinear model of the estimate to each scan (from
    the slot's own coefficients, the prior centred there), "both" follows it with the subspace
    fit: the fit lies on the scan (median point-to-plane distance at the scan's 0.3 mm noise),
    beats AVS, and reports what it did. (On these built-in faces it does not beat ignoring the
    scan, which the default subspace fit does: docs/scans.md.)"""
    syn = make_database(None, 10, 5, corrupt_rate=0.1, seed=2, performance_noise=0.25)
    db = syn.database
    avs = valid_region_errors(baselines.avs(db).reshape(syn.truth.shape), syn.truth, syn.valid)["median"]
    result = RMMTrainer(RMMConfig(scans={"fit_method": method}, outer_iterations=3,
                                  estimate={"validation_folds": 3})).fit(db)
    used = valid_region_errors(result.shapes, syn.truth, syn.valid)["median"]
    assert used < 0.5 * avs
    assert set(result.scan_fits) == set(db.scans)
    for report in result.scan_fits.values():
        assert report["model"]["ranks"] == [10, 5] and report["model"]["coverage"] > 0.5
        assert report["model"]["scan_distance_mm"] < 0.4
        assert ("subspace" in report) == (method == "both")
    assert torch.equal(result.shapes[db.registered], db.shapes[db.registered])
    with pytest.raises(ValueError, match="fit_method"):
        RMMTrainer(RMMConfig(scans={"fit_method": "nearest"}))


def test_halrtc_mm_fits_the_scans_surface_and_keeps_the_rest():
    from scipy.spatial import cKDTree

    syn = make_database(None, 8, 4, corrupt_rate=0.1, seed=6, missing_rate=0.05)
    db = syn.database
    plain = baselines.halrtc(db)
    fitted = halrtc_mm(db)
    assert torch.equal(fitted[db.registered], db.shapes[db.registered])
    missing = ~db.registered & ~db.corrupt
    assert missing.any() and torch.equal(fitted[missing], plain[missing])
    for (i, e) in db.scans:
        surface = cKDTree(dense_scan_of(syn.truth[i, e].numpy(), db.faces.numpy(), density=8.0).vertices.numpy())
        valid = syn.valid[(i, e)].numpy()
        d_fit = surface.query(fitted[i, e].numpy()[valid])[0]
        d_plain = surface.query(plain[i, e].numpy()[valid])[0]
        # closer to the scanned surface (by 7-40% here: a 95% model of 8 x 4 faces cannot follow it all the way)
        assert np.median(d_fit) < 0.95 * np.median(d_plain)
    no_landmarks = dataclasses.replace(db, landmark_indices=None)
    with pytest.raises(DataError, match="landmark indices"):
        halrtc_mm(no_landmarks)


def test_scan_without_overlap_warns_and_falls_back(caplog):
    syn = make_database(None, 6, 4, corrupt_rate=0.05, seed=3)
    db = syn.database
    (slot, scan), = db.scans.items()
    far = Scan(scan.vertices[:40] + torch.tensor([0.0, 0.0, 300.0], dtype=torch.float64), None, scan.landmarks,
               scan.name)
    db.scans[slot] = far
    with caplog.at_level(logging.WARNING):
        result = RMMTrainer(RMMConfig(completion="additive", outer_iterations=1)).fit(db)
    assert any("not used" in r.message and scan.name in r.message for r in caplog.records)
    assert slot not in result.transforms
    assert torch.isfinite(result.shapes).all()


def test_rigid_scan_alignment_keeps_unit_scale():
    from rmm_torch import RMMConfig, RMMTrainer
    from rmm_torch.synthetic import make_database

    syn = make_database(None, 6, 4, corrupt_rate=0.1, seed=2)
    rigid = RMMTrainer(RMMConfig(scans={"scale": False}, outer_iterations=1, shape_wise={"lbfgs": {"max_eval": 3}})).fit(syn.database)
    assert rigid.transforms and all(abs(t.s - 1.0) < 1e-12 for t in rigid.transforms.values())


def test_residual_subspace_finds_a_planted_interaction_direction():
    from rmm_torch.scans import residual_subspace
    from rmm_torch.database import FaceDatabase

    g = torch.Generator().manual_seed(4)
    d2, d3, n = 7, 5, 30
    a, b = torch.randn(d2, 1, n, 3, generator=g, dtype=torch.float64), torch.randn(1, d3, n, 3, generator=g, dtype=torch.float64)
    w = torch.randn(n, 3, generator=g, dtype=torch.float64)
    w = w / w.norm()
    u, v = torch.randn(d2, generator=g, dtype=torch.float64), torch.randn(d3, generator=g, dtype=torch.float64)
    shapes = 100 + 10 * a + 10 * b + 3 * u[:, None, None, None] * v[None, :, None, None] * w
    registered = torch.ones(d2, d3, dtype=torch.bool)
    registered[2, 3] = registered[5, 0] = False
    faces = torch.tensor([[0, 1, 2]])
    db = FaceDatabase(torch.where(registered[:, :, None, None], shapes, torch.nan), registered, faces)
    basis, variances = residual_subspace(db)
    assert basis.shape == (1, n, 3)  # additive data plus one interaction direction: nothing else is left
    assert abs(float((basis[0] * w).sum())) > 1 - 1e-9
    additive_only = FaceDatabase(torch.where(registered[:, :, None, None], 100 + 10 * a + 10 * b, torch.nan),
                                 registered, faces)
    assert residual_subspace(additive_only)[0].shape[0] == 0
    # the Lanczos path (large databases) finds the same subspace as the dense eigendecomposition,
    # on noise of full rank: the top 8 of (7 - 1) x (5 - 1) = 24 residual directions
    noisy = FaceDatabase(torch.where(registered[:, :, None, None],
                                     shapes + torch.randn(shapes.shape, generator=g, dtype=torch.float64), torch.nan),
                         registered, faces)
    dense, dense_var = residual_subspace(noisy, 8)
    lanczos, lanczos_var = residual_subspace(noisy, 8, dense_up_to=4)
    assert dense.shape == lanczos.shape == (8, n, 3)
    assert torch.allclose(dense_var, lanczos_var, rtol=1e-9)
    assert torch.allclose(dense, lanczos, atol=1e-8)


def test_subspace_fit_recovers_known_coefficients_and_tangential_position():
    from rmm_torch.scans import fit_subspace

    src = builtin_face_model()
    n = src.mean.shape[0]
    base = torch.from_numpy(src.mean)
    Q, _ = torch.linalg.qr(torch.from_numpy(src.blendshapes[:3]).reshape(3, -1).T)  # 3 orthonormal directions
    basis = Q.T.reshape(3, n, 3)
    c_true = torch.tensor([40.0, -25.0, 30.0], dtype=torch.float64)
    truth = base + torch.einsum("kvc,k->vc", basis, c_true)
    R = torch.from_numpy(_random_rotation(np.random.default_rng(5), 2.0))
    motion = Similarity(1.0, R, torch.tensor([1.0, 2.0, -1.0], dtype=torch.float64))
    scan = PreparedScan(dense_scan_of(truth.numpy(), src.faces, density=6.0, motion=motion))
    start_error = float((base - truth).norm(dim=1).mean())
    fit = fit_subspace(scan, base, basis, torch.full((3,), 50.0 ** 2, dtype=torch.float64), Similarity.identity(),
                       iterations=40)  # ICP-like: linear convergence from a start up to 8 mm off
    error = (fit.shape - truth).norm(dim=1)
    assert start_error > 1.0
    assert float(error.mean()) < 0.04 * start_error  # tangential parts included: the vertices, not only the surface
    assert torch.allclose(fit.coefficients, c_true, atol=0.05 * float(c_true.abs().max()))
    assert fit.inlier_share > 0.95 and fit.sigma < 0.5
    # the prior pulls towards zero: with a tiny prior variance the fit stays at the base
    tight = fit_subspace(scan, base, basis, torch.full((3,), 1e-8, dtype=torch.float64), Similarity.identity(), 5)
    assert float(tight.coefficients.abs().max()) < 1e-3


def test_with_simulated_scan_turns_a_registered_slot_into_a_corrupt_one():
    from rmm_torch.synthetic import with_simulated_scan

    db = make_database(None, 5, 3, missing_rate=0.1, seed=7).database
    i, e = db.registered.nonzero()[0].tolist()
    shape = db.shapes[i, e].clone()
    trial, valid = with_simulated_scan(db, i, e, np.random.default_rng(0))
    assert not trial.registered[i, e] and trial.corrupt[i, e] and (i, e) in trial.scans
    assert torch.isnan(trial.shapes[i, e]).all() and torch.equal(db.shapes[i, e], shape)
    assert valid.dtype == bool and valid.shape == (db.shapes.shape[2],) and valid.mean() > 0.3
    assert db.registered[i, e] and (i, e) not in db.scans  # the input database is untouched
    missing = (~db.registered).nonzero()[0].tolist()
    with pytest.raises(ValueError, match="not registered"):
        with_simulated_scan(db, *missing, np.random.default_rng(0))


def test_without_residual_subspace_the_corrupt_slot_gets_the_shape_wise_pass(caplog):
    """Exactly additive data leave no residual subspace: the subspace fit cannot run, so a slot
    gets the shape-wise pass when that fit is named, and the model fit when the choice is automatic
    (the subspace candidate marked unusable, never chosen)."""
    syn = make_database(None, 6, 4, corrupt_rate=0.1, seed=2, identity_dependence=0.0)  # exactly additive
    cfg = dict(completion="additive", outer_iterations=1, shape_wise={"lbfgs": {"max_eval": 5}})
    with caplog.at_level(logging.WARNING):
        result = RMMTrainer(RMMConfig(scans={"fit_method": "subspace"}, **cfg)).fit(syn.database)
    assert "no residual subspace" in caplog.text
    assert not result.scan_fits and result.history and "E_D_mean" in result.history[0]
    auto = RMMTrainer(RMMConfig(**cfg)).fit(syn.database)
    assert auto.scan_fit_choice["fit_method"] == "both" and "subspace" not in auto.scan_fit_choice["median_mm"]
    assert auto.scan_fit_choice["chosen"] == "both"
    assert all(x is None for x in auto.scan_fit_choice["errors_mm"]["subspace"])
    assert set(auto.scan_fits) == set(syn.database.scans) and all("model" in r for r in auto.scan_fits.values())


def test_surface_fit_brings_a_smooth_normal_offset_onto_the_scan_and_keeps_the_correspondence():
    from rmm_torch.scans import fit_surface, smooth_basis
    from rmm_torch.geometry import vertex_normals

    src = builtin_face_model()
    base = torch.from_numpy(src.mean)
    normals = torch.from_numpy(vertex_normals(src.mean, src.faces))
    centre = base[base[:, 2].argmax()]  # a 2 mm bump along the normals around the nose tip
    width = 0.3 * float((base.max(0).values - base.min(0).values).norm())
    bump = 2.0 * torch.exp(-((base - centre) ** 2).sum(1) / (2 * width ** 2))
    truth = base + bump[:, None] * normals  # the same correspondence as the base: only the normal part differs
    scan = PreparedScan(dense_scan_of(truth.numpy(), src.faces, density=8.0))
    basis = smooth_basis(src.faces, base.shape[0], 60)
    fit = fit_surface(scan, base, torch.from_numpy(src.faces), Similarity.identity(), basis)
    start_error = float((base - truth).norm(dim=1).mean())
    error = (fit.shape - truth).norm(dim=1)
    assert start_error > 0.5
    assert float(error.mean()) < 0.4 * start_error  # vertices, not only the surface (measured 0.32; the border worst)
    assert fit.inlier_share > 0.9 and fit.movement > 0.5 * start_error
    # discrepancy principle: a start that already explains the scan better than its noise stays put
    still = fit_surface(scan, base, torch.from_numpy(src.faces), Similarity.identity(), basis, noise=10.0)
    assert still.movement == 0.0 and torch.allclose(still.shape, base)
    with pytest.raises(ValueError, match="at least 4 vertices"):
        smooth_basis(np.zeros((1, 3), dtype=np.int64), 3)


def test_scan_reports_and_the_frame_of_the_fitted_corrupt_slots():
    syn = make_database(None, 8, 4, corrupt_rate=0.1, seed=3)
    db = syn.database
    cfg = dict(outer_iterations=0, estimate={"validation_folds": 3})

    def RMMConfig(scans=None, **kw):  # one scan fit for all of them (the automatic choice depends on the frame)
        return rmm_torch.RMMConfig(scans={"fit_method": "subspace", **(scans or {})}, **kw)

    scan_frame = RMMTrainer(RMMConfig(scans={"frame": "scan"}, **cfg)).fit(db)
    default = RMMTrainer(RMMConfig(**cfg)).fit(db)  # "auto": each slot by how far its alignment moves it
    for slot, report in scan_frame.scan_fits.items():
        assert report["frame"] == "scan" and report["alignment_motion_mm"] > 1.0  # the simulated scans are moved
        assert default.scan_fits[slot]["frame"] == ("model" if report["alignment_motion_mm"] <= 1.5 else "scan")
        assert 0.5 < report["coverage"] <= 1.0 and report["scan_distance_mm"] < 5.0
        names = report["landmark_residuals_mm"]
        assert len(names) == 13 and all(v is None or v >= 0 for v in names.values())
    # "model": the fitted shape stays where the scan puts it, and the transform is the identity
    model_frame = RMMTrainer(RMMConfig(scans={"frame": "model"}, **cfg)).fit(db)
    for (i, e), report in model_frame.scan_fits.items():
        assert report["frame"] == "model"
        T = model_frame.transforms[(i, e)]
        assert T.s == 1.0 and torch.equal(T.R, torch.eye(3, dtype=torch.float64)) and not T.t.any()
        on_scan = scan_frame.transforms[(i, e)].apply(scan_frame.shapes[i, e])
        assert torch.allclose(model_frame.shapes[i, e], on_scan, atol=1e-9)  # in the scan's coordinates
        assert float((model_frame.shapes[i, e] - syn.truth[i, e]).norm(dim=1).mean()) > 1.0  # which are not the model's
    surfaced = RMMTrainer(RMMConfig(scans={"surface": True}, **cfg)).fit(db)
    assert all("surface" in r and r["surface"]["scan_noise_mm"] > 0 for r in surfaced.scan_fits.values())
    # the built-in face's scans are sparse: the noise rule keeps the surface fit from following
    # their sampling, and without it (a noise of 0) the fit moves
    assert all(r["surface"]["movement_mm"] == 0.0 for r in surfaced.scan_fits.values())
    import rmm_torch.scans.fit as stage

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(stage, "scan_noise", lambda scan: 0.0)
        unruled = RMMTrainer(RMMConfig(scans={"surface": True}, **cfg)).fit(db)
        assert all(r["surface"]["movement_mm"] > 0.05 for r in unruled.scan_fits.values())
        patch.setattr(stage, "SAME_FRAME_MM", 100.0)
        auto = RMMTrainer(RMMConfig(**cfg)).fit(db)
        assert all(r["frame"] == "model" for r in auto.scan_fits.values())


def test_auto_fit_method_is_chosen_by_self_validation_on_the_databases_own_faces():
    """``scans.fit_method: auto`` hides registered shapes, simulates scans of them and keeps the
    candidate that reconstructs them best. On the built-in faces that is the subspace fit (the
    model fit is 10x worse there: docs/scans.md); the run then equals one with that method named, the
    probes are spread over distinct identities, the choice is seeded, and the database's own
    corrupt scans are never read by it."""
    from rmm_torch.scans.stage import ScanSettings
    from rmm_torch.scans.choice import choose_fit_method

    syn = make_database(None, 10, 5, corrupt_rate=0.1, seed=2, performance_noise=0.25)
    db = syn.database
    cfg = dict(outer_iterations=0, estimate={"validation_folds": 3})
    auto = RMMTrainer(RMMConfig(scans={"fit_method": "auto"}, **cfg)).fit(db)
    choice = auto.scan_fit_choice
    assert choice["chosen"] == choice["fit_method"] == "subspace"
    assert set(choice["errors_mm"]) == {"subspace", "both"} and len(choice["probes"]) == 6
    assert len({name.split("_Exp")[0] for name in choice["probes"]}) == 6
    assert all(len(v) == 6 for v in choice["errors_mm"].values())
    assert choice["median_mm"]["subspace"] == min(choice["median_mm"].values())
    assert choice["median_mm"]["subspace"] < 0.1 < choice["median_mm"]["both"]
    named = RMMTrainer(RMMConfig(scans={"fit_method": "subspace"}, **cfg)).fit(db)
    assert named.scan_fit_choice is None
    assert torch.equal(auto.shapes, named.shapes)
    # garbage in the real corrupt scans changes the fits, not the choice
    junk = {slot: Scan(scan.vertices + 40.0 * torch.randn_like(scan.vertices), None, scan.landmarks, scan.name)
            for slot, scan in db.scans.items()}
    settings = ScanSettings(fit_method="auto")
    from rmm_torch.completion import Estimator
    est = Estimator("additive")
    with_junk = choose_fit_method(dataclasses.replace(db, scans=junk), est, settings, 0)
    plain = choose_fit_method(db, est, settings, 0)
    assert with_junk.pop("seconds") > 0 and plain.pop("seconds") > 0
    assert with_junk == plain


def test_model_prior_weight_holds_the_model_fit_at_the_slots_own_coefficients(monkeypatch):
    """MODEL_PRIOR_WEIGHT is the model fit's prior weight: a strong prior (centred at the slot's own
    coefficients) keeps the fit near the estimate, a weak one lets it follow the scan."""
    import rmm_torch.scans.fit as stage

    syn = make_database(None, 10, 5, corrupt_rate=0.1, seed=2, performance_noise=0.25)
    cfg = dict(outer_iterations=0, estimate={"validation_folds": 3})
    moved = {}
    for weight in (0.1, 1e4):
        monkeypatch.setattr(stage, "MODEL_PRIOR_WEIGHT", weight)
        result = RMMTrainer(RMMConfig(scans={"fit_method": "model"}, **cfg)).fit(syn.database)
        moved[weight] = np.mean([r["model"]["movement_mm"] for r in result.scan_fits.values()])
    assert moved[1e4] < 0.5 * moved[0.1]


@needs_sfm
@pytest.mark.slow
def test_harder_surrey_corrupt_slots_reach_seventy_percent_of_ignoring_their_scans():
    """Surrey 30 x 7, harder variant, 10% corrupt (seed 1), the benchmark's cell (docs/scans.md, "Corrupt
    scans"): the corrupt slots' median valid-region error is at most 0.7 x the scan-free
    completion's (#21). With the model fit's prior weight 10 (the default until 2026-12-21) it was
    0.74 x (2.82 against 3.79 mm); at 1, 0.68 x."""
    from rmm_torch.metrics import valid_region_mask, vertex_distances
    from rmm_torch.synthetic import load_sfm

    syn = make_database(load_sfm(SFM), 30, 7, corrupt_rate=0.1, seed=1, performance_noise=0.25, spatial_variation=1.0)
    _, mask = valid_region_mask(syn.valid, 30, 7, syn.truth.shape[2])
    median = {}
    for name, cfg in (("ignored", dict(use_scans=False)), ("default", dict())):
        shapes = RMMTrainer(RMMConfig(seed=1, runtime={"threads": 1}, **cfg)).fit(syn.database).shapes
        median[name] = float(vertex_distances(shapes.reshape(syn.truth.shape), syn.truth)[mask].median())
    assert median["default"] <= 0.7 * median["ignored"], median
