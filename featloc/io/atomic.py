"""Atomic file writes.

Every writer creates the parent folder, writes to a temporary file *in the same folder* (so that the final
:func:`os.replace` is an atomic rename on the same file system), flushes and fsyncs it, then renames it over
the destination.  On any error the temporary file is removed and the destination is left untouched: readers
never see a partially written file.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np

__all__ = ["atomic_write_text", "atomic_write_bytes", "atomic_savez"]


def _atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        # mkstemp creates the file 0600; give it the permissions a plain open() would have given.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_name, 0o666 & ~umask)
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    data = bytes(data)
    return _atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (``\\n`` line endings kept as given); returns the path."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_savez(path: str | os.PathLike, **arrays) -> Path:
    """``numpy.savez_compressed`` to ``path`` atomically; returns the path.

    Unlike :func:`numpy.savez`, no ``.npz`` suffix is appended: the file is written exactly at ``path``.
    The archive is built in memory first, so an array that fails to serialise leaves no file behind.
    """
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def to_json(obj) -> str:
    """JSON text (indent 2) of results holding numpy arrays and scalars or paths."""
    import json
    from pathlib import PurePath

    import numpy as np

    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, PurePath):
            return str(o)
        raise TypeError(type(o).__name__)

    return json.dumps(obj, indent=2, default=default)
