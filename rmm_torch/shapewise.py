"""The shape-wise pass (paper Algorithm 1) over the data tensor (:class:`rmm_torch.data_tensor.DataTensor`).

:class:`ShapeWisePass` visits the slots of one outer iteration in a fresh seeded random order and
writes each result back at once (the Gram cache shares the same storage):

- corrupt slots: ICP refinement of the slot's transform, then min E_C + w_D E_D + w_R E_R^1;
- missing slots: min E_C + w_R E_R^1;
- registered slots (vertex correspondence): the thin-plate-spline re-parametrisation that slides
  the shape over its own surface (:func:`rmm_torch.correspondence.optimise_correspondence`).

Each vertex-space optimisation is one ``torch.optim.LBFGS.step`` on the slot's parameter with a
closure summing the terms (:func:`rmm_torch.optim.lbfgs_minimise`). E_R's reference is the
initial estimate. ``state_dict``/``load_state_dict`` make the pass resumable bit for bit.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch

from . import progress
from .correspondence import CorrespondenceProblem, CorrespondenceSettings, RegisteredShape, optimise_correspondence
from .data_tensor import DataTensor
from .database import FaceDatabase, Slot, key_slot, slot_key
from .energies import DELTA, DataTerm, GramCache, ShapeCompactness, Smoothness, SmoothnessTerm, bilaplacian_operator
from .optim import LBFGSSettings, Objective, lbfgs_minimise
from .pipeline import FitState
from .scans.alignment import icp
from .scans.settings import ScanSettings
from .scans.state import ScanState
from .settings import group, setting

log = logging.getLogger(__name__)



ENERGY_SCALES = ("gradient", "none")


@dataclass
class ShapeWiseSettings:
    """The shape-wise pass (paper Algorithm 1; weights: the paper's and the original tool's)."""

    refine_missing: bool = setting(False, "run the pass on missing slots after any completion (always for "
                                          "completion=rmm)")
    w_compactness: float = setting(1.0, "weight of E_C (paper: 1)", ge=0.0)
    w_reg: float = setting(20.0, "w_R of E_R^1 (paper and original: 20)", ge=0.0)
    w_data: float = setting(0.002, "w_D of E_D for corrupt slots (original: 0.002)", ge=0.0)
    energy_scale: str = setting("gradient", "gradient: each shape's objective divided by its initial gradient's "
                                            "max-norm, so L-BFGS steps in mm; none: the raw energy (the original)",
                                choices=ENERGY_SCALES)
    lbfgs: LBFGSSettings = group(LBFGSSettings, "the L-BFGS step per shape visit")


class ShapeWisePass:
    """Algorithm 1 on ``slots`` of ``data`` (a :class:`DataTensor`), one outer iteration per
    :meth:`run_iteration`.

    Why the energy scale: E_C's gradient per coordinate is ~1e-5 (eigenvalues ~1e4-1e5 mm^2), so
    with torch's defaults (tolerance_grad 1e-7, first step lr * |g|) L-BFGS stops or crawls near
    the start. With ``energy_scale="gradient"`` each shape's objective is divided by the max-norm
    of its initial gradient (a constant per shape, so the minimiser is unchanged) and the
    tolerances are zero, so the first step is ~1 mm and the evaluation budget is what stops it.
    The best evaluated point is kept (as VNL's L-BFGS-B does).

    Cost per evaluation of a vertex-space shape: E_C O(d1 (d2 + d3)) (two passes over the
    [2 (d2 + d3) - 3, d1] vectors it reads, :class:`rmm_torch.energies.ShapeCompactness`), E_R two
    sparse products, E_D one kd-tree query; per shape visit one Gram-cache update O(d1 N).
    """

    def __init__(self, db: FaceDatabase, data: DataTensor, slots: Sequence[Slot], settings: ShapeWiseSettings,
                 scans: ScanState, scan_settings: ScanSettings, seed: int,
                 correspondence: Optional[CorrespondenceSettings] = None, delta: float = DELTA):
        self.db, self.data, self.slots = db, data, [tuple(s) for s in slots]
        self.settings, self.scans, self.scan_settings = settings, scans, scan_settings
        self.delta, self.correspondence = delta, correspondence
        n = db.num_vertices
        values = data.values
        self.operator = bilaplacian_operator(db.faces, n, dtype=values.dtype, device=values.device)
        self.smooth = Smoothness(self.operator)
        # E_R's reference is the estimate the pass starts from: taken now, before any step (a resumed
        # pass gets the saved one, load_state_dict)
        self.reference_laplacian = {s: self.smooth.L @ values[s].view(n, 3) for s in self.slots
                                    if not data.registered[s]}
        self.cache = GramCache(values)
        self.generator = torch.Generator().manual_seed(seed)
        self.iteration = 0
        self.history: List[dict] = []
        self.problem: Optional[CorrespondenceProblem] = None
        self.registered_states: Dict[Slot, RegisteredShape] = {}
        if correspondence is not None and any(data.registered[s] for s in self.slots):
            t0 = time.perf_counter()
            first = tuple(data.registered.nonzero()[0].tolist())  # not db.shapes[db.registered]: a copy of them all
            self.problem = CorrespondenceProblem(db.texcoords, db.faces, db.shapes[first],
                                                 db.outer_boundary, db.inner_boundary, f"{db.source}: texcoords")
            log.info("vertex correspondence: spline basis of %d control points factorised in %.1f s "
                     "(%.1f mm per texture unit; %d outer-boundary, %d fixed inner-boundary vertices)",
                     n, time.perf_counter() - t0, self.problem.mm_per_unit, len(self.problem.outer),
                     len(self.problem.inner))

    # ------------------------------------------------------------------ one iteration
    def run_iteration(self) -> dict:
        """Visit every slot once in a fresh seeded order; returns the iteration's history record."""
        t0 = time.perf_counter()
        order = torch.randperm(len(self.slots), generator=self.generator).tolist()
        e_r_total, e_d, corr_gain, corr_visits = 0.0, {}, 0.0, 0
        for k in progress.bar(order, desc=f"shape-wise pass {self.iteration + 1}", unit="shape"):
            i, e = self.slots[k]
            if self.data.registered[i, e]:
                corr_gain += self._visit_registered(i, e)
                corr_visits += 1
                continue
            e_r, data_energy = self._visit_unknown(i, e)
            e_r_total += e_r
            if data_energy is not None:
                e_d[(i, e)] = data_energy
        self.scans.data_energy.update(e_d)
        self.iteration += 1
        delta = self.delta
        record = {"iteration": self.iteration, "E_C": float(self.cache.compactness(delta, delta)),
                  "E_R_mean": e_r_total / max(len(self.slots), 1), "seconds": time.perf_counter() - t0}
        if e_d:
            record["E_D_mean"] = sum(e_d.values()) / len(e_d)
        if corr_visits:
            record["correspondence_gain_mean"] = corr_gain / corr_visits
            record["correspondence_shapes"] = corr_visits
        self.history.append(record)
        return record

    def _visit_unknown(self, i: int, e: int) -> Tuple[float, Optional[float]]:
        """One missing or corrupt slot: L-BFGS on its parameter; returns (E_R, E_D or None)."""
        cfg = self.settings
        param = self.data.parameter(i, e)
        n = self.db.num_vertices
        data_term = None
        if (i, e) in self.scans.scans:
            scan = self.scans.scans[(i, e)]
            transform, ok = icp(scan, param.detach().view(n, 3), self.scans.transforms[(i, e)],
                                self.scan_settings.icp_iterations, self.scan_settings.rho)
            if not ok:
                log.warning("%s: ICP failed in iteration %d; keeping the previous transform",
                            self.db.slot_name(i, e), self.iteration + 1)
            self.scans.transforms[(i, e)] = transform
            data_term = DataTerm(scan, transform, self.scan_settings.rho)
        smooth = SmoothnessTerm(self.smooth, self.reference_laplacian[(i, e)])
        objective = Objective([(cfg.w_compactness, ShapeCompactness(self.cache, i, e, self.delta, self.delta)),
                               (cfg.w_reg, smooth), (cfg.w_data if data_term is not None else 0.0, data_term)])
        previous = param.detach().clone()
        scale, initial = 1.0, None
        if cfg.energy_scale == "gradient":
            initial = objective.value_and_grad(param.detach())
            scale = float(initial[1].abs().max().clamp_min(1e-300))
        lbfgs_minimise(objective, param, cfg.lbfgs, scale, initial)
        self.cache.refresh(i, e, previous)
        shape = param.detach().view(n, 3)
        return smooth.value_and_grad(shape)[0], (None if data_term is None else data_term.value_and_grad(shape)[0])

    def _visit_registered(self, i: int, e: int) -> float:
        """One registered slot's re-parametrisation; returns its energy gain."""
        n = self.db.num_vertices
        state = self.registered_states.get((i, e))
        if state is None:
            state = self.registered_states[(i, e)] = self.problem.shape(self.db.shapes[i, e].reshape(-1, 3),
                                                                         self.operator)
        cfg = self.settings
        info = optimise_correspondence(state, self.problem, ShapeCompactness(self.cache, i, e, self.delta, self.delta),
                                       self.smooth, self.cache.excluded_mean(i, e).view(n, 3),
                                       cfg.energy_scale == "gradient", self.correspondence.w_reg)
        v = state.vertices(self.problem.param)
        state.local.release()
        self.cache.update(i, e, v.reshape(-1))
        return info["energy_before"] - info["energy_after"]

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """What a resumed pass needs to continue bit for bit (tensors, numbers, strings), beyond the data
        tensor and the scans' state, which the fit's state holds (:class:`rmm_torch.pipeline.FitState`):
        E_R's references (the estimate the pass started from), the Gram cache, the shape order's
        generator, the history and, with vertex correspondence, each registered shape's parameters."""
        state = {"iteration": self.iteration, "cache": self.cache.state_dict(), "generator": self.generator.get_state(),
                 "history": self.history,
                 "reference_laplacian": {slot_key(s): v for s, v in self.reference_laplacian.items()}}
        if self.problem is not None:
            state["correspondence"] = {slot_key(s): {"z": st.z, "R": st.R, "t": st.t, "local": st.local.state_dict()}
                                       for s, st in self.registered_states.items()}
        return state

    def load_state_dict(self, state: dict) -> None:
        """Continue from :meth:`state_dict` (the pass built on the data tensor and scans it was saved with)."""
        self.reference_laplacian = {key_slot(k): t.to(self.data.values.device)
                                    for k, t in state["reference_laplacian"].items()}
        self.cache.load_state_dict(state["cache"])
        self.generator.set_state(state["generator"])
        self.iteration = int(state["iteration"])
        self.history = list(state["history"])
        for key, st in state.get("correspondence", {}).items():
            i, e = key_slot(key)
            shape = self.problem.shape(self.db.shapes[i, e].reshape(-1, 3), self.operator)
            shape.z, shape.R, shape.t = st["z"].clone(), st["R"].clone(), st["t"].clone()
            shape.local.load_state_dict(st["local"])
            self.registered_states[(i, e)] = shape


@dataclass
class ShapeWiseReport:
    """What the pass did: per outer iteration E_C, mean E_R (and E_D), timings (``history``), and per
    corrupt slot it refined, by name, its final E_D (mm^2) and model -> scan transform."""

    history: List[dict] = field(default_factory=list)
    corrupt_scans: Dict[str, dict] = field(default_factory=dict)

    def as_dict(self) -> dict:
        out = {"history": self.history}
        if self.corrupt_scans:
            out["corrupt_scans"] = self.corrupt_scans
        return out

    def scalars(self) -> List[Tuple[str, float, int]]:
        return [("energy/outer_iterations", float(len(self.history)), 0)]


def iteration_event(record: dict, total: int) -> Tuple[List[str], List[Tuple[str, float, int]]]:
    """(log lines, scalars) of one outer iteration's ``record`` (:meth:`ShapeWisePass.run_iteration`)."""
    it = record["iteration"]
    extra = f", mean E_D {record['E_D_mean']:.4g}" if "E_D_mean" in record else ""
    line = (f"outer iteration {it}/{total}: E_C {record['E_C']:.5f}, mean E_R {record['E_R_mean']:.4g}{extra} "
            f"({record['seconds']:.1f} s)")
    scalars = [(f"energy/{key}", record[key], it) for key in ("E_C", "E_R_mean", "E_D_mean", "correspondence_gain_mean")
               if key in record]
    return [line], scalars


class ShapeWiseStage:
    """The shape-wise pass (paper Algorithm 1) over the slots that take it: missing slots with
    ``refine_missing``, corrupt slots whose scans were used but not fitted (or with
    ``scans.refine``), and with the paper's correspondence criterion the registered slots;
    ``outer_iterations`` times. ``resume``: the pass's state to continue from; ``on_iteration``:
    called with the pass's state after every outer iteration (the trainer sets both, for checkpoints)."""

    name = "shape_wise"

    def __init__(self, settings: ShapeWiseSettings, scan_settings: ScanSettings, outer_iterations: int,
                 refine_missing: bool, seed: int, delta: float, device: str,
                 correspondence: Optional[CorrespondenceSettings], logger):
        self.settings, self.scan_settings, self.outer_iterations = settings, scan_settings, outer_iterations
        self.refine_missing, self.seed, self.delta, self.device = refine_missing, seed, delta, device
        self.correspondence, self.logger = correspondence, logger
        self.resume: Optional[dict] = None
        self.on_iteration: Optional[Callable[[dict], None]] = None

    def slots(self, state: FitState) -> Tuple[List[Slot], bool]:
        """The slots the pass visits, and whether the registered ones are among them."""
        data, scans = state.data, state.scans
        slots = [s for s in data.unknown_slots
                 if (self.refine_missing and bool(data.missing[s])) or  # scans: when asked, or when nothing else used them
                 (s in scans.scans and (self.scan_settings.refine or s not in scans.fits))]
        registered = self.correspondence is not None and self.outer_iterations > 0
        if registered and state.database.texcoords is None:
            log.warning("%s: vertex_correspondence needs texture coordinates, which the database lacks; "
                        "registered shapes are kept as they are", state.database.source)
            registered = False
        if registered:
            slots += [tuple(s) for s in data.registered.nonzero().tolist()]
        return slots, registered

    def run(self, state: FitState) -> FitState:
        slots, registered = self.slots(state)
        history: List[dict] = []
        if self.outer_iterations > 0 and slots:
            history = self._pass(state, slots, registered)
        db, scans = state.database, state.scans
        corrupt = {db.slot_name(*s): {"E_D_mm2": scans.data_energy.get(s), "model_to_scan": scans.transforms[s].as_dict()}
                   for s in sorted(scans.transforms) if s in slots}
        report = ShapeWiseReport(history, corrupt)
        state.reports.append((self.name, report))
        return state

    def _pass(self, state: FitState, slots: List[Slot], registered: bool) -> List[dict]:
        """Run the pass on ``state``'s data tensor (on ``device`` meanwhile); returns the history."""
        state.data = state.data.to(torch.device(self.device))
        shape_wise = ShapeWisePass(state.database, state.data, slots, self.settings, state.scans, self.scan_settings,
                                   self.seed, self.correspondence if registered else None, self.delta)
        if self.resume is not None:
            shape_wise.load_state_dict(self.resume)
            log.info("resuming after outer iteration %d of %d", shape_wise.iteration, self.outer_iterations)
        while shape_wise.iteration < self.outer_iterations:
            self.logger.event(*iteration_event(shape_wise.run_iteration(), self.outer_iterations))
            if self.on_iteration is not None:
                self.on_iteration(shape_wise.state_dict())
        state.data = state.data.to(torch.device("cpu"))
        if not registered:  # registered slots bit for bit, whatever the dtype (identity by identity:
            data, db = state.data, state.database  # boolean indexing of the whole tensor would copy it twice)
            for i in range(db.num_identities):
                state.shapes[i][data.registered[i]] = db.shapes[i][data.registered[i]]
        return shape_wise.history
