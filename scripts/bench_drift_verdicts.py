"""How well the audit's ``drifted`` verdict finds drifted registered shapes, for candidate values of
:data:`rmm_torch.correspondence.prediction.TANGENTIAL_EXCESS`.

    python scripts/bench_drift_verdicts.py --sfm ../shared/data/sfm_face_3448.npz --excess 0,1,1.25,1.5

Per set of the correspondence benchmark (``--sets`` d2xd3:share drifted, ``--drift-mm``, plain and
harder; :func:`bench_correspondence.drifted_database`) and the built-in demo database (12 x 6, 10%
missing, no drift), the audit (:func:`rmm_torch.audit.audit_registered`, the estimator the fit's
estimate stage chooses) judges the registered shapes once per candidate (0: the tangential test alone).
Reported: drifted shapes called drifted (of all drifted), undrifted shapes called drifted (of all
undrifted). Writes ``drift_verdicts.json`` into ``--out``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from rmm_torch.audit import audit_registered
from rmm_torch.completion.estimate import make_estimate
from rmm_torch.completion.settings import EstimateSettings
from rmm_torch.synthetic import builtin_face_model, load_sfm, make_database

from _constants import set_constant
from bench_correspondence import drifted_database


def counts(syn, excess: float) -> dict:
    db = syn.database
    set_constant(("rmm_torch.correspondence.prediction",), "TANGENTIAL_EXCESS", excess)
    estimate, _ = make_estimate(db, "auto", EstimateSettings(), 0)
    report = audit_registered(db, estimate.estimator, torch.arange(db.num_expressions).expand(db.num_identities, -1),
                              2.0)
    drifted = syn.drifted if syn.drifted is not None else torch.zeros_like(db.registered)
    called = {s for s, v in report.verdicts.items() if v == "drifted"}
    return {"drifted_called": sum(bool(drifted[s]) for s in called), "drifted": int(drifted.sum()),
            "undrifted_called": sum(not bool(drifted[s]) for s in called),
            "undrifted": len(report.verdicts) - int(drifted.sum())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sfm", default=None)
    ap.add_argument("--sets", default="12x7:0.5,20x7:0.3,50x7:0.2")
    ap.add_argument("--drift-mm", default="7,14")
    ap.add_argument("--excess", default="0,1,1.25,1.5", help="candidate TANGENTIAL_EXCESS values")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="bench_drift_verdicts")
    args = ap.parse_args(argv)
    source = load_sfm(args.sfm) if args.sfm else builtin_face_model()
    candidates = [float(x) for x in args.excess.split(",")]
    databases = []
    for item in args.sets.split(","):
        size, share = item.split(":")
        d2, d3 = map(int, size.split("x"))
        for drift in map(float, args.drift_mm.split(",")):
            for variant in ("plain", "harder"):
                databases.append((f"{size} {variant} {drift:g} mm",
                                  drifted_database(source, d2, d3, float(share), drift, variant, args.seed)))
    databases.append(("built-in demo 12x6, no drift", make_database(builtin_face_model(), 12, 6, missing_rate=0.1, seed=0)))
    rows = []
    for name, syn in databases:
        row = {"set": name}
        for excess in candidates:
            row[str(excess)] = counts(syn, excess)
        rows.append(row)
        print(f"{name}: " + "; ".join(f"excess {k}: drifted {c['drifted_called']} of {c['drifted']}, undrifted "
                                      f"{c['undrifted_called']} of {c['undrifted']}"
                                      for k, c in row.items() if k != "set"), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "drift_verdicts.json").write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
