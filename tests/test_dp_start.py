"""The global first guess of the impulse times (featloc.detection.hypotheses.dp_start): dynamic programming over
the switch times on the plastic-impact cost, checked against exhaustive search and known truth."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from conftest import LEDGE

import featloc
from featloc.detection import DetectionError
from featloc.detection.detector import detection_reference
from featloc.detection.hypotheses import dp_start, start_costs

SURFACES = LEDGE.parent / "surfaces"


def _base_joint_only(sc):
    """Partial kinematics: only the first joint measured, so the tip path is unknown."""
    base = sc.robot.joint_names[0]
    return sc.replace(measurement=dataclasses.replace(sc.measurement, measured_joints=(base,)))


@pytest.fixture(scope="module")
def blind_ledge(ledge, ledge_trace):
    sc = _base_joint_only(ledge)
    trace, truth = ledge_trace
    return sc, detection_reference(sc, trace), truth


def test_dp_start_cost_is_the_cost_of_its_schedule_and_the_modes_last_min_segment(blind_ledge):
    """The cost the recursion adds up is the plastic-impact cost of the schedule it returns, simulated in one
    pass; every mode lasts at least ``min_segment``; the times are on the candidate grid."""
    sc, ref, truth = blind_ledge
    cost, tau = dp_start(sc, ref, sc.sequence, step=0.005, min_segment=0.02)
    again = start_costs(sc, ref, sc.sequence, {"dp": tau})["dp"][0]
    assert cost == pytest.approx(again, rel=1e-9)
    bounds = np.concatenate(([ref.t0], tau, [ref.tf]))
    assert np.all(np.diff(bounds) >= 0.02 - 1e-9), tau
    # the truth is found from nothing but the trace and the sequence, to the grid's spacing
    assert np.all(np.abs(tau - truth.tau) <= 0.005), (tau, truth.tau)


def test_dp_start_is_the_exhaustive_minimum_with_one_switch():
    """With one switch no path is dropped, so the recursion is exact: the grid's argmin of the cost (a friction
    change, which no velocity jump marks)."""
    sc = _base_joint_only(featloc.load_scenario(SURFACES / "friction_finger3r.toml"))
    trace, truth = featloc.simulate_trace(sc, sc.simulation.tau, noise=0.005, seed=1)
    ref = detection_reference(sc, trace)
    cost, tau = dp_start(sc, ref, sc.sequence, step=0.01, min_segment=0.015)
    grid = np.asarray(ref.samples.t)
    cand = np.unique(np.clip(np.searchsorted(grid, np.arange(ref.t0 + 0.015, ref.tf - 0.015 + 1e-12, 0.01)), 1,
                             grid.size - 2))
    costs = start_costs(sc, ref, sc.sequence, {float(grid[c]): np.array([grid[c]]) for c in cand})
    best = min(costs, key=lambda k: costs[k][0])
    assert tau[0] == pytest.approx(best) and cost == pytest.approx(costs[best][0], rel=1e-9)
    assert abs(tau[0] - truth.tau[0]) <= 0.01


@pytest.mark.slow
def test_dp_start_is_no_costlier_than_an_exhaustive_search_of_two_switches(blind_ledge):
    """With two switches the recursion keeps only the cheapest path to each candidate; on the ledge it still
    finds the exhaustive search's minimum over the same grid."""
    sc, ref, _ = blind_ledge
    step, gap = 0.02, 0.015
    cost, tau = dp_start(sc, ref, sc.sequence, step=step, min_segment=gap)
    grid = np.asarray(ref.samples.t)
    cand = grid[np.unique(np.clip(np.searchsorted(grid, np.arange(ref.t0 + gap, ref.tf - gap + 1e-12, step)), 1,
                                  grid.size - 2))]
    pairs = {(a, b): np.array([a, b]) for a, b in itertools.combinations(cand, 2) if b - a >= gap}
    costs = start_costs(sc, ref, sc.sequence, pairs)
    assert cost <= min(v[0] for v in costs.values()) * (1 + 1e-9)


def test_dp_start_without_a_minimum_segment_keeps_the_switches_apart(blind_ledge):
    sc, ref, _ = blind_ledge
    _, tau = dp_start(sc, ref, sc.sequence, step=0.02, min_segment=0.0)
    assert np.all(np.diff(tau) > 0) and ref.t0 < tau[0] and tau[-1] < ref.tf


