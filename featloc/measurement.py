"""Measured joint traces and the continuous reference trajectory ``x_r(t)`` (paper Section III).

Pipeline (paper Sec. III): joint angles sampled at discrete times (a :class:`Trace`, read from CSV or NPZ)
-> conversion to model coordinates (:meth:`featloc.robot.Robot.measured_to_model`, e.g. the PHANTOM Omni's
absolute elbow encoder) -> optional Gaussian smoothing along time (``sigma`` in samples) -> an interpolating
spline, whose derivative supplies the joint velocities.  :class:`Reference` is the result,
``x_r(t) = (q_r(t), qdot_r(t))``, the reference of the least-squares cost (paper eq. 4).

Trace files
-----------
CSV
    A header line ``t,q1,...,qn`` (columns in joint order) or ``t,<joint names>`` (any order; reordered to
    ``robot.joint_names`` when a robot is given), then one sample per line.  Times in seconds, angles in
    radians, comma separated.  Blank lines and lines starting with ``#`` are ignored.
NPZ
    Arrays ``t`` (N,), ``q`` (N, n) and optionally ``joint_names`` (n,) of strings.

Every problem raises :class:`TraceError` naming the file and the row and/or column.  Angles that look like
degrees (``max |q| > 2 pi + 0.5``) only raise a :class:`TraceWarning`.
"""

from __future__ import annotations

import difflib
import io
import math
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.interpolate import PPoly, make_interp_spline
from scipy.ndimage import gaussian_filter1d

from ._io import atomic_write_text

if TYPE_CHECKING:  # pragma: no cover
    from .robot import Robot

__all__ = [
    "TraceError",
    "TraceWarning",
    "Trace",
    "read_trace",
    "write_trace",
    "Reference",
    "make_reference",
    "add_noise",
]

MIN_TRACE_SAMPLES = 4
DEGREES_THRESHOLD = 2.0 * math.pi + 0.5
_GENERIC = re.compile(r"^q([1-9][0-9]*)$")
_TIME_HEADERS = ("t", "time")


class TraceError(ValueError):
    """A trace file or array that cannot be used; the message names the file and the row/column."""


class TraceWarning(UserWarning):
    """Suspicious but usable trace data (e.g. angles that look like degrees)."""


# --------------------------------------------------------------------------------------------------------
# Trace
# --------------------------------------------------------------------------------------------------------


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.flags.writeable = False
    return a


def _check_name(name: object, err: type[ValueError], where: str) -> str:
    if not isinstance(name, str) or not name:
        raise err(f"{where}: joint names must be non-empty strings, got {name!r}")
    if name != name.strip() or any(c in name for c in ",\r\n\"") or name.startswith("#"):
        raise err(f"{where}: joint name {name!r} must not contain commas, quotes, line breaks or "
                  "surrounding spaces, nor start with '#'")
    if name.lower() in _TIME_HEADERS:
        raise err(f"{where}: {name!r} is reserved for the time column and cannot be a joint name")
    return name


def _check_times(t: np.ndarray, err: type[ValueError], where: str, row_label=None) -> None:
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


