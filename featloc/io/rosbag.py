"""Joint traces from ROS 1 and ROS 2 bags (``sensor_msgs/JointState``), read with the ``rosbags`` package.

``featloc.io.files.read_trace`` dispatches here for bag paths (see :func:`is_bag`): a ROS 1 ``.bag`` file,
or a ROS 2 bag (its folder with ``metadata.yaml``, or a ``.db3`` / ``.mcap`` file inside such a folder).
Install the reader with ``pip install 'featloc[ros]'``.  See ``docs/rosbag.md``.

* ``topic``: the ``JointState`` topic to read; optional when the bag has exactly one ``JointState`` topic.
* Every message is mapped by joint *name*: the names may come in any order and may change order from one
  message to the next; joints the robot does not have are ignored; a message that lacks one of the robot's
  free joints is an error naming them.  Without a robot the joints of the first message (in its order) are
  used and every later message must contain them.
* Times are ``header.stamp``, or the bag's receive time when every stamp is zero (never set by the
  publisher); both in seconds relative to the first message.  Times must be strictly increasing
  (duplicates are an error).
* Only ``position`` is used (radians for revolute joints); velocities and efforts are ignored.

Every problem raises :class:`featloc.io.files.TraceError` naming the bag, the topic and the message.

:class:`Ros2BagRecorder` (and :func:`record_trace`) write a ROS 2 bag (sqlite3 or MCAP) the way a recorder does,
message by message, for testing a live pipeline (:func:`featloc.io.follow.follow_bag` reads a bag while it is recorded).
"""

from __future__ import annotations

import functools
import sqlite3
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from featloc.io.atomic import atomic_write_text
from featloc.io.trace import MIN_TRACE_SAMPLES, Trace, TraceError, warn_degrees
from featloc.util import suggest

if TYPE_CHECKING:  # pragma: no cover
    from featloc.model.robot import Robot

__all__ = ["JOINT_STATE", "MCAP_MAGIC", "ROS2_STORAGE_SUFFIXES", "Ros2BagRecorder", "bag_topics", "choose_topic",
           "is_bag", "joint_row", "read_bag", "record_trace", "time_order_error", "typestore"]

JOINT_STATE = "sensor_msgs/msg/JointState"
MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The first (and last) bytes of an MCAP file."""
ROS2_STORAGE_SUFFIXES = (".db3", ".mcap")
"""The suffixes of a ROS 2 bag's storage files (sqlite3, MCAP)."""


def _bag_root(path: Path) -> tuple[Path, int] | None:
    """``(path to give rosbags, ROS version)`` for a bag path, ``None`` for anything else."""
    if path.suffix.lower() == ".bag" and not path.is_dir():
        return path, 1
    if path.is_dir() and (path / "metadata.yaml").is_file():
        return path, 2
    if path.suffix.lower() in ROS2_STORAGE_SUFFIXES and (path.parent / "metadata.yaml").is_file():
        return path.parent, 2
    return None


def is_bag(path: str | Path) -> bool:
    """Whether ``path`` names a ROS 1 bag (``*.bag``) or a ROS 2 bag (folder with ``metadata.yaml``, or a
    ``.db3`` / ``.mcap`` file in one)."""
    return _bag_root(Path(path)) is not None


def _anyreader():
    try:
        from rosbags.highlevel import AnyReader
    except ImportError as exc:
        raise TraceError(f"reading ROS bags needs the 'rosbags' package ({exc}); install it with "
                         "pip install 'featloc[ros]'") from None
    return AnyReader


@functools.cache
def typestore(version: int):
    """rosbags' message types of ROS 1 (Noetic) or ROS 2 (Humble): what (de)serializes ``JointState``; built
    once per process (it takes tenths of a second)."""
    _anyreader()  # the same clear error when rosbags is missing
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if version == 1 else Stores.ROS2_HUMBLE)


