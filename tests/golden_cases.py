"""The golden outputs every refactoring must keep: runs of ``rmm-train`` (its ``run`` function on a
composed configuration) on the demo, the real example (default and paper mode) and Surrey-model
databases for missing shapes, corrupt scans, relabelling and vertex correspondence, on the plain and
the harder generator.

Each case keeps the shapes (a sketch: per slot, K random-sign projections of its 3n coordinates, so
a change of 1e-9 mm in any coordinate shows), the permutation, the chosen estimator, the scan-fit
choice and the metrics (metrics.json without timings). ``python tests/golden_cases.py --write``
records them into ``tests/golden/golden.json``; ``tests/test_golden.py`` compares a fresh run with it.
"""
from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Dict, List

import numpy as np

HERE = Path(__file__).resolve().parent
SHARED = HERE.parents[0].parent / "shared" / "data"
EXAMPLE = SHARED / "rmm_example"
SFM = SHARED / "sfm_face_3448.npz"
GOLDEN = HERE / "golden" / "golden.json"

#: random-sign projections per slot in the shape sketch
SKETCH = 4
#: largest difference allowed in a sketch entry or a metric (mm or the metric's unit)
ABS_TOL = 1e-9
REL_TOL = 1e-9

_FIXED = ["trainer.runtime.threads=1", "metrics.specificity_samples=500", "progress=false"]
_SFM = ["data=sfm", f"data.path={SFM}"]
_HARDER = ["data.spatial_variation=1.0"]

#: name -> (what it needs: None, "example" or "sfm"; Hydra overrides)
CASES: Dict[str, tuple] = {
    "demo": (None, ["experiment=full"]),
    "demo_float32": (None, ["experiment=full", "trainer.dtype=float32", "data.identities=8", "data.expressions=5",
                            "data.seed=2"]),
    "builtin_correspondence_paper": (None, ["experiment=correspondence", "data.identities=8", "data.expressions=4",
                                            "trainer.correspondence.criterion=paper", "trainer.outer_iterations=1"]),
    "example_default": ("example", ["data=reference_layout", f"data.root={EXAMPLE}"]),
    "example_paper": ("example", ["data=reference_layout", f"data.root={EXAMPLE}", "trainer=paper",
                                  "trainer.outer_iterations=3"]),
    "sfm_missing_plain": ("sfm", _SFM + ["experiment=missing", "data.identities=20", "data.expressions=7"]),
    "sfm_missing_harder": ("sfm", _SFM + _HARDER + ["experiment=missing", "data.identities=20",
                                                    "data.expressions=7"]),
    "sfm_corrupt_plain": ("sfm", _SFM + ["experiment=corrupt", "data.identities=12", "data.expressions=6"]),
    "sfm_corrupt_harder": ("sfm", _SFM + _HARDER + ["experiment=corrupt", "data.identities=12",
                                                    "data.expressions=6"]),
    "sfm_relabel_plain": ("sfm", _SFM + ["experiment=relabel", "data.identities=12", "data.expressions=6",
                                         "data.permuted_rate=0.25", "data.missing_rate=0.1"]),
    "sfm_relabel_harder": ("sfm", _SFM + _HARDER + ["experiment=relabel", "data.identities=12",
                                                    "data.expressions=6", "data.permuted_rate=0.25",
                                                    "data.missing_rate=0.1"]),
    "sfm_correspondence_plain": ("sfm", _SFM + ["experiment=correspondence", "data.identities=10",
                                                "data.expressions=6", "data.drifted_rate=0.3", "data.drift_mm=4"]),
    "sfm_correspondence_harder": ("sfm", _SFM + _HARDER + ["experiment=correspondence", "data.identities=10",
                                                           "data.expressions=6", "data.drifted_rate=0.3",
                                                           "data.drift_mm=4"]),
}


def available(name: str) -> bool:
    need = CASES[name][0]
    return need is None or (need == "example" and EXAMPLE.is_dir()) or (need == "sfm" and SFM.is_file())


def sketch(shapes: np.ndarray) -> List[List[float]]:
    """[d2 * d3][SKETCH] random-sign projections of each slot's coordinates (slot order i * d3 + e)."""
    d2, d3 = shapes.shape[:2]
    flat = shapes.reshape(d2 * d3, -1).astype(np.float64)
    signs = np.random.default_rng(12345).choice([-1.0, 1.0], size=(flat.shape[1], SKETCH))
    return (flat @ signs).tolist()


def _leaves(tree, prefix: str = "") -> Dict[str, object]:
    """{dotted path: number, string, bool or None} of a JSON tree; lists index by position."""
    out: Dict[str, object] = {}
    items = tree.items() if isinstance(tree, dict) else enumerate(tree)
    for key, value in items:
        path = f"{prefix}{key}"
        if isinstance(value, (dict, list)):
            out.update(_leaves(value, path + "."))
        else:
            out[path] = value
    return out


#: metrics.json keys not kept: timings, the data settings (paths), and the error CDF (1001 numbers a
#: run, a function of the completed shapes, which the sketch keeps)
_SKIPPED = ("seconds", "peak_memory_mb", "completion_error_cdf", "data.")


