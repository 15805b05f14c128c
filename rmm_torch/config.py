"""Every setting of a run: :class:`RMMConfig`, a few switches that choose the stages plus one
settings class per stage (the same classes the stage modules take). It is also the Hydra
``trainer`` schema: ``rmm-train --cfg job`` lists every field under ``trainer.``.

Nested settings can be given as objects or as dicts, which are merged onto the defaults::

    RMMConfig(relabel=True, shape_wise={"lbfgs": {"max_eval": 20}})
    RMMConfig.paper(seed=1, scans={"icp_iterations": 5})
"""
from __future__ import annotations

import dataclasses
import functools
import numbers
import os
import typing
from dataclasses import dataclass, field
from typing import Optional

import torch

from .completion.stage import ESTIMATORS, EstimateSettings
from .correspondence.settings import CorrespondenceSettings
from .relabel.settings import RelabelSettings
from .scans.stage import ScanSettings
from .shapewise import ShapeWiseSettings

DTYPES = {"float64": torch.float64, "float32": torch.float32}


@dataclass
class RuntimeSettings:
    """How a run executes, not what it computes (may change when a run is resumed).

    Attributes:
        threads: torch's intra-op threads during :meth:`RMMTrainer.fit` (restored afterwards).
            None (default) chooses at the start of the fit: torch's own count on an idle machine,
            one thread less per other running process, at least one (:func:`auto_threads`). The
            work is many small torch calls, and torch's threads wait for cores that busy
            processes hold: beside two busy processes a Surrey-model fit took 10.2x its idle time
            with 2 threads and 2.0x with 1 (README, ``scripts/bench_threads.py``).
        checkpoint: file written atomically after every outer iteration of the shape-wise pass
            (:mod:`rmm_torch.checkpoint`); ``fit(db, resume_from=...)`` continues from it.
        progress: progress bars (tqdm, stderr) on the long steps of the fit (:mod:`rmm_torch.progress`);
            ``rmm-train`` switches them on when stderr is a terminal.
    """

    threads: Optional[int] = None
    checkpoint: Optional[str] = None
    progress: bool = False

    def validate(self) -> None:
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"runtime.threads must be >= 1 (or null to choose by the machine's load), "
                             f"got {self.threads}")


def auto_threads(default: int) -> int:
    """``default`` (torch's thread count) less the other processes running now, at least 1.

    Other processes, not tasks: /proc/loadavg's runnable count includes this process's own torch
    threads, which would make the choice depend on whether they happened to be spinning. Reads
    each process's state from /proc/<pid>/stat; ``default`` where /proc cannot be read.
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


def _accepts(hint, value) -> bool:
    """Whether ``value`` fits the type annotation ``hint`` (bool, int, float, str, lists, Optional;
    anything else is not checked here)."""
    origin = typing.get_origin(hint)
    if origin is typing.Union:
        return any(_accepts(h, value) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin in (list, tuple) or hint in (list, tuple):
        return isinstance(value, (list, tuple))
    return True


@functools.lru_cache(maxsize=None)
def _type_hints(cls) -> dict:
    """The settings class's field annotations, resolved once (they are strings here)."""
    return typing.get_type_hints(cls)


def _check_type(cls, name: str, value, path: str):
    """``value`` for field ``name`` of settings class ``cls``, or a TypeError naming ``path``: a
    mistyped Python setting (``"yes"`` for a switch, ``"2"`` for a threshold) would otherwise fail
    deep inside a stage, or run with a truthy string."""
    hint = _type_hints(cls).get(name)
    if hint is str and isinstance(value, torch.device):
        return str(value)
    if hint is None or _accepts(hint, value):
        return float(value) if hint is float and not isinstance(value, float) else value
    expected = getattr(hint, "__name__", None) or str(hint).replace("typing.", "")
    article = "an" if expected[:1] in "aeiou" else "a"
    raise TypeError(f"{path} must be {'true or false' if hint is bool else f'{article} {expected}'}, "
                    f"got {type(value).__name__} {value!r}")


def _check_fields(settings, path: str) -> None:
    """TypeError naming the first field of a settings object (nested ones too) that does not fit
    its annotation (:func:`_check_type`)."""
    for f in dataclasses.fields(settings):
        value = getattr(settings, f.name)
        if dataclasses.is_dataclass(value):
            _check_fields(value, f"{path}.{f.name}")
        else:
            _check_type(type(settings), f.name, value, f"{path}.{f.name}")


def _merge(default, value, path: str):
    """``value`` (a settings object, a dict of overrides or None) merged onto ``default``."""
    if value is None:
        return default
    if dataclasses.is_dataclass(value):
        return value
    if not isinstance(value, dict):
        raise TypeError(f"{path} must be a {type(default).__name__} or a dict, got {type(value).__name__}")
    known = {f.name: f for f in dataclasses.fields(default)}
    changes = {}
    for key, item in value.items():
        if key not in known:
            raise TypeError(f"{path} has no setting '{key}' (settings: {', '.join(known)})")
        current = getattr(default, key)
        changes[key] = (_merge(current, item, f"{path}.{key}") if dataclasses.is_dataclass(current)
                        else _check_type(type(default), key, item, f"{path}.{key}"))
    return dataclasses.replace(default, **changes)


