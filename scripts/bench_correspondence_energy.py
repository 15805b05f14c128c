"""Does the correspondence energy point at the true correspondence? Two checks on the drift set of
``bench_correspondence.py``.

    python scripts/bench_correspondence_energy.py --sfm ../shared/data/sfm_face_3448.npz

1. **E_C alone** (w_R = 0): ``--shapes`` drifted and as many undrifted registered shapes are
   re-parametrised one at a time (``--sub-runs`` x 10 evaluations, the others fixed) to minimise
   E_C only. If E_C's minimum were the true correspondence, drifted shapes would move towards it
   and undrifted ones would stay.
2. **What the other shapes know**: the leave-one-out prediction of every registered shape from all
   the others with the self-validated completion estimator, and its mean distance to the true
   shape. A correspondence error below that is hard to reach from the database alone.

Prints a table of mean correspondence errors (mm, mean over vertices of the distance to the true
corresponding vertex). ``--sfm`` absent: the built-in face.
"""
from __future__ import annotations

import argparse
import logging

import torch

from rmm_torch.completion import SelfValidator
from rmm_torch.correspondence import paper
from rmm_torch.correspondence import CorrespondenceProblem, optimise_correspondence
from rmm_torch.energies import GramCache, ShapeCompactness, Smoothness, bilaplacian_operator
from rmm_torch.synthetic import builtin_face_model, load_sfm, make_database


def error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).reshape(-1, 3).norm(dim=1).mean())


def leave_one_out(validator: SelfValidator, estimator) -> torch.Tensor:
    """[d2, d3, n, 3] each registered shape predicted from all the others (NaN elsewhere)."""
    db = validator.db
    out = torch.full_like(db.shapes, float("nan"))
    for i, e in db.registered.nonzero().tolist():
        hide = torch.zeros_like(db.registered)
        hide[i, e] = True
        out[i, e] = (validator.predict_hidden(estimator, hide)[0] + validator.mean).view(-1, 3)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sfm", default=None)
    ap.add_argument("--identities", type=int, default=20)
    ap.add_argument("--expressions", type=int, default=7)
    ap.add_argument("--drifted", type=float, default=0.3)
    ap.add_argument("--drift-mm", type=float, default=3.0)
    ap.add_argument("--performance-noise", type=float, default=0.25)
    ap.add_argument("--shapes", type=int, default=4, help="drifted (and undrifted) shapes optimised with E_C alone")
    ap.add_argument("--sub-runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    source = load_sfm(args.sfm) if args.sfm else builtin_face_model()
    syn = make_database(source, args.identities, args.expressions, drifted_rate=args.drifted, drift_mm=args.drift_mm,
                        seed=args.seed, performance_noise=args.performance_noise)
    db, truth, drifted = syn.database, syn.truth, syn.drifted
    d2, d3, n = args.identities, args.expressions, db.num_vertices
    print(f"# {syn.source}: {d2}x{d3}, {100 * args.drifted:.0f}% drifted by up to {args.drift_mm} mm, "
          f"performance noise {args.performance_noise}")

    operator = bilaplacian_operator(db.faces, n)
    paper.SUB_RUNS = args.sub_runs  # the paper criterion's sub-runs per visit, a module constant
    problem = CorrespondenceProblem(db.texcoords, db.faces, db.shapes[0, 0], None, None)
    cache = GramCache(db.shapes.reshape(d2, d3, -1))
    print("\n| shape | kind | error before | error after (E_C alone) | E_C before | E_C after |\n|---|---|---|---|---|---|")
    chosen = drifted.nonzero().tolist()[:args.shapes] + (~drifted).nonzero().tolist()[:args.shapes]
    for i, e in chosen:
        state = problem.shape(db.shapes[i, e], operator)
        info = optimise_correspondence(state, problem, ShapeCompactness(cache, i, e), Smoothness(operator),
                                       cache.excluded_mean(i, e).view(n, 3), energy_scale=True, w_reg=0.0)  # E_C alone
        after = state.vertices(problem.param)
        kind = "drifted" if drifted[i, e] else "undrifted"
        print(f"| {db.slot_name(i, e)} | {kind} | {error(db.shapes[i, e], truth[i, e]):.3f} | "
              f"{error(after, truth[i, e]):.3f} | {info['energy_before']:.5f} | {info['energy_after']:.5f} |")

    validator = SelfValidator(db, seed=args.seed, score="rms")  # as the correspondence stage ranks
    estimator = validator.choose().chosen
    predicted = leave_one_out(validator, estimator)
    errs = (predicted - truth).norm(dim=-1).mean(-1)
    before = (db.shapes - truth).norm(dim=-1).mean(-1)
    print(f"\nleave-one-out prediction with {estimator}, mean error (mm): drifted {float(errs[drifted].mean()):.3f}, "
          f"undrifted {float(errs[~drifted].mean()):.3f}; the drift itself: {float(before[drifted].mean()):.3f}")


if __name__ == "__main__":
    main()
