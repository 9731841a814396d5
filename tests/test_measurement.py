"""Tests of featloc.measurement (traces, the continuous reference) and featloc._io (atomic writes)."""

from __future__ import annotations

import dataclasses
import os
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from featloc.estimation.reference import Reference, make_reference
from featloc.io.atomic import atomic_savez, atomic_write_bytes, atomic_write_text
from featloc.io.files import read_trace, write_trace
from featloc.io.trace import Trace, TraceError, TraceWarning
from featloc.model.robot import load_robot
from featloc.simulation.noise import add_noise

JOINTS = ("joint1", "joint2", "joint3")


@pytest.fixture(scope="module")
def robot():
    return load_robot("finger3r")


def smooth_trace(n=201, tf=1.0, names=JOINTS) -> Trace:
    t = np.linspace(0.0, tf, n)
    q = np.column_stack([np.sin(2 * np.pi * t), 0.5 * np.cos(3 * t), 0.1 * t ** 2])[:, : len(names)]
    return Trace(t, q, names, "smooth")


def write_csv(path: Path, header: str, rows: list[str]) -> Path:
    path.write_text(header + "\n" + "\n".join(rows) + ("\n" if rows else ""))
    return path


GOOD_ROWS = ["0,0.1,0.2,0.3", "0.01,0.11,0.21,0.31", "0.02,0.12,0.22,0.32", "0.03,0.13,0.23,0.33",
             "0.04,0.14,0.24,0.34"]


# --------------------------------------------------------------------------------------------------------
# _io
# --------------------------------------------------------------------------------------------------------


def test_atomic_writes_create_parents_and_replace(tmp_path):
    p = atomic_write_text(tmp_path / "a" / "b" / "x.txt", "hello\n")
    assert p.read_text() == "hello\n"
    atomic_write_text(p, "again")
    assert p.read_text() == "again"
    atomic_write_bytes(tmp_path / "y.bin", b"\x00\x01")
    assert (tmp_path / "y.bin").read_bytes() == b"\x00\x01"
    z = atomic_savez(tmp_path / "arr.data", t=np.arange(3.0), q=np.ones((3, 2)))
    assert z.name == "arr.data"  # no suffix appended
    with np.load(z) as f:
        np.testing.assert_array_equal(f["q"], np.ones((3, 2)))
    assert sorted(os.listdir(tmp_path)) == ["a", "arr.data", "y.bin"]  # no temporary files left


def test_atomic_write_leaves_no_partial_file_on_error(tmp_path, monkeypatch):
    target = tmp_path / "x.npz"
    atomic_write_text(target, "old")

    class Boom:
        def __array__(self, *a, **k):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        atomic_savez(target, a=Boom())
    assert target.read_text() == "old"

    def failing_fsync(fd):  # fails after the data has been written to the temporary file
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(target, "new content")
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(tmp_path / "new.txt", "partial")
    assert target.read_text() == "old"
    assert sorted(os.listdir(tmp_path)) == ["x.npz"]  # no partial or temporary files


# --------------------------------------------------------------------------------------------------------
# Trace object
# --------------------------------------------------------------------------------------------------------


def test_trace_properties_and_readonly():
    tr = Trace([0.0, 0.1, 0.2, 0.4], [[1, 2], [3, 4], [5, 6], [7, 8]], ["a", "b"], "src")
    assert tr.n_samples == 4 and tr.n_joints == 2 and tr.t0 == 0.0 and tr.tf == 0.4
    assert tr.dt == pytest.approx(0.1)
    assert tr.joint_names == ("a", "b")
    with pytest.raises(ValueError):
        tr.q[0, 0] = 9.0
    with pytest.raises(ValueError):
        tr.t[0] = 9.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        tr.t = np.zeros(4)
    src = np.array([0.0, 1.0])
    tr2 = Trace(src, [1.0, 2.0], ["a"])
    src[0] = -5.0
    assert tr2.t[0] == 0.0 and tr2.q.shape == (2, 1)  # copied, 1-D q is one joint
    assert tr.reordered(["b", "a"]).q[0].tolist() == [2.0, 1.0]


