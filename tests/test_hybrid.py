"""Impulsive hybrid trajectories: the impulse map, exact stepping to tau, smoothness of J in tau, RK4 order."""

from __future__ import annotations

import numpy as np
import pytest

from featloc.estimation.problem import build_problem
from featloc.estimation.reference import make_reference
from featloc.model.grid import refine_grid
from featloc.model.system import hybrid_system


def test_impulse_map_and_continuity(ledge, ledge_trace):
    trace, truth = ledge_trace
    system = hybrid_system(ledge, ledge.sequence)
    from featloc.model.hybrid import simulate

    delta = np.array([[0.1, -0.5, 2.0], [0.0, 0.2, -0.3]])
    tau = np.array([0.2473, 0.3311])  # off the 1 ms grid
    traj = simulate(system, truth.x0, tau, delta, trace.t)
    n = 3
    for k in range(2):
        assert traj.segments[k].t[-1] == tau[k] and traj.segments[k + 1].t[0] == tau[k]
        assert np.array_equal(traj.x_minus[k][:n], traj.x_plus[k][:n])  # q continuous
        assert np.allclose(traj.x_plus[k][n:] - traj.x_minus[k][n:], delta[k], atol=1e-15)  # jump = delta


def test_cost_is_smooth_in_tau_across_grid_points(ledge, ledge_trace):
    trace, truth = ledge_trace
    ref = make_reference(trace, ledge.robot)
    pb = build_problem(ledge, ref, substeps=1)
    base = np.concatenate((truth.tau, truth.delta.ravel()))
    taus = 0.247 + np.linspace(-2.5e-3, 2.5e-3, 41)  # crosses several sample instants
    J = []
    for t in taus:
        p = base.copy()
        p[0] = t
        J.append(pb.cost(p))
    J = np.array(J)
    # second differences stay small and regular: no jumps where tau crosses a node
    d2 = np.diff(J, 2)
    assert np.max(np.abs(d2)) < 20 * np.median(np.abs(d2)) + 1e-12


def test_rk4_converges_at_fourth_order(ledge, ledge_trace):
    trace, truth = ledge_trace
    system = hybrid_system(ledge, ledge.sequence)
    from featloc.model.hybrid import simulate

    t = trace.t[:101]
    ends = []
    for sub in (1, 2, 4, 16):
        traj = simulate(hybrid_system(ledge, ("flat",)), truth.x0, [], None, refine_grid(t, sub))
        ends.append(traj.segments[-1].x[-1])
    e1 = np.linalg.norm(ends[0] - ends[-1])
    e2 = np.linalg.norm(ends[1] - ends[-1])
    e4 = np.linalg.norm(ends[2] - ends[-1])
    assert e1 / e2 > 10 and e2 / e4 > 10  # ~16 for a 4th-order method
    assert system.n_impulses == 2


def test_simulate_many_on_the_python_path_runs_in_the_callers_thread(ledge, ledge_trace, monkeypatch):
    """The Python path holds the GIL, so simulate_many runs its cases one by one in the caller's thread (no
    pool), each what a lone simulate gives, a rejected case's exception in its place."""
    import threading

    from featloc.model import hybrid

    trace, truth = ledge_trace
    system = hybrid_system(ledge, ledge.sequence)
    grid = trace.t[:121]
    cases = [(np.array([0.05, 0.09]), None), (np.array([0.09, 0.05]), None), (np.array([0.06, 0.1]), truth.delta)]
    lone, seen = hybrid.simulate, set()

    def recorded(*args, **kwargs):
        seen.add(threading.get_ident())
        return lone(*args, **kwargs)

    monkeypatch.setenv("FEATLOC_THREADS", "2")
    monkeypatch.setattr(hybrid, "simulate", recorded)
    out = hybrid.simulate_many(system, [(truth.x0, t, d) for t, d in cases], grid, backend="python")
    assert seen == {threading.get_ident()}
    assert isinstance(out[1], ValueError)
    for i in (0, 2):
        want = lone(system, truth.x0, cases[i][0], cases[i][1], grid, ws=system.workspace("python"))
        assert np.array_equal(out[i].segments[-1].x, want.segments[-1].x)
        assert np.array_equal(out[i].x_plus, want.x_plus)


def test_map_on_threads_keeps_the_order_one_thread_per_workspace_and_raises():
    """Results in the items' order, item i on workspace i % n, each workspace used by one thread only; an
    exception of the function reaches the caller; no workspace is refused."""
    import threading

    from featloc.util import map_on_threads

    spaces = [[], [], []]

    def fn(space, item):
        space.append((item, threading.get_ident()))
        return item * item

    assert map_on_threads(fn, range(10), spaces) == [i * i for i in range(10)]
    for k, space in enumerate(spaces):
        assert [i for i, _ in space] == list(range(k, 10, 3)) and len({t for _, t in space}) == 1
    assert map_on_threads(fn, [], spaces) == []

    def boom(space, item):
        if item == 4:
            raise FloatingPointError("diverged")
        return item

    with pytest.raises(FloatingPointError, match="diverged"):
        map_on_threads(boom, range(6), spaces[:2])
    with pytest.raises(ValueError, match="at least one workspace"):
        map_on_threads(fn, [1], [])