def test_dp_start_says_when_no_schedule_fits(blind_ledge):
    sc, ref, _ = blind_ledge
    with pytest.raises(DetectionError, match="no schedule of 2 switches"):
        dp_start(sc, ref, sc.sequence, min_segment=0.15)  # three modes of 0.15 s in a 0.38 s trace
    with pytest.raises(DetectionError, match="0 candidate times for 2 switches"):
        dp_start(sc, ref, sc.sequence, min_segment=0.2)
    with pytest.raises(DetectionError, match="step must be > 0"):
        dp_start(sc, ref, sc.sequence, step=0.0)


def test_fit_starts_keeps_the_fit_of_least_cost_and_tries_on_while_it_has_not_converged(monkeypatch):
    """The cheapest start and the cheapest of the other kind are both fitted and the cheaper fit kept, even one
    that did not converge; while the kept fit has not converged the remaining starts are fitted in the order of
    their plastic-impact cost, a cheaper fit replacing it, until one has converged."""
    from types import SimpleNamespace

    import featloc.detection.detector as detector

    order = {"dynamic programming": 1.0, "a": 2.0, "b": 3.0, "c": 4.0}  # plastic-impact costs of the starts
    fits = {"dynamic programming": (5.0, False), "a": (4.0, False), "b": (3.0, True), "c": (1.0, True)}

    def refined(scenario, reference, seq, candidates, pool):
        name = min(candidates, key=order.get)
        return np.array([order[name]]), np.zeros((1, 3)), name + ", refined per feature"

    monkeypatch.setattr(detector, "_refined_start", refined)
    monkeypatch.setattr(detector, "start_costs",
                        lambda sc, ref, seq, st: {k: (order[k], v, None) for k, v in st.items()})
    fitted = []

    def fit(tau, delta):
        name = next(k for k, v in order.items() if v == tau[0])
        fitted.append(name)
        cost, converged = fits[name]
        return SimpleNamespace(cost=cost, converged=converged)

    starts = {k: np.array([v]) for k, v in order.items()}
    result = SimpleNamespace(start_tau0=np.array([1.0]), start_delta0=np.zeros((1, 3)),
                             start="dynamic programming, refined per feature")
    detector._fit_starts(result, fit, None, None, ("x", "y"), starts, None)
    # the global start, the cheapest other ("a": cheaper, not converged, kept), then "b" (converged): stop
    assert fitted == ["dynamic programming", "a", "b"]
    assert result.localization.cost == 3.0 and result.start.startswith("b, refined per feature")
    assert "did not converge" in result.start
    # a converged first fit of least cost is kept after the other kind's fit, and nothing else is fitted
    fits["dynamic programming"] = (0.5, True)
    fitted.clear()
    result.start, result.start_tau0 = "dynamic programming, refined per feature", np.array([1.0])
    detector._fit_starts(result, fit, None, None, ("x", "y"), starts, None)
    assert fitted == ["dynamic programming", "a"] and result.localization.cost == 0.5


def test_dp_start_and_start_costs_on_two_threads_are_what_one_gives(blind_ledge, monkeypatch):
    """Each switch's flows of the recursion, and the first guesses' simulations, run on the backend's threads,
    each with a workspace (and its kernels' handle) of its own: the schedule, its cost and every guess's cost are
    those of one thread, bit for bit."""
    sc, ref, truth = blind_ledge
    guesses = {f"+{d}": truth.tau + d for d in (-0.02, -0.004, 0.0, 0.003, 0.011, 0.03)}
    out = {}
    for threads in ("1", "2"):
        monkeypatch.setenv("FEATLOC_THREADS", threads)
        out[threads] = (dp_start(sc, ref, sc.sequence, step=0.005, min_segment=0.02),
                        start_costs(sc, ref, sc.sequence, guesses))
    (c1, t1), g1 = out["1"]
    (c2, t2), g2 = out["2"]
    assert c1 == c2 and np.array_equal(t1, t2)
    assert list(g1) == list(g2) == list(guesses)
    for name in guesses:
        assert g1[name][0] == g2[name][0] and np.array_equal(g1[name][2], g2[name][2]), name
