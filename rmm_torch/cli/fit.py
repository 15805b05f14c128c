"""``rmm-fit MODEL.npz SCAN.(off|obj|ply) [--landmarks FILE.tlmk] [--out DIR]``: fit a learned model
to a new face and write the result.

A mesh in the model's topology (same vertex count and triangles) is fitted as a registered mesh
(:func:`rmm_torch.fitting.fit_registered`, with a rigid pose unless ``--pose`` says otherwise);
anything else as a raw scan (:func:`rmm_torch.fitting.fit_scan`), placed by its landmarks
(``--landmarks``, the original tool's ``.tlmk``; the landmark vertex ids come from the model, which
``rmm-train`` writes with them, or from ``--landmark-ids``). Writes, all or nothing, into ``--out``
(default ``fit_<scan name>``):

- ``fit.off``: the fitted face in the model's topology and frame;
- ``fit_on_scan.off``: the same placed on the scan (the pose applied);
- ``fit.npz``: ``w_id``, ``w_exp``, ``scale``, ``rotation``, ``translation`` (model -> scan),
  ``residuals`` (per vertex, mm; NaN where the scan says nothing);
- ``fit.json``: the same numbers, the settings and the fit's report (distance to the scan,
  coverage, landmark residuals).
"""
from __future__ import annotations

import argparse
import io
import json
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from ..database import Scan
from ..errors import DataError
from ..fitting import POSES, fit_registered, fit_scan
from ..io.atomic import atomic_directory
from ..io.mesh import read_mesh, write_mesh
from ..io.reference_layout import read_index_file, read_tlmk
from ..model import MultilinearModel


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rmm-fit", description="Fit a learned multilinear model to a new face "
                                 "(a registered mesh in the model's topology, or a raw scan).")
    ap.add_argument("model", help="model .npz written by rmm-train (or MultilinearModel.save)")
    ap.add_argument("scan", help="the face: .off, .obj or .ply")
    ap.add_argument("--landmarks", help="the scan's landmarks (.tlmk, the original tool's format)")
    ap.add_argument("--landmark-ids", help="template vertex ids of the 13 landmarks (one file of integers, "
                    "LANDMARK_NAMES order), if the model does not carry them")
    ap.add_argument("--out", help="output folder (default: fit_<scan name>)")
    ap.add_argument("--pose", choices=POSES, help="registered meshes: the pose fitted (default rigid)")
    ap.add_argument("--scale", action="store_true", help="raw scans: fit a scale too (a similarity)")
    ap.add_argument("--prior-weight", type=float, help="weight of the coefficients' Gaussian prior "
                    "(default: fit_registered's 0 for registered meshes, fit_scan's 10 for scans)")
    ap.add_argument("--iterations", type=int, help="rounds (scans) or joint steps (registered)")
    ap.add_argument("--as-scan", action="store_true", help="fit a mesh in the model's topology as a raw scan")
    ap.add_argument("--figure", action="store_true", help="also write fit.png: the mean face on the scan's "
                    "landmarks and the fit, frontal view, coloured by distance to the scan")
    return ap


