"""The original example's real corrupt slot (Id_4_Exp2) against its covered-region ground truth.

    python scripts/bench_corrupt_real.py --root ../shared/data/rmm_example

The example's scan is the ground-truth registration of that slot with the vertices over the left
eye and cheek removed (rmm-spec section 13): its vertices are the truth's, in the template's order
with gaps. The script finds that order-preserving map from scan vertices to template vertices
(a monotone alignment to the scan-free completion, by dynamic programming) and accepts it only if
every scan face is then a template face. That gives the truth on the region the scan covers.
Prints, per method, the mean per-vertex error there, and its parts along the scan's normals and
along the surface, as "total (n normal, t tangential)" (mm). Methods as in bench_corrupt_example.py.
"""
from __future__ import annotations

import argparse
import contextlib
import logging
import sys

import numpy as np
import torch

from rmm_torch.io import load_database
from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.geometry import vertex_normals

CONFIGS = {
    "ignored": dict(use_scans=False),
    "default": dict(),
    "subspace": dict(scans={"fit_method": "subspace"}),
    "scan_frame": dict(scans={"frame": "scan"}),
    "surface": dict(scans={"surface": True}),
    "surface_only": dict(scans={"fit": False, "surface": True}),
    "surface_no_noise_rule": dict(scans={"surface": True}),  # with the noise rule off (NO_NOISE_RULE)
    "rmm": dict(completion="rmm"),
    "model_fit": dict(scans={"fit_method": "model"}),
    "both": dict(scans={"fit_method": "both"}),
}

#: the configurations whose surface fit runs without the discrepancy rule (a scan noise of 0)
NO_NOISE_RULE = ("surface_no_noise_rule",)


@contextlib.contextmanager
def _noise_rule(on: bool):
    """The surface fit's discrepancy rule on (as the library runs it) or off (a scan noise of 0)."""
    import rmm_torch.scans.fit as scan_fit

    kept = scan_fit.scan_noise
    if not on:
        scan_fit.scan_noise = lambda scan: 0.0
    try:
        yield
    finally:
        scan_fit.scan_noise = kept


def monotone_map(scan_vertices: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """[m] template ids K (strictly increasing) minimising sum_k |shape[K_k] - scan_vertices[k]|."""
    m, n = len(scan_vertices), len(shape)
    gap = n - m
    if gap < 0:
        raise ValueError(f"the scan has more vertices ({m}) than the template ({n})")
    offsets = np.arange(gap + 1)
    back = np.zeros((m, gap + 1), dtype=np.int32)
    cost = None
    for k in range(m):  # K_k = k + o_k with o_k non-decreasing
        d = np.linalg.norm(shape[k:k + gap + 1] - scan_vertices[k], axis=1)
        if cost is None:
            cost = d
            continue
        best = np.minimum.accumulate(cost)
        back[k] = np.maximum.accumulate(np.where(cost == best, offsets, 0))
        cost = d + best
    o = int(np.argmin(cost))
    ids = np.zeros(m, dtype=np.int64)
    for k in range(m - 1, -1, -1):
        ids[k] = k + o
        o = int(back[k][o])
    return ids


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default="../shared/data/rmm_example")
    ap.add_argument("--methods", default=",".join(CONFIGS))
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    db = load_database(args.root)
    (slot, scan), = db.scans.items()
    completion = RMMTrainer(RMMConfig(use_scans=False)).fit(db).shapes[slot]
    ids = monotone_map(scan.vertices.numpy(), completion.numpy())
    template_faces = set(map(tuple, np.sort(db.faces.numpy(), 1)))
    matched = np.mean([tuple(f) in template_faces for f in np.sort(ids[scan.faces.numpy()], 1)])
    print(f"{db.slot_name(*slot)}: {len(ids)} of {db.num_vertices} vertices covered; "
          f"{100 * matched:.1f}% of the scan's faces are template faces under the map")
    if matched < 1.0:
        sys.exit("the scan is not an order-preserving subset of the template: no ground truth")
    truth = scan.vertices.to(torch.float64)
    normals = torch.from_numpy(vertex_normals(truth.numpy(), scan.faces.numpy()))
    for name in args.methods.split(","):
        with _noise_rule(name not in NO_NOISE_RULE):
            shape = RMMTrainer(RMMConfig(**CONFIGS[name])).fit(db).shapes[slot][ids]
        d = shape - truth
        along = (d * normals).sum(1, keepdim=True)
        print(f"{name:>13}: {float(d.norm(dim=1).mean()):.3f} (n{float(along.abs().mean()):.2f} "
              f"t{float((d - along * normals).norm(dim=1).mean()):.2f})", flush=True)


if __name__ == "__main__":
    main()
