"""Corrupt-scan benchmark (paper section 5.2 protocol, partial) on Surrey-model databases.

    python scripts/bench_corrupt.py --sfm ../shared/data/sfm_face_3448.npz --out bench_out

Per set and corrupt rate, slots are replaced by simulated scans (rmm_torch.synthetic.simulate_scan:
resampled, occluded by a hand/hair/glasses sheet, 0.3 mm noise, 1 % spikes, 3 deg / 3 mm
misalignment, noisy landmarks absent where occluded). Methods, each scored by the median
per-vertex error in the scans' valid regions (mm):

    avs        AVS (scans ignored)
    halrtc_mm  HaLRTC with corrupt slots as missing, a 95%-variance multilinear model fitted to
               each scan (paper section 5.2; rmm_torch.baselines.halrtc_mm)
    ignored    rmm_torch's default completion with the scans ignored (RMMConfig(use_scans=False)):
               the best completion of the same slots as if they were missing
    default    rmm_torch's default: that completion, rigid landmark alignment + ICP, and the scan
               fit chosen by self-validation on simulated scans of registered shapes (RMMConfig())
    subspace   the default with the subspace fit named (scans={"fit_method": "subspace"})
    model_fit  the default with the model of the estimate fitted to each scan instead of the subspace
               fit (RMMConfig(scans={"fit_method": "model"}))
    both       the model fit, then the subspace fit from it (scans={"fit_method": "both"})
    refined    the default followed by the shape-wise corrupt pass (ICP + E_C + w_D E_D + w_R E_R
               per corrupt slot; RMMConfig(scans={"refine": True}))
    rmm        the paper: AVS, similarity alignment, then the shape-wise pass (RMMConfig.paper())

``--spatial-variation 1`` draws the generator's harder variant (expressions that differ per identity
and in space, out of the blendshapes' span). Writes corrupt.csv, corrupt.png (median vs rate, paper Fig. 8) and corrupt_cumulative.png
(cumulative per-vertex error at the first rate of each set, paper Fig. 7).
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
from rmm_torch.scans.baseline import halrtc_mm
from rmm_torch.metrics import valid_region_mask, vertex_distances
from rmm_torch.synthetic import load_sfm, make_database

METHODS = ("avs", "halrtc_mm", "ignored", "default", "subspace", "model_fit", "both", "refined", "rmm")


def override_config(name, **config):
    """``default:rho=8:icp_iterations=10`` -> that method's RMMConfig(**config) with those scan
    settings (methods default, model_fit, both); None for a name without settings."""
    import yaml

    base, *pairs = name.split(":")
    if not pairs:
        return None
    methods = {"default": "auto", "model_fit": "model", "both": "both"}
    if base not in methods:
        raise ValueError(f"scan settings only apply to {', '.join(methods)}, not '{base}'")
    extra = {k: yaml.safe_load(v) for k, v in (p.split("=", 1) for p in pairs)}
    return RMMConfig(**config, scans={"fit_method": methods[base], **extra})


def run(name, db, seed, iterations):
    t = time.perf_counter()
    overridden = override_config(name, seed=seed, outer_iterations=iterations)
    if overridden is not None:
        shapes = RMMTrainer(overridden).fit(db).shapes
    elif name == "avs":
        shapes = baselines.avs(db)
    elif name == "ignored":
        shapes = RMMTrainer(RMMConfig(use_scans=False, seed=seed)).fit(db).shapes
    elif name == "halrtc_mm":
        shapes = halrtc_mm(db)
    elif name == "default":
        shapes = RMMTrainer(RMMConfig(seed=seed, outer_iterations=iterations)).fit(db).shapes
    elif name == "subspace":
        shapes = RMMTrainer(RMMConfig(seed=seed, outer_iterations=iterations, scans={"fit_method": "subspace"})).fit(db).shapes
    elif name in ("model_fit", "both"):
        method = "model" if name == "model_fit" else "both"
        shapes = RMMTrainer(RMMConfig(seed=seed, outer_iterations=iterations, scans={"fit_method": method})).fit(db).shapes
    elif name == "refined":
        shapes = RMMTrainer(RMMConfig(seed=seed, outer_iterations=iterations, scans={"refine": True})).fit(db).shapes
    elif name == "rmm":
        shapes = RMMTrainer(RMMConfig.paper(seed=seed, outer_iterations=iterations)).fit(db).shapes
    else:
        raise ValueError(name)
    return shapes.reshape(db.shapes.shape), time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sfm", required=True)
    ap.add_argument("--out", default="bench_out")
    ap.add_argument("--sets", default="50x7,30x17")
    ap.add_argument("--rates", default="0.01,0.05,0.1,0.25,0.5")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--iterations", type=int, default=10, help="outer iterations of the shape-wise pass")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--performance-noise", type=float, default=0.25)
    ap.add_argument("--spatial-variation", type=float, default=0.0,
                    help="1 = the harder variant: expressions that differ per identity and in space")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    source = load_sfm(args.sfm)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    methods = args.methods.split(",")
    rows, curves = [], {}
    print(f"{'set':>6} {'corr%':>5} " + " ".join(f"{m:>15}" for m in methods), flush=True)
    for spec in args.sets.split(","):
        d2, d3 = (int(v) for v in spec.split("x"))
        for rate in (float(r) for r in args.rates.split(",")):
            syn = make_database(source, d2, d3, corrupt_rate=rate, seed=args.seed,
                                performance_noise=args.performance_noise, spatial_variation=args.spatial_variation)
            slots, mask = valid_region_mask(syn.valid, d2, d3, syn.truth.shape[2])
            cells = []
            for m in methods:
                shapes, seconds = run(m, syn.database, args.seed, args.iterations)
                dist = vertex_distances(shapes, syn.truth)[mask]
                rows.append(dict(set=spec, rate=rate, corrupt=int(slots.sum()), method=m,
                                 median_mm=float(dist.median()), seconds=seconds))
                curves.setdefault((spec, rate), {})[m] = dist.sort().values
                cells.append(f"{float(dist.median()):7.3f} ({seconds:5.1f}s)")
            print(f"{spec:>6} {100 * rate:5.0f} " + " ".join(f"{c:>15}" for c in cells), flush=True)
    with open(out / "corrupt.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    plot(rows, curves, methods, out)
    print(f"wrote {out / 'corrupt.csv'}, {out / 'corrupt.png'}, {out / 'corrupt_cumulative.png'}")


def plot(rows, curves, methods, out):
    from _bench_plot import figure_per_set, plot_vs_rate

    plot_vs_rate(rows, methods, out / "corrupt.png", "corrupt shapes (%)", "median valid-region error (mm)")
    first = {}
    for key in curves:
        first.setdefault(key[0], key)
    fig, axes = figure_per_set(list(first), lambda s: f"{s}, {100 * first[s][1]:.0f}% corrupt")
    for ax, key in zip(axes, first.values()):
        for m, d in curves[key].items():
            ax.plot(d.numpy(), torch.linspace(0, 100, len(d)).numpy(), label=m)
        ax.set_xlim(0, 10)
        ax.set_xlabel("per-vertex error (mm)")
        ax.set_ylabel("% of valid-region vertices")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "corrupt_cumulative.png", dpi=120)


if __name__ == "__main__":
    main()
