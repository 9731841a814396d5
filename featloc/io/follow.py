"""Reading a trace while it is being written (``featloc watch --follow``): a CSV, or a ROS 2 bag being recorded.

:func:`follow_csv` yields the samples of a CSV in featloc's trace format (:mod:`featloc.io.files`: a header
``t,<joints>``, blank and ``#`` lines ignored) one by one as they appear.  A last line without its newline is
held back until it is complete, so a writer that flushes mid-line is never read half-way.

:func:`follow_bag` yields the ``sensor_msgs/JointState`` messages of a ROS 2 bag as ``ros2 bag record`` writes
it: the sqlite3 storage (``.db3``: polled for rows with a larger id, read-only, a busy database is retried
at the next poll) or MCAP (``.mcap``: read record by record, a record still being written is held back;
chunks are decompressed, zstd or lz4).  A bag being recorded has no ``metadata.yaml`` yet: the path may be
the bag's folder (its storage files are read in the order of their split index, each as it appears) or a
storage file.  The recorder's own buffering decides when messages reach the file (rosbag2's cache; an MCAP
chunk is written when full), and so the latency.  Messages are mapped to the robot's joints as by
:func:`featloc.io.rosbag.read_bag`; the times are ``header.stamp`` or, when the first message's stamp is zero,
the bag's receive times, relative to the first message.

With ``follow`` both keep polling after the current end (and wait for the file to appear) and stop after
``idle_timeout`` seconds without a new sample; a bag also ends once its ``metadata.yaml`` appears (the recorder
writes it when it closes the bag) or an MCAP file's end record is read.  ROS 1 bags and NPZ files are read whole
by :func:`featloc.io.files.read_trace`.
"""

from __future__ import annotations

import math
import sqlite3
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from featloc.io.files import parse_csv_header
from featloc.io.rosbag import (
    JOINT_STATE,
    MCAP_MAGIC,
    ROS2_STORAGE_SUFFIXES,
    choose_topic,
    joint_row,
    time_order_error,
    typestore,
)
from featloc.io.trace import TraceError

if TYPE_CHECKING:  # pragma: no cover
    from featloc.model.robot import Robot

__all__ = ["follow_bag", "follow_csv", "follow_trace", "is_ros2_storage"]


def _check_idle_timeout(where: str, idle_timeout: float) -> None:
    if not (math.isfinite(idle_timeout) and idle_timeout >= 0):
        raise TraceError(f"{where}: idle timeout must be a duration >= 0 (s), got {idle_timeout!r}")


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
    _check_idle_timeout(where, idle_timeout)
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


# --------------------------------------------------------------------------------------------------------
# ROS 2 bags being recorded
# --------------------------------------------------------------------------------------------------------


def is_ros2_storage(path: str | Path) -> bool:
    """Whether ``path`` can be followed as a ROS 2 bag being recorded: a ``.db3`` / ``.mcap`` file (there or not
    yet), or a folder with ``metadata.yaml`` or with such storage files in it."""
    path = Path(path)
    if path.suffix.lower() in ROS2_STORAGE_SUFFIXES:
        return True
    return path.is_dir() and ((path / "metadata.yaml").is_file() or bool(_storage_files(path)))


def _storage_files(folder: Path) -> list[Path]:
    """The bag's storage files in the order of their split index (``name_0.db3``, ``name_1.db3``, ...)."""
    def index(p: Path) -> tuple[int, str]:
        tail = p.stem.rsplit("_", 1)[-1]
        return (int(tail) if tail.isdigit() else -1, p.name)

    return sorted((p for p in folder.iterdir() if p.suffix.lower() in ROS2_STORAGE_SUFFIXES and p.is_file()), key=index)


class _Storage:
    """One storage file of a bag being recorded: ``poll()`` returns ``(topic, receive time ns, serialized
    message)`` for every message written since the last poll; ``complete`` once the file says it is closed."""

    def __init__(self, path: Path):
        self.path = path
        self.handle = None  # the open connection or file
        self.topics: dict[int, tuple[str, str, str]] = {}  # id -> (topic, message type, serialization format)
        self.complete = False

    def poll(self, wanted: Callable[[str, str], bool]) -> list[tuple[str, int, bytes]]:
        """The new messages of the topics ``wanted(topic, message type)`` accepts (the others are skipped:
        a bag may hold camera images next to the joint states)."""
        raise NotImplementedError

    def topic_types(self) -> dict[str, tuple[str, str]]:
        """``{topic: (message type, serialization format)}`` known so far."""
        return {name: (typ, fmt) for name, typ, fmt in self.topics.values()}

    def close(self) -> None:
        if self.handle is not None:
            self.handle.close()


