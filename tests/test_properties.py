"""Property-based tests (hypothesis): the hybrid simulator, the scenario and trace parsers, atomic writes and
determinism.

* Hybrid simulator: for random impulse times and impulses, q is continuous at every tau and the velocity jump
  equals delta exactly (and for plastic impacts the jump is the recorded delta and leaves the tip sliding).
* Parsers: random valid gain/damping vectors load; random wrong lengths fail naming the key and the count;
  reading never modifies the file.
* Results are written atomically: a failure while writing leaves the old file and no temporary file.
* ``simulate_trace`` is deterministic for a seed and different seeds give different noise.

Simulations take ~0.1 s each, so those properties run few examples on a 0.1 s horizon.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from featloc.io.atomic import atomic_write_text
from featloc.io.files import read_trace, write_trace
from featloc.io.scenario_toml import scenario_from_dict
from featloc.io.trace import Trace, TraceWarning
from featloc.model.hybrid import simulate
from featloc.model.scenario import ScenarioError
from featloc.model.system import consistent_state, hybrid_system
from featloc.simulation.simulate import simulate_trace

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
SCEN_DIR = ROOT / "examples" / "scenarios"
SCEN = SCEN_DIR / "ledge_finger3r.toml"

T0, TF, DT = 0.0, 0.1, 0.001
SLOW = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                        HealthCheck.too_slow])
FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


# --------------------------------------------------------------------------------------------------------
# Hybrid simulator
# --------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def system(ledge):
    return hybrid_system(ledge, ledge.sequence)


@pytest.fixture(scope="module")
def x0(ledge, system):
    desired = ledge.controller.desired
    return consistent_state(system.modes[0], np.asarray(ledge.simulation_q0, float),
                            np.asarray(desired.qdot(T0), float))


GRID = np.linspace(T0, TF, int(round((TF - T0) / DT)) + 1)


@st.composite
def impulse_times(draw, k: int = 2, gap: float = 0.005):
    """``k`` strictly increasing times inside (T0, TF), at least ``gap`` apart and from the ends, on or off
    the grid."""
    tau = sorted(draw(st.lists(st.floats(T0 + gap, TF - gap, allow_nan=False), min_size=k, max_size=k)))
    assume(all(b - a >= gap for a, b in zip(tau, tau[1:], strict=False)))
    if draw(st.booleans()):  # exactly on grid points too
        tau = [round(v / DT) * DT for v in tau]
        assume(all(b - a >= gap for a, b in zip(tau, tau[1:], strict=False)))
    return np.array(tau)


deltas = st.lists(st.lists(st.floats(-0.3, 0.3, allow_nan=False), min_size=3, max_size=3),
                  min_size=2, max_size=2).map(np.array)


def _check_jumps(traj, delta, n):
    for k in range(len(traj.tau)):
        xm, xp = traj.x_minus[k], traj.x_plus[k]
        np.testing.assert_array_equal(xp[:n], xm[:n])  # q continuous (exactly: the map only touches v)
        np.testing.assert_allclose(xp[n:] - xm[n:], delta[k], rtol=0, atol=1e-12)
        # the segments agree with the recorded states on both sides of the impulse
        seg_before, seg_after = traj.segments[k], traj.segments[k + 1]
        assert seg_before.t[-1] == pytest.approx(traj.tau[k], abs=0)
        assert seg_after.t[0] == pytest.approx(traj.tau[k], abs=0)
        np.testing.assert_array_equal(seg_before.x[-1], xm)
        np.testing.assert_array_equal(seg_after.x[0], xp)


@SLOW
@given(tau=impulse_times(), delta=deltas)
def test_hybrid_q_continuous_and_velocity_jump_is_delta(system, x0, tau, delta):
    n = system.nx // 2
    traj = simulate(system, x0, tau, delta, GRID)
    _check_jumps(traj, delta, n)
    # the interpolated trajectory: q is continuous across tau and v jumps by delta, up to what the state can
    # change in eps on either side (|xdot| at the ends of the two segments, which can be large just after an
    # impulse that breaks the sliding constraint)
    eps = 1e-8
    for k, t in enumerate(traj.tau):
        before, after = traj.states(np.array([t - eps, t + eps]))
        rate = np.maximum(np.abs(traj.segments[k].f[-1]), np.abs(traj.segments[k + 1].f[0]))
        tol = 4 * eps * rate + 1e-12
        assert np.all(np.abs(after[:n] - before[:n]) <= tol[:n])
        assert np.all(np.abs(after[n:] - before[n:] - delta[k]) <= tol[n:])


@SLOW
@given(tau=impulse_times())
def test_plastic_impacts_jump_by_recorded_delta(system, x0, tau):
    """delta=None: the recorded plastic impulses obey the same jump law and the tip slides along the new
    segment after each impact (normal tip velocity zero)."""
    n = system.nx // 2
    traj = simulate(system, x0, tau, None, GRID)
    _check_jumps(traj, traj.delta, n)
    robot = system.modes[0].robot
    for k, xp in enumerate(traj.x_plus):
        normal = system.modes[k + 1].normal
        v_tip = robot.tip_jacobian(xp[:n])[:3] @ xp[n:]
        assert abs(float(normal @ v_tip)) < 1e-9 * max(1.0, float(np.linalg.norm(v_tip)))


@SLOW
@given(tau=impulse_times(), delta=deltas)
def test_simulate_does_not_modify_its_inputs(system, x0, tau, delta):
    args = (x0.copy(), tau.copy(), delta.copy(), GRID.copy())
    simulate(system, *args)
    for a, b in zip(args, (x0, tau, delta, GRID), strict=True):
        np.testing.assert_array_equal(a, b)


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1))
def test_simulate_trace_deterministic_for_a_seed(ledge, seed):
    kw = dict(tf=0.05, noise=0.01)
    a, truth_a = simulate_trace(ledge, [0.02, 0.035], seed=seed, **kw)
    b, truth_b = simulate_trace(ledge, [0.02, 0.035], seed=seed, **kw)
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(truth_a.delta, truth_b.delta)
    c, _ = simulate_trace(ledge, [0.02, 0.035], seed=seed + 1, **kw)
    assert not np.array_equal(a.q, c.q)
    np.testing.assert_array_equal(a.t, c.t)
    assert np.max(np.abs(a.q - c.q)) < 0.1  # only the noise differs


# --------------------------------------------------------------------------------------------------------
# Scenario parser
# --------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ledge_doc() -> dict:
    return tomllib.loads(SCEN.read_text())


gains = st.floats(0.0, 100.0, allow_nan=False, allow_subnormal=False)


@FAST
@given(kp=st.lists(gains, min_size=3, max_size=3), kd=st.lists(gains, min_size=3, max_size=3),
       damping=st.lists(gains, min_size=3, max_size=3))
def test_scenario_valid_vectors_load(ledge_doc, kp, kd, damping):
    doc = {**ledge_doc, "controller": {**ledge_doc["controller"], "kp": kp, "kd": kd},
           "robot": {**ledge_doc["robot"], "damping": damping}}
    sc = scenario_from_dict(doc, SCEN_DIR, "p.toml")
    np.testing.assert_array_equal(sc.controller.kp, kp)
    np.testing.assert_array_equal(sc.controller.kd, kd)
    np.testing.assert_array_equal(sc.robot.damping, damping)


@FAST
@given(key=st.sampled_from(["kp", "kd", "damping"]), n=st.integers(0, 8).filter(lambda n: n != 3))
def test_scenario_wrong_vector_length_names_key_and_count(ledge_doc, key, n):
    section = "robot" if key == "damping" else "controller"
    doc = {**ledge_doc, section: {**ledge_doc[section], key: [0.1] * n}}
    before = repr(doc)
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(doc, SCEN_DIR, "p.toml")
    msg = str(info.value)
    assert msg.startswith(f"p.toml: [{section}] {key}: expected 3 numbers"), msg
    assert f"got {n}" in msg and "joint1, joint2, joint3" in msg
    assert repr(doc) == before  # the parsed document is not modified


@FAST
@given(key=st.text(st.characters(min_codepoint=97, max_codepoint=122), min_size=1, max_size=10))
def test_scenario_unknown_controller_key(ledge_doc, key):
    assume(key not in ledge_doc["controller"] and key not in ("kind", "kp", "kd", "gravity_compensation", "desired"))
    doc = {**ledge_doc, "controller": {**ledge_doc["controller"], key: 1}}
    with pytest.raises(ScenarioError, match=rf"^p\.toml: \[controller\] {key}: unknown key"):
        scenario_from_dict(doc, SCEN_DIR, "p.toml")


# --------------------------------------------------------------------------------------------------------
# Trace parser: reading never modifies the file; writing is atomic
# --------------------------------------------------------------------------------------------------------

angles = st.floats(-3.0, 3.0, allow_nan=False, allow_subnormal=False)


@st.composite
def small_traces(draw):
    n = draw(st.integers(4, 20))
    steps = draw(st.lists(st.floats(1e-4, 0.1), min_size=n - 1, max_size=n - 1))
    t = np.concatenate([[0.0], np.cumsum(steps)])
    assume(np.all(np.diff(t) > 0))
    q = np.array(draw(st.lists(st.lists(angles, min_size=3, max_size=3), min_size=n, max_size=n)))
    return Trace(t, q, ("joint1", "joint2", "joint3"))


@FAST
@given(tr=small_traces(), order=st.permutations([0, 1, 2]))
def test_read_trace_never_modifies_and_reorders_by_name(tmp_path, ledge, tr, order):
    names = tuple(tr.joint_names[i] for i in order)
    p = tmp_path / "t.csv"
    write_trace(p, tr.reordered(names))
    before, mtime = p.read_bytes(), p.stat().st_mtime_ns
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TraceWarning)
        back = read_trace(p, ledge.robot)
    assert p.read_bytes() == before and p.stat().st_mtime_ns == mtime
    assert back.joint_names == ledge.robot.joint_names
    np.testing.assert_allclose(back.q, tr.q, rtol=1e-9, atol=1e-12)
    assert [f.name for f in tmp_path.iterdir()] == ["t.csv"]  # no temporary files left


@FAST
@given(old=st.text(max_size=200), new=st.text(max_size=200))
def test_atomic_write_failure_keeps_old_file(tmp_path, monkeypatch, old, new):
    p = tmp_path / "result.json"
    atomic_write_text(p, old)
    with monkeypatch.context() as m:
        def broken_fsync(fd):
            raise OSError(28, "No space left on device")

        m.setattr(os, "fsync", broken_fsync)
        with pytest.raises(OSError):
            atomic_write_text(p, new)
    assert p.read_bytes() == old.encode("utf-8")  # bytes: read_text would translate a "\r"
    assert [f.name for f in tmp_path.iterdir()] == ["result.json"]
    atomic_write_text(p, new)
    assert p.read_bytes() == new.encode("utf-8")
