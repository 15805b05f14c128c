"""The completion's interaction EM with the whole Gram matrix against its top eigenpairs.

    python scripts/bench_em.py --identities 800 --expressions 20 --grid 60 --ranks 4,19 [--noise 0.2]

Draws a database with the built-in generator (as ``bench_scale.py``: performance noise 0.25, 10%
missing; ``--spatial-variation 1`` the harder variant; ``--noise`` adds i.i.d. Gaussian noise of
that many mm per coordinate to the registered shapes, a full-rank tail for the eigenpairs to leave
out), computes the registered shapes' Gram matrix once, and runs
:func:`rmm_torch.completion.interaction_unknown_weights` at ``--ranks`` both ways in one process:
with the whole matrix (``low_rank_above`` huge) and with the Gram matrix's top
``LOW_RANK_EM_COMPONENTS`` eigenpairs (forced). Reports each one's seconds, the completions'
median error against the truth and how far the two completions lie apart (mm).
"""
from __future__ import annotations

import argparse
import time

import torch

from rmm_torch.completion import apply_weights, interaction_unknown_weights, registered_gram, registered_rows
from rmm_torch.metrics import completion_errors
from rmm_torch.synthetic import builtin_face_model, make_database


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--identities", type=int, default=800)
    ap.add_argument("--expressions", type=int, default=20)
    ap.add_argument("--grid", type=int, default=60, help="the built-in face's grid (grid^2 vertices)")
    ap.add_argument("--ranks", default="4,19")
    ap.add_argument("--spatial-variation", type=float, default=0.0)
    ap.add_argument("--noise", type=float, default=0.0, help="i.i.d. noise (mm) on the registered shapes")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    r2, r3 = (int(r) for r in args.ranks.split(","))
    d2, d3 = args.identities, args.expressions
    syn = make_database(builtin_face_model(args.grid), d2, d3, missing_rate=0.1, seed=args.seed,
                        performance_noise=0.25, spatial_variation=args.spatial_variation)
    db = syn.database
    if args.noise:
        g = torch.Generator().manual_seed(args.seed)
        db.shapes[db.registered] += args.noise * torch.randn(db.shapes[db.registered].shape, generator=g,
                                                             dtype=db.shapes.dtype)
    t = time.perf_counter()
    _, gram = registered_gram(db)
    print(f"{d2} x {d3} x {db.num_vertices}, {int(db.registered.sum())} registered, "
          f"{int((~db.registered).sum())} unknown; Gram matrix {time.perf_counter() - t:.1f} s", flush=True)
    flat, rows = registered_rows(db)
    completed = {}
    for name, above in (("top eigenpairs", 0), ("whole Gram matrix", 10 ** 12)):
        t = time.perf_counter()
        u, Wu = interaction_unknown_weights(db.registered, gram, r2, r3, low_rank_above=above)
        seconds = time.perf_counter() - t
        out = db.shapes.clone()
        out.view(d2 * d3, -1)[u] = apply_weights(Wu, flat, rows, torch.empty(u.numel(), flat.shape[1],
                                                                               dtype=torch.float64))
        completed[name] = out
        err = completion_errors(out, syn.truth, db.missing)["median"]
        print(f"{name:>18}: EM weights {seconds:7.1f} s, median error {err:.5f} mm", flush=True)
    apart = (completed["top eigenpairs"] - completed["whole Gram matrix"]).norm(dim=-1)[db.missing]
    print(f"completions apart: mean {float(apart.mean()):.2e} mm, max {float(apart.max()):.2e} mm")


if __name__ == "__main__":
    main()