class _Sqlite3Storage(_Storage):
    """New rows of a ROS 2 sqlite3 bag (``topics`` and ``messages`` tables), read-only; busy or not yet
    created tables are "nothing new yet"."""

    def __init__(self, path: Path):
        super().__init__(path)
        self.last_id = 0

    def poll(self, wanted: Callable[[str, str], bool]) -> list[tuple[str, int, bytes]]:
        try:
            if self.handle is None:
                self.handle = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=0.0)
            cur = self.handle.cursor()
            for tid, name, typ, fmt in cur.execute("SELECT id, name, type, serialization_format FROM topics"):
                self.topics[int(tid)] = (str(name), str(typ), str(fmt))
            ids = [tid for tid, (name, typ, _) in self.topics.items() if wanted(name, typ)]
            if not ids:
                return []
            rows = cur.execute(f"SELECT id, topic_id, timestamp, data FROM messages WHERE id > ? AND topic_id IN "
                               f"({', '.join('?' * len(ids))}) ORDER BY id", (self.last_id, *ids)).fetchall()
        except sqlite3.OperationalError as exc:
            text = str(exc)
            if "locked" in text or "busy" in text or "no such table" in text or "unable to open" in text:
                return []  # the recorder is committing, or has not created its tables yet
            raise TraceError(f"{self.path}: cannot read the ROS 2 sqlite3 bag ({text})") from None
        except sqlite3.DatabaseError as exc:
            raise TraceError(f"{self.path}: not a ROS 2 sqlite3 bag ({exc})") from None
        out = []
        for mid, tid, stamp, data in rows:
            self.last_id = int(mid)
            name = self.topics.get(int(tid), (f"<topic id {tid}>", "", ""))[0]
            out.append((name, int(stamp), bytes(data)))
        return out


class _McapStorage(_Storage):
    """Records of an MCAP file as they are appended: schemas, channels and messages, also inside chunks; a
    record not yet written whole is held back.  The end record (DataEnd or Footer) completes the file."""

    def __init__(self, path: Path):
        super().__init__(path)
        self.buf = b""
        self.magic = False
        self.schemas: dict[int, str] = {}

    def poll(self, wanted: Callable[[str, str], bool]) -> list[tuple[str, int, bytes]]:
        if self.complete:
            return []
        if self.handle is None:
            try:
                self.handle = open(self.path, "rb")  # noqa: SIM115 - kept open across polls, closed by close()
            except FileNotFoundError:
                return []
        self.buf += self.handle.read()
        if not self.magic:
            if len(self.buf) < len(MCAP_MAGIC):
                return []
            if not self.buf.startswith(MCAP_MAGIC):
                raise TraceError(f"{self.path}: not an MCAP file (its first bytes are not the MCAP magic)")
            self.buf, self.magic = self.buf[len(MCAP_MAGIC):], True
        out: list[tuple[str, int, bytes]] = []
        pos = 0
        for op, content, end in _mcap_records(self.buf):  # a record still being written is left for later
            self._record(op, content, out, wanted)
            pos = end
            if self.complete:
                break
        self.buf = self.buf[pos:]
        return out

    def _record(self, op: int, content: bytes, out: list, wanted: Callable[[str, str], bool]) -> None:
        if op == 0x03:  # Schema: id, name, encoding, data
            sid = int.from_bytes(content[:2], "little")
            self.schemas[sid] = _mcap_string(content, 2)[0]
        elif op == 0x04:  # Channel: id, schema id, topic, message encoding, metadata
            cid, sid = int.from_bytes(content[:2], "little"), int.from_bytes(content[2:4], "little")
            topic, at = _mcap_string(content, 4)
            encoding, _ = _mcap_string(content, at)
            self.topics[cid] = (topic, self.schemas.get(sid, ""), encoding)
        elif op == 0x05:  # Message: channel id, sequence, log time, publish time, data
            cid = int.from_bytes(content[:2], "little")
            name, typ, _ = self.topics.get(cid, (f"<channel {cid}>", "", ""))
            if wanted(name, typ):
                out.append((name, int.from_bytes(content[6:14], "little"), content[22:]))
        elif op == 0x06:  # Chunk: start, end, uncompressed size, crc, compression, records
            size = int.from_bytes(content[16:24], "little")
            compression, at = _mcap_string(content, 28)
            n = int.from_bytes(content[at:at + 8], "little")
            records, used = self._decompress(content[at + 8:at + 8 + n], compression, size), 0
            for sub_op, sub, stop in _mcap_records(records):
                self._record(sub_op, sub, out, wanted)
                used = stop
            if used != len(records):  # a chunk is written whole: a record cut short in it is corruption
                raise TraceError(f"{self.path}: corrupt MCAP chunk (a record runs past its end)")
        elif op in (0x0F, 0x02):  # DataEnd, Footer: the recorder closed the file
            self.complete = True

    def _decompress(self, data: bytes, compression: str, size: int) -> bytes:
        try:
            if compression == "":
                raw = data
            elif compression == "zstd":
                try:
                    from compression import zstd  # Python >= 3.14
                except ImportError:
                    from backports import zstd  # rosbags' own dependency before that
                raw = zstd.decompress(data)
            elif compression == "lz4":
                from lz4.frame import decompress
                raw = decompress(data)
            else:
                raise TraceError(f"{self.path}: MCAP chunk compression {compression!r} is not supported "
                                 "(expected none, zstd or lz4)")
        except ImportError as exc:
            raise TraceError(f"{self.path}: cannot decompress an MCAP chunk ({compression}: {exc}); install "
                             "the reader with pip install 'featloc[ros]'") from None
        if len(raw) != size:
            raise TraceError(f"{self.path}: corrupt MCAP chunk ({len(raw)} bytes decompressed, {size} expected)")
        return raw


