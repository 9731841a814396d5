"""Small helpers shared across featloc: read-only arrays, "did you mean" hints, the one-BLAS-thread setting, a map
over threads."""

from __future__ import annotations

import difflib
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

__all__ = ["ONE_BLAS_THREAD", "map_on_threads", "readonly", "suggest"]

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


def map_on_threads(fn: Callable, items: Sequence, spaces: Sequence) -> list:
    """``[fn(space, item) for item in items]`` in the order of ``items``, spread over one thread per workspace of
    ``spaces`` (item i runs on ``spaces[i % len(spaces)]``, each workspace on one thread only; one workspace: in
    the caller's thread).  Worth it where ``fn`` spends its time in code that releases the GIL (the native
    kernels); an exception of ``fn`` propagates."""
    items, spaces = list(items), list(spaces)[:max(1, len(items))]
    if not spaces:
        raise ValueError("map_on_threads needs at least one workspace")
    n = len(spaces)

    def run(t: int) -> list:
        return [fn(spaces[t], items[i]) for i in range(t, len(items), n)]

    if n == 1:
        return run(0)
    with ThreadPoolExecutor(n) as pool:
        parts = list(pool.map(run, range(n)))
    out: list = [None] * len(items)
    for t, part in enumerate(parts):
        out[t::n] = part
    return out
