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
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from featloc.io.trace import MIN_TRACE_SAMPLES, Trace, TraceError, warn_degrees
from featloc.util import suggest

if TYPE_CHECKING:  # pragma: no cover
    from featloc.model.robot import Robot

__all__ = ["JOINT_STATE", "bag_topics", "choose_topic", "is_bag", "joint_row", "read_bag", "typestore"]

JOINT_STATE = "sensor_msgs/msg/JointState"
_ROS2_FILES = (".db3", ".mcap")


def _bag_root(path: Path) -> tuple[Path, int] | None:
    """``(path to give rosbags, ROS version)`` for a bag path, ``None`` for anything else."""
    if path.suffix.lower() == ".bag" and not path.is_dir():
        return path, 1
    if path.is_dir() and (path / "metadata.yaml").is_file():
        return path, 2
    if path.suffix.lower() in _ROS2_FILES and (path.parent / "metadata.yaml").is_file():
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


def typestore(version: int):
    """rosbags' message types of ROS 1 (Noetic) or ROS 2 (Humble): what (de)serializes ``JointState``."""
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
        kind = "duplicate time" if d[i - 1] == 0 else "time goes backwards"
        raise TraceError(f"{here}: message {i + 1}: {kind}: {source} {ns[i] * 1e-9:.9f} s after "
                         f"{ns[i - 1] * 1e-9:.9f} s (times must be strictly increasing)")
    t = (ns - ns[0]).astype(float) * 1e-9
    q = np.vstack(rows)
    warn_degrees(q, here)
    return Trace(t, q, names, where)