def _check_finite(q: np.ndarray, names: Sequence[str], err: type[ValueError], where: str,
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
            _check_name(name, TraceError, where)
        if len(names) != q.shape[1]:
            raise TraceError(f"{where}: {len(names)} joint names {names} for {q.shape[1]} columns of q")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise TraceError(f"{where}: duplicate joint name(s) {', '.join(dup)}")
        _check_times(t, TraceError, where)
        _check_finite(q, names, TraceError, where)
        object.__setattr__(self, "t", _readonly(t))
        object.__setattr__(self, "q", _readonly(q))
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


def _suggest(name: str, choices: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _column_order(names: Sequence[str], expected: Sequence[str] | None, err: type[ValueError],
                  where: str) -> tuple[list[int], tuple[str, ...]]:
    """Map file columns ``names`` to joints.

    Returns ``(idx, joint_names)``: joint ``k`` is file column ``idx[k]``.  Without ``expected`` the columns
    are kept as they are (file order and names).  With ``expected`` (the robot's free joints) the headers are
    either exactly those joint names (any order), or the generic ``q1..qn`` (any order) meaning the joints
    in order.
    """
    names = list(names)
    if expected is None:
        return list(range(len(names))), tuple(names)
    expected = tuple(expected)
    n_exp = len(expected)
    exp_txt = ", ".join(expected)
    if set(names) <= set(expected):
        missing = [n for n in expected if n not in names]
        if missing:
            raise err(f"{where}: header: expected {n_exp} joint columns (one per free joint: {exp_txt}), "
                      f"got {len(names)}; missing column(s) for joint(s) {', '.join(missing)}")
        return [names.index(n) for n in expected], expected
    generic = [_GENERIC.match(n) for n in names]
    if all(generic):
        n = len(names)
        if n != n_exp:
            raise err(f"{where}: header: expected {n_exp} joint columns (one per free joint: {exp_txt}), "
                      f"got {n} ({', '.join(names)})")
        idx_of = {int(m.group(1)): k for k, m in enumerate(generic)}
        missing = [f"q{i}" for i in range(1, n + 1) if i not in idx_of]
        if missing:
            raise err(f"{where}: header: generic joint columns must be q1..q{n}; missing column "
                      f"{missing[0]!r} (got {', '.join(names)})")
        return [idx_of[i] for i in range(1, n + 1)], expected
    unknown = [n for n in names if n not in expected]
    raise err(f"{where}: header: unknown joint column {unknown[0]!r}{_suggest(unknown[0], expected)}; "
              f"expected q1..q{n_exp} or the free joint names: {exp_txt}")


def _read_text(path: Path, err: type[ValueError], where: str) -> str:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise err(f"{where}: file not found") from None
    except IsADirectoryError:
        raise err(f"{where}: is a directory, not a file") from None
    except OSError as exc:
        raise err(f"{where}: cannot read file: {exc.strerror or exc}") from None
    if not raw.strip():
        raise err(f"{where}: empty file")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise err(f"{where}: not a UTF-8 text CSV file (byte {exc.start}); expected a header "
                  "'t,q1,...,qn' and comma-separated numbers") from None


def _parse_csv(path: Path, err: type[ValueError], where: str, expected: Sequence[str] | None,
               min_samples: int) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """Parse a ``t,<joints>`` CSV file; returns ``(t, q, joint_names)`` with ``q`` in joint order."""
    text = _read_text(path, err, where)
    lines = [(i + 1, s.strip()) for i, s in enumerate(text.splitlines())]
    lines = [(no, s) for no, s in lines if s and not s.startswith("#")]
    if not lines:
        raise err(f"{where}: empty file (only blank or comment lines)")
    head_no, head = lines[0]
    header = [h.strip() for h in head.split(",")]
    if header[0].lower() not in _TIME_HEADERS:
        raise err(f"{where}: bad header on line {head_no}: first column must be 't' (time in seconds), "
                  f"got {header[0]!r}; expected a header like 't,q1,...,qn' or 't,<joint names>'")
    names = header[1:]
    if not names:
        raise err(f"{where}: bad header on line {head_no}: no joint columns after 't'")
    for k, name in enumerate(names):
        if not name:
            raise err(f"{where}: bad header on line {head_no}: column {k + 2} has an empty name")
        if name.lower() in _TIME_HEADERS:
            raise err(f"{where}: bad header on line {head_no}: more than one time column")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise err(f"{where}: bad header on line {head_no}: duplicate column(s) {', '.join(dup)}")
    idx, joint_names = _column_order(names, expected, err, where)

    data = lines[1:]
    ncol = len(header)
    rows = []
    for r, (no, s) in enumerate(data):
        cells = s.split(",")
        if len(cells) != ncol:
            raise err(f"{where}: row {r + 1} (line {no}): expected {ncol} values ({', '.join(header)}), "
                      f"got {len(cells)}")
        rows.append(cells)
    if len(rows) < min_samples:
        raise err(f"{where}: only {len(rows)} sample(s); at least {min_samples} are needed")
    try:
        arr = np.array(rows, dtype=float)
    except ValueError:
        arr = None
    if arr is None or arr.shape != (len(rows), ncol):
        for r, cells in enumerate(rows):
            for c, cell in enumerate(cells):
                try:
                    float(cell)
                except ValueError:
                    raise err(f"{where}: row {r + 1} (line {data[r][0]}), column {header[c]!r}: cannot "
                              f"parse {cell.strip()!r} as a number") from None
        raise err(f"{where}: cannot parse the data as numbers")  # pragma: no cover - defensive

    def row_label(i: int) -> str:
        return f"row {i + 1} (line {data[i][0]})"

    t = arr[:, 0]
    q = arr[:, 1:]
    _check_finite(arr, header, err, where, row_label)
    _check_times(t, err, where, row_label)
    return t, q[:, idx], joint_names


def _parse_npz(path: Path, err: type[ValueError], where: str, expected: Sequence[str] | None,
               min_samples: int) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            missing = [k for k in ("t", "q") if k not in keys]
            if missing:
                raise err(f"{where}: NPZ file lacks array(s) {', '.join(missing)} "
                          f"(has: {', '.join(sorted(keys)) or 'none'}); expected 't' (N,) and 'q' (N, n)")
            t = np.asarray(z["t"])
            q = np.asarray(z["q"])
            names = np.asarray(z["joint_names"]) if "joint_names" in keys else None
    except FileNotFoundError:
        raise err(f"{where}: file not found") from None
    except err:
        raise
    except Exception as exc:  # noqa: BLE001 - a corrupt archive raises zipfile/zlib/struct/pickle errors
        raise err(f"{where}: cannot read NPZ file ({type(exc).__name__}: {exc})") from None
    for key, a in (("t", t), ("q", q)):
        if a.dtype.kind not in "biuf":
            raise err(f"{where}: array {key!r} must be numeric, got dtype {a.dtype}")
    t = t.astype(float)
    q = q.astype(float)
    if t.ndim != 1:
        raise err(f"{where}: array 't' must be 1-D, got shape {t.shape}")
    if q.ndim == 1:
        q = q[:, None]
    if q.ndim != 2 or q.shape[0] != t.shape[0]:
        raise err(f"{where}: array 'q' must have shape (N, n) with N = len(t) = {t.shape[0]}, got {q.shape}")
    if t.shape[0] < min_samples:
        raise err(f"{where}: only {t.shape[0]} sample(s); at least {min_samples} are needed")
    if q.shape[1] < 1:
        raise err(f"{where}: array 'q' has no joint columns")
    if names is not None:
        if names.dtype.kind != "U" or names.ndim != 1 or names.shape[0] != q.shape[1]:
            raise err(f"{where}: array 'joint_names' must be {q.shape[1]} strings (one per column of q), "
                      f"got dtype {names.dtype}, shape {names.shape}")
        file_names = [str(n) for n in names]
        for n in file_names:
            _check_name(n, err, where)
        dup = sorted({n for n in file_names if file_names.count(n) > 1})
        if dup:
            raise err(f"{where}: array 'joint_names': duplicate name(s) {', '.join(dup)}")
    else:
        file_names = [f"q{i}" for i in range(1, q.shape[1] + 1)]
    _check_finite(np.column_stack([t, q]), ["t", *file_names], err, where)
    _check_times(t, err, where)
    idx, joint_names = _column_order(file_names, expected, err, where)
    return t, q[:, idx], joint_names


def _is_npz(path: Path) -> bool:
    if path.suffix.lower() == ".npz":
        return True
    try:
        with open(path, "rb") as fh:
            return fh.read(4) == b"PK\x03\x04"
    except OSError:
        return False


def _warn_degrees(q: np.ndarray, where: str) -> None:
    m = float(np.max(np.abs(q))) if q.size else 0.0
    if m > DEGREES_THRESHOLD:
        warnings.warn(f"{where}: joint angles reach |q| = {m:.4g}, more than 2*pi + 0.5 = "
                      f"{DEGREES_THRESHOLD:.4g}: the values look like degrees, but traces must be in radians",
                      TraceWarning, stacklevel=3)


def read_trace(path: str | Path, robot: Robot | None = None, *, topic: str | None = None) -> Trace:
    """Read a joint trace from a CSV or NPZ file (see the module docstring for the formats), or from the
    ``sensor_msgs/JointState`` messages of a ROS 1 / ROS 2 bag (:func:`featloc.rosbag.read_bag`; ``topic``
    chooses the topic, default: the bag's only JointState topic).

    With ``robot``, the trace must have one column per free joint (``robot.joint_names``, in any order by
    name, or ``q1..qn`` in joint order) and is returned in ``robot.joint_names`` order.  Raises
    :class:`TraceError`; warns (:class:`TraceWarning`) when the angles look like degrees.
    """
    from . import rosbag

    path = Path(path)
    where = str(path)
    if rosbag.is_bag(path):
        return rosbag.read_bag(path, robot, topic=topic)
    if topic is not None:
        raise TraceError(f"{where}: a topic ({topic!r}) can only be given for ROS bags (a '.bag' file or a "
                         "ROS 2 bag folder with metadata.yaml), not for CSV/NPZ traces")
    expected = None
    if robot is not None:
        expected = tuple(robot.joint_names)
        if len(expected) != int(robot.nv):  # pragma: no cover - a robot invariant
            raise TraceError(f"{where}: robot {robot.name!r} has nv = {robot.nv} but {len(expected)} free "
                             f"joint names; traces need one column per velocity coordinate")
    if not path.exists():
        raise TraceError(f"{where}: file not found")
    parse = _parse_npz if _is_npz(path) else _parse_csv
    t, q, names = parse(path, TraceError, where, expected, MIN_TRACE_SAMPLES)
    _warn_degrees(q, where)
    return Trace(t, q, names, where)


def _fmt_times(t: np.ndarray) -> str:
    """``%.10g`` unless rounding would merge or reorder samples, then ``%.17g`` (exact)."""
    short = np.array([float(f"{v:.10g}") for v in t])
    return "%.10g" if np.all(np.diff(short) > 0) else "%.17g"


def write_trace(path: str | Path, trace: Trace) -> None:
    """Write ``trace`` as CSV (header ``t,<joint names>``, values ``%.10g``) atomically.

    Times are written with 17 significant digits instead when 10 would merge neighbouring samples.
    """
    if not isinstance(trace, Trace):
        raise TypeError(f"write_trace expects a Trace, got {type(trace).__name__}")
    buf = io.StringIO()
    fmt = [_fmt_times(trace.t)] + ["%.10g"] * trace.n_joints
    np.savetxt(buf, np.column_stack([trace.t, trace.q]), fmt=fmt, delimiter=",",
               header=",".join(("t", *trace.joint_names)), comments="")
    atomic_write_text(path, buf.getvalue())


def add_noise(trace: Trace, sigma: float, seed: int | None = 0) -> Trace:
    """``trace`` with i.i.d. Gaussian noise (std ``sigma`` rad) added to every joint sample.

    Deterministic for a given ``seed`` (``numpy.random.default_rng``).  ``sigma = 0`` returns an equal copy.
    """
    sigma = float(sigma)
    if not math.isfinite(sigma) or sigma < 0:
        raise ValueError(f"noise sigma must be a finite number >= 0, got {sigma}")
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, sigma, size=trace.q.shape) if sigma > 0 else 0.0
    return Trace(trace.t, trace.q + noise, trace.joint_names, trace.source)


def add_outliers(trace: Trace, fraction: float, magnitude: float, seed: int | None = 0) -> Trace:
    """``trace`` with a ``fraction`` of its samples (whole rows, all joints: a glitch or a momentary loss of
    contact hits every joint at once) offset by ``magnitude`` rad with a random sign per joint.

    Deterministic for a given ``seed``; the first and last samples are kept (they anchor the reference)."""
    fraction, magnitude = float(fraction), float(magnitude)
    if not (0.0 <= fraction < 1.0):
        raise ValueError(f"outlier fraction must be in [0, 1), got {fraction}")
    if not math.isfinite(magnitude):
        raise ValueError(f"outlier magnitude must be finite, got {magnitude}")
    rng = np.random.default_rng(seed)
    n = trace.n_samples
    rows = rng.choice(np.arange(1, n - 1), size=int(round(fraction * n)), replace=False)
    q = np.array(trace.q)
    q[rows] += magnitude * rng.choice([-1.0, 1.0], size=(rows.size, trace.n_joints))
    return Trace(trace.t, q, trace.joint_names, trace.source)


# --------------------------------------------------------------------------------------------------------
# Continuous reference
# --------------------------------------------------------------------------------------------------------


def _checked_sigma(smoothing_sigma) -> float:
    """The Gaussian filter's SD in samples: a finite number >= 0, else a ValueError saying so."""
    sigma = float(smoothing_sigma)
    if not math.isfinite(sigma) or sigma < 0:
        raise ValueError(f"smoothing_sigma must be a finite number >= 0 (samples), got {smoothing_sigma}")
    return sigma


def _ppoly_of(t: np.ndarray, y: np.ndarray, k: int) -> PPoly:
    """Interpolating spline of degree ``k`` (not-a-knot ends) through ``(t, y)``, as one PPoly over (N, m)."""
    b = make_interp_spline(t, y, k=k, axis=0)
    cols = [PPoly.from_spline((b.t, b.c[:, j], b.k)) for j in range(y.shape[1])]
    return PPoly(np.stack([p.c for p in cols], axis=-1), cols[0].x, extrapolate=False)


class Reference:
    """Continuous reference ``x_r(t) = (q_r(t), qdot_r(t))`` and its time derivative (paper Sec. III).

    ``q_r`` is an interpolating spline of degree 5 (quintic, not-a-knot ends; degree 3 when asked or for
    fewer than 6 samples) through the (converted, smoothed) samples; ``qdot_r`` is its exact derivative.
    The quintic is C4, so ``qdot_r`` and ``d qdot_r / dt`` are continuous and smooth (C3, C2), which keeps
    adaptive integrators of the cost and adjoint equations happy.  All joints (and both halves of the state)
    are one piecewise polynomial, so evaluation at thousands of points is a single vectorised call.

    Evaluating outside ``[t0, tf]`` (beyond a round-off tolerance) raises :class:`ValueError`.

    Attributes: ``t0``, ``tf``, ``n`` (joints), ``nx = 2 n``, ``joint_names``, ``samples`` (the trace the
    spline interpolates: model coordinates, after smoothing), ``weights`` (2n,) state weights: 1 for the
    measured joints (both ``q`` and ``qdot``), 0 for unmeasured ones, ``spline_degree``.

    Provenance (optional, set by :func:`make_reference`; ``None`` / 0 for a reference built directly from
    prepared samples): ``raw`` (the measured trace before conversion and smoothing, in measured coordinates),
    ``smoothing_sigma`` (the Gaussian filter's SD in samples, ``mode="nearest"``) and ``q_from_measured``
    (the linear map to model coordinates, ``q_model = q_from_measured @ q_raw``).  With them the reference is
    a known linear function of the raw samples, which :mod:`featloc.uncertainty` uses to propagate the
    measurement noise to the estimates.
    """

    __slots__ = ("_samples", "_weights", "_x", "_xdot", "_t0", "_tf", "_tol", "_k", "_raw", "_sigma_g", "_qfm")

    def __init__(self, samples: Trace, weights: Sequence[float] | None = None, *, spline_degree: int = 5,
                 raw: Trace | None = None, smoothing_sigma: float = 0.0,
                 q_from_measured: np.ndarray | None = None):
        if not isinstance(samples, Trace):
            raise TypeError(f"Reference needs a Trace, got {type(samples).__name__}")
        if spline_degree not in (3, 5):
            raise ValueError(f"spline_degree must be 3 or 5, got {spline_degree}")
        where = samples.source or "trace"
        if samples.n_samples < MIN_TRACE_SAMPLES:
            raise TraceError(f"{where}: only {samples.n_samples} sample(s); a reference needs at least "
                             f"{MIN_TRACE_SAMPLES}")
        n = samples.n_joints
        w = np.ones(2 * n) if weights is None else np.array(weights, dtype=float)
        if w.shape != (2 * n,) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError(f"weights must be {2 * n} finite numbers >= 0, got {w!r}")
        w.flags.writeable = False
        k = spline_degree if samples.n_samples > spline_degree else 3
        p = _ppoly_of(np.asarray(samples.t), np.asarray(samples.q), k)
        d = p.derivative()
        dd = d.derivative()
        pad = np.zeros((1, *d.c.shape[1:]))
        x = PPoly(np.concatenate([p.c, np.concatenate([pad, d.c])], axis=-1), p.x, extrapolate=False)
        pad2 = np.zeros((1, *dd.c.shape[1:]))
        xdot = PPoly(np.concatenate([d.c, np.concatenate([pad2, dd.c])], axis=-1), d.x, extrapolate=False)
        self._samples = samples
        self._weights = w
        self._x = x
        self._xdot = xdot
        self._t0 = samples.t0
        self._tf = samples.tf
        self._tol = 1e-9 * max(1.0, abs(self._t0), abs(self._tf))
        if raw is not None:
            if not isinstance(raw, Trace):
                raise TypeError(f"raw must be a Trace, got {type(raw).__name__}")
            if raw.q.shape != samples.q.shape or not np.array_equal(raw.t, samples.t):
                raise ValueError(f"raw trace {raw.q.shape} must have the samples' shape {samples.q.shape} and times")
        qfm = None
        if q_from_measured is not None:
            qfm = np.array(q_from_measured, dtype=float)
            if qfm.shape != (n, n) or not np.all(np.isfinite(qfm)):
                raise ValueError(f"q_from_measured must be a finite ({n}, {n}) matrix, got shape {qfm.shape}")
            qfm.flags.writeable = False
        self._raw = raw
        self._sigma_g = _checked_sigma(smoothing_sigma)
        self._qfm = qfm
        self._k = k

    def __setattr__(self, name, value):
        if hasattr(self, "_k"):
            raise AttributeError("Reference is immutable")
        object.__setattr__(self, name, value)

    # -- properties ------------------------------------------------------------------------------------
    @property
    def t0(self) -> float:
        return self._t0

    @property
    def tf(self) -> float:
        return self._tf

    @property
    def n(self) -> int:
        return self._samples.n_joints

    @property
    def nx(self) -> int:
        return 2 * self._samples.n_joints

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._samples.joint_names

    @property
    def samples(self) -> Trace:
        return self._samples

    @property
    def weights(self) -> np.ndarray:
        return self._weights

    @property
    def spline_degree(self) -> int:
        return self._k

    @property
    def raw(self) -> Trace | None:
        """The measured trace the reference was built from (measured coordinates, unsmoothed), if known."""
        return self._raw

    @property
    def smoothing_sigma(self) -> float:
        """SD (samples) of the Gaussian filter applied to the converted samples (0: none)."""
        return self._sigma_g

    @property
    def q_from_measured(self) -> np.ndarray:
        """``(n, n)`` map from measured to model coordinates (identity when none was given)."""
        return np.eye(self.n) if self._qfm is None else self._qfm

    # -- evaluation ------------------------------------------------------------------------------------
    def _clip(self, t):
        ta = np.asarray(t, dtype=float)
        lo, hi = self._t0 - self._tol, self._tf + self._tol
        if ta.ndim == 0:
            tv = float(ta)
            if not (lo <= tv <= hi):
                raise ValueError(f"reference evaluated at t = {tv!r}, outside its range "
                                 f"[{self._t0!r}, {self._tf!r}]")
            return min(max(tv, self._t0), self._tf)
        if ta.size and not (np.all(ta >= lo) and np.all(ta <= hi)):
            bad = ta[(ta < lo) | (ta > hi) | np.isnan(ta)].ravel()
            raise ValueError(f"reference evaluated at t = {bad[0]!r}, outside its range "
                             f"[{self._t0!r}, {self._tf!r}]")
        return np.clip(ta, self._t0, self._tf)

    def __call__(self, t) -> np.ndarray:
        """``x_r(t) = (q_r, qdot_r)``: (2n,) for scalar ``t``, (..., 2n) for an array."""
        return self._x(self._clip(t))

    def dot(self, t) -> np.ndarray:
        """``d x_r / dt = (qdot_r, qddot_r)``, same shapes as :meth:`__call__`."""
        return self._xdot(self._clip(t))

    def q(self, t) -> np.ndarray:
        return self(t)[..., : self.n]

    def qdot(self, t) -> np.ndarray:
        return self(t)[..., self.n:]

    def __repr__(self) -> str:
        return (f"Reference(n={self.n}, t=[{self.t0:g}, {self.tf:g}], samples={self._samples.n_samples}, "
                f"degree={self._k}, weights={self._weights.tolist()})")


def _align_to_robot(trace: Trace, robot: Robot) -> Trace:
    names = tuple(robot.joint_names)
    where = trace.source or "trace"
    if trace.n_joints != len(names):
        raise TraceError(f"{where}: {trace.n_joints} joint column(s) {', '.join(trace.joint_names)}, but "
                         f"robot {robot.name!r} has {len(names)} free joints: {', '.join(names)}")
    if trace.joint_names == names:
        return trace
    if set(trace.joint_names) == set(names):
        return trace.reordered(names)
    generic = tuple(f"q{i}" for i in range(1, len(names) + 1))
    if trace.joint_names == generic:
        return Trace(trace.t, trace.q, names, trace.source)
    unknown = [n for n in trace.joint_names if n not in names]
    raise TraceError(f"{where}: joint column {unknown[0]!r} is not a free joint of robot {robot.name!r} "
                     f"({', '.join(names)}){_suggest(unknown[0], names)}")


def make_reference(trace: Trace, robot: Robot | None = None, *, smoothing_sigma: float = 0.0,
                   measured_joints: Sequence[str] = (), spline_degree: int = 5,
                   velocity_weight: float = 1.0) -> Reference:
    """Build the continuous reference from a measured trace (paper Sec. III).

    1. With ``robot``: align the columns to ``robot.joint_names`` and convert the measured angles to model
       coordinates with ``robot.measured_to_model``.
    2. ``smoothing_sigma > 0``: Gaussian filter along time, ``sigma`` in samples
       (``scipy.ndimage.gaussian_filter1d``, ``mode="nearest"``); the paper uses 5.
    3. Interpolating spline of degree ``spline_degree`` (5 or 3) through the result; see :class:`Reference`.

    ``measured_joints`` (names) selects the joints whose ``q`` and ``qdot`` enter the cost (weight 1 on ``q``,
    ``velocity_weight`` on ``qdot``); the others get weight 0.  Empty means all joints are measured.
    ``velocity_weight`` 1 is the paper's ``Q = I``.  The reference's ``qdot`` is not measured but the spline's
    derivative, and across an impulse its error is of the size of the jump (the position's is ``dt`` times
    that): on the clean Section III trace it alone put tau_2 0.19 ms early, 0.04 ms with weight 0.
    """
    if not isinstance(trace, Trace):
        raise TypeError(f"make_reference expects a Trace, got {type(trace).__name__}")
    sigma = _checked_sigma(smoothing_sigma)
    qfm = None
    if robot is not None:
        trace = _align_to_robot(trace, robot)
        q = np.asarray(robot.measured_to_model(np.array(trace.q)), dtype=float).reshape(trace.q.shape)
        qfm = np.asarray(robot.q_from_measured, dtype=float)
    else:
        q = np.array(trace.q)
    if sigma > 0:
        q = gaussian_filter1d(q, sigma, axis=0, mode="nearest")
    samples = Trace(trace.t, q, trace.joint_names, trace.source)

    names = samples.joint_names
    if isinstance(measured_joints, str):
        measured_joints = (measured_joints,)
    measured = tuple(measured_joints)
    for name in measured:
        if name not in names:
            raise ValueError(f"measured joint {name!r} is not a joint of the trace/robot "
                             f"({', '.join(names)}){_suggest(str(name), names)}")
    if measured:
        m = np.array([1.0 if n in measured else 0.0 for n in names])
    else:
        m = np.ones(len(names))
    vw = float(velocity_weight)
    if not math.isfinite(vw) or vw < 0:
        raise ValueError(f"velocity_weight must be a finite number >= 0, got {velocity_weight}")
    return Reference(samples, np.concatenate([m, vw * m]), spline_degree=spline_degree, raw=trace,
                     smoothing_sigma=sigma, q_from_measured=qfm)


def scenario_reference(scenario, trace: Trace) -> Reference:
    """:func:`make_reference` with the scenario's robot and ``[measurement]`` settings."""
    ms = scenario.measurement
    return make_reference(trace, scenario.robot, smoothing_sigma=ms.smoothing_sigma,
                          measured_joints=ms.measured_joints, velocity_weight=ms.velocity_weight)
