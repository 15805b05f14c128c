"""RMMTrainer: complete a face database and learn its multilinear model, as a pipeline of stages
(:mod:`rmm_torch.stages`):

0. **vertex correspondence** (with ``vertex_correspondence`` and the default criterion
   ``prediction``; :mod:`~rmm_torch.stages.correspondence`): drifted registered shapes slide over
   their surfaces towards what the other shapes predict for them;
1. **initial estimate** of every unregistered slot (:mod:`~rmm_torch.stages.initial`): by default
   the self-validated additive + multilinear-interaction estimator; ``completion="rmm"`` is the
   paper's AVS;
2. **relabelling** (with ``relabel``; :mod:`~rmm_torch.stages.relabelling`): passes until the
   labels settle, the estimate redone in each new labelling and its estimator chosen again at the end;
   corrupt slots are judged by their fits to their scans (stage 3 run once in the input labelling);
3. **scans** of corrupt slots (with ``use_scans``; :mod:`~rmm_torch.stages.scans`): alignment,
   ICP and the subspace fit, which replaces the slot's estimate;
4. **shape-wise pass** (paper Algorithm 1; :mod:`~rmm_torch.stages.shapewise`) over the slots that
   take it, ``outer_iterations`` times, checkpointed after each; with ``vertex_correspondence``
   and ``correspondence.criterion="paper"`` the registered slots join it;
5. **model**: HOSVD of the completed tensor (full rank; truncate with ``MultilinearModel.from_tensor``).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Dict, List, Optional, Tuple

import torch

from . import checkpoint, progress
from .completion.estimators import Estimator
from .completion.stage import initial_estimate
from .completion.validation import ValidationReport
from .correspondence.stage import CorrespondenceReport, register_to_predictions
from .data_tensor import DataTensor
from .config import RMMConfig, RuntimeSettings, auto_threads
from .database import FaceDatabase, to_input_order
from .logger import RunLogger
from .model import MultilinearModel
from .relabel.passes import PassReport
from .geometry import Similarity
from .relabel.stage import relabel
from .scans.choice import choose_fit_method
from .scans.stage import ScanState, fit_scans, prepare_scans
from .shapewise import ShapeWisePass

log = logging.getLogger(__name__)

Slot = Tuple[int, int]


@dataclass
class RMMResult:
    """Outcome of :meth:`RMMTrainer.fit`.

    shapes [d2, d3, n, 3]: every slot filled; ``shapes[i, e]`` is input slot (i, permutation[i, e]).
    permutation long [d2, d3]: ``permutation[i, e]`` is the input expression whose shape sits at
    expression e of identity i (the identity labelling unless ``relabel`` changed something).
    model: MultilinearModel of ``shapes`` (full rank).
    history: per outer iteration, energies and timings.
    validation: self-validation report (estimated completion error) when it ran.
    estimator: name of the initial estimator used.
    transforms: per used corrupt slot (i, e) of the result's labelling, the final model -> scan transform.
    data_energy: per used corrupt slot (result's labelling), E_D (without w_D, mm^2) of the final shape.
    relabelling: one report per relabelling pass (:class:`rmm_torch.relabel.PassReport`).
    scan_fits: per fitted corrupt slot (result's labelling): ``subspace`` and ``surface`` (each fit's
        ``sigma_mm``, ``inlier_share``, ``movement_mm``, ``components``, where it ran), ``frame``,
        ``alignment_motion_mm``, ``scan_distance_mm`` (median nearest-scan-vertex distance),
        ``coverage`` (share of the template within rho of the scan) and ``landmark_residuals_mm``.
    correspondence: what stage 0 did (:class:`rmm_torch.stages.correspondence.CorrespondenceReport`),
        when it ran.
    scan_fit_choice: with ``scans.fit_method: auto``, the self-validation that chose the scan fit
        (:func:`rmm_torch.stages.scans.choose_fit_method`: ``chosen``, ``median_mm`` and
        ``errors_mm`` per candidate, ``probes``).
    """

    shapes: torch.Tensor
    permutation: torch.Tensor
    model: MultilinearModel
    history: List[dict] = field(default_factory=list)
    validation: Optional[ValidationReport] = None
    estimator: str = ""
    transforms: Dict[Slot, Similarity] = field(default_factory=dict)
    data_energy: Dict[Slot, float] = field(default_factory=dict)
    relabelling: List[PassReport] = field(default_factory=list)
    scan_fits: Dict[Slot, dict] = field(default_factory=dict)
    correspondence: Optional[CorrespondenceReport] = None
    scan_fit_choice: Optional[dict] = None

    def in_input_order(self) -> torch.Tensor:
        """[d2, d3, n, 3] the shapes back in the input labelling: slot (i, permutation[i, e]) = shapes[i, e].
        ``shapes`` itself (no copy: it is as large as the data) when no label changed."""
        if torch.equal(self.permutation, torch.arange(self.permutation.shape[1]).expand_as(self.permutation)):
            return self.shapes
        return to_input_order(self.shapes, self.permutation)


class _Threads:
    """torch's intra-op thread count (``runtime.threads``, or chosen by the load) and the progress
    bars (``runtime.progress``) set for a block and restored after it."""

    def __init__(self, runtime: RuntimeSettings):
        self.threads, self.before, self.progress = runtime.threads, None, runtime.progress

    def __enter__(self):
        self.progress_before = progress.enabled()
        if self.progress:
            progress.enable(True)
        self.before = torch.get_num_threads()
        threads = self.threads if self.threads is not None else auto_threads(self.before)
        if threads != self.before:
            torch.set_num_threads(threads)
            log.info("torch threads: %d (of %d) for this fit", threads, self.before)

    def __exit__(self, *exc):
        progress.enable(self.progress_before)
        if torch.get_num_threads() != self.before:
            torch.set_num_threads(self.before)


class RMMTrainer:
    """Complete a :class:`FaceDatabase` and learn its multilinear model. Keeps no state between fits.

    ``logger``: where the run's events go (:class:`rmm_torch.logger.RunLogger`, the default, writes
    Python logging only; :class:`rmm_torch.logger.TensorBoardLogger` also TensorBoard).
    """

    def __init__(self, config: Optional[RMMConfig] = None, logger: Optional[RunLogger] = None):
        self.config = config or RMMConfig()
        self.config.validate()
        self.logger = logger or RunLogger()

    def fit(self, db: FaceDatabase, resume_from=None) -> RMMResult:
        """Complete ``db`` and learn its model.

        ``resume_from``: a checkpoint written by a run with the same database and settings (only
        ``outer_iterations``, ``device`` and ``runtime`` may differ); the stages before the
        shape-wise pass are deterministic and run again, the pass continues after the checkpoint's
        iteration, and the result equals that of an uninterrupted run.
        """
        cfg, t0 = self.config, time.perf_counter()
        with _Threads(cfg.runtime):
            db = db.to(cfg.torch_dtype)
            # hashing reads every registered shape: once, for writing and for checking alike
            fingerprint = (checkpoint.database_fingerprint(db)
                           if cfg.runtime.checkpoint or resume_from is not None else None)
            resume = checkpoint.load(resume_from, cfg, fingerprint, db.source) if resume_from is not None else None
            db, correspondence = self._correspondence(db)
            # relabelling starts from the estimator the RMS error chooses: it judges every
            # identity's shapes against the others' (as the correspondence stage does), and a rank
            # chosen for the typical shape left one of the flagship demo's permuted identities
            # unrestored; the final estimate is chosen by the configured score below
            estimate = self._estimate(db, score="rms" if cfg.relabel else None)
            perm, passes = torch.arange(db.num_expressions).repeat(db.num_identities, 1), []
            # with relabelling, the scan stage runs first in the input labelling (the corrupt slots'
            # evidence); it is redone below only if the labels changed
            scanned = evidence = None
            if cfg.relabel:
                scanned, evidence = self._scans_for_relabelling(db, estimate.shapes, estimate.estimator)
                relabelled = relabel(db, estimate, cfg.relabelling, cfg.outer_iterations, cfg.seed, self.logger,
                                     evidence, cfg.delta)
                db, perm, passes = relabelled.database, relabelled.permutation, relabelled.passes
                if relabelled.changed:
                    estimate.validator = None
                    estimate.shapes = relabelled.shapes
                    if (~db.registered).any():
                        estimate = self._estimate(db)  # chosen under the old labels: choose again
                    scanned = None
                else:
                    final = estimate.rechoose(db, cfg.estimate.validation_score)
                    if final is not estimate:  # another estimator: its own scan stage below
                        estimate, scanned, evidence = final, None, {}
                        self.logger.validation(estimate.report)
                    else:  # the fits back in place (the estimate's stand-ins were only for relabelling)
                        for slot, fitted in evidence.items():
                            scanned[1][slot] = fitted
            if db.corrupt.any() and not cfg.use_scans:
                log.info("%s: use_scans=False, %d corrupt slots are completed like missing ones", db.source,
                         int(db.corrupt.sum()))
            if scanned is None:
                scanned = self._scans(db, estimate.shapes, True, estimate.estimator)  # not used after this
            scans, initial = scanned
            shapes, history = self._shape_wise(db, initial, scans, resume, fingerprint)
            model = MultilinearModel.from_tensor(shapes, db.faces, landmark_indices=db.landmark_indices)
        log.info("fit: %s completed in %.1f s (estimator %s)", db.describe(), time.perf_counter() - t0, estimate.name)
        return RMMResult(shapes, perm, model, history, estimate.report, estimate.name, dict(scans.transforms),
                         dict(scans.data_energy), passes, dict(scans.fits), correspondence,
                         scans.choice)

    def _correspondence(self, db: FaceDatabase) -> Tuple[FaceDatabase, Optional[CorrespondenceReport]]:
        """Stage 0: the database with its drifted registered shapes re-parametrised (criterion
        ``prediction``); unchanged otherwise."""
        cfg = self.config
        if not (cfg.vertex_correspondence and cfg.correspondence.criterion == "prediction"):
            return db, None
        if db.texcoords is None:
            log.warning("%s: vertex_correspondence needs texture coordinates, which the database lacks; "
                        "registered shapes are kept as they are", db.source)
            return db, None
        db, report = register_to_predictions(db, cfg.correspondence, cfg.estimate, cfg.seed)
        self.logger.correspondence(report)
        return db, report

    def _estimate(self, db: FaceDatabase, score: Optional[str] = None):
        estimate = initial_estimate(db, self.config.completion, self.config.estimate, self.config.seed, score)
        if estimate.report is not None:
            self.logger.validation(estimate.report)
        return estimate

    def _scans(self, db: FaceDatabase, initial: torch.Tensor, inplace: bool, estimator: Optional[Estimator]
               ) -> Tuple[ScanState, torch.Tensor]:
        """Stage 3 on the estimate ``initial`` [d2, d3, n, 3] of ``estimator``: the used scans'
        state, and the estimate with the fitted corrupt slots replaced by their fits (written into
        ``initial`` with ``inplace``). ``scans.fit_method: auto`` is resolved here, per database."""
        cfg = self.config
        if not (cfg.use_scans and db.corrupt.any()):
            return ScanState(), initial
        scans, settings = prepare_scans(db, initial, cfg.scans), cfg.scans
        if settings.fit and settings.fit_method == "auto" and scans.scans:
            scans.choice = choose_fit_method(db, estimator, settings, cfg.seed)
            settings = replace(settings, fit_method=scans.choice["fit_method"])
        if (settings.fit or settings.surface) and scans.scans:
            initial = fit_scans(db, initial, scans, settings, inplace)
        return scans, initial

    def _scans_for_relabelling(self, db: FaceDatabase, shapes: torch.Tensor, estimator: Optional[Estimator]
                               ) -> Tuple[Tuple[ScanState, torch.Tensor], Dict[Slot, torch.Tensor]]:
        """The scan stage in the input labelling, written into ``shapes`` (no copy of the data's
        size), and the evidence relabelling judges corrupt slots by: {slot: [n, 3] fitted to its
        scan}. ``shapes`` gets its stand-ins back at the fitted slots (relabelling compares
        labellings with them), so the fits are put back only if the labels stay."""
        stand_ins = {tuple(s): shapes[tuple(s)].clone() for s in db.corrupt.nonzero().tolist()}
        state, shapes = self._scans(db, shapes, True, estimator)
        evidence = {s: shapes[s].clone() for s in state.fits}
        for s, before in stand_ins.items():
            shapes[s] = before
        return (state, shapes), evidence

    def _slots(self, db: FaceDatabase, scans: ScanState) -> Tuple[List[Slot], bool]:
        """The slots the shape-wise pass visits, and whether vertex correspondence runs."""
        cfg = self.config
        slots = [s for s in map(tuple, (~db.registered).nonzero().tolist())
                 if (cfg.refines_missing and not db.corrupt[s]) or  # scans: when asked, or when nothing else used them
                 (s in scans.scans and (cfg.scans.refine or s not in scans.fits))]
        correspondence = (cfg.vertex_correspondence and cfg.correspondence.criterion == "paper"
                          and cfg.outer_iterations > 0)
        if correspondence and db.texcoords is None:
            log.warning("%s: vertex_correspondence needs texture coordinates, which the database lacks; "
                        "registered shapes are kept as they are", db.source)
            correspondence = False
        if correspondence:
            slots += [tuple(s) for s in db.registered.nonzero().tolist()]
        return slots, correspondence

    def _shape_wise(self, db: FaceDatabase, initial: torch.Tensor, scans: ScanState, resume: Optional[dict],
                    fingerprint: Optional[str]) -> Tuple[torch.Tensor, List[dict]]:
        """Run the shape-wise pass (checkpointed after every outer iteration); returns the
        completed shapes [d2, d3, n, 3] (the run's dtype, CPU) and the history."""
        cfg = self.config
        slots, correspondence = self._slots(db, scans)
        if cfg.outer_iterations == 0 or not slots:
            return initial.to(cfg.torch_dtype).cpu(), []
        dev = torch.device(cfg.device)
        # the estimate is the trainer's own and not used after this: the pass writes into it
        data = DataTensor(initial.to(dev, cfg.torch_dtype), db.registered.to(dev), db.corrupt.to(dev), copy=False)
        shape_wise = ShapeWisePass(db, data, slots, cfg.shape_wise, scans, cfg.scans, cfg.seed,
                                   cfg.correspondence if correspondence else None, cfg.delta)
        if resume is not None:
            shape_wise.load_state_dict(resume["pass"])
            log.info("resuming after outer iteration %d of %d", shape_wise.iteration, cfg.outer_iterations)
        while shape_wise.iteration < cfg.outer_iterations:
            self.logger.iteration(shape_wise.run_iteration(), cfg.outer_iterations)
            if cfg.runtime.checkpoint:
                checkpoint.save(cfg.runtime.checkpoint, {"pass": shape_wise.state_dict(), "fingerprint": fingerprint,
                                                         "settings": checkpoint.settings_of(cfg)})
        d2, d3, d1 = data.values.shape
        shapes = data.values.detach().view(d2, d3, d1 // 3, 3).to("cpu", cfg.torch_dtype)  # no copy on the CPU
        if not correspondence:  # registered slots bit for bit, whatever the dtype (identity by identity:
            for i in range(d2):  # boolean indexing of the whole tensor would copy the data twice)
                shapes[i][db.registered[i]] = db.shapes[i][db.registered[i]]
        return shapes, shape_wise.history
