"""Relabelling benchmark (paper section 5.3 protocol) on Surrey-model databases.

    python scripts/bench_relabel.py --sfm ../shared/data/sfm_face_3448.npz --out bench_relabel

For each set (50x7 and 30x17) and share of identities with randomly permuted expression labels
(5, 10, 25, 50, 100 %), a database is drawn with :func:`rmm_torch.synthetic.make_database`, and
``RMMTrainer(RMMConfig(relabel=True))`` relabels it. Reported per case: the share of identities
restored exactly (up to one global relabelling, which is all that 100 % permuted can determine;
missing inputs are not judged, they carry no data), relabelling passes, candidates, seconds per
candidate and per pass, and the components needed for 90 % of the variability per mode for the
models of the ground truth, the mislabelled data and the relabelled data. ``--mixed`` adds cases
with missing shapes too (default: 10 % missing with 50 % permuted).

It also times one candidate evaluation against the full recompute of E_C the original tool does
per candidate (both covariances from the d1 x N data) at 50x7x3448, and plots compactness,
generalization and specificity curves (truth / mislabelled / relabelled) of the 50 % cases.
Writes ``relabel.csv``, ``relabel.md``, ``curves_<set>.png``.
"""
from __future__ import annotations

import argparse
import csv
import logging
import time
from pathlib import Path

import numpy as np
import torch

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.energies import compactness
from rmm_torch.metrics import completion_errors, components_for, compactness_curve, generalization_curve, \
    specificity_curve
from rmm_torch.relabel import IdentityEnergy
from rmm_torch.streaming import tensor_gram as centred_gram
from rmm_torch.metrics import restored_fraction
from rmm_torch.synthetic import load_sfm, make_database


def candidate_cost(source, seed: int, repeat: int = 2000):
    """(seconds per fast candidate, seconds per full recompute) at 50x7 on Surrey-model shapes."""
    syn = make_database(source, 50, 7, seed=seed, performance_noise=0.25)
    X = syn.database.shapes.reshape(50, 7, -1)
    G4 = centred_gram(X).numpy().reshape(50, 7, 50, 7)
    perm = np.tile(np.arange(7), (50, 1))
    f = IdentityEnergy(G4, perm, 3)
    rng = np.random.default_rng(0)
    sigmas = [rng.permutation(7) for _ in range(repeat)]
    t = time.perf_counter()
    for s in sigmas:
        f(s)
    fast = (time.perf_counter() - t) / repeat
    reps = 20
    t = time.perf_counter()
    for s in sigmas[:reps]:
        Y = X.clone()
        Y[3] = X[3, torch.from_numpy(s)]
        float(compactness(Y))
    full = (time.perf_counter() - t) / reps
    return fast, full


def model_curves(shapes):
    d2, d3 = shapes.shape[:2]
    comp = compactness_curve(shapes)
    out = {"compactness": comp, "c90": {m: components_for(c) for m, c in comp.items()}}
    out["generalization"] = {m: generalization_curve(shapes, m) for m in ("identity", "expression")}
    out["specificity"] = {m: specificity_curve(shapes, m, samples=1000) for m in ("identity", "expression")}
    return out


