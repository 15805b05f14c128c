"""Scale benchmark: time and peak memory per stage of the default completion on a large database.

    python scripts/bench_scale.py --identities 938 --expressions 20 --grid 161 --dtype float32
    python scripts/bench_scale.py --identities 200 --expressions 20 --grid 117 --dtype float32
    python scripts/bench_scale.py --sweep 50x20,200x20,800x20 --grid 60      # growth with N = d2 d3

Draws a d2 x d3 database of grid^2-vertex faces from the built-in generator (grid 161: 25 921
vertices, FaceScape's ~26k; grid 117: 13 689; performance noise 0.25, ``--spatial`` for the
harder variant) with ``--missing`` of the slots hidden, straight into a ``--dtype`` tensor, and
runs the stages of ``completion=auto`` (what ``RMMTrainer.fit`` runs on such a database: no
scans, no relabelling, no shape-wise pass) one by one:

* database: ``FaceDatabase`` construction and checks;
* self-validation: the seeded identity subset (``completion.validation.VALIDATION_MAX_SHAPES``), its Gram
  matrix and the rank search;
* completion: the whole database's Gram matrix (streamed), the interaction EM at the chosen
  ranks, the unknown shapes;
* model: HOSVD of the completed tensor (streamed mode covariances and core);
* with ``--shape-wise K``: a whole ``RMMTrainer.fit`` with the additive start and one iteration
  of the shape-wise E_C + w_R E_R pass over the missing shapes (K evaluations each), each of its
  stages measured on its own: with ``--corrupt C`` also C registered slots turned into corrupt
  ones with simulated scans (:func:`rmm_torch.synthetic.with_simulated_scan`: resampled,
  occluded, noisy, misaligned) for the scan stage, with ``--relabel`` the relabelling stage; then
  writing the outputs the CLI writes (``model.npz``, ``shapes.npz`` and, with ``--write-meshes``,
  one OFF mesh per slot) into a temporary folder. ``--fit-only`` skips the default completion's
  stages and measures this fit alone:

    python scripts/bench_scale.py --identities 200 --expressions 20 --grid 117 --dtype float32 \
        --shape-wise 10 --corrupt 20 --relabel --write-meshes --fit-only

For each stage: seconds and peak resident memory (sampled every 20 ms from /proc/self/statm; freed
memory is returned to the system between stages, ``malloc_trim``, so a peak is the stage's own),
also as a multiple of the data tensor's size; and the median error of the completed shapes
against the truth. ``--sweep`` runs each size in a fresh process and reports the default
completion's total seconds and the growth exponent between sizes.
"""
from __future__ import annotations

import argparse
import ctypes
import json
import logging
import math
import os
import subprocess
import sys
import threading
import time

import numpy as np
import torch

from rmm_torch import FaceDatabase
from rmm_torch.completion import SelfValidator, complete, validation_identities
from rmm_torch.completion.validation import MARGIN, VALIDATION_MAX_SHAPES
from rmm_torch.model import MultilinearModel
from rmm_torch.completion.stage import EstimateSettings
from rmm_torch.synthetic import removable_mask, builtin_face_model, draw_tensor

PAGE = os.sysconf("SC_PAGE_SIZE")
_LIBC = ctypes.CDLL("libc.so.6")


class PeakMemory:
    """Peak resident memory (GB) of this process since the last :meth:`reset`, sampled in a thread."""

    def __init__(self, interval: float = 0.02):
        self.peak, self.interval = 0.0, interval
        threading.Thread(target=self._run, daemon=True).start()

    @staticmethod
    def now() -> float:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * PAGE / 2 ** 30

    def _run(self):
        while True:
            self.peak = max(self.peak, self.now())
            time.sleep(self.interval)

    def reset(self) -> float:
        """The peak since the last reset; then the allocator returns freed memory to the system
        (``malloc_trim``), so the next stage's peak is its own and not what an earlier one left."""
        peak = max(self.peak, self.now())
        _LIBC.malloc_trim(0)
        self.peak = self.now()
        return peak