def _open(path: Path, where: str):
    root = _bag_root(path)
    if root is None:
        if not path.exists():
            raise TraceError(f"{where}: file not found")
        raise TraceError(f"{where}: not a ROS bag (expected a ROS 1 '.bag' file or a ROS 2 bag folder with "
                         "metadata.yaml)")
    AnyReader = _anyreader()
    store = typestore(root[1])
    try:
        return AnyReader([root[0]], default_typestore=store)
    except FileNotFoundError:
        raise TraceError(f"{where}: file not found") from None
    except Exception as exc:  # noqa: BLE001 - rosbags raises its own error types for corrupt bags
        raise TraceError(f"{where}: cannot read ROS bag ({type(exc).__name__}: {exc})") from None


def bag_topics(path: str | Path) -> dict[str, str]:
    """``{topic: message type}`` of a bag."""
    path = Path(path)
    reader = _open(path, str(path))
    try:
        with reader:
            return {c.topic: c.msgtype for c in reader.connections}
    except TraceError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise TraceError(f"{path}: cannot read ROS bag ({type(exc).__name__}: {exc})") from None


def choose_topic(where: str, topics: dict[str, str], topic: str | None) -> str:
    """The ``JointState`` topic to read among ``topics`` (``{topic: message type}``): ``topic``, checked, or the
    only ``JointState`` one; a :class:`TraceError` (naming ``where``) lists the candidates otherwise."""
    joint_topics = sorted(t for t, ty in topics.items() if ty == JOINT_STATE)
    listing = ", ".join(joint_topics) or "none"
    if topic is None:
        if len(joint_topics) == 1:
            return joint_topics[0]
        if not joint_topics:
            raise TraceError(f"{where}: no {JOINT_STATE} topic in the bag (topics: "
                             f"{', '.join(f'{t} ({ty})' for t, ty in sorted(topics.items())) or 'none'})")
        raise TraceError(f"{where}: {len(joint_topics)} {JOINT_STATE} topics ({listing}); choose one with "
                         "--topic (topic=...)")
    if topic not in topics:
        raise TraceError(f"{where}: topic {topic!r} is not in the bag{suggest(topic, list(topics))}; "
                         f"{JOINT_STATE} topics: {listing}")
    if topics[topic] != JOINT_STATE:
        raise TraceError(f"{where}: topic {topic!r} has type {topics[topic]}, expected {JOINT_STATE} "
                         f"({JOINT_STATE} topics: {listing})")
    return topic


def joint_row(msg, names: Sequence[str] | None, label: str) -> tuple[tuple[str, ...], np.ndarray, int]:
    """``(names, positions in that order, header stamp in ns)`` of one deserialized ``JointState`` message.
    ``names`` (the robot's joints, or those of an earlier message) may be ``None``: then this message's own
    joints, in its order.  Raises :class:`TraceError` starting with ``label`` for an empty, inconsistent or
    incomplete message or a non-finite position."""
    msg_names = [str(n) for n in msg.name]
    pos = np.asarray(msg.position, dtype=float).ravel()
    if len(pos) != len(msg_names):
        raise TraceError(f"{label}: {len(msg_names)} joint names but {len(pos)} positions")
    dup = sorted({n for n in msg_names if msg_names.count(n) > 1})
    if dup:
        raise TraceError(f"{label}: duplicate joint name(s) {', '.join(dup)}")
    if names is None:
        if not msg_names:
            raise TraceError(f"{label}: no joints (empty name list)")
        names = tuple(msg_names)
    index = {n: k for k, n in enumerate(msg_names)}
    missing = [n for n in names if n not in index]
    if missing:
        got = ", ".join(msg_names) or "none"
        raise TraceError(f"{label}: missing joint(s) {', '.join(missing)} (message has: {got}; "
                         f"needed: {', '.join(names)})")
    row = pos[[index[n] for n in names]]
    bad = np.flatnonzero(~np.isfinite(row))
    if bad.size:
        j = int(bad[0])
        raise TraceError(f"{label}: joint {names[j]!r}: non-finite position {float(row[j])}")
    stamp = msg.header.stamp
    return tuple(names), row, int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def time_order_error(label: str, source: str, ns: int, last_ns: int) -> TraceError:
    """The error for a message whose time ``ns`` does not come after the previous one's ``last_ns`` (both in ns,
    from ``source``: ``"header.stamp"`` or ``"bag time"``); ``label`` names the bag, topic and message."""
    kind = "duplicate time" if ns == last_ns else "time goes backwards"
    return TraceError(f"{label}: {kind}: {source} {ns * 1e-9:.9f} s after {last_ns * 1e-9:.9f} s (times must be "
                      "strictly increasing)")