def run(args) -> dict:
    model = MultilinearModel.load(args.model)
    vertices, faces = read_mesh(args.scan)
    scan_path = Path(args.scan)
    out = Path(args.out) if args.out else Path(f"fit_{scan_path.stem}")
    registered = (not args.as_scan and vertices.shape[0] == model.num_vertices
                  and faces.shape == tuple(model.faces.shape) and np.array_equal(faces, model.faces.numpy()))
    if args.prior_weight is not None and not (args.prior_weight >= 0 and np.isfinite(args.prior_weight)):
        raise DataError(f"--prior-weight must be a finite number >= 0, got {args.prior_weight}")
    if args.iterations is not None and args.iterations < 0:
        raise DataError(f"--iterations must be >= 0, got {args.iterations}")
    ids = None
    if args.landmark_ids:
        ids = torch.from_numpy(read_index_file(args.landmark_ids))
        if ids.numel() and int(ids.max()) >= model.num_vertices:
            raise DataError(f"{args.landmark_ids}: vertex id {int(ids.max())} is outside the model's "
                            f"0..{model.num_vertices - 1}")
    t0 = time.perf_counter()
    options = {}
    if args.prior_weight is not None:
        options["prior_weight"] = args.prior_weight
    if args.iterations is not None:
        options["iterations"] = args.iterations
    model = model.to(torch.float64)
    if registered:
        if args.landmarks:
            print("rmm-fit: the mesh is in the model's topology: fitted as registered, --landmarks unused",
                  file=sys.stderr)
        fit = fit_registered(model, torch.from_numpy(vertices), pose=args.pose or "rigid", **options)
        kind = "registered"
        report = {"mean_residual_mm": float(fit.residuals.nanmean()),
                  "median_residual_mm": float(fit.residuals.nanmedian())}
    else:
        if args.pose is not None:
            raise DataError("--pose is for registered meshes; a raw scan is fitted with a rigid pose "
                            "(--scale for a similarity)")
        landmarks = torch.from_numpy(read_tlmk(args.landmarks)) if args.landmarks else None
        scan = Scan(torch.from_numpy(vertices), torch.from_numpy(faces) if len(faces) else None, landmarks,
                    scan_path.name)
        fit = fit_scan(model, scan, ids, scale=args.scale, **options)
        kind = "scan"
        report = fit.report[0]
    seconds = time.perf_counter() - t0
    T = fit.transform(0)
    result = {"model": str(args.model), "scan": str(args.scan), "fitted_as": kind, "seconds": seconds,
              "ranks": list(model.ranks), "w_id": fit.w_id[0].tolist(), "w_exp": fit.w_exp[0].tolist(),
              "model_to_scan": T.as_dict(), "energy": float(fit.energy[0]), **report}
    with atomic_directory(out) as tmp:
        write_mesh(tmp / "fit.off", fit.shapes[0].detach().numpy(), model.faces.numpy())
        write_mesh(tmp / "fit_on_scan.off", fit.posed()[0].detach().numpy(), model.faces.numpy())
        buf = io.BytesIO()
        np.savez(buf, w_id=fit.w_id[0].detach().numpy(), w_exp=fit.w_exp[0].detach().numpy(),
                 scale=np.float64(T.s), rotation=T.R.numpy(), translation=T.t.numpy(),
                 residuals=fit.residuals[0].detach().numpy())
        (tmp / "fit.npz").write_bytes(buf.getvalue())
        (tmp / "fit.json").write_text(json.dumps(result, indent=2))
        if args.figure:
            _figure(model, fit, vertices, tmp / "fit.png", scan_path.name)
    lines = [f"rmm-fit: {scan_path.name} fitted as {kind} in {seconds:.2f} s (model ranks {model.ranks})"]
    if kind == "registered":
        lines.append(f"  residual: mean {report['mean_residual_mm']:.3f} mm, median {report['median_residual_mm']:.3f} mm")
    else:
        lm = [v for v in report["landmark_residuals_mm"].values() if v is not None]
        lines.append(f"  distance to the scan: median {report['scan_distance_mm']:.3f} mm over "
                     f"{100 * report['coverage']:.1f}% of the model's vertices; noise {report['noise_mm']:.3f} mm; "
                     f"{report['rounds']} rounds")
        if lm:
            lines.append(f"  landmark residuals: mean {np.mean(lm):.2f} mm, max {np.max(lm):.2f} mm ({len(lm)} landmarks)")
    lines.append(f"  wrote {out}/: fit.off, fit_on_scan.off, fit.npz, fit.json" + (", fit.png" if args.figure else ""))
    print("\n".join(lines))
    return result


def _figure(model, fit, scan_vertices: np.ndarray, path: Path, name: str) -> None:
    """Before / after: the model's mean face placed by the fit's pose, and the fit, coloured by the
    distance of each vertex to the nearest scan point (the scan's frame). The scale ends at twice the
    mean face's median, so where the scan has a hole the colour saturates."""
    from scipy.spatial import cKDTree

    from ..report import error_faces_figure

    tree = cKDTree(scan_vertices)
    mu_id, _, mu_exp, _ = model.coefficient_distribution()
    T = fit.transform(0)
    before = T.apply(model(mu_id, mu_exp).detach().to(torch.float64)).numpy()
    after = fit.posed()[0].detach().numpy()
    errors = np.stack([tree.query(before)[0], tree.query(after)[0]])
    error_faces_figure(np.stack([before, after]), errors, model.faces.numpy(),
                       ["mean face", "fit"], path, vmax=float(max(np.quantile(errors[0], 0.5) * 2, 0.5)),
                       title=f"{name}: frontal view, coloured by distance to the nearest scan point",
                       label="distance to the scan (mm)")


def main(argv: Optional[Sequence[str]] = None) -> None:
    args = _parser().parse_args(argv)
    torch.set_default_dtype(torch.float64)
    try:
        run(args)
    except DataError as exc:
        print(f"rmm-fit: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except ValueError as exc:  # a setting out of range, from the fitting functions
        print(f"rmm-fit: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
