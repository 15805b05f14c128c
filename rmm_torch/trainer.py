"""RMMTrainer: complete a face database and learn its multilinear model, as a list of stages
(:mod:`rmm_torch.pipeline`) built from the settings (:func:`build_stages`), in this order:

1. **estimate** of every unknown slot (:mod:`rmm_torch.completion.stage`): by default the
   self-validated additive + multilinear-interaction estimator; ``completion="rmm"``: the paper's AVS;
2. with ``relabel``: **relabel_evidence**, the corrupt slots fitted to their scans in the input
   labelling (their labels' evidence); **relabel**, passes until the labels settle; **estimate_again**,
   the estimator chosen again in the new labels (or by the configured score on the same folds);
3. **audit** of the registered shapes (unless ``audit.suspects=off``): each judged by the others, ``ok``,
   ``drifted`` or ``suspect``; with ``audit.suspects`` missing or corrupt the suspects are withdrawn and the
   unknown slots estimated again (after relabelling: a mislabelled shape is not a failed registration);
4. **correspondence** (with ``vertex_correspondence`` and the default criterion ``prediction``): the
   shapes the audit calls drifted slide over their surfaces towards what the other shapes predict, and
   the unknown slots are estimated again from the corrected shapes (after relabelling and the audit: a
   mislabelled or failed shape would slide towards what it is not; docs/correspondence.md measures the order);
5. **scans** of the corrupt slots (with ``use_scans``): alignment, ICP and the scan fit;
6. **shape_wise**, the paper's Algorithm 1 over the slots that take it, ``outer_iterations`` times;
   with ``vertex_correspondence`` and ``correspondence.criterion="paper"`` the registered slots join it;
7. **error_estimates**: every completed slot's estimated error, from the registered shapes predicted
   by the others (no ground truth);

then the model: HOSVD of the completed tensor (full rank; truncate with ``MultilinearModel.from_tensor``).
The state is checkpointed between stages and after every outer iteration (``runtime.checkpoint``).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import torch

from . import checkpoint, progress
from .audit.audit import AuditReport
from .audit.stage import AuditStage
from .completion.error_estimates import ErrorEstimates
from .completion.stage import ErrorEstimateStage, EstimateStage
from .completion.validation import ValidationReport
from .config import RMMConfig, RuntimeSettings, auto_threads
from .correspondence.stage import CorrespondenceReport, CorrespondenceStage
from .database import FaceDatabase, Slot, to_input_order
from .geometry import Similarity
from .logger import RunLogger
from .memory import StagePeak
from .model import MultilinearModel
from .pipeline import FitState, Report, Stage
from .relabel.passes import PassReport
from .relabel.stage import RelabelStage
from .scans.stage import ScanStage
from .shapewise import ShapeWiseStage

log = logging.getLogger(__name__)



@dataclass
class RMMResult:
    """Outcome of :meth:`RMMTrainer.fit`.

    shapes [d2, d3, n, 3]: every slot filled; ``shapes[i, e]`` is input slot (i, permutation[i, e]).
    permutation long [d2, d3]: ``permutation[i, e]`` is the input expression whose shape sits at
    expression e of identity i (the identity labelling unless relabelling changed something).
    model: MultilinearModel of ``shapes`` (full rank).
    estimator: name of the estimator that completed the unknown slots; validation: its
        self-validation report (estimated completion error) when one ran.
    history: per outer iteration of the shape-wise pass, energies and timings.
    transforms, data_energy, scan_fits: per used corrupt slot (i, e) of the result's labelling, its
        final model -> scan transform, E_D (without w_D, mm^2) and fit report (fitted slots only:
        each fit's numbers, ``frame``, ``alignment_motion_mm``, ``scan_distance_mm``, ``coverage``,
        ``landmark_residuals_mm``); scan_fit_choice: the self-validation that chose the scan fit
        (``scans.fit_method: auto``).
    relabelling: one report per relabelling pass; correspondence: what the correspondence stage did.
    audit: the registered-shape audit (``audit.verdicts``, ``audit.scores`` and the suspects' findings,
        keyed by input slot), None when it was off.
    estimated_errors: {input slot: mm} every completed slot's estimated mean per-vertex error (no ground
        truth; :mod:`rmm_torch.completion.error_estimates`); error_estimates: their report, with the
        per-vertex maps (``maps``) and whether they were ``skipped``.
    stages: (name, report) of every stage that ran, in order (each report's ``as_dict()`` is in metrics.json),
    and stage_seconds {name: seconds}, stage_peak_mb {name: peak resident memory while it ran, MB}.
    """

    shapes: torch.Tensor
    permutation: torch.Tensor
    model: MultilinearModel
    estimator: str = ""
    validation: Optional[ValidationReport] = None
    history: List[dict] = field(default_factory=list)
    transforms: Dict[Slot, Similarity] = field(default_factory=dict)
    data_energy: Dict[Slot, float] = field(default_factory=dict)
    scan_fits: Dict[Slot, dict] = field(default_factory=dict)
    scan_fit_choice: Optional[dict] = None
    relabelling: List[PassReport] = field(default_factory=list)
    correspondence: Optional[CorrespondenceReport] = None
    audit: Optional[AuditReport] = None
    estimated_errors: Dict[Slot, float] = field(default_factory=dict)
    error_estimates: Optional[ErrorEstimates] = None
    stages: List[Tuple[str, Report]] = field(default_factory=list)
    stage_seconds: Dict[str, float] = field(default_factory=dict)
    stage_peak_mb: Dict[str, float] = field(default_factory=dict)

    @classmethod
    def of(cls, state: FitState, model: MultilinearModel) -> "RMMResult":
        """The result of a finished fit's state."""
        scans, shape_wise, relabel = state.scans, state.report("shape_wise"), state.report("relabel")
        estimates = state.report("error_estimates")
        return cls(shapes=state.shapes, permutation=state.permutation, model=model, estimator=state.estimate.name,
                   validation=state.estimate.report, history=shape_wise.history if shape_wise else [],
                   transforms=dict(scans.transforms), data_energy=dict(scans.data_energy), scan_fits=dict(scans.fits),
                   scan_fit_choice=scans.choice, relabelling=relabel.passes if relabel else [],
                   correspondence=state.report("correspondence"), audit=state.report("audit"),
                   estimated_errors=dict(estimates.estimates) if estimates else {}, error_estimates=estimates,
                   stages=list(state.reports),
                   stage_seconds=dict(state.seconds), stage_peak_mb=dict(state.peak_mb))

    def in_input_order(self) -> torch.Tensor:
        """[d2, d3, n, 3] the shapes back in the input labelling: slot (i, permutation[i, e]) = shapes[i, e].
        ``shapes`` itself (no copy: it is as large as the data) when no label changed."""
        if torch.equal(self.permutation, torch.arange(self.permutation.shape[1]).expand_as(self.permutation)):
            return self.shapes
        return to_input_order(self.shapes, self.permutation)


def build_stages(cfg: RMMConfig, logger: RunLogger) -> List[Stage]:
    """The stages of a fit with ``cfg``, in order (the module docstring says why this order)."""
    stages: List[Stage] = []
    # relabelling starts from the estimator the RMS error chooses: it judges every identity's shapes
    # against the others' (as the correspondence stage does), and a rank chosen for the typical shape
    # left one of the flagship demo's permuted identities unrestored; the final choice is made again
    stages.append(EstimateStage(cfg.completion, cfg.estimate, cfg.seed, score="rms" if cfg.relabel else None))
    if cfg.relabel:
        stages += [ScanStage(cfg.scans, cfg.use_scans, cfg.seed, for_relabelling=True),
                   RelabelStage(cfg.relabelling, cfg.outer_iterations, cfg.seed, cfg.delta, logger),
                   EstimateStage(cfg.completion, cfg.estimate, cfg.seed, again=True)]
    if cfg.audit.suspects != "off":
        stages.append(AuditStage(cfg.audit, cfg.completion, cfg.estimate, cfg.correspondence.threshold, cfg.seed))
    if cfg.vertex_correspondence and cfg.correspondence.criterion == "prediction":
        stages.append(CorrespondenceStage(cfg.correspondence, cfg.completion, cfg.estimate, cfg.seed))
    paper_correspondence = cfg.vertex_correspondence and cfg.correspondence.criterion == "paper"
    stages += [ScanStage(cfg.scans, cfg.use_scans, cfg.seed),
               ShapeWiseStage(cfg.shape_wise, cfg.scans, cfg.outer_iterations, cfg.refines_missing, cfg.seed, cfg.delta,
                              cfg.device, cfg.correspondence if paper_correspondence else None, logger),
               ErrorEstimateStage(cfg.scans.rho, cfg.seed)]
    return stages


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

        ``resume_from``: a checkpoint written by a fit of the same database with the same settings
        (only ``outer_iterations``, ``device`` and ``runtime`` may differ); the fit continues after
        the last stage (or outer iteration) it holds, and the result equals an uninterrupted fit's.
        """
        cfg, t0 = self.config, time.perf_counter()
        with _Threads(cfg.runtime):
            db = db.to(cfg.torch_dtype)
            # hashing reads every registered shape: once, for writing and for checking alike
            fingerprint = (checkpoint.database_fingerprint(db)
                           if cfg.runtime.checkpoint or resume_from is not None else None)
            saved = checkpoint.load(resume_from, cfg, fingerprint, db.source) if resume_from is not None else None
            state = FitState.start(db) if saved is None else FitState.from_state_dict(saved["state"], db)
            stages = build_stages(cfg, self.logger)
            for k, stage in enumerate(stages):
                if saved is not None and k < saved["next_stage"]:
                    continue
                if isinstance(stage, ShapeWiseStage):
                    stage.resume = saved.get("pass") if saved is not None and k == saved["next_stage"] else None
                    stage.on_iteration = lambda progress_, k=k: self._checkpoint(k, state, fingerprint, progress_)
                started, reported = time.perf_counter(), len(state.reports)
                with StagePeak() as memory:
                    state = stage.run(state)
                state.seconds[stage.name] = time.perf_counter() - started
                state.peak_mb[stage.name] = memory.peak_mb
                for _, report in state.reports[reported:]:  # each report's scalars, once, to the logger
                    self.logger.report(report)
                # the shape-wise pass checkpoints itself after every outer iteration: its last one
                # stands, so a resume with more outer_iterations continues the pass (what follows
                # it only reports, and reruns)
                if k + 1 < len(stages) and not isinstance(stage, ShapeWiseStage):
                    self._checkpoint(k + 1, state, fingerprint)
            model = MultilinearModel.from_tensor(state.shapes, db.faces, landmark_indices=db.landmark_set)
        log.info("fit: %s completed in %.1f s (estimator %s)", db.describe(), time.perf_counter() - t0,
                 state.estimate.name)
        return RMMResult.of(state, model)

    def _checkpoint(self, next_stage: int, state: FitState, fingerprint: Optional[str],
                    stage_progress: Optional[dict] = None) -> None:
        """Write the checkpoint (``runtime.checkpoint``): the state, the stage to run next and, within
        the shape-wise pass, the pass's own state."""
        path = self.config.runtime.checkpoint
        if not path:
            return
        content = {"next_stage": next_stage, "state": state.state_dict(), "fingerprint": fingerprint,
                   "settings": checkpoint.settings_of(self.config)}
        if stage_progress is not None:
            content["pass"] = stage_progress
        checkpoint.save(path, content)
