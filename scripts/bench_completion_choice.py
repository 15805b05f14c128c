"""Does the default completion choose the interaction term where some rank would pay?

    python scripts/bench_completion_choice.py --sfm ../shared/data/sfm_face_3448.npz [--seeds 1,2,3] [--score rms]

For Surrey-model databases (``--cases``: identities x expressions @ missing share) drawn by
:func:`rmm_torch.synthetic.make_database`, plain and harder variant (``spatial_variation=1``,
expressions that differ per identity in space), every estimator on the self-validation's rank grid
completes the hidden shapes and is scored against the truth (median over the missing shapes of their
mean per-vertex error, mm). Reported per case: the additive fit's error, the best rank's error
and rank (an oracle: it sees the truth), what the default (``RMMConfig()``'s self-validated choice,
no ground truth) chose, its true error and its own estimate of it, and two checks: "pays" (the best
rank beats the additive fit by 10%) implies "chose interaction", and the estimate lies within 25%
of the true error (both the median per-vertex errors the self-validation estimates). ``--score``:
what the self-validation ranks by (``estimate.validation_score``; default its default, ``typical``).

Both checks judge one sample of missing shapes, and at 12 x 6 with 10% missing that is 7 shapes:
the oracle's best of the grid's 35 ranks beats the additive fit on them by luck as often as by merit,
and their median error alone varies by +-30% with the sample. ``--resample K`` therefore also
judges, where the default kept the additive fit or its estimate missed, the same faces with K other
draws of as many missing shapes (the truth written back, :func:`rmm_torch.synthetic.redrawn_missing`):
"pays" becomes the best rank's *mean* error over the draws beating the additive fit's mean by 10%,
and the estimate is compared with the chosen estimator's median error over the draws (the
median of the per-draw medians).
"""
from __future__ import annotations

import argparse
import logging

import numpy as np

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.completion import Estimator, complete, rank_grid, registered_gram
from rmm_torch.metrics import completion_errors
from rmm_torch.synthetic import load_sfm, make_database, redrawn_missing

CASES = "30x7@0.1,30x7@0.4,40x7@0.05,20x17@0.25,12x6@0.1,50x7@0.25"


def grid(d2: int, d3: int):
    """Every (r2, r3) on the self-validation's rank grid."""
    grid2, grid3 = rank_grid(d2, d3)
    return [(r2, r3) for r2 in grid2 for r3 in grid3]


def shape_error(shapes, truth, missing):
    return float(np.median(completion_errors(shapes, truth, missing)["per_shape_mean"]))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sfm", default="../shared/data/sfm_face_3448.npz")
    ap.add_argument("--cases", default=CASES)
    ap.add_argument("--seeds", default="1")
    ap.add_argument("--score", default=None, help="estimate.validation_score (default: the library's default)")
    ap.add_argument("--resample", type=int, default=0,
                    help="K > 0: where the default kept the additive fit or its estimate missed, judge K other "
                         "draws of the missing shapes too (module docstring)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    source = load_sfm(args.sfm)
    print(f"{'case':>12} {'variant':>7} {'seed':>4} {'additive':>8} {'best rank':>16} {'default':>18} "
          f"{'true':>6} {'est':>6} {'pays->chose':>11} {'est/true':>8}"
          + (f" | resampled: {'additive':>8} {'best rank':>16} {'pays->chose':>11} {'est/true':>8}"
             if args.resample else ""), flush=True)
    for case in args.cases.split(","):
        size, rate = case.split("@")
        d2, d3 = (int(v) for v in size.split("x"))
        for variant, spatial in (("plain", 0.0), ("harder", 1.0)):
            for seed in (int(s) for s in args.seeds.split(",")):
                syn = make_database(source, d2, d3, missing_rate=float(rate), seed=seed, performance_noise=0.25,
                                    spatial_variation=spatial)
                db, truth, missing = syn.database, syn.truth, syn.database.missing
                additive = shape_error(complete(db, Estimator("additive")), truth, missing)
                scores = {r: shape_error(complete(db, Estimator("interaction", r)), truth, missing)
                          for r in grid(d2, d3)}
                best_rank = min(scores, key=scores.get)
                estimate = {"validation_score": args.score} if args.score else {}
                result = RMMTrainer(RMMConfig(seed=seed, runtime={"threads": 1}, estimate=estimate)).fit(db)
                chosen = str(result.validation.chosen) if result.validation else result.estimator
                true = shape_error(result.shapes, truth, missing)
                true_median = completion_errors(result.shapes, truth, missing)["median"]
                est = result.validation.estimated_median_error if result.validation else float("nan")
                pays = scores[best_rank] < 0.9 * additive
                interaction = chosen.startswith("interaction")
                ok = (not pays) or interaction
                line = (f"{size + '@' + rate:>12} {variant:>7} {seed:>4} {additive:8.3f} "
                        f"{str(best_rank):>8} {scores[best_rank]:7.3f} {chosen:>18} {true:6.3f} {est:6.3f} "
                        f"{('yes' if pays else 'no') + '->' + ('ok' if ok else 'MISS'):>11} "
                        f"{est / true_median:8.2f}")
                if args.resample and result.validation and (not interaction or abs(est / true_median - 1) > 0.25):
                    line += " | " + resampled(syn, result.validation.chosen, est, args.resample, seed, interaction)
                print(line, flush=True)


def resampled(syn, chosen: Estimator, estimate: float, draws: int, seed: int, interaction: bool) -> str:
    """The checks over ``draws`` other draws of as many missing shapes from the same faces."""
    additive, ranks, medians = [], {r: [] for r in grid(*syn.database.registered.shape)}, []
    for db, missing in redrawn_missing(syn, draws, seed + 104729):
        gram = registered_gram(db)[1]
        additive.append(shape_error(complete(db, Estimator("additive"), gram), syn.truth, missing))
        for r in ranks:
            ranks[r].append(shape_error(complete(db, Estimator("interaction", r), gram), syn.truth, missing))
        medians.append(completion_errors(complete(db, chosen, gram), syn.truth, missing)["median"])
    mean_additive = float(np.mean(additive))
    best = min(ranks, key=lambda r: np.mean(ranks[r]))
    pays = np.mean(ranks[best]) < 0.9 * mean_additive
    ok = (not pays) or interaction
    return (f"{mean_additive:8.3f} {str(best):>8} {np.mean(ranks[best]):7.3f} "
            f"{('yes' if pays else 'no') + '->' + ('ok' if ok else 'MISS'):>11} "
            f"{estimate / float(np.median(medians)):8.2f}")


if __name__ == "__main__":
    main()
