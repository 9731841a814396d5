"""Small helpers shared across featloc: read-only arrays, "did you mean" hints, the one-BLAS-thread setting."""

from __future__ import annotations

import difflib
from collections.abc import Iterable

import numpy as np

__all__ = ["ONE_BLAS_THREAD", "readonly", "suggest"]

# one BLAS thread: the featloc command sets it for itself (featloc/__init__.py), featloc.batch for its workers
ONE_BLAS_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def readonly(a) -> np.ndarray:
    """A float copy of ``a`` that cannot be written to (descriptions are immutable)."""
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


def suggest(name: str, choices: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest of ``choices``, or an empty string."""
    close = difflib.get_close_matches(name, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""
