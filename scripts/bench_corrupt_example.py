"""Corrupt-scan self-validation on real faces: the original tool's example database.

    python scripts/bench_corrupt_example.py --root ../shared/data/rmm_example

Each registered shape in turn becomes a corrupt slot whose scan is simulated from its own shape
(rmm_torch.synthetic.with_simulated_scan: resampled, occluded, noisy, spiked, moved; the example's
real missing shapes and real corrupt scan stay as they are), and is reconstructed by each method.
Prints the median valid-region error per shape and the median over shapes (mm). Methods:

    ignored    RMMConfig(use_scans=False): the slot completed as if missing
    default    RMMConfig(): rigid alignment, ICP and the subspace fit to the scan
    halrtc_mm  rmm_torch.baselines.halrtc_mm (paper section 5.2)
    rmm        RMMConfig.paper(outer_iterations=--iterations)
"""
from __future__ import annotations

import argparse
import logging

import numpy as np

from rmm_torch import FaceDatabase, RMMConfig, RMMTrainer, baselines
from rmm_torch.metrics import vertex_distances
from rmm_torch.synthetic import with_simulated_scan

METHODS = ("ignored", "default", "halrtc_mm", "rmm")


def reconstruct(name, db, i, e, iterations):
    if name == "halrtc_mm":
        return baselines.halrtc_mm(db)[i, e]
    if name == "ignored":
        cfg = RMMConfig(use_scans=False)
    elif name == "default":
        cfg = RMMConfig()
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
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    db = FaceDatabase.from_reference_layout(args.root)
    methods = args.methods.split(",")
    rng = np.random.default_rng(args.seed)
    rows = []
    print(f"{'slot':>14} " + " ".join(f"{m:>10}" for m in methods), flush=True)
    for i, e in db.registered.nonzero().tolist():
        truth = db.shapes[i, e]
        trial, valid = with_simulated_scan(db, i, e, rng)
        row = {}
        for m in methods:
            dist = vertex_distances(reconstruct(m, trial, i, e, args.iterations)[None], truth[None])[0]
            row[m] = float(dist[valid].median())
        rows.append(row)
        print(f"{db.slot_name(i, e):>14} " + " ".join(f"{row[m]:10.3f}" for m in methods), flush=True)
    print(f"{'median':>14} " + " ".join(f"{np.median([r[m] for r in rows]):10.3f}" for m in methods))


if __name__ == "__main__":
    main()
