"""Per-shape error estimates against the truth: Surrey-model databases and the real example.

    python scripts/bench_error_estimates.py --sfm ../shared/data/sfm_face_3448.npz --example ../shared/data/rmm_example

Per generator (plain: performance noise 0.25; harder: spatial variation 1), size and seed, a database
with 10% missing and 5% corrupt (simulated scans) is fitted with the default settings (2 threads),
and every completed slot's estimate (``RMMResult.estimated_errors``) set against its true error (the
completed shape's mean per-vertex distance to the truth, mm). Reported per database: the Spearman
rank correlation over its completed shapes, the median of estimate / truth (all, missing, corrupt),
and the error-estimate stage's seconds. ``--example``: the real example's two missing shapes'
estimates (no ground truth), and its self-validation: each registered shape that can be hidden,
hidden in turn and completed, its estimate against the hidden shape. Writes ``error_estimates.json``
and ``error_estimates.md`` into ``--out``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.metrics import estimate_agreement, spearman
from rmm_torch.synthetic import builtin_face_model, load_sfm, make_database


def judge(result, truth: torch.Tensor) -> dict:
    """Estimates against the truth's per-shape errors (input labelling), all and by kind."""
    vs = estimate_agreement(result.estimated_errors, result.in_input_order(), truth)
    est = np.array([p["estimated_mm"] for p in vs["per_shape"]])
    true = np.array([p["true_mm"] for p in vs["per_shape"]])
    kind = [result.error_estimates.kinds[tuple(p["slot"])] for p in vs["per_shape"]]
    ratio = est / true
    row = {"shapes": len(kind), "spearman": vs["spearman"], "median_ratio": vs["median_ratio"],
           "estimate_mm": est.tolist(), "truth_mm": true.tolist(), "kinds": kind,
           "seconds": result.stage_seconds.get("error_estimates")}
    for k in ("missing", "corrupt"):
        pick = [j for j, x in enumerate(kind) if x == k]
        row[f"median_ratio_{k}"] = float(np.median(ratio[pick])) if pick else None
    return row


def synthetic(source, d2, d3, variant, seed) -> dict:
    syn = make_database(source, d2, d3, missing_rate=0.1, corrupt_rate=0.05, seed=seed,
                        performance_noise=0.25 if variant == "plain" else 0.0,
                        spatial_variation=1.0 if variant == "harder" else 0.0)
    result = RMMTrainer(RMMConfig(runtime={"threads": 2})).fit(syn.database)
    return {"variant": variant, "size": f"{d2}x{d3}", "seed": seed, **judge(result, syn.truth)}


def example(root) -> dict:
    from rmm_torch.io import load_database
    db = load_database(root)
    result = RMMTrainer(RMMConfig(runtime={"threads": 2})).fit(db)
    out = {"estimates": {db.names[i][e]: v for (i, e), v in result.estimated_errors.items()}, "hidden": []}
    for i, e in db.registered.nonzero().tolist():
        keep = db.registered.clone()
        keep[i, e] = False
        if not keep[i].any() or not keep[:, e].any():
            continue
        hidden = db.with_registered(keep)
        res = RMMTrainer(RMMConfig(runtime={"threads": 2})).fit(hidden)
        if (i, e) not in res.estimated_errors:
            out["hidden"].append({"slot": db.names[i][e], "skipped": res.error_estimates.skipped})
            continue
        true = float((res.in_input_order()[i, e] - db.shapes[i, e].double()).norm(dim=-1).mean())
        out["hidden"].append({"slot": db.names[i][e], "estimate_mm": res.estimated_errors[(i, e)], "truth_mm": true})
    judged = [h for h in out["hidden"] if "truth_mm" in h]
    if judged:
        est, true = np.array([h["estimate_mm"] for h in judged]), np.array([h["truth_mm"] for h in judged])
        out["spearman"], out["median_ratio"] = spearman(est, true), float(np.median(est / true))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sfm", default=None)
    ap.add_argument("--sizes", default="12x6,20x7,50x7")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--variants", default="plain,harder")
    ap.add_argument("--example", default=None)
    ap.add_argument("--out", default="bench_error_estimates")
    args = ap.parse_args()
    torch.set_num_threads(2)
    source = load_sfm(args.sfm) if args.sfm else builtin_face_model()
    fmt = lambda x: "—" if x is None else f"{x:.2f}"  # noqa: E731
    rows = []
    for variant in args.variants.split(","):
        for size in args.sizes.split(","):
            d2, d3 = map(int, size.split("x"))
            for seed in map(int, args.seeds.split(",")):
                row = synthetic(source, d2, d3, variant, seed)
                rows.append(row)
                print(f"{variant} {size} seed {seed}: {row['shapes']} completed shapes, Spearman {row['spearman']:.2f}, "
                      f"median estimate/truth {row['median_ratio']:.2f} (missing {fmt(row['median_ratio_missing'])}, "
                      f"corrupt {fmt(row['median_ratio_corrupt'])}), {row['seconds']:.1f} s", flush=True)
    out = {"rows": rows}
    if args.example:
        out["example"] = example(args.example)
        print(json.dumps(out["example"], indent=1))
    folder = Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "error_estimates.json").write_text(json.dumps(out, indent=1))
    lines = ["| generator | size | seed | completed | Spearman | median est/truth | missing | corrupt | s |",
             "|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['variant']} | {r['size']} | {r['seed']} | {r['shapes']} | {fmt(r['spearman'])} | "
              f"{fmt(r['median_ratio'])} | {fmt(r['median_ratio_missing'])} | {fmt(r['median_ratio_corrupt'])} | "
              f"{fmt(r['seconds'])} |" for r in rows]
    (folder / "error_estimates.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
