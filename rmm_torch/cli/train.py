"""``rmm-train``: Hydra app that completes a database, learns the model and writes a run folder.

Outputs in the Hydra run dir: ``model.npz``, ``shapes/`` (every slot under its input name),
``shapes.npz`` (``shapes`` [d2, d3, n, 3] in the run's dtype in the result's labelling and ``permutation``),
``FileCollection.txt``, ``metrics.json`` and TensorBoard events under ``tb/``. While the shape-wise
pass runs, ``checkpoint.pt`` is updated after every outer iteration; ``resume=true`` (with
``hydra.run.dir`` set to the killed run's dir) continues from it. They are staged in
a temporary folder and moved in only when everything was written.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import sys
from pathlib import Path
from typing import List, Optional

import hydra
import numpy as np
import torch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .. import progress
from ..completion import baselines
from ..config import RMMConfig
from ..data import DataSettings, load_data
from ..errors import DataError
from ..evaluate import evaluate, summary
from ..io.reference_layout import write_file_collection, write_shapes
from ..logger import TensorBoardLogger
from ..report import run_figures
from ..trainer import RMMTrainer

log = logging.getLogger("rmm_torch.cli")


def _conf_dir() -> Path:
    """The configuration folder: the package ``rmm_torch.conf`` (the top-level ``conf/`` of the
    checkout, mapped into the package by setup.cfg, or its copy inside an installed wheel)."""
    try:
        import rmm_torch.conf as conf
    except ImportError:  # run from a checkout that was never installed
        return Path(__file__).resolve().parents[2] / "conf"
    return Path(conf.__file__).resolve().parent


CONF_DIR = _conf_dir()

# the trainer's options come from the settings classes themselves (one source each: the defaults, and
# the paper preset of RMMConfig.paper()); the data sources are conf/data/*.yaml on this schema
ConfigStore.instance().store(group="trainer", name="default", node=RMMConfig)
ConfigStore.instance().store(group="trainer", name="paper", node=RMMConfig.paper())
ConfigStore.instance().store(group="data", name="data_schema", node=DataSettings)


def settings_of(cfg: DictConfig):
    """(DataSettings, RMMConfig) of a composed configuration, validated: a bad value raises a
    DataError naming the setting."""
    try:
        data, trainer = OmegaConf.to_object(cfg.data), OmegaConf.to_object(cfg.trainer)
    except OmegaConfBaseException as exc:  # a missing (???) or mistyped value
        key = getattr(exc, "full_key", "") or "configuration"
        raise DataError(f"{key}: {getattr(exc, 'msg', exc)}".splitlines()[0]) from None
    try:
        data.validate()
        trainer.validate()
    except ValueError as exc:
        raise DataError(str(exc)) from None
    return data, trainer


def log_meshes(logger, result, db, truth, count: int = 3) -> None:
    """A few completed shapes as TensorBoard meshes, coloured by per-vertex error (truth known) or
    by how far the result moved them from the AVS estimate (dark: 0, yellow: the 99th percentile)."""
    import matplotlib

    estimate = result.in_input_order()
    unknown = (~db.registered).nonzero().tolist()[:count]
    if not unknown:
        return
    reference = truth if truth is not None else baselines.avs(db)
    cmap = matplotlib.colormaps["viridis"]
    for i, e in unknown:
        d = (estimate[i, e] - reference[i, e]).norm(dim=-1).numpy()
        colours = (255 * cmap(d / max(float(np.quantile(d, 0.99)), 1e-9))[:, :3]).astype("uint8")
        what = "error" if truth is not None else "change"
        logger.mesh(f"completed/{db.slot_name(i, e).rsplit('.', 1)[0]}_{what}", estimate[i, e], db.faces,
                    torch.from_numpy(colours))


def log_figures(logger, paths) -> None:
    import matplotlib.image as mpimg

    for p in paths:
        logger.image(f"report/{p.stem}", mpimg.imread(str(p))[:, :, :3])


def _fit(trainer: RMMTrainer, db, ckpt: Path, resume: bool):
    if not resume:
        ckpt.unlink(missing_ok=True)  # a stale checkpoint of an earlier run in this dir
        return trainer.fit(db)
    if not ckpt.is_file():
        raise DataError(f"{ckpt}: no checkpoint to resume from (resume=true continues a killed run in "
                        f"its own run dir: pass hydra.run.dir=<that dir>)")
    return trainer.fit(db, resume_from=ckpt)


def _write_outputs(staging: Path, result, db, metrics: dict) -> None:
    """The model, the shapes (meshes, file collection, npz) and the metrics, into ``staging``."""
    result.model.save(staging / "model.npz")
    (staging / "shapes").mkdir()
    write_shapes(staging / "shapes", result.shapes, db.faces, db.names, result.permutation)
    write_file_collection(staging / "FileCollection.txt", db.names, result.permutation)
    (staging / "metrics.json").write_text(json.dumps(metrics, indent=1))
    np.savez(staging / "shapes.npz", shapes=result.shapes.numpy(), permutation=result.permutation.numpy())


def run(cfg: DictConfig, run_dir: Path) -> dict:
    data_settings, trainer_cfg = settings_of(cfg)
    wanted = cfg.get("progress", "auto")
    trainer_cfg.runtime.progress = sys.stderr.isatty() if wanted == "auto" else bool(wanted)
    progress.enable(trainer_cfg.runtime.progress)  # reading and writing too, not only the fit
    loaded = load_data(data_settings, trainer_cfg.dtype)
    db, truth = loaded.database, loaded.truth
    log.info("database: %s", db.describe())
    staging = run_dir / ".staging"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    try:
        ckpt = run_dir / "checkpoint.pt"
        trainer_cfg.runtime.checkpoint = str(ckpt)
        with TensorBoardLogger(staging / "tb") as logger:
            result = _fit(RMMTrainer(trainer_cfg, logger), db, ckpt, bool(cfg.get("resume", False)))
            metrics = evaluate(result, db, truth, loaded.true_permutation, cfg.metrics.specificity_samples,
                               cfg.metrics.seed)
            metrics["data"] = OmegaConf.to_container(cfg.data, resolve=True)
            audit = result.audit
            suspects = None if audit is None else [(audit.describe(s).replace(", ", "\n", 1), db.shapes[s].numpy(),
                                                    audit.maps[s].numpy()) for s in audit.suspects]
            completed = result.in_input_order()
            ee = result.error_estimates
            estimated = None if ee is None else [
                (f"{ee.names[s].rsplit('.', 1)[0]} ({ee.kinds[s]})\nestimated {ee.estimates[s]:.2f} mm",
                 completed[s].numpy(), ee.maps[s].numpy()) for s in sorted(ee.estimates, key=lambda s: -ee.estimates[s])]
            figures = run_figures(staging / "report", metrics, completed.numpy(),
                                  None if truth is None else truth.numpy(), (~db.registered).numpy(),
                                  db.faces.numpy(), db.names, db.corrupt.numpy(), suspects, estimated)
            logger.metrics(metrics)
            log_meshes(logger, result, db, truth)
            log_figures(logger, figures)
        _write_outputs(staging, result, db, metrics)
        for entry in staging.iterdir():
            target = run_dir / entry.name
            if target.exists():
                shutil.rmtree(target) if target.is_dir() else target.unlink()
            os.replace(entry, target)
        ckpt.unlink(missing_ok=True)  # the outputs are complete: nothing left to resume
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    lines = summary(result, db, metrics)
    lines += [f"  model:  {run_dir / 'model.npz'}", f"  shapes: {run_dir / 'shapes'}",
              f"  figures: {run_dir / 'report'}",
              f"  metrics: {run_dir / 'metrics.json'}", f"  TensorBoard: tensorboard --logdir {run_dir / 'tb'}"]
    print("\n".join(lines))
    return metrics


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def _hydra_main(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        run(cfg, run_dir)
    except DataError as exc:  # bad input or an out-of-range setting: one line, exit 2
        _to_log_files(f"rmm-train: error: {exc}")
        print(f"rmm-train: error: {exc}", file=sys.stderr)
        sys.exit(2)


def _to_log_files(message: str) -> None:
    """Write ``message`` to the run's log files (Hydra's ``train.log``) only: the console gets the
    one-line error from the caller."""
    record = logging.LogRecord("rmm_torch.cli", logging.ERROR, __file__, 0, message, None, None)
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            handler.handle(record)


def override_error(overrides: List[str]) -> Optional[str]:
    """Why Hydra cannot compose the configuration with ``overrides`` (a wrong type, an unknown key or
    option, a syntax error), in one line; None when it can. Hydra would print a multi-line report and
    exit 1; the project's convention for a bad setting is one line and exit 2."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            compose(config_name="config", overrides=overrides)
    except (HydraException, OmegaConfBaseException) as exc:
        parts = []
        for err in (exc, exc.__cause__):
            if err is None:
                continue
            text = str(err).split("\nConfig search path:")[0].replace("\n\t", ", ").replace(":, ", ": ")
            lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith(
                ("full_key:", "object_type=", "See https://", "Set the environment"))]
            parts.append(" ".join(lines))
        return "; ".join(p for p in parts if p)
    return None


