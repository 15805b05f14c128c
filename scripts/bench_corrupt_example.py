"""Corrupt-scan self-validation on real faces: the original tool's example database.

    python scripts/bench_corrupt_example.py --root ../shared/data/rmm_example

Each registered shape in turn becomes a corrupt slot whose scan is simulated from its own shape
(rmm_torch.synthetic.with_simulated_scan: resampled, occluded, noisy, spiked, moved; the example's
real missing shapes and real corrupt scan stay as they are), and is reconstructed by each method.
Prints, per shape and as the median over shapes, the median valid-region error (mm) and its parts
along the true surface normal and along the surface (tangential: the correspondence), as
"total (n normal, t tangential)". ``--in-model-frame`` simulates scans that are already in the
database's frame (no motion), as the example's real scan is. Methods:

    ignored    RMMConfig(use_scans=False): the slot completed as if missing
    default    RMMConfig(): alignment, ICP, the scan fit chosen by self-validation on the other
               registered shapes (scans.fit_method "auto"); the frame judged per scan ("auto")
    subspace   RMMConfig(scans={"fit_method": "subspace"}): the subspace fit alone
    scan_frame RMMConfig(scans={"frame": "scan"}): the same, always mapped back by the transform
    surface    RMMConfig(scans={"surface": True}): the default plus the surface fit
    halrtc_mm  rmm_torch.baselines.halrtc_mm (paper section 5.2)
    model_fit  RMMConfig(scans={"fit_method": "model"}): the trainer's scan stage fitting the model of
               the estimate (from the slot's own coefficients)
    fit_scan   rmm_torch.fitting.fit_scan of the model learned from the completion with the scan
               ignored (the slot held out), its shape in the model's frame
    rmm        RMMConfig.paper(outer_iterations=--iterations)

Bounds, not methods (they use the truth), each in the model of the completion with the scan
ignored (``RMMConfig(use_scans=False)``; the model the default's model fit starts from):

    oracle_registered  the registered fit of the true shape on the valid region (all 3 coordinates)
    oracle_pairs       the point-to-plane fit with the true pairs: each valid vertex to its own true
                       position along its true normal (bench_fitting.oracle_point_to_plane)
    oracle_landmarks   the same plus the true landmark positions, exact, 10 x a pair's weight
    oracle_placement   the true shape itself, placed where the completion puts it (the rigid
                       transform from the true shape to the completion, all vertices): a moved scan
                       says nothing about where in the database's frame the face sits, so this is
                       the error of a perfect shape fit whose placement is predicted from the others

``--whole-face`` also prints each method's median error over all vertices (the scan's holes and
occluded parts included) after the valid-region figures.
"""
from __future__ import annotations

import argparse
import logging

import numpy as np
import torch

from rmm_torch.io import load_database
from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.scans.baseline import halrtc_mm
from rmm_torch.geometry import vertex_normals
from rmm_torch.synthetic import with_simulated_scan

from bench_corrupt import override_config

METHODS = ("ignored", "default", "subspace", "scan_frame", "surface", "halrtc_mm", "rmm", "fit_scan", "model_fit", "both")
ORACLES = ("oracle_registered", "oracle_pairs", "oracle_landmarks", "oracle_placement")


def oracle(name, completion, i, e, truth, normals, valid):
    """A bound (module docstring): [n, 3] in the model's frame, from the true shape and
    ``completion``, the trial database's result with the scan ignored."""
    from bench_fitting import oracle_point_to_plane
    from rmm_torch.fitting import fit_registered
    from rmm_torch.geometry import fit_similarity

    if name == "oracle_placement":
        estimate = completion.shapes[i, e].to(truth.dtype)
        return fit_similarity(truth, estimate, scale=False).apply(truth)
    model = completion.model
    v = torch.from_numpy(valid)
    truth = truth.to(model.core.dtype)
    registered = fit_registered(model, truth[None], mask=v[None].to(truth.dtype))
    if name == "oracle_registered":
        return registered.shapes[0]
    weight = 10.0 if name == "oracle_landmarks" else 0.0
    return oracle_point_to_plane(model, registered.w_id[0], registered.w_exp[0], truth, normals[v], v,
                                 model.landmark_indices, weight)