def plot_curves(curves: dict, path: Path, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for row, mode in enumerate(("identity", "expression")):
        for name, c in curves.items():
            comp = c["compactness"][mode]
            axes[row, 0].plot(range(1, len(comp) + 1), comp, marker="o", label=name)
            for col, key in ((1, "generalization"), (2, "specificity")):
                res = c[key][mode]
                axes[row, col].plot(res["components"], res["error"], marker="o", label=name)
        for col, (key, ylabel) in enumerate((("compactness", "cumulative variance"),
                                             ("generalization", "error (mm)"), ("specificity", "error (mm)"))):
            ax = axes[row, col]
            ax.set_title(f"{title}: {key}, {mode} mode")
            ax.set_xlabel("components")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sfm", required=True, help="path to sfm_face_3448.npz")
    ap.add_argument("--out", default="bench_relabel")
    ap.add_argument("--sets", default="50x7,30x17")
    ap.add_argument("--rates", default="0.05,0.1,0.25,0.5,1.0")
    ap.add_argument("--mixed", default="0.1:0.5", help="missing:permuted cases, comma-separated ('' for none)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--spatial-variation", type=float, default=0.0,
                    help="1: the harder generator (expressions that also differ per identity in space)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    source = load_sfm(args.sfm)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    fast, full = candidate_cost(source, args.seed)
    print(f"one candidate at 50x7x3448: {1e6 * fast:.1f} us fast, {1e3 * full:.1f} ms full recompute "
          f"({full / fast:.0f}x)", flush=True)
    cases = [(s, 0.0, float(r)) for s in args.sets.split(",") for r in args.rates.split(",")]
    cases += [(s, float(m), float(p)) for s in args.sets.split(",") for m, p in
              (c.split(":") for c in args.mixed.split(",") if c)]
    rows, curves = [], {}
    print(f"{'set':>6} {'miss%':>5} {'perm%':>5} {'restored':>8} {'passes':>6} {'cand':>7} {'us/cand':>7} "
          f"{'s/pass':>6} {'c90 id (truth/mislab/relab)':>28} {'c90 exp':>12} {'compl. mm':>9}", flush=True)
    for s, miss, rate in cases:
        d2, d3 = (int(v) for v in s.split("x"))
        syn = make_database(source, d2, d3, missing_rate=miss, permuted_rate=rate, seed=args.seed,
                            performance_noise=0.25, spatial_variation=args.spatial_variation)
        db = syn.database
        t = time.perf_counter()
        result = RMMTrainer(RMMConfig(relabel=True, seed=args.seed)).fit(db)
        seconds = time.perf_counter() - t
        restored = restored_fraction(result.permutation, syn.true_permutation, db.registered)
        passes = [p for p in result.relabelling if not p.skipped]
        cands = sum(p.evaluations for p in passes)
        pass_s = sum(p.seconds for p in passes) / max(len(passes), 1)
        # models: ground truth in the true labels; the data as labelled (completed without
        # relabelling when shapes are missing); the relabelled result
        truth = torch.gather(syn.truth, 1, syn.true_permutation.argsort(1)[:, :, None, None].expand_as(syn.truth))
        mislabelled = db.shapes if miss == 0 else RMMTrainer(RMMConfig(seed=args.seed)).fit(db).shapes
        models = {"ground truth": truth, "mislabelled": mislabelled, "relabelled": result.shapes}
        c90 = {name: {m: components_for(c) for m, c in compactness_curve(sh).items()} for name, sh in models.items()}
        err = completion_errors(result.in_input_order(), syn.truth, db.missing)["median"] if miss else float("nan")
        rows.append(dict(set=s, missing=miss, permuted=rate, restored=restored, passes=len(passes), candidates=cands,
                         us_per_candidate=1e6 * sum(p.seconds for p in passes) / max(cands, 1), seconds_per_pass=pass_s,
                         fit_seconds=seconds, completion_median_mm=err,
                         **{f"c90_{m}_{k}": c90[name][m] for name, k in (("ground truth", "truth"),
                            ("mislabelled", "mislabelled"), ("relabelled", "relabelled"))
                            for m in ("identity", "expression")}))
        r = rows[-1]
        print(f"{s:>6} {100 * miss:5.0f} {100 * rate:5.0f} {restored:8.2f} {len(passes):6d} {cands:7d} "
              f"{r['us_per_candidate']:7.1f} {pass_s:6.2f} "
              f"{c90['ground truth']['identity']:>10}/{c90['mislabelled']['identity']}/{c90['relabelled']['identity']:<8} "
              f"{c90['ground truth']['expression']:>5}/{c90['mislabelled']['expression']}/{c90['relabelled']['expression']:<4} "
              f"{err:9.3f}", flush=True)
        if miss == 0 and rate == 0.5:
            curves[s] = {name: model_curves(sh) for name, sh in models.items()}
    with open(out / "relabel.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [f"One candidate at 50x7x3448: {1e6 * fast:.1f} us (fast) vs {1e3 * full:.1f} ms (full recompute), "
             f"{full / fast:.0f}x.", "",
             "| set | missing | permuted | restored | passes | candidates | us/candidate | s/pass | "
             "c90 identity truth/mislabelled/relabelled | c90 expression | completion median (mm) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['set']} | {100 * r['missing']:.0f}% | {100 * r['permuted']:.0f}% | {r['restored']:.2f} | "
                     f"{r['passes']} | {r['candidates']} | {r['us_per_candidate']:.1f} | {r['seconds_per_pass']:.2f} | "
                     f"{r['c90_identity_truth']}/{r['c90_identity_mislabelled']}/{r['c90_identity_relabelled']} | "
                     f"{r['c90_expression_truth']}/{r['c90_expression_mislabelled']}/{r['c90_expression_relabelled']} | "
                     f"{'' if np.isnan(r['completion_median_mm']) else format(r['completion_median_mm'], '.3f')} |")
    (out / "relabel.md").write_text("\n".join(lines) + "\n")
    for s, c in curves.items():
        plot_curves(c, out / f"curves_{s}.png", f"{s}, 50% permuted")
    print(f"wrote {out / 'relabel.csv'}, {out / 'relabel.md'} and {len(curves)} curve figures")


if __name__ == "__main__":
    main()