#: the documentation of the configuration's own keys (the settings classes document theirs)
_RUN_KEYS = {"resume": "continue a killed run from checkpoint.pt in its run dir (set hydra.run.dir to that dir)",
             "progress": "progress bars on stderr for the long steps: auto (when stderr is a terminal), true or false",
             "metrics": "what metrics.json measures",
             "metrics.specificity_samples": "random model samples of the specificity curves",
             "metrics.seed": "seeds those samples",
             "experiment": "the experiment that set data and trainer values (conf/experiment/)"}


def _job_config_lines(cfg: DictConfig) -> List[str]:
    """The composed job configuration as YAML, each setting with its one-line documentation."""
    import yaml

    from ..settings import docs

    notes = {**_RUN_KEYS, **docs(RMMConfig, "trainer."), **docs(DataSettings, "data."),
             "trainer": "rmm_torch.RMMConfig (docs/: one page per stage)", "data": "rmm_torch.data.DataSettings"}
    lines = ["# rmm-train: the settings of this run, each with what it decides; set any with KEY=VALUE"]

    def emit(node, prefix: str, indent: int) -> None:
        for key, value in node.items():
            name = f"{prefix}{key}"
            doc = notes.get(name, "")
            if isinstance(value, dict):
                lines.append(" " * indent + f"{key}:" + (f"  # {doc}" if doc else ""))
                emit(value, name + ".", indent + 2)
                continue
            text = yaml.safe_dump(value, default_flow_style=True, width=10 ** 6).strip()
            text = text[:-4].rstrip() if text.endswith("\n...") else text.removesuffix("...").rstrip()
            entry = " " * indent + f"{key}: {text}"
            lines.append(f"{entry:<44}  # {doc}" if doc else entry)

    emit(OmegaConf.to_container(cfg, resolve=True), "", 0)
    return lines


