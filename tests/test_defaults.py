"""Defaults that must work on noisy real traces: the automatic smoothing, its record in the result, the
``--smoothing`` flag, and the hint when the first simulation diverges."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import LEDGE
from scipy.interpolate import make_interp_spline

import featloc
from featloc.cli.main import main
from featloc.detection.geometric import fit_geometry
from featloc.estimation.reference import (
    NOISE_FLOOR,
    auto_smoothing,
    estimate_noise,
    joint_noise,
    make_reference,
    rate_scale,
    sample_times,
)
from featloc.io.files import write_trace
from featloc.io.trace import Trace
from featloc.model.scenario import MeasurementSpec, ScenarioError
from featloc.simulation.noise import add_noise


def test_noise_estimate_finds_white_noise_under_a_motion(ledge_trace):
    trace, _ = ledge_trace
    assert estimate_noise(trace.q) < NOISE_FLOOR / 10  # featloc's own noise-free trace
    for sigma in (0.001, 0.01, 0.05):
        est = joint_noise(add_noise(trace, sigma, seed=4).q)
        np.testing.assert_allclose(est, sigma, rtol=0.15)
    # corners (velocity jumps) do not move the robust estimate: a step in one column is an outlier
    q = np.random.default_rng(0).normal(0, 0.01, (500, 2))
    q[250:, 0] += np.linspace(0, 5, 250)  # a kink in the motion
    np.testing.assert_allclose(joint_noise(q), 0.01, rtol=0.15)


def _recorded(trace, kind: str, seed: int = 0) -> Trace:
    """featloc's noise-free ledge trace as a recorder hands it over: ``"stamps"``, samples taken at a steady rate
    but stamped up to 0.3 steps late or early; ``"uneven"``, samples taken at those uneven instants (the trace
    interpolated) and stamped right; ``"lost"``, 5 % of the samples lost."""
    t, q = np.array(trace.t), np.array(trace.q)
    rng = np.random.default_rng(seed)
    dt = float(t[1] - t[0])
    jitter = rng.uniform(-0.3, 0.3, t.size) * dt
    jitter[[0, -1]] = 0.0
    if kind == "stamps":
        return Trace(t + jitter, q, trace.joint_names)
    if kind == "uneven":
        return Trace(t + jitter, np.column_stack([np.interp(t + jitter, t, c) for c in q.T]), trace.joint_names)
    keep = rng.random(t.size) >= 0.05
    keep[[0, -1]] = True
    return Trace(t[keep], q[keep], trace.joint_names)


def test_sample_times_fit_an_even_grid_to_jittered_stamps_only(ledge, ledge_trace):
    """Stamps that jitter about a steady rate (a recorder stamping on receipt) are replaced by the even grid
    fitted to them, which the reference's velocities need: through the stamps they are off by the jitter over the
    step.  Samples truly taken at uneven times, and traces with lost samples, keep their stamps, and their noise
    is estimated in their own time: counted in sample order, the motion between uneven samples passed for noise
    above the floor, and a noise-free trace would have been smoothed."""
    trace, _ = ledge_trace
    t_even, fitted = sample_times(trace.t, trace.q)
    assert not fitted and np.array_equal(t_even, trace.t)  # even stamps: taken as they are
    np.testing.assert_array_equal(joint_noise(trace.q, trace.t), joint_noise(trace.q))

    stamped = _recorded(trace, "stamps")
    t_fit, fitted = sample_times(stamped.t, stamped.q)
    assert fitted and np.max(np.abs(t_fit - trace.t)) < 0.05 * (trace.t[1] - trace.t[0])
    ref = make_reference(stamped, ledge.robot, smoothing_sigma="auto")
    truth = make_reference(trace, ledge.robot)
    assert ref.smoothing["times"] == "even grid fitted to the stamps" and truth.smoothing["times"] == "stamps"
    tm = np.linspace(trace.t[0] + 0.01, trace.t[-1] - 0.01, 400)
    err = np.median(np.abs(ref(tm) - truth(tm))[:, truth.n:])
    through_stamps = make_interp_spline(stamped.t, stamped.q, k=5, axis=0).derivative()(tm)
    assert err < 0.05 * np.median(np.abs(through_stamps - truth(tm)[:, truth.n:]))

    for kind in ("uneven", "lost"):
        rec = _recorded(trace, kind)
        t_kept, fitted = sample_times(rec.t, rec.q)
        assert not fitted and np.array_equal(t_kept, rec.t), kind
        assert estimate_noise(rec.q, rec.t) < NOISE_FLOOR / 10, kind
    assert estimate_noise(_recorded(trace, "uneven").q) > NOISE_FLOOR  # what sample order alone made of it
    noisy = add_noise(_recorded(trace, "uneven"), 0.01, seed=2)
    np.testing.assert_allclose(joint_noise(noisy.q, noisy.t), 0.01, rtol=0.15)


def test_auto_smoothing_rule():
    assert auto_smoothing(0.0) == 0.0 and auto_smoothing(NOISE_FLOOR / 2) == 0.0
    assert auto_smoothing(0.005) == pytest.approx(5.0)  # the paper's sigma_G at its noise level
    assert auto_smoothing(1.0) == 15.0 and 1.0 <= auto_smoothing(NOISE_FLOOR) < 1.1
    s = [auto_smoothing(x) for x in (0.001, 0.01, 0.05, 0.1)]
    assert s == sorted(s)


def test_auto_smoothing_spans_about_the_same_time_at_a_low_sample_rate(ledge, ledge_trace):
    """Counted in samples, the automatic filters spanned five times as long at 200 Hz as at 1 kHz, and on
    featloc's own ledge at 200 Hz and 0.02 rad the geometric stage found the ledge on 1 of 6 noise seeds.  Below
    500 Hz the count shrinks at the bias-variance rate, so the span in time grows as dt^(1/5) from its span at
    500 Hz; at 500 Hz and above it is as it was (the rules were chosen there)."""
    assert rate_scale(1e-3) == rate_scale(2e-3) == rate_scale(None) == 1.0
    assert rate_scale(5e-3) == pytest.approx(0.4**0.8)
    trace, _ = ledge_trace
    step = float(trace.t[1] - trace.t[0])
    assert step <= 1e-3 + 1e-12
    for seed in range(6):
        noisy = add_noise(trace, 0.02, seed=seed)
        low = Trace(noisy.t[::5], noisy.q[::5], noisy.joint_names)
        geo = fit_geometry(ledge, low)
        assert tuple(geo.sequence) == tuple(ledge.sequence), seed
        span = {k: make_reference(Trace(noisy.t[::k], noisy.q[::k], noisy.joint_names), ledge.robot,
                                  smoothing_sigma="auto").smoothing_sigma * k for k in (2, 5)}
        assert 1.0 < span[5] / span[2] < 1.5, (seed, span)  # (5 / 2)^(1/5) = 1.2; counted: 2.5


def test_auto_is_the_default_and_is_recorded(ledge, ledge_trace):
    assert MeasurementSpec().smoothing_sigma == "auto" and ledge.measurement.smoothing_sigma == "auto"
    trace, truth = ledge_trace
    clean = make_reference(trace, ledge.robot, smoothing_sigma="auto")
    assert clean.smoothing_sigma == 0.0 and clean.smoothing["setting"] == "auto"  # noise-free: unsmoothed
    noisy = make_reference(add_noise(trace, 0.02, seed=1), ledge.robot, smoothing_sigma="auto")
    assert noisy.smoothing_sigma == pytest.approx(auto_smoothing(noisy.smoothing["noise_estimate"]))
    assert 5 < noisy.smoothing_sigma < 12
    with pytest.raises(ValueError, match="'auto' or a number"):
        make_reference(trace, ledge.robot, smoothing_sigma="some")
    with pytest.raises(ScenarioError, match="smoothing_sigma"):
        MeasurementSpec(smoothing_sigma="lots")


@pytest.mark.slow
def test_noisy_trace_converges_with_the_shipped_scenario_unchanged(ledge, ledge_trace):
    """The issue's case: sigma = 0.05 rad, `featloc localize` with the scenario as shipped."""
    trace, truth = featloc.simulate_trace(ledge, ledge.simulation.tau, noise=0.05, seed=3)
    res = featloc.localize(ledge, trace, [0.270, 0.350])
    assert res.converged, res.reason
    assert res.smoothing["setting"] == "auto" and res.smoothing["sigma_G"] > 5
    assert res.smoothing["noise_estimate"] == pytest.approx(0.05, rel=0.15)
    assert np.all(np.abs(res.tau - truth.tau) < 0.02), res.tau - truth.tau
    assert res.to_dict()["smoothing"]["sigma_G"] == res.smoothing["sigma_G"]


