"""Vertex-correspondence benchmark on Surrey-model databases with simulated drift.

    python scripts/bench_correspondence.py --sfm ../shared/data/sfm_face_3448.npz --out bench_correspondence

A d2 x d3 database is drawn with :func:`rmm_torch.synthetic.make_database`; ``--drifted`` of its
registered shapes slide over their own surface (:func:`rmm_torch.synthetic.simulate_drift`: a
smooth random field in texture space, largest displacement ``--drift-mm``, zero at the mesh
boundary). ``RMMTrainer(RMMConfig(vertex_correspondence=True))`` then re-parametrises every
registered shape. Reported, after a rigid alignment of each result to its input shape:

* mean distance to the true corresponding vertex, before and after, drifted and undrifted shapes;
* mean movement of the undrifted shapes;
* distance of the optimised vertices to the input mesh surface (mean and max);
* time per shape visit, and the cost of one spline evaluation of all n vertices with its gradient:
  the local evaluator (O(n K)) against the dense O(n^2) evaluation the original does.

Writes ``correspondence.json`` and ``correspondence.md``. ``--sfm`` absent: the built-in face.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from rmm_torch import RMMConfig, RMMTrainer
from rmm_torch.correspondence import LocalSpline, SplineBasis
from rmm_torch.metrics import correspondence_errors
from rmm_torch.scans import fit_similarity
from rmm_torch.synthetic import builtin_face_model, load_sfm, make_database


def surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, candidates: int = 4) -> np.ndarray:
    """Distance [m] of each point to a triangle mesh: exact point-triangle distances
    (``trimesh.triangles.closest_point``, one vectorised call) over the triangles incident to the
    ``candidates`` nearest vertices."""
    _, near = cKDTree(vertices).query(points, k=candidates)
    valence = np.bincount(faces.ravel(), minlength=len(vertices))
    incident = np.full((len(vertices), valence.max()), -1)
    order = np.argsort(faces.ravel(), kind="stable")
    owner = faces.ravel()[order]
    slot = np.arange(len(order)) - np.searchsorted(owner, owner)
    incident[owner, slot] = order // 3
    incident = np.where(incident < 0, incident[:, :1], incident)  # pad with a repeat
    tris = incident[near].reshape(len(points), -1)  # [m, candidates * valence]
    pts = np.repeat(points, tris.shape[1], axis=0)
    cp = trimesh.triangles.closest_point(vertices[faces[tris.ravel()]], pts)
    return np.linalg.norm(cp - pts, axis=1).reshape(len(points), -1).min(1)


def evaluation_cost(source, repeat: int = 20) -> dict:
    p = torch.from_numpy(source.texcoords)
    basis = SplineBasis(p)
    tps = basis.fit(torch.from_numpy(source.mean))
    local = LocalSpline(tps, basis.tree, 16)
    a = p + 1e-4
    g = torch.randn(p.shape[0], 3, dtype=torch.float64)
    t = time.perf_counter()
    for _ in range(repeat):
        v, vjp = local.value_and_vjp(a)
        vjp(g)
    t_local = (time.perf_counter() - t) / repeat
    t = time.perf_counter()
    for _ in range(3):
        tps.evaluate(a)
        torch.einsum("ncu,nc->nu", tps.jacobian(a), g)
    t_dense = (time.perf_counter() - t) / 3
    t = time.perf_counter()
    local.recentre(a)
    t_expand = time.perf_counter() - t
    t = time.perf_counter()
    SplineBasis(p)
    t_factor = time.perf_counter() - t
    return {"n": int(p.shape[0]), "local_eval_grad_ms": 1e3 * t_local, "dense_eval_grad_ms": 1e3 * t_dense,
            "ratio": t_dense / t_local, "full_expansion_ms": 1e3 * t_expand, "factorisation_s": t_factor}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sfm", default=None)
    ap.add_argument("--identities", type=int, default=20)
    ap.add_argument("--expressions", type=int, default=7)
    ap.add_argument("--drifted", type=float, default=0.3)
    ap.add_argument("--drift-mm", type=float, default=3.0)
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument("--w-reg", type=float, default=20.0)
    ap.add_argument("--reference", default="input", choices=("input", "none"))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="bench_correspondence")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    source = load_sfm(args.sfm) if args.sfm else builtin_face_model()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cost = evaluation_cost(source)
    print(f"spline evaluation + gradient of all {cost['n']} vertices: local {cost['local_eval_grad_ms']:.2f} ms, "
          f"dense {cost['dense_eval_grad_ms']:.1f} ms ({cost['ratio']:.0f}x); full re-expansion "
          f"{cost['full_expansion_ms']:.0f} ms; factorisation {cost['factorisation_s']:.2f} s")
    syn = make_database(source, args.identities, args.expressions, drifted_rate=args.drifted,
                        drift_mm=args.drift_mm, seed=args.seed, performance_noise=0.25)
    db = syn.database
    cfg = RMMConfig(vertex_correspondence=True, outer_iterations=args.iterations, seed=args.seed,
                    correspondence={"w_reg": args.w_reg, "reference": args.reference})
    t0 = time.perf_counter()
    result = RMMTrainer(cfg).fit(db)
    seconds = time.perf_counter() - t0
    visits = sum(h.get("correspondence_shapes", 0) for h in result.history)
    faces = db.faces.numpy()
    rows = {}
    for name, mask in (("drifted", syn.drifted), ("undrifted", db.registered & ~syn.drifted)):
        corr = correspondence_errors(result.shapes, db.shapes, syn.truth, mask)
        surf = np.concatenate([
            surface_distance(fit_similarity(result.shapes[i, e], db.shapes[i, e], scale=False).apply(
                result.shapes[i, e]).numpy(), db.shapes[i, e].numpy(), faces) for i, e in mask.nonzero().tolist()])
        rows[name] = {"shapes": len(corr["before"]), "error_before_mm": float(np.mean(corr["before"])),
                      "error_after_mm": float(np.mean(corr["after"])), "moved_mm": float(np.mean(corr["moved"])),
                      "surface_mean_mm": float(surf.mean()), "surface_max_mm": float(surf.max())}
    d = rows["drifted"]
    report = {"args": vars(args), "cost": cost, "seconds": seconds, "seconds_per_visit": seconds / max(visits, 1),
              "rows": rows, "reduction": 1 - d["error_after_mm"] / d["error_before_mm"], "history": result.history}
    (out / "correspondence.json").write_text(json.dumps(report, indent=1))
    lines = [f"# Vertex correspondence, {source.name} {args.identities}x{args.expressions}, "
             f"{100 * args.drifted:.0f}% drifted by up to {args.drift_mm} mm, {args.iterations} iterations, "
             f"w_R {args.w_reg}, reference {args.reference}", "",
             "| shapes | n | error before (mm) | error after (mm) | moved (mm) | to surface mean / max (mm) |",
             "|---|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['shapes']} | {r['error_before_mm']:.3f} | {r['error_after_mm']:.3f} | "
                     f"{r['moved_mm']:.3f} | {r['surface_mean_mm']:.4f} / {r['surface_max_mm']:.3f} |")
    lines += ["", f"drifted error reduced by {100 * report['reduction']:.1f}%; {seconds:.0f} s, "
              f"{report['seconds_per_visit']:.2f} s per shape visit",
              f"spline evaluation + gradient (n = {cost['n']}): local {cost['local_eval_grad_ms']:.2f} ms, "
              f"dense {cost['dense_eval_grad_ms']:.1f} ms ({cost['ratio']:.0f}x)"]
    (out / "correspondence.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