def _print_job_config(overrides: List[str]) -> None:
    """``rmm-train --cfg job``: the composed configuration with one line of documentation a setting."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    print("\n".join(_job_config_lines(cfg)))


def main() -> None:
    if not (CONF_DIR / "config.yaml").is_file():
        print(f"rmm-train: error: configuration folder {CONF_DIR} not found (reinstall rmm_torch)", file=sys.stderr)
        sys.exit(2)
    args = sys.argv[1:]
    for flag in (["--cfg", "job"], ["-c", "job"], ["--cfg=job"]):
        at = next((k for k in range(len(args)) if args[k:k + len(flag)] == flag), None)
        if at is not None:
            rest = args[:at] + args[at + len(flag):]
            if not any(a.startswith("-") for a in rest):
                problem = override_error(rest)
                if problem:
                    print(f"rmm-train: error: {problem}", file=sys.stderr)
                    sys.exit(2)
                _print_job_config(rest)
                return
    if not any(a.startswith("-") for a in args):  # a plain run (flags: --help, --multirun, ... go to Hydra)
        problem = override_error(args)
        if problem:
            print(f"rmm-train: error: {problem}", file=sys.stderr)
            sys.exit(2)
    torch.set_default_dtype(torch.float64)
    _hydra_main()


if __name__ == "__main__":
    main()