def run_one(args) -> dict:
    torch.set_num_threads(args.threads or torch.get_num_threads())
    memory = PeakMemory()
    baseline = memory.reset()  # the interpreter, torch and numpy, before any data
    d2, d3 = args.identities, args.expressions
    dtype = np.float32 if args.dtype == "float32" else np.float64
    stages, t = {}, time.perf_counter()

    def stage(name):
        nonlocal t
        now = time.perf_counter()
        stages[name] = {"seconds": now - t, "peak_gb": memory.reset()}
        print(f"  {name}: {now - t:.1f} s, peak {stages[name]['peak_gb']:.2f} GB", flush=True)
        t = time.perf_counter()

    source = builtin_face_model(grid=args.grid)
    n = source.mean.shape[0]
    shapes = draw_tensor(source, d2, d3, seed=0, performance_noise=0.25, spatial_variation=args.spatial, dtype=dtype)
    rng = np.random.default_rng(7919)
    unknown = removable_mask(np.ones((d2, d3), bool), int(round(args.missing * d2 * d3)), rng)
    truth = torch.from_numpy(shapes[unknown].copy())  # the hidden shapes only, not a second tensor
    shapes[unknown] = np.nan
    tensor_gb = shapes.nbytes / 2 ** 30
    print(f"{d2} x {d3} x {n} vertices ({args.dtype}, {tensor_gb:.2f} GB), {int(unknown.sum())} missing, "
          f"{torch.get_num_threads()} threads", flush=True)
    stage("draw")
    db = FaceDatabase(torch.from_numpy(shapes), torch.from_numpy(~unknown), torch.from_numpy(source.faces),
                      source=f"scale[{d2}x{d3}x{n}]")
    stage("database")
    report, errors = None, None
    if not args.fit_only:
        settings = EstimateSettings()
        identities = validation_identities(db.registered, VALIDATION_MAX_SHAPES, 0)
        validator = SelfValidator(db, settings.validation_folds, settings.validation_fraction, 0,
                                  MARGIN, identities, settings.validation_score)
        report = validator.choose()
        del validator
        stage("self-validation")
        completed = complete(db, report.chosen)
        stage("completion")
        model = MultilinearModel.from_tensor(completed, db.faces)
        del model
        stage("model")
        errors = (completed[torch.from_numpy(unknown)].double() - truth.double()).norm(dim=-1)
        del completed
    if args.shape_wise:
        fit_stages(args, db, source, memory, stages)
    return {"identities": d2, "expressions": d3, "vertices": n, "dtype": args.dtype, "tensor_gb": tensor_gb,
            "missing": int(unknown.sum()), "chosen": str(report.chosen) if report else None,
            "validated_identities": (report.identities or d2) if report else None,
            "median_error_mm": float(errors.median()) if report else None,
            "validated_median_error_mm": report.estimated_median_error if report else None, "stages": stages,
            "threads": torch.get_num_threads(), "baseline_gb": baseline}


def fit_stages(args, db: FaceDatabase, source, memory: PeakMemory, stages: dict) -> None:
    """A whole ``RMMTrainer.fit`` (additive start, one shape-wise iteration, optional scans and
    relabelling) and the CLI's outputs, each stage's seconds and peak recorded into ``stages``."""
    import dataclasses
    import tempfile
    from pathlib import Path

    from rmm_torch import RMMConfig, RMMTrainer
    from rmm_torch.completion.stage import EstimateStage
    from rmm_torch.io.reference_layout import write_shapes
    from rmm_torch.relabel.stage import RelabelStage
    from rmm_torch.scans.stage import ScanStage
    from rmm_torch.shapewise import ShapeWiseStage
    from rmm_torch.synthetic import simulate_scan

    def timed(name, fn):
        def run(*a, **k):
            memory.reset()
            t0 = time.perf_counter()
            out = fn(*a, **k)
            seconds, peak = time.perf_counter() - t0, memory.reset()
            previous = stages.get(name, {"seconds": 0.0, "peak_gb": 0.0})
            stages[name] = {"seconds": previous["seconds"] + seconds, "peak_gb": max(previous["peak_gb"], peak)}
            print(f"  {name}: {seconds:.1f} s, peak {peak:.2f} GB", flush=True)
            return out
        return run

    # corrupt slots made in place (with_simulated_scan copies the database for each)
    rng = np.random.default_rng(11)
    registered, scans = db.registered.clone(), {}
    slots = db.registered.nonzero().tolist()
    for k in rng.choice(len(slots), size=args.corrupt, replace=False):
        i, e = slots[k]
        scans[(i, e)] = simulate_scan(db.shapes[i, e].numpy(), source.faces, source.landmark_indices, rng,
                                      name=f"{db.slot_name(i, e)} (simulated scan)")[0]
        registered[i, e] = False
        db.shapes[i, e] = float("nan")
    db = dataclasses.replace(db, registered=registered, scans=scans,
                             landmark_indices=torch.from_numpy(source.landmark_indices))
    patches = [(EstimateStage, "run", "fit: initial estimate (additive)"),
               (ScanStage, "run", f"fit: scans ({args.corrupt} corrupt)"),
               (ShapeWiseStage, "run", f"fit: shape-wise pass (1 iteration, {args.shape_wise} evaluations)"),
               (RelabelStage, "run", "fit: relabelling")]
    saved = [(owner, attr, getattr(owner, attr)) for owner, attr, _ in patches]
    for owner, attr, name in patches:
        setattr(owner, attr, timed(name, getattr(owner, attr)))
    from_tensor = MultilinearModel.from_tensor
    MultilinearModel.from_tensor = staticmethod(timed("fit: model", from_tensor))
    try:
        memory.reset()
        result = RMMTrainer(RMMConfig(completion="additive", dtype=args.dtype, outer_iterations=1, relabel=args.relabel,
                                      shape_wise={"refine_missing": True,
                                                  "lbfgs": {"max_eval": args.shape_wise}})).fit(db)
    finally:
        for owner, attr, fn in saved:
            setattr(owner, attr, fn)
        MultilinearModel.from_tensor = from_tensor
    with tempfile.TemporaryDirectory(dir=args.write_dir or None) as tmp:
        timed("outputs: model.npz", result.model.save)(Path(tmp) / "model.npz")
        timed("outputs: shapes.npz", np.savez)(Path(tmp) / "shapes.npz", shapes=result.shapes.numpy(),
                                              permutation=result.permutation.numpy())
        if args.write_meshes:
            (Path(tmp) / "shapes").mkdir()
            timed("outputs: meshes", write_shapes)(Path(tmp) / "shapes", result.shapes, db.faces, db.names,
                                                  result.permutation)