def _mcap_records(buf: bytes) -> Iterator[tuple[int, bytes, int]]:
    """``(opcode, content, end offset)`` of each whole record of ``buf`` (opcode, 8-byte length, content), in
    order; a record cut short at the end of ``buf`` is not yielded."""
    view, pos = memoryview(buf), 0
    while len(view) - pos >= 9:
        length = int.from_bytes(view[pos + 1:pos + 9], "little")
        if len(view) - pos - 9 < length:
            return
        yield view[pos], bytes(view[pos + 9:pos + 9 + length]), pos + 9 + length
        pos += 9 + length


def _mcap_string(buf: bytes, at: int) -> tuple[str, int]:
    n = int.from_bytes(buf[at:at + 4], "little")
    return bytes(buf[at + 4:at + 4 + n]).decode("utf-8", errors="replace"), at + 4 + n


def _open_storage(path: Path) -> _Storage:
    return _McapStorage(path) if path.suffix.lower() == ".mcap" else _Sqlite3Storage(path)


def follow_bag(path: str | Path, robot: Robot | None = None, *, topic: str | None = None, follow: bool = False,
               idle_timeout: float = 2.0, poll: float = 0.005, sleep: Callable[[float], None] = time.sleep,
               clock: Callable[[], float] = time.monotonic) -> Iterator[tuple[float, np.ndarray]]:
    """Yield ``(t, q)`` per ``sensor_msgs/JointState`` message of a ROS 2 bag, also while it is recorded (see the
    module docstring), ``q`` in ``robot.joint_names`` order when a robot is given (else the first message's
    joints).  ``topic``: the ``JointState`` topic; with none, the bag's only one when its first message
    arrives.  ``follow``, ``idle_timeout``, ``poll``: as :func:`follow_csv`.  Raises :class:`TraceError`
    naming the bag, the topic and the message, as :func:`featloc.io.rosbag.read_bag`."""
    path = Path(path)
    where = str(path)
    _check_idle_timeout(where, idle_timeout)
    store = typestore(2)
    folder = path.parent if path.suffix.lower() in ROS2_STORAGE_SUFFIXES else path
    names: tuple[str, ...] | None = tuple(robot.joint_names) if robot is not None else None
    storages: list[_Storage] = []  # opened in order; the last one is being read
    chosen: str | None = None
    count, first, last_ns, use_stamps = 0, None, None, True
    last_new = clock()

    def wanted(name: str, typ: str) -> bool:  # the chosen topic, or the candidates until one is chosen
        if chosen is not None:
            return name == chosen
        return name == topic if topic is not None else typ == JOINT_STATE

    def known_types() -> dict[str, str]:  # {topic: message type} of every storage file opened so far
        return {t: ty for st in storages for t, (ty, _) in st.topic_types().items()}

    def next_file() -> Path | None:
        if path.suffix.lower() in ROS2_STORAGE_SUFFIXES:
            return path if not storages and path.is_file() else None
        if not path.is_dir():
            return None
        opened = {s.path for s in storages}
        files = [f for f in _storage_files(path) if f not in opened]
        return files[0] if files else None

    try:
        while True:
            closed = follow and (folder / "metadata.yaml").is_file()  # seen before the poll: nothing comes after
            new = storages[-1].poll(wanted) if storages else []
            if not new:
                nxt = next_file()
                if nxt is not None:
                    if storages:  # the recorder split the bag: what is left of the last file first
                        new = storages[-1].poll(wanted)
                    storages.append(_open_storage(nxt))
                    new += storages[-1].poll(wanted)
            for name, bag_ns, raw in new:
                if chosen is None:
                    types = known_types()
                    if topic is not None and topic not in types:
                        continue  # that topic's messages may come later
                    if topic is None and types.get(name) != JOINT_STATE:
                        continue
                    chosen = choose_topic(where, types, topic)
                if name != chosen:
                    continue
                count += 1
                label = f"{where}: topic {chosen}: message {count}"
                try:
                    msg = store.deserialize_cdr(raw, JOINT_STATE)
                except Exception as exc:  # noqa: BLE001 - a corrupt or foreign payload
                    raise TraceError(f"{label}: cannot deserialize as {JOINT_STATE} ({type(exc).__name__}: "
                                     f"{exc})") from None
                names, row, stamp = joint_row(msg, names, label)
                if first is None:
                    use_stamps = stamp != 0  # publishers that never set the stamp leave it zero
                ns = stamp if use_stamps else bag_ns
                if use_stamps and stamp == 0:
                    raise TraceError(f"{label}: header.stamp is zero after non-zero stamps")
                if first is None:
                    first = ns
                elif ns <= last_ns:
                    raise time_order_error(label, "header.stamp" if use_stamps else "bag time", ns, last_ns)
                last_ns = ns
                last_new = clock()
                yield (ns - first) * 1e-9, row
            if new:
                continue  # read again at once: more may be there
            if not follow or (storages and next_file() is None and (storages[-1].complete or closed)):
                break  # read to the end once, or the recorder closed the bag and everything is read
            if clock() - last_new > idle_timeout:
                break
            sleep(poll)
        if not storages:
            raise TraceError(f"{where}: no ROS 2 bag storage file (.db3 or .mcap)" + (
                f" within the idle timeout ({idle_timeout:g} s)" if follow else ""))
        if chosen is None:
            types = known_types()
            if topic is not None and topic in types:
                choose_topic(where, types, topic)  # the topic's type is checked: a clear error if not JointState
            listing = ", ".join(sorted(t for t, ty in types.items() if ty == JOINT_STATE)) or "none"
            what = f"topic {topic!r}" if topic is not None else f"{JOINT_STATE} topic"
            raise TraceError(f"{where}: no message on a {what}" + (
                f" within the idle timeout ({idle_timeout:g} s)" if follow else "") + f"; {JOINT_STATE} topics: "
                f"{listing}")
    finally:
        for st in storages:
            st.close()


