"""ROS 1 / ROS 2 bags of ``sensor_msgs/JointState``: written with rosbags' own writers, read back by featloc."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from featloc.io.files import read_trace
from featloc.io.rosbag import bag_topics, is_bag, read_bag
from featloc.io.trace import TraceError, TraceWarning

JS = "sensor_msgs/msg/JointState"
T_START_NS = 1_700_000_000 * 1_000_000_000  # a wall-clock stamp: results must be relative to the first


def write_bag(path: Path, version: int, samples, *, topic="/joint_states", stamp_zero=False, extra_topics=(),
              extra_shift=0.0):
    """``samples``: list of ``(t_seconds, names, positions)``; the bag time is the stamp + 1 ms.  Extra
    JointState topics carry the same messages with ``extra_shift`` added to every position."""
    store = get_typestore(Stores.ROS1_NOETIC if version == 1 else Stores.ROS2_HUMBLE)
    JointState = store.types[JS]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    writer = Writer1(path) if version == 1 else Writer2(path, version=9)
    with writer:
        conn = writer.add_connection(topic, JS, typestore=store)
        others = [writer.add_connection(t, JS if ty is None else ty, typestore=store) for t, ty in extra_topics]
        for t, names, pos in samples:
            ns = T_START_NS + int(round(t * 1e9))
            stamp = Time(sec=0, nanosec=0) if stamp_zero else Time(sec=ns // 10**9, nanosec=ns % 10**9)
            hdr = Header(seq=0, stamp=stamp, frame_id="") if version == 1 else Header(stamp=stamp, frame_id="")
            msg = JointState(header=hdr, name=list(names), position=np.asarray(pos, float),
                             velocity=np.zeros(0), effort=np.zeros(0))
            data = store.serialize_ros1(msg, JS) if version == 1 else store.serialize_cdr(msg, JS)
            bag_ns = ns + 1_000_000 + (int(round(t * 7e9)) if stamp_zero else 0)  # distinct from the stamps
            writer.write(conn, bag_ns, data)
            if extra_shift:
                shifted = JointState(header=hdr, name=list(names), position=np.asarray(pos, float) + extra_shift,
                                     velocity=np.zeros(0), effort=np.zeros(0))
                data = store.serialize_ros1(shifted, JS) if version == 1 else store.serialize_cdr(shifted, JS)
            for oc in others:
                if oc.msgtype == JS:
                    writer.write(oc, bag_ns, data)
    return path


@pytest.fixture(scope="module")
def ledge_samples(ledge):
    """A short ledge trace as messages: names shuffled per message and an extra (gripper) joint."""
    from featloc.simulation.simulate import simulate_trace

    trace, _ = simulate_trace(ledge, [0.03, 0.06], tf=0.1)
    rng = np.random.default_rng(0)
    samples = []
    for t, q in zip(trace.t, trace.q, strict=True):
        names = [*trace.joint_names, "gripper"]
        pos = [*q, 0.5]
        order = rng.permutation(len(names))
        samples.append((float(t), [names[i] for i in order], [pos[i] for i in order]))
    return trace, samples


def _bag_path(tmp_path: Path, version: int) -> Path:
    return tmp_path / ("run.bag" if version == 1 else "run_ros2")


@pytest.mark.parametrize("version", [1, 2])
def test_round_trip_any_order_extra_joints(tmp_path, ledge, ledge_samples, version):
    trace, samples = ledge_samples
    bag = write_bag(_bag_path(tmp_path, version), version, samples)
    assert is_bag(bag)
    got = read_trace(bag, ledge.robot, topic="/joint_states")
    assert got.joint_names == ledge.robot.joint_names
    np.testing.assert_allclose(got.t, trace.t - trace.t[0], atol=1e-9)
    np.testing.assert_array_equal(got.q, trace.q)
    # the topic is optional when there is one JointState topic; without a robot all joints of the first message
    free = read_trace(bag)
    assert set(free.joint_names) == {*ledge.robot.joint_names, "gripper"}


def test_ros2_storage_file_path(tmp_path, ledge, ledge_samples):
    """The .db3 file inside a ROS 2 bag folder is accepted too."""
    bag = write_bag(tmp_path / "r2", 2, ledge_samples[1])
    db3 = next(bag.glob("*.db3"))
    assert is_bag(db3)
    assert read_trace(db3, ledge.robot).n_samples == len(ledge_samples[1])


@pytest.mark.parametrize("version", [1, 2])
def test_missing_robot_joint_is_named(tmp_path, ledge, version):
    samples = [(0.001 * i, ["joint1", "joint3"], [0.1, 0.2]) for i in range(6)]
    bag = write_bag(_bag_path(tmp_path, version), version, samples)
    with pytest.raises(TraceError) as info:
        read_trace(bag, ledge.robot)
    msg = str(info.value)
    assert msg.startswith(f"{bag}: topic /joint_states: message 1: missing joint(s) joint2"), msg
    assert "message has: joint1, joint3" in msg


@pytest.mark.parametrize("version", [1, 2])
def test_duplicate_timestamps(tmp_path, ledge, version):
    names = ["joint1", "joint2", "joint3"]
    times = [0.0, 0.001, 0.002, 0.002, 0.003, 0.004]
    bag = write_bag(_bag_path(tmp_path, version), version, [(t, names, [0.1, 0.2, 0.3]) for t in times])
    with pytest.raises(TraceError, match=r"topic /joint_states: message 4: duplicate time: header\.stamp .* "
                                         r"\(times must be strictly increasing\)"):
        read_trace(bag, ledge.robot)


def test_zero_stamps_fall_back_to_bag_time(tmp_path, ledge):
    names = ["joint1", "joint2", "joint3"]
    bag = write_bag(tmp_path / "z.bag", 1, [(0.001 * i, names, [0.1, 0.2, 0.3]) for i in range(5)],
                    stamp_zero=True)
    got = read_trace(bag, ledge.robot)
    np.testing.assert_allclose(got.t, 0.008 * np.arange(5), atol=1e-9)  # 1 ms + 7 ms of bag offset per step


def test_topic_choice_and_errors(tmp_path, ledge):
    names = ["joint1", "joint2", "joint3"]
    samples = [(0.001 * i, names, [0.1, 0.2, 0.3]) for i in range(5)]
    bag = write_bag(tmp_path / "two.bag", 1, samples, extra_topics=[("/other_states", None),
                                                                     ("/chatter", "std_msgs/msg/String")])
    assert bag_topics(bag) == {"/joint_states": JS, "/other_states": JS, "/chatter": "std_msgs/msg/String"}
    with pytest.raises(TraceError, match=r"2 sensor_msgs/msg/JointState topics \(/joint_states, /other_states\); "
                                         r"choose one with --topic"):
        read_trace(bag, ledge.robot)
    assert read_trace(bag, ledge.robot, topic="/other_states").n_samples == 5
    with pytest.raises(TraceError, match=r"topic '/joint_state' is not in the bag \(did you mean '/joint_states'\?\)"):
        read_bag(bag, ledge.robot, topic="/joint_state")
    with pytest.raises(TraceError, match=r"topic '/chatter' has type std_msgs/msg/String, expected "):
        read_bag(bag, ledge.robot, topic="/chatter")


def test_too_few_messages_and_degrees(tmp_path, ledge):
    names = ["joint1", "joint2", "joint3"]
    bag = write_bag(tmp_path / "few.bag", 1, [(0.001 * i, names, [0.1, 0.2, 0.3]) for i in range(2)])
    with pytest.raises(TraceError, match=r"few\.bag: topic /joint_states: only 2 message\(s\); at least 4"):
        read_trace(bag, ledge.robot)
    deg = write_bag(tmp_path / "deg.bag", 1, [(0.001 * i, names, [10.0, 20.0, 30.0]) for i in range(5)])
    with pytest.warns(TraceWarning, match="look like degrees"):
        read_trace(deg, ledge.robot)


def test_bad_bag_files(tmp_path, ledge):
    (tmp_path / "junk.bag").write_bytes(b"not a bag at all")
    with pytest.raises(TraceError, match=r"junk\.bag: cannot read ROS bag"):
        read_trace(tmp_path / "junk.bag", ledge.robot)
    with pytest.raises(TraceError, match=r"nope\.bag: file not found"):
        read_trace(tmp_path / "nope.bag", ledge.robot)
    (tmp_path / "t.csv").write_text("t,q1\n0,0\n")
    with pytest.raises(TraceError, match=r"t\.csv: a topic \('/js'\) can only be given for ROS bags"):
        read_trace(tmp_path / "t.csv", topic="/js")


def test_cli_localize_topic(tmp_path, ledge, ledge_samples, capsys, monkeypatch):
    """``featloc localize SCENARIO run.bag --topic /joint_states`` reads the bag (the optimizer is stubbed:
    its inputs are what this test is about)."""
    import featloc.estimation.localization as loc
    from featloc.cli.main import main

    bag = write_bag(tmp_path / "run.bag", 1, ledge_samples[1])
    seen = {}

    def fake_localize(scenario, trace, tau0, delta0=None, **kw):
        seen["trace"] = trace
        raise loc.LocalizationError("stop here")

    monkeypatch.setattr(loc, "localize", fake_localize)
    scen = str(Path(__file__).resolve().parent.parent / "examples" / "scenarios" / "ledge_finger3r.toml")
    assert main(["localize", scen, str(bag), "--topic", "/joint_states", "--tau0", "0.03,0.06"]) == 2
    assert "stop here" in capsys.readouterr().err
    np.testing.assert_array_equal(seen["trace"].q, ledge_samples[0].q)
    assert main(["localize", scen, str(bag), "--topic", "/nope", "--tau0", "0.03,0.06"]) == 2
    assert "topic '/nope' is not in the bag" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------------
# --topic on detect, report and batch: a bag with two JointState topics, the second shifted by SHIFT rad,
# so the trace each command received tells which topic it read.  Detection is stubbed (its inputs are what
# these tests are about; a real one takes ~10 s).
# --------------------------------------------------------------------------------------------------------

SHIFT = 0.01
SCENARIO = Path(__file__).resolve().parent.parent / "examples" / "scenarios" / "ledge_finger3r.toml"


@pytest.fixture
def two_topic_bag(tmp_path, ledge_samples):
    return write_bag(tmp_path / "run.bag", 1, ledge_samples[1], extra_topics=[("/other_states", None)],
                     extra_shift=SHIFT)


@pytest.fixture
def stub_detect(monkeypatch):
    """Replace featloc.detection.detect by one that records the trace and stops with a DetectionError."""
    from featloc import detection

    seen = []

    def fake_detect(scenario, trace, **kw):
        seen.append(trace)
        raise detection.DetectionError("stop here")

    monkeypatch.setattr(detection, "detect", fake_detect)
    return seen


def _check_topic_read(seen, trace, shift):
    assert len(seen) == 1
    np.testing.assert_allclose(seen[0].q, trace.q + shift, rtol=0, atol=1e-12)
    seen.clear()


@pytest.mark.parametrize("topic, shift", [("/joint_states", 0.0), ("/other_states", SHIFT)])
def test_cli_detect_and_report_topic(tmp_path, ledge_samples, two_topic_bag, stub_detect, capsys, topic, shift):
    from featloc.cli.main import main

    bag, trace = str(two_topic_bag), ledge_samples[0]
    assert main(["detect", str(SCENARIO), bag, "--topic", topic]) == 2
    assert "featloc detect: error: stop here" in capsys.readouterr().err
    _check_topic_read(stub_detect, trace, shift)
    assert main(["report", str(SCENARIO), bag, "--topic", topic, "--out", str(tmp_path / "rep"), "--quiet"]) == 2
    assert "featloc report: error: stop here" in capsys.readouterr().err
    _check_topic_read(stub_detect, trace, shift)


@pytest.mark.parametrize("command", ["detect", "report"])
def test_cli_detect_and_report_topic_errors(tmp_path, two_topic_bag, stub_detect, capsys, command):
    from featloc.cli.main import main

    extra = ["--out", str(tmp_path / "rep"), "--quiet"] if command == "report" else []
    assert main([command, str(SCENARIO), str(two_topic_bag), *extra]) == 2  # two JointState topics, none chosen
    err = capsys.readouterr().err.strip()
    assert err == (f"featloc {command}: error: {two_topic_bag}: 2 sensor_msgs/msg/JointState topics "
                   "(/joint_states, /other_states); choose one with --topic (topic=...)")
    assert main([command, str(SCENARIO), str(two_topic_bag), "--topic", "/joint_state", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"featloc {command}: error: {two_topic_bag}: topic '/joint_state' is not in the bag "
                          "(did you mean '/joint_states'?)"), err
    assert len(err.splitlines()) == 1
    assert not stub_detect  # the trace was never read
    csv = tmp_path / "t.csv"
    csv.write_text("t,joint1,joint2,joint3\n" + "".join(f"{0.001 * i},0.1,0.2,0.3\n" for i in range(5)))
    assert main([command, str(SCENARIO), str(csv), "--topic", "/joint_states", *extra]) == 2
    assert "a topic ('/joint_states') can only be given for ROS bags" in capsys.readouterr().err


def test_run_report_topic(tmp_path, ledge, ledge_samples, two_topic_bag, monkeypatch):
    """run_report(topic=) reads that topic (the localization is stubbed); a topic with a Trace object is an error."""
    import featloc.estimation.localization as loc
    from featloc.viz import report

    seen = {}

    def fake_localize(scenario, trace, tau0, delta0=None, **kw):
        seen["trace"] = trace
        raise ValueError("stop after reading")

    monkeypatch.setattr(loc, "localize", fake_localize)
    with pytest.raises(ValueError, match="stop after reading"):
        report.run_report(SCENARIO, two_topic_bag, tmp_path / "rep", tau0=[0.03, 0.06], topic="/other_states",
                          quiet=True)
    np.testing.assert_allclose(seen["trace"].q, ledge_samples[0].q + SHIFT, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match=r"topic '/js': a topic selects the JointState topic of a ROS bag path"):
        report.run_report(ledge, ledge_samples[0], tmp_path / "rep", tau0=[0.03, 0.06], topic="/js", quiet=True)
    assert not (tmp_path / "rep" / "result.json").exists()


def test_cli_batch_topic(tmp_path, ledge_samples, stub_detect, capsys):
    """``featloc batch DIR --topic T``: T is used for every bag of the folder (ROS 1 file and ROS 2 folder); a
    manifest entry's own topic wins over --topic; without --topic the two-topic bag fails with the clear error."""
    import shutil

    from featloc.cli.main import main

    trace, samples = ledge_samples
    runs = tmp_path / "runs"
    runs.mkdir()
    shutil.copy(SCENARIO, runs / "scenario.toml")
    shutil.copy(SCENARIO.parent / "qd.csv", runs / "qd.csv")
    write_bag(runs / "one.bag", 1, samples, extra_topics=[("/other_states", None)], extra_shift=SHIFT)
    write_bag(runs / "two_ros2", 2, samples, extra_topics=[("/other_states", None)], extra_shift=SHIFT)
    out = tmp_path / "out"
    args = ["batch", str(runs), "--out", str(out), "--workers", "1", "--quiet"]
    assert main([*args, "--topic", "/other_states"]) == 1  # every trace "fails" at the stubbed detection
    captured = capsys.readouterr()
    assert "featloc batch: one: DetectionError: stop here" in captured.err
    assert "featloc batch: two_ros2: DetectionError: stop here" in captured.err
    assert len(stub_detect) == 2
    for got in stub_detect:
        np.testing.assert_allclose(got.q, trace.q + SHIFT, rtol=0, atol=1e-12)
    stub_detect.clear()

    assert main(args) == 1  # no --topic: each bag has two JointState topics
    err = capsys.readouterr().err
    assert ("featloc batch: one: TraceError: " + str(runs / "one.bag") + ": 2 sensor_msgs/msg/JointState topics "
            "(/joint_states, /other_states); choose one with --topic") in err
    assert not stub_detect

    assert main([*args, "--topic", "/nope"]) == 1
    assert "topic '/nope' is not in the bag" in capsys.readouterr().err

    manifest = tmp_path / "m.toml"
    manifest.write_text('scenario = "runs/scenario.toml"\n[[run]]\ntrace = "runs/one.bag"\n'
                        '[[run]]\ntrace = "runs/two_ros2"\ntopic = "/joint_states"\n')
    assert main(["batch", str(manifest), "--out", str(tmp_path / "o2"), "--workers", "1", "--quiet",
                 "--topic", "/other_states"]) == 1
    capsys.readouterr()
    np.testing.assert_allclose(stub_detect[0].q, trace.q + SHIFT, rtol=0, atol=1e-12)  # --topic
    np.testing.assert_allclose(stub_detect[1].q, trace.q, rtol=0, atol=1e-12)  # the entry's own topic


