"""Measured joint traces and the continuous reference trajectory ``x_r(t)`` (paper Section III).

Pipeline (paper Sec. III): joint angles sampled at discrete times (a :class:`Trace`, read from CSV or NPZ)
-> conversion to model coordinates (:meth:`featloc.model.robot.Robot.measured_to_model`, e.g. the PHANTOM Omni's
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

import io
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from featloc.io.atomic import atomic_write_text
from featloc.io.trace import (
    MIN_TRACE_SAMPLES,
    TIME_HEADERS,
    Trace,
    TraceError,
    check_finite_samples,
    check_name,
    check_sample_times,
    warn_degrees,
)
from featloc.util import suggest

if TYPE_CHECKING:  # pragma: no cover
    from featloc.model.robot import Robot

__all__ = ["is_npz", "parse_csv", "parse_csv_header", "read_trace", "write_trace"]
_GENERIC = re.compile(r"^q([1-9][0-9]*)$")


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
    raise err(f"{where}: header: unknown joint column {unknown[0]!r}{suggest(unknown[0], expected)}; "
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


def parse_csv_header(head: str, head_no: int, err: type[ValueError], where: str, expected: Sequence[str] | None
                     ) -> tuple[list[str], list[int], tuple[str, ...]]:
    """Check the header line ``head`` (line number ``head_no``) of a trace CSV.  Returns ``(header, idx,
    joint_names)``: the column names, and joint ``k`` is file column ``idx[k] + 1`` (see :func:`parse_csv`)."""
    header = [h.strip() for h in head.split(",")]
    if header[0].lower() not in TIME_HEADERS:
        raise err(f"{where}: bad header on line {head_no}: first column must be 't' (time in seconds), "
                  f"got {header[0]!r}; expected a header like 't,q1,...,qn' or 't,<joint names>'")
    names = header[1:]
    if not names:
        raise err(f"{where}: bad header on line {head_no}: no joint columns after 't'")
    for k, name in enumerate(names):
        if not name:
            raise err(f"{where}: bad header on line {head_no}: column {k + 2} has an empty name")
        if name.lower() in TIME_HEADERS:
            raise err(f"{where}: bad header on line {head_no}: more than one time column")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise err(f"{where}: bad header on line {head_no}: duplicate column(s) {', '.join(dup)}")
    idx, joint_names = _column_order(names, expected, err, where)
    return header, idx, joint_names


def parse_csv(path: Path, err: type[ValueError], where: str, expected: Sequence[str] | None,
               min_samples: int) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """Parse a ``t,<joints>`` CSV file; returns ``(t, q, joint_names)`` with ``q`` in joint order."""
    text = _read_text(path, err, where)
    lines = [(i + 1, s.strip()) for i, s in enumerate(text.splitlines())]
    lines = [(no, s) for no, s in lines if s and not s.startswith("#")]
    if not lines:
        raise err(f"{where}: empty file (only blank or comment lines)")
    head_no, head = lines[0]
    header, idx, joint_names = parse_csv_header(head, head_no, err, where, expected)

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
    check_finite_samples(arr, header, err, where, row_label)
    check_sample_times(t, err, where, row_label)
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
            check_name(n, err, where)
        dup = sorted({n for n in file_names if file_names.count(n) > 1})
        if dup:
            raise err(f"{where}: array 'joint_names': duplicate name(s) {', '.join(dup)}")
    else:
        file_names = [f"q{i}" for i in range(1, q.shape[1] + 1)]
    check_finite_samples(np.column_stack([t, q]), ["t", *file_names], err, where)
    check_sample_times(t, err, where)
    idx, joint_names = _column_order(file_names, expected, err, where)
    return t, q[:, idx], joint_names


def is_npz(path: Path) -> bool:
    """Whether ``path`` is an NPZ trace (by its suffix, or a zip archive's magic bytes)."""
    if path.suffix.lower() == ".npz":
        return True
    try:
        with open(path, "rb") as fh:
            return fh.read(4) == b"PK\x03\x04"
    except OSError:
        return False


def read_trace(path: str | Path, robot: Robot | None = None, *, topic: str | None = None) -> Trace:
    """Read a joint trace from a CSV or NPZ file (see the module docstring for the formats), or from the
    ``sensor_msgs/JointState`` messages of a ROS 1 / ROS 2 bag (:func:`featloc.io.rosbag.read_bag`; ``topic``
    chooses the topic, default: the bag's only JointState topic).

    With ``robot``, the trace must have one column per free joint (``robot.joint_names``, in any order by
    name, or ``q1..qn`` in joint order) and is returned in ``robot.joint_names`` order.  Raises
    :class:`TraceError`; warns (:class:`TraceWarning`) when the angles look like degrees.
    """
    from featloc.io import rosbag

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
    parse = _parse_npz if is_npz(path) else parse_csv
    t, q, names = parse(path, TraceError, where, expected, MIN_TRACE_SAMPLES)
    warn_degrees(q, where)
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