def _collect(reader, where: str, topic: str, expected: Sequence[str] | None):
    conns = [c for c in reader.connections if c.topic == topic]
    names: tuple[str, ...] | None = tuple(expected) if expected is not None else None
    stamps: list[int] = []
    bag_times: list[int] = []
    rows: list[np.ndarray] = []
    for i, (conn, timestamp, raw) in enumerate(reader.messages(connections=conns)):
        label = f"{where}: topic {topic}: message {i + 1}"
        try:
            msg = reader.deserialize(raw, conn.msgtype)
        except Exception as exc:  # noqa: BLE001
            raise TraceError(f"{label}: cannot deserialize ({type(exc).__name__}: {exc})") from None
        names, row, stamp = joint_row(msg, names, label)
        stamps.append(stamp)
        bag_times.append(int(timestamp))
        rows.append(row)
    return names, stamps, bag_times, rows


def read_bag(path: str | Path, robot: Robot | None = None, *, topic: str | None = None) -> Trace:
    """Read a joint trace from the ``sensor_msgs/JointState`` messages of a ROS 1 or ROS 2 bag.

    With ``robot`` the trace has one column per free joint in ``robot.joint_names`` order (extra joints in
    the messages are ignored).  ``topic`` defaults to the bag's only ``JointState`` topic.  Raises
    :class:`TraceError`; warns (:class:`featloc.io.files.TraceWarning`) when the angles look like degrees.
    """
    path = Path(path)
    where = str(path)
    expected = tuple(robot.joint_names) if robot is not None else None
    reader = _open(path, where)
    try:
        with reader:
            topics = {c.topic: c.msgtype for c in reader.connections}
            topic = choose_topic(where, topics, topic)
            names, stamps, bag_times, rows = _collect(reader, where, topic, expected)
    except TraceError:
        raise
    except Exception as exc:  # noqa: BLE001 - corrupt bags raise rosbags/sqlite/struct errors
        raise TraceError(f"{where}: cannot read ROS bag ({type(exc).__name__}: {exc})") from None
    here = f"{where}: topic {topic}"
    if len(rows) < MIN_TRACE_SAMPLES:
        raise TraceError(f"{here}: only {len(rows)} message(s); at least {MIN_TRACE_SAMPLES} are needed")
    use_stamps = any(s != 0 for s in stamps)  # publishers that never set the stamp leave it zero
    ns = np.array(stamps if use_stamps else bag_times, dtype=np.int64)
    source = "header.stamp" if use_stamps else "bag time"
    d = np.diff(ns)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise time_order_error(f"{here}: message {i + 1}", source, int(ns[i]), int(ns[i - 1]))
    t = (ns - ns[0]).astype(float) * 1e-9
    q = np.vstack(rows)
    warn_degrees(q, here)
    return Trace(t, q, names, where)


# --------------------------------------------------------------------------------------------------------
# Writing a ROS 2 bag as a recorder does (for testing a live pipeline: featloc watch --follow)
# --------------------------------------------------------------------------------------------------------

_SQLITE_SCHEMA = """
CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
                    serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL,
                      data BLOB NOT NULL);
CREATE INDEX timestamp_idx ON messages (timestamp ASC);
"""

