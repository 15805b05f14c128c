"""Landmark sets, their files, and scan fits with them: known points, the leave-one-out noise,
mirrored labels, failed placements, held-out landmarks, rmm-fit."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from rmm_torch import DataError, FitError, LandmarkSet, MultilinearModel, Scan
from rmm_torch.fitting import fit_scan
from rmm_torch.fitting.scan_landmarks import leave_one_out_noise, mirrored
from rmm_torch.geometry import Similarity
from rmm_torch.io.landmarks import read_landmark_set, read_scan_landmarks, write_landmark_set
from rmm_torch.landmarks import CANONICAL_IBUG, IBUG68, LANDMARK_NAMES, ibug_name
from rmm_torch.synthetic import builtin_face_model, draw_tensor, make_database, simulate_scan

from conftest import SFM, needs_sfm


@pytest.fixture(scope="module")
def ibug_model():
    """Built-in faces, 12 identities x 5 expressions; the model (9 identities) carries iBUG-68."""
    src = builtin_face_model()
    X = torch.from_numpy(draw_tensor(src, 12, 5, seed=4))
    model = MultilinearModel.from_tensor(X[:9], torch.from_numpy(src.faces), landmark_indices=src.ibug)
    return src, X, model


def _scan(src, shape, seed=1, noise=1.0, **kw):
    return simulate_scan(shape.numpy(), src.faces, src.landmark_indices, np.random.default_rng(seed), occluder="none",
                         landmark_set=src.ibug, landmark_noise=noise, return_motion=True, **kw)


def test_a_landmark_set_places_vertex_and_triangle_points_by_their_weights():
    x = torch.tensor([[0.0, 0, 0], [4, 0, 0], [0, 8, 0], [1, 1, 1]], dtype=torch.float64)
    lset = LandmarkSet(["a", "b"], [[0, 1, 2], [3, 3, 3]], [[0.5, 0.25, 0.25], [1, 0, 0]])
    assert torch.allclose(lset.positions(x), torch.tensor([[1.0, 2, 0], [1, 1, 1]], dtype=torch.float64))
    assert torch.allclose(lset.positions(x[None].expand(3, -1, -1)), lset.positions(x)[None].expand(3, -1, -1))
    assert not lset.is_vertices and lset.vertex_ids.tolist() == [0, 3]
    assert lset.subset(["b", "a"]).names == ("b", "a")
    assert LandmarkSet.from_vertices(range(13)).names == LANDMARK_NAMES


@pytest.mark.parametrize("args, message", [
    ((["a", "a"], [0, 1]), "duplicate names"),
    ((["a"], [[0, 1, 2]], [[0.5, 0.6, 0.0]]), "sum to 1"),
    ((["a", "b"], [0]), "2 names for 1 points"),
])
def test_a_bad_landmark_set_is_named(args, message):
    with pytest.raises(DataError, match=message):
        LandmarkSet(*args)


def test_the_ibug_conventions_name_their_points_and_mirror_partners(ibug_model):
    src, _, _ = ibug_model
    mirror = src.ibug.mirror_index()
    assert torch.equal(mirror[mirror], torch.arange(68))  # an involution
    pairs = {(ibug_name(a + 1), ibug_name(int(b) + 1)) for a, b in enumerate(mirror.tolist())}
    assert ("ibug37", "ibug46") in pairs and ("ibug01", "ibug17") in pairs and ("ibug09", "ibug09") in pairs
    # the built-in face is symmetric: each point's partner is its reflection in x = 0 (the grid's resolution)
    P = src.ibug.positions(torch.from_numpy(src.mean))
    assert float((P[mirror] - P * torch.tensor([-1.0, 1, 1])).norm(dim=1).max()) < 1.0
    # the canonical 13 read from iBUG points: the canonical vertices (within the grid spacing)
    canonical = src.ibug.convention("canonical")
    assert canonical.names == LANDMARK_NAMES and len(src.ibug.convention("ibug51")) == 51
    assert float((canonical.positions(torch.from_numpy(src.mean)) - torch.from_numpy(src.mean[src.landmark_indices]))
                 .norm(dim=1).max()) < 5.0
    assert CANONICAL_IBUG["Outer left eye corner"] == 37 and float(P[36, 0]) < 0  # left: the smaller x
    with pytest.raises(DataError, match="unknown landmark convention 'ibug99'"):
        src.ibug.convention("ibug99")
    with pytest.raises(DataError, match="has no point Outer left eye corner.*13 of 13 absent"):
        LandmarkSet.from_vertices([1, 2], ["a", "b"]).convention("canonical")


@needs_sfm
def test_the_surrey_template_carries_ibug68():
    from rmm_torch.synthetic import load_sfm

    src = load_sfm(SFM)
    assert src.ibug.names == IBUG68 and src.ibug.is_vertices
    assert torch.equal(src.ibug.convention("canonical").vertex_ids, torch.from_numpy(src.landmark_indices))


def test_leave_one_out_residuals_are_those_of_refitting_without_each_landmark():
    """The hat-matrix identity against brute force on a linear problem with a prior."""
    g = torch.Generator().manual_seed(0)
    l, P, sigma = 9, 5, 1.5
    J = torch.randn(l, 3, P, generator=g, dtype=torch.float64)
    y = torch.randn(l, 3, generator=g, dtype=torch.float64) * 2
    prior = torch.rand(P, generator=g, dtype=torch.float64) + 0.1
    rows = J.reshape(-1, P)

    def solve(keep):
        Jk, yk = J[keep].reshape(-1, P), y[keep].reshape(-1)
        return torch.linalg.solve(Jk.T @ Jk / sigma ** 2 + torch.diag(prior), Jk.T @ yk / sigma ** 2)

    full = solve(torch.ones(l, dtype=torch.bool))
    r = (rows @ full).reshape(l, 3) - y
    _, loo = leave_one_out_noise(J, r, sigma, prior)
    for k in range(l):
        keep = torch.ones(l, dtype=torch.bool)
        keep[k] = False
        brute = float(((J[k] @ solve(keep)) - y[k]).norm())
        assert abs(float(loo[k]) - brute) < 1e-6 * max(1.0, brute)


def test_the_landmark_noise_is_estimated_from_the_landmarks(ibug_model):
    """Training faces (the model represents them): the estimate follows the true noise."""
    src, X, model = ibug_model
    for noise in (0.5, 3.0):
        scan, _, _ = _scan(src, X[2, 1], noise=noise)
        fit = fit_scan(model, scan, "ibug68")
        assert noise / 1.6 < fit.report[0]["landmark_sigma_mm"] < noise * 1.6
    fixed = fit_scan(model, scan, "ibug68", landmark_sigma=1.0)
    assert fixed.report[0]["landmark_sigma_mm"] == 1.0


def test_a_scan_fit_with_ibug_landmarks_reports_each_landmark_and_the_held_out_ones(ibug_model):
    src, X, model = ibug_model
    scan, valid, motion = _scan(src, X[3, 2], noise=1.0)
    held = ["ibug31", "ibug49", "ibug20"]
    fit = fit_scan(model, scan, "ibug68", hold_out=held)
    rep = fit.report[0]
    assert set(rep["held_out_errors_mm"]) == set(held) and len(rep["landmark_residuals_mm"]) == 65
    truth = motion.apply(X[3, 2])
    true_held = src.ibug.subset(held).positions(truth)
    # the held-out errors are against the scan's (noisy) landmarks; the fit puts the points near the truth
    assert float((src.ibug.subset(held).positions(fit.posed()[0]) - true_held).norm(dim=1).max()) < 2.5
    assert float((fit.posed()[0] - truth).norm(dim=1).mean()) < 1.0
    assert rep["normal_agreement"] > 0.9
    # the 13 canonical points of the same scan, picked by name from the model's iBUG set
    rows = [IBUG68.index(ibug_name(CANONICAL_IBUG[n])) for n in LANDMARK_NAMES]
    canonical = fit_scan(model, Scan(scan.vertices, None, scan.landmarks[rows], "c"))
    assert float((canonical.posed()[0] - truth).norm(dim=1).mean()) < 1.0
    assert set(canonical.report[0]["landmark_residuals_mm"]) == set(LANDMARK_NAMES)


def test_mirrored_labels_stop_the_fit_and_correct_ones_never_do(ibug_model):
    src, X, model = ibug_model
    for (i, e), seed in (((2, 1), 1), ((10, 3), 2), ((4, 0), 3)):
        scan, _, _ = _scan(src, X[i, e], seed=seed, noise=2.0, landmark_missing=0.1)
        for convention, rows in (("ibug68", slice(None)), ("ibug51", slice(17, None))):
            lmk = scan.landmarks[rows]
            lset = src.ibug.convention(convention)
            fit_scan(model, Scan(scan.vertices, None, lmk, "ok"), convention)  # correct: no error
            swapped = mirrored(Scan(scan.vertices, None, lmk, "swapped"), lset)
            with pytest.raises(DataError, match="swapped: the landmarks look mirrored .*--mirror-landmarks"):
                fit_scan(model, swapped, convention)
            undone = fit_scan(model, swapped, convention, mirror_landmarks=True)
            assert undone.report[0]["normal_agreement"] > 0.9


def test_a_flipped_placement_ends_in_an_error(ibug_model):
    src, X, model = ibug_model
    scan, _, motion = _scan(src, X[3, 2])
    centre = X[3, 2].mean(0)
    flip = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64))
    c = motion.apply(centre[None])[0]
    turned = Similarity(1.0, motion.R @ flip, c - motion.R @ flip @ centre)
    with pytest.raises(FitError, match="the fit failed: only .*% of its normals"):
        fit_scan(model, Scan(scan.vertices, None, None, "bare"), transform=turned)
    with pytest.raises(DataError, match="the given transform puts the model's landmarks"):
        fit_scan(model, scan, "ibug68", transform=turned)
    assert fit_scan(model, scan, "ibug68", transform=motion).report[0]["normal_agreement"] > 0.9


def test_landmark_files_read_by_name_by_order_and_as_arrays(tmp_path, ibug_model):
    src, _, _ = ibug_model
    pts = np.arange(12.0).reshape(4, 3)
    pts[2] = np.nan
    np.save(tmp_path / "l.npy", pts)
    got, names = read_scan_landmarks(tmp_path / "l.npy")
    assert names is None and np.allclose(got[[0, 1, 3]], pts[[0, 1, 3]]) and np.isnan(got[2]).all()
    (tmp_path / "named.txt").write_text("# a detector's output\nNose tip 1 2 3\nibug37 4 5 6\n")
    got, names = read_scan_landmarks(tmp_path / "named.txt")
    assert names == ("Nose tip", "ibug37") and np.allclose(got, [[1, 2, 3], [4, 5, 6]])
    (tmp_path / "plain.txt").write_text("1 2 3\nnan nan nan\n")
    assert np.isnan(read_scan_landmarks(tmp_path / "plain.txt")[0][1]).all()
    lset = src.ibug
    write_landmark_set(lset, tmp_path / "set.txt")
    back = read_landmark_set(tmp_path / "set.txt", 576)
    assert back.names == lset.names and torch.equal(back.triangles, lset.triangles)
    assert torch.allclose(back.barycentric, lset.barycentric)
    (tmp_path / "ids.txt").write_text(" ".join(map(str, range(13))))
    assert read_landmark_set(tmp_path / "ids.txt").names == LANDMARK_NAMES


@pytest.mark.parametrize("name, text, message", [
    ("a.txt", "1 2\n", "a.txt:1: a landmark line is"),
    ("b.txt", "x 1 2 q\n", "b.txt:1: coordinates must be numbers"),
    ("c.txt", "a 1 2 3\n4 5 6\n", "every line must be named"),
    ("d.txt", "a 1 2 3\na 4 5 6\n", "landmark a is given twice"),
    ("e.txt", "1 nan 3\n", "row 0 is partly NaN"),
    ("f.txt", "", "f.txt: no landmarks"),
])
def test_a_bad_landmark_file_is_named(tmp_path, name, text, message):
    (tmp_path / name).write_text(text)
    with pytest.raises(DataError, match=message):
        read_scan_landmarks(tmp_path / name)


def test_a_bad_landmark_set_file_is_named(tmp_path):
    (tmp_path / "s.txt").write_text("a 1\nb\n")
    with pytest.raises(DataError, match="s.txt:2: a point is 'name vertex'"):
        read_landmark_set(tmp_path / "s.txt")
    (tmp_path / "t.txt").write_text("a 5000\n")
    with pytest.raises(DataError, match="t.txt: a vertex id is outside"):
        read_landmark_set(tmp_path / "t.txt", 576)
    (tmp_path / "u.txt").write_text("a 1\nb 2\n")
    with pytest.raises(DataError, match="3 landmarks but the landmark set has 2 points"):
        np.save(tmp_path / "three.npy", np.zeros((3, 3)))
        read_scan_landmarks(tmp_path / "three.npy", read_landmark_set(tmp_path / "u.txt"))
    (tmp_path / "named.txt").write_text("c 1 2 3\n")
    with pytest.raises(DataError, match="landmark c is not in the landmark set"):
        read_scan_landmarks(tmp_path / "named.txt", read_landmark_set(tmp_path / "u.txt"))


def test_models_and_databases_keep_their_landmark_sets(tmp_path, ibug_model):
    from rmm_torch.io import load_npz, save_npz

    src, X, model = ibug_model
    model.save(tmp_path / "m.npz")
    back = MultilinearModel.load(tmp_path / "m.npz")
    assert back.landmark_set.names == IBUG68 and torch.equal(back.landmark_set.triangles, src.ibug.triangles)
    old = {k: v for k, v in np.load(tmp_path / "m.npz").items() if not k.startswith("landmark_")}
    old["landmark_indices"] = src.landmark_indices
    np.savez(tmp_path / "old.npz", **old)  # a model file from before landmark sets: ids only
    assert MultilinearModel.load(tmp_path / "old.npz").landmark_set.names == LANDMARK_NAMES
    db = make_database(identities=4, expressions=3).database
    assert db.landmark_set.names == LANDMARK_NAMES + IBUG68  # the scans' 13, then the template's iBUG points
    save_npz(db, tmp_path / "db.npz")
    assert load_npz(tmp_path / "db.npz").landmarks.names == IBUG68
    # the scans' landmarks as a named set of vertices
    eyes = LandmarkSet.from_vertices([5, 9, 40], ["eye a", "eye b", "chin"])
    named = dataclasses.replace(db, landmark_indices=eyes, landmarks=None, scans={})
    assert named.landmark_set.names == ("eye a", "eye b", "chin") and named.landmark_indices.tolist() == [5, 9, 40]
    save_npz(named, tmp_path / "named.npz")
    assert load_npz(tmp_path / "named.npz").landmark_set.names == ("eye a", "eye b", "chin")
    with pytest.raises(DataError, match="the scans' landmarks must be template vertices"):
        dataclasses.replace(db, landmark_indices=src.ibug, scans={})


def test_rmm_fit_takes_ibug_landmarks_holds_some_out_and_stops_on_mirrored_ones(tmp_path, ibug_model, capsys):
    from rmm_torch.cli.fit import main
    from rmm_torch.io.mesh import write_mesh

    src, X, model = ibug_model
    model.save(tmp_path / "model.npz")
    scan, _, _ = _scan(src, X[3, 2])
    write_mesh(tmp_path / "scan.off", scan.vertices.numpy(), np.zeros((0, 3), np.int64))
    np.save(tmp_path / "lmk.npy", scan.landmarks.numpy())
    np.save(tmp_path / "swapped.npy", mirrored(scan, src.ibug).landmarks.numpy())
    dtype = torch.get_default_dtype()
    try:
        main([str(tmp_path / "model.npz"), str(tmp_path / "scan.off"), "--landmark-set", "ibug68", "--landmarks",
              str(tmp_path / "lmk.npy"), "--hold-out", "ibug31, ibug52", "--out", str(tmp_path / "fit")])
        out = json.loads((tmp_path / "fit" / "fit.json").read_text())
        assert set(out["held_out_errors_mm"]) == {"ibug31", "ibug52"} and out["normal_agreement"] > 0.9
        assert "held-out landmarks: mean error" in capsys.readouterr().out
        T = fit_scan(model, scan, "ibug68").transform(0)
        flip = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64))
        c = T.apply(X[3, 2].mean(0)[None])[0]
        turned = {"scale": 1.0, "rotation": (T.R @ flip).tolist(), "translation": (c - T.R @ flip @ X[3, 2].mean(0)).tolist()}
        (tmp_path / "turned.json").write_text(json.dumps(turned))
        lmk = ("--landmark-set", "ibug68", "--landmarks")
        for extra, message in (((*lmk, tmp_path / "swapped.npy"), "the landmarks look mirrored"),
                               ((*lmk, tmp_path / "lmk.npy", "--transform", tmp_path / "absent.json"),
                                "absent.json: transform file does not"),
                               ((*lmk, tmp_path / "lmk.npy", "--transform", tmp_path / "turned.json"),
                                "the given transform puts the model's landmarks"),
                               (("--transform", tmp_path / "turned.json"), "the fit failed: only")):
            with pytest.raises(SystemExit) as exit_info:
                main([str(a) for a in (tmp_path / "model.npz", tmp_path / "scan.off", *extra, "--out", tmp_path / "bad")])
            err = capsys.readouterr().err
            assert exit_info.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, err
            assert not (tmp_path / "bad").exists()
        main([str(tmp_path / "model.npz"), str(tmp_path / "scan.off"), "--landmark-set", "ibug68", "--landmarks",
              str(tmp_path / "swapped.npy"), "--mirror-landmarks", "--transform", str(tmp_path / "fit" / "fit.json"),
              "--out", str(tmp_path / "undone")])
        assert json.loads((tmp_path / "undone" / "fit.json").read_text())["normal_agreement"] > 0.9
    finally:
        torch.set_default_dtype(dtype)
