"""Reading a trace CSV while it is being written (``featloc watch --follow``).

:func:`follow_csv` yields the samples of a CSV in featloc's trace format (:mod:`featloc.io.files`: a header
``t,<joints>``, blank and ``#`` lines ignored) one by one as they appear.  A last line without its newline is
held back until it is complete, so a writer that flushes mid-line is never read half-way.  With ``follow`` it
keeps polling the file after its current end (and waits for it to appear) and stops after ``idle_timeout``
seconds without a new row.  Only CSV can be followed: ROS bags and NPZ are read whole by
:func:`featloc.io.files.read_trace`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from featloc.io.files import parse_csv_header
from featloc.io.trace import TraceError

if TYPE_CHECKING:  # pragma: no cover
    from featloc.model.robot import Robot

__all__ = ["follow_csv"]


def follow_csv(path: str | Path, robot: Robot | None = None, *, follow: bool = False, idle_timeout: float = 2.0,
               poll: float = 0.005, sleep: Callable[[float], None] = time.sleep,
               clock: Callable[[], float] = time.monotonic) -> Iterator[tuple[float, np.ndarray]]:
    """Yield ``(t, q)`` per data row of the trace CSV ``path``, ``q`` in ``robot.joint_names`` order when a
    robot is given (header columns by name or ``q1..qn``, as :func:`featloc.io.files.read_trace`).

    Without ``follow`` the file is read to its end once.  With ``follow`` the reader polls every ``poll``
    seconds for more and returns after ``idle_timeout`` seconds without a new complete row (also while
    waiting for the file to appear or for its header).  Raises :class:`TraceError` naming the file and
    line for a bad header, a row of the wrong width, a value that is not a finite number, or a time that does
    not increase.
    """
    path = Path(path)
    where = str(path)
    expected = tuple(robot.joint_names) if robot is not None else None
    if not (math.isfinite(idle_timeout) and idle_timeout >= 0):
        raise TraceError(f"{where}: idle timeout must be a duration >= 0 (s), got {idle_timeout!r}")
    fh = None
    pending = b""
    line_no = 0
    header: list[str] | None = None
    idx: list[int] = []
    last_t = -math.inf
    last_new = clock()
    try:
        while True:
            if fh is None:
                try:
                    fh = open(path, "rb")  # noqa: SIM115 - kept open across polls, closed in finally
                except FileNotFoundError:
                    if not follow:
                        raise TraceError(f"{where}: file not found") from None
                except IsADirectoryError:
                    raise TraceError(f"{where}: is a directory, not a file") from None
            chunk = fh.read() if fh is not None else b""
            if chunk:
                pending += chunk
                *complete, pending = pending.split(b"\n")
                for raw in complete:
                    line_no += 1
                    text = _decode(raw, where, line_no)
                    if line_no == 1:
                        text = text.lstrip("\ufeff")  # a UTF-8 byte-order mark, as read_trace accepts
                    s = text.strip()
                    if not s or s.startswith("#"):
                        continue
                    if header is None:
                        header, idx, _ = parse_csv_header(s, line_no, TraceError, where, expected)
                        continue
                    t, q = _row(s, header, idx, where, line_no)
                    _check_increasing(t, last_t, where, line_no)
                    last_t = t
                    last_new = clock()
                    yield t, q
                continue  # read again at once: more may be there
            if not follow:
                break
            if clock() - last_new > idle_timeout:
                break
            sleep(poll)
        # the file is complete (read to its end, or idle for the timeout): a last row without its newline counts
        if pending.strip():
            line_no += 1
            s = _decode(pending, where, line_no).strip()
            if header is not None and s and not s.startswith("#"):
                t, q = _row(s, header, idx, where, line_no)
                _check_increasing(t, last_t, where, line_no)
                yield t, q
        if header is None:
            raise TraceError(f"{where}: no header line 't,<joints>'" + (
                f" within the idle timeout ({idle_timeout:g} s)" if follow else " (empty file)"))
    finally:
        if fh is not None:
            fh.close()


def _check_increasing(t: float, last: float, where: str, line_no: int) -> None:
    if not t > last:
        raise TraceError(f"{where}: line {line_no}, column 't': times must be strictly increasing: t = {t!r} "
                         f"after t = {last!r}")


def _decode(raw: bytes, where: str, line_no: int) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise TraceError(f"{where}: line {line_no}: not UTF-8 text; expected comma-separated numbers") from None


def _row(s: str, header: list[str], idx: list[int], where: str, line_no: int) -> tuple[float, np.ndarray]:
    cells = s.split(",")
    if len(cells) != len(header):
        raise TraceError(f"{where}: line {line_no}: expected {len(header)} values ({', '.join(header)}), "
                         f"got {len(cells)}")
    values = np.empty(len(cells))
    for c, cell in enumerate(cells):
        try:
            values[c] = float(cell)
        except ValueError:
            raise TraceError(f"{where}: line {line_no}, column {header[c]!r}: cannot parse {cell.strip()!r} as a "
                             "number") from None
        if not math.isfinite(values[c]):
            raise TraceError(f"{where}: line {line_no}, column {header[c]!r}: non-finite value {values[c]}")
    return float(values[0]), values[1:][idx]
