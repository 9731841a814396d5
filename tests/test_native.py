"""Native kernels (featloc/backend/cpp/kernels.cpp): the same numbers as the Python reference path, and their own
derivatives against finite differences.  These tests fail, not skip, when the kernels cannot be built: set
FEATLOC_NATIVE=0 to run the suite on the Python path alone."""

from __future__ import annotations

import fnmatch
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import fd_jacobian

from featloc.backend import native as _native
from featloc.backend.python import PYTHON
from featloc.backend.select import backend_of
from featloc.estimation.adjoints import sensitivities
from featloc.estimation.problem import build_problem
from featloc.estimation.reference import make_reference
from featloc.model.dynamics import JointPD, ModeDynamics, desired_arrays
from featloc.model.hybrid import simulate
from featloc.model.scenario import Mode
from featloc.simulation.simulate import simulate_trace

pytestmark = pytest.mark.skipif(_native.mode_setting() == "off", reason="FEATLOC_NATIVE=0: Python path only")


@pytest.fixture(scope="module")
def lib():
    return _native.load()


def _modes(ledge, gravity: bool):
    ctrl = JointPD.from_spec(ledge.controller)
    ctrl = JointPD(ctrl.kp, ctrl.kd, ctrl.desired, gravity)
    modes = [ModeDynamics.from_mode(ledge.robot, m, ctrl, ledge.contact) for m in ledge.modes.values()]
    modes.append(ModeDynamics.from_mode(ledge.robot, Mode("off", 20.0, 0.3, contact=False), ctrl, ledge.contact))
    return modes


def _states(ledge, k: int, seed: int):
    rng = np.random.default_rng(seed)
    q0 = ledge.simulation_q0
    return [np.concatenate((q0 + 0.05 * rng.standard_normal(q0.size), 0.5 * rng.standard_normal(q0.size)))
            for _ in range(k)]


@pytest.mark.parametrize("gravity", [False, True])
def test_point_quantities_match_python(lib, ledge, gravity):
    """f, D1f, D2f and D1^2 a (forward and central differences) in every contact mode and in flight."""
    t = 0.17
    for md in _modes(ledge, gravity):
        native = _native.NativeRobot(lib, ledge.robot)
        ws = md.workspace()
        n = md.nv
        qd, qd_dot = desired_arrays(md.controller.desired, np.array([t]))
        for x in _states(ledge, 2, seed=5):
            f, A, ft = md.derivatives(x, t, ws)
            for central in (False, True):
                fn, An, ftn, Tn = native.point(md.native_params(), x, qd[0], qd_dot[0], second=True,
                                               central=central, fd_step=md.fd_step)
                assert np.allclose(fn, md.f(x, t, ws), rtol=1e-11, atol=1e-11)
                assert np.max(np.abs(An - A)) < 1e-10 * np.max(np.abs(A))
                assert np.max(np.abs(ftn - ft)) < 1e-10 * max(np.max(np.abs(ft)), 1.0)
                T = md.second_derivative(x, t, ws, A=A, central=central)
                assert np.max(np.abs(Tn - T)) < 1e-7 * np.max(np.abs(T))
                assert Tn.shape == (n, 2 * n, 2 * n)


def test_point_without_second_derivatives_reuses_its_buffers_and_gives_the_same_numbers(lib, ledge):
    """point() runs on buffers and a mode-parameter pointer it made once (the relaxation calls it at every Heun
    stage): f, D1f and D2f are the same bit for bit with D1^2 a asked or not, every result is a copy the next call
    leaves alone, and a caller's parameters are read afresh (an array it writes into, a list)."""
    t = 0.17
    modes = _modes(ledge, True)
    native = _native.NativeRobot(lib, ledge.robot)
    backend = _native.NativeBackend(lib, ledge.robot)
    qd, qd_dot = desired_arrays(modes[0].controller.desired, np.array([t]))
    x1, x2 = _states(ledge, 2, seed=7)
    for md in modes:
        params = md.native_params()
        f, A, ft, _ = native.point(params, x1, qd[0], qd_dot[0])
        f2, A2, ft2, T = native.point(params, x1, qd[0], qd_dot[0], second=True, fd_step=md.fd_step)
        assert np.array_equal(f, f2) and np.array_equal(A, A2) and np.array_equal(ft, ft2) and T is not None
        g, _, _, _ = native.point(params, x2, qd[0], qd_dot[0], derivatives=False)
        assert np.array_equal(f, f2) and not np.array_equal(f, g)  # the first result was not overwritten
        assert np.array_equal(g, native.point(list(params), x2, qd[0], qd_dot[0], derivatives=False)[0])
        assert np.array_equal(backend.point(md, x1, t, md.workspace())[1], A)  # its cached parameters
    md = modes[0]
    params = md.native_params()
    base = native.point(params, x1, qd[0], qd_dot[0])[0]
    params[-1] *= 3.0  # a caller's array written into between calls: a velocity gain, which moves f
    assert not np.array_equal(native.point(params, x1, qd[0], qd_dot[0])[0], base)


