"""Is the automatic completion ever worse than the additive fit, and does its estimate hold for the
holes a database really has, random or joined?

    python scripts/bench_completion_trust.py --sfm ../shared/data/sfm_face_3448.npz --seeds 1,2,3

Per case and seed, a fresh Surrey-model database (harder variant by default: ``spatial_variation``
1, performance noise 0.25) with its own draw of missing shapes: random holes (``d2 x d3 @ share``)
or two databases joined (``J<full d2>x<d3>+<partial d2>x<partial d3>``: the partial group lacks the
last expressions as one block, as BU-3DFE joined to Bosphorus, :func:`make_joined_database`). For
each, the completion of the missing shapes (per-vertex median error against the truth, mm) by:

- the additive fit;
- ``before``: the choice as it was (random folds, ranked by the typical score, no per-vertex guard);
- ``now``: the default (``completion=auto``: folds like the real holes, then the guard).

and each choice's own estimate of that median (no ground truth). Checks per database: ``now`` at
most 3% above the additive fit, and its estimate within +-25% of its true median. Writes
``completion_trust.json`` and ``.md`` into ``--out``.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from rmm_torch.completion import complete
from rmm_torch.completion.estimators import Estimator
from rmm_torch.completion.validation import SelfValidator
from rmm_torch.metrics import completion_errors
from rmm_torch.synthetic import load_sfm, make_database, make_joined_database

CASES = ("20x7@0.1,30x7@0.1,30x7@0.4,40x7@0.05,50x7@0.25,20x17@0.25,"
         "J30x12+30x5,J25x15+50x7,J20x12+20x5,12x6@0.1")


def draw(source, case: str, seed: int, spatial: float):
    faces = dict(spatial_variation=spatial, performance_noise=0.25)
    if case.startswith("J"):
        full, partial = case[1:].split("+")
        (f2, f3), (p2, p3) = (tuple(int(v) for v in g.split("x")) for g in (full, partial))
        return make_joined_database(source, (f2, f3), (p2, p3), seed=seed, **faces)
    size, rate = case.split("@")
    d2, d3 = (int(v) for v in size.split("x"))
    return make_database(source, d2, d3, missing_rate=float(rate), seed=seed, **faces)


def judge(case: str, seed: int, syn) -> dict:
    db, truth, missing = syn.database, syn.truth, syn.database.missing
    median = lambda shapes: float(completion_errors(shapes, truth, missing)["median"])  # noqa: E731
    additive = Estimator("interaction", (0, 0))
    t0 = time.perf_counter()
    old = SelfValidator(db, seed=seed, holes="random")
    before = old._search(24, "typical")
    before_estimate = float(old.vertex_errors(before).median())
    t1 = time.perf_counter()
    # the default's own validator (completion=auto: estimate.make_estimate builds the same one)
    validator = SelfValidator(db, seed=seed)
    searched = validator._search(24, "typical")  # what the score alone picks, before the guard
    report = validator.choose()  # the search's scores are cached: this adds the guard
    t2 = time.perf_counter()
    row = {"case": case, "seed": seed, "missing": int(missing.sum()), "additive": median(complete(db, additive)),
           "before": str(before), "before_mm": median(complete(db, before)), "before_estimate": before_estimate,
           "searched": str(searched), "searched_mm": median(complete(db, searched)),
           "validated_ratio": float(validator.vertex_errors(searched).median())
           / float(validator.vertex_errors(additive).median()),
           "now": str(report.chosen), "now_mm": median(complete(db, report.chosen)),
           "now_estimate": report.estimated_median_error, "block_folds": report.block_folds,
           "seconds_before": t1 - t0, "seconds_now": t2 - t1}
    row["now_vs_additive"] = row["now_mm"] / row["additive"]
    row["before_vs_additive"] = row["before_mm"] / row["additive"]
    row["now_estimate_ratio"] = row["now_estimate"] / row["now_mm"]
    row["before_estimate_ratio"] = row["before_estimate"] / row["before_mm"]
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sfm", default="../shared/data/sfm_face_3448.npz")
    ap.add_argument("--cases", default=CASES)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--spatial-variation", type=float, default=1.0, help="1: the harder variant; 0: plain")
    ap.add_argument("--out", default="bench_completion_trust")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    source = load_sfm(args.sfm)
    rows = []
    header = (f"{'case':>14} {'seed':>4} {'additive':>8} {'before':>18} {'mm':>6} {'est':>5} "
              f"{'now':>18} {'mm':>6} {'est':>5} {'now/add':>7} {'est/true':>8}")
    print(header, flush=True)
    for case in args.cases.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            r = judge(case, seed, draw(source, case, seed, args.spatial_variation))
            rows.append(r)
            print(f"{case:>14} {seed:>4} {r['additive']:8.3f} {r['before']:>18} {r['before_mm']:6.3f} "
                  f"{r['before_estimate_ratio']:5.2f} {r['now']:>18} {r['now_mm']:6.3f} {r['now_estimate_ratio']:5.2f} "
                  f"{r['now_vs_additive']:7.3f} {'ok' if abs(r['now_estimate_ratio'] - 1) <= 0.25 else 'MISS':>8}",
                  flush=True)
    judged = [r for r in rows if not r["case"].startswith("12x6")]
    geo = lambda key: float(np.exp(np.mean([np.log(r[key]) for r in judged])))  # noqa: E731
    summary = {"databases": len(judged),
               "now_above_additive_3pct": sum(r["now_vs_additive"] > 1.03 for r in judged),
               "before_above_additive_3pct": sum(r["before_vs_additive"] > 1.03 for r in judged),
               "now_geomean_vs_additive": geo("now_vs_additive"),
               "before_geomean_vs_additive": geo("before_vs_additive"),
               "now_estimate_within_25pct": sum(abs(r["now_estimate_ratio"] - 1) <= 0.25 for r in judged),
               "before_estimate_within_25pct": sum(abs(r["before_estimate_ratio"] - 1) <= 0.25 for r in judged)}
    print(json.dumps(summary, indent=1))
    folder = Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "completion_trust.json").write_text(json.dumps({"rows": rows, "summary": summary}, indent=1))
    lines = ["| case | seed | additive | before | mm | est/true | now | mm | est/true | now / additive |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['case']} | {r['seed']} | {r['additive']:.3f} | {r['before']} | {r['before_mm']:.3f} | "
              f"{r['before_estimate_ratio']:.2f} | {r['now']} | {r['now_mm']:.3f} | {r['now_estimate_ratio']:.2f} | "
              f"{r['now_vs_additive']:.3f} |" for r in rows]
    (folder / "completion_trust.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
