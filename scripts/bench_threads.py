"""Run time idle and beside busy processes, with ``runtime.threads`` chosen by the load (auto), 1 and 2.

    python scripts/bench_threads.py --sfm ../shared/data/sfm_face_3448.npz [--busy 2]

The workload is one default fit of a Surrey-model 20 x 7 database with 10% missing, 5% corrupt
(simulated scans) and the shape-wise pass on the missing shapes (``shape_wise.refine_missing``,
2 outer iterations): self-validation, scans and L-BFGS, i.e. many small torch calls. Each thread
count is timed idle, then beside ``--busy`` processes that each keep one core busy
(a pure-Python loop), in this one process, so the ratios are measured under the same conditions.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import torch

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.synthetic import load_sfm, make_database


def _spin(stop):
    x = 0
    while not stop.is_set():  # pure Python: exactly one busy core
        for _ in range(10000):
            x += 1


def _fit(db, threads) -> float:
    cfg = RMMConfig(outer_iterations=2, shape_wise={"refine_missing": True}, runtime={"threads": threads})
    t0 = time.perf_counter()
    RMMTrainer(cfg).fit(db)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sfm", default="../shared/data/sfm_face_3448.npz")
    ap.add_argument("--busy", type=int, default=2, help="busy processes beside the run")
    ap.add_argument("--threads", default="auto,1,2", help="'auto': runtime.threads=None (chosen by the load)")
    args = ap.parse_args()
    db = make_database(load_sfm(args.sfm), 20, 7, missing_rate=0.1, corrupt_rate=0.05, seed=1,
                       performance_noise=0.25).database
    print(f"{db.describe()}; torch {torch.__version__}, default threads {torch.get_num_threads()}")
    _fit(db, 1)  # warm-up: imports, allocator
    print(f"{'threads':>7} {'idle (s)':>9} {'busy (s)':>9} {'busy / idle':>11}")
    for threads in (None if t == "auto" else int(t) for t in args.threads.split(",")):
        idle = _fit(db, threads)
        stop = mp.Event()
        procs = [mp.Process(target=_spin, args=(stop,), daemon=True) for _ in range(args.busy)]
        for p in procs:
            p.start()
        time.sleep(1.0)
        try:
            busy = _fit(db, threads)
        finally:
            stop.set()
            for p in procs:
                p.join(timeout=10)
        print(f"{'auto' if threads is None else threads:>7} {idle:9.1f} {busy:9.1f} {busy / idle:11.2f}", flush=True)


if __name__ == "__main__":
    main()