def test_batch_topic_needs_a_bag(tmp_path, capsys):
    """--topic on a batch without any bag trace is a bad input (exit 2, one line naming the option)."""
    import shutil

    from featloc.cli.main import main

    runs = tmp_path / "runs"
    runs.mkdir()
    shutil.copy(SCENARIO, runs / "scenario.toml")
    shutil.copy(SCENARIO.parent / "qd.csv", runs / "qd.csv")
    (runs / "a.csv").write_text("t,q1,q2,q3\n0,0,0,0\n")
    assert main(["batch", str(runs), "--out", str(tmp_path / "out"), "--topic", "/joint_states", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"featloc batch: error: {runs}: --topic /joint_states given but none of its 1 trace(s) is a "
                   "ROS bag (a .bag file or a ROS 2 bag folder with metadata.yaml)")
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------------------------------
# following a ROS 2 bag while it is recorded (featloc watch --follow)
# ------------------------------------------------------------------------------------------------------------

def _cdr(t: float, names, pos) -> bytes:
    """One JointState message, serialized as ROS 2 records it."""
    from featloc.io.rosbag import typestore

    st = typestore(2)
    ns = T_START_NS + int(round(t * 1e9))
    stamp = st.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
    msg = st.types[JS](header=st.types["std_msgs/msg/Header"](stamp=stamp, frame_id=""), name=list(names),
                       position=np.asarray(pos, float), velocity=np.zeros(0), effort=np.zeros(0))
    return bytes(st.serialize_cdr(msg, JS))


def _recorder(folder: Path, storage: str = "sqlite3"):
    from featloc.io.rosbag import Ros2BagRecorder

    return Ros2BagRecorder(folder, ["joint1", "joint2", "joint3"], start_ns=T_START_NS, storage=storage)


def _write(rec, samples) -> None:
    for t, names, pos in samples:
        rec.write(t, pos, names=names)


def _polling_writer(steps):
    """``(sleep, clock)`` for follow_bag: each poll runs the next writer step (then nothing more)."""
    clock = [0.0]
    it = iter(steps)

    def sleep(dt):
        clock[0] += dt
        step = next(it, None)
        if step is not None:
            step()

    return sleep, lambda: clock[0]


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_follow_a_bag_while_it_is_recorded(tmp_path, ledge, ledge_samples, storage):
    from featloc.io.follow import follow_bag, is_ros2_storage

    trace, samples = ledge_samples
    folder = tmp_path / "live"
    rec = _recorder(folder, storage)  # the storage file exists, no message yet
    assert is_ros2_storage(folder) and not is_bag(folder)  # no metadata.yaml while recording
    batches = [samples[i:i + 17] for i in range(0, len(samples), 17)]
    steps = [lambda b=b: _write(rec, b) for b in batches]
    steps.insert(3, rec.split)  # the rest goes to live_1.db3
    sleep, clock = _polling_writer([*steps, rec.close])
    got = list(follow_bag(folder, ledge.robot, follow=True, idle_timeout=5.0, poll=0.01, sleep=sleep, clock=clock))
    assert clock() < 5.0  # it stopped when the recorder closed the bag, not at the idle timeout
    np.testing.assert_allclose([t for t, _ in got], trace.t - trace.t[0], atol=1e-9)  # none lost, none twice
    np.testing.assert_array_equal(np.vstack([q for _, q in got]), trace.q)  # by name, the gripper ignored
    assert is_bag(folder) and len(list(folder.glob("live_*"))) == 2  # closed: a bag read_bag reads, split in two
    whole = read_bag(folder, ledge.robot)
    np.testing.assert_array_equal(whole.q, trace.q)


def test_follow_an_mcap_bag_appended_in_pieces(tmp_path, ledge, ledge_samples):
    """A record appended in pieces is held back until it is whole; the end record stops the stream."""
    from featloc.io.follow import follow_bag

    trace, samples = ledge_samples
    rec = _recorder(tmp_path / "whole", "mcap")
    _write(rec, samples)
    rec.close()
    data = (tmp_path / "whole" / "whole_0.mcap").read_bytes()
    folder = tmp_path / "live_mcap"
    folder.mkdir()
    path = folder / "live_mcap_0.mcap"
    cuts = list(range(0, len(data), 997)) + [len(data)]

    def append(a, b):
        with open(path, "ab") as fh:
            fh.write(data[a:b])

    sleep, clock = _polling_writer([lambda a=a, b=b: append(a, b) for a, b in itertools.pairwise(cuts)])
    got = list(follow_bag(path, ledge.robot, follow=True, idle_timeout=5.0, poll=0.01, sleep=sleep, clock=clock))
    assert clock() < 5.0  # no metadata.yaml in this folder: the MCAP end record ended the stream
    np.testing.assert_allclose([t for t, _ in got], trace.t - trace.t[0], atol=1e-9)
    np.testing.assert_array_equal(np.vstack([q for _, q in got]), trace.q)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap", "mcap-zstd"])
def test_follow_bag_reads_a_finished_bag_as_read_bag(tmp_path, ledge, ledge_samples, storage):
    """rosbags' own writer (MCAP: chunked, optionally zstd-compressed) read whole, as read_bag reads it."""
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

    from featloc.io.follow import follow_bag

    store = get_typestore(Stores.ROS2_HUMBLE)
    bag = tmp_path / "done"
    writer = Writer2(bag, version=9, storage_plugin=StoragePlugin.SQLITE3 if storage == "sqlite3"
                     else StoragePlugin.MCAP)
    if storage == "mcap-zstd":
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        conn = writer.add_connection("/joint_states", JS, typestore=store)
        other = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        for i, (t, names, pos) in enumerate(ledge_samples[1]):
            ns = T_START_NS + int(round(t * 1e9))
            writer.write(conn, ns + 1_000_000, _cdr(t, names, pos))
            if i % 10 == 0:
                writer.write(other, ns, bytes(store.serialize_cdr(store.types["std_msgs/msg/String"](data="hi"),
                                                                  "std_msgs/msg/String")))
    whole = read_bag(bag, ledge.robot)
    got = list(follow_bag(bag, ledge.robot))
    np.testing.assert_allclose([t for t, _ in got], whole.t, atol=1e-12)
    np.testing.assert_array_equal(np.vstack([q for _, q in got]), whole.q)
    with pytest.raises(TraceError, match=r"topic '/chatter' has type std_msgs/msg/String, expected "):
        list(follow_bag(bag, ledge.robot, topic="/chatter"))


def test_follow_bag_errors_name_bag_topic_and_message(tmp_path, ledge):
    from featloc.io.follow import follow_bag

    names = ["joint1", "joint2", "joint3"]
    rec = _recorder(tmp_path / "bad")
    _write(rec, [(0.0, names, [0.1, 0.2, 0.3]), (0.001, ["joint1", "joint3"], [0.1, 0.3])])
    rec.close()
    with pytest.raises(TraceError, match=r"bad: topic /joint_states: message 2: missing joint\(s\) joint2"):
        list(follow_bag(tmp_path / "bad", ledge.robot))
    rec = _recorder(tmp_path / "back")
    _write(rec, [(0.002, names, [0.1, 0.2, 0.3]), (0.001, names, [0.1, 0.2, 0.3])])
    with pytest.raises(TraceError, match=r"message 2: time goes backwards: header\.stamp"):
        list(follow_bag(tmp_path / "back", ledge.robot))
    with pytest.raises(TraceError, match=r"back: exists already and is not an empty folder"):
        _recorder(tmp_path / "back")
    with pytest.raises(TraceError, match=r"storage must be one of sqlite3, mcap, got 'bag'"):
        _recorder(tmp_path / "new", "bag")
    with pytest.raises(TraceError, match=r"no ROS 2 bag storage file \(\.db3 or \.mcap\) within the idle timeout"):
        list(follow_bag(tmp_path / "never", ledge.robot, follow=True, idle_timeout=0.02, poll=0.005))
    with pytest.raises(TraceError, match=r"no message on a topic '/js' within the idle timeout .*: /joint_states"):
        list(follow_bag(tmp_path / "back", ledge.robot, topic="/js", follow=True, idle_timeout=0.02, poll=0.005))
    (tmp_path / "junk.mcap").write_bytes(b"this is not mcap")
    with pytest.raises(TraceError, match=r"junk\.mcap: not an MCAP file"):
        list(follow_bag(tmp_path / "junk.mcap", ledge.robot))
    (tmp_path / "junk.db3").write_bytes(b"this is not sqlite, " * 100)
    with pytest.raises(TraceError, match=r"junk\.db3: not a ROS 2 sqlite3 bag"):
        list(follow_bag(tmp_path / "junk.db3", ledge.robot))
    # an uncompressed chunk whose one record says it is longer than the chunk
    from featloc.io.rosbag import MCAP_MAGIC

    inner = bytes([0x05]) + (100).to_bytes(8, "little") + b"abc"
    chunk = (bytes(16) + len(inner).to_bytes(8, "little") + bytes(4) + (0).to_bytes(4, "little")
             + len(inner).to_bytes(8, "little") + inner)
    (tmp_path / "cut.mcap").write_bytes(MCAP_MAGIC + bytes([0x06]) + len(chunk).to_bytes(8, "little") + chunk)
    with pytest.raises(TraceError, match=r"cut\.mcap: corrupt MCAP chunk \(a record runs past its end\)"):
        list(follow_bag(tmp_path / "cut.mcap", ledge.robot))


def test_follow_trace_waits_for_a_bag_folder_and_its_storage_file(tmp_path, ledge, ledge_samples):
    """``featloc watch rec/ --follow`` started before the recorder: the folder appears first, its storage file
    after, then the messages."""
    from featloc.io.follow import follow_trace

    trace, samples = ledge_samples
    folder = tmp_path / "rec"
    box = {}

    def start():
        box["rec"] = _recorder(folder)

    sleep, clock = _polling_writer([lambda: None, folder.mkdir, lambda: None, start,
                                    lambda: _write(box["rec"], samples), lambda: box["rec"].close()])
    got = list(follow_trace(folder, ledge.robot, follow=True, idle_timeout=5.0, poll=0.01, sleep=sleep,
                            clock=clock))
    np.testing.assert_array_equal(np.vstack([q for _, q in got]), trace.q)
    with pytest.raises(TraceError, match=r"never: did not appear within the idle timeout"):
        list(follow_trace(tmp_path / "never", ledge.robot, follow=True, idle_timeout=0.02, poll=0.005))
    with pytest.raises(TraceError, match=r"a topic \('/js'\) is for ROS bags, not CSV traces"):
        list(follow_trace(tmp_path / "x.csv", ledge.robot, topic="/js"))


def test_follow_a_sqlite3_bag_in_wal_mode(tmp_path, ledge, ledge_samples):
    """rosbag2's "resilient" storage preset writes sqlite3 in WAL mode: read while the recorder holds it open."""
    from featloc.io.follow import follow_bag

    trace, samples = ledge_samples
    rec = _recorder(tmp_path / "wal")
    assert rec.file.conn.execute("PRAGMA journal_mode=WAL").fetchall() == [("wal",)]
    _write(rec, samples[:40])
    assert len(list(follow_bag(tmp_path / "wal", ledge.robot))) == 40  # the -wal file not yet checkpointed
    _write(rec, samples[40:])
    rec.close()
    got = list(follow_bag(tmp_path / "wal", ledge.robot))
    np.testing.assert_array_equal(np.vstack([q for _, q in got]), trace.q)


def test_follow_bag_zero_stamps_fall_back_to_bag_time_as_read_bag(tmp_path, ledge):
    from featloc.io.follow import follow_bag

    names = ["joint1", "joint2", "joint3"]
    bag = write_bag(tmp_path / "z", 2, [(0.001 * i, names, [0.1, 0.2, 0.3]) for i in range(5)], stamp_zero=True)
    got = [t for t, _ in follow_bag(bag, ledge.robot)]
    np.testing.assert_allclose(got, read_bag(bag, ledge.robot).t, atol=1e-12)
    np.testing.assert_allclose(got, 0.008 * np.arange(5), atol=1e-9)  # the bag times, not the zero stamps
