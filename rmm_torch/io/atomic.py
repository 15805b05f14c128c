"""Files and folders written atomically (everything or nothing), and npz archives read with one clear error."""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Dict

import numpy as np

from ..errors import DataError


@contextlib.contextmanager
def atomic_directory(target):
    """Yield a temporary folder beside ``target``; on success it replaces ``target``.

    On any exception the temporary folder is removed and ``target`` is left as it was.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if target.exists():
        old = target.parent / f".{target.name}.{os.getpid()}.old"
        os.replace(target, old)
    os.replace(tmp, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def atomic_write(path):
    """Yield a binary file open on a temporary file beside ``path``; on success it replaces ``path``
    (a killed or failed write leaves the previous file intact). Writers stream into it, so a large
    array is never held twice in memory as it would be in an in-memory buffer and its bytes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
        # mkstemp makes the file 0600: give it the mode any other new file gets (0666 less the umask)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    """Write a file via a temporary file and rename."""
    with atomic_write(path) as fh:
        fh.write(data)


def read_npz(path, what: str) -> Dict[str, np.ndarray]:
    """Every array of the .npz archive at ``path`` (no pickles); a missing or unreadable file is a
    :class:`DataError` naming it as ``what`` (e.g. "model file")."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: {what} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as exc:
        raise DataError(f"{path}: not a readable {what} ({exc})") from None
