"""Relabelling at small sizes: are the permuted identities restored, and are the correct ones left alone?

    python scripts/bench_relabel_small.py --sfm ../shared/data/sfm_face_3448.npz [--seeds 1,2,3]

Surrey-model databases of ``--sets`` (default 12x6) with 25% of the identities permuted, in three
cases: fully registered, 10% missing, 10% missing + 5% corrupt (simulated scans); each for the
generator and its harder variant (``spatial_variation=1``: expressions that differ per identity in
space). ``RMMTrainer(RMMConfig(relabel=True, seed=s))`` relabels each; reported per case and summed
over seeds: permuted identities restored and correctly labelled identities changed
(:func:`rmm_torch.metrics.relabelling_outcome`, registered and corrupt inputs judged).
``--builtin``: the package's own faces (:func:`rmm_torch.synthetic.builtin_face_model`) instead of
the Surrey model; ``--relabelling KEY=VALUE`` (repeatable): a relabelling setting for every fit
(e.g. ``misfit_drop=0.2``; the value is read as YAML: numbers, booleans, lists).
"""
from __future__ import annotations

import argparse
import logging

import yaml

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.metrics import relabelling_outcome
from rmm_torch.synthetic import builtin_face_model, load_sfm, make_database

from _constants import set_constant

RELABEL_MODULES = ("rmm_torch.relabel.passes", "rmm_torch.relabel.search", "rmm_torch.relabel.misfit")

CASES = (("registered", 0.0, 0.0), ("10% missing", 0.1, 0.0), ("10% missing + 5% corrupt", 0.1, 0.05))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sfm", default="../shared/data/sfm_face_3448.npz")
    ap.add_argument("--sets", default="12x6")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--permuted", type=float, default=0.25)
    ap.add_argument("--builtin", action="store_true", help="the package's own faces instead of the Surrey model")
    ap.add_argument("--relabelling", action="append", default=[], metavar="KEY=VALUE",
                    help="a relabelling setting for every fit, or one of its constants in upper case "
                    "(e.g. MISFIT_OVERRIDE=0.6); repeatable")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    overrides = {}
    for item in args.relabelling:
        key, sep, value = item.partition("=")
        if not sep or not key:
            ap.error(f"--relabelling takes KEY=VALUE, got {item!r}")
        if key.isupper():  # a constant, not a setting
            set_constant(RELABEL_MODULES, key, yaml.safe_load(value))
        else:
            overrides[key] = yaml.safe_load(value)
    source = builtin_face_model() if args.builtin else load_sfm(args.sfm)
    print(f"{'set':>6} {'variant':>8} {'case':>26} {'restored':>10} {'correct changed':>16}", flush=True)
    for spec in args.sets.split(","):
        d2, d3 = (int(v) for v in spec.split("x"))
        for variant, spatial in (("plain", 0.0), ("harder", 1.0)):
            for name, missing, corrupt in CASES:
                total = {"permuted": 0, "restored": 0, "correct": 0, "correct_changed": 0}
                for seed in (int(s) for s in args.seeds.split(",")):
                    syn = make_database(source, d2, d3, missing_rate=missing, corrupt_rate=corrupt,
                                        permuted_rate=args.permuted, seed=seed, performance_noise=0.25,
                                        spatial_variation=spatial)
                    db = syn.database
                    result = RMMTrainer(RMMConfig(relabel=True, seed=seed, relabelling=overrides)).fit(db)
                    outcome = relabelling_outcome(result.permutation, syn.true_permutation, ~db.missing)
                    total = {k: total[k] + outcome[k] for k in total}
                print(f"{spec:>6} {variant:>8} {name:>26} {total['restored']:>4} of {total['permuted']:<3} "
                      f"{total['correct_changed']:>8} of {total['correct']:<3}", flush=True)


if __name__ == "__main__":
    main()