@pytest.mark.parametrize(
    "t, q, names, words",
    [
        ([0, 1, 1], [[0], [1], [2]], ["a"], ("row 3", "duplicate time")),
        ([0, 2, 1], [[0], [1], [2]], ["a"], ("row 3", "backwards")),
        ([0, 1, 2], [[0], [np.nan], [2]], ["a"], ("row 2", "column 'a'", "non-finite")),
        ([0, 1, 2], [[0], [1]], ["a"], ("shape",)),
        ([0, 1], [[0, 1], [1, 2]], ["a"], ("1 joint names",)),
        ([0, 1], [[0, 1], [1, 2]], ["a", "a"], ("duplicate joint name",)),
        ([0, 1], [[0], [1]], ["a,b"], ("commas",)),
        ([0, 1], [[0], [1]], ["t"], ("reserved",)),
        ([0, 1], [[0], [1]], "a", ("not a string",)),
        ([[0, 1]], [[0], [1]], ["a"], ("1-D",)),
    ],
)
def test_trace_constructor_errors(t, q, names, words):
    with pytest.raises(TraceError) as ei:
        Trace(t, q, names)
    for w in words:
        assert w in str(ei.value), str(ei.value)


# --------------------------------------------------------------------------------------------------------
# Reading and writing
# --------------------------------------------------------------------------------------------------------


def test_csv_round_trip(tmp_path):
    tr = smooth_trace()
    p = tmp_path / "sub" / "trace.csv"
    write_trace(p, tr)
    assert p.read_text().splitlines()[0] == "t,joint1,joint2,joint3"
    back = read_trace(p)
    assert back.joint_names == JOINTS and back.source == str(p)
    np.testing.assert_allclose(back.t, tr.t, rtol=1e-9, atol=0)
    np.testing.assert_allclose(back.q, tr.q, rtol=1e-9, atol=1e-300)


def test_csv_generic_header_and_robot_order(tmp_path, robot):
    p = write_csv(tmp_path / "g.csv", "t,q1,q2,q3", GOOD_ROWS)
    tr = read_trace(p)
    assert tr.joint_names == ("q1", "q2", "q3")
    tr = read_trace(p, robot)
    assert tr.joint_names == JOINTS
    np.testing.assert_allclose(tr.q[1], [0.11, 0.21, 0.31])
    p = write_csv(tmp_path / "n.csv", "t,joint3,joint1,joint2", GOOD_ROWS)
    tr = read_trace(p, robot)
    assert tr.joint_names == JOINTS
    np.testing.assert_allclose(tr.q[1], [0.21, 0.31, 0.11])  # reordered to robot.joint_names
    assert read_trace(p).joint_names == ("joint3", "joint1", "joint2")  # file order without a robot
    p = write_csv(tmp_path / "c.csv", "# recorded on the Omni\n\ntime,q2,q1,q3", GOOD_ROWS + [""])
    tr = read_trace(p, robot)
    np.testing.assert_allclose(tr.q[0], [0.2, 0.1, 0.3])  # generic names in any order: q_i -> joint i
    tr = read_trace(p)
    assert tr.joint_names == ("q2", "q1", "q3")  # kept as in the file without a robot
    np.testing.assert_allclose(tr.q[0], [0.1, 0.2, 0.3])


def test_npz_round_trip(tmp_path, robot):
    tr = smooth_trace()
    p = atomic_savez(tmp_path / "tr.npz", t=tr.t, q=tr.q, joint_names=np.array(tr.joint_names))
    back = read_trace(p, robot)
    np.testing.assert_array_equal(back.q, tr.q)
    np.testing.assert_array_equal(back.t, tr.t)
    p2 = atomic_savez(tmp_path / "plain.npz", t=tr.t, q=tr.q)
    assert read_trace(p2).joint_names == ("q1", "q2", "q3")
    assert read_trace(p2, robot).joint_names == JOINTS
    perm = atomic_savez(tmp_path / "perm.npz", t=tr.t, q=tr.q[:, [2, 0, 1]],
                        joint_names=np.array(["joint3", "joint1", "joint2"]))
    np.testing.assert_array_equal(read_trace(perm, robot).q, tr.q)
    # NPZ content is recognised even without the suffix
    raw = tmp_path / "trace.bin"
    raw.write_bytes(p.read_bytes())
    np.testing.assert_array_equal(read_trace(raw).q, tr.q)


