"""RMMTrainer: complete a face database and learn its multilinear model.

Pipeline of :meth:`RMMTrainer.fit`:

1. **Initial estimate** of every unregistered slot. Default (``completion="auto"``): the
   self-validated additive + multilinear-interaction estimator (:mod:`rmm_torch.completion`);
   ``"rmm"`` reproduces the paper: AVS (eq. 8) followed by the shape-wise pass below.
2. **Scans** of corrupt slots (when ``use_scans``; :mod:`rmm_torch.scans`): normals and kd-tree
   once, a landmark alignment (rigid; a similarity with ``scan_scale``) from the initial
   estimate's template landmarks to the scan's, ICP, the overlap check; then, with ``scan_fit``,
   the subspace fit of the slot's estimate to its scan, which replaces the initial estimate.
3. **Shape-wise pass** (paper Algorithm 1), ``outer_iterations`` times in a fresh seeded random
   order, each shape written back at once:
   - corrupt slots with ``refine_corrupt`` (or not fitted in step 2, e.g. ``paper()``): ICP
     refinement of the slot's transform, then min E_C + w_D E_D + w_R E_R^1 over its 3n
     coordinates with L-BFGS (:func:`rmm_torch.lbfgs.minimise`);
   - missing slots when ``refine_missing`` (or ``completion="rmm"``): min E_C + w_R E_R^1.
   E_R's reference is the initial estimate.
4. **Model**: HOSVD of the completed tensor (full rank; truncate with ``MultilinearModel.from_tensor``).

With ``relabel``, relabelling passes (:mod:`rmm_torch.relabel`) run between steps 1 and 2 until
the labels settle, and the initial estimate is redone in each new labelling; the paper interleaves
one pass with every outer iteration instead, but there the estimate of a missing shape would not
follow its identity's corrected labels until the shape-wise pass reaches it.
With ``vertex_correspondence`` (and texture coordinates in the database), registered slots join
the shape-wise pass: each is re-parametrised through its thin-plate spline in texture space
(:mod:`rmm_torch.correspondence`), sliding its vertices over its own surface to minimise
E_C + w_R E_R^0; the result's registered shapes are then the re-parametrised ones.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import torch
from torch import nn

from . import baselines, checkpoint
from .completion import Estimator, SelfValidator, ValidationReport, complete, residual_subspace
from .correspondence import CorrespondenceProblem, CorrespondenceSettings, optimise_correspondence
from .database import FaceDatabase
from .energies import GramCache, ShapeCompactness, Smoothness, bilaplacian_operator, compactness
from .errors import DataError
from .lbfgs import IMPLEMENTATIONS, minimise
from .model import MultilinearModel
from .relabel import PassReport, RelabelSettings, centred_gram, relabel_pass, to_input_order
from .scans import DataTerm, PreparedScan, Similarity, fit_subspace, icp, landmark_alignment, overlap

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
        w_reg: w_R of E_R^1 (paper and code: 20).
        w_compactness: weight of E_C in the shape-wise pass (paper: 1).
        w_data: w_D of E_D for corrupt scans (original code: 0.002).
        use_scans: use the corrupt slots' scans (E_D); False completes those slots like missing ones.
        rho: E_D truncation radius and ICP rejection distance (mm).
        scan_scale: fit a scale in the landmark alignment of the scans (a similarity, as the paper
            and original; ``paper()`` sets it); False (default) fits a rigid transform, for model and
            scans both in mm: ICP refines no scale, and a scale from noisy landmarks is off by 1-3%
            (measured), i.e. 1-3 mm across a face.
        icp_iterations: fixed ICP count before each corrupt-shape optimisation (original: 20).
        min_overlap: a scan whose share of template vertices within ``rho`` (after alignment) is
            below this is not used (warning; the slot is completed as missing).
        scan_fit: before the shape-wise pass, fit each corrupt slot's initial estimate to its scan in
            the subspace where completions are uncertain, with that subspace's variances as the
            prior (:func:`rmm_torch.completion.residual_subspace`, :func:`rmm_torch.scans.fit_subspace`);
            the fit becomes the slot's start and E_R reference. Not in the paper (``paper()`` turns it off):
            point-to-plane E_D only informs the surface-normal part of a vertex's error, which on
            Surrey-model data is a third of it (see the README), and the prior recovers the rest.
        scan_fit_components, scan_fit_iterations: its subspace size and its rounds (ICP + solve).
        refine_corrupt: after the subspace fit, also run the shape-wise E_C + w_D E_D + w_R E_R pass on
            the corrupt slots (they always get it when they were not fitted: ``scan_fit`` off, or no
            residual subspace). Off by default: measured on Surrey-model data it drags the fit away
            (see the README).
        delta: delta_2 = delta_3 of E_C.
        lbfgs_max_eval: function evaluations per shape (original: 50).
        lbfgs_history: L-BFGS memory (original: 5).
        lbfgs_impl: ``lean`` (default) or ``torch`` (``torch.optim.LBFGS``): the same iteration,
            iterates equal to rounding; lean makes far fewer torch calls per evaluation, which
            makes the paper-mode pass 20-26% faster (:mod:`rmm_torch.lbfgs`).
        energy_scale: ``gradient`` rescales each shape's objective so its initial gradient has unit
            max-norm (L-BFGS's first step and line search then work in mm, see
            :meth:`RMMTrainer._optimise_shape`); ``none`` uses the raw energy.
        validation_folds, validation_fraction: self-validation folds and share of slots hidden per fold.
        seed: seeds the shape order and the validation folds.
        device, dtype: torch device and dtype of the optimisation (float64 recommended).
        log_dir: TensorBoard folder (None: no logging).
        checkpoint: file written atomically after every outer iteration of the shape-wise pass
            (:mod:`rmm_torch.checkpoint`); ``fit(db, resume_from=...)`` continues from it.
        relabel: semantic correspondence (:mod:`rmm_torch.relabel`): before the shape-wise pass,
            relabelling passes over all identities (at most ``outer_iterations``, until one changes
            nothing), each followed by a new initial estimate of the unknown slots in the new labelling.
        relabel_neighbours: ``current`` (paper Algorithm 2, default) or ``best`` (original tool).
        relabel_margin: evidence rule, the share of the data's label-error scale an identity's E_C
            gain must exceed before its labels change (0: any gain, as paper and original).
        relabel_missing_margin: the further share for a labelling that puts missing inputs at
            other positions than the input labels (see :class:`rmm_torch.relabel.RelabelSettings`).
        relabel_min_identities: below this many identities no relabelling is attempted (warning).
        relabel_levels, relabel_candidates: N_t and N_s of threshold accepting.
        relabel_stand_ins, relabel_relative_delta: see :class:`rmm_torch.relabel.RelabelSettings`.
        vertex_correspondence: optimise the vertex correspondence of the registered shapes
            (needs the database's texture coordinates; without them a warning and no step).
        w_reg_correspondence: w_R of E_R^0 in that step (original code 20, paper 0.5).
        correspondence_sub_runs, correspondence_sub_run_evals: L-BFGS sub-runs per registered
            shape visit and evaluations per sub-run (original 5 x 10), rigid re-alignment between.
        correspondence_neighbours: exactly summed control points per vertex of the local spline.
        correspondence_trust_mm: re-expansion distance of the local spline (mm).
        correspondence_reference: ``input`` (E_R relative to the input shape's bi-Laplacian, default)
            or ``none`` (the original's E_R^0); see :class:`rmm_torch.correspondence.CorrespondenceSettings`.
    """

    completion: str = "auto"
    ranks: Optional[List[int]] = None
    refine_missing: bool = False
    outer_iterations: int = 10
    w_reg: float = 20.0
    w_compactness: float = 1.0
    w_data: float = 0.002
    use_scans: bool = True
    rho: float = 5.0
    scan_scale: bool = False
    icp_iterations: int = 20
    min_overlap: float = 0.2
    scan_fit: bool = True
    scan_fit_components: int = 50
    scan_fit_iterations: int = 10
    refine_corrupt: bool = False
    delta: float = 0.01
    lbfgs_max_eval: int = 50
    lbfgs_history: int = 5
    lbfgs_impl: str = "lean"
    energy_scale: str = "gradient"
    validation_folds: int = 5
    validation_fraction: float = 0.05
    seed: int = 0
    device: str = "cpu"
    dtype: str = "float64"
    log_dir: Optional[str] = None
    checkpoint: Optional[str] = None
    relabel: bool = False
    # flat copies of RelabelSettings for Hydra; the defaults are RelabelSettings' own
    relabel_neighbours: str = RelabelSettings.neighbours
    relabel_margin: float = RelabelSettings.margin_factor
    relabel_missing_margin: float = RelabelSettings.missing_margin_factor
    relabel_min_identities: int = RelabelSettings.min_identities
    relabel_levels: int = RelabelSettings.levels
    relabel_candidates: int = RelabelSettings.candidates
    relabel_stand_ins: str = RelabelSettings.stand_ins
    relabel_relative_delta: float = RelabelSettings.relative_delta
    vertex_correspondence: bool = False
    w_reg_correspondence: float = CorrespondenceSettings.w_reg
    correspondence_sub_runs: int = CorrespondenceSettings.sub_runs
    correspondence_sub_run_evals: int = CorrespondenceSettings.sub_run_evals
    correspondence_neighbours: int = CorrespondenceSettings.neighbours
    correspondence_trust_mm: float = CorrespondenceSettings.trust_mm
    correspondence_reference: str = CorrespondenceSettings.reference

    @classmethod
    def paper(cls, **overrides) -> "RMMConfig":
        """The original tool's completion: AVS initialisation, 10 shape-wise L-BFGS passes of
        E_C + 20 E_R^1 (+ 0.002 E_D for corrupt slots, after a landmark similarity and ICP, no
        subspace fit) with 50 evaluations per shape, raw energy scale."""
        base = dict(completion="rmm", refine_missing=True, energy_scale="none", scan_fit=False, scan_scale=True)
        base.update(overrides)
        return cls(**base)

    def validate(self) -> None:
        if self.completion not in COMPLETIONS:
            raise ValueError(f"completion must be one of {COMPLETIONS}, got '{self.completion}'")
        if self.completion == "interaction" and (self.ranks is None or len(self.ranks) != 2):
            raise ValueError("completion='interaction' needs ranks=[r2, r3]")
        if self.energy_scale not in ("gradient", "none"):
            raise ValueError(f"energy_scale must be 'gradient' or 'none', got '{self.energy_scale}'")
        if self.lbfgs_impl not in IMPLEMENTATIONS:
            raise ValueError(f"lbfgs_impl must be one of {IMPLEMENTATIONS}, got '{self.lbfgs_impl}'")
        if self.outer_iterations < 0 or self.lbfgs_max_eval < 1 or self.lbfgs_history < 1:
            raise ValueError("outer_iterations must be >= 0, lbfgs_max_eval >= 1 and lbfgs_history >= 1")
        if self.scan_fit_components < 1 or self.scan_fit_iterations < 1:
            raise ValueError("scan_fit_components and scan_fit_iterations must be >= 1")
        self.relabel_settings().validate()
        self.correspondence_settings().validate()
        if self.vertex_correspondence and (self.dtype != "float64" or self.device != "cpu"):
            raise ValueError("vertex_correspondence runs on the CPU in float64 (set device=cpu, dtype=float64)")

    def correspondence_settings(self) -> CorrespondenceSettings:
        return CorrespondenceSettings(w_reg=self.w_reg_correspondence, sub_runs=self.correspondence_sub_runs,
                                      sub_run_evals=self.correspondence_sub_run_evals,
                                      neighbours=self.correspondence_neighbours,
                                      history=self.lbfgs_history, lbfgs=self.lbfgs_impl,
                                      trust_mm=self.correspondence_trust_mm, reference=self.correspondence_reference)

    def relabel_settings(self) -> RelabelSettings:
        return RelabelSettings(levels=self.relabel_levels, candidates=self.relabel_candidates,
                               neighbours=self.relabel_neighbours, margin_factor=self.relabel_margin,
                               missing_margin_factor=self.relabel_missing_margin,
                               min_identities=self.relabel_min_identities, delta=self.delta,
                               stand_ins=self.relabel_stand_ins, relative_delta=self.relabel_relative_delta)

    @property
    def torch_dtype(self) -> torch.dtype:
        return {"float64": torch.float64, "float32": torch.float32}[self.dtype]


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
    transforms: per used corrupt slot (i, e) of the result's labelling, the final model -> scan similarity.
    data_energy: per used corrupt slot (result's labelling), E_D (without w_D, mm^2) of the final shape.
    relabelling: one report per relabelling pass (:class:`rmm_torch.relabel.PassReport`).
    scan_fits: per fitted corrupt slot (result's labelling), the subspace fit's ``sigma_mm``,
        ``inlier_share``, ``movement_mm`` (mean vertex move from the initial estimate) and ``components``.
    """

    shapes: torch.Tensor
    permutation: torch.Tensor
    model: MultilinearModel
    history: List[dict] = field(default_factory=list)
    validation: Optional[ValidationReport] = None
    estimator: str = ""
    transforms: Dict[Tuple[int, int], Similarity] = field(default_factory=dict)  # model -> scan, per corrupt slot
    data_energy: Dict[Tuple[int, int], float] = field(default_factory=dict)
    relabelling: List[PassReport] = field(default_factory=list)
    scan_fits: Dict[Tuple[int, int], dict] = field(default_factory=dict)

    def in_input_order(self) -> torch.Tensor:
        """[d2, d3, n, 3] the shapes back in the input labelling: slot (i, permutation[i, e]) = shapes[i, e]."""
        return to_input_order(self.shapes, self.permutation)


class DataTensor(nn.Module):
    """The data tensor: registered shapes plus the unknown shapes as parameters.

    Buffers ``fixed`` [d2, d3, d1] (the registered shapes: constant, except that the
    vertex-correspondence step writes their re-parametrised geometry), ``registered`` /
    ``corrupt`` bool [d2, d3]; parameter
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
    def fit(self, db: FaceDatabase, resume_from=None) -> RMMResult:
        """Complete ``db`` and learn its model.

        ``resume_from``: a checkpoint written by a run with the same database and settings (only
        ``outer_iterations``, ``log_dir``, ``checkpoint`` and ``device`` may differ); the steps before
        the shape-wise pass are deterministic and run again, the pass continues after the
        checkpoint's iteration, and the result equals that of an uninterrupted run.
        """
        cfg = self.config
        t0 = time.perf_counter()
        db = db.to(torch.float64)
        # hashing reads every registered shape: once, for writing and for checking alike
        fingerprint = checkpoint.database_fingerprint(db) if cfg.checkpoint or resume_from is not None else None
        resume = checkpoint.load(resume_from, cfg, fingerprint, db.source) if resume_from is not None else None
        if db.corrupt.any() and not cfg.use_scans:
            log.info("%s: use_scans=False, %d corrupt slots are completed like missing ones", db.source,
                     int(db.corrupt.sum()))
        initial, estimator, report = self._initial_estimate(db)
        history: List[dict] = []
        writer = self._writer()
        perm = torch.arange(db.num_expressions).repeat(db.num_identities, 1)
        passes: List[PassReport] = []
        if cfg.relabel:
            db, initial, perm, passes = self._relabel(db, initial, estimator, report, writer)
            if any(rep.changed for rep in passes) and (~db.registered).any():
                # the estimator (and its self-validation) chosen under the old labels: choose again
                initial, estimator, report = self._initial_estimate(db)
        scans, scan_fits = {}, {}
        data_energy: Dict[Tuple[int, int], float] = {}
        if cfg.use_scans and db.corrupt.any():
            scans = self._prepare_scans(db, initial)
            if cfg.scan_fit and scans:
                initial, scan_fits = self._fit_scans(db, initial, scans, data_energy)
        refine = cfg.completion == "rmm" or cfg.refine_missing
        # scans go through the shape-wise pass when asked for, or when nothing else used them
        slots = [tuple(s) for s in (~db.registered).nonzero().tolist()
                 if (refine and not db.corrupt[s[0], s[1]])
                 or (tuple(s) in scans and (cfg.refine_corrupt or tuple(s) not in scan_fits))]
        correspondence = cfg.vertex_correspondence and cfg.outer_iterations > 0
        if correspondence and db.texcoords is None:
            log.warning("%s: vertex_correspondence needs texture coordinates, which the database lacks; "
                        "registered shapes are kept as they are", db.source)
            correspondence = False
        if correspondence:
            slots += [tuple(s) for s in db.registered.nonzero().tolist()]
        shapes = initial
        if cfg.outer_iterations > 0 and slots:
            shapes = self._shape_wise(db, initial, slots, scans, history, writer, data_energy, resume, fingerprint,
                                      correspondence)
        shapes = shapes.to(cfg.device, torch.float64)  # results in float64 whatever the optimisation dtype
        if not correspondence:
            shapes[db.registered.to(cfg.device)] = db.shapes.to(cfg.device)[db.registered.to(cfg.device)]
        model = MultilinearModel.from_tensor(shapes.to(torch.float64).cpu(), db.faces)
        if writer is not None:
            if report is not None:
                writer.add_scalar("validation/estimated_median_error_mm", report.estimated_median_error, 0)
            writer.flush()
            writer.close()
        log.info("fit: %s completed in %.1f s (estimator %s)", db.describe(), time.perf_counter() - t0, estimator)
        return RMMResult(shapes.cpu(), perm, model, history, report, estimator,
                         {k: v[1] for k, v in scans.items()}, data_energy, passes, scan_fits)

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

    def _relabel(self, db: FaceDatabase, initial: torch.Tensor, estimator: str,
                 report: Optional[ValidationReport], writer):
        """Relabelling passes on the complete current tensor until one changes nothing (at most
        ``outer_iterations``, at least one); after a pass that changed labels, the unknown slots are
        estimated again in the new labelling with the same estimator. Returns the relabelled
        database, its initial estimate, the permutation and the pass reports."""
        cfg = self.config
        d2, d3 = db.num_identities, db.num_expressions
        settings = cfg.relabel_settings()
        perm = torch.arange(d3).repeat(d2, 1)
        current_db, current = db, initial
        passes: List[PassReport] = []
        for it in range(max(cfg.outer_iterations, 1)):
            # the current estimate in the input labelling: relabelling re-indexes input slots
            gram = centred_gram(to_input_order(current, perm).reshape(d2, d3, -1).to(torch.float64))
            rep = relabel_pass(gram, perm, d2, d3, seed=cfg.seed * 1000003 + it, settings=settings,
                               registered=db.registered, interaction_rank=self._interaction_rank(report))
            passes.append(rep)
            if rep.skipped:
                log.warning("relabelling skipped for %s: %s", db.source, rep.skipped)
                break
            changed = rep.changed
            log.info("relabelling pass %d: %d identities relabelled (%s), %d candidates in %.2f s "
                     "(%.1f us each), margin %.3g", it + 1, len(changed),
                     ", ".join(db.identity_name(i) for i in changed[:8]) + ("…" if len(changed) > 8 else ""),
                     rep.evaluations, rep.seconds, 1e6 * rep.seconds_per_candidate, rep.margin)
            if writer is not None:
                writer.add_scalar("relabel/identities_changed", len(changed), it + 1)
                writer.add_scalar("relabel/acceptance_rate", rep.acceptance_rate, it + 1)
                writer.add_scalar("relabel/initial_threshold", rep.tau0, it + 1)
                writer.add_scalar("relabel/margin", rep.margin, it + 1)
            if not changed:
                break
            try:
                candidate_db = db.relabelled(rep.permutation)
            except DataError as exc:
                log.warning("relabelling pass %d would leave the database unusable (%s); keeping the previous "
                            "labelling", it + 1, exc)
                break
            perm, current_db = rep.permutation, candidate_db
            current = self._estimate_again(current_db, estimator, report)
        return current_db, current, perm, passes

    def _interaction_rank(self, report: Optional[ValidationReport]) -> Tuple[int, int]:
        """(r2, r3) of the completion's interaction term, which the relabelling's stand-ins for
        missing inputs use ((0, 0): additive)."""
        cfg = self.config
        if cfg.completion == "interaction":
            return tuple(int(r) for r in cfg.ranks[:2])
        if report is not None and report.chosen.kind == "interaction":
            return tuple(int(r) for r in report.chosen.ranks[:2])
        return (0, 0)

    def _estimate_again(self, db: FaceDatabase, estimator: str, report: Optional[ValidationReport]) -> torch.Tensor:
        """The initial estimate of a relabelled database with the estimator chosen before."""
        if report is not None:
            return complete(db, report.chosen, None)
        return self._initial_estimate(db)[0]

    def _writer(self):
        if not self.config.log_dir:
            return None
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(self.config.log_dir)

    def _prepare_scans(self, db: FaceDatabase, initial: torch.Tensor) -> Dict[Tuple[int, int], list]:
        """Per corrupt slot [PreparedScan, Similarity]: landmark alignment of the initial estimate,
        one ICP, and the overlap check (a scan that does not overlap the face is not used)."""
        cfg = self.config
        if db.landmark_indices is None:
            raise DataError(f"{db.source}: corrupt scans need template landmark indices to be aligned")
        out = {}
        for (i, e), scan in sorted(db.scans.items()):
            slot = db.slot_name(i, e)
            prepared = PreparedScan(scan)
            v = initial[i, e].reshape(-1, 3)
            transform = landmark_alignment(prepared, v[db.landmark_indices], slot, cfg.scan_scale)
            transform, _ = icp(prepared, v, transform, cfg.icp_iterations, cfg.rho)
            share = overlap(prepared, v, transform, cfg.rho)
            if share < cfg.min_overlap:
                log.warning("%s (%s): only %.0f%% of the template lies within %.1f mm of the scan after alignment; "
                            "the scan is not used and the slot is completed as missing", slot, scan.name,
                            100 * share, cfg.rho)
                continue
            out[(i, e)] = [prepared, transform]
        return out

    def _fit_scans(self, db: FaceDatabase, initial: torch.Tensor, scans: Dict[Tuple[int, int], list],
                   data_energy: Dict[Tuple[int, int], float]):
        """The subspace fit of every used corrupt slot (``scan_fit``): returns the initial tensor with
        those slots replaced by their fits (their transforms are updated in ``scans``, their E_D written
        to ``data_energy``) and the fit reports."""
        cfg = self.config
        basis, variances = residual_subspace(db, cfg.scan_fit_components)
        if basis.shape[0] == 0:
            log.warning("%s: the registered shapes leave no residual subspace (too few of them, or exactly "
                        "additive); the corrupt slots go through the shape-wise E_C + E_D + E_R pass instead",
                        db.source)
            return initial, {}
        initial = initial.clone()
        reports = {}
        for (i, e), entry in sorted(scans.items()):
            fit = fit_subspace(entry[0], initial[i, e], basis, variances, entry[1], cfg.scan_fit_iterations, cfg.rho)
            entry[1] = fit.transform
            initial[i, e] = fit.shape.to(initial.dtype)
            data_energy[(i, e)] = DataTerm(entry[0], fit.transform, cfg.rho).value_and_grad(fit.shape)[0]
            reports[(i, e)] = {"sigma_mm": fit.sigma, "inlier_share": fit.inlier_share,
                               "movement_mm": fit.movement, "components": int(basis.shape[0])}
            log.info("%s: subspace fit to %s (%d components): moved %.2f mm on average, noise %.2f mm, "
                     "%.0f%% of the template within %.1f mm", db.slot_name(i, e), entry[0].name, basis.shape[0],
                     fit.movement, fit.sigma, 100 * fit.inlier_share, cfg.rho)
        return initial, reports

    def _shape_wise(self, db: FaceDatabase, initial: torch.Tensor, slots: List[Tuple[int, int]], scans: dict,
                    history: List[dict], writer, data_energy: Dict[Tuple[int, int], float],
                    resume: Optional[dict] = None, fingerprint: Optional[str] = None,
                    correspondence: bool = False) -> torch.Tensor:
        """Algorithm 1 on ``slots``: E_C + w_R E_R^1 (+ w_D E_D for corrupt slots with a scan),
        the initial estimate as E_R's reference; registered slots in ``slots`` (with
        ``correspondence``) get the vertex-correspondence step; from ``resume`` (a loaded
        checkpoint) onwards."""
        cfg = self.config
        dev, dt = torch.device(cfg.device), cfg.torch_dtype
        d2, d3, n, _ = db.shapes.shape
        data = DataTensor(initial.to(dev, dt), db.registered.to(dev), db.corrupt.to(dev))
        operator = bilaplacian_operator(db.faces, n, dtype=dt, device=dev)
        reference = initial.to(dev, dt).reshape(d2, d3, n, 3)
        smooth = Smoothness(operator)
        ref_lap = {s: smooth.L @ reference[s[0], s[1]] for s in slots if not db.registered[s]}
        problem, registered_state = None, {}
        if correspondence:
            t_setup = time.perf_counter()
            problem = CorrespondenceProblem(db.texcoords, db.faces, db.shapes[db.registered][0],
                                            db.outer_boundary, db.inner_boundary, cfg.correspondence_settings(),
                                            f"{db.source}: texcoords")
            log.info("vertex correspondence: spline basis of %d control points factorised in %.1f s "
                     "(%.1f mm per texture unit; %d outer-boundary, %d fixed inner-boundary vertices)",
                     n, time.perf_counter() - t_setup, problem.mm_per_unit, len(problem.outer), len(problem.inner))
        unknown_index = {tuple(s): k for k, s in enumerate(data.unknown_slots.tolist())}
        cache = GramCache(data.tensor().detach())
        gen = torch.Generator().manual_seed(cfg.seed)
        start = checkpoint.resume_point(resume)
        if resume is not None:
            for key in ("X", "G", "A", "B", "S", "R"):
                setattr(cache, key, resume[key].to(dev, dt))
            with torch.no_grad():
                data.unknown.copy_(resume["unknown"].to(dev, dt))
            checkpoint.transforms_from_state(resume["transforms"], scans)
            gen.set_state(resume["generator"])
            history.extend(resume["history"])
            data_energy.update({tuple(int(v) for v in k.split(",")): float(x) for k, x in resume["data_energy"].items()})
            if "fixed" in resume:
                with torch.no_grad():
                    data.fixed.copy_(resume["fixed"].to(dev, dt))
            for key, st in resume.get("correspondence", {}).items():
                i, e = (int(v) for v in key.split(","))
                state = problem.shape(db.shapes[i, e].reshape(-1, 3), operator)
                state.z, state.R, state.t = st["z"].clone(), st["R"].clone(), st["t"].clone()
                state.local.load_state_dict(st["local"])
                registered_state[(i, e)] = state
            log.info("resuming after outer iteration %d of %d", start, cfg.outer_iterations)
        for it in range(start, cfg.outer_iterations):
            t_it = time.perf_counter()
            order = torch.randperm(len(slots), generator=gen).tolist()
            e_r_total, e_d = 0.0, {}
            corr_gain, corr_visits = 0.0, 0
            for k in order:
                i, e = slots[k]
                if db.registered[i, e]:
                    state = registered_state.get((i, e))
                    if state is None:
                        state = registered_state[(i, e)] = problem.shape(db.shapes[i, e].reshape(-1, 3), operator)
                    info = optimise_correspondence(state, problem, ShapeCompactness(cache, i, e, cfg.delta, cfg.delta),
                                                   smooth, cache.excluded_mean(i, e).view(n, 3),
                                                   cfg.energy_scale == "gradient")
                    v = state.vertices(problem.param)
                    state.local.release()
                    cache.update(i, e, v.reshape(-1))
                    with torch.no_grad():
                        data.fixed[i, e] = v.reshape(-1)
                    corr_gain += info["energy_before"] - info["energy_after"]
                    corr_visits += 1
                    continue
                term = None
                if (i, e) in scans:
                    prepared, transform = scans[(i, e)]
                    current = cache.shape(i, e).reshape(-1, 3)
                    transform, ok = icp(prepared, current, transform, cfg.icp_iterations, cfg.rho)
                    if not ok:
                        log.warning("%s: ICP failed in iteration %d; keeping the previous transform",
                                    db.slot_name(i, e), it + 1)
                    scans[(i, e)][1] = transform
                    term = DataTerm(prepared, transform, cfg.rho)
                y, e_r = self._optimise_shape(cache, i, e, smooth, ref_lap[(i, e)], term)
                cache.update(i, e, y)
                with torch.no_grad():
                    data.unknown[unknown_index[(i, e)]] = y.reshape(-1)
                e_r_total += e_r
                if term is not None:
                    e_d[(i, e)] = term.value_and_grad(y.reshape(-1, 3))[0]
            data_energy.update(e_d)
            e_c = float(compactness(cache.data(), cfg.delta, cfg.delta))
            rec = {"iteration": it + 1, "E_C": e_c, "E_R_mean": e_r_total / max(len(slots), 1),
                   "seconds": time.perf_counter() - t_it}
            if e_d:
                rec["E_D_mean"] = sum(e_d.values()) / len(e_d)
            if corr_visits:
                rec["correspondence_gain_mean"] = corr_gain / corr_visits
                rec["correspondence_shapes"] = corr_visits
            history.append(rec)
            log.info("outer iteration %d/%d: E_C %.5f, mean E_R %.4g%s (%.1f s)", it + 1, cfg.outer_iterations,
                     e_c, rec["E_R_mean"], f", mean E_D {rec['E_D_mean']:.4g}" if e_d else "", rec["seconds"])
            if writer is not None:
                for key in ("E_C", "E_R_mean", "E_D_mean", "correspondence_gain_mean"):
                    if key in rec:
                        writer.add_scalar(f"energy/{key}", rec[key], it + 1)
            if cfg.checkpoint:
                checkpoint.save(cfg.checkpoint, {
                    "iteration": it + 1, "settings": checkpoint.settings_of(cfg), "fingerprint": fingerprint,
                    **{key: getattr(cache, key).cpu() for key in ("X", "G", "A", "B", "S", "R")},
                    "unknown": data.unknown.detach().cpu(),
                    # re-parametrised registered shapes: only when the correspondence step moves them
                    **({"fixed": data.fixed.detach().cpu(), "correspondence": {
                        f"{i},{e}": {"z": st.z, "R": st.R, "t": st.t, "local": st.local.state_dict()}
                        for (i, e), st in registered_state.items()}} if correspondence else {}),
                    "transforms": checkpoint.transforms_to_state(scans),
                    "generator": gen.get_state(), "history": history,
                    "data_energy": {f"{i},{e}": v for (i, e), v in data_energy.items()}})
        return data.tensor().detach().reshape(d2, d3, n, 3)

    def _optimise_shape(self, cache: GramCache, i: int, e: int, smooth: Smoothness, ref_lap,
                        data_term: Optional[DataTerm] = None) -> Tuple[torch.Tensor, float]:
        """One shape: min E_C + w_R E_R^1 (+ w_D E_D with ``data_term``) with L-BFGS,
        warm-started at its current estimate.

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

        w_c, w_r, w_d = cfg.w_compactness, cfg.w_reg, cfg.w_data

        def energy(v):
            ec, grad = fc.value_and_grad(v)
            if w_c != 1.0:
                grad.mul_(w_c)
            er, grad = smooth.value_and_grad(v, ref_lap, add_to=grad, weight=w_r)
            value = w_c * ec + w_r * er
            if data_term is not None:
                ed, gd = data_term.value_and_grad(v)
                value += w_d * ed
                grad.add_(gd, alpha=w_d)
            return value, grad

        scale, initial = 1.0, None
        if cfg.energy_scale == "gradient":
            initial = energy(start)
            scale = float(initial[1].abs().max().clamp_min(1e-300))
        out, _ = minimise(energy, start, cfg.lbfgs_max_eval, cfg.lbfgs_history, scale, initial,
                          implementation=cfg.lbfgs_impl)
        return out.reshape(-1), smooth.value_and_grad(out, ref_lap)[0]
