"""The joint trace: a validated, read-only sample table (times, angles, joint names).

Every problem raises :class:`TraceError` naming the source and the row and/or column.  Angles that look like
degrees (``max |q| > 2 pi + 0.5``) only raise a :class:`TraceWarning`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from featloc.util import readonly

if TYPE_CHECKING:  # pragma: no cover
    pass

MIN_TRACE_SAMPLES = 4
DEGREES_THRESHOLD = 2.0 * math.pi + 0.5
TIME_HEADERS = ("t", "time")  # accepted names of the time column


class TraceError(ValueError):
    """A trace file or array that cannot be used; the message names the file and the row/column."""


class TraceWarning(UserWarning):
    """Suspicious but usable trace data (e.g. angles that look like degrees)."""


# --------------------------------------------------------------------------------------------------------
# Trace
# --------------------------------------------------------------------------------------------------------


def check_name(name: object, err: type[ValueError], where: str) -> str:
    if not isinstance(name, str) or not name:
        raise err(f"{where}: joint names must be non-empty strings, got {name!r}")
    if name != name.strip() or any(c in name for c in ",\r\n\"") or name.startswith("#"):
        raise err(f"{where}: joint name {name!r} must not contain commas, quotes, line breaks or "
                  "surrounding spaces, nor start with '#'")
    if name.lower() in TIME_HEADERS:
        raise err(f"{where}: {name!r} is reserved for the time column and cannot be a joint name")
    return name


def check_sample_times(t: np.ndarray, err: type[ValueError], where: str, row_label=None) -> None:
    """Strictly increasing, finite times; ``row_label(i)`` names data row ``i`` (0-based)."""
    label = row_label or (lambda i: f"row {i + 1}")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        i = int(bad[0])
        raise err(f"{where}: {label(i)}, column 't': non-finite time {float(t[i])}")
    d = np.diff(t)
    bad = np.flatnonzero(~(d > 0))
    if bad.size:
        i = int(bad[0]) + 1
        kind = "duplicate time" if d[i - 1] == 0 else "time goes backwards"
        raise err(f"{where}: {label(i)}, column 't': {kind}: t = {float(t[i])!r} after "
                  f"t = {float(t[i - 1])!r} (times must be strictly increasing)")


def check_finite_samples(q: np.ndarray, names: Sequence[str], err: type[ValueError], where: str,
                  row_label=None) -> None:
    label = row_label or (lambda i: f"row {i + 1}")
    bad = np.argwhere(~np.isfinite(q))
    if bad.size:
        i, j = (int(v) for v in bad[0])
        raise err(f"{where}: {label(i)}, column {names[j]!r}: non-finite value {float(q[i, j])}")


@dataclass(frozen=True, eq=False)
class Trace:
    """Sampled joint angles: ``t`` (N,) in seconds, ``q`` (N, n) in radians, one column per joint.

    The arrays are copied and made read-only.  ``source`` is the file the trace came from (for messages).
    Construction checks shapes, finiteness and strictly increasing times (raising :class:`TraceError`).
    """

    t: np.ndarray
    q: np.ndarray
    joint_names: tuple[str, ...]
    source: str | None = None

    def __post_init__(self):
        where = self.source or "trace"
        try:
            t = np.asarray(self.t, dtype=float)
            q = np.asarray(self.q, dtype=float)
        except (TypeError, ValueError) as exc:
            raise TraceError(f"{where}: t and q must be numeric arrays ({exc})") from None
        if t.ndim != 1:
            raise TraceError(f"{where}: t must be a 1-D array, got shape {t.shape}")
        if q.ndim == 1:
            q = q[:, None]
        if q.ndim != 2 or q.shape[0] != t.shape[0]:
            raise TraceError(f"{where}: q must have shape (N, n) with N = len(t) = {t.shape[0]}, "
                             f"got {q.shape}")
        if t.shape[0] < 1 or q.shape[1] < 1:
            raise TraceError(f"{where}: a trace needs at least one sample and one joint, got q {q.shape}")
        if isinstance(self.joint_names, str):
            raise TraceError(f"{where}: joint_names must be a sequence of names, not a string")
        names = tuple(self.joint_names)
        for name in names:
            check_name(name, TraceError, where)
        if len(names) != q.shape[1]:
            raise TraceError(f"{where}: {len(names)} joint names {names} for {q.shape[1]} columns of q")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise TraceError(f"{where}: duplicate joint name(s) {', '.join(dup)}")
        check_sample_times(t, TraceError, where)
        check_finite_samples(q, names, TraceError, where)
        object.__setattr__(self, "t", readonly(t))
        object.__setattr__(self, "q", readonly(q))
        object.__setattr__(self, "joint_names", names)
        object.__setattr__(self, "source", None if self.source is None else str(self.source))

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.q.shape[1])

    @property
    def t0(self) -> float:
        return float(self.t[0])

    @property
    def tf(self) -> float:
        return float(self.t[-1])

    @property
    def dt(self) -> float:
        """Median sampling interval (s); ``nan`` for a single sample."""
        return float(np.median(np.diff(self.t))) if self.n_samples > 1 else float("nan")

    def reordered(self, joint_names: Sequence[str]) -> Trace:
        """The same trace with its columns in the order ``joint_names`` (a permutation of its names)."""
        names = tuple(joint_names)
        if names == self.joint_names:
            return self
        if sorted(names) != sorted(self.joint_names):
            raise TraceError(f"{self.source or 'trace'}: cannot reorder joints {self.joint_names} "
                             f"to {names}")
        idx = [self.joint_names.index(n) for n in names]
        return Trace(self.t, self.q[:, idx], names, self.source)

    def __repr__(self) -> str:
        return (f"Trace(n_samples={self.n_samples}, joints={self.joint_names}, t=[{self.t0:g}, {self.tf:g}], "
                f"source={self.source!r})")


# --------------------------------------------------------------------------------------------------------
# Column interpretation shared by trace and desired-trajectory CSV files
# --------------------------------------------------------------------------------------------------------


def warn_degrees(q: np.ndarray, where: str) -> None:
    m = float(np.max(np.abs(q))) if q.size else 0.0
    if m > DEGREES_THRESHOLD:
        warnings.warn(f"{where}: joint angles reach |q| = {m:.4g}, more than 2*pi + 0.5 = "
                      f"{DEGREES_THRESHOLD:.4g}: the values look like degrees, but traces must be in radians",
                      TraceWarning, stacklevel=3)