@pytest.mark.parametrize(
    "header, rows, words",
    [
        ("t,q1,q2,q3", GOOD_ROWS[:3], ("only 3 sample(s)", "at least 4")),
        ("t,q1,q2,q3", [], ("only 0 sample(s)",)),
        ("t,q1,q2,q3", GOOD_ROWS[:2] + ["0.02,0.1,nan,0.3"] + GOOD_ROWS[3:],
         ("row 3 (line 4)", "column 'q2'", "non-finite")),
        ("t,q1,q2,q3", GOOD_ROWS[:2] + ["0.02,0.1,0.2,-inf"] + GOOD_ROWS[3:], ("row 3", "column 'q3'")),
        ("t,q1,q2,q3", GOOD_ROWS[:2] + ["inf,0.1,0.2,0.3"] + GOOD_ROWS[3:], ("row 3", "column 't'")),
        ("t,q1,q2,q3", GOOD_ROWS[:3] + ["0.01,0.1,0.2,0.3"] + GOOD_ROWS[4:], ("row 4 (line 5)", "backwards")),
        ("t,q1,q2,q3", GOOD_ROWS[:3] + ["0.02,0.1,0.2,0.3"] + GOOD_ROWS[4:], ("row 4", "duplicate time")),
        ("t,q1,q2,q3", GOOD_ROWS[:1] + ["0.01,0.1,x,0.3"] + GOOD_ROWS[2:], ("row 2", "column 'q2'", "'x'")),
        ("t,q1,q2,q3", GOOD_ROWS[:1] + ["0.01,0.1,0.3"] + GOOD_ROWS[2:], ("row 2", "expected 4 values")),
        ("time_s,q1,q2,q3", GOOD_ROWS, ("bad header", "first column must be 't'")),
        ("0,0.1,0.2,0.3", GOOD_ROWS, ("bad header",)),
        ("t", GOOD_ROWS, ("no joint columns",)),
        ("t,q1,q1,q3", GOOD_ROWS, ("duplicate column", "q1")),
        ("t,q1,,q3", GOOD_ROWS, ("empty name",)),
    ],
)
def test_csv_errors(tmp_path, header, rows, words):
    p = write_csv(tmp_path / "bad.csv", header, rows)
    with pytest.raises(TraceError) as ei:
        read_trace(p)
    msg = str(ei.value)
    assert str(p) in msg
    for w in words:
        assert w in msg, msg


@pytest.mark.parametrize(
    "header, words",
    [
        ("t,q1,q2", ("expected 3 joint columns", "joint1, joint2, joint3", "got 2")),
        ("t,joint1,joint2,jiont3", ("unknown joint column 'jiont3'", "did you mean 'joint3'")),
        ("t,joint1,joint2,elbow", ("unknown joint column 'elbow'", "joint1, joint2, joint3")),
        ("t,joint1,joint2", ("missing column", "joint3")),
        ("t,q1,q2,q4", ("q1..q3", "missing column 'q3'")),
        ("t,q1,q2,q3,q4", ("expected 3 joint columns", "got 4")),
        ("t,joint1,joint2,q3", ("unknown joint column 'q3'",)),
    ],
)
def test_csv_errors_against_robot(tmp_path, robot, header, words):
    n = header.count(",")
    rows = [",".join([f"{0.01 * i}"] + [f"{0.1 * (j + 1) + 0.01 * i}" for j in range(n)]) for i in range(5)]
    p = write_csv(tmp_path / "bad.csv", header, rows)
    read_trace(p)  # fine without a robot
    with pytest.raises(TraceError) as ei:
        read_trace(p, robot)
    for w in words:
        assert w in str(ei.value), str(ei.value)


