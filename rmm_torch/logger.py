"""The one logger of a run: the stages of :meth:`RMMTrainer.fit` hand it their events (log lines and
scalars), and the trainer each finished stage's report (its ``scalars()``); :class:`RunLogger` writes the lines to
Python logging, :class:`TensorBoardLogger` also the scalars, meshes and images to TensorBoard (the
only place a ``SummaryWriter`` is built). The library runs without TensorBoard.

To send events elsewhere (a larger training loop's own logger, say), subclass :class:`RunLogger`
and override :meth:`~RunLogger.scalar` (and :meth:`~RunLogger.mesh`, :meth:`~RunLogger.image`).
"""
from __future__ import annotations

import logging
from typing import Optional, Sequence, Tuple

import torch

log = logging.getLogger("rmm_torch")


class RunLogger:
    """Events of a fit: lines to Python logging; ``scalar``/``mesh``/``image`` do nothing here."""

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

    # ---------------------------------------------------------------- what the stages hand over
    def event(self, lines: Sequence[str] = (), scalars: Sequence[Tuple[str, float, int]] = ()) -> None:
        """Something a stage did: ``lines`` to Python logging (INFO), ``scalars`` (tag, value, step)
        to :meth:`scalar`."""
        for line in lines:
            log.info(line)
        for tag, value, step in scalars:
            self.scalar(tag, value, step)

    def report(self, report) -> None:
        """A finished stage's report (:class:`rmm_torch.pipeline.Report`): its scalars."""
        self.event((), report.scalars())

    def metrics(self, metrics: dict) -> None:
        """The model-quality curves of a finished run (:func:`rmm_torch.evaluate.evaluate`'s dict)."""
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
