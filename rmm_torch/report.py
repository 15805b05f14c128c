"""Report figures (matplotlib, headless): per run and across a sweep of runs.

Per run (:func:`run_figures`, written to ``report/`` at the end of ``rmm-train``):
``model_quality.png`` (compactness, generalization and specificity per mode, paper Fig. 9),
``energies.png`` (energies per outer iteration), and with a known truth ``error_cumulative.png``
(share of vertices below an error, Fig. 7) and ``error_faces.png`` (completed shapes coloured by
per-vertex error, Figs. 2 and 6).

Across runs (:func:`sweep_figures`, ``rmm-report RUN_DIR...``): ``error_vs_rate.png`` (median
completion error against the rate that varies between the runs, Figs. 3 and 8) and
``components_for_90.png`` (Fig. 11).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

log = logging.getLogger(__name__)

RATES = ("missing_rate", "corrupt_rate", "permuted_rate")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def error_cdf(distances: np.ndarray, upto: float = 50.0, steps: int = 1001) -> Dict[str, list]:
    """Share of per-vertex errors at or below each threshold (mm), on one fixed grid 0..``upto`` so
    that runs of a sweep can be drawn together (the figure picks the visible range)."""
    d = np.sort(np.asarray(distances, dtype=float).ravel())
    mm = np.linspace(0.0, upto, steps)
    share = np.searchsorted(d, mm, side="right") / max(d.size, 1)
    return {"mm": mm.tolist(), "share": share.tolist()}


def _nice_ceil(x: float) -> float:
    steps = [m * 10.0 ** k for k in range(-3, 4) for m in (1, 2, 5)]
    return next((v for v in steps if v >= x), steps[-1])


def model_quality_figure(metrics: dict, path: Path, title: str = "") -> Path:
    plt = _plt()
    from matplotlib.ticker import MaxNLocator

    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5))
    for row, mode in enumerate(("identity", "expression")):
        comp = metrics["compactness"][mode]
        ax = axes[row, 0]
        ax.plot(range(1, len(comp) + 1), [100 * c for c in comp], marker="o")
        ax.set_ylim(min(85.0, 100 * min(comp)) - 2, 101)
        c90 = metrics.get("components_for_90", {}).get(mode)
        if c90:
            ax.axhline(90, color="grey", ls="--", lw=0.8)
            ax.annotate(f"90% reached with {c90}", (c90, 90), textcoords="offset points", xytext=(8, 6), fontsize=8)
        ax.set_ylabel("cumulative variance (%)")
        ax.set_title(f"compactness, {mode} mode")
        for col, key in ((1, "generalization"), (2, "specificity")):
            ax = axes[row, col]
            res = metrics.get(key, {}).get(mode)
            if res:
                ax.plot(res["components"], res["error"], marker="o")
            ax.set_ylabel("error (mm)")
            ax.set_title(f"{key}, {mode} mode")
        for ax in axes[row]:
            ax.set_xlabel(f"{mode} components")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def energies_figure(history: List[dict], path: Path) -> Optional[Path]:
    if not history:
        return None
    plt = _plt()
    from matplotlib.ticker import MaxNLocator

    keys = [k for k in ("E_C", "E_R_mean", "E_D_mean") if k in history[0]]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.5 * len(keys), 3.6), squeeze=False)
    labels = {"E_C": "E_C (compactness)", "E_R_mean": "mean E_R (smoothness, mm²)",
              "E_D_mean": "mean E_D (scan distance, mm²)"}
    for ax, k in zip(axes[0], keys):
        ax.plot([h["iteration"] for h in history], [h[k] for h in history], marker="o")
        ax.set_xlabel("outer iteration")
        ax.set_title(labels[k])
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def cumulative_error_figure(curves: Dict[str, Dict[str, list]], path: Path, title: str = "") -> Path:
    """``curves``: name -> error_cdf dict."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    for name, c in curves.items():
        ax.plot(c["mm"], [100 * s for s in c["share"]], label=name)
    # visible range: where every curve has reached 97% (the tail is flat and only squeezes the rest)
    reach = [next((m for m, sh in zip(c["mm"], c["share"]) if sh >= 0.97), c["mm"][-1]) for c in curves.values()]
    ax.set_xlim(0, _nice_ceil(1.2 * max(reach + [1e-3])))
    ax.set_xlabel("per-vertex error (mm)")
    ax.set_ylabel("vertices with at most this error (%)")
    ax.set_title(title or "cumulative completion error")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def error_faces_figure(shapes: np.ndarray, errors: np.ndarray, faces: np.ndarray, names: Sequence[str], path: Path,
                       vmax: Optional[float] = None,
                       title: str = "completed shapes, frontal view, coloured by distance to the truth",
                       label: str = "per-vertex error (mm)") -> Path:
    """Frontal (x, y) renderings of ``shapes`` [k, n, 3] coloured by per-vertex ``errors`` [k, n] (mm)."""
    plt = _plt()
    k = len(shapes)
    vmax = float(vmax if vmax is not None else max(np.quantile(errors, 0.99), 1e-6))
    fig, axes = plt.subplots(1, k, figsize=(3.0 * k + 1.2, 3.8), squeeze=False)
    im = None
    for ax, v, err, name in zip(axes[0], shapes, errors, names):
        face_err = err[faces].mean(1)
        im = ax.tripcolor(v[:, 0], v[:, 1], faces, facecolors=face_err, cmap="viridis", vmin=0, vmax=vmax)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(f"{name}\nmedian {np.median(err):.2f} mm", fontsize=9)
    fig.colorbar(im, ax=list(axes[0]), label=label, shrink=0.85)
    fig.suptitle(title, fontsize=10, y=1.06)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