def test_file_errors(tmp_path):
    with pytest.raises(TraceError, match="file not found"):
        read_trace(tmp_path / "nope.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(TraceError, match="empty file"):
        read_trace(tmp_path / "empty.csv")
    (tmp_path / "blank.csv").write_text("\n  \n")
    with pytest.raises(TraceError, match="empty file"):
        read_trace(tmp_path / "blank.csv")
    (tmp_path / "comments.csv").write_text("# nothing\n")
    with pytest.raises(TraceError, match="empty file"):
        read_trace(tmp_path / "comments.csv")
    (tmp_path / "bin.csv").write_bytes(b"t,q1\n\xff\xfe\x00\x01")
    with pytest.raises(TraceError, match="UTF-8"):
        read_trace(tmp_path / "bin.csv")
    with pytest.raises(TraceError, match="directory"):
        read_trace(tmp_path)
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(TraceError, match="cannot read NPZ"):
        read_trace(tmp_path / "bad.npz")


@pytest.mark.parametrize(
    "arrays, words",
    [
        (dict(t=np.arange(5.0)), ("lacks array(s) q",)),
        (dict(t=np.arange(5.0), q=np.ones((4, 2))), ("shape (N, n)",)),
        (dict(t=np.arange(3.0), q=np.ones((3, 2))), ("only 3 sample",)),
        (dict(t=np.ones((5, 1)), q=np.ones((5, 2))), ("'t' must be 1-D",)),
        (dict(t=np.arange(5.0), q=np.array(list("abcde"))), ("numeric",)),
        (dict(t=np.arange(5.0), q=np.where(np.eye(5, 2) > 0, np.nan, 1.0)),
         ("row 1", "column 'q1'", "non-finite")),
        (dict(t=np.array([0, 1, 2, 2, 3.0]), q=np.ones((5, 2))), ("row 4", "duplicate time")),
        (dict(t=np.arange(5.0), q=np.ones((5, 2)), joint_names=np.array(["a"])),
         ("'joint_names'", "2 strings")),
        (dict(t=np.arange(5.0), q=np.ones((5, 2)), joint_names=np.array(["a", "a"])), ("duplicate",)),
    ],
)
def test_npz_errors(tmp_path, arrays, words):
    p = atomic_savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(TraceError) as ei:
        read_trace(p)
    assert str(p) in str(ei.value)
    for w in words:
        assert w in str(ei.value), str(ei.value)


def test_npz_joint_count_against_robot(tmp_path, robot):
    p = atomic_savez(tmp_path / "two.npz", t=np.arange(5.0), q=np.ones((5, 2)))
    with pytest.raises(TraceError,
                       match=r"expected 3 joint columns \(one per free joint: joint1, joint2, joint3\)"):
        read_trace(p, robot)


def test_degree_warning(tmp_path):
    t = np.linspace(0, 1, 10)
    deg = Trace(t, np.column_stack([90 * t, 10 * t]), ("a", "b"))
    write_trace(tmp_path / "deg.csv", deg)
    with pytest.warns(TraceWarning, match="look like degrees"):
        tr = read_trace(tmp_path / "deg.csv")
    assert tr.q.max() == pytest.approx(90.0)  # a warning, not an error
    rad = Trace(t, np.column_stack([6.7 * t, -6.7 * t]), ("a", "b"))
    write_trace(tmp_path / "rad.csv", rad)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_trace(tmp_path / "rad.csv")


def test_write_trace_keeps_close_times_distinct(tmp_path):
    t = 1000.0 + np.arange(6) * 1e-8  # %.10g would merge these
    tr = Trace(t, np.zeros((6, 1)), ("a",))
    write_trace(tmp_path / "x.csv", tr)
    np.testing.assert_array_equal(read_trace(tmp_path / "x.csv").t, t)


def test_add_noise_deterministic():
    tr = smooth_trace(n=2001)
    a, b, c = add_noise(tr, 0.05, 7), add_noise(tr, 0.05, 7), add_noise(tr, 0.05, 8)
    np.testing.assert_array_equal(a.q, b.q)
    assert not np.allclose(a.q, c.q)
    np.testing.assert_array_equal(a.t, tr.t)
    assert np.std(a.q - tr.q) == pytest.approx(0.05, rel=0.05)
    np.testing.assert_array_equal(add_noise(tr, 0.0, 1).q, tr.q)
    with pytest.raises(ValueError, match="sigma"):
        add_noise(tr, -1.0, 0)


# --------------------------------------------------------------------------------------------------------
# Reference
# --------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("degree, tol_q, tol_v, tol_a", [(5, 1e-9, 1e-7, 1e-4), (3, 1e-7, 1e-5, 5e-2)])
def test_reference_reproduces_smooth_signal(degree, tol_q, tol_v, tol_a):
    tr = smooth_trace(n=201)
    ref = make_reference(tr, spline_degree=degree)
    assert ref.n == 3 and ref.nx == 6 and ref.t0 == 0.0 and ref.tf == 1.0
    assert ref.spline_degree == degree
    ts = np.linspace(0.0, 1.0, 777)
    w = 2 * np.pi
    q = np.column_stack([np.sin(w * ts), 0.5 * np.cos(3 * ts), 0.1 * ts ** 2])
    v = np.column_stack([w * np.cos(w * ts), -1.5 * np.sin(3 * ts), 0.2 * ts])
    a = np.column_stack([-w * w * np.sin(w * ts), -4.5 * np.cos(3 * ts), 0.2 + 0 * ts])
    x = ref(ts)
    assert x.shape == (777, 6)
    np.testing.assert_allclose(x[:, :3], q, atol=tol_q)
    np.testing.assert_allclose(x[:, 3:], v, atol=tol_v)
    xd = ref.dot(ts)
    assert xd.shape == (777, 6)
    np.testing.assert_allclose(xd[:, :3], x[:, 3:], atol=1e-12)  # d q_r/dt is exactly qdot_r
    np.testing.assert_allclose(xd[:, 3:], a, atol=tol_a)
    # scalar evaluation agrees with the vectorised one
    x1 = ref(0.3217)
    assert x1.shape == (6,)
    np.testing.assert_allclose(x1, ref(np.array([0.3217]))[0])
    assert ref.dot(0.3217).shape == (6,)
    np.testing.assert_allclose(ref.q(0.5), x1[:3] * 0 + ref(0.5)[:3])
    np.testing.assert_allclose(ref.qdot(ts), x[:, 3:])


def test_reference_derivative_is_continuous_across_knots():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, 60))
    tr = Trace(t, rng.normal(size=(60, 2)), ("a", "b"))  # rough data: continuity must not rely on smoothness
    ref = make_reference(tr)
    eps = 1e-10
    for tk in t[5:-5]:
        np.testing.assert_allclose(ref.dot(tk - eps), ref.dot(tk + eps), rtol=1e-4, atol=1e-3)
        jump = np.abs(ref(tk + eps) - ref(tk - eps))  # only the slope over 2 eps, no step
        assert np.all(jump <= 4 * eps * np.abs(ref.dot(tk)) + 1e-12 * (1 + np.abs(ref(tk)))), jump


