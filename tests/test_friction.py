"""Friction with no sequence given (featloc.detection.friction): the candidates, and the selection by localized
fits and BIC on featloc's own friction-change traces, with and without a change."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import LEDGE

import featloc
from featloc.detection import DetectionError, detect
from featloc.detection.detector import detection_reference
from featloc.detection.friction import (
    assignments,
    friction_variants,
    has_friction_variants,
    insertions,
    select_friction,
)
from featloc.simulation.simulate import simulate_trace

FRICTION = LEDGE.parent / "surfaces" / "friction_finger3r.toml"


@pytest.fixture(scope="module")
def friction():
    """flat, smooth (mu 0.1) -> rough (mu 0.4), the sequence not given."""
    return featloc.load_scenario(FRICTION).with_sequence(None)


def test_candidates(friction, ledge):
    assert friction_variants(friction, "smooth") == ["smooth", "rough"]
    assert friction_variants(friction, "rough") == ["rough", "smooth"]
    assert has_friction_variants(friction) and not has_friction_variants(ledge)
    assert friction_variants(ledge, "slope") == ["slope"]  # another angle is no variant
    assert sorted(assignments(friction, ("smooth",))) == [("rough",), ("smooth",)]
    assert assignments(ledge, ("flat", "slope", "flat")) == [("flat", "slope", "flat")]
    assert sorted(insertions(friction, ("rough",))) == [(("rough", "smooth"), 0), (("smooth", "rough"), 0)]
    assert insertions(ledge, ("flat", "slope", "flat")) == []
    # past max_assignments: the labels and each single-segment substitution only
    assert assignments(friction, ("smooth",), max_assignments=1) == [("smooth",), ("rough",)]


@pytest.mark.slow  # seconds each with the kernels, minutes on the Python backend
@pytest.mark.parametrize("tau", [0.19, 0.25])
def test_a_friction_change_is_found_and_timed(friction, tau):
    """No sequence: detection goes to the friction selection (no relaxation), finds smooth -> rough and times it."""
    trace, truth = simulate_trace(featloc.load_scenario(FRICTION), [tau], noise=0.005, seed=3)
    res = detect(friction, trace)
    assert res.method == "friction" and res.relaxation is None and res.geometry is not None
    assert res.sequence == ("smooth", "rough") and not res.sequence_given
    assert abs(res.tau0[0] - tau) < 8e-3, res.tau0  # 0.9 and 4.4 ms here (benchmarks/friction_detection.py)
    loc = res.localization
    assert loc.converged, loc.reason
    assert abs(loc.features[0].time - tau) < 8e-3 and loc.features[0].time_std > 0
    # on the reconstructed surface: the measured tip centre projected onto the segment's contact line
    assert "position on the reconstructed surface" in res.choice
    assert np.linalg.norm(loc.features[0].position - truth.positions[0]) < 1e-3, loc.features[0].position
    assert abs(loc.features[0].position[1] - truth.positions[0][1]) < 1e-4
    assert loc.features[0].position_std[0] > 10 * loc.features[0].position_std[1]  # along the surface, not across
    sel = res.friction
    assert sel.choice.inserted == 0 and len(sel.candidates) == 4
    one = [c for c in sel.candidates if c.inserted is None]
    assert sel.choice.bic < min(c.bic for c in one)  # the change pays for its parameters
    assert res.to_dict()["friction"]["choice"]["sequence"] == ["smooth", "rough"]


@pytest.mark.slow  # seconds each with the kernels, minutes on the Python backend
@pytest.mark.parametrize("mode", ["smooth", "rough"])
def test_no_change_is_no_change(friction, mode):
    """A trace on one friction all along: no change, and the right friction."""
    trace, _ = simulate_trace(featloc.load_scenario(FRICTION), [], sequence=(mode,), noise=0.005, seed=4)
    res = detect(friction, trace, localize_result=False)
    assert res.method == "friction" and res.sequence == (mode,), [c.to_dict() for c in res.friction.candidates]


@pytest.mark.slow  # seconds each with the kernels, minutes on the Python backend
def test_a_change_at_the_end_is_not_identifiable(friction):
    """A change fitted within one residual correlation time of the trace's end has too few independent samples
    after it: BIC = +inf, and the choice is a candidate without it."""
    trace, _ = simulate_trace(featloc.load_scenario(FRICTION), [0.372], noise=0.005, seed=5)
    sc = friction
    ref = detection_reference(sc, trace)
    sel = select_friction(sc, trace, ("smooth",), [], ref)
    dt = float(np.median(np.diff(ref.samples.t)))
    for c in sel.candidates:
        if c.inserted is not None and min(c.tau[0] - ref.t0, ref.tf - c.tau[0]) < sel.correlation_time * dt:
            assert c.bic == np.inf and "correlation time" in c.note
    assert np.isfinite(sel.choice.bic) or sel.choice.inserted is None
    assert sel.choice.inserted is None or min(sel.choice.tau[0] - ref.t0, ref.tf - sel.choice.tau[0]) \
        >= sel.correlation_time * dt


def test_bad_calls(friction):
    trace, _ = simulate_trace(featloc.load_scenario(FRICTION), [0.2])
    with pytest.raises(DetectionError, match="chooses the sequence"):
        detect(featloc.load_scenario(FRICTION), trace, method="friction")
    with pytest.raises(DetectionError, match="finite corner times"):
        select_friction(friction, trace, ("smooth", "rough"), [np.nan], detection_reference(friction, trace))


@pytest.mark.slow  # seconds each with the kernels, minutes on the Python backend
def test_detect_command_on_a_friction_scenario_without_sequence(tmp_path, capsys):
    from featloc.cli.main import main
    from featloc.io.files import write_trace

    text = FRICTION.read_text().replace('sequence = ["smooth", "rough"]\n', "")
    text = text.replace('desired = "', f'desired = "{FRICTION.parent}/')
    (tmp_path / "open.toml").write_text(text)
    trace, _ = simulate_trace(featloc.load_scenario(FRICTION), [0.19], noise=0.005, seed=3)
    write_trace(tmp_path / "trace.csv", trace)
    out, png = tmp_path / "det.json", tmp_path / "det.png"
    assert main(["detect", str(tmp_path / "open.toml"), str(tmp_path / "trace.csv"), "--json", str(out),
                 "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    assert "friction: 4 hypotheses fitted" in printed and "(friction change): time from the localization" in printed
    import json

    doc = json.loads(out.read_text())
    assert doc["method"] == "friction" and doc["sequence"] == ["smooth", "rough"]
    assert abs(doc["tau"][0] - 0.19) < 8e-3 and doc["friction"]["choice"]["inserted"] == 0


@pytest.mark.slow  # seconds each with the kernels, minutes on the Python backend
def test_time_profile_and_widened_standard_errors(friction):
    """The likelihood-ratio interval of a friction change's time: narrow and around the truth where the change
    is in the data; wide where it is not (a change forced on a trace without one), and the reported standard
    errors widened to it."""
    from featloc.detection.friction import profile_friction_changes, time_profile
    from featloc.estimation.localization import localize

    given = featloc.load_scenario(FRICTION)
    trace, _ = simulate_trace(given, [0.22], noise=0.005, seed=7)
    res = detect(given, trace)
    ref = detection_reference(given, trace)
    lo, hi, times, lr = time_profile(given, ref, given.sequence, res.localization.tau, 0,
                                     res.localization.residual_correlation_time)
    assert lo <= 0.22 <= hi and hi - lo < 0.02, (lo, hi)
    assert times.size == lr.size > 60 and lr.min() == 0.0 and lr.max() > 100
    # every 5 ms, and every 1 ms next to the minimum and the interval's ends
    assert np.all(np.diff(times) > 0) and np.diff(times).max() < 0.0051 and np.diff(times).min() < 0.0011
    t_min = times[np.argmin(lr)]
    assert np.all(np.diff(times[(times > t_min - 0.004) & (times < t_min + 0.004)]) < 0.0011)
    assert "cost profile" in res.choice

    flat, _ = simulate_trace(given, [], sequence=("smooth",), noise=0.005, seed=8)
    ref = detection_reference(given, flat)
    loc = localize(given, flat, [0.2], sequence=("smooth", "rough"), reference=ref)
    before = loc.features[0]
    done = profile_friction_changes(given, ref, loc)
    assert len(done) == 1 and done[0][2] - done[0][1] > 0.05, done
    after = loc.features[0]
    assert after.time_std >= (done[0][2] - done[0][1]) / 3.92 - 1e-12 and after.time_std > 2 * before.time_std
    assert np.all(after.position_std >= before.position_std) and after.position_std[0] > 2 * before.position_std[0]
    assert after.time == before.time and np.array_equal(after.position, before.position)


@pytest.mark.slow  # seconds each with the kernels, minutes on the Python backend
def test_report_finishes_the_features_as_detect_does(friction, tmp_path):
    """``featloc report`` localizes a detection itself: its friction change gets the same position on the
    reconstructed surface and the same profile SE as ``detect``'s (finish_localization, one body)."""
    from featloc.viz.report import run_report

    trace, _ = simulate_trace(featloc.load_scenario(FRICTION), [0.19], noise=0.005, seed=3)
    det = detect(friction, trace)
    rep = run_report(friction, trace, tmp_path / "rep", quiet=True)
    a, b = det.localization.features[0], rep.result.features[0]
    assert (a.from_mode, a.to_mode) == (b.from_mode, b.to_mode) == ("smooth", "rough")
    assert b.time == pytest.approx(a.time, abs=1e-4) and b.time_std == pytest.approx(a.time_std, rel=0.05)
    np.testing.assert_allclose(b.position, a.position, atol=1e-4)
    assert "position on the reconstructed surface" in rep.detection.choice