def print_table(result: dict) -> None:
    gb = result["tensor_gb"]
    print(f"\n{result['identities']} x {result['expressions']} x {result['vertices']} ({result['dtype']}, "
          f"tensor {gb:.2f} GB)" + ("" if result["chosen"] is None else
                                    f": chose {result['chosen']} on {result['validated_identities']} identities, "
                                    f"median error {result['median_error_mm']:.3f} mm "
                                    f"(validated {result['validated_median_error_mm']:.3f})"))
    base = result["baseline_gb"]
    print(f"before any data (interpreter, torch, numpy): {base:.2f} GB resident")
    print("| stage | seconds | peak resident (GB) | (peak - before data) / tensor |\n|---|---|---|---|")
    for name, s in result["stages"].items():
        print(f"| {name} | {s['seconds']:.1f} | {s['peak_gb']:.2f} | {(s['peak_gb'] - base) / gb:.2f} |")
    fit = sum(s["seconds"] for k, s in result["stages"].items() if k in ("self-validation", "completion", "model"))
    if result["chosen"] is not None:
        print(f"default completion (self-validation + completion + model): {fit:.1f} s", flush=True)


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="    %(name)s: %(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--identities", type=int, default=200)
    ap.add_argument("--expressions", type=int, default=20)
    ap.add_argument("--grid", type=int, default=117)
    ap.add_argument("--missing", type=float, default=0.1)
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--spatial", type=float, default=0.0, help="harder variant's spatial variation (e.g. 1.0)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--sweep", default="", help="sizes d2xd3,... each run in a fresh process")
    ap.add_argument("--shape-wise", type=int, default=0,
                    help="then also a whole fit with one shape-wise iteration of this many evaluations per shape")
    ap.add_argument("--corrupt", type=int, default=0, help="with --shape-wise: corrupt slots with simulated scans")
    ap.add_argument("--relabel", action="store_true", help="with --shape-wise: the relabelling stage too")
    ap.add_argument("--write-meshes", action="store_true", help="with --shape-wise: also one OFF mesh per slot")
    ap.add_argument("--fit-only", action="store_true",
                    help="with --shape-wise: skip the default completion's stages, measure the whole fit only")
    ap.add_argument("--write-dir", default="", help="where the outputs' temporary folder goes (default: /tmp)")
    ap.add_argument("--json", default="", help="write the result(s) here")
    args = ap.parse_args(argv)
    if not args.sweep:
        result = run_one(args)
        print_table(result)
        results = [result]
    else:
        results = []
        for size in args.sweep.split(","):
            d2, d3 = (int(x) for x in size.split("x"))
            out = f"/tmp/bench_scale_{os.getpid()}_{size}.json"
            cmd = [sys.executable, __file__, "--identities", str(d2), "--expressions", str(d3), "--grid",
                   str(args.grid), "--missing", str(args.missing), "--dtype", args.dtype, "--spatial",
                   str(args.spatial), "--threads", str(args.threads), "--json", out]
            subprocess.run(cmd, check=True)
            with open(out) as fh:
                results.append(json.load(fh)[0])
            os.unlink(out)
        print("\n| shapes N | self-validation (s) | completion (s) | model (s) | total (s) | growth exponent |")
        print("|---|---|---|---|---|---|")
        previous = None
        for r in results:
            s = r["stages"]
            total = s["self-validation"]["seconds"] + s["completion"]["seconds"] + s["model"]["seconds"]
            N = r["identities"] * r["expressions"]
            growth = "" if previous is None else f"{math.log(total / previous[1]) / math.log(N / previous[0]):.2f}"
            print(f"| {N} | {s['self-validation']['seconds']:.1f} | {s['completion']['seconds']:.1f} | "
                  f"{s['model']['seconds']:.1f} | {total:.1f} | {growth} |")
            previous = (N, total)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)


if __name__ == "__main__":
    main()
