"""Completion benchmark (paper section 5.1 protocol) on Surrey-model databases.

    python scripts/bench_completion.py --sfm ../shared/data/sfm_face_3448.npz --out bench_out

For each set (50x7 and 30x17 by default) and missing rate (1, 5, 10, 25, 50 %), shapes are drawn
with :func:`rmm_torch.synthetic.make_database` (identity-dependent expressions plus a per-shape
performance term, see ``draw_tensor``; ``--spatial-variation 1`` the harder variant, whose expressions
also differ per identity in space), the chosen share is hidden, and each method completes it:

    avs       paper eq. 8 (mean of the identity's and the expression's registered shapes)
    halrtc    HaLRTC tensor completion (rmm_torch.baselines.halrtc)
    rmm       the paper's RMM: AVS + 10 shape-wise L-BFGS passes of E_C + 20 E_R (RMMConfig.paper())
    two_way   identity mean + expression mean - grand mean
    additive  least-squares additive fit mu + a_i + b_e
    default   rmm_torch's default (RMMConfig()): self-validated additive + interaction estimator;
              ``est`` is its own self-validated error estimate (no ground truth used)

The error of a slot is the median over vertices of the per-vertex distance to the truth; the
table reports the median over the hidden slots (mm) and the seconds each method took. Writes
``completion.csv``, ``completion.md`` and ``completion.png`` into ``--out``.
"""
from __future__ import annotations

import argparse
import csv
import logging
import time
from pathlib import Path

import torch

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.completion import baselines
from rmm_torch.metrics import completion_errors
from rmm_torch.synthetic import load_sfm, make_database

METHODS = ("avs", "halrtc", "rmm", "two_way", "additive", "default")


def run_method(name: str, db, seed: int):
    t = time.perf_counter()
    est = None
    if name == "avs":
        shapes = baselines.avs(db)
    elif name == "halrtc":
        shapes = baselines.halrtc(db)
    elif name == "two_way":
        shapes = baselines.two_way(db)
    elif name == "additive":
        shapes = baselines.additive(db)
    elif name == "rmm":
        shapes = RMMTrainer(RMMConfig.paper(seed=seed)).fit(db).shapes
    elif name == "default":
        result = RMMTrainer(RMMConfig(seed=seed)).fit(db)
        shapes = result.shapes
        est = result.validation.estimated_median_error if result.validation else None
    else:
        raise ValueError(name)
    return shapes.reshape(db.shapes.shape), time.perf_counter() - t, est


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sfm", required=True, help="path to sfm_face_3448.npz")
    ap.add_argument("--out", default="bench_out")
    ap.add_argument("--sets", default="50x7,30x17")
    ap.add_argument("--rates", default="0.01,0.05,0.1,0.25,0.5")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--identity-dependence", type=float, default=1.0)
    ap.add_argument("--performance-noise", type=float, default=0.25)
    ap.add_argument("--spatial-variation", type=float, default=0.0,
                    help="> 0: the generator's harder variant (expressions that differ per identity in space)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.manual_seed(0)
    source = load_sfm(args.sfm)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    methods = args.methods.split(",")
    rows = []
    header = f"{'set':>6} {'miss%':>5} " + " ".join(f"{m:>14}" for m in methods) + f" {'default est':>11}"
    print(header, flush=True)
    for spec in args.sets.split(","):
        d2, d3 = (int(v) for v in spec.split("x"))
        for rate in (float(r) for r in args.rates.split(",")):
            syn = make_database(source, d2, d3, missing_rate=rate, seed=args.seed,
                                identity_dependence=args.identity_dependence,
                                performance_noise=args.performance_noise,
                                spatial_variation=args.spatial_variation)
            db, hidden = syn.database, syn.database.missing
            cells, estimate = [], None
            for m in methods:
                shapes, seconds, est = run_method(m, db, args.seed)
                err = completion_errors(shapes, syn.truth, hidden)["median"]
                rows.append(dict(set=spec, rate=rate, hidden=int(hidden.sum()), method=m, median_mm=err,
                                 seconds=seconds, estimated_mm=est))
                estimate = est if est is not None else estimate
                cells.append(f"{err:7.3f} ({seconds:5.1f}s)")
            est_txt = f"{estimate:11.3f}" if estimate is not None else f"{'':>11}"
            print(f"{spec:>6} {100 * rate:5.0f} " + " ".join(f"{c:>14}" for c in cells) + " " + est_txt, flush=True)
    with open(out / "completion.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    write_markdown(rows, methods, out / "completion.md")
    plot(rows, methods, out / "completion.png")
    print(f"wrote {out / 'completion.csv'}, {out / 'completion.md'}, {out / 'completion.png'}")


def write_markdown(rows, methods, path):
    lines = ["| set | missing | " + " | ".join(methods) + " | default (self-validated estimate) |",
             "|---|---|" + "---|" * (len(methods) + 1)]
    keys = sorted({(r["set"], r["rate"]) for r in rows}, key=lambda k: (k[0], k[1]))
    for s, rate in keys:
        sel = {r["method"]: r for r in rows if r["set"] == s and r["rate"] == rate}
        est = next((r["estimated_mm"] for r in sel.values() if r["estimated_mm"] is not None), None)
        cells = [f"{sel[m]['median_mm']:.3f} ({sel[m]['seconds']:.1f} s)" for m in methods]
        lines.append(f"| {s} | {100 * rate:.0f}% | " + " | ".join(cells) + f" | {'' if est is None else f'{est:.3f}'} |")
    path.write_text("\n".join(lines) + "\n")


def plot(rows, methods, path):
    from _bench_plot import plot_vs_rate

    def estimate(ax, s):
        sel = [r for r in rows if r["set"] == s and r["estimated_mm"] is not None]
        if sel:
            ax.plot([100 * r["rate"] for r in sel], [r["estimated_mm"] for r in sel], "k--", marker="x",
                    label="default, self-validated estimate")

    plot_vs_rate(rows, methods, path, "missing shapes (%)", "median completion error (mm)", estimate)


if __name__ == "__main__":
    main()