def test_native_derivatives_match_finite_differences(lib, ledge):
    """The native D1f and D2f against central differences of the native f, D1^2 a against those of its D1f."""
    native = _native.NativeRobot(lib, ledge.robot)
    md = _modes(ledge, False)[1]
    n = md.nv
    t = 0.21
    x = _states(ledge, 1, seed=9)[0]
    des = md.controller.desired

    def at(y, tt):
        qd, qd_dot = desired_arrays(des, np.array([tt]))
        return native.point(md.native_params(), y, qd[0], qd_dot[0], second=True, central=True,
                            fd_step=md.fd_step)

    f, A, ft, T = at(x, t)
    A_fd = fd_jacobian(lambda y: at(y, t)[0], x, 1e-6)
    assert np.max(np.abs(A - A_fd)) < 1e-6 * np.max(np.abs(A))
    ft_fd = (at(x, t + 1e-6)[0] - at(x, t - 1e-6)[0]) / 2e-6
    assert np.max(np.abs(ft - ft_fd)) < 1e-6 * max(np.max(np.abs(ft)), 1.0)
    T_fd = fd_jacobian(lambda y: at(y, t)[1][n:], x, 1e-5)
    assert np.max(np.abs(T - T_fd)) < 1e-6 * np.max(np.abs(T_fd))


@pytest.fixture(scope="module")
def problem_pair(ledge):
    """The Section III problem on a noisy trace, built twice: native and Python workspaces."""
    trace, truth = simulate_trace(ledge, ledge.simulation.tau, noise=0.01, seed=3)
    ref = make_reference(trace, ledge.robot, smoothing_sigma=5)
    pb = build_problem(ledge, ref)
    p = pb.pack(truth.tau + np.array([0.004, -0.003]), truth.delta * 1.1)
    return pb, p


def _python_ws(pb, monkeypatch):
    monkeypatch.setenv("FEATLOC_NATIVE", "0")
    ws = pb.system.workspace()
    assert backend_of(ws.dynamics) is PYTHON
    monkeypatch.undo()
    return ws


def test_trajectory_and_cost_match_python(problem_pair, monkeypatch):
    pb, p = problem_pair
    ws_py = _python_ws(pb, monkeypatch)
    ws_nat = pb.system.workspace()
    assert backend_of(ws_nat.dynamics).name == "native"
    a = pb.trajectory(p, ws_nat)
    b = pb.trajectory(p, ws_py)
    for sa, sb in zip(a.segments, b.segments, strict=True):
        assert np.max(np.abs(sa.x - sb.x)) < 1e-10 * np.max(np.abs(sb.x))
        assert np.max(np.abs(sa.f - sb.f)) < 1e-9 * np.max(np.abs(sb.f))
    assert abs(a.cost - b.cost) < 1e-10 * b.cost
    # plastic impacts (the simulator's truth) go through the native segments too
    tau = np.array([0.25, 0.33])
    pa = simulate(pb.system, pb.initial_state(p), tau, None, pb.grid, ws=ws_nat)
    pb_ = simulate(pb.system, pb.initial_state(p), tau, None, pb.grid, ws=ws_py)
    assert np.allclose(pa.delta, pb_.delta, rtol=1e-9, atol=1e-12)