#: the audit figure shows at most this many suspects, the most suspect first
AUDIT_THUMBNAILS = 6
#: the error figure shows at most this many completed shapes
ERROR_THUMBNAILS = 4


def run_figures(out_dir, metrics: dict, shapes=None, truth=None, unknown=None, faces=None, names=None,
                corrupt=None, suspects=None, estimated=None) -> List[Path]:
    """All per-run figures into ``out_dir``; arrays as numpy ([d2, d3, n, 3], bool [d2, d3], [F, 3]).
    ``suspects``: (label, vertices [n, 3], distances [n] mm) of the audit's suspects, most suspect
    first: ``audit.png``. ``estimated``: (label, vertices [n, 3], estimated error [n] mm) of completed
    shapes: without a truth, ``error_faces.png`` shows their estimated error maps instead."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [model_quality_figure(metrics, out / "model_quality.png", metrics.get("database", ""))]
    history = next((st.get("history", []) for st in metrics.get("stages", []) if st["stage"] == "shape_wise"), [])
    p = energies_figure(history, out / "energies.png")
    if p:
        written.append(p)
    if "completion_error_cdf" in metrics:
        written.append(cumulative_error_figure({"this run": metrics["completion_error_cdf"]},
                                               out / "error_cumulative.png"))
    if truth is not None and unknown is not None and unknown.any():
        picked = [s for s in np.argwhere(corrupt)[:2]] if corrupt is not None else []
        picked += [s for s in np.argwhere(unknown & ~(corrupt if corrupt is not None else False))[:4 - len(picked)]]
        slots = np.array(picked)
        err = np.linalg.norm(shapes[slots[:, 0], slots[:, 1]] - truth[slots[:, 0], slots[:, 1]], axis=-1)
        kinds = ["corrupt scan" if corrupt is not None and corrupt[i, e] else "missing" for i, e in slots]
        labels = [f"{names[i][e].rsplit('.', 1)[0] if names else (i, e)} ({k})" for (i, e), k in zip(slots, kinds)]
        written.append(error_faces_figure(shapes[slots[:, 0], slots[:, 1]], err, faces, labels,
                                          out / "error_faces.png"))
    elif estimated:
        written.append(_ranked_faces(estimated[:ERROR_THUMBNAILS], faces, out / "error_faces.png",
                                     "completed shapes, largest estimated error first, coloured by the estimated "
                                     "error (no ground truth)", "estimated error (mm)"))
    if suspects:
        written.append(_ranked_faces(suspects[:AUDIT_THUMBNAILS], faces, out / "audit.png",
                                     "suspect registrations, most suspect first, coloured by their distance from "
                                     "what the other shapes say", "distance (mm)"))
    return written


def _ranked_faces(shown, faces, path: Path, title: str, label: str) -> Path:
    """:func:`error_faces_figure` of (label, vertices [n, 3], per-vertex mm [n]) triples, in order."""
    return error_faces_figure(np.stack([v for _, v, _ in shown]), np.stack([m for _, _, m in shown]), faces,
                              [name for name, _, _ in shown], path, title=title, label=label)


def _varying_rate(runs: List[dict]) -> str:
    for key in RATES:
        if len({r.get("data", {}).get(key) for r in runs}) > 1:
            return key
    return "missing_rate"


def sweep_figures(run_dirs: Sequence, out_dir) -> List[Path]:
    """Figures across runs (each a run dir with ``metrics.json``)."""
    from .errors import DataError

    runs, skipped = [], []
    for d in run_dirs:
        f = Path(d) / "metrics.json"
        try:
            if not f.is_file():
                raise DataError(f"{d}: not a finished rmm-train run dir (no metrics.json)")
            try:
                m = json.loads(f.read_text())
            except json.JSONDecodeError as exc:
                raise DataError(f"{f}: not valid JSON ({exc})") from None
        except DataError as exc:  # a failed or unfinished run of a sweep: the others still make figures
            skipped.append(str(exc))
            continue
        m["_dir"] = str(d)
        runs.append(m)
    if not runs:
        raise DataError("; ".join(skipped))
    for reason in skipped:
        log.warning("skipped %s", reason)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plt = _plt()
    written = []
    key = _varying_rate(runs)
    with_err = sorted((r for r in runs if "completion_error_mm" in r), key=lambda r: r.get("data", {}).get(key, 0))
    if with_err:
        fig, ax = plt.subplots(figsize=(5.5, 4.2))
        x = [100 * r.get("data", {}).get(key, 0.0) for r in with_err]
        ax.plot(x, [r["completion_error_mm"]["median"] for r in with_err], marker="o", label="median")
        ax.plot(x, [r["completion_error_mm"]["mean"] for r in with_err], marker="s", ls="--", label="mean")
        ax.set_xlabel(key.replace("_", " ").replace("rate", "(%)"))
        ax.set_ylabel("completion error (mm)")
        ax.set_ylim(bottom=0)
        ax.set_title("completion error against " + key.split("_")[0] + " share")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "error_vs_rate.png", dpi=110)
        plt.close(fig)
        written.append(out / "error_vs_rate.png")
        cdfs = {f"{key.split('_')[0]} {100 * r.get('data', {}).get(key, 0):.0f}%": r["completion_error_cdf"]
                for r in with_err if "completion_error_cdf" in r}
        if cdfs:
            written.append(cumulative_error_figure(cdfs, out / "error_cumulative.png"))
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    order = sorted(runs, key=lambda r: r.get("data", {}).get(key, 0))
    labels = [f"{100 * r.get('data', {}).get(key, 0):.0f}%" for r in order]
    xs = np.arange(len(order))
    for off, mode in ((-0.2, "identity"), (0.2, "expression")):
        ax.bar(xs + off, [r["components_for_90"][mode] for r in order], width=0.4, label=f"{mode} mode")
    ax.set_xticks(xs, labels)
    ax.set_xlabel(key.replace("_", " ").replace("rate", "(%)"))
    ax.set_ylabel("components for 90% of the variability")
    from matplotlib.ticker import MaxNLocator

    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(out / "components_for_90.png", dpi=110)
    plt.close(fig)
    written.append(out / "components_for_90.png")
    return written


def main(argv: Optional[Sequence[str]] = None) -> None:
    """``rmm-report RUN_DIR... [--out DIR]``: sweep figures over finished runs."""
    import argparse
    import sys

    from .errors import DataError

    ap = argparse.ArgumentParser(prog="rmm-report", description="Figures across rmm-train run dirs.")
    ap.add_argument("runs", nargs="+", help="run dirs (each with metrics.json); e.g. multirun/<date>/<time>/*")
    ap.add_argument("--out", default="report", help="folder for the figures (default: ./report)")
    args = ap.parse_args(argv)
    logging.basicConfig(format="rmm-report: %(levelname)s: %(message)s")
    # a shell glob over a multirun folder also yields Hydra's multirun.yaml: only folders are runs
    runs = [r for r in args.runs if Path(r).is_dir() or not Path(r).exists()]
    try:
        if not runs:
            raise DataError(f"none of {', '.join(args.runs)} is a run dir")
        paths = sweep_figures(runs, args.out)
    except DataError as exc:
        print(f"rmm-report: error: {exc}", file=sys.stderr)
        sys.exit(2)
    print("\n".join(f"wrote {p}" for p in paths))