_METADATA = """rosbag2_bagfile_information:
  version: 5
  storage_identifier: {storage}
  relative_file_paths: [{files}]
  duration: {{nanoseconds: {duration}}}
  starting_time: {{nanoseconds_since_epoch: {start}}}
  message_count: {count}
  topics_with_message_count:
  - message_count: {count}
    topic_metadata: {{name: '{topic}', type: {type}, serialization_format: cdr, offered_qos_profiles: ''}}
  compression_format: ''
  compression_mode: ''
"""


class _Sqlite3File:
    """One sqlite3 storage file being recorded: every message committed at once."""

    suffix = ".db3"

    def __init__(self, path: Path, topic: str, msgdef: str):  # msgdef: Humble's schema keeps none
        self.conn = sqlite3.connect(path)
        # rosbag2's default sqlite3 settings: no fsync per commit (with one, a commit took 1.8 ms here and a
        # 1 kHz recording fell behind real time)
        self.conn.executescript("PRAGMA journal_mode=MEMORY; PRAGMA synchronous=OFF;" + _SQLITE_SCHEMA)
        self.conn.execute("INSERT INTO topics VALUES (1, ?, ?, 'cdr', '')", (topic, JOINT_STATE))
        self.conn.commit()

    def write(self, ns: int, data: bytes) -> None:
        self.conn.execute("INSERT INTO messages (topic_id, timestamp, data) VALUES (1, ?, ?)", (ns, data))
        self.conn.commit()

    def close(self) -> None:
        self.conn.close()


def _mcap_record(op: int, *fields: bytes) -> bytes:
    content = b"".join(fields)
    return bytes([op]) + len(content).to_bytes(8, "little") + content


def _mcap_str(text: str) -> bytes:
    raw = text.encode()
    return len(raw).to_bytes(4, "little") + raw


class _McapFile:
    """One MCAP storage file being recorded, unchunked (as rosbag2's MCAP plugin with ``noChunking: true``): the
    header, schema and channel first, then each message as its own record, flushed; the data end and footer at
    close (no summary section: readers scan the data)."""

    suffix = ".mcap"

    def __init__(self, path: Path, topic: str, msgdef: str):
        self.fh = open(path, "wb")  # noqa: SIM115 - kept open while recording, closed by close()
        self.seq = 0
        self.fh.write(MCAP_MAGIC + _mcap_record(0x01, _mcap_str("ros2"), _mcap_str("featloc"))
                      + _mcap_record(0x03, (1).to_bytes(2, "little"), _mcap_str(JOINT_STATE), _mcap_str("ros2msg"),
                                     _mcap_str(msgdef))
                      + _mcap_record(0x04, (1).to_bytes(2, "little"), (1).to_bytes(2, "little"), _mcap_str(topic),
                                     _mcap_str("cdr"), (0).to_bytes(4, "little")))
        self.fh.flush()

    def write(self, ns: int, data: bytes) -> None:
        self.fh.write(_mcap_record(0x05, (1).to_bytes(2, "little"), self.seq.to_bytes(4, "little"),
                                   ns.to_bytes(8, "little"), ns.to_bytes(8, "little"), data))
        self.fh.flush()
        self.seq += 1

    def close(self) -> None:
        # DataEnd (no data CRC), Footer (no summary: offsets and CRC zero), closing magic
        self.fh.write(_mcap_record(0x0F, (0).to_bytes(4, "little")) + _mcap_record(0x02, bytes(20)) + MCAP_MAGIC)
        self.fh.close()


_STORAGE_WRITERS = {"sqlite3": _Sqlite3File, "mcap": _McapFile}