@dataclass
class RMMConfig:
    """Every setting of a run (also the Hydra ``trainer`` schema).

    Switches (which stages run, and how):
        completion: the initial estimator, a name of :data:`rmm_torch.stages.initial.ESTIMATORS`:
            ``auto`` (self-validated choice among the additive fit and additive + interaction),
            ``interaction`` (``estimate.ranks``), ``additive``, ``two_way``, ``avs``, ``halrtc``, or
            ``rmm`` (the paper: AVS, then the shape-wise pass).
        relabel: relabelling passes (:mod:`rmm_torch.relabel`) after the initial estimate, at most
            ``outer_iterations``, until one changes nothing; the unknown slots are estimated again in
            each new labelling.
        use_scans: use the corrupt slots' scans; False completes those slots like missing ones.
        vertex_correspondence: re-parametrise drifted registered shapes over their own surfaces
            (needs the database's texture coordinates; without them a warning and no step): by
            default before everything else, towards what the other shapes predict
            (``correspondence.criterion="prediction"``); with ``criterion="paper"`` by E_C + w_R E_R
            inside the shape-wise pass.
        outer_iterations: M of Algorithm 1 (original 10, paper 15).
        seed: seeds the shape order, the validation folds and the relabelling draws.
        device: torch device of the shape-wise pass.
        dtype: ``float64`` (default) or ``float32`` end to end: the database is held, completed,
            refined and returned in it (float32 halves the memory of a large database); Gram
            matrices, log-determinants and per-shape fits accumulate in float64 where rounding
            matters (README, Scale).

    Settings of the stages: ``estimate`` (:class:`~rmm_torch.stages.initial.EstimateSettings`),
    ``relabelling`` (:class:`~rmm_torch.relabel.RelabelSettings`), ``scans``
    (:class:`~rmm_torch.stages.scans.ScanSettings`), ``shape_wise``
    (:class:`~rmm_torch.stages.shapewise.ShapeWiseSettings`, with its ``lbfgs`` block),
    ``correspondence`` (:class:`~rmm_torch.correspondence.CorrespondenceSettings`), ``runtime``
    (:class:`RuntimeSettings`).
    """

    completion: str = "auto"
    relabel: bool = False
    use_scans: bool = True
    vertex_correspondence: bool = False
    outer_iterations: int = 10
    seed: int = 0
    device: str = "cpu"
    dtype: str = "float64"
    estimate: EstimateSettings = field(default_factory=EstimateSettings)
    relabelling: RelabelSettings = field(default_factory=RelabelSettings)
    scans: ScanSettings = field(default_factory=ScanSettings)
    shape_wise: ShapeWiseSettings = field(default_factory=ShapeWiseSettings)
    correspondence: CorrespondenceSettings = field(default_factory=CorrespondenceSettings)
    runtime: RuntimeSettings = field(default_factory=RuntimeSettings)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, dict):
                setattr(self, f.name, _merge(f.default_factory(), value, f.name))
            elif dataclasses.is_dataclass(value):
                _check_fields(value, f.name)
            else:
                setattr(self, f.name, _check_type(type(self), f.name, value, f.name))

    @classmethod
    def paper(cls, **overrides) -> "RMMConfig":
        """The original tool's completion: AVS initialisation, 10 shape-wise L-BFGS passes of
        E_C + 20 E_R^1 (+ 0.002 E_D for corrupt slots, after a landmark similarity and ICP, no
        subspace or surface fit, the result mapped back by the transform) with 50 evaluations per shape, raw energy scale;
        vertex correspondence by the paper's criterion. ``overrides``: fields of
        RMMConfig; a dict for a settings group is merged onto the paper's values of that group."""
        base = cls(completion="rmm", shape_wise=ShapeWiseSettings(refine_missing=True, energy_scale="none"),
                   scans=ScanSettings(fit=False, surface=False, frame="scan", scale=True),
                   correspondence=CorrespondenceSettings(criterion="paper"))
        changes = {key: _merge(getattr(base, key), value, key) if isinstance(value, dict) else value
                   for key, value in overrides.items()}
        return dataclasses.replace(base, **changes)

    def validate(self) -> None:
        """Raise ValueError naming the first setting that is out of range."""
        self.estimate.validate(self.completion)
        if self.outer_iterations < 0:
            raise ValueError(f"outer_iterations must be >= 0, got {self.outer_iterations}")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {tuple(DTYPES)}, got '{self.dtype}'")
        try:
            torch.device(self.device)
        except RuntimeError as exc:
            raise ValueError(f"device '{self.device}' is not a torch device ({exc})") from None
        self.relabelling.validate()
        self.scans.validate()
        self.shape_wise.validate()
        self.correspondence.validate()
        self.runtime.validate()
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
           "ShapeWiseSettings", "CorrespondenceSettings", "ESTIMATORS"]
