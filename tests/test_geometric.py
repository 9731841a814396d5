"""The geometric stage (featloc.detection.geometric): polyline fit of the measured tip-centre path, corners, times."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

import featloc
from featloc.detection.geometric import ANGLE_STD, GeometricError, GeometricResult, fit_geometry
from featloc.estimation.reference import joint_noise
from featloc.io.trace import Trace
from featloc.model.scenario import Mode
from featloc.simulation import ik_tip_path
from featloc.simulation.noise import add_noise

ROOT = Path(__file__).resolve().parent.parent
SURFACES = ROOT / "examples" / "scenarios" / "surfaces"


def _scenario(kind: str, robot: str):
    return featloc.load_scenario(SURFACES / f"{kind}_{robot}.toml")


# --------------------------------------------------------------------------------------------------------
# Synthetic centre paths: straight faces, a kink at a concave corner, an arc of radius r at a convex one
# --------------------------------------------------------------------------------------------------------


def _normal(a: float) -> np.ndarray:
    return np.array([-math.sin(a), math.cos(a)])


def _tangent(a: float) -> np.ndarray:
    return np.array([math.cos(a), math.sin(a)])


def synthetic_path(start_contact, angles_deg, lengths, r: float, *, speed: float = 0.16, dt: float = 0.001,
                   t_offset: float = 0.0004, roll: bool = True):
    """Sphere-centre path over a surface polyline that starts at ``start_contact`` (x, z) with faces of the
    given angles and lengths (m, along each face), at constant ``speed``.  Returns (t, centre (N, 2), tau (K,),
    corners (K, 2)): tau is when the centre crosses each corner's bisector.  ``roll``: the centre rolls on an
    arc of radius r around a convex edge (a real sphere); else it has a kink there (featloc's model)."""
    ang = np.radians(angles_deg)
    corners = [np.asarray(start_contact, float)]
    for a, length in zip(ang, lengths, strict=True):
        corners.append(corners[-1] + length * _tangent(a))
    edges = corners[1:-1]
    # pieces: ("line", p0, p1) and ("arc", centre, a0, a1); marks: arc length of each bisector crossing
    pieces, s_marks = [], []
    p = corners[0] + r * _normal(ang[0])
    s = 0.0
    for k, e in enumerate(edges):
        n1, n2 = _normal(ang[k]), _normal(ang[k + 1])
        convex = ang[k + 1] < ang[k]
        if convex and roll:
            t1, t2 = e + r * n1, e + r * n2
            pieces.append(("line", p, t1))
            s += np.linalg.norm(t1 - p)
            turn = ang[k] - ang[k + 1]
            pieces.append(("arc", e, math.atan2(n1[1], n1[0]), -turn))
            s_marks.append(s + r * turn / 2)
            s += r * turn
            p = t2
        else:  # kink at the intersection of the two centre lines
            c = np.linalg.solve(np.vstack([n1, n2]), np.array([n1 @ e + r, n2 @ e + r]))
            pieces.append(("line", p, c))
            s += np.linalg.norm(c - p)
            s_marks.append(s)
            p = c
    end = corners[-1] + r * _normal(ang[-1])
    pieces.append(("line", p, end))
    s_total = s + np.linalg.norm(end - p)
    t = t_offset + dt * np.arange(int((s_total / speed - t_offset) / dt) + 1)
    out = np.empty((t.size, 2))
    s_samples = speed * t
    s0 = 0.0
    filled = np.zeros(t.size, bool)
    for pc in pieces:
        if pc[0] == "line":
            length = np.linalg.norm(pc[2] - pc[1])
            sel = (s_samples >= s0) & (s_samples <= s0 + length) & ~filled
            f = (s_samples[sel] - s0) / length
            out[sel] = pc[1] + f[:, None] * (pc[2] - pc[1])
        else:
            _, e, a0, da = pc
            length = r * abs(da)
            sel = (s_samples >= s0) & (s_samples <= s0 + length) & ~filled
            a = a0 + da * (s_samples[sel] - s0) / length
            out[sel] = e + r * np.column_stack([np.cos(a), np.sin(a)])
        filled |= sel
        s0 += length
    assert filled.all()
    return t, out, np.array(s_marks) / speed, np.array(edges)


def trace_of_path(scenario, t, centre, noise: float = 0.0, seed: int = 0) -> Trace:
    robot = scenario.robot
    q = ik_tip_path(robot, centre, scenario.simulation_q0, tol=1e-12)
    np.testing.assert_allclose(robot.tip_positions(q)[:, [0, 2]], centre, atol=1e-10)
    trace = Trace(t, robot.model_to_measured(q), robot.joint_names, source="synthetic")
    return add_noise(trace, noise, seed) if noise > 0 else trace


@pytest.fixture(scope="module")
def finger_ledge():
    return _scenario("ledge", "finger3r")


@pytest.fixture(scope="module")
def ledge_path(finger_ledge):
    """Noiseless synthetic ledge (flat, 30° flank, flat) under the finger3r's 8 mm sphere, with a kink at
    both corners (featloc's model, so that the recovery is exact)."""
    r = finger_ledge.robot.tip_radius
    start = finger_ledge.robot.tip_position(finger_ledge.simulation_q0)[[0, 2]] - np.array([0.0, r])
    return synthetic_path(start, [0.0, 30.0, 0.0], [0.014, 0.012, 0.016], r, roll=False)


# --------------------------------------------------------------------------------------------------------
# Exact recovery and noise
# --------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("sequence", ["scenario", None])
def test_noiseless_polyline_exact(finger_ledge, ledge_path, sequence):
    t, centre, tau, corners = ledge_path
    res = fit_geometry(finger_ledge, trace_of_path(finger_ledge, t, centre), sequence=sequence)
    assert isinstance(res, GeometricResult)
    assert res.sequence == ("flat", "slope", "flat")
    assert res.smoothing_sigma == 0.0
    np.testing.assert_allclose(res.positions, corners, rtol=0, atol=1e-6)
    np.testing.assert_allclose(res.tau, tau, rtol=0, atol=1e-6)
    # the lines are the contact lines: the centre path is r above them
    for ln in res.lines:
        assert ANGLE_STD is None and ln.angle_std == 0.0  # the mode's own SD, none given: taken as exact
        d = centre[ln.i_start + 20: ln.i_end - 20] @ ln.normal - ln.offset
        np.testing.assert_allclose(d, finger_ledge.robot.tip_radius, atol=1e-7)
    np.testing.assert_array_equal(res.tau_std_shared, 0.0)
    d = json.loads(json.dumps(res.to_dict()))
    assert d["sequence"] == ["flat", "slope", "flat"] and len(d["lines"]) == 3
    poly = res.surface_polyline()
    assert poly.shape == (4, 2)
    np.testing.assert_allclose(poly[1:-1], corners, atol=1e-6)
    np.testing.assert_allclose(poly[0], centre[0] - np.array([0.0, finger_ledge.robot.tip_radius]), atol=1e-6)


def test_tip_radius_uncertainty_moves_the_corners_as_a_refit_with_another_radius(finger_ledge, ledge_path):
    """``radius_std`` (default ``[robot] tip_radius_std``) adds J_r J_r^T radius_std^2 to each corner's covariance,
    J_r the corners' derivative with respect to the tip radius (here by refits with r -/+ h), and radius_std^2 to
    each line offset's variance; the times and their SEs stay (the corner moves along its bisector's normal)."""
    t, centre, _, _ = ledge_path
    trace = trace_of_path(finger_ledge, t, centre, noise=0.002, seed=3)
    s_r, h = 3e-4, 1e-5
    base = fit_geometry(finger_ledge, trace, sequence="scenario", angle_std=0.0)
    wide = fit_geometry(finger_ledge, trace, sequence="scenario", angle_std=0.0, radius_std=s_r)
    r = finger_ledge.robot.tip_radius

    def corners(radius):
        sc = finger_ledge.replace(robot=dataclasses.replace(finger_ledge.robot, tip_radius=radius))
        return fit_geometry(sc, trace, sequence="scenario", angle_std=0.0).positions

    J = (corners(r + h) - corners(r - h)) / (2 * h)  # (K, 2)
    for k in range(base.n_corners):
        expected = np.outer(J[k], J[k]) * s_r**2
        np.testing.assert_allclose(wide.position_cov[k] - base.position_cov[k], expected, rtol=1e-3,
                                   atol=1e-6 * s_r**2)
        assert np.linalg.norm(J[k]) > 0.5  # a corner moves about as much as the radius changes
    np.testing.assert_array_equal(wide.positions, base.positions)
    np.testing.assert_array_equal(wide.tau, base.tau)
    np.testing.assert_allclose(wide.tau_std, base.tau_std, rtol=1e-6)
    for a, b in zip(wide.lines, base.lines, strict=True):
        assert a.offset_std**2 == pytest.approx(b.offset_std**2 + s_r**2, rel=1e-9)
    # from the scenario: [robot] tip_radius_std is the default
    sc = finger_ledge.replace(robot=dataclasses.replace(finger_ledge.robot, tip_radius_std=s_r))
    np.testing.assert_allclose(fit_geometry(sc, trace, sequence="scenario", angle_std=0.0).position_cov,
                               wide.position_cov)
    with pytest.raises(GeometricError, match="radius_std"):
        fit_geometry(finger_ledge, trace, sequence="scenario", radius_std=-1.0)


def test_penetration_uncertainty_widens_the_standard_errors_not_the_estimates(finger_ledge, ledge_path):
    """``penetration_std`` (default ``[contact] penetration_std``): the tip sinks into each face by an amount of
    its own, so every contact line's offset is uncertain by it independently.  Each corner's covariance gains
    s^2 N^-1 N^-T (N the two faces' normals as rows: the corner solves N p = offsets), each line offset's variance
    s^2, and the times' standard errors grow by a part the model fit shares (``tau_std_shared``); no estimate
    changes, neither here nor in ``detect``, which weighs the two times by the rest."""
    t, centre, _, _ = ledge_path
    trace = trace_of_path(finger_ledge, t, centre, noise=0.002, seed=3)
    s = 2e-4
    base = fit_geometry(finger_ledge, trace, sequence="scenario", angle_std=0.0)
    wide = fit_geometry(finger_ledge, trace, sequence="scenario", angle_std=0.0, penetration_std=s)
    for k in range(base.n_corners):
        N = np.vstack([base.lines[k].normal, base.lines[k + 1].normal])
        Ni = np.linalg.inv(N)
        np.testing.assert_allclose(wide.position_cov[k] - base.position_cov[k], s**2 * Ni @ Ni.T, rtol=1e-6,
                                   atol=1e-9 * s**2)
        # the turn is 30 degrees: the corner moves along the path by about s sqrt(2) / (2 sin 15 deg)
        assert math.sqrt(np.max(np.linalg.eigvalsh(s**2 * Ni @ Ni.T))) > 2.5 * s
    np.testing.assert_array_equal(wide.positions, base.positions)
    np.testing.assert_array_equal(wide.tau, base.tau)
    assert np.all(wide.tau_std > base.tau_std) and np.all(wide.tau_std_shared > 0)
    np.testing.assert_allclose(wide.tau_std**2 - wide.tau_std_shared**2, base.tau_std**2 - base.tau_std_shared**2,
                               rtol=1e-9)
    for a, b in zip(wide.lines, base.lines, strict=True):
        assert a.offset_std**2 == pytest.approx(b.offset_std**2 + s**2, rel=1e-9)
    # from the scenario, and through detect: the same features, wider standard errors
    sc = finger_ledge.replace(contact=dataclasses.replace(finger_ledge.contact, penetration_std=s))
    np.testing.assert_allclose(fit_geometry(sc, trace, sequence="scenario", angle_std=0.0).position_cov,
                               wide.position_cov)
    from featloc.detection import detect

    plain, soft = (detect(x, trace, sequence=x.sequence).localization.features for x in (finger_ledge, sc))
    for a, b in zip(plain, soft, strict=True):
        # to rounding: detect weighs the times by tau_std^2 - tau_std_shared^2, a difference of squares
        assert b.time == pytest.approx(a.time, rel=1e-12, abs=0)
        np.testing.assert_allclose(b.position, a.position, rtol=1e-12, atol=0)
        assert b.time_std > a.time_std and np.all(b.position_std > a.position_std)
    with pytest.raises(GeometricError, match="penetration_std"):
        fit_geometry(finger_ledge, trace, sequence="scenario", penetration_std=-1.0)


def test_noiseless_free_angles_exact(finger_ledge, ledge_path):
    t, centre, tau, corners = ledge_path
    res = fit_geometry(finger_ledge, trace_of_path(finger_ledge, t, centre), angles="free")
    assert res.sequence == ("free0", "free1", "free2")
    np.testing.assert_allclose([ln.angle_deg for ln in res.lines], [0.0, 30.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(res.positions, corners, rtol=0, atol=1e-6)
    np.testing.assert_allclose(res.tau, tau, rtol=0, atol=1e-6)


def test_noise_robustness_and_standard_errors(finger_ledge, ledge_path):
    """0.005 rad of joint noise (~0.2 mm at the tip): corners within 0.5 mm and 3 ms over 8 seeds, and the
    errors consistent with the reported standard errors."""
    t, centre, tau, corners = ledge_path
    clean = trace_of_path(finger_ledge, t, centre)
    z_pos, z_tau = [], []
    for seed in range(8):
        # the synthetic faces have the mode angles exactly (angle_std 0, the default, said explicitly)
        res = fit_geometry(finger_ledge, add_noise(clean, 0.005, seed), sequence="scenario", angle_std=0.0)
        assert 3.0 < res.smoothing_sigma < 8.0
        assert 0.003 < res.joint_noise.max() < 0.007  # the robust estimate finds the noise
        err = res.positions - corners
        assert np.all(np.linalg.norm(err, axis=1) < 0.5e-3)
        assert np.all(np.abs(res.tau - tau) < 3e-3)
        z_pos.extend((err / res.position_std).ravel())
        z_tau.extend((res.tau - tau) / res.tau_std)
    assert 0.4 < np.sqrt(np.mean(np.square(z_pos))) < 2.0
    assert 0.4 < np.sqrt(np.mean(np.square(z_tau))) < 2.0


def test_convex_roll_is_not_biased(finger_ledge):
    """A real sphere rolls around the ledge's top edge (centre on an arc of radius r = 8 mm).  The guard keeps
    the corner on the edge; fitting the arc samples too (guard 0) moves it by more."""
    r = finger_ledge.robot.tip_radius
    start = finger_ledge.robot.tip_position(finger_ledge.simulation_q0)[[0, 2]] - np.array([0.0, r])
    t, centre, tau, corners = synthetic_path(start, [0.0, 30.0, 0.0], [0.014, 0.012, 0.016], r, roll=True)
    trace = trace_of_path(finger_ledge, t, centre)
    res = fit_geometry(finger_ledge, trace, sequence="scenario")
    err = np.linalg.norm(res.positions - corners, axis=1)
    assert err[1] < 0.02e-3 and err[0] < 1e-6  # convex top edge; the concave foot is exact
    assert np.all(np.abs(res.tau - tau) < 0.2e-3)
    biased = fit_geometry(finger_ledge, trace, sequence="scenario", guard=0)
    assert np.linalg.norm(biased.positions[1] - corners[1]) > 5 * max(err[1], 1e-6)


def test_a_flight_off_the_top_is_timed():
    """The tip leaves a bump's top at its far edge, flies on level for 10 mm and drops steeply onto the down
    flank (seen on MuJoCo traces).  The flight joins the top's segment, so the centre crosses the corner's
    bisector in that segment's first half; the corner is still timed (it was nan when only the half-segments
    next to the cut were searched), to what its position allows."""
    sc = _scenario("bump", "finger3r")
    r = sc.robot.tip_radius
    ang = np.radians([0.0, 30.0, 0.0, -30.0, 0.0])
    corners = [sc.robot.tip_position(sc.simulation_q0)[[0, 2]] - np.array([0.0, r])]
    for a, length in zip(ang, [0.014, 0.008, 0.006, 0.030, 0.016], strict=True):
        corners.append(corners[-1] + length * _tangent(a))
    edges = np.array(corners[1:-1])

    def kink(k):  # where the two centre lines of corner k meet
        n1, n2 = _normal(ang[k]), _normal(ang[k + 1])
        return np.linalg.solve(np.vstack([n1, n2]), np.array([n1 @ edges[k] + r, n2 @ edges[k] + r]))

    level = kink(2) + np.array([0.010, 0.0])
    drop = _tangent(math.radians(-70.0))
    n3 = _normal(ang[3])
    land = level + (n3 @ edges[2] + r - n3 @ level) / (n3 @ drop) * drop  # on the down flank's centre line
    pts = np.array([corners[0] + r * _normal(0.0), kink(0), kink(1), kink(2), level, land, kink(3),
                    corners[-1] + r * _normal(0.0)])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    speed, dt = 0.16, 0.001
    t = 0.0004 + dt * np.arange(int(s[-1] / speed / dt))
    centre = np.column_stack([np.interp(speed * t, s, pts[:, 0]), np.interp(speed * t, s, pts[:, 1])])
    tau = []
    for k in range(4):  # when the centre crosses each corner's bisector
        u = _tangent(ang[k]) + _tangent(ang[k + 1])
        d = (centre - edges[k]) @ (u / np.linalg.norm(u))
        i = int(np.flatnonzero((d[:-1] < 0) & (d[1:] >= 0))[0])
        tau.append(t[i] - d[i] / (d[i + 1] - d[i]) * dt)
    res = fit_geometry(sc, trace_of_path(sc, t, centre), sequence="scenario")
    assert np.all(np.isfinite(res.tau)) and np.all(np.isfinite(res.tau_std))
    pos_err = np.linalg.norm(res.positions - edges, axis=1)
    assert pos_err[2] < 0.5e-3
    # the corner is off by its position error along the path, no more
    assert abs(res.tau[2] - tau[2]) < pos_err[2] / speed + 1e-3


# --------------------------------------------------------------------------------------------------------
# featloc's simulated surfaces
# --------------------------------------------------------------------------------------------------------

CASES = [(k, r) for k in ("ledge", "bump", "hole") for r in ("finger3r", "omni")]


@pytest.fixture(scope="module")
def simulated():
    out = {}
    for kind, robot in CASES:
        sc = _scenario(kind, robot)
        trace, truth = featloc.simulate_trace(sc, sc.simulation.tau)
        out[kind, robot] = (sc, trace, truth)
    return out


@pytest.mark.parametrize("kind, robot", CASES)
def test_shipped_surfaces_noise_free(simulated, kind, robot):
    sc, trace, truth = simulated[kind, robot]
    for kw in ({"sequence": "scenario"}, {}):
        res = fit_geometry(sc, trace, **kw)
        assert res.sequence == truth.sequence
        np.testing.assert_allclose(res.tau, truth.tau, rtol=0, atol=0.3e-3)
        np.testing.assert_allclose(res.positions, truth.positions, rtol=0, atol=0.01e-3)
        assert res.elapsed < 1.0


@pytest.mark.parametrize("kind, robot", CASES)
def test_shipped_surfaces_noisy(simulated, kind, robot):
    """σ = 0.005 rad, no sequence given: the right modes, corners within 0.8 mm and 6 ms (measured: medians
    0.13 mm / 1.4 ms, maxima 0.6 mm / 4.7 ms over 3 seeds)."""
    sc, trace, truth = simulated[kind, robot]
    for seed in (1, 2):
        res = fit_geometry(sc, add_noise(trace, 0.005, seed))
        assert res.sequence == truth.sequence
        assert np.all(np.linalg.norm(res.positions - truth.positions, axis=1) < 0.8e-3)
        assert np.all(np.abs(res.tau - truth.tau) < 6e-3)


def test_a_slow_start_that_wobbles_is_no_segment(simulated):
    """A start from rest: the first 10 ms of the Section III ledge's motion stretched over 100 ms, with a
    smooth 0.01 rad joint wobble (about 0.5 mm off the face, as a pressed tip's contact settles).  Counted
    sample by sample the slow stretch paid for an extra slope segment on every seed; weighed by its arc length
    it is part of the first face.  The corners stay where they were (shifted by the 90 ms inserted)."""
    sc, trace, truth = simulated["ledge", "finger3r"]
    t, q = np.asarray(trace.t), np.asarray(trace.q)
    dt = float(t[1] - t[0])
    n_slow, n_src = 100, 10
    u = np.linspace(0.0, n_src, n_slow, endpoint=False)
    q_slow = np.column_stack([np.interp(u, np.arange(q.shape[0]), q[:, j]) for j in range(q.shape[1])])
    q_slow += 0.01 * (np.sin(np.pi * np.arange(n_slow) / n_slow) ** 2)[:, None] * np.array([1.0, -1.0, 1.0])
    qq = np.vstack([q_slow, q[n_src:]])
    slow = Trace(t=t[0] + dt * np.arange(qq.shape[0]), q=qq, joint_names=trace.joint_names, source="slow start")
    for seed in (1, 2, 3):
        noisy = add_noise(slow, 0.005, seed)
        res = fit_geometry(sc, noisy)
        assert res.sequence == truth.sequence, (seed, res.sequence)
        assert np.all(np.abs(res.tau - (truth.tau + (n_slow - n_src) * dt)) < 8e-3), (seed, res.tau)
        # each sample counted once (count="samples", the online windows' choice) the DP takes the stub again,
        # but it spans too little path to be a face (fit_geometry's held-tip rule), so it goes all the same
        assert fit_geometry(sc, noisy, count="samples").sequence == truth.sequence
    with pytest.raises(GeometricError, match="count must be 'arc' or 'samples'"):
        fit_geometry(sc, slow, count="time")


def test_automatic_segments_free_angles(simulated):
    sc, trace, truth = simulated["bump", "omni"]
    res = fit_geometry(sc, add_noise(trace, 0.005, 3), angles="free")
    assert res.sequence == ("free0", "free1", "free2", "free3", "free4")
    np.testing.assert_allclose([ln.angle_deg for ln in res.lines], [0, 30, 0, -30, 0], atol=3.0)
    assert np.all(np.linalg.norm(res.positions - truth.positions, axis=1) < 1.5e-3)
    assert math.isfinite(res.bic)
    # a wrong sequence (a hole on the bump) fits worse
    right = fit_geometry(sc, add_noise(trace, 0.005, 3), sequence="scenario")
    wrong = fit_geometry(sc, add_noise(trace, 0.005, 3), sequence=["flat", "down", "top", "up", "flat"])
    assert right.bic < wrong.bic - 10


def test_free_angle_recovers_a_slope_not_in_the_scenario(finger_ledge, ledge_path):
    """The surface has a 30° flank, the scenario says 25°: free angles find 30°, the scenario's angle cannot."""
    modes = dict(finger_ledge.modes)
    modes["slope"] = Mode("slope", 25.0, modes["slope"].friction)
    wrong = dataclasses.replace(finger_ledge, modes=modes)
    t, centre, tau, corners = ledge_path
    trace = trace_of_path(finger_ledge, t, centre, noise=0.002, seed=4)
    free = fit_geometry(wrong, trace, sequence="scenario", angles="free")
    slope = free.lines[1]
    assert slope.label == "slope"
    assert abs(slope.angle_deg - 30.0) < max(4 * math.degrees(slope.angle_std), 0.5)
    assert 0 < slope.angle_std < math.radians(1.0)
    assert np.all(np.linalg.norm(free.positions - corners, axis=1) < 0.4e-3)
    fixed = fit_geometry(wrong, trace, sequence="scenario")
    assert fixed.lines[1].angle_deg == pytest.approx(25.0)
    assert np.max(np.linalg.norm(fixed.positions - corners, axis=1)) > 0.6e-3


# --------------------------------------------------------------------------------------------------------
# What geometry cannot see
# --------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("robot", ["finger3r", "omni"])
def test_friction_change_gives_no_corner(robot):
    sc = _scenario("friction", robot)
    trace, _ = featloc.simulate_trace(sc, sc.simulation.tau)
    noisy = add_noise(trace, 0.005, 1)
    for tr in (trace, noisy):
        for kw in ({}, {"angles": "free"}):
            res = fit_geometry(sc, tr, **kw)
            assert res.n_corners == 0 and res.tau.shape == (0,) and res.positions.shape == (0, 2)
            assert len(res.lines) == 1
        res = fit_geometry(sc, tr, sequence="scenario")
        assert res.sequence == ("smooth",) and res.unseen == (0,) and res.transitions == ()
        assert res.surface_polyline().shape == (2, 2)


# --------------------------------------------------------------------------------------------------------
# Noise estimate, bad inputs
# --------------------------------------------------------------------------------------------------------


def test_joint_noise_estimate():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 2000)
    q = np.column_stack([np.sin(3 * t), 0.5 * t**2]) + rng.normal(0, [0.01, 0.002], (t.size, 2))
    q[500] += 0.3  # an outlier does not move a median
    np.testing.assert_allclose(joint_noise(q), [0.01, 0.002], rtol=0.1)


def test_bad_inputs(finger_ledge, ledge_path):
    t, centre, _, _ = ledge_path
    trace = trace_of_path(finger_ledge, t, centre)
    with pytest.raises(GeometricError, match="3 free joints"):
        fit_geometry(finger_ledge, Trace(t, trace.q[:, :2], ("joint1", "joint2")))
    with pytest.raises(GeometricError, match="not the free joints"):
        fit_geometry(finger_ledge, Trace(t, trace.q, ("a", "b", "c")))
    with pytest.raises(GeometricError, match="at least 20"):
        fit_geometry(finger_ledge, Trace(t[:10], trace.q[:10], trace.joint_names))
    with pytest.raises(GeometricError, match="too short for 3 segments"):
        fit_geometry(finger_ledge, Trace(t[:40], trace.q[:40], trace.joint_names), sequence="scenario")
    with pytest.raises(GeometricError, match="'ramp' is not a mode"):
        fit_geometry(finger_ledge, trace, sequence=["flat", "ramp", "flat"])
    with pytest.raises(GeometricError, match="both 'flat'"):
        fit_geometry(finger_ledge, trace, sequence=["flat", "flat"])
    with pytest.raises(GeometricError, match="list of mode names"):
        fit_geometry(finger_ledge, trace, sequence="flat")
    for kw, msg in (({"angles": "fixed"}, "angles"), ({"smoothing_sigma": -1.0}, "smoothing_sigma"),
                    ({"smoothing_sigma": "big"}, "smoothing_sigma"), ({"penalty": "aic"}, "penalty"),
                    ({"min_segment": 0.0}, "min_segment"), ({"guard": -2}, "guard"),
                    ({"angle_from_path": "no"}, "angle_from_path")):
        with pytest.raises(GeometricError, match=msg):
            fit_geometry(finger_ledge, trace, **kw)
    with pytest.raises(GeometricError, match="Trace"):
        fit_geometry(finger_ledge, trace.q)


def test_generic_and_reordered_columns(finger_ledge, ledge_path):
    t, centre, _, corners = ledge_path
    trace = trace_of_path(finger_ledge, t, centre)
    generic = Trace(t, trace.q, ("q1", "q2", "q3"))
    shuffled = Trace(t, trace.q[:, [2, 0, 1]], tuple(trace.joint_names[i] for i in (2, 0, 1)))
    for tr in (generic, shuffled):
        np.testing.assert_allclose(fit_geometry(finger_ledge, tr).positions, corners, atol=1e-6)


# --------------------------------------------------------------------------------------------------------
# An independent engine
# --------------------------------------------------------------------------------------------------------


def test_mujoco_ledge():
    """featloc.simulation.mujoco's finger ledge (a real 8 mm sphere rolling over the top edge, soft contact):
    measured 0.2 ms and 2 µm; the corners are those of MuJoCo's surface."""
    pytest.importorskip("mujoco")
    from featloc.simulation import mujoco as mv

    sc = _scenario("ledge", "finger3r")
    run = mv.simulate_mujoco(sc)
    res = fit_geometry(sc, run.trace)
    assert res.sequence == run.truth.sequence
    np.testing.assert_allclose(res.tau, run.truth.tau, rtol=0, atol=0.5e-3)
    np.testing.assert_allclose(res.positions, run.truth.positions, rtol=0, atol=0.02e-3)


def test_path_towards_minus_x(finger_ledge, ledge_path):
    """The same ledge traced from right to left: same lines and corners, times mirrored."""
    t, centre, tau, corners = ledge_path
    trace = trace_of_path(finger_ledge, t, centre[::-1])
    for kw in ({}, {"angles": "free"}):
        res = fit_geometry(finger_ledge, trace, **kw)
        np.testing.assert_allclose(res.positions, corners[::-1], rtol=0, atol=1e-6)
        np.testing.assert_allclose(res.tau, (t[0] + t[-1] - tau)[::-1], rtol=0, atol=1e-6)


def test_standard_errors_cover_a_wobbling_contact(finger_ledge, ledge_path):
    """A noise-free path that wobbles about its faces (0.1 mm, wavelengths of 3-8 mm, as a pressed tip's contact
    does on a real face): the residuals are correlated over tens of samples, which standard errors that count
    the samples as independent ignore.  Over 8 wobbles the corners' errors must be consistent with the reported
    standard errors: RMS z-score 0.56 (position) and 0.68 (time); 1.96 and 1.78 before the residuals'
    correlation time was counted, which fails the bound."""
    t, centre, tau, corners = ledge_path
    z_pos, z_tau = [], []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        x = centre[:, 0] - centre[0, 0]
        wobble = sum(1e-4 * np.sin(2 * np.pi * x / lam + rng.uniform(0, 2 * np.pi))
                     for lam in rng.uniform(0.003, 0.008, 2))
        res = fit_geometry(finger_ledge, trace_of_path(finger_ledge, t, centre + np.column_stack(
            [np.zeros_like(x), wobble])), sequence="scenario", angle_std=0.0)  # exact angles: the wobble alone
        z_pos.extend(((res.positions - corners) / res.position_std).ravel())
        z_tau.extend((res.tau - tau) / res.tau_std)
    assert 0.25 < np.sqrt(np.mean(np.square(z_pos))) < 1.4
    assert 0.25 < np.sqrt(np.mean(np.square(z_tau))) < 1.4


def test_mode_angle_uncertainty_enters_the_standard_errors(finger_ledge):
    """A face 1° off the mode angle the user wrote (noise-free): with angle_std = 0 (the default) and the prior
    alone (``angle_from_path=False``) the corners' standard errors miss the errors by up to 9 of them; with
    angle_std = 1° they cover them (0.76), and the estimates are the same."""
    r = finger_ledge.robot.tip_radius
    start = finger_ledge.robot.tip_position(finger_ledge.simulation_q0)[[0, 2]] - np.array([0.0, r])
    t, centre, tau, corners = synthetic_path(start, [0.0, 31.0, 0.0], [0.014, 0.012, 0.016], r, roll=False)
    trace = trace_of_path(finger_ledge, t, centre)
    exact = fit_geometry(finger_ledge, trace, sequence="scenario", angle_from_path=False)
    known = fit_geometry(finger_ledge, trace, sequence="scenario", angle_std=1.0, angle_from_path=False)
    np.testing.assert_allclose(known.positions, exact.positions, rtol=0, atol=1e-12)
    err = np.abs(exact.positions - corners)
    assert err.max() > 5e-5  # the 1° error moves the corners
    assert np.max(err / exact.position_std) > 5  # 9.4: the residuals' correlation time already counts the misfit
    assert np.max(err / known.position_std) < 3
    assert np.max(np.abs(known.tau - tau) / known.tau_std) < 3
    # that part of the time SE is the shared one, exactly: what is left is the exact-angle fit's SE
    assert np.all(known.tau_std_shared > 0) and np.all(exact.tau_std_shared == 0)
    np.testing.assert_allclose(known.tau_std**2 - known.tau_std_shared**2, exact.tau_std**2, rtol=1e-9)
    # the same SD written in the scenario, per mode ([modes.X] angle_std_deg), gives the same fit; a number
    # passed to fit_geometry overrides it
    modes = {k: dataclasses.replace(m, angle_std_deg=1.0) for k, m in finger_ledge.modes.items()}
    stated = dataclasses.replace(finger_ledge, modes=modes)
    own = fit_geometry(stated, trace, sequence="scenario", angle_from_path=False)
    np.testing.assert_allclose(own.tau_std, known.tau_std, rtol=1e-12)
    np.testing.assert_allclose(own.position_std, known.position_std, rtol=1e-12)
    np.testing.assert_allclose(fit_geometry(stated, trace, sequence="scenario", angle_std=0,
                                            angle_from_path=False).tau_std, exact.tau_std, rtol=1e-12)
    # only the slope's SD: the flats stay exact, and the corners' SEs lie between
    modes["flat"] = dataclasses.replace(modes["flat"], angle_std_deg=0.0)
    slope_only = fit_geometry(dataclasses.replace(finger_ledge, modes=modes), trace, sequence="scenario",
                              angle_from_path=False)
    assert [ln.angle_std > 0 for ln in slope_only.lines] == [False, True, False]
    assert np.all(exact.tau_std < slope_only.tau_std) and np.all(slope_only.tau_std < known.tau_std)


def test_a_face_off_its_mode_angle_shows_it_in_the_standard_errors(finger_ledge):
    """The same face 1° off its mode angle, and nothing said about how well the angles are known: the slope's own
    free line turns 1° from the mode's, so by default (``angle_from_path``) that is the SD its mode angle gets
    (the flats, on their angle, get none).  The corners' standard errors then cover their errors (within 1.1 SE;
    9.4 with the prior alone), in the part the model fit shares, and the estimates do not move."""
    r = finger_ledge.robot.tip_radius
    start = finger_ledge.robot.tip_position(finger_ledge.simulation_q0)[[0, 2]] - np.array([0.0, r])
    t, centre, tau, corners = synthetic_path(start, [0.0, 31.0, 0.0], [0.014, 0.012, 0.016], r, roll=False)
    trace = trace_of_path(finger_ledge, t, centre)
    prior = fit_geometry(finger_ledge, trace, sequence="scenario", angle_from_path=False)
    seen = fit_geometry(finger_ledge, trace, sequence="scenario")
    np.testing.assert_allclose(seen.positions, prior.positions, rtol=0, atol=1e-12)
    np.testing.assert_allclose(seen.tau, prior.tau, rtol=0, atol=1e-12)
    flat0, slope, flat1 = (math.degrees(ln.angle_std) for ln in seen.lines)
    assert 0.9 < slope < 1.1 and flat0 < 0.05 and flat1 < 0.05
    err = np.abs(seen.positions - corners)
    assert np.max(err / prior.position_std) > 5
    assert np.max(err / seen.position_std) < 1.5
    assert np.max(np.abs(seen.tau - tau) / seen.tau_std) < 1.5
    np.testing.assert_allclose(seen.tau_std**2 - seen.tau_std_shared**2, prior.tau_std**2, rtol=1e-9)


def test_a_segment_that_is_no_face_of_its_angle_gets_standard_errors_that_say_so(finger_ledge):
    """A ledge whose last face the tip never reached: the path curls off the surface (a flight) where the
    sequence says a flat follows.  The flat's line fitted to that curl puts its corner far off; the curl's own
    line is far from flat (52° off), so the corner's standard error grows with it: 23 mm off at 2.2 standard
    errors, where the prior alone claimed 1.5 mm (15 of them).  The propagation is to first order in the angle,
    and a corner of two lines this far from their angles moves more than linearly: the bound is 3, not 2."""
    r = finger_ledge.robot.tip_radius
    start = finger_ledge.robot.tip_position(finger_ledge.simulation_q0)[[0, 2]] - np.array([0.0, r])
    t, centre, tau, corners = synthetic_path(start, [0.0, 30.0, 0.0], [0.014, 0.012, 0.016], r, roll=False)
    after = t > tau[1]
    s = (t[after] - tau[1]) / (t[-1] - tau[1])
    flown = centre.copy()
    flown[after, 1] += 0.012 * s**2  # rising away from the last face, 12 mm by the end
    trace = trace_of_path(finger_ledge, t, flown)
    prior = fit_geometry(finger_ledge, trace, sequence="scenario", angle_from_path=False)
    seen = fit_geometry(finger_ledge, trace, sequence="scenario")
    np.testing.assert_allclose(seen.positions, prior.positions, rtol=0, atol=1e-12)
    err = np.linalg.norm(seen.positions[1] - corners[1])
    assert err > 1e-3
    assert err / np.linalg.norm(prior.position_std[1]) > 10
    assert err / np.linalg.norm(seen.position_std[1]) < 3
    assert math.degrees(seen.lines[-1].angle_std) > 20


def test_the_path_s_angle_is_a_line_s_modulo_pi(finger_ledge):
    """A 5 mm wall at 89°: written as 87°, its segment's own line shows the 2° (1.88°, less the free angle's
    variance); written as -91°, the same line (a line has no direction), it shows none."""
    r = finger_ledge.robot.tip_radius
    start = finger_ledge.robot.tip_position(finger_ledge.simulation_q0)[[0, 2]] - np.array([0.0, r])
    t, centre, _, _ = synthetic_path(start, [0.0, 89.0, 0.0], [0.014, 0.005, 0.016], r, roll=False)
    trace = trace_of_path(finger_ledge, t, centre)

    def wall_sd(written: float) -> float:
        modes = dict(finger_ledge.modes)
        modes["slope"] = dataclasses.replace(modes["slope"], angle_deg=written)
        res = fit_geometry(dataclasses.replace(finger_ledge, modes=modes), trace, sequence="scenario")
        return math.degrees(res.lines[1].angle_std)

    assert 1.7 < wall_sd(87.0) < 2.0
    assert wall_sd(-91.0) < 0.01


def test_every_segment_keeps_the_class_its_own_line_is_nearest():
    """A MuJoCo trace of the model-mismatch benchmark (``python -m benchmarks.mismatch.generate --seed 1``,
    mm025: the 3R finger, stick-slip up a 59° flank).  The number of segments is chosen on the arc-resampled
    path and the cuts are then placed on the samples; that had left a 15-sample stretch of the flank labelled
    flat although its own line rose at 48° (4.8 standard errors nearer the slope), and the flank counted as
    two.  Every segment's mode angle must be the nearest to its own free line, and the ledge one ledge."""
    d = Path(__file__).parent / "data" / "mismatch_seed1_mm025"
    sc = featloc.load_scenario(d / "scenario.toml")
    truth = json.loads((d / "truth.json").read_text())
    trace = featloc.read_trace(d / "trace.csv")
    res = fit_geometry(sc.replace(sequence=None), trace)
    assert res.sequence == tuple(truth["sequence"])
    xz = res.path[:, 1:]
    for k, line in enumerate(res.lines):
        lo = line.i_start + (res.guard if k > 0 else 0)
        hi = line.i_end - (res.guard if k < len(res.lines) - 1 else 0)
        c = xz[lo:hi] - xz[lo:hi].mean(axis=0)
        tx, tz = np.linalg.svd(c, full_matrices=False)[2][0]
        own = math.atan(tz / tx)  # the segment's own free line (total least squares)
        nearest = min((m.angle for m in sc.modes.values() if m.contact), key=lambda a: abs(a - own))
        assert abs(line.angle - nearest) < 1e-9, (line.label, math.degrees(own))
    assert np.all(np.abs(res.tau - np.array(truth["tau"])) < 6e-3), res.tau - np.array(truth["tau"])


def test_the_guard_is_that_of_the_turns_found():
    """A MuJoCo trace of the model-mismatch benchmark (``python -m benchmarks.mismatch.generate --seed 0``,
    mm028: the 3R arm, a 7.5 mm tip, noise-free, a hole with a 57° down flank and a 36° up flank).  With no
    sequence the segments are first chosen with the guard of the largest turn between any two modes (93°, down
    to up), 48 samples at each inner end: the flat's end guard took in the whole down flank and the up flank's
    start guard the bottom, so the hole counted as one 36° step.  The fit is redone with the guard of the turns
    found, until its own turns need no longer one: then the hole is found, as when its sequence is given."""
    _found_as_given("mismatch_seed0_mm028")


def _found_as_given(case: str):
    """A MuJoCo trace of tests/data fitted with no sequence: it must find the true sequence (by angle), with the
    guard and times the given sequence gets, and those within 3 ms of the truth.  Returns (scenario, trace, given
    fit, found fit)."""
    d = Path(__file__).parent / "data" / case
    sc = featloc.load_scenario(d / "scenario.toml")
    truth = json.loads((d / "truth.json").read_text())
    trace = featloc.read_trace(d / "trace.csv")
    given = fit_geometry(sc, trace, sequence="scenario")
    found = fit_geometry(sc.replace(sequence=None), trace)
    assert [sc.modes[m].angle for m in found.sequence] == [sc.modes[m].angle for m in truth["sequence"]]
    assert found.guard == given.guard
    np.testing.assert_allclose(found.tau, given.tau, atol=1e-9)
    assert np.all(np.abs(found.tau - np.array(truth["tau"])) < 3e-3), found.tau - np.array(truth["tau"])
    return sc, trace, given, found


def test_a_face_between_a_turning_back_pair_is_looked_for_with_its_guard():
    """A MuJoCo trace of the benchmark (``--seed 7``, mm048: the 2R arm, a 4.5 mm tip, noise-free, a 6.9 mm hole
    bottom between a -31° and a 13° flank).  With no sequence the first fit, with the guard of the largest turn
    between any two modes (44°, down to up), went from the down flank straight to the up one: that guard, 14
    samples each side of the cut, hid 28 of the bottom's 62 samples, and the fit's own turn needs that guard, so
    the guard loop kept it.  A mode (the flat) lies between that pair's angles: the fit is redone with the guard
    of the turns left once it is inserted (31°), and kept since its own turns need no more.  The hole is found,
    with the given sequence's guard and times."""
    sc, trace, given, found = _found_as_given("mismatch_seed7_mm048")
    one_pass = fit_geometry(sc.replace(sequence=None), trace, guard_turn="modes")
    assert [sc.modes[m].angle for m in one_pass.sequence] == [sc.modes[m].angle for m in
                                                              ("flat", "down", "up", "flat")]
    assert found.guard < one_pass.guard


def test_a_tip_held_still_is_no_face(finger_ledge):
    """The tip rests for 100 ms before it moves (a start from rest), jittering up to 0.5 mm along 30°, the ledge's
    flank angle: a 30° line fits that cluster so much better than the flat that it paid for a segment of its own,
    even with the slow stretches counted by arc length (the jitter is path too; seen on the MuJoCo benchmark,
    seed 1 mm005).  It spans less than half the path of a minimum segment at the median speed, so it is no face:
    the trace is the ledge alone."""
    r = finger_ledge.robot.tip_radius
    start = finger_ledge.robot.tip_position(finger_ledge.simulation_q0)[[0, 2]] - np.array([0.0, r])
    t, centre, tau, corners = synthetic_path(start, [0.0, 30.0, 0.0], [0.024, 0.012, 0.024], r, speed=0.3,
                                             roll=False)
    n_hold = 100
    rng = np.random.default_rng(3)
    hold = centre[0] + rng.uniform(-5e-4, 5e-4, (n_hold, 1)) * _tangent(math.radians(30.0))
    dt = float(t[1] - t[0])
    t_all = np.concatenate([t[0] + dt * np.arange(n_hold), t + dt * n_hold])
    trace = trace_of_path(finger_ledge, t_all, np.vstack([hold, centre]))
    res = fit_geometry(finger_ledge.replace(sequence=None), trace)
    assert [finger_ledge.modes[m].angle for m in res.sequence] == [0.0, math.radians(30.0), 0.0], res.sequence
    np.testing.assert_allclose(res.tau, tau + dt * n_hold, atol=1e-3)


def test_with_the_sequence_given_no_face_is_put_where_the_tip_stands_still():
    """A MuJoCo trace of the benchmark (``--seed 13``, mm008: the 3R arm, a 7 mm tip, noise-free at 500 Hz, a
    5.5 mm hole with 55° and 59° flanks) that rests 38 ms before it moves.  With the sequence given, the fit
    had put the down flank on 7 samples of that rest (the tip moved 11 µm along it: any line fits there) and
    the bottom and the up flank over the flat and the whole hole, its corners 13-18 mm off and three of four
    untimed.  Each face must now carry the tip at least as far as the held-tip rule asks of a face found with
    no sequence (half a minimum segment's path at the median speed): the hole is fitted where it is."""
    d = Path(__file__).parent / "data" / "mismatch_seed13_mm008"
    sc = featloc.load_scenario(d / "scenario.toml")
    truth = json.loads((d / "truth.json").read_text())
    res = fit_geometry(sc, featloc.read_trace(d / "trace.csv"), sequence="scenario")
    err = res.positions - np.array(truth["positions"])
    assert np.all(np.hypot(err[:, 0], err[:, 1]) < 0.5e-3), err
    dtau = res.tau - np.array(truth["tau"])
    # the tip stays in the bottom's far corner for tens of ms, so that crossing's time is loose, as its SE says
    assert np.all(np.abs(dtau[[0, 1, 3]]) < 1e-3), dtau
    assert abs(dtau[2]) < 2.0 * res.tau_std[2], (dtau, res.tau_std)


@pytest.mark.parametrize("noise", [0.0, 0.002])
def test_a_hop_off_a_face_is_no_feature(finger_ledge, noise):
    """On the ledge's top face the tip hops: it rises 2 mm for 8 mm of travel (50 ms) and lands back on the same
    face (seen on the MuJoCo benchmark: a tip rose 1-10 mm for 15-60 ms as stick-slip let go).  With no sequence
    the penalized fit explained the hop as two more faces (ledge: flat-slope-flat-slope-flat).  A face between
    two parallel ones is as long as their offset over the sine of its turn: here they are one line, so the
    segment is the tip off the surface.  The trace is the ledge alone, the hop an excursion, and the top face's
    line is fitted without it: the corners within 10 um of the hop-free fit's (the hop's feet, below the 0.2 mm
    resolution, stay in the fit).  The same shape into the material is no excursion."""
    r = finger_ledge.robot.tip_radius
    start = finger_ledge.robot.tip_position(finger_ledge.simulation_q0)[[0, 2]] - np.array([0.0, r])
    t, centre, tau, corners = synthetic_path(start, [0.0, 30.0, 0.0], [0.014, 0.012, 0.032], r, roll=False)
    s = centre[:, 0] - (corners[1][0] + 0.010)  # along the top face, from 10 mm after its corner
    hop = np.where((s > 0) & (s < 0.008), 0.002 * np.sin(np.pi * np.clip(s, 0, 0.008) / 0.008), 0.0)
    hopped = centre + np.column_stack([np.zeros_like(hop), hop])
    sc = finger_ledge.replace(sequence=None)
    res = fit_geometry(sc, trace_of_path(finger_ledge, t, hopped, noise=noise, seed=5))
    assert [finger_ledge.modes[m].angle for m in res.sequence] == [0.0, math.radians(30.0), 0.0], res.sequence
    assert len(res.excursions) == 1
    t_hop = t[hop > 0]
    (a, b), = res.excursions
    assert a <= t_hop[0] + 0.01 and b >= t_hop[-1] - 0.01 and b - a < 0.1
    assert json.loads(json.dumps(res.to_dict()))["excursions"] == [[a, b]]
    plain = fit_geometry(sc, trace_of_path(finger_ledge, t, centre, noise=noise, seed=5))
    assert plain.excursions == ()
    tol = 1e-5 if noise == 0 else 3 * float(np.max(plain.position_std))
    np.testing.assert_allclose(res.positions, plain.positions, atol=tol)
    np.testing.assert_allclose(res.tau, tau, atol=1e-4 if noise == 0 else 3 * float(np.max(plain.tau_std)))
    # the same stretch into the material (a dip) is no excursion: the tip cannot be there off the surface, so the
    # segments the fit found there stay (taken out, the dip would have become part of the flat)
    dipped = centre - np.column_stack([np.zeros_like(hop), hop])
    dip = fit_geometry(sc, trace_of_path(finger_ledge, t, dipped, noise=noise, seed=5))
    assert dip.excursions == () and len(dip.sequence) > 3, dip.sequence
    # the same trace with its sequence given: exactly that sequence, nothing taken out (leaving the penalized
    # fit's excursions out of a given sequence's fit was measured and not kept: docs/geometric.md)
    given = fit_geometry(finger_ledge, trace_of_path(finger_ledge, t, hopped, noise=noise, seed=5),
                         sequence="scenario")
    assert given.excursions == () and len(given.tau) == 2


def _polyline_path(points, speed: float = 0.16, dt: float = 0.001):
    """(t, centre) at constant ``speed`` along the polyline ``points`` of the tip centre."""
    pts = np.asarray(points, float)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    t = 0.0004 + dt * np.arange(int(s[-1] / speed / dt))
    return t, np.column_stack([np.interp(speed * t, s, pts[:, 0]), np.interp(speed * t, s, pts[:, 1])])


@pytest.mark.parametrize("noise", [0.0, 0.002])
def test_a_bump_whose_far_edge_the_tip_overshoots_is_completed(noise):
    """The tip climbs a bump's 30° flank, crosses its top, rises 1 mm off the far edge and drops to the base at
    -95° (backwards a little) without touching the down flank (the MuJoCo benchmark's Omni did so).  The
    penalized fit had found flat-up-flat; its up flank then lies between two faces of one line, which no face
    can join.  Taken out as an excursion it would leave a flat; the scenario's down mode closes the surface
    instead, at less cost than an excursion as large as the bump, so the trace is the bump."""
    sc = _scenario("bump", "finger3r")
    p0 = sc.robot.tip_position(sc.simulation_q0)[[0, 2]]
    up, steep = math.radians(30.0), math.radians(80.0)
    q1 = p0 + np.array([0.015, 0.0])
    q2 = q1 + np.array([0.003 / math.tan(up), 0.003])
    q3 = q2 + np.array([0.008, 0.0])
    q4 = q3 + np.array([0.001 / math.tan(steep), 0.001])
    q5 = q4 + np.array([-0.004 * math.tan(math.radians(5.0)), -0.004])
    t, centre = _polyline_path([p0, q1, q2, q3, q4, q5, q5 + np.array([0.020, 0.0])])
    res = fit_geometry(sc.replace(sequence=None), trace_of_path(sc, t, centre, noise=noise, seed=5))
    assert [sc.modes[m].angle for m in res.sequence] == [0.0, up, 0.0, -up, 0.0], res.sequence
    assert res.excursions == ()


def test_a_spike_no_mode_can_make_is_an_excursion():
    """On the bump scenario (modes at 0 and ±30°) the tip jumps 3 mm at 80° and back, 1 mm across: the closing
    flanks the modes allow make no surface of it (their faces come out shorter than the path along them), so
    it is an excursion and the trace one flat."""
    sc = _scenario("bump", "finger3r")
    p0 = sc.robot.tip_position(sc.simulation_q0)[[0, 2]]
    run = 0.003 / math.tan(math.radians(80.0))
    pts = [p0, p0 + [0.020, 0.0], p0 + [0.020 + run, 0.003], p0 + [0.021 + run, 0.003], p0 + [0.021 + 2 * run, 0.0],
           p0 + [0.045, 0.0]]
    t, centre = _polyline_path(pts)
    res = fit_geometry(sc.replace(sequence=None), trace_of_path(sc, t, centre))
    assert res.sequence == ("flat",) and len(res.excursions) == 1, res.sequence
    (a, b), = res.excursions
    assert 0.11 < a < b < 0.18  # the spike is at 125-150 ms


def test_corners_crossed_out_of_order_are_left_untimed():
    """A MuJoCo trace of the benchmark (``--seed 11``, mm003: the Omni at 1 kHz, noise 0.05 rad, a 2.1 mm hole
    with 14° and 12° flanks).  The path crosses neither of the up flank's corners' bisectors between its
    segments' middles, so each is searched for over both its segments whole; those searches overlap, and the two
    times come out in reverse order (217.3 and 196.9 ms): `detect` had failed on such a trace (``--seed 10``
    mm022, which the rule that a face must carry the tip now fits otherwise), since the model fit needs
    increasing times.  The tip crosses the corners in order, so such a pair is left untimed, and `detect` starts
    the model fit from the timed ones."""
    from featloc.detection import detect

    d = Path(__file__).parent / "data" / "mismatch_seed11_mm003"
    sc = featloc.load_scenario(d / "scenario.toml")
    trace = featloc.read_trace(d / "trace.csv")
    res = fit_geometry(sc, trace, sequence="scenario")
    timed = np.isfinite(res.tau)
    assert 0 < timed.sum() < res.tau.size
    assert np.all(np.diff(res.tau[timed]) > 0)
    assert np.array_equal(np.isfinite(res.tau_std), timed) and np.array_equal(np.isfinite(res.tau_std_shared), timed)
    assert np.all(np.isfinite(res.positions))  # the corners are still placed
    out = detect(sc, trace)
    assert len(out.localization.features) == res.tau.size
    assert np.all(np.diff([f.time for f in out.localization.features]) > 0)
