"""Every setting of a run: :class:`RMMConfig`, a few switches that choose the stages plus one
settings class per stage (the same classes the stage modules take). It is also the Hydra
``trainer`` schema: ``rmm-train --cfg job`` lists every setting under ``trainer.`` with its one-line
documentation.

Nested settings can be given as objects or as dicts, which are merged onto the defaults::

    RMMConfig(relabel=True, shape_wise={"lbfgs": {"max_eval": 20}})
    RMMConfig.paper(seed=1, scans={"icp_iterations": 5})
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Optional

import torch

from .completion.estimate import ESTIMATORS
from .completion.settings import EstimateSettings
from .audit.settings import AuditSettings
from .correspondence.settings import CorrespondenceSettings
from .energies.compactness import DELTA
from .relabel.settings import RelabelSettings
from .scans.settings import ScanSettings
from .settings import check_type, check_types, check_values, group, merge, setting
from .shapewise import ShapeWiseSettings

DTYPES = {"float64": torch.float64, "float32": torch.float32}


@dataclass
class RuntimeSettings:
    """How a run executes, not what it computes (may change when a run is resumed)."""

    threads: Optional[int] = setting(None, "torch threads during the fit; null: torch's count less one per other "
                                           "running process, at least 1 (docs/scale.md)", ge=1)
    checkpoint: Optional[str] = setting(None, "file written atomically between stages and after every outer "
                                              "iteration; fit(db, resume_from=...) continues from it")
    progress: bool = setting(False, "progress bars (tqdm, stderr) on the long steps; rmm-train: on when stderr is "
                                    "a terminal")


def auto_threads(default: int) -> int:
    """``default`` (torch's thread count) less the other processes running now, at least 1.

    Other processes, not tasks: /proc/loadavg's runnable count includes this process's own torch
    threads, which would make the choice depend on whether they happened to be spinning. Reads
    each process's state from /proc/<pid>/stat; ``default`` where /proc cannot be read. Beside two
    busy processes a Surrey-model fit took 10.2x its idle time with torch's 2 threads and 1.5x
    with this choice (docs/scale.md, ``scripts/bench_threads.py``).
    """
    own = os.getpid()
    try:
        pids = [int(name) for name in os.listdir("/proc") if name.isdigit()]
    except OSError:
        return default
    running = 0
    for pid in pids:
        if pid == own:
            continue
        try:
            with open(f"/proc/{pid}/stat") as fh:
                state = fh.read().rsplit(")", 1)[1].split()[0]  # the name may hold spaces and ')'
        except (OSError, IndexError):
            continue  # gone meanwhile, or not readable
        running += state == "R"
    return max(1, min(default, default - running))


@dataclass
class RMMConfig:
    """Every setting of a run (also the Hydra ``trainer`` schema): the switches that choose the
    stages, and one settings group per stage."""

    completion: str = setting("auto", "initial estimator: auto (self-validated additive + interaction), "
                                      "interaction, additive, two_way, avs, halrtc or rmm (the paper: AVS, then "
                                      "the shape-wise pass)", choices=tuple(ESTIMATORS))
    relabel: bool = setting(False, "relabel mislabelled expressions (passes until the labels settle)")
    use_scans: bool = setting(True, "use the corrupt slots' scans; false completes them like missing ones")
    vertex_correspondence: bool = setting(False, "re-parametrise drifted registered shapes over their own surfaces "
                                                 "(needs texture coordinates)")
    outer_iterations: int = setting(10, "M of Algorithm 1: shape-wise passes, and the most relabelling passes "
                                        "(original 10, paper 15)", ge=0)
    delta: float = setting(DELTA, "delta_2 = delta_3 of E_C (paper eq. 4), wherever E_C is evaluated", gt=0.0)
    seed: int = setting(0, "seeds the shape order, the validation folds and the relabelling draws")
    device: str = setting("cpu", "torch device of the shape-wise pass")
    dtype: str = setting("float64", "float64, or float32 end to end (half the memory; sums stay float64)",
                         choices=tuple(DTYPES))
    estimate: EstimateSettings = group(EstimateSettings, "the initial estimate and its self-validation")
    relabelling: RelabelSettings = group(RelabelSettings, "relabelling passes")
    scans: ScanSettings = group(ScanSettings, "how corrupt slots use their scans")
    shape_wise: ShapeWiseSettings = group(ShapeWiseSettings, "the shape-wise pass")
    correspondence: CorrespondenceSettings = group(CorrespondenceSettings, "vertex correspondence")
    audit: AuditSettings = group(AuditSettings, "the audit of the registered shapes")
    runtime: RuntimeSettings = group(RuntimeSettings, "threads, checkpoint, progress")

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, dict):
                setattr(self, f.name, merge(f.default_factory(), value, f.name))
            elif dataclasses.is_dataclass(value):
                check_types(value, f.name)
            else:
                setattr(self, f.name, check_type(type(self), f.name, value, f.name))

    @classmethod
    def paper(cls, **overrides) -> "RMMConfig":
        """The original tool's completion: AVS initialisation, shape-wise L-BFGS passes of E_C + 20 E_R^1
        (+ 0.002 E_D for corrupt slots, after a landmark similarity and ICP, no subspace or surface fit,
        the result mapped back by the transform) with 50 evaluations per shape, the raw energy scale;
        vertex correspondence by the paper's criterion. ``overrides``: fields of RMMConfig; a dict for
        a settings group is merged onto the paper's values of that group. The one source of the paper
        preset: ``rmm-train trainer=paper`` is this config."""
        base = cls(completion="rmm", shape_wise={"refine_missing": True, "energy_scale": "none"},
                   scans={"fit": False, "surface": False, "frame": "scan", "scale": True},
                   correspondence={"criterion": "paper"}, audit={"suspects": "off"})
        changes = {key: merge(getattr(base, key), value, key) if isinstance(value, dict) else value
                   for key, value in overrides.items()}
        return dataclasses.replace(base, **changes)

    def validate(self) -> None:
        """ValueError naming the first setting that is out of range (:func:`rmm_torch.settings.check_values`)."""
        check_values(self)

    def rules(self, path: str = "") -> None:
        """The rules between settings."""
        ranks = self.estimate.ranks
        if self.completion == "interaction" and (ranks is None or len(ranks) != 2 or min(ranks) < 0):
            raise ValueError("completion='interaction' needs estimate.ranks=[r2, r3] (two ranks >= 0)")
        try:
            torch.device(self.device)
        except RuntimeError as exc:
            raise ValueError(f"device '{self.device}' is not a torch device ({exc})") from None
        if self.vertex_correspondence and (self.dtype != "float64" or self.device != "cpu"):
            raise ValueError("vertex_correspondence runs on the CPU in float64 (set device=cpu, dtype=float64)")

    @property
    def torch_dtype(self) -> torch.dtype:
        return DTYPES[self.dtype]

    @property
    def refines_missing(self) -> bool:
        """Whether missing slots go through the shape-wise pass."""
        return self.completion == "rmm" or self.shape_wise.refine_missing


__all__ = ["RMMConfig", "RuntimeSettings", "EstimateSettings", "RelabelSettings", "ScanSettings",
           "ShapeWiseSettings", "CorrespondenceSettings", "ESTIMATORS", "DTYPES"]