def test_divergence_names_the_cause_and_the_fix(ledge):
    trace, _ = featloc.simulate_trace(ledge, ledge.simulation.tau, noise=0.05, seed=3)
    res = featloc.localize(ledge.with_smoothing(0), trace, [0.270, 0.350])
    assert not res.converged
    assert "simulation diverged" in res.reason and "noise estimated" in res.reason
    assert 'smoothing_sigma = "auto"' in res.reason and "--smoothing" in res.reason


def test_cli_smoothing_flag(tmp_path, ledge, capsys):
    trace, _ = featloc.simulate_trace(ledge, ledge.simulation.tau, noise=0.02, seed=2)
    write_trace(tmp_path / "t.csv", trace)
    out = tmp_path / "r.json"
    code = main(["localize", str(LEDGE), str(tmp_path / "t.csv"), "--tau0", "0.25,0.33", "--smoothing", "4",
                 "--max-iter", "2", "--json", str(out)])
    assert code in (0, 1)
    doc = json.loads(out.read_text())
    assert doc["smoothing"]["setting"] == 4.0 and doc["smoothing"]["sigma_G"] == 4.0
    with pytest.raises(SystemExit):
        main(["localize", str(LEDGE), str(tmp_path / "t.csv"), "--tau0", "0.25,0.33", "--smoothing", "lots"])
    assert "--smoothing: expected 'auto' or a number" in capsys.readouterr().err