def legacy_view(metrics: dict) -> dict:
    """metrics.json in the layout the golden file was recorded in: the stages' reports (``stages``,
    in the order they ran) back under the keys they had before the stage protocol."""
    if "stages" not in metrics:
        return metrics
    # the error estimates came after the golden file: their own tests keep them (test_error_estimates)
    out = {k: v for k, v in metrics.items() if k not in ("stages", "error_estimates_vs_truth")}
    stages = {st["stage"]: st for st in metrics["stages"]}  # a later stage of a name wins
    validation = [st["self_validation"] for st in metrics["stages"] if "self_validation" in st]
    if validation:
        out["self_validation"] = validation[-1]
    shape_wise = stages.get("shape_wise", {})
    if shape_wise.get("history"):
        out["history"] = shape_wise["history"]
    scans = stages.get("scans", {})
    if scans.get("corrupt_scans"):  # E_D and transforms as the shape-wise pass left them
        out["corrupt_scans"] = {name: {**entry, **shape_wise.get("corrupt_scans", {}).get(name, {})}
                                for name, entry in scans["corrupt_scans"].items()}
    if scans.get("scan_fit_choice") is not None:
        out["scan_fit_choice"] = scans["scan_fit_choice"]
    if "correspondence" in stages:
        out["correspondence"] = {k: v for k, v in stages["correspondence"].items() if k != "stage"}
    if "relabel" in stages:
        out["relabelling"] = stages["relabel"]["passes"]
    return out


def outcome(shapes: np.ndarray, permutation: np.ndarray, metrics: dict) -> dict:
    """What a finished run produced, as the golden file keeps it."""
    metrics = legacy_view(json.loads(json.dumps(metrics)))  # as metrics.json holds it (tuples as lists)
    leaves = {k: v for k, v in _leaves(metrics).items()
              if not any(k.startswith(s) or f".{s}" in k or k.endswith(s) for s in _SKIPPED)}
    return {"permutation": np.asarray(permutation).tolist(), "dtype": str(shapes.dtype),
            "sketch": sketch(shapes), "metrics": leaves}


#: the cases run through the whole CLI (outputs written and read back); the others through the
#: library, as a Python user would (no figures or TensorBoard, which cost seconds a run)
THROUGH_CLI = ("demo",)


def run_case(name: str) -> dict:
    from hydra import compose, initialize_config_dir

    from rmm_torch.cli.train import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="config", overrides=CASES[name][1] + _FIXED)
    if name in THROUGH_CLI:
        from rmm_torch.cli.train import run

        with tempfile.TemporaryDirectory() as tmp:
            run(cfg, Path(tmp))
            saved = np.load(Path(tmp) / "shapes.npz")
            return outcome(saved["shapes"], saved["permutation"], json.loads((Path(tmp) / "metrics.json").read_text()))
    return outcome(*fit_case(cfg))


def fit_case(cfg):
    """(shapes, permutation, metrics) of the composed configuration ``cfg`` through the library."""
    from rmm_torch.cli.train import settings_of
    from rmm_torch.data import load_data
    from rmm_torch.evaluate import evaluate
    from rmm_torch.trainer import RMMTrainer

    data, trainer = settings_of(cfg)
    loaded = load_data(data, trainer.dtype)
    result = RMMTrainer(trainer).fit(loaded.database)
    metrics = evaluate(result, loaded.database, loaded.truth, loaded.true_permutation, cfg.metrics.specificity_samples,
                       cfg.metrics.seed)
    return result.shapes.numpy(), result.permutation.numpy(), metrics


#: metrics recorded before a setting became a constant, and no longer reported (the value is fixed)
RETIRED = ("scan_fit_choice.model_prior_weight",)


def differences(expected: dict, got: dict) -> List[str]:
    """Human-readable differences between two outcomes (empty: the same)."""
    out = []
    if expected["permutation"] != got["permutation"]:
        out.append(f"permutation {expected['permutation']} -> {got['permutation']}")
    if expected["dtype"] != got["dtype"]:
        out.append(f"dtype {expected['dtype']} -> {got['dtype']}")
    a, b = np.asarray(expected["sketch"]), np.asarray(got["sketch"])
    if a.shape != b.shape:
        out.append(f"sketch shape {a.shape} -> {b.shape}")
    else:
        worst = float(np.abs(a - b).max()) if a.size else 0.0
        if worst > ABS_TOL:
            slots = sorted(set(np.flatnonzero(np.abs(a - b).max(1) > ABS_TOL).tolist()))
            out.append(f"shapes: sketch differs by up to {worst:.3g} at slots {slots[:10]}")
    em = {k: v for k, v in expected["metrics"].items() if k not in RETIRED}
    gm = got["metrics"]
    for key in sorted(set(em) | set(gm)):
        if key not in gm:
            out.append(f"metric {key}: missing (was {em[key]!r})")
        elif key not in em:
            out.append(f"metric {key}: new ({gm[key]!r})")
        elif not _same(em[key], gm[key]):
            out.append(f"metric {key}: {em[key]!r} -> {gm[key]!r}")
    return out


def _same(a, b) -> bool:
    if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, (int, float)) or not isinstance(b, (int, float)):
        return a == b
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= ABS_TOL + REL_TOL * abs(a)


def main(argv: List[str]) -> None:
    names = [a for a in argv if not a.startswith("--")] or list(CASES)
    if "--write" in argv:
        golden = json.loads(GOLDEN.read_text()) if GOLDEN.is_file() else {}
        for name in names:
            if not available(name):
                print(f"{name}: skipped (data absent)")
                continue
            golden[name] = run_case(name)
            print(f"{name}: recorded")
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(json.dumps(golden, indent=0, sort_keys=True))
        return
    golden = json.loads(GOLDEN.read_text())
    for name in names:
        diff = differences(golden[name], run_case(name)) if available(name) else ["skipped"]
        print(f"{name}: {'same' if not diff else chr(10).join(diff)}")


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    main(sys.argv[1:])
