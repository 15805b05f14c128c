"""Fitting raw scans with the field's landmark sets: held-out landmarks, the surface, landmark
residuals, mirrored labels and failed placements (docs/fitting.md, "Landmarks").

    python scripts/bench_scan_landmarks.py --sfm ../shared/data/sfm_face_3448.npz

Surrey-model faces, plain and the harder variant: the model is learned (full rank) on ``--train``
identities x 7 expressions and fitted to every ``--scans-every``-th face of the ``--test`` others,
each a simulated raw scan (``simulate_scan``: resampled, occluded, 0.3 mm noise, spikes, 3 deg /
3 mm moved) whose landmarks come from a detector: ``--landmark-noise`` mm mean 3-D distance
(Gaussian per coordinate), ``--landmark-missing`` of them absent. For each landmark set (the
canonical 13, iBUG's 51 inner points, all 68) a seeded quarter of each scan's present landmarks is
held out of the fit and measured against its true position on the scan:

- ``fit_scan``: today's default; ``no anchor``: without the tangential anchor and with the fixed
  2 mm landmark noise (the fit before landmark sets); ``landmark-only``: the landmark-only start
  (no scan data, ``iterations=0``); ``mean face``: the mean face rigidly aligned on the used landmarks.
- surface: the median point-to-plane distance over accepted pairs (``scan_distance_mm``);
  landmark residuals: the used landmarks' mean distance to their (noisy) positions, over the noise;
  vertex error: mean per-vertex error to the truth on the scan's valid region.
- mirrored labels (left and right exchanged: every scan, every set) must end in the one-line
  error; a flipped placement (the true pose turned 180 deg about the vertical axis, given as
  ``transform``) in :class:`rmm_torch.errors.FitError`.
"""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np
import torch

from rmm_torch import MultilinearModel, Scan
from rmm_torch.errors import DataError
from rmm_torch.fitting import fit_registered, fit_scan
from rmm_torch.fitting.scan_landmarks import mirrored
from rmm_torch.geometry import Similarity, fit_similarity
from rmm_torch.synthetic import draw_tensor, load_sfm, simulate_scan

SETS = ("canonical", "ibug51", "ibug68")
# mean |n| of 3-D Gaussian noise with sigma 1 per coordinate: sqrt(8 / pi)
_MEAN_DISTANCE = float(np.sqrt(8 / np.pi))


def _turned(motion: Similarity, centre: torch.Tensor) -> Similarity:
    """The placement ``motion`` turned 180 degrees about the vertical axis through ``centre``."""
    flip = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64))
    c = motion.apply(centre[None])[0]
    R = motion.R @ flip
    return Similarity(motion.s, R, c - motion.s * R @ centre)