def test_reference_range_checks():
    ref = make_reference(smooth_trace())
    ref(0.0), ref(1.0), ref(1.0 + 1e-12)  # ends (and round-off beyond them) are fine
    with pytest.raises(ValueError, match=r"outside its range \[0.0, 1.0\]"):
        ref(1.01)
    with pytest.raises(ValueError, match="outside its range"):
        ref.dot(-0.1)
    with pytest.raises(ValueError, match="outside its range"):
        ref(np.array([0.5, 2.0]))
    with pytest.raises(ValueError, match="outside its range"):
        ref(np.nan)
    with pytest.raises(AttributeError):
        ref.foo = 1
    with pytest.raises(TraceError, match="at least 4"):
        Reference(Trace([0, 1, 2], [[0], [1], [2]], ("a",)))


def test_reference_vectorised_evaluation_is_fast():
    ref = make_reference(smooth_trace(n=2001))
    ts = np.linspace(0.0, 1.0, 5000)
    ref(ts), ref.dot(ts)
    t0 = time.perf_counter()
    for _ in range(10):
        ref(ts)
        ref.dot(ts)
    assert (time.perf_counter() - t0) / 10 < 0.05


def test_smoothing_reduces_noise_variance():
    tr = smooth_trace(n=401)
    noisy = add_noise(tr, 0.05, seed=3)
    raw = make_reference(noisy)
    smoothed = make_reference(noisy, smoothing_sigma=5.0)
    inner = slice(20, -20)  # away from the ends (mode="nearest" biases the edges)
    err_raw = raw.samples.q[inner] - tr.q[inner]
    err_s = smoothed.samples.q[inner] - tr.q[inner]
    assert np.var(err_raw) == pytest.approx(0.05 ** 2, rel=0.2)
    assert np.var(err_s) < 0.2 * np.var(err_raw)
    ts = np.linspace(0.05, 0.95, 500)
    exact = make_reference(tr)
    v_err_raw = np.var(raw(ts)[:, 3:] - exact(ts)[:, 3:])
    v_err_s = np.var(smoothed(ts)[:, 3:] - exact(ts)[:, 3:])
    assert v_err_s < 0.01 * v_err_raw  # the velocity reference benefits even more
    with pytest.raises(ValueError, match="smoothing_sigma"):
        make_reference(noisy, smoothing_sigma=-1.0)