def test_first_segment_reuse_is_exact(problem_pair):
    """The line search's trials reuse the first segment's flow (hybrid._head_segment): whatever the workspace
    integrated before, a trajectory is bit for bit what a fresh workspace gives, and its first segment is one
    kernel pass over the same nodes."""
    pb, p = problem_pair
    ws = pb.system.workspace()
    nat, mode = backend_of(ws.dynamics).robot, pb.system.modes[0]
    for tau1 in (0.25, 0.2, 0.31, 0.0004, 0.2405, 0.25):  # shorter, longer, inside the first step, on a node
        q = p.copy()
        q[0] = tau1
        a = pb.trajectory(q, ws)
        b = pb.trajectory(q, pb.system.workspace())
        assert a.cost == b.cost
        for sa, sb in zip(a.segments, b.segments, strict=True):
            for name in ("t", "x", "f", "xr_nodes", "xr_mid"):
                assert np.array_equal(getattr(sa, name), getattr(sb, name)), (tau1, name)
        s0 = a.segments[0]
        mids = s0.t[:-1] + 0.5 * s0.h
        X, F, _, ok = nat.simulate(mode.native_params(), s0.t, desired_arrays(mode.controller.desired, s0.t)[0],
                                   desired_arrays(mode.controller.desired, mids)[0], pb.x0, pb.reference(s0.t),
                                   pb.reference(mids), pb.loss.weights)
        assert ok and np.array_equal(X, s0.x) and np.array_equal(F, s0.f)
        J = 0.0  # one kernel pass per segment, summed as hybrid._integrate sums them
        for i, seg in enumerate(a.segments):
            md = pb.system.modes[i]
            mids = seg.t[:-1] + 0.5 * seg.h
            J += nat.simulate(md.native_params(), seg.t, desired_arrays(md.controller.desired, seg.t)[0],
                              desired_arrays(md.controller.desired, mids)[0], seg.x[0], pb.reference(seg.t),
                              pb.reference(mids), pb.loss.weights)[2]
        assert a.cost == J, (tau1, a.cost - J)
    # another x0 (estimated) is another flow
    import dataclasses

    pbx = dataclasses.replace(pb, estimate_x0=True)
    q = np.concatenate((p, pb.x0 + 0.01))
    assert pbx.trajectory(q, ws).cost == pbx.trajectory(q, pb.system.workspace()).cost
    assert pbx.trajectory(q, ws).cost != pb.trajectory(p, ws).cost


def test_simulate_many_is_each_lone_simulation_on_two_threads(problem_pair, monkeypatch):
    """Independent simulations spread over two threads (the first guesses of detection): each result is what a
    lone simulate in a fresh workspace gives, bit for bit, in the order asked, with a rejected case's exception
    in its place, and both threads ran some."""
    import threading

    from featloc.model import hybrid

    pb, p = problem_pair
    tau, delta = pb.split(p)
    cases = [(tau + d, None) for d in (0.0, 0.003, -0.012, 0.021, 0.0004)] + [(tau, delta), (tau[::-1], None),
                                                                                (tau + 0.006, delta * 0.9)]
    lone = hybrid.simulate
    threads = set()

    def recorded(*args, **kwargs):
        threads.add(threading.get_ident())
        return lone(*args, **kwargs)

    monkeypatch.setenv("FEATLOC_THREADS", "2")
    monkeypatch.setattr(hybrid, "simulate", recorded)
    out = hybrid.simulate_many(pb.system, [(pb.x0, t, d) for t, d in cases], pb.grid, pb.reference, pb.loss)
    assert len(threads) == 2 and len(out) == len(cases)
    for (t, d), got in zip(cases, out, strict=True):
        if np.any(np.diff(t) <= 0):
            assert isinstance(got, ValueError) and "strictly increasing" in str(got)
            continue
        want = lone(pb.system, pb.x0, t, d, pb.grid, pb.reference, pb.loss, pb.system.workspace())
        assert got.cost == want.cost and np.array_equal(got.delta, want.delta)
        for sa, sb in zip(got.segments, want.segments, strict=True):
            assert np.array_equal(sa.x, sb.x) and np.array_equal(sa.t, sb.t)