def reconstruct(name, db, i, e, iterations):
    overridden = override_config(name)  # default:rho=8 -> the default with those scan settings
    if overridden is not None:
        return RMMTrainer(overridden).fit(db).shapes[i, e]
    if name == "halrtc_mm":
        return halrtc_mm(db)[i, e]
    if name == "fit_scan":
        from rmm_torch.fitting import fit_scan

        return fit_scan(RMMTrainer(RMMConfig(use_scans=False)).fit(db).model, db.scans[(i, e)]).shapes[0]
    if name == "ignored":
        cfg = RMMConfig(use_scans=False)
    elif name == "scan_frame":
        cfg = RMMConfig(scans={"frame": "scan"})
    elif name == "surface":
        cfg = RMMConfig(scans={"surface": True})
    elif name == "default":
        cfg = RMMConfig()
    elif name == "subspace":
        cfg = RMMConfig(scans={"fit_method": "subspace"})
    elif name == "both":
        cfg = RMMConfig(scans={"fit_method": "both"})
    elif name == "model_fit":
        cfg = RMMConfig(scans={"fit_method": "model"})
    elif name == "rmm":
        cfg = RMMConfig.paper(outer_iterations=iterations)
    else:
        raise ValueError(f"unknown method '{name}'")
    return RMMTrainer(cfg).fit(db).shapes[i, e]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default="../shared/data/rmm_example")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--iterations", type=int, default=3, help="outer iterations of the paper's shape-wise pass")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--in-model-frame", action="store_true", help="simulated scans not moved")
    ap.add_argument("--whole-face", action="store_true", help="also the median error over all vertices")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    db = load_database(args.root)
    methods = args.methods.split(",")
    rng = np.random.default_rng(args.seed)
    rows, wholes = [], []
    motion = dict(rotation_deg=0.0, translation=0.0) if args.in_model_frame else {}
    print(f"{'slot':>14} " + " ".join(f"{m[-22:]:>22}" for m in methods), flush=True)
    for i, e in db.registered.nonzero().tolist():
        truth = db.shapes[i, e]
        normals = torch.from_numpy(vertex_normals(truth.numpy(), db.faces.numpy()))
        trial, valid = with_simulated_scan(db, i, e, rng, **motion)
        row, whole = {}, {}
        completion = (RMMTrainer(RMMConfig(use_scans=False)).fit(trial)
                      if any(m in ORACLES for m in methods) else None)  # once for all the oracles
        for m in methods:
            shape = (oracle(m, completion, i, e, truth, normals, valid) if m in ORACLES
                     else reconstruct(m, trial, i, e, args.iterations))
            row[m] = error_parts(shape, truth, normals, valid)
            whole[m] = error_parts(shape, truth, normals, np.ones_like(valid))
        rows.append(row)
        wholes.append(whole)
        print(f"{db.slot_name(i, e):>14} " + " ".join(f"{fmt(row[m]):>22}" for m in methods), flush=True)
    print(f"{'median':>14} " + " ".join(f"{fmt(np.median([r[m] for r in rows], axis=0)):>22}" for m in methods))
    if args.whole_face:
        print(f"{'whole face':>14} " + " ".join(f"{fmt(np.median([r[m] for r in wholes], axis=0)):>22}" for m in methods))
        better = {m: sum(w[m][0] <= w["ignored"][0] for w in wholes) for m in methods} if "ignored" in methods else {}
        if better:
            print(f"{'<= ignored':>14} " + " ".join(f"{f'{better[m]} of {len(wholes)}':>22}" for m in methods))


def error_parts(estimate, truth, normals, valid):
    """(total, normal, tangential) medians over the valid vertices (mm)."""
    d = estimate - truth
    along = (d * normals).sum(1, keepdim=True)
    v = torch.from_numpy(valid)
    return (float(d.norm(dim=1)[v].median()), float(along.abs()[v].median()),
            float((d - along * normals).norm(dim=1)[v].median()))


def fmt(parts):
    return "%.3f (n%.2f t%.2f)" % tuple(parts)

if __name__ == "__main__":
    main()
