"""Scale run: completion of a large synthetic database, timed, for peak-memory measurement.

    /usr/bin/time -v python scripts/bench_scale.py --identities 100 --expressions 25 --grid 142

Draws a d2 x d3 database of grid^2-vertex shapes from the built-in face generator (grid 142 gives
20 164 vertices) with ``--missing`` of the slots hidden, then times: drawing, the default
completion (``--completion``, default ``auto`` with its self-validation), and ``--iterations`` outer iterations of the shape-wise
E_C + w_R E_R pass on the missing shapes (``shape_wise.refine_missing``), reporting seconds per outer
iteration and per shape. Run it under ``/usr/bin/time -v`` for the peak resident memory.
"""
from __future__ import annotations

import argparse
import logging
import resource
import time

import torch

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.metrics import completion_errors
from rmm_torch.synthetic import builtin_face_model, make_database


def peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--identities", type=int, default=100)
    ap.add_argument("--expressions", type=int, default=25)
    ap.add_argument("--grid", type=int, default=142)
    ap.add_argument("--missing", type=float, default=0.1)
    ap.add_argument("--iterations", type=int, default=1)
    ap.add_argument("--max-eval", type=int, default=50)
    ap.add_argument("--completion", default="auto", help="RMMConfig.completion of both runs")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    torch.set_default_dtype(torch.float64)
    t = time.perf_counter()
    syn = make_database(builtin_face_model(grid=args.grid), args.identities, args.expressions,
                        missing_rate=args.missing, seed=0, performance_noise=0.25)
    db = syn.database
    print(f"{db.describe()}: drawn in {time.perf_counter() - t:.1f} s, peak {peak_gb():.2f} GB", flush=True)
    t = time.perf_counter()
    default = RMMTrainer(RMMConfig(completion=args.completion)).fit(db)
    err = completion_errors(default.shapes, syn.truth, db.missing)["median"]
    print(f"completion {args.completion} ({default.estimator}): {time.perf_counter() - t:.1f} s, median error {err:.3f} mm, "
          f"peak {peak_gb():.2f} GB", flush=True)
    if args.iterations > 0:
        t = time.perf_counter()
        refined = RMMTrainer(RMMConfig(completion=args.completion, outer_iterations=args.iterations,
                                       shape_wise={"refine_missing": True,
                                                   "lbfgs": {"max_eval": args.max_eval}})).fit(db)
        total = time.perf_counter() - t
        per_it = [h["seconds"] for h in refined.history]
        shapes = int(db.missing.sum())
        err = completion_errors(refined.shapes, syn.truth, db.missing)["median"]
        print(f"completion + {args.iterations} shape-wise iteration(s): {total:.1f} s in all, "
              f"{', '.join(f'{s:.1f}' for s in per_it)} s per outer iteration ({shapes} shapes, "
              f"{per_it[0] / shapes:.2f} s per shape), median error {err:.3f} mm, peak {peak_gb():.2f} GB", flush=True)


if __name__ == "__main__":
    main()
