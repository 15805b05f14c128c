"""Fitting a learned model to held-out faces: registered meshes and raw scans (issue: rmm_torch.fitting).

    python scripts/bench_fitting.py --sfm ../shared/data/sfm_face_3448.npz --example ../shared/data/rmm_example

Surrey-model faces (``draw_tensor``: plain, and the harder variant with ``--spatial-variation``):
the model is learned (full rank) on the first ``--train`` identities x 7 expressions and fitted to
the ``--test`` others, every expression.

- **Registered**: the default :func:`fit_registered` against the best bilinear least-squares fit
  the model allows (no prior, 300 joint steps, every start), mean per-vertex error to the truth.
- **Scans**: every ``--scans-every``-th held-out face as a simulated raw scan (``simulate_scan``:
  resampled, occluded by a hand, hair or glasses, 0.3 mm noise, 1% spikes, 3 deg / 3 mm moved,
  landmarks of ``--landmarks`` (default iBUG's 51 inner points) with ``--landmark-noise`` mm
  noise per coordinate). Error on the scan's valid region, in the scan's frame (the fit placed
  by its pose against the truth placed by the simulated motion), for :func:`fit_scan`,
  :func:`fit_scan_nearest` (the plain alternating fit to nearest neighbours) and the registered fit
  of the same faces (default settings, error on the same region); normal / tangential split.
- ``--oracle``: what a point-to-plane data term can say at best. The same valid regions fitted
  with the *true* pairs (each vertex to its own true position along its true normal; no search, no
  pose, no noise, from the registered fit), and with the true landmark positions added as exact
  3D terms (10 x a pair's weight). Error in the model's frame.

The real example (``--example``): the model learned from its 4 x 3 database completed with the
corrupt scan ignored, then fitted to that scan; error on the region the scan covers (its ground
truth recovered as in bench_corrupt_real.py).
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np
import torch

from rmm_torch.io import load_database
from rmm_torch import MultilinearModel, RMMConfig, RMMTrainer
from rmm_torch.fitting import fit_registered, fit_scan, fit_scan_nearest
from rmm_torch.geometry import vertex_normals
from rmm_torch.synthetic import draw_tensor, load_sfm, simulate_scan


def split(d: torch.Tensor, normals: torch.Tensor):
    along = (d * normals).sum(1, keepdim=True)
    return float(d.norm(dim=1).mean()), float(along.abs().mean()), float((d - along * normals).norm(dim=1).mean())


def oracle_point_to_plane(model, start_id, start_exp, truth, normals, valid, landmark_ids=None,
                          landmark_weight=0.0, noise=0.3, rounds=30):
    """The point-to-plane fit with the *true* pairs: each valid vertex paired with its own true
    position and true normal (no correspondence search, no pose, no scan noise), optionally with the
    true landmark positions as 3D terms weighted ``landmark_weight`` x a pair. Alternating exact solves
    of the two modes with the model's Gaussian prior (weight 1, ``noise`` mm), from ``start`` (the
    registered fit). It bounds what any point-to-plane data term can say about the correspondence.
    Returns the shape [n, 3] in the model's frame."""
    mu_id, p_id, mu_exp, p_exp = model.coefficient_distribution()
    dt = truth.dtype
    w_id, w_exp = start_id[None].clone(), start_exp[None].clone()
    rows_n, rows_y = normals, truth[valid]

    def solve(fn, m, precision, mu):
        base = fn(torch.zeros(1, m, dtype=dt))[0]
        cols = fn(torch.eye(m, dtype=dt)) - base  # [m, n, 3]: the shape is linear in one mode
        A = (cols[:, valid] * rows_n).sum(-1).T
        b = ((rows_y - base[valid]) * rows_n).sum(-1)
        if landmark_weight > 0:
            A = torch.cat([A, landmark_weight * cols[:, landmark_ids].reshape(m, -1).T])
            b = torch.cat([b, landmark_weight * (truth - base)[landmark_ids].reshape(-1)])
        return torch.linalg.solve(A.T @ A / noise ** 2 + torch.diag(precision), A.T @ b / noise ** 2 + precision * mu)

    for _ in range(rounds):
        w_id = solve(lambda W: model(W, w_exp.expand(len(W), -1)), w_id.shape[1], p_id, mu_id)[None]
        w_exp = solve(lambda W: model(w_id.expand(len(W), -1), W), w_exp.shape[1], p_exp, mu_exp)[None]
    return model(w_id, w_exp)[0]


