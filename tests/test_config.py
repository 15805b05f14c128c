"""Nested settings: the Python spellings, the Hydra schema (every field reachable), bad values."""
import dataclasses
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from rmm_torch import RMMConfig, RMMTrainer, RunLogger
from rmm_torch.cli.train import CONF_DIR, settings_of
from rmm_torch.data import DataSettings
from rmm_torch.errors import DataError
from rmm_torch.shapewise import ShapeWiseSettings
from rmm_torch.synthetic import make_database


def _fields(cls, prefix=""):
    out = set()
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            out |= _fields(type(default), f"{prefix}{f.name}.")
        else:
            out.add(f"{prefix}{f.name}")
    return out


def _keys(node, prefix=""):
    out = set()
    for key, value in node.items():
        out |= _keys(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}"}
    return out


def compose_cfg(overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(config_name="config", overrides=overrides)


def test_nested_settings_from_dicts_and_objects():
    cfg = RMMConfig(relabel=True, seed=3, shape_wise={"lbfgs": {"max_eval": 7}, "w_reg": 4.0})
    assert cfg.shape_wise.lbfgs.max_eval == 7 and cfg.shape_wise.lbfgs.history == 5 and cfg.shape_wise.w_reg == 4.0
    assert RMMConfig(shape_wise=ShapeWiseSettings(w_reg=0.5)).shape_wise.w_reg == 0.5
    paper = RMMConfig.paper(seed=1, shape_wise={"lbfgs": {"max_eval": 9}})
    # merged onto the paper's group, not onto the defaults
    assert paper.shape_wise.refine_missing and paper.shape_wise.energy_scale == "none"
    assert paper.shape_wise.lbfgs.max_eval == 9 and paper.completion == "rmm" and not paper.scans.fit
    with pytest.raises(TypeError, match="shape_wise has no setting 'max_eval'"):
        RMMConfig(shape_wise={"max_eval": 3})


@pytest.mark.parametrize("bad, match", [
    (dict(outer_iterations=-1), "outer_iterations"), (dict(dtype="float16"), "dtype"),
    (dict(completion="interaction"), "ranks"), (dict(shape_wise={"lbfgs": {"history": 0}}), "history"),
    (dict(shape_wise={"energy_scale": "log"}), "energy_scale"), (dict(scans={"rho": 0.0}), "rho"),
    (dict(estimate={"validation_fraction": 1.5}), "validation_fraction"), (dict(runtime={"threads": 0}), "threads"),
    (dict(correspondence={"threshold": 1.0}), "correspondence.threshold must be > 1"),
    (dict(scans={"frame": "world"}), "scans.frame"), (dict(scans={"icp_iterations": -1}), "icp_iterations"),
    (dict(delta=0.0), "delta must be > 0"), (dict(relabelling={"misfit_drop": 1.0}), r"misfit_drop must lie in \[0, 1\)"),
    (dict(correspondence={"criterion": "nearest"}), "criterion must be one of prediction, paper"),
])
def test_out_of_range_settings_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        RMMTrainer(RMMConfig(**bad))


def test_at_most_40_settings_each_documented_in_one_line():
    from rmm_torch.settings import leaves

    rows = list(leaves(RMMConfig))
    assert len(rows) <= 40
    for name, _, doc in rows:
        assert doc and "\n" not in doc, name


def test_a_removed_setting_is_refused_naming_it():
    """Internal thresholds are module constants, not settings (the CLI's one-line error for their old
    keys: test_cli_bad_setting_is_one_line_and_exit_2)."""
    with pytest.raises(TypeError, match="relabelling has no setting 'misfit_override'"):
        RMMConfig(relabelling={"misfit_override": 0.3})


def test_hydra_schema_lists_every_field_of_every_settings_class():
    cfg = compose_cfg([])
    assert _keys(OmegaConf.to_container(cfg.trainer)) == _fields(RMMConfig)
    assert _keys(OmegaConf.to_container(cfg.data)) == _fields(DataSettings)
    paper = compose_cfg(["trainer=paper", "trainer.seed=4", "trainer.outer_iterations=2", "trainer.relabel=true",
                         "trainer.shape_wise.lbfgs.max_eval=11"])
    _, trainer = settings_of(paper)
    assert trainer == RMMConfig.paper(seed=4, outer_iterations=2, relabel=True, shape_wise={"lbfgs": {"max_eval": 11}})


@pytest.mark.parametrize("override, message", [
    ("data.missing_rate=-0.2", "data.missing_rate must lie in [0, 1]"),
    ("data.missing_rate=1.5", "data.missing_rate must lie in [0, 1]"),
    ("trainer.shape_wise.lbfgs.max_eval=0", "max_eval"),
])
def test_bad_settings_are_a_data_error_naming_them(override, message):
    with pytest.raises(DataError, match=message.replace("[", r"\[").replace("]", r"\]")):
        settings_of(compose_cfg([override]))


def test_cli_bad_setting_is_one_line_and_exit_2(tmp_path):
    """Out-of-range values (the settings' own checks) and what Hydra cannot compose (a wrong type,
    an unknown key or option: Hydra's multi-line report and exit 1 before) alike."""
    cases = ((["data.missing_rate=1.5"], "data.missing_rate"), (["data=reference_layout"], "data.root"),
             (["trainer.seed=abc"], "'abc' of type 'str' could not be converted to Integer"),
             (["trainer.nosuch=1"], "Key 'nosuch' not in 'RMMConfig'"),
             (["trainer.relabelling.misfit_override=0.3"], "trainer.relabelling.misfit_override"),
             (["experiment=nosuch"], "correspondence, corrupt, full, missing, relabel"))
    # all at once: each process spends its time importing torch and Hydra
    procs = [subprocess.Popen([sys.executable, "-m", "rmm_torch.cli.train", *args, f"hydra.run.dir={tmp_path / str(k)}"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for k, (args, _) in enumerate(cases)]
    for proc, (args, message) in zip(procs, cases):
        _, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 2, stderr
        lines = [line for line in stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("rmm-train: error: ") and message in lines[0], stderr


def test_one_logger_receives_the_events():
    class Recorder(RunLogger):
        def __init__(self):
            self.tags = []

        def scalar(self, tag, value, step):
            self.tags.append(tag)

    syn = make_database(None, 6, 4, missing_rate=0.2, seed=2)
    rec = Recorder()
    RMMTrainer(RMMConfig(outer_iterations=2, shape_wise={"refine_missing": True, "lbfgs": {"max_eval": 5}}),
               rec).fit(syn.database)
    assert rec.tags.count("energy/E_C") == 2 and "validation/estimated_median_error_mm" in rec.tags


@pytest.mark.parametrize("settings, message", [
    (dict(use_scans="no"), "use_scans must be true or false, got str 'no'"),
    (dict(seed=1.5), "seed must be an int, got float 1.5"),
    (dict(scans={"surface": "yes"}), "scans.surface must be true or false"),
    (dict(correspondence={"threshold": "2"}), "correspondence.threshold must be a float, got str '2'"),
    (dict(shape_wise={"lbfgs": {"max_eval": 2.5}}), "shape_wise.lbfgs.max_eval must be an int"),
])
def test_mistyped_python_settings_are_refused_naming_them(settings, message):
    """A mistyped setting from Python (the CLI's schema types its own) is a TypeError naming it, not
    a failure deep in a stage ('>' between str and float) nor a run with a truthy string."""
    with pytest.raises(TypeError, match=message.replace(".", r"\.").replace("(", r"\(")):
        RMMConfig(**settings)


def test_mistyped_settings_objects_are_refused_naming_them():
    """The same for a settings object given as such (its fields, nested ones too)."""
    from rmm_torch.optim import LBFGSSettings
    from rmm_torch.scans.stage import ScanSettings

    with pytest.raises(TypeError, match=r"scans\.surface must be true or false"):
        RMMConfig(scans=ScanSettings(surface="yes"))
    with pytest.raises(TypeError, match=r"shape_wise\.lbfgs\.max_eval must be an int"):
        RMMConfig(shape_wise=ShapeWiseSettings(lbfgs=LBFGSSettings(max_eval=2.5)))


def test_well_typed_python_settings_are_kept():
    import numpy as np
    import torch

    cfg = RMMConfig(seed=np.int64(3), device=torch.device("cpu"), correspondence={"threshold": 3},
                    runtime={"threads": None}, estimate={"ranks": [2, 3]})
    assert cfg.seed == 3 and cfg.device == "cpu" and cfg.runtime.threads is None
    assert cfg.correspondence.threshold == 3.0 and isinstance(cfg.correspondence.threshold, float)


def test_cfg_job_documents_every_setting_in_one_line():
    """``rmm-train --cfg job`` prints the composed settings as YAML, each leaf with its one-line doc."""
    import yaml

    from rmm_torch.cli.train import _job_config_lines

    lines = _job_config_lines(compose_cfg(["experiment=full"]))
    assert yaml.safe_load("\n".join(lines))["trainer"]["relabel"] is True  # still YAML
    trainer = lines[lines.index(next(ln for ln in lines if ln.startswith("trainer:"))) + 1:]
    trainer = trainer[:next(k for k, ln in enumerate(trainer) if not ln.startswith(" "))]
    leaves = [ln for ln in trainer if not ln.rstrip().split("#")[0].rstrip().endswith(":")]
    assert len(leaves) == len(_fields(RMMConfig)) <= 40
    assert all("  # " in ln and ln.split("  # ", 1)[1].strip() for ln in leaves)