def test_partial_kinematics_corners_get_their_cost_profile_s_standard_errors(ledge):
    """Only the base joint measured: no geometric time stands beside the model fit's, and ``detect`` floors each
    corner's time and position SEs by its cost profile's (``profile_corners``), the estimates unchanged; a
    corner with no SE keeps none (``fill_missing=False``), while a friction change would get the profile's."""
    import dataclasses
    import math

    from featloc.detection.friction import profile_corners, time_profile
    from featloc.estimation.localization import localize

    base = ledge.robot.joint_names[0]
    blind = ledge.replace(measurement=dataclasses.replace(ledge.measurement, measured_joints=(base,)))
    trace, truth = simulate_trace(ledge, ledge.simulation.tau, noise=0.005, seed=4)
    res = detect(blind, trace)
    assert res.geometry is None and "least the cost profile's" in res.choice, res.choice
    loc = res.localization
    ref = detection_reference(blind, trace)
    for k, f in enumerate(loc.features):
        assert f.time == loc.tau[k]  # the model fit's own times
        lo, hi, _, _ = time_profile(blind, ref, blind.sequence, loc.tau, k, loc.residual_correlation_time)
        assert f.time_std >= (max(hi, f.time) - min(lo, f.time)) / 3.92 - 1e-12
        assert f.time_std >= loc.tau_std[k]
    # where the model is right (featloc's own trace) the Hessian's SEs already span the profile: none moved
    np.testing.assert_allclose([f.time_std for f in loc.features], loc.tau_std, rtol=1e-12)
    # the same fit, its first corner's SE removed and its second's made far too small: profiled, the first stays
    # without one and the second is floored to its profile's half width, its time and position unchanged
    fit = localize(blind, trace, res.tau0, res.delta0, sequence=res.sequence, reference=ref)
    before = fit.features[1]
    fit.features = [dataclasses.replace(fit.features[0], time_std=math.nan),
                    dataclasses.replace(before, time_std=1e-6, position_std=np.zeros_like(before.position_std))]
    done = profile_corners(blind, ref, fit)
    assert [k for k, _, _ in done] == [1] and math.isnan(fit.features[0].time_std)
    _, lo, hi = done[0]
    after = fit.features[1]
    assert after.time_std == pytest.approx((hi - lo) / 3.92) and after.time_std > 1e-4
    # the position's floor is the fit's own tip travel over the interval (the unmeasured joints are no data)
    ends = [blind.robot.tip_position(fit.trajectory.states(np.array([x]))[0, :blind.robot.nv]) for x in (lo, hi)]
    np.testing.assert_allclose(after.position_std, np.abs(ends[1] - ends[0])[[0, 2]] / 3.92, rtol=1e-9)
    assert np.all(after.position_std > 0) and after.time == before.time
    assert np.array_equal(after.position, before.position)
    with pytest.raises(ValueError, match="along"):
        profile_corners(blind, ref, fit, along="tip")