def test_weights_for_measured_joints(robot):
    tr = smooth_trace()
    np.testing.assert_array_equal(make_reference(tr).weights, np.ones(6))
    ref = make_reference(tr, robot, measured_joints=["joint1", "joint3"])
    np.testing.assert_array_equal(ref.weights, [1, 0, 1, 1, 0, 1])
    with pytest.raises(ValueError):
        ref.weights[0] = 0.0
    with pytest.raises(ValueError, match=r"'jiont2'.*did you mean 'joint2'"):
        make_reference(tr, robot, measured_joints=["jiont2"])
    generic = Trace(tr.t, tr.q, ("q1", "q2", "q3"))
    assert make_reference(generic, robot, measured_joints=("joint2",)).weights.tolist() == [0, 1, 0, 0, 1, 0]


def test_reference_converts_measured_coordinates():
    omni_like = load_robot("finger3r", measured_relative_to={"joint2": "joint1"})
    tr = smooth_trace()
    ref = make_reference(tr, omni_like)
    np.testing.assert_allclose(ref.samples.q[:, 1], tr.q[:, 1] - tr.q[:, 0])
    np.testing.assert_allclose(ref(0.25)[:3], [tr_q for tr_q in omni_like.measured_to_model(
        make_reference(tr)(0.25)[:3])], atol=1e-12)
    shuffled = tr.reordered(("joint3", "joint1", "joint2"))
    np.testing.assert_allclose(make_reference(shuffled, omni_like)(0.25), ref(0.25))
    with pytest.raises(TraceError, match="2 joint column"):
        make_reference(Trace(tr.t, tr.q[:, :2], ("joint1", "joint2")), omni_like)
    with pytest.raises(TraceError, match="'elbow' is not a free joint"):
        make_reference(Trace(tr.t, tr.q, ("joint1", "joint2", "elbow")), omni_like)


# --------------------------------------------------------------------------------------------------------
# Property tests of the trace parser
# --------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    """A folder shared by the examples of a property test (function-scoped tmp_path is not allowed)."""
    return tmp_path_factory.mktemp("traces")