class Ros2BagRecorder:
    """Writes ``sensor_msgs/JointState`` messages to a ROS 2 bag the way ``ros2 bag record`` does while recording:
    the folder and its storage file at once (``storage``: ``"sqlite3"``, each :meth:`write` committed so that a
    reader sees it, as with ``--max-cache-size 0``; or ``"mcap"``, each message a record flushed at once, as with
    the MCAP plugin's ``noChunking: true``), :meth:`split` to go on in the next storage file, and
    ``metadata.yaml`` only at :meth:`close`.  Stamps are ``start_ns`` plus the sample time; the receive time is
    the same.

    For testing a live pipeline (``featloc watch BAG --follow``) without ROS; a finished bag reads back with
    :func:`read_bag`."""

    def __init__(self, folder: str | Path, joint_names: Sequence[str], *, topic: str = "/joint_states",
                 start_ns: int = 1_700_000_000 * 1_000_000_000, storage: str = "sqlite3"):
        folder = Path(folder)
        if storage not in _STORAGE_WRITERS:
            raise TraceError(f"{folder}: storage must be one of {', '.join(_STORAGE_WRITERS)}, got {storage!r}")
        if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
            raise TraceError(f"{folder}: exists already and is not an empty folder; a recorder creates a new bag")
        self.store = typestore(2)
        self.msgdef = self.store.generate_msgdef(JOINT_STATE, ros_version=2)[0]
        folder.mkdir(parents=True, exist_ok=True)
        self.folder, self.topic, self.names = folder, topic, [str(n) for n in joint_names]
        self.storage, self.writer = storage, _STORAGE_WRITERS[storage]
        self.start_ns, self.files, self.count = int(start_ns), [], 0
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self.file = None
        self.split()

    def split(self) -> None:
        """Close the current storage file and go on in the next one (``<folder>_<k>.db3`` / ``.mcap``)."""
        if self.file is not None:
            self.file.close()
        name = f"{self.folder.name}_{len(self.files)}{self.writer.suffix}"
        self.files.append(name)
        self.file = self.writer(self.folder / name, self.topic, self.msgdef)

    def write(self, t: float, q: Sequence[float] | np.ndarray, names: Sequence[str] | None = None) -> None:
        """One message: joint positions ``q`` at sample time ``t`` (s), in ``joint_names`` order or, given, in
        this message's own ``names`` (a publisher may order and choose its joints freely)."""
        st = self.store
        ns = self.start_ns + int(round(float(t) * 1e9))
        stamp = st.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        msg = st.types[JOINT_STATE](header=st.types["std_msgs/msg/Header"](stamp=stamp, frame_id=""),
                                    name=self.names if names is None else [str(n) for n in names],
                                    position=np.asarray(q, float).ravel(),
                                    velocity=np.zeros(0), effort=np.zeros(0))
        self.file.write(ns, bytes(st.serialize_cdr(msg, JOINT_STATE)))
        self.count += 1
        self.first_ns = ns if self.first_ns is None else self.first_ns
        self.last_ns = ns

    def close(self) -> None:
        """Close the storage and write ``metadata.yaml``: the bag is complete."""
        self.file.close()
        first = self.first_ns if self.first_ns is not None else self.start_ns
        last = self.last_ns if self.last_ns is not None else first
        text = _METADATA.format(storage=self.storage, files=", ".join(self.files), duration=last - first,
                                start=first, count=self.count, topic=self.topic, type=JOINT_STATE)
        atomic_write_text(self.folder / "metadata.yaml", text)  # its appearance says the bag is complete


def record_trace(trace: Trace, folder: str | Path, *, realtime: bool = False, topic: str = "/joint_states",
                 storage: str = "sqlite3") -> Path:
    """Write ``trace`` to a new ROS 2 bag ``folder`` with :class:`Ros2BagRecorder` (``storage``: ``"sqlite3"`` or
    ``"mcap"``), message by message; with ``realtime`` each message when the wall clock reaches its time, as a
    robot's recorder would.  Returns the folder."""
    rec = Ros2BagRecorder(folder, trace.joint_names, topic=topic, storage=storage)
    w0, t0 = time.perf_counter(), float(trace.t[0])
    for t, q in zip(trace.t, trace.q, strict=True):
        if realtime:
            delay = (float(t) - t0) - (time.perf_counter() - w0)
            if delay > 0:
                time.sleep(delay)
        rec.write(float(t), q)
    rec.close()
    return Path(folder)