def generator(args, spatial_variation: float) -> dict:
    src = load_sfm(args.sfm)
    X = torch.from_numpy(draw_tensor(src, args.train + args.test, 7, seed=args.seed,
                                     spatial_variation=spatial_variation))
    faces = torch.from_numpy(src.faces)
    model = MultilinearModel.from_tensor(X[:args.train], faces, landmark_indices=src.ibug)
    mean_face = model(*[t[None] for t in model.coefficient_distribution()[0::2]])[0].to(torch.float64)
    targets = X[args.train:].reshape(-1, *X.shape[2:])
    label = "harder" if spatial_variation else "plain"
    sigma = args.landmark_noise / _MEAN_DISTANCE
    rows = {}
    for set_name in SETS:
        lset = model.landmark_set.convention(set_name)
        rng = np.random.default_rng(args.seed + 17)
        out = {k: [] for k in ("fit_scan", "no anchor", "landmark-only", "mean face", "surface", "surface old",
                                "residual ratio", "vertex", "vertex old", "seconds", "worse than landmark-only",
                                "agreement", "excess", "residual bound")}
        out.update(mirror_caught=0, mirror_total=0, flip_caught=0, flip_total=0, false_errors=0, scans=0)
        for k in range(0, len(targets), args.scans_every):
            truth = targets[k]
            scan, valid, motion = simulate_scan(truth.numpy(), src.faces, src.landmark_indices, rng,
                                                landmark_noise=sigma, landmark_missing=args.landmark_missing,
                                                landmark_set=lset, return_motion=True)
            present = [nm for nm, ok in zip(lset.names, torch.isfinite(scan.landmarks).all(1).tolist()) if ok]
            held = [present[j] for j in rng.permutation(len(present))[:max(3, len(present) // 4)]]
            true_held = motion.apply(lset.subset(held).positions(truth))
            placed = motion.apply(truth)
            try:
                t0 = time.perf_counter()
                fit = fit_scan(model, scan, lset, hold_out=held)
                out["seconds"].append(time.perf_counter() - t0)
                old = fit_scan(model, scan, lset, hold_out=held, anchor_scale=None, landmark_sigma=2.0)
                lm_only = fit_scan(model, scan, lset, hold_out=held, iterations=0)
            except DataError as exc:
                out["false_errors"] += 1
                print(f"    {set_name} scan {k}: correct labels stopped: {exc}")
                continue
            held_err = lambda f: float((lset.subset(held).positions(f.posed()[0]) - true_held).norm(dim=1).mean())
            used = [nm for nm in present if nm not in held]
            T = fit_similarity(lset.subset(used).positions(mean_face),
                               scan.landmarks[[lset.names.index(nm) for nm in used]], scale=False)
            mean_err = float((T.apply(lset.subset(held).positions(mean_face)) - true_held).norm(dim=1).mean())
            out["fit_scan"].append(held_err(fit))
            out["no anchor"].append(held_err(old))
            out["landmark-only"].append(held_err(lm_only))
            out["mean face"].append(mean_err)
            out["worse than landmark-only"].append(held_err(fit) > held_err(lm_only))
            out["excess"].append(held_err(fit) - held_err(lm_only))
            out["surface"].append(fit.report[0]["scan_distance_mm"])
            out["surface old"].append(old.report[0]["scan_distance_mm"])
            res = [v for v in fit.report[0]["landmark_residuals_mm"].values() if v is not None]
            out["residual ratio"].append(float(np.mean(res)) / args.landmark_noise)
            # the bound: the best fit the model allows (registered, to the true face) placed by the true
            # motion, its used landmarks against the scan's
            best = motion.apply(fit_registered(model, truth[None]).shapes[0])
            rows_used = [lset.names.index(nm) for nm in used]
            best_res = (lset.subset(used).positions(best) - scan.landmarks[rows_used]).norm(dim=1)
            out["residual bound"].append(float(best_res.mean()) / args.landmark_noise)
            v = torch.from_numpy(valid)
            out["vertex"].append(float((fit.posed()[0] - placed).norm(dim=1)[v].mean()))
            out["vertex old"].append(float((old.posed()[0] - placed).norm(dim=1)[v].mean()))
            out["scans"] += 1
            out["mirror_total"] += 1
            try:
                wrong = fit_scan(model, mirrored(scan, lset), lset)
                print(f"    {set_name} scan {k}: mirrored labels not stopped ({len(used)} landmarks used, vertex error "
                      f"{float((wrong.posed()[0] - placed).norm(dim=1)[v].mean()):.1f} mm)")
            except DataError as exc:
                out["mirror_caught"] += "mirrored" in str(exc)
                if "mirrored" not in str(exc):
                    print(f"    {set_name} scan {k}: mirrored labels stopped by another error: {exc}")
            out["agreement"].append(fit.report[0]["normal_agreement"])
            turned = _turned(motion, truth.mean(0))
            for with_landmarks in (True, False):
                out["flip_total"] += 1
                try:
                    fit_scan(model, scan if with_landmarks else Scan(scan.vertices, None, None, scan.name),
                             lset if with_landmarks else None, transform=turned)
                except DataError:  # FitError is one: the placement failed; a DataError: the transform refused
                    out["flip_caught"] += 1
        rows[set_name] = out
        _print(label, set_name, out)
    return rows


def _print(label: str, set_name: str, out: dict) -> None:
    m = {k: float(np.mean(v)) for k, v in out.items() if isinstance(v, list) and v}
    print(f"  {label}, {set_name}: {out['scans']} scans; held-out landmark error (mm): fit_scan {m['fit_scan']:.2f}, "
          f"no anchor {m['no anchor']:.2f}, landmark-only {m['landmark-only']:.2f}, mean face {m['mean face']:.2f} "
          f"(fit / mean face {m['fit_scan'] / m['mean face']:.2f}, target <= 0.8; fit worse than landmark-only on "
          f"{int(sum(out['worse than landmark-only']))} scans, by at most {max(0.0, max(out['excess'])):.2f} mm)")
    print(f"    surface median {m['surface']:.3f} mm against {m['surface old']:.3f} without the anchor "
          f"({100 * (m['surface'] / m['surface old'] - 1):+.1f}%, target within 10%); landmark residual / noise "
          f"{m['residual ratio']:.2f} (target <= 1.5; the best registered fit's {m['residual bound']:.2f}); vertex error {m['vertex']:.3f} mm against {m['vertex old']:.3f}; "
          f"{m['seconds']:.2f} s per fit (target <= 3)")
    print(f"    mirrored labels stopped {out['mirror_caught']} of {out['mirror_total']}; flipped placement (with and "
          f"without landmarks) stopped {out['flip_caught']} of {out['flip_total']}; correct labels stopped "
          f"{out['false_errors']}; normal agreement of the fits at least {min(out['agreement']):.2f}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sfm", default="../shared/data/sfm_face_3448.npz")
    ap.add_argument("--train", type=int, default=30)
    ap.add_argument("--test", type=int, default=10)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--scans-every", type=int, default=5)
    ap.add_argument("--landmark-noise", type=float, default=2.5, help="mean 3-D landmark error (mm)")
    ap.add_argument("--landmark-missing", type=float, default=0.1, help="share of landmarks absent")
    ap.add_argument("--spatial-variation", type=float, default=1.0, help="the harder variant's amount (0: skip it)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    torch.set_num_threads(2)
    if not Path(args.sfm).is_file():
        print(f"{args.sfm} absent: nothing to measure")
        return
    print(f"Surrey {args.train}+{args.test} x 7, seed {args.seed}; landmarks {args.landmark_noise} mm, "
          f"{100 * args.landmark_missing:.0f}% missing; every {args.scans_every}th held-out face a scan")
    generator(args, 0.0)
    if args.spatial_variation > 0:
        generator(args, args.spatial_variation)


if __name__ == "__main__":
    main()
