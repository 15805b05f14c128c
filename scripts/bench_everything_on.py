"""Every stage on at once: does turning everything on make anything worse?

    python scripts/bench_everything_on.py --sfm ../shared/data/sfm_face_3448.npz --sizes 12x7,20x7,50x7

Per generator (``--variants``: plain, performance noise 0.25; harder, spatial variation 1), size and
seed, one Surrey-model database with 10% missing, 5% corrupt (simulated scans), 25% of the identities
permuted and 20% of the registered shapes drifted (a smooth field of up to ``--drift-mm``), and its
drift-free twin (the same draw without the drift: :func:`rmm_torch.synthetic.make_database` draws the
drift last). The drifted one is fitted with every stage on (relabelling, scans, the audit, vertex
correspondence) and once more without the correspondence stage ("stage off": what the stage itself
changes), the twin with the same settings but no correspondence stage. Reported per database:

* the registered shapes' correspondence error (mean distance to the true corresponding vertex, after
  aligning each result to its input's surface, :func:`rmm_torch.metrics.correspondence_errors`):
  before (the input) and after; the undrifted shapes' mean movement;
* relabelling: permuted identities restored, with and without the drift (and correct ones broken);
* completion: the unknown slots' (missing and corrupt) mean per-vertex error: every stage on, stage off,
  drift-free;
* each fit's seconds and the correspondence stage's.

``--order before`` runs the correspondence stage first instead (before the estimate, relabelling and
the audit, gated by its own audit of the input shapes): the measurement behind the stage order.
Writes ``everything_on.json`` and ``everything_on.md`` into ``--out``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import rmm_torch.trainer as trainer
from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.correspondence.stage import CorrespondenceStage
from rmm_torch.metrics import completion_errors, correspondence_errors, relabelling_outcome
from rmm_torch.synthetic import builtin_face_model, load_sfm, make_database


def _correspondence_first(build):
    """``build_stages`` with the correspondence stage moved to the front (``--order before``)."""
    def build_stages(cfg, logger):
        stages = build(cfg, logger)
        return sorted(stages, key=lambda s: not isinstance(s, CorrespondenceStage))
    return build_stages


def draw(source, d2, d3, variant, seed, drifted, drift_mm):
    return make_database(source, d2, d3, missing_rate=0.1, corrupt_rate=0.05, permuted_rate=0.25,
                         drifted_rate=drifted, drift_mm=drift_mm, seed=seed,
                         performance_noise=0.25 if variant == "plain" else 0.0,
                         spatial_variation=1.0 if variant == "harder" else 0.0)


def fit(syn, correspondence: bool, seed: int, threads: int, outer: int) -> dict:
    db = syn.database
    cfg = RMMConfig(relabel=True, use_scans=True, vertex_correspondence=correspondence, seed=seed,
                    outer_iterations=outer, runtime={"threads": threads})
    started = time.perf_counter()
    result = RMMTrainer(cfg).fit(db)
    seconds = time.perf_counter() - started
    shapes = result.in_input_order()
    corr = correspondence_errors(shapes, db.shapes, syn.truth, db.registered, db.faces)
    drifted = syn.drifted[db.registered].numpy()
    moved = np.array(corr["moved"])
    judged = db.registered | db.corrupt
    outcome = relabelling_outcome(result.permutation, syn.true_permutation, judged)
    unknown = completion_errors(shapes, syn.truth, ~db.registered)
    rep = result.correspondence
    return {"seconds": seconds, "correspondence_seconds": result.stage_seconds.get("correspondence", 0.0),
            "correspondence_before_mm": float(np.mean(corr["before"])),
            "correspondence_after_mm": float(np.mean(corr["after"])),
            "undrifted_moved_mm": float(moved[~drifted].mean()) if (~drifted).any() else 0.0,
            "moved": len(rep.moved) if rep else 0,
            "moved_drifted": sum(bool(syn.drifted[s]) for s in rep.moved) if rep else 0,
            "correspondence_skipped": rep.skipped if rep else "",
            **outcome, "completion_mean_mm": unknown["mean"], "completion_median_mm": unknown["median"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sfm", default=None, help="the Surrey model npz (absent: the built-in face)")
    ap.add_argument("--sizes", default="12x7,20x7,50x7")
    ap.add_argument("--variants", default="plain,harder")
    ap.add_argument("--seeds", default="1")
    ap.add_argument("--drift-mm", type=float, default=7.0, help="the drift field's largest displacement")
    ap.add_argument("--outer-iterations", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--order", choices=("after", "before"), default="after",
                    help="the correspondence stage after the audit (the trainer's order) or first")
    ap.add_argument("--out", default="bench_everything_on")
    args = ap.parse_args(argv)
    if args.order == "before":
        trainer.build_stages = _correspondence_first(trainer.build_stages)
    source = load_sfm(args.sfm) if args.sfm else builtin_face_model()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for variant in args.variants.split(","):
        for size in args.sizes.split(","):
            d2, d3 = map(int, size.split("x"))
            for seed in map(int, args.seeds.split(",")):
                drifted = draw(source, d2, d3, variant, seed, 0.2, args.drift_mm)
                on = fit(drifted, True, seed, args.threads, args.outer_iterations)
                off = fit(drifted, False, seed, args.threads, args.outer_iterations)
                free = fit(draw(source, d2, d3, variant, seed, 0.0, args.drift_mm), False, seed, args.threads,
                           args.outer_iterations)
                rows.append({"variant": variant, "size": size, "seed": seed, "order": args.order,
                             "everything_on": on, "stage_off": off, "drift_free": free})
                print(f"{variant} {size} seed {seed}: correspondence {on['correspondence_before_mm']:.3f} -> "
                      f"{on['correspondence_after_mm']:.3f} mm (undrifted moved {on['undrifted_moved_mm']:.3f}, "
                      f"{on['moved']} moved, {on['moved_drifted']} of them drifted); restored {on['restored']} of "
                      f"{on['permuted']} (stage off {off['restored']}, drift-free {free['restored']} of {free['permuted']}); "
                      f"completion {on['completion_mean_mm']:.3f} mm (stage off {off['completion_mean_mm']:.3f}, "
                      f"drift-free {free['completion_mean_mm']:.3f}, "
                      f"{on['completion_mean_mm'] / free['completion_mean_mm'] - 1:+.1%}); "
                      f"{on['seconds']:.0f} s (correspondence {on['correspondence_seconds']:.0f} s), "
                      f"drift-free {free['seconds']:.0f} s", flush=True)
                (out / "everything_on.json").write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))
    table = [[r["variant"], r["size"], r["seed"],
              f"{r['everything_on']['correspondence_before_mm']:.3f} -> {r['everything_on']['correspondence_after_mm']:.3f}",
              f"{r['everything_on']['undrifted_moved_mm']:.3f}",
              f"{r['everything_on']['moved']} ({r['everything_on']['moved_drifted']})",
              f"{r['everything_on']['restored']} / {r['stage_off']['restored']} / {r['drift_free']['restored']} of "
              f"{r['everything_on']['permuted']}",
              f"{r['everything_on']['correct_changed']} / {r['drift_free']['correct_changed']}",
              f"{r['everything_on']['completion_mean_mm']:.3f} / {r['stage_off']['completion_mean_mm']:.3f} / "
              f"{r['drift_free']['completion_mean_mm']:.3f} "
              f"({r['everything_on']['completion_mean_mm'] / r['drift_free']['completion_mean_mm'] - 1:+.1%})",
              f"{r['everything_on']['seconds']:.0f} / {r['drift_free']['seconds']:.0f}"] for r in rows]
    header = ["generator", "size", "seed", "registered correspondence error before -> after (mm)",
              "undrifted moved (mm)", "moved (drifted)", "restored: on / stage off / drift-free",
              "correct broken: on / drift-free", "completion mean (mm): on / stage off / drift-free (on vs drift-free)",
              "seconds: on / drift-free"]
    lines = [f"# Everything on, correspondence stage {args.order}", "", "| " + " | ".join(header) + " |",
             "|" + "---|" * len(header)] + ["| " + " | ".join(map(str, row)) + " |" for row in table]
    (out / "everything_on.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
