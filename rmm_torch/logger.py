"""The one logger of a run: :meth:`RMMTrainer.fit` and the CLI report events to a
:class:`RunLogger`; the base class writes them to Python logging, :class:`TensorBoardLogger` also
to TensorBoard (the only place a ``SummaryWriter`` is built). The library runs without TensorBoard.

To send events elsewhere (a larger training loop's own logger, say), subclass :class:`RunLogger`
and override :meth:`~RunLogger.scalar` (and :meth:`~RunLogger.mesh`, :meth:`~RunLogger.image`).
"""
from __future__ import annotations

import logging
from typing import Optional

import torch

log = logging.getLogger("rmm_torch")


class RunLogger:
    """Events of a fit, written to Python logging; ``scalar``/``mesh``/``image`` do nothing here."""

    # ---------------------------------------------------------------- sinks (override these)
    def scalar(self, tag: str, value: float, step: int) -> None:
        """One scalar ``value`` under ``tag`` at ``step``."""

    def mesh(self, tag: str, vertices: torch.Tensor, faces: torch.Tensor, colours: Optional[torch.Tensor] = None) -> None:
        """One mesh: vertices [n, 3], faces [f, 3], colours uint8 [n, 3] (optional)."""

    def image(self, tag: str, image, step: int = 0) -> None:
        """One image, array [H, W, 3] with values in [0, 1]."""

    def close(self) -> None:
        """Flush and release whatever the logger holds."""

    def __enter__(self) -> "RunLogger":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- events of a fit
    def validation(self, report) -> None:
        """The self-validation's report (:class:`rmm_torch.completion.ValidationReport`)."""
        self.scalar("validation/estimated_median_error_mm", report.estimated_median_error, 0)

    def correspondence(self, report) -> None:
        """What the registration to predictions did (:class:`rmm_torch.stages.correspondence.CorrespondenceReport`)."""
        for it in report.iterations:
            self.scalar("correspondence/shapes_moved", len(it["moved"]), it["iteration"])
            self.scalar("correspondence/prediction_error_mm", it["prediction_error_mm"], it["iteration"])
        if report.moved:
            self.scalar("correspondence/mean_movement_mm", sum(report.moved.values()) / len(report.moved), 0)

    def relabel_pass(self, index: int, report, db) -> None:
        """Relabelling pass ``index`` (1-based) with its :class:`rmm_torch.relabel.PassReport`."""
        if report.skipped:
            return
        changed = report.changed
        names = ", ".join(db.identity_name(i) for i in changed[:8]) + ("…" if len(changed) > 8 else "")
        log.info("relabelling pass %d: %d identities relabelled (%s), %d candidates in %.2f s (%.1f us each), "
                 "margin %.3g", index, len(changed), names, report.evaluations, report.seconds,
                 1e6 * report.seconds_per_candidate, report.margin)
        if report.left_alone:
            held = ", ".join(f"{db.identity_name(i)} ({drop:.2f})" for i, drop in report.left_alone[:8])
            log.info("relabelling pass %d: E_C prefers other labels for %d identities, but their shapes fit the "
                     "other identities' expressions hardly better (misfit drop below %.2f: %s%s); E_C cannot "
                     "tell at this size, labels left alone", index, len(report.left_alone),
                     report.misfit_drop, held, "…" if len(report.left_alone) > 8 else "")
        if report.misfit_moves:
            log.info("relabelling pass %d: %d identities took their least-misfit labelling, which E_C supports "
                     "too (%s)", index, len(report.misfit_moves),
                     ", ".join(db.identity_name(i) for i in report.misfit_moves[:8]))
        self.scalar("relabel/identities_changed", len(changed), index)
        self.scalar("relabel/identities_left_alone", len(report.left_alone), index)
        self.scalar("relabel/acceptance_rate", report.acceptance_rate, index)
        self.scalar("relabel/initial_threshold", report.tau0, index)
        self.scalar("relabel/margin", report.margin, index)

    def iteration(self, record: dict, total: int) -> None:
        """One outer iteration of the shape-wise pass: ``record`` has ``iteration``, ``E_C``,
        ``E_R_mean``, ``seconds`` and, when they apply, ``E_D_mean`` and ``correspondence_gain_mean``."""
        it = record["iteration"]
        extra = f", mean E_D {record['E_D_mean']:.4g}" if "E_D_mean" in record else ""
        log.info("outer iteration %d/%d: E_C %.5f, mean E_R %.4g%s (%.1f s)", it, total, record["E_C"],
                 record["E_R_mean"], extra, record["seconds"])
        for key in ("E_C", "E_R_mean", "E_D_mean", "correspondence_gain_mean"):
            if key in record:
                self.scalar(f"energy/{key}", record[key], it)

    def metrics(self, metrics: dict) -> None:
        """The model-quality curves of a finished run (``rmm_torch.cli.train.evaluate``'s dict)."""
        for mode, curve in metrics["compactness"].items():
            for k, v in enumerate(curve, start=1):
                self.scalar(f"compactness/{mode}", v, k)
        for group in ("generalization", "specificity"):
            for mode, res in metrics[group].items():
                for k, v in zip(res["components"], res["error"]):
                    self.scalar(f"{group}/{mode}_mm", v, k)
        if "completion_error_mm" in metrics:
            self.scalar("completion/median_error_mm", metrics["completion_error_mm"]["median"], 0)


class TensorBoardLogger(RunLogger):
    """:class:`RunLogger` that also writes TensorBoard event files under ``log_dir``."""

    def __init__(self, log_dir):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(log_dir))

    def scalar(self, tag, value, step):
        self.writer.add_scalar(tag, value, step)

    def mesh(self, tag, vertices, faces, colours=None):
        self.writer.add_mesh(tag, vertices=vertices[None].float(), faces=faces[None].int(),
                             colors=None if colours is None else colours[None])

    def image(self, tag, image, step=0):
        self.writer.add_image(tag, image, step, dataformats="HWC")

    def close(self):
        self.writer.flush()
        self.writer.close()
