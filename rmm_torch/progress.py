"""Progress bars for the steps that take more than a few seconds, off unless switched on.

The library stays quiet (it is embedded in other pipelines); the CLI switches bars on with
:func:`enable` (``runtime.progress``), and every long loop goes through :func:`bar`, which is the
plain iterable when bars are off.
"""
from __future__ import annotations

import logging
from typing import Iterable, Optional, TypeVar

T = TypeVar("T")

_enabled = False


def enable(on: bool = True) -> None:
    """Switch progress bars on (tqdm, on stderr) or off for this process."""
    global _enabled
    _enabled = bool(on)


def enabled() -> bool:
    return _enabled


#: multiply-adds below which a loop is not worth a bar (a few seconds on one core)
LONG_FLOPS = 2e10


def bar(iterable: Iterable[T], total: Optional[int] = None, desc: str = "", unit: str = "it",
        flops: float = float("inf")) -> Iterable[T]:
    """``iterable``, with a tqdm bar when bars are on and the loop's estimated cost ``flops``
    (multiply-adds; default: always long) exceeds LONG_FLOPS, so short inner loops stay silent."""
    if not _enabled or flops < LONG_FLOPS:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True)


#: seconds above which a timed step is logged at INFO rather than DEBUG
LONG_SECONDS = 5.0


def log_timing(logger: logging.Logger, message: str, *args) -> None:
    """Log a step's time (its last argument, seconds) at INFO when it took more than LONG_SECONDS,
    else at DEBUG."""
    logger.log(logging.INFO if args[-1] > LONG_SECONDS else logging.DEBUG, message, *args)
