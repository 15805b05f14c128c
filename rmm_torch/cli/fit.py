"""``rmm-fit MODEL.npz SCAN.(off|obj|ply) [--landmarks FILE] [--landmark-set SET] [--out DIR]``: fit a
learned model to a new face and write the result.

A mesh in the model's topology (same vertex count and triangles) is fitted as a registered mesh
(:func:`rmm_torch.fitting.fit_registered`, with a rigid pose unless ``--pose`` says otherwise);
anything else as a raw scan (:func:`rmm_torch.fitting.fit_scan`), placed by its landmarks
(``--landmarks``: ``.tlmk``, ``.npy`` or text, :mod:`rmm_torch.io.landmarks`) or by ``--transform``.
Which template points the landmarks are: their names, or ``--landmark-set`` (``canonical``,
``ibug68``, ``ibug51``: from the model, which ``rmm-train`` writes with its landmark points; or a
file of template points). Mirrored labels, a transform the landmarks contradict, and a fit that
failed (placed backwards, slid off the face) end in one line and exit code 2. Writes, all or
nothing, into ``--out`` (default ``fit_<scan name>``):

- ``fit.off``: the fitted face in the model's topology and frame;
- ``fit_on_scan.off``: the same placed on the scan (the pose applied);
- ``fit.npz``: ``w_id``, ``w_exp``, ``scale``, ``rotation``, ``translation`` (model -> scan),
  ``residuals`` (per vertex, mm; NaN where the scan says nothing);
- ``fit.json``: the same numbers, the settings and the fit's report (distance to the scan,
  coverage, each landmark's residual, the held-out landmarks' errors, the landmark noise).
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
from ..geometry import Similarity
from ..landmarks import CONVENTIONS, LANDMARK_NAMES
from ..errors import DataError
from ..fitting import POSES, fit_registered, fit_scan
from ..io.atomic import atomic_directory
from ..io.mesh import read_mesh, write_mesh
from ..io.landmarks import read_landmark_set, read_scan_landmarks
from ..model import MultilinearModel


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rmm-fit", description="Fit a learned multilinear model to a new face "
                                 "(a registered mesh in the model's topology, or a raw scan).")
    ap.add_argument("model", help="model .npz written by rmm-train (or MultilinearModel.save)")
    ap.add_argument("scan", help="the face: .off, .obj or .ply")
    ap.add_argument("--landmarks", help="the scan's landmarks: .tlmk, .npy ([L, 3] in the set's order, NaN rows "
                    "absent) or text ('name x y z' or 'x y z' per line)")
    ap.add_argument("--landmark-set", help="which template points the landmarks are: canonical, ibug68, ibug51 (the "
                    "model's), or a file of template points ('name vertex' or 'name v0 v1 v2 b0 b1 b2' per line, or "
                    "vertex ids); default: the landmark file's names, else the model's points of that count")
    ap.add_argument("--mirror-landmarks", action="store_true", help="exchange the landmarks' left and right labels "
                    "(a scan annotated from the viewer's side)")
    ap.add_argument("--hold-out", help="comma-separated landmark names the fit does not use; fit.json reports their "
                    "errors (the one check of correspondence a real scan allows)")
    ap.add_argument("--transform", help="a JSON placement to start from, model -> scan: a fit.json (its "
                    "model_to_scan) or {scale, rotation, translation}")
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
        lset, landmarks = _scan_landmarks(model, args)
        scan = Scan(torch.from_numpy(vertices), torch.from_numpy(faces) if len(faces) else None, landmarks,
                    scan_path.name)
        hold_out = [h.strip() for h in args.hold_out.split(",") if h.strip()] if args.hold_out else ()
        fit = fit_scan(model, scan, lset, scale=args.scale, hold_out=hold_out, mirror_landmarks=args.mirror_landmarks,
                       transform=_read_transform(args.transform) if args.transform else None, **options)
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
            lines.append(f"  landmark residuals: mean {np.mean(lm):.2f} mm, max {np.max(lm):.2f} mm ({len(lm)} landmarks; "
                         f"their noise estimated at {report['landmark_sigma_mm']:.2f} mm)")
        held = report["held_out_errors_mm"]
        if held:
            worst = max(held, key=held.get)
            lines.append(f"  held-out landmarks: mean error {np.mean(list(held.values())):.2f} mm over {len(held)}, "
                         f"worst {worst} {held[worst]:.2f} mm")
    lines.append(f"  wrote {out}/: fit.off, fit_on_scan.off, fit.npz, fit.json" + (", fit.png" if args.figure else ""))
    print("\n".join(lines))
    return result


def _scan_landmarks(model, args):
    """(the landmark set or None, the scan's landmarks [L, 3] or None) from --landmark-set and --landmarks."""
    base = None
    if args.landmark_set in CONVENTIONS:
        if model.landmark_set is None:
            raise DataError(f"{args.model}: the model carries no landmark points to take '{args.landmark_set}' from "
                            "(give --landmark-set FILE)")
        base = model.landmark_set.convention(args.landmark_set, f"{args.model}'s landmarks")
    elif args.landmark_set:
        base = read_landmark_set(args.landmark_set, model.num_vertices)
    if not args.landmarks:
        if base is not None:
            raise DataError("--landmark-set needs --landmarks (the scan's positions of those points)")
        return None, None
    positions, names = read_scan_landmarks(args.landmarks, base)
    if names is None:
        return base, torch.from_numpy(positions)
    source = base or model.landmark_set
    if source is None:
        raise DataError(f"{args.model}: the model carries no landmark points; give --landmark-set FILE")
    if tuple(names) == LANDMARK_NAMES and not set(names) <= set(source.names):
        return source.convention("canonical", f"{args.model}'s landmarks"), torch.from_numpy(positions)
    return source.subset(names, f"the landmark set ({args.landmarks}'s names)"), torch.from_numpy(positions)


def _read_transform(path) -> Similarity:
    """A model -> scan placement from JSON: a fit.json's ``model_to_scan`` or {scale, rotation, translation}."""
    try:
        data = json.loads(Path(path).read_text())
        data = data.get("model_to_scan", data)
        T = Similarity(float(data["scale"]), torch.tensor(data["rotation"], dtype=torch.float64),
                       torch.tensor(data["translation"], dtype=torch.float64))
    except FileNotFoundError:
        raise DataError(f"{path}: transform file does not exist") from None
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise DataError(f"{path}: not a transform (JSON with scale, rotation [3x3], translation [3]; {exc!r})") from None
    R = T.R
    if R.shape != (3, 3) or T.t.shape != (3,) or not T.s > 0 or \
            not torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-6) or float(torch.linalg.det(R)) < 0:
        raise DataError(f"{path}: the transform needs scale > 0, a 3x3 rotation (orthonormal, det +1) and a 3-vector")
    return T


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
