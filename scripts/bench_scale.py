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
* self-validation: the seeded identity subset (``estimate.validation_max_shapes``), its Gram
  matrix and the rank search;
* completion: the whole database's Gram matrix (streamed), the interaction EM at the chosen
  ranks, the unknown shapes;
* model: HOSVD of the completed tensor (streamed mode covariances and core);
* with ``--shape-wise K``: a whole ``RMMTrainer.fit`` with the additive start and one iteration
  of the shape-wise E_C + w_R E_R pass over the missing shapes (K evaluations each).

For each stage: seconds and peak resident memory (sampled every 20 ms from /proc/self/statm),
also as a multiple of the data tensor's size; and the median error of the completed shapes
against the truth. ``--sweep`` runs each size in a fresh process and reports the default
completion's total seconds and the growth exponent between sizes.
"""
from __future__ import annotations

import argparse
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
from rmm_torch.model import MultilinearModel
from rmm_torch.stages.initial import EstimateSettings
from rmm_torch.synthetic import _removable_mask, builtin_face_model, draw_tensor

PAGE = os.sysconf("SC_PAGE_SIZE")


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
        peak, self.peak = max(self.peak, self.now()), self.now()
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
    unknown = _removable_mask(np.ones((d2, d3), bool), int(round(args.missing * d2 * d3)), rng)
    truth = torch.from_numpy(shapes[unknown].copy())  # the hidden shapes only, not a second tensor
    shapes[unknown] = np.nan
    tensor_gb = shapes.nbytes / 2 ** 30
    print(f"{d2} x {d3} x {n} vertices ({args.dtype}, {tensor_gb:.2f} GB), {int(unknown.sum())} missing, "
          f"{torch.get_num_threads()} threads", flush=True)
    stage("draw")
    db = FaceDatabase(torch.from_numpy(shapes), torch.from_numpy(~unknown), torch.from_numpy(source.faces),
                      source=f"scale[{d2}x{d3}x{n}]")
    stage("database")
    settings = EstimateSettings()
    identities = validation_identities(db.registered, settings.validation_max_shapes, 0)
    validator = SelfValidator(db, settings.validation_folds, settings.validation_fraction, 0,
                              settings.validation_margin, identities)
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
        from rmm_torch import RMMConfig, RMMTrainer

        memory.reset()
        t = time.perf_counter()
        RMMTrainer(RMMConfig(completion="additive", dtype=args.dtype, outer_iterations=1,
                             shape_wise={"refine_missing": True, "lbfgs": {"max_eval": args.shape_wise}})).fit(db)
        stage("fit with one shape-wise iteration (additive start)")
    return {"identities": d2, "expressions": d3, "vertices": n, "dtype": args.dtype, "tensor_gb": tensor_gb,
            "missing": int(unknown.sum()), "chosen": str(report.chosen),
            "validated_identities": report.identities or d2, "median_error_mm": float(errors.median()),
            "validated_median_error_mm": report.estimated_median_error, "stages": stages,
            "threads": torch.get_num_threads(), "baseline_gb": baseline}


def print_table(result: dict) -> None:
    gb = result["tensor_gb"]
    print(f"\n{result['identities']} x {result['expressions']} x {result['vertices']} ({result['dtype']}, "
          f"tensor {gb:.2f} GB): chose {result['chosen']} on {result['validated_identities']} identities, "
          f"median error {result['median_error_mm']:.3f} mm (validated {result['validated_median_error_mm']:.3f})")
    base = result["baseline_gb"]
    print(f"before any data (interpreter, torch, numpy): {base:.2f} GB resident")
    print("| stage | seconds | peak resident (GB) | (peak - before data) / tensor |\n|---|---|---|---|")
    for name, s in result["stages"].items():
        print(f"| {name} | {s['seconds']:.1f} | {s['peak_gb']:.2f} | {(s['peak_gb'] - base) / gb:.2f} |")
    fit = sum(s["seconds"] for k, s in result["stages"].items() if k in ("self-validation", "completion", "model"))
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