names_st = st.lists(
    st.one_of(
        st.from_regex(r"[A-Za-z_][A-Za-z0-9_.\-]{0,12}", fullmatch=True).filter(
            lambda s: s.lower() not in ("t", "time")),
        st.integers(1, 8).map(lambda i: f"q{i}"),  # generic names in any order / incomplete sets
    ),
    min_size=1, max_size=6, unique=True)
value_st = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, allow_subnormal=False)


@st.composite
def traces(draw):
    names = draw(names_st)
    n_samples = draw(st.integers(4, 40))
    t0 = draw(st.floats(-1e3, 1e3, allow_subnormal=False))
    steps = draw(st.lists(st.floats(1e-6, 10.0), min_size=n_samples - 1, max_size=n_samples - 1))
    t = t0 + np.concatenate([[0.0], np.cumsum(steps)])
    assume(np.all(np.diff(t) > 0))
    q = np.array(draw(st.lists(st.lists(value_st, min_size=len(names), max_size=len(names)),
                               min_size=n_samples, max_size=n_samples)))
    return Trace(t, q, names)


@given(tr=traces(), fmt=st.sampled_from(["csv", "npz"]))
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_property_round_trip(tr, fmt, scratch):
    p = scratch / f"rt.{fmt}"
    if fmt == "csv":
        write_trace(p, tr)
    else:
        atomic_savez(p, t=tr.t, q=tr.q, joint_names=np.array(tr.joint_names))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TraceWarning)
        back = read_trace(p)
    assert back.joint_names == tr.joint_names
    assert back.q.shape == tr.q.shape
    np.testing.assert_allclose(back.t, tr.t, rtol=1e-9, atol=0)
    np.testing.assert_allclose(back.q, tr.q, rtol=1e-9, atol=0)


_VALID_CSV = "t,joint1,joint2,joint3\n" + "\n".join(GOOD_ROWS) + "\n"
_JUNK = st.sampled_from([",", "x", "nan", "inf", "\n", "#", "\x00", "é", "-", ".", "e", " ", "1e999", "\r",
                         "t", "joint1", ",,", '"', "0"])


@st.composite
def corrupted_csv(draw):
    text = _VALID_CSV
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["insert", "delete", "replace", "truncate"]))
        i = draw(st.integers(0, len(text)))
        if op == "insert":
            text = text[:i] + draw(_JUNK) + text[i:]
        elif op == "delete":
            text = text[:i] + text[i + draw(st.integers(1, 8)):]
        elif op == "replace":
            text = text[:i] + draw(_JUNK) + text[i + 1:]
        else:
            text = text[:i]
    return text.encode("utf-8") if draw(st.booleans()) else text.encode("utf-8")[: draw(st.integers(0, 200))]


def _read_or_trace_error(p: Path, robot=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TraceWarning)
        try:
            tr = read_trace(p, robot)
        except TraceError as exc:
            assert str(p) in str(exc)
            return None
    assert isinstance(tr, Trace) and tr.n_samples >= 4
    assert np.all(np.isfinite(tr.q)) and np.all(np.diff(tr.t) > 0)
    return tr


@given(data=corrupted_csv(), with_robot=st.booleans())
@settings(max_examples=150, deadline=None)
def test_property_corrupted_csv_raises_trace_error_only(data, with_robot, robot, scratch):
    p = scratch / "corrupt.csv"
    p.write_bytes(data)
    _read_or_trace_error(p, robot if with_robot else None)


@given(data=st.binary(max_size=300), flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)),
                                                      max_size=5))
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_property_corrupted_npz_or_binary_raises_trace_error_only(data, flips, scratch):
    tr = smooth_trace(n=8)
    good = scratch / "good.npz"
    atomic_savez(good, t=tr.t, q=tr.q, joint_names=np.array(tr.joint_names))
    raw = bytearray(good.read_bytes())
    for pos, byte in flips:
        raw[pos % len(raw)] = byte
    p = scratch / "corrupt.npz"
    p.write_bytes(bytes(raw))
    _read_or_trace_error(p)
    p2 = scratch / "random.csv"
    p2.write_bytes(data)
    _read_or_trace_error(p2)