@pytest.mark.slow
@pytest.mark.parametrize("accurate", [False, True])
def test_gradient_and_hessian_match_python(problem_pair, monkeypatch, accurate):
    pb, p = problem_pair
    ws_py = _python_ws(pb, monkeypatch)
    ws_nat = pb.system.workspace()
    results = []
    for ws in (ws_nat, ws_py):
        traj = pb.trajectory(p, ws)
        results.append(sensitivities(pb.system, traj, pb.reference, pb.weights, ws=ws, accurate=accurate,
                                     initial_state=True))
    a, b = results
    assert np.max(np.abs(a.grad - b.grad)) < 1e-8 * np.max(np.abs(b.grad))
    assert np.max(np.abs(a.hess - b.hess)) < 1e-7 * np.max(np.abs(b.hess))
    assert np.max(np.abs(a.Phi - b.Phi)) < 1e-9 * np.max(np.abs(b.Phi))


def test_settings_and_build_errors(tmp_path, monkeypatch):
    monkeypatch.setenv("FEATLOC_NATIVE", "sometimes")
    with pytest.raises(_native.NativeSettingError, match="FEATLOC_NATIVE='sometimes'"):
        _native.mode_setting()
    monkeypatch.setenv("FEATLOC_THREADS", "0")
    with pytest.raises(_native.NativeSettingError, match="FEATLOC_THREADS"):
        _native.threads()
    # through the command line: one line, exit status 2 (an input error), no traceback
    from featloc.cli.main import main

    assert main(["native"]) == 2
    monkeypatch.delenv("FEATLOC_THREADS")
    # a broken compiler: a clear error, no library left in the cache
    monkeypatch.setenv("FEATLOC_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.raises(_native.NativeUnavailableError, match="no-such-compiler"):
        _native.build(verbose=False)
    assert not list(tmp_path.glob("*.so"))
    monkeypatch.delenv("CXX")
    # a cache folder that cannot be created: a clear error too
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("FEATLOC_CACHE_DIR", str(blocker / "cache"))
    with pytest.raises(_native.NativeUnavailableError, match="FEATLOC_CACHE_DIR"):
        _native.build(verbose=False)


def _fake_environment(tmp_path: Path, monkeypatch) -> None:
    """Point _native at a second 'environment': the same Pinocchio, Eigen, compiler and sources, reached through
    other paths (another venv's prefix, an installed package's folder, another name of the compiler)."""
    prefix, eigen = _native._pinocchio_prefix(), _native._eigen_include(_native._pinocchio_prefix())
    other = tmp_path / "venvB" / "lib" / "python3.11" / "site-packages"
    (other / "cmeel.prefix").mkdir(parents=True)
    for name in ("include", "lib"):
        (other / "cmeel.prefix" / name).symlink_to(prefix / name)
    (other / "eigen3").symlink_to(eigen)
    shutil.copytree(_native.SOURCE, other / "featloc" / "backend" / "cpp")
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "c++").symlink_to(Path(_native._compiler()).resolve())
    monkeypatch.setattr(_native, "_pinocchio_prefix", lambda: other / "cmeel.prefix")
    monkeypatch.setattr(_native, "_eigen_include", lambda prefix: other / "eigen3")
    monkeypatch.setattr(_native, "SOURCE", other / "featloc" / "backend" / "cpp")
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "venvB"))
    monkeypatch.setenv("CXX", str(tmp_path / "bin" / "c++"))


def test_cache_key_does_not_depend_on_the_environment_path(tmp_path, monkeypatch):
    """Every venv with the same sources, Pinocchio and compiler shares one build: the key (the cached library's
    name) leaves out the venv's and the package's paths; it changes with the sources and Pinocchio's version."""
    import pinocchio

    key = _native.cache_key()
    assert _native.library_path().name == f"featloc_native_{key}.so"
    _fake_environment(tmp_path, monkeypatch)
    assert str(_native._pinocchio_prefix()).startswith(str(tmp_path))
    assert _native.cache_key() == key
    # the library names libpinocchio without a path: no venv's lib folder is baked in
    link = " ".join(_native.link_command(Path("obj"), Path("out.so")))
    assert "rpath" not in link and str(tmp_path) in link
    # but it is a key: another source, or another Pinocchio, is another build
    unit = _native.SOURCE / "sweeps.cpp"
    original = tmp_path / "sweeps.cpp.orig"
    shutil.copy(unit, original)
    unit.write_text(unit.read_text() + "\n// changed\n")
    assert _native.cache_key() != key
    shutil.copy(original, unit)
    assert _native.cache_key() == key
    monkeypatch.setattr(pinocchio, "__version__", "0.0.1")
    assert _native.cache_key() != key