def surrey(args, spatial_variation: float) -> None:
    src = load_sfm(args.sfm)
    X = torch.from_numpy(draw_tensor(src, args.train + args.test, 7, seed=args.seed,
                                     spatial_variation=spatial_variation))
    faces = torch.from_numpy(src.faces)
    model = MultilinearModel.from_tensor(X[:args.train], faces, landmark_indices=src.ibug)
    lset = src.ibug.convention(args.landmarks)
    targets = X[args.train:].reshape(-1, *X.shape[2:])
    name = (f"Surrey {args.train}+{args.test} x 7, seed {args.seed}" + (", harder" if spatial_variation else "")
            + f"; {len(lset)} landmarks ({args.landmarks}), {args.landmark_noise} mm noise")
    t0 = time.perf_counter()
    default = fit_registered(model, targets)
    t_reg = (time.perf_counter() - t0) / len(targets)
    best = fit_registered(model, targets, prior_weight=0.0, iterations=300, tolerance=0.0)
    e_def = (default.shapes - targets).norm(dim=-1).mean(1)
    e_best = (best.shapes - targets).norm(dim=-1).mean(1)
    print(f"{name}, model ranks {model.ranks}")
    print(f"  registered: default {float(e_def.mean()):.3f} mm, best least-squares {float(e_best.mean()):.3f} mm, "
          f"ratio {float(e_def.mean() / e_best.mean()):.3f} (worst face {float((e_def / e_best).max()):.3f}); "
          f"{t_reg:.3f} s per face")
    rng = np.random.default_rng(args.seed + 17)
    rows = {"fit_scan": [], "fit_scan, no anchor": [], "nearest": [], "registered": []}
    if args.oracle:
        rows.update({"oracle: true pairs": [], "oracle: + exact landmarks": []})
        landmark_ids = lset.vertex_ids
    times = []
    for k in range(0, len(targets), args.scans_every):
        truth = targets[k]
        scan, valid, motion = simulate_scan(truth.numpy(), src.faces, src.landmark_indices, rng, return_motion=True,
                                            landmark_set=lset, landmark_noise=args.landmark_noise)
        valid = torch.from_numpy(valid)
        placed = motion.apply(truth)
        normals = torch.from_numpy(vertex_normals(placed.numpy(), src.faces))[valid]
        t0 = time.perf_counter()
        fit = fit_scan(model, scan, lset)
        times.append(time.perf_counter() - t0)
        near = fit_scan_nearest(model, scan, lset)
        rows["fit_scan"].append(split((fit.posed()[0] - placed)[valid], normals))
        loose = fit_scan(model, scan, lset, anchor_scale=None, landmark_sigma=2.0)  # before landmark sets
        rows["fit_scan, no anchor"].append(split((loose.posed()[0] - placed)[valid], normals))
        rows["nearest"].append(split((near.posed()[0] - placed)[valid], normals))
        reg = motion.apply(default.shapes[k])
        rows["registered"].append(split((reg - placed)[valid], normals))
        if args.oracle:  # in the model's frame: the true normals of the unmoved face
            true_normals = torch.from_numpy(vertex_normals(truth.numpy(), src.faces))[valid]
            for key, weight in (("oracle: true pairs", 0.0), ("oracle: + exact landmarks", 10.0)):
                shape = oracle_point_to_plane(model, default.w_id[k], default.w_exp[k], truth, true_normals, valid,
                                              landmark_ids, weight)
                rows[key].append(split((shape - truth)[valid], true_normals))
    mean = {k: np.mean(v, axis=0) for k, v in rows.items()}
    for k, (total, n, t) in mean.items():
        print(f"  scans, {k:>26}: {total:.3f} mm (normal {n:.3f}, tangential {t:.3f})")
    reg = mean["registered"][0]
    print(f"  scans: fit_scan / registered {mean['fit_scan'][0] / reg:.2f} (target <= 1.25 + 0.15 mm / registered = "
          f"{1.25 + 0.15 / reg:.2f}); fit_scan vs nearest {100 * (1 - mean['fit_scan'][0] / mean['nearest'][0]):.0f}% "
          f"better (target >= 20%); fit_scan {np.mean(times):.2f} s per scan (median {np.median(times):.2f}), "
          f"{len(times)} scans", flush=True)


def example(args) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_corrupt_real import monotone_map

    db = load_database(args.example)
    (slot, scan), = db.scans.items()
    ignored = RMMTrainer(RMMConfig(use_scans=False)).fit(db)
    ids = monotone_map(scan.vertices.numpy(), ignored.shapes[slot].numpy())
    truth = scan.vertices.to(torch.float64)
    normals = torch.from_numpy(vertex_normals(truth.numpy(), scan.faces.numpy()))
    t0 = time.perf_counter()
    fit = fit_scan(ignored.model, scan)
    seconds = time.perf_counter() - t0
    default = RMMTrainer(RMMConfig()).fit(db).shapes[slot]
    print(f"real example {db.slot_name(*slot)}: model of the 4 x 3 completed with the scan ignored, ranks "
          f"{ignored.model.ranks}; error on the {len(ids)} covered vertices, total (normal, tangential):")
    for label, shape in (("fit_scan (model frame)", fit.shapes[0]), ("fit_scan placed on the scan", fit.posed()[0]),
                         ("scan ignored (completion)", ignored.shapes[slot]), ("trainer default (uses the scan)", default)):
        print(f"  {label:>32}: %.3f (%.2f, %.2f)" % split(shape[ids] - truth, normals))
    rep = fit.report[0]
    print(f"  fit_scan: {seconds:.2f} s, {rep['rounds']} rounds, median distance to the scan "
          f"{rep['scan_distance_mm']:.3f} mm, coverage {rep['coverage']:.3f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sfm", default="../shared/data/sfm_face_3448.npz")
    ap.add_argument("--example", default="../shared/data/rmm_example")
    ap.add_argument("--train", type=int, default=30)
    ap.add_argument("--test", type=int, default=10)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--scans-every", type=int, default=5)
    ap.add_argument("--spatial-variation", type=float, default=1.0, help="the harder variant's amount (0: skip it)")
    ap.add_argument("--landmarks", default="ibug51", choices=("canonical", "ibug51", "ibug68"),
                    help="the scans' landmark set (the canonical 13 before landmark sets)")
    ap.add_argument("--landmark-noise", type=float, default=1.0, help="landmark noise per coordinate (mm)")
    ap.add_argument("--oracle", action="store_true",
                    help="also the point-to-plane fit with the true pairs (and exact landmarks): the data term's bound")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    torch.set_num_threads(2)
    if Path(args.sfm).is_file():
        surrey(args, 0.0)
        if args.spatial_variation > 0:
            surrey(args, args.spatial_variation)
    else:
        print(f"{args.sfm} absent: Surrey-model part skipped")
    if Path(args.example).is_dir():
        example(args)


if __name__ == "__main__":
    main()
