"""Vertex-correspondence benchmark on Surrey-model databases with simulated drift.

    python scripts/bench_correspondence.py --sfm ../shared/data/sfm_face_3448.npz --out bench_correspondence

For every set (``--sets``: d2 x d3 and share drifted), drift size (``--drift-mm``: the largest
displacement of the field; the mean it gives is measured and reported) and generator
(``--variants``: ``plain``, the Surrey-model generator with per-shape performance noise 0.25, and
``harder``, expressions that also differ per identity in space), a database is drawn with
:func:`rmm_torch.synthetic.make_database`; its drifted shapes slide over their own surface
(:func:`rmm_torch.synthetic.simulate_drift`). ``RMMTrainer(RMMConfig(vertex_correspondence=True,
correspondence={"criterion": ...}))`` (``--criteria``, default ``prediction``) then corrects them.
Reported per run, after aligning each result to its input's surface
(:func:`rmm_torch.metrics.correspondence_errors`):

* mean distance to the true corresponding vertex of the drifted shapes, before and after;
* mean movement of the undrifted shapes;
* mean / max distance of the moved vertices to the input mesh surface;
* model quality: components for 90% of the variance and leave-one-out generalization (mean over
  components) per mode, for the truth, the drifted input and the result;
* time per shape visit (all registered shapes, every outer iteration) and per moved shape.

``--bound`` runs no correction: per set it measures what registration to the prediction can reach at
best. For each drifted shape, the tangential error (along the true shape's surface) of its
prediction from all the other shapes, and from the undrifted ones only (an oracle's choice); a
shape slid exactly onto its prediction keeps that error. And the least error of a blend of the
input (off by its drift a) and the prediction (off by P), if the two were independent:
a P / sqrt(a^2 + P^2) per shape.

Also the cost of one spline evaluation of all n vertices with its gradient: the local evaluator
(O(n K)) against the dense O(n^2) evaluation the original does. Writes ``correspondence.json`` and
``correspondence.md``. ``--sfm`` absent: the built-in face.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from rmm_torch.io import load_database
from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.correspondence import LocalSpline, SplineBasis
from rmm_torch.metrics import compactness_curve, components_for, correspondence_errors, generalization_curve, surface_distance
from rmm_torch.synthetic import builtin_face_model, load_sfm, make_database

from _constants import set_constant

CORRESPONDENCE_MODULES = ("rmm_torch.correspondence.stage", "rmm_torch.correspondence.prediction",
                          "rmm_torch.correspondence.problem", "rmm_torch.correspondence.spline")


def evaluation_cost(source, repeat: int = 20) -> dict:
    p = torch.from_numpy(source.texcoords)
    basis = SplineBasis(p)
    tps = basis.fit(torch.from_numpy(source.mean))
    local = LocalSpline(tps, basis.tree, 16)
    a = p + 1e-4
    g = torch.randn(p.shape[0], 3, dtype=torch.float64)
    t = time.perf_counter()
    for _ in range(repeat):
        v, vjp = local.value_and_vjp(a)
        vjp(g)
    t_local = (time.perf_counter() - t) / repeat
    t = time.perf_counter()
    for _ in range(3):
        tps.evaluate(a)
        torch.einsum("ncu,nc->nu", tps.jacobian(a), g)
    t_dense = (time.perf_counter() - t) / 3
    t = time.perf_counter()
    local.recentre(a)
    t_expand = time.perf_counter() - t
    t = time.perf_counter()
    SplineBasis(p)
    t_factor = time.perf_counter() - t
    return {"n": int(p.shape[0]), "local_eval_grad_ms": 1e3 * t_local, "dense_eval_grad_ms": 1e3 * t_dense,
            "ratio": t_dense / t_local, "full_expansion_ms": 1e3 * t_expand, "factorisation_s": t_factor}


def model_quality(shapes: torch.Tensor) -> dict:
    """Components for 90% and mean leave-one-out generalization error (mm) per mode."""
    comp = compactness_curve(shapes)
    out = {}
    for mode, d in (("identity", shapes.shape[0]), ("expression", shapes.shape[1])):
        ks = list(range(1, d - 1)) or [1]
        out[mode] = {"components_for_90": components_for(comp[mode]),
                     "generalization_mm": float(np.mean(generalization_curve(shapes, mode, ks)["error"]))}
    return out


def drifted_database(source, d2: int, d3: int, drifted: float, drift_mm: float, variant: str, seed: int):
    """The benchmark's database (module docstring): ``variant`` plain or harder, ``drifted`` of its
    registered shapes slid by a field of up to ``drift_mm``."""
    return make_database(source, d2, d3, drifted_rate=drifted, drift_mm=drift_mm, seed=seed,
                         performance_noise=0.25 if variant == "plain" else 0.0,
                         spatial_variation=1.0 if variant == "harder" else 0.0)


def run_one(source, d2: int, d3: int, drifted: float, drift_mm: float, variant: str, criterion: str, seed: int,
            overrides: dict = None) -> dict:
    syn = drifted_database(source, d2, d3, drifted, drift_mm, variant, seed)
    db = syn.database
    cfg = RMMConfig(vertex_correspondence=True, outer_iterations=2, seed=seed,
                    correspondence={"criterion": criterion, **(overrides or {})})
    t0 = time.perf_counter()
    result = RMMTrainer(cfg).fit(db)
    seconds = time.perf_counter() - t0
    corr = correspondence_errors(result.shapes, db.shapes, syn.truth, db.registered, db.faces)
    mask = syn.drifted[db.registered].numpy()
    before, after, moved = (np.array(corr[k]) for k in ("before", "after", "moved"))
    surface, surface_max = np.array(corr["surface"]), np.array(corr["surface_max"])
    slots = [tuple(x) for x in db.registered.nonzero().tolist()]
    if criterion == "prediction":
        rep = result.correspondence
        visits = len(slots) * len(rep.iterations)
        moved_slots = [k for k, s in enumerate(slots) if s in rep.moved]
    else:
        visits = sum(h.get("correspondence_shapes", 0) for h in result.history)
        moved_slots = list(np.flatnonzero(moved > 1e-6))
    # the drifted inputs lie on the true shapes' spline surfaces, not on their triangles: the measure's own floor
    floor = [float(surface_distance(db.shapes[s].numpy(), syn.truth[s].numpy(), db.faces.numpy()).mean())
             for s in map(tuple, syn.drifted.nonzero().tolist())]
    row = {"set": f"{d2}x{d3}", "input_surface_mean_mm": float(np.mean(floor)), "drifted_share": drifted, "drift_mm_peak": drift_mm, "variant": variant,
           "criterion": criterion, "drifted_shapes": int(mask.sum()),
           "error_before_mm": float(before[mask].mean()), "error_after_mm": float(after[mask].mean()),
           "undrifted_moved_mm": float(moved[~mask].mean()), "undrifted_moved_max_mm": float(moved[~mask].max()),
           "shapes_moved": len(moved_slots), "drifted_moved": int(mask[moved_slots].sum()) if moved_slots else 0,
           "surface_mean_mm": float(surface[moved_slots].mean()) if moved_slots else 0.0,
           "surface_max_mm": float(surface_max[moved_slots].max()) if moved_slots else 0.0,
           "seconds": seconds, "seconds_per_visit": seconds / max(visits, 1),
           "quality": {"truth": model_quality(syn.truth), "input": model_quality(db.shapes),
                       "result": model_quality(result.shapes)}}
    row["reduction"] = 1 - row["error_after_mm"] / row["error_before_mm"]
    if criterion == "prediction":
        row["skipped"] = result.correspondence.skipped
        row["iterations"] = [{k: v for k, v in it.items() if k not in ("moved", "rejected")} |
                             {"moved": len(it["moved"]), "rejected": len(it["rejected"])}
                             for it in result.correspondence.iterations]
    return row


def prediction_bound(source, d2: int, d3: int, drifted: float, drift_mm: float, variant: str, seed: int) -> dict:
    """``--bound`` (module docstring): the drifted shapes' mean errors (mm) before, slid onto their
    prediction (from all others / from the undrifted only) and blended at best."""
    from rmm_torch.completion import SelfValidator
    from rmm_torch.geometry import vertex_normals
    from rmm_torch.completion import predict_slot
    from rmm_torch.completion.stage import EstimateSettings

    syn = drifted_database(source, d2, d3, drifted, drift_mm, variant, seed)
    db = syn.database
    est = EstimateSettings()  # the validator as the stage builds it
    validator = SelfValidator(db, est.validation_folds, est.validation_fraction, seed, score="rms")
    estimator = validator.choose().chosen
    drifted_slots = [tuple(x) for x in syn.drifted.nonzero().tolist()]
    rows = []
    for slot in drifted_slots:
        truth = syn.truth[slot].to(torch.float64)
        normals = torch.from_numpy(vertex_normals(truth.numpy(), db.faces.numpy()))

        def tangential(x):
            d = x - truth
            return float((d - (d * normals).sum(1, keepdim=True) * normals).norm(dim=1).mean())

        a = float((db.shapes[slot].to(torch.float64) - truth).norm(dim=1).mean())
        p_all = tangential(predict_slot(validator, estimator, slot))
        p_clean = tangential(predict_slot(validator, estimator, slot, tuple(x for x in drifted_slots if x != slot)))
        rows.append((a, p_all, p_clean, a * p_all / (a * a + p_all * p_all) ** 0.5))
    m = np.mean(rows, axis=0)
    return {"set": f"{d2}x{d3}", "drifted_share": drifted, "variant": variant, "estimator": str(estimator),
            "error_before_mm": m[0], "onto_prediction_mm": m[1], "onto_clean_prediction_mm": m[2],
            "best_blend_mm": m[3]}


def run_example(folder: str, drifted: float, drift_mm: float, seed: int, overrides: dict = None) -> dict:
    """Real faces: the original tool's example with ``drifted`` of its registered shapes slid by a
    simulated drift (their input is the truth), corrected by the default criterion; and one outer
    iteration of each criterion on the example as it is, timed."""
    from rmm_torch.synthetic import simulate_drift

    db = load_database(folder)
    slots = db.registered.nonzero().tolist()
    rng = np.random.default_rng(seed)
    chosen = [slots[k] for k in rng.choice(len(slots), size=max(1, round(drifted * len(slots))), replace=False)]
    shapes = db.shapes.clone()
    for i, e in chosen:
        shapes[i, e] = torch.from_numpy(simulate_drift(db.shapes[i, e][None].numpy(), db.texcoords.numpy(),
                                                       db.faces.numpy(), rng, drift_mm)[0])
    import dataclasses

    drifted_db = dataclasses.replace(db, shapes=shapes)
    mask = torch.zeros_like(db.registered)
    for i, e in chosen:
        mask[i, e] = True
    t0 = time.perf_counter()
    cfg = RMMConfig(vertex_correspondence=True, outer_iterations=0, seed=seed, correspondence=dict(overrides or {}))
    result = RMMTrainer(cfg).fit(drifted_db)
    seconds = time.perf_counter() - t0
    corr = correspondence_errors(result.shapes, shapes, db.shapes, db.registered, db.faces)
    m = mask[db.registered].numpy()
    before, after, moved = (np.array(corr[k]) for k in ("before", "after", "moved"))
    rep = result.correspondence
    row = {"drifted": [db.slot_name(i, e) for i, e in chosen], "error_before_mm": float(before[m].mean()),
           "error_after_mm": float(after[m].mean()), "undrifted_moved_mm": float(moved[~m].mean()),
           "shapes_moved": len(rep.moved), "skipped": rep.skipped, "seconds": seconds,
           "iterations": [{k: v for k, v in it.items() if k not in ("moved", "rejected")} |
                          {"moved": len(it["moved"])} for it in rep.iterations]}
    timing = {}
    for criterion in ("prediction", "paper"):
        cfg = RMMConfig(vertex_correspondence=True, outer_iterations=1, seed=seed,
                        correspondence={"criterion": criterion, "iterations": 1})
        t0 = time.perf_counter()
        res = RMMTrainer(cfg).fit(db)
        if criterion == "prediction" and not res.correspondence.iterations:  # the stage said why it did not run
            timing[criterion] = {"fit_seconds": time.perf_counter() - t0, "skipped": res.correspondence.skipped}
            continue
        timing[criterion] = {"fit_seconds": time.perf_counter() - t0,
                             "outer_iteration_seconds": (res.correspondence.iterations[0]["seconds"]
                                                         if criterion == "prediction" else res.history[0]["seconds"])}
    row["timing"] = timing
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sfm", default=None)
    ap.add_argument("--sets", default="12x7:0.5,20x7:0.3,40x10:0.3", help="d2xd3:share drifted, comma-separated")
    ap.add_argument("--drift-mm", default="7,14", help="largest drift displacements, comma-separated")
    ap.add_argument("--variants", default="plain,harder")
    ap.add_argument("--criteria", default="prediction")
    ap.add_argument("--extra", default="20x7:0.3:3:plain", help="further runs d2xd3:share:drift_mm:variant "
                    "(default: the earlier benchmark's set, 0.85 mm mean drift)")
    ap.add_argument("--example", default=None, help="the original tool's example folder (real faces): "
                    "30%% of its registered shapes drifted by up to 7 mm, and both criteria timed")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a correspondence setting for every run (e.g. threshold=2.5), or one of its "
                    "constants in upper case (e.g. BLEND=1, SUSPECT=0); repeatable")
    ap.add_argument("--out", default="bench_correspondence")
    ap.add_argument("--bound", action="store_true", help="no correction: what registration to the prediction can reach")
    args = ap.parse_args(argv)
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            ap.error(f"--set {item!r}: expected KEY=VALUE")
        try:
            overrides[key] = int(value)
        except ValueError:
            try:
                overrides[key] = float(value)
            except ValueError:
                overrides[key] = value
    for key in [k for k in overrides if k.isupper()]:  # a constant, not a setting
        set_constant(CORRESPONDENCE_MODULES, key, overrides.pop(key))
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    source = load_sfm(args.sfm) if args.sfm else builtin_face_model()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cost = evaluation_cost(source)
    print(f"spline evaluation + gradient of all {cost['n']} vertices: local {cost['local_eval_grad_ms']:.2f} ms, "
          f"dense {cost['dense_eval_grad_ms']:.1f} ms ({cost['ratio']:.0f}x); full re-expansion "
          f"{cost['full_expansion_ms']:.0f} ms; factorisation {cost['factorisation_s']:.2f} s")
    jobs = []
    for item in filter(None, args.sets.split(",")):
        size, share = item.split(":")
        d2, d3 = map(int, size.split("x"))
        for drift in map(float, args.drift_mm.split(",")):
            for variant in args.variants.split(","):
                jobs.append((d2, d3, float(share), drift, variant))
    for item in filter(None, args.extra.split(",")):
        size, share, drift, variant = item.split(":")
        d2, d3 = map(int, size.split("x"))
        jobs.append((d2, d3, float(share), float(drift), variant))
    if args.bound:
        rows = []
        for d2, d3, share, drift, variant in jobs:
            b = prediction_bound(source, d2, d3, share, drift, variant, args.seed)
            rows.append(b)
            change = {k: 100 * (b[k] / b["error_before_mm"] - 1)
                      for k in ("onto_prediction_mm", "onto_clean_prediction_mm", "best_blend_mm")}
            print(f"{b['set']} {100 * share:.0f}% drifted, {variant}, drift {b['error_before_mm']:.2f} mm, predictions by "
                  f"{b['estimator']}: onto the prediction {b['onto_prediction_mm']:.2f} ({change['onto_prediction_mm']:+.0f}%), "
                  f"onto the prediction from the undrifted only {b['onto_clean_prediction_mm']:.2f} "
                  f"({change['onto_clean_prediction_mm']:+.0f}%), best blend if independent {b['best_blend_mm']:.2f} "
                  f"({change['best_blend_mm']:+.0f}%)", flush=True)
        (out / "correspondence_bound.json").write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))
        return
    rows = []
    lines = [f"# Vertex correspondence, {source.name}, seed {args.seed}", "",
             "| set | drifted | drift mean (mm) | generator | criterion | drifted error before -> after (mm) | change | "
             "undrifted moved mean / max (mm) | moved (drifted) | surface mean / max (mm) [drifted input's] | "
             "components 90% id/exp: truth, input, result | generalization id/exp (mm): truth, input, result | "
             "s per visit |", "|" + "---|" * 13]
    for d2, d3, share, drift, variant in jobs:
        for criterion in args.criteria.split(","):
            r = run_one(source, d2, d3, share, drift, variant, criterion, args.seed, overrides)
            rows.append(r)
            q = r["quality"]
            comps = ", ".join(f"{q[k]['identity']['components_for_90']}/{q[k]['expression']['components_for_90']}"
                              for k in ("truth", "input", "result"))
            gens = ", ".join(f"{q[k]['identity']['generalization_mm']:.3f}/{q[k]['expression']['generalization_mm']:.3f}"
                             for k in ("truth", "input", "result"))
            lines.append(f"| {r['set']} | {100 * share:.0f}% | {r['error_before_mm']:.2f} | {variant} | {criterion} | "
                         f"{r['error_before_mm']:.3f} -> {r['error_after_mm']:.3f} | {-100 * r['reduction']:+.0f}% | "
                         f"{r['undrifted_moved_mm']:.3f} / {r['undrifted_moved_max_mm']:.2f} | "
                         f"{r['shapes_moved']} ({r['drifted_moved']} of {r['drifted_shapes']}) | "
                         f"{r['surface_mean_mm']:.3f} / {r['surface_max_mm']:.2f} [{r['input_surface_mean_mm']:.3f}] | "
                         f"{comps} | {gens} | "
                         f"{r['seconds_per_visit']:.2f} |")
            print(lines[-1], flush=True)
            (out / "correspondence.json").write_text(json.dumps({"args": vars(args), "cost": cost, "rows": rows},
                                                                indent=1))
    example = None
    if args.example:
        example = run_example(args.example, 0.3, 7.0, args.seed, overrides)
        lines += ["", f"Real example ({args.example}): {', '.join(example['drifted'])} drifted; their error "
                  f"{example['error_before_mm']:.3f} -> {example['error_after_mm']:.3f} mm, undrifted moved "
                  f"{example['undrifted_moved_mm']:.3f} mm, {example['shapes_moved']} shapes moved"
                  + (f" ({example['skipped']})" if example["skipped"] else "") + f", {example['seconds']:.0f} s; "
                  + "; ".join(f"criterion {c}: skipped ({t['skipped']})" if "skipped" in t else
                              f"one outer iteration of criterion {c}: {t['outer_iteration_seconds']:.1f} s"
                              for c, t in example["timing"].items())]
        print(lines[-1], flush=True)
        (out / "correspondence.json").write_text(json.dumps({"args": vars(args), "cost": cost, "rows": rows,
                                                             "example": example}, indent=1))
    lines += ["", f"spline evaluation + gradient (n = {cost['n']}): local {cost['local_eval_grad_ms']:.2f} ms, "
              f"dense {cost['dense_eval_grad_ms']:.1f} ms ({cost['ratio']:.0f}x); full re-expansion "
              f"{cost['full_expansion_ms']:.0f} ms"]
    (out / "correspondence.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
