"""Time the hot paths on every available device (CPU always; CUDA / MPS when present).

    python scripts/bench_device.py --sfm ../shared/data/sfm_face_3448.npz

Per device and dtype: one shape's E_C value + gradient (``ShapeCompactness.value_and_grad``), one
E_R value + gradient, and one outer iteration of the paper's shape-wise pass
(``RMMConfig.paper(outer_iterations=1, device=...)``) on a 50x7 Surrey-model database (the
built-in faces without ``--sfm``) with 25% missing. Prints a table; numbers from different
devices are from the same run.
"""
from __future__ import annotations

import argparse
import time

import torch

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.completion import baselines
from rmm_torch.energies import GramCache, ShapeCompactness, Smoothness, bilaplacian_operator
from rmm_torch.synthetic import builtin_face_model, load_sfm, make_database


def devices():
    out = ["cpu"]
    if torch.cuda.is_available():
        out.append("cuda")
    if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
        out.append("mps")
    return out


def timed(fn, repeat, sync):
    fn()
    sync()
    t = time.perf_counter()
    for _ in range(repeat):
        fn()
    sync()
    return (time.perf_counter() - t) / repeat


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sfm", default=None)
    ap.add_argument("--identities", type=int, default=50)
    ap.add_argument("--expressions", type=int, default=7)
    ap.add_argument("--repeat", type=int, default=200)
    ap.add_argument("--dtypes", default="float64")
    args = ap.parse_args()
    source = load_sfm(args.sfm) if args.sfm else builtin_face_model()
    syn = make_database(source, args.identities, args.expressions, missing_rate=0.25, seed=1, performance_noise=0.25)
    db = syn.database
    initial = baselines.avs(db)
    d2, d3, n, _ = initial.shape
    print(f"{db.describe()}")
    print(f"{'device':>6} {'dtype':>8} {'E_C ms':>8} {'E_R ms':>8} {'outer iteration s':>18}")
    for dev in devices():
        sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)
        for name in args.dtypes.split(","):
            dt = getattr(torch, name)
            cache = GramCache(initial.reshape(d2, d3, -1).to(dev, dt))
            fc = ShapeCompactness(cache, 1, 1)
            y = cache.shape(1, 1).reshape(-1, 3).clone()
            op = bilaplacian_operator(db.faces, n, dtype=dt, device=dev)
            smooth = Smoothness(op)
            target = torch.sparse.mm(op, y)
            t_ec = timed(lambda: fc.value_and_grad(y), args.repeat, sync)
            t_er = timed(lambda: smooth.value_and_grad(y, target), args.repeat, sync)
            t = time.perf_counter()
            RMMTrainer(RMMConfig.paper(outer_iterations=1, device=dev, dtype=name)).fit(db)
            sync()
            t_it = time.perf_counter() - t
            print(f"{dev:>6} {name:>8} {1e3 * t_ec:8.3f} {1e3 * t_er:8.3f} {t_it:18.1f}", flush=True)


if __name__ == "__main__":
    main()