def follow_trace(path: str | Path, robot: Robot | None = None, *, topic: str | None = None, follow: bool = False,
                 idle_timeout: float = 2.0, poll: float = 0.005, sleep: Callable[[float], None] = time.sleep,
                 clock: Callable[[], float] = time.monotonic) -> Iterator[tuple[float, np.ndarray]]:
    """:func:`follow_bag` for a ROS 2 bag (:func:`is_ros2_storage`, or any folder: a recorder creates the folder
    before its storage file), else :func:`follow_csv`.  A path that does not exist yet and has no ``.csv`` suffix
    is waited for (with ``follow``, up to ``idle_timeout``): a folder is then a bag being recorded, a file a CSV
    (so ``featloc watch`` may start before ``ros2 bag record -o PATH``)."""
    path = Path(path)
    if follow and not path.exists() and path.suffix.lower() not in (".csv", *ROS2_STORAGE_SUFFIXES):
        since = clock()
        while not path.exists() and clock() - since <= idle_timeout:
            sleep(poll)
        if not path.exists():
            raise TraceError(f"{path}: did not appear within the idle timeout ({idle_timeout:g} s)")
    if path.is_dir() or is_ros2_storage(path):
        yield from follow_bag(path, robot, topic=topic, follow=follow, idle_timeout=idle_timeout, poll=poll,
                              sleep=sleep, clock=clock)
        return
    if topic is not None:
        raise TraceError(f"{path}: a topic ({topic!r}) is for ROS bags, not CSV traces")
    yield from follow_csv(path, robot, follow=follow, idle_timeout=idle_timeout, poll=poll, sleep=sleep, clock=clock)
