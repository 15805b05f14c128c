"""Wall-clock time of the paper-mode completion.

    python scripts/bench_paper_timing.py --sfm ../shared/data/sfm_face_3448.npz [--repeat 2]

Draws the 50 x 7 Surrey-model database with 25 % of the shapes missing (seed 1, the
``bench_completion`` protocol) and times ``RMMTrainer(RMMConfig.paper(...)).fit(db)``: AVS, then
``--iterations`` (default 10) outer iterations of the shape-wise E_C + 20 E_R L-BFGS pass with 50
evaluations per missing shape (one ``torch.optim.LBFGS.step`` per shape visit), ``--repeat`` times
in this one process; each run reports its seconds, the energy evaluations and L-BFGS steps made,
the time per evaluation, and the median completion error.
"""
from __future__ import annotations

import argparse
import time

import torch

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch import energies
from rmm_torch.metrics import completion_errors
from rmm_torch.synthetic import load_sfm, make_database


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sfm", default="../shared/data/sfm_face_3448.npz")
    ap.add_argument("--identities", type=int, default=50)
    ap.add_argument("--expressions", type=int, default=7)
    ap.add_argument("--missing", type=float, default=0.25)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    source = load_sfm(args.sfm)
    synth = make_database(source, args.identities, args.expressions, missing_rate=args.missing, seed=args.seed,
                          performance_noise=0.25)
    db = synth.database
    missing = int((~db.registered).sum())
    print(f"{args.identities} x {args.expressions} x {db.shapes.shape[2]} vertices, {missing} missing shapes, "
          f"{args.iterations} outer iterations, torch {torch.__version__}, {torch.get_num_threads()} threads")
    counted, stepped = energies.ShapeCompactness.value_and_grad, torch.optim.LBFGS.step
    for run in range(args.repeat):
        calls, steps = [0], [0]

        def counting(self, y):
            calls[0] += 1
            return counted(self, y)

        def stepping(self, closure):
            steps[0] += 1
            return stepped(self, closure)

        energies.ShapeCompactness.value_and_grad, torch.optim.LBFGS.step = counting, stepping
        try:
            t0 = time.perf_counter()
            result = RMMTrainer(RMMConfig.paper(seed=args.seed, outer_iterations=args.iterations)).fit(db)
            seconds = time.perf_counter() - t0
        finally:
            energies.ShapeCompactness.value_and_grad, torch.optim.LBFGS.step = counted, stepped
        err = completion_errors(result.shapes, synth.truth, ~db.registered)["median"]
        print(f"run {run + 1}: {seconds:6.1f} s, {calls[0]} evaluations, {steps[0]} torch.optim.LBFGS steps, "
              f"{1e3 * seconds / max(calls[0], 1):.3f} ms per evaluation (all costs included), "
              f"median completion error {float(err):.4f} mm")


if __name__ == "__main__":
    main()