_FAKE_CXX = """#!/bin/sh
case "$1" in --version) echo "fake c++ 1.0"; exit 0;; -dumpmachine) echo fake-linux; exit 0;; esac
out=""; prev=""; unit=link
for a in "$@"; do [ "$prev" = "-o" ] && out="$a"; [ "$prev" = "-c" ] && unit=$(basename "$a"); prev="$a"; done
echo "start $unit $(date +%s.%N)" >> "$FAKE_LOG"
if [ "$unit" != link ]; then sleep 0.8; fi
if [ "$unit" = "$FAKE_FAIL" ]; then echo "$unit:1:1: error: boom" >&2; exit 1; fi
: > "$out"
echo "end $unit $(date +%s.%N)" >> "$FAKE_LOG"
"""


@pytest.mark.slow
def test_build_compiles_in_parallel_with_progress(tmp_path, monkeypatch, capsys):
    """The translation units compile at once, then link; each start and end is a line on stderr, with a
    heartbeat while they run; a failing unit is named, ends the build and leaves nothing in the cache."""
    cxx = tmp_path / "fake-c++"
    cxx.write_text(_FAKE_CXX)
    cxx.chmod(0o755)
    log = tmp_path / "log"
    monkeypatch.setenv("CXX", str(cxx))
    monkeypatch.setenv("FAKE_LOG", str(log))
    monkeypatch.setenv("FEATLOC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(_native, "HEARTBEAT_S", 0.3)
    path = _native.build(verbose=True)
    assert path.is_file() and path.parent == tmp_path / "cache"
    events = [line.split() for line in log.read_text().splitlines()]
    units = [name for name, _ in _native.UNITS]
    starts = {u: float(t) for kind, u, t in events if kind == "start"}
    ends = {u: float(t) for kind, u, t in events if kind == "end"}
    assert set(starts) == set(units) | {"link"}
    assert max(starts[u] for u in units) < min(ends[u] for u in units)  # all running at once
    assert starts["link"] >= max(ends[u] for u in units)
    err = capsys.readouterr().err
    assert "compiling the native kernels once" in err
    for i, u in enumerate(units, 1):
        assert f"[{i}/{len(units)}] compiling {u}" in err
        assert re.search(rf"\] {re.escape(u)} compiled in \d+ s", err)
    assert "still compiling" in err and "native kernels built in" in err
    # cached now: no second build
    assert _native.build(verbose=True) == path and capsys.readouterr().err == ""
    # a unit that does not compile
    monkeypatch.setenv("FEATLOC_CACHE_DIR", str(tmp_path / "cache2"))
    monkeypatch.setenv("FAKE_FAIL", "dynamics.cpp")
    with pytest.raises(_native.NativeUnavailableError, match=r"compiling dynamics.cpp failed \(exit 1\):\n.*boom"):
        _native.build(verbose=False)
    assert [p.name for p in (tmp_path / "cache2").iterdir()] == [".build.lock"]
    # another process holds the build lock: say so, then build once it is released
    import fcntl
    import threading

    (tmp_path / "cache3").mkdir()
    held = open(tmp_path / "cache3" / ".build.lock", "w")
    fcntl.flock(held, fcntl.LOCK_EX)
    threading.Timer(0.5, held.close).start()
    monkeypatch.setenv("FEATLOC_CACHE_DIR", str(tmp_path / "cache3"))
    monkeypatch.delenv("FAKE_FAIL")
    assert _native.build(verbose=True).is_file()
    assert "waiting for another process" in capsys.readouterr().err


def test_sources_ship_as_package_data():
    """A non-editable install has the C++ files only if pyproject's package data names them."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib
    root = Path(__file__).resolve().parent.parent
    globs = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"][
        "featloc.backend"]
    package = Path(_native.__file__).parent
    files = sorted(p.relative_to(package).as_posix() for p in _native._sources())
    assert len(files) == len(_native.UNITS) + len(_native.HEADERS)
    for f in files:
        assert any(fnmatch.fnmatch(f, g) for g in globs), f"{f} is not package data"
