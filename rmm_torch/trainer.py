"""RMMTrainer: complete a face database and learn its multilinear model.

Pipeline of :meth:`RMMTrainer.fit`:

1. **Initial estimate** of every unregistered slot. Default (``completion="auto"``): the
   self-validated additive + multilinear-interaction estimator (:mod:`rmm_torch.completion`);
   ``"rmm"`` reproduces the paper: AVS (eq. 8) followed by the shape-wise pass below.
2. **Shape-wise pass** (paper Algorithm 1) when ``refine_missing`` (or ``completion="rmm"``):
   ``outer_iterations`` times, in a fresh seeded random order, each missing shape minimises
   E_C + w_R E_R^1 over its 3n coordinates with ``torch.optim.LBFGS``, written back at once.
3. **Model**: HOSVD of the completed tensor (full rank; truncate with ``MultilinearModel.from_tensor``).

Corrupt scans (E_D), relabelling and vertex-correspondence optimisation are not implemented in
this version: corrupt slots are completed like missing ones (a warning says so), and asking for
``relabel`` or ``vertex_correspondence`` raises ``NotImplementedError``.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import torch
from torch import nn

from . import baselines
from .completion import Estimator, SelfValidator, ValidationReport, complete
from .database import FaceDatabase
from .energies import GramCache, ShapeCompactness, Smoothness, bilaplacian_operator, compactness
from .model import MultilinearModel

log = logging.getLogger(__name__)

COMPLETIONS = ("auto", "interaction", "additive", "two_way", "avs", "halrtc", "rmm")


@dataclass
class RMMConfig:
    """Every setting of a run (also the Hydra ``trainer`` schema).

    Attributes:
        completion: initial estimator: ``auto`` (self-validated choice among the additive fit and
            additive + interaction of ranks ``ranks``), ``interaction`` (fixed ``ranks``),
            ``additive``, ``two_way``, ``avs``, ``halrtc``, or ``rmm`` (paper: AVS, then the
            shape-wise pass).
        ranks: (r2, r3) interaction ranks for ``completion="interaction"``.
        refine_missing: run the shape-wise E_C + w_R E_R pass on missing shapes after the initial
            estimate (always on for ``completion="rmm"``).
        outer_iterations: M of Algorithm 1 (original code 10, paper 15).
        w_reg: w_R of E_R^1 for missing shapes (paper and code: 20).
        w_data: w_D of E_D for corrupt scans (code 0.002; unused until corrupt scans are supported).
        delta: delta_2 = delta_3 of E_C.
        lbfgs_max_eval: function evaluations per shape (original: 50).
        lbfgs_history: L-BFGS memory (original: 5).
        energy_scale: ``gradient`` rescales each shape's objective so its initial gradient has unit
            max-norm (L-BFGS's first step and line search then work in mm, see
            :meth:`RMMTrainer._optimise_shape`); ``none`` uses the raw energy.
        validation_folds, validation_fraction: self-validation folds and share of slots hidden per fold.
        seed: seeds the shape order and the validation folds.
        device, dtype: torch device and dtype of the optimisation (float64 recommended).
        log_dir: TensorBoard folder (None: no logging).
        relabel, vertex_correspondence: not available in this version (must be False).
    """

    completion: str = "auto"
    ranks: Optional[List[int]] = None
    refine_missing: bool = False
    outer_iterations: int = 10
    w_reg: float = 20.0
    w_data: float = 0.002
    delta: float = 0.01
    lbfgs_max_eval: int = 50
    lbfgs_history: int = 5
    energy_scale: str = "gradient"
    validation_folds: int = 5
    validation_fraction: float = 0.05
    seed: int = 0
    device: str = "cpu"
    dtype: str = "float64"
    log_dir: Optional[str] = None
    relabel: bool = False
    vertex_correspondence: bool = False

    @classmethod
    def paper(cls, **overrides) -> "RMMConfig":
        """The original tool's completion: AVS initialisation, 10 shape-wise L-BFGS passes of
        E_C + 20 E_R^1 with 50 evaluations per shape, raw energy scale."""
        base = dict(completion="rmm", refine_missing=True, energy_scale="none")
        base.update(overrides)
        return cls(**base)

    def validate(self) -> None:
        if self.completion not in COMPLETIONS:
            raise ValueError(f"completion must be one of {COMPLETIONS}, got '{self.completion}'")
        if self.completion == "interaction" and (self.ranks is None or len(self.ranks) != 2):
            raise ValueError("completion='interaction' needs ranks=[r2, r3]")
        if self.energy_scale not in ("gradient", "none"):
            raise ValueError(f"energy_scale must be 'gradient' or 'none', got '{self.energy_scale}'")
        if self.outer_iterations < 0 or self.lbfgs_max_eval < 1:
            raise ValueError("outer_iterations must be >= 0 and lbfgs_max_eval >= 1")
        if self.relabel:
            raise NotImplementedError("relabelling (semantic correspondence) is not available in this version")
        if self.vertex_correspondence:
            raise NotImplementedError("vertex-correspondence optimisation is not available in this version")

    @property
    def torch_dtype(self) -> torch.dtype:
        return {"float64": torch.float64, "float32": torch.float32}[self.dtype]


@dataclass
class RMMResult:
    """Outcome of :meth:`RMMTrainer.fit`.

    shapes [d2, d3, n, 3]: every slot filled; ``shapes[i, e]`` is input slot (i, permutation[i, e]).
    permutation long [d2, d3] (identity labelling in this version).
    model: MultilinearModel of ``shapes`` (full rank).
    history: per outer iteration, energies and timings.
    validation: self-validation report (estimated completion error) when it ran.
    estimator: name of the initial estimator used.
    """

    shapes: torch.Tensor
    permutation: torch.Tensor
    model: MultilinearModel
    history: List[dict] = field(default_factory=list)
    validation: Optional[ValidationReport] = None
    estimator: str = ""


class DataTensor(nn.Module):
    """The data tensor: fixed registered shapes plus the unknown shapes as parameters.

    Buffers ``fixed`` [d2, d3, d1], ``registered`` / ``corrupt`` bool [d2, d3]; parameter
    ``unknown`` [K, d1] for the K unregistered slots (``unknown_slots`` [K, 2], slot order).
    """

    def __init__(self, initial: torch.Tensor, registered: torch.Tensor, corrupt: torch.Tensor):
        super().__init__()
        d2, d3 = registered.shape
        flat = initial.reshape(d2, d3, -1)
        self.register_buffer("fixed", torch.where(registered[:, :, None], flat, torch.zeros_like(flat)))
        self.register_buffer("registered", registered.clone())
        self.register_buffer("corrupt", corrupt.clone())
        self.register_buffer("unknown_slots", (~registered).nonzero())
        self.unknown = nn.Parameter(flat[~registered].clone())

    def tensor(self) -> torch.Tensor:
        """[d2, d3, d1] the full tensor (differentiable in ``unknown``)."""
        out = self.fixed.clone()
        out[~self.registered] = self.unknown
        return out


class RMMTrainer:
    """Complete a :class:`FaceDatabase` and learn its multilinear model. Stateless between fits."""

    def __init__(self, config: Optional[RMMConfig] = None):
        self.config = config or RMMConfig()
        self.config.validate()

    # ------------------------------------------------------------------ public
    def fit(self, db: FaceDatabase) -> RMMResult:
        cfg = self.config
        t0 = time.perf_counter()
        if db.corrupt.any():
            log.warning("%s: %d corrupt scans are not used in this version; their slots are completed like "
                        "missing shapes", db.source, int(db.corrupt.sum()))
        db = db.to(torch.float64)
        initial, estimator, report = self._initial_estimate(db)
        history: List[dict] = []
        writer = self._writer()
        shapes = initial
        refine = cfg.completion == "rmm" or cfg.refine_missing
        if refine and cfg.outer_iterations > 0 and db.unknown.any():
            shapes = self._shape_wise(db, initial, history, writer)
        shapes = shapes.to(cfg.device)
        shapes[db.registered.to(cfg.device)] = db.shapes.to(cfg.device)[db.registered.to(cfg.device)]
        model = MultilinearModel.from_tensor(shapes.to(torch.float64).cpu(), db.faces)
        perm = torch.arange(db.num_expressions).repeat(db.num_identities, 1)
        if writer is not None:
            if report is not None:
                writer.add_scalar("validation/estimated_median_error_mm", report.estimated_median_error, 0)
            writer.flush()
            writer.close()
        log.info("fit: %s completed in %.1f s (estimator %s)", db.describe(), time.perf_counter() - t0, estimator)
        return RMMResult(shapes.cpu(), perm, model, history, report, estimator)

    # ------------------------------------------------------------------ steps
    def _initial_estimate(self, db: FaceDatabase) -> Tuple[torch.Tensor, str, Optional[ValidationReport]]:
        cfg = self.config
        report = None
        if cfg.completion in ("rmm", "avs"):
            return baselines.avs(db), "avs", None
        if cfg.completion == "two_way":
            return baselines.two_way(db), "two_way", None
        if cfg.completion == "additive":
            return baselines.additive(db), "additive", None
        if cfg.completion == "halrtc":
            return baselines.halrtc(db), "halrtc", None
        gram = None
        if cfg.completion == "interaction":
            est = Estimator("interaction", tuple(cfg.ranks))
        else:
            validator = SelfValidator(db, cfg.validation_folds, cfg.validation_fraction, cfg.seed)
            report = validator.choose()
            est, gram = report.chosen, validator.gram
            log.info("self-validation: chose %s, estimated median completion error %.2f mm (%d folds)",
                     est, report.estimated_median_error, report.folds)
        return complete(db, est, gram), str(est), report

    def _writer(self):
        if not self.config.log_dir:
            return None
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(self.config.log_dir)

    def _shape_wise(self, db: FaceDatabase, initial: torch.Tensor, history: List[dict], writer) -> torch.Tensor:
        """Algorithm 1 on the unregistered slots (E_C + w_R E_R^1, AVS/initial estimate as reference)."""
        cfg = self.config
        dev, dt = torch.device(cfg.device), cfg.torch_dtype
        d2, d3, n, _ = db.shapes.shape
        data = DataTensor(initial.to(dev, dt), db.registered.to(dev), db.corrupt.to(dev))
        operator = bilaplacian_operator(db.faces, n, dtype=dt, device=dev)
        reference = initial.to(dev, dt).reshape(d2, d3, n, 3)
        ref_lap = {tuple(s): torch.sparse.mm(operator, reference[s[0], s[1]]) for s in data.unknown_slots.tolist()}
        cache = GramCache(data.tensor().detach())
        smooth = Smoothness(operator)
        gen = torch.Generator().manual_seed(cfg.seed)
        slots = data.unknown_slots.tolist()
        for it in range(cfg.outer_iterations):
            t_it = time.perf_counter()
            order = torch.randperm(len(slots), generator=gen).tolist()
            e_r_total = 0.0
            for k in order:
                i, e = slots[k]
                y, e_r = self._optimise_shape(cache, i, e, smooth, ref_lap[(i, e)])
                cache.update(i, e, y)
                with torch.no_grad():
                    data.unknown[k] = y.reshape(-1)
                e_r_total += e_r
            e_c = float(compactness(cache.data(), cfg.delta, cfg.delta))
            rec = {"iteration": it + 1, "E_C": e_c, "E_R_mean": e_r_total / max(len(slots), 1),
                   "seconds": time.perf_counter() - t_it}
            history.append(rec)
            log.info("outer iteration %d/%d: E_C %.5f, mean E_R %.4g (%.1f s)", it + 1, cfg.outer_iterations,
                     e_c, rec["E_R_mean"], rec["seconds"])
            if writer is not None:
                writer.add_scalar("energy/E_C", e_c, it + 1)
                writer.add_scalar("energy/E_R_mean", rec["E_R_mean"], it + 1)
        return data.tensor().detach().reshape(d2, d3, n, 3)

    def _optimise_shape(self, cache: GramCache, i: int, e: int, smooth: Smoothness, ref_lap) -> Tuple[torch.Tensor, float]:
        """One missing shape: min E_C + w_R E_R^1 with torch.optim.LBFGS, warm-started at its estimate.

        Why the scaling: E_C's gradient per coordinate is ~1e-5 (eigenvalues ~1e4-1e5 mm^2), so with
        torch's defaults (tolerance_grad=1e-7, tolerance_change=1e-9, first step lr * |g|) L-BFGS
        stops or crawls near the start. With ``energy_scale="gradient"`` the objective is divided by the max-norm
        of its initial gradient (a constant per shape, so the minimiser is unchanged) and the
        tolerances are zero, so the first step is ~1 mm and the evaluation budget is what stops it.
        The best evaluated point is kept (as VNL's L-BFGS-B does).
        """
        cfg = self.config
        fc = ShapeCompactness(cache, i, e, cfg.delta, cfg.delta)
        start = cache.shape(i, e).reshape(-1, 3).clone()
        y = start.clone().requires_grad_(True)

        def energy(v):
            ec, gc = fc.value_and_grad(v)
            er, gr = smooth.value_and_grad(v, ref_lap)
            return ec + cfg.w_reg * er, gc + cfg.w_reg * gr

        scale = 1.0
        if cfg.energy_scale == "gradient":
            scale = float(energy(start)[1].abs().max().clamp_min(1e-300))
        opt = torch.optim.LBFGS([y], lr=1.0, max_iter=cfg.lbfgs_max_eval, max_eval=cfg.lbfgs_max_eval,
                                history_size=cfg.lbfgs_history, line_search_fn="strong_wolfe",
                                tolerance_grad=0.0, tolerance_change=0.0)
        best = {"value": float("inf"), "y": start}

        def closure():
            value, grad = energy(y.detach())
            y.grad = grad / scale
            if value < best["value"]:
                best["value"], best["y"] = value, y.detach().clone()
            return torch.tensor(value / scale, dtype=y.dtype)

        opt.step(closure)
        out = best["y"]
        return out.reshape(-1), smooth.value_and_grad(out, ref_lap)[0]
