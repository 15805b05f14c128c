"""Peak resident memory per stage, for the run summary and metrics.json.

A fit's memory is set by its largest stage (the data tensor, the Gram matrices, the scan trees), and
a user planning a FaceScape-size run needs to know which stage that is. On Linux a thread samples the
process's resident set (``/proc/self/statm``) every :data:`SAMPLE_SECONDS` while a stage runs, so
each stage's own peak is seen, not only the process's high-water mark, and nothing the process or
its host measures (``getrusage``) is reset. Elsewhere the process's peak so far (``getrusage``) is
reported, which only rises where a stage set a new peak.
"""
from __future__ import annotations

import os
import resource
import sys
import threading
from typing import Optional

#: sampling interval of the resident set (seconds): the allocations that set a stage's peak (the
#: data tensor, a Gram matrix, an EM block) live for far longer, and 50 reads a second cost nothing
SAMPLE_SECONDS = 0.02
_STATM = "/proc/self/statm"


def resident_mb() -> Optional[float]:
    """This process's resident memory now (MB), None where ``/proc`` is not there."""
    try:
        with open(_STATM) as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except (OSError, ValueError, IndexError):
        return None


def process_peak_mb() -> float:
    """The process's peak resident memory so far (MB; ``ru_maxrss`` is in kB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2 ** 20 if sys.platform == "darwin" else peak / 2 ** 10


class StagePeak:
    """``with StagePeak() as meter: ...`` then ``meter.peak_mb``: the peak resident memory (MB) while
    the block ran (sampled; the process's peak so far where it cannot be sampled)."""

    def __init__(self):
        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    def _sample(self):
        while not self._stop.wait(SAMPLE_SECONDS):
            self.peak_mb = max(self.peak_mb, resident_mb() or 0.0)

    def __enter__(self) -> "StagePeak":
        now = resident_mb()
        if now is not None:
            self.peak_mb = now
            self._thread = threading.Thread(target=self._sample, name="rmm-stage-peak", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc):
        if self._thread is None:
            self.peak_mb = process_peak_mb()
            return
        self._stop.set()
        self._thread.join()
        self.peak_mb = max(self.peak_mb, resident_mb() or 0.0)
