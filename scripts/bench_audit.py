"""Registered-shape audit benchmark: failed registrations mixed into Surrey-model databases.

    python scripts/bench_audit.py --sfm ../shared/data/sfm_face_3448.npz [--fits] [--example ../shared/data/rmm_example]

Per generator (plain: performance noise 0.25; harder: spatial variation 1), size and seed, a database
with 10% missing and 5% of its registered shapes replaced by failed registrations of every kind in
turn (:func:`rmm_torch.synthetic.simulate_bad_registration`). A failed shape counts as a fault if it
moves at least 10% of the vertices by 3 mm or more (:func:`rmm_torch.synthetic.registration_fault`).
Reported: recall over the faults, false flags over the clean shapes, the kinds missed, the audit's
seconds. ``--fits``: also the completion error (mean per-vertex, mm) of the truly missing shapes
with ``audit.suspects`` ``off``, ``report`` and ``missing``, each fit's seconds and the audit stage's. ``--example``: the audit's verdicts on the real
example's registered shapes. Writes ``audit.json`` and ``audit.md`` into ``--out``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.audit import audit_registered
from rmm_torch.completion.estimate import make_estimate
from rmm_torch.completion.settings import EstimateSettings
from rmm_torch.synthetic import builtin_face_model, load_sfm, make_database, registration_fault


def one(source, d2, d3, variant, seed, fits):
    syn = make_database(source, d2, d3, missing_rate=0.1, seed=seed, bad_rate=0.05,
                        performance_noise=0.25 if variant == "plain" else 0.0,
                        spatial_variation=1.0 if variant == "harder" else 0.0)
    db = syn.database
    estimate, _ = make_estimate(db, "auto", EstimateSettings(), 0)
    t0 = time.perf_counter()
    report = audit_registered(db, estimate.estimator, torch.arange(d3).repeat(d2, 1), 2.0)
    seconds = time.perf_counter() - t0
    suspects = set(report.suspects)
    faults = {s for s in syn.bad if registration_fault(db.shapes[s].numpy(), syn.truth[s].numpy())}
    clean = [s for s in report.verdicts if s not in syn.bad]
    row = {"variant": variant, "size": f"{d2}x{d3}", "seed": seed, "faults": len(faults),
           "found": len(faults & suspects), "clean": len(clean), "false_flags": sum(s in suspects for s in clean),
           "missed": sorted(syn.bad[s] for s in faults - suspects), "seconds": seconds}
    if fits:
        missing = ~db.registered
        for action in ("off", "report", "missing"):
            started = time.perf_counter()
            res = RMMTrainer(RMMConfig(audit={"suspects": action}, runtime={"threads": 2})).fit(db)
            row[f"fit_seconds_{action}"] = time.perf_counter() - started
            row[f"audit_seconds_{action}"] = res.stage_seconds.get("audit", 0.0)
            err = (res.in_input_order() - syn.truth).norm(dim=-1).mean(-1)[missing]
            row[f"missing_error_{action}_mm"] = float(err.mean())
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sfm", default=None)
    ap.add_argument("--sizes", default="12x6,20x7,50x7")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--variants", default="plain,harder")
    ap.add_argument("--fits", action="store_true")
    ap.add_argument("--example", default=None)
    ap.add_argument("--suspect-z", type=float, default=None, help="try another SUSPECT_Z (rmm_torch.audit.audit)")
    ap.add_argument("--out", default="bench_audit")
    args = ap.parse_args()
    torch.set_num_threads(2)
    if args.suspect_z is not None:
        import rmm_torch.audit.audit as audit_module
        audit_module.SUSPECT_Z = args.suspect_z
    source = load_sfm(args.sfm) if args.sfm else builtin_face_model()
    rows = []
    for variant in args.variants.split(","):
        for size in args.sizes.split(","):
            d2, d3 = map(int, size.split("x"))
            for seed in map(int, args.seeds.split(",")):
                rows.append(one(source, d2, d3, variant, seed, args.fits))
                print(json.dumps(rows[-1]), flush=True)
    lines = ["| generator | size | faults found | false flags | missed kinds | audit s |", "|---|---|---|---|---|---|"]
    for variant in args.variants.split(","):
        for size in args.sizes.split(","):
            part = [r for r in rows if r["variant"] == variant and r["size"] == size]
            f, n = sum(r["found"] for r in part), sum(r["faults"] for r in part)
            c, k = sum(r["false_flags"] for r in part), sum(r["clean"] for r in part)
            missed = sorted(m for r in part for m in r["missed"])
            lines.append(f"| {variant} | {size} | {f}/{n} ({f / max(n, 1):.0%}) | {c}/{k} ({c / max(k, 1):.1%}) | "
                         f"{', '.join(missed) or '-'} | {np.mean([r['seconds'] for r in part]):.1f} |")
    if args.example:
        from rmm_torch.io import load_database
        db = load_database(args.example)
        estimate, _ = make_estimate(db, "auto", EstimateSettings(), 0)
        report = audit_registered(db, estimate.estimator, torch.arange(db.num_expressions).repeat(db.num_identities, 1),
                                  2.0)
        example = {"verdicts": {db.names[i][e]: v for (i, e), v in report.verdicts.items()},
                   "scores_mm": {db.names[i][e]: v for (i, e), v in report.scores.items()}, "skipped": report.skipped}
        lines += ["", "real example: " + (report.skipped or json.dumps(example["verdicts"]))]
        rows.append({"example": example})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "audit.json").write_text(json.dumps(rows, indent=1))
    (out / "audit.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
