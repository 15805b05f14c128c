"""Time one shape's E_C value + gradient: fast (rmm_torch.energies.ShapeCompactness) vs naive full recompute.

    python scripts/bench_energy.py            # n = 3448 (the Surrey model's size), random shapes
"""
import argparse
import time

import torch

from rmm_torch.energies import GramCache, ShapeCompactness, compactness


def timeit(fn, repeat):
    fn()
    t = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t) / repeat


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--vertices", type=int, default=3448)
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args()
    d1 = 3 * args.vertices
    base = None
    print(f"{'size':>8} {'fast ms':>9} {'naive ms':>9} {'naive/fast':>10} {'fast vs 50x7':>12}")
    for d2, d3 in ((50, 7), (30, 17), (100, 25)):
        g = torch.Generator().manual_seed(0)
        X = 100 + 10 * torch.randn(d2, d3, d1, generator=g, dtype=torch.float64)
        fast = ShapeCompactness(GramCache(X), 1, 1)
        y = X[1, 1].clone()
        t_fast = timeit(lambda: fast.value_and_grad(y), args.repeat)

        def naive():
            v = y.clone().requires_grad_(True)
            Z = X.clone()
            Z[1, 1] = v
            torch.autograd.grad(compactness(Z), v)

        t_naive = timeit(naive, max(2, args.repeat // 10))
        base = base or t_fast
        print(f"{d2:>4}x{d3:<3} {t_fast * 1e3:9.3f} {t_naive * 1e3:9.1f} {t_naive / t_fast:10.0f} {t_fast / base:12.2f}")


if __name__ == "__main__":
    main()
