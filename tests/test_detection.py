"""Detection (Sec. II-A): relaxed controls -> hypothesis -> localization, on simulated traces with known truth;
model-order selection by BIC; the ``featloc detect`` command."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import LEDGE

import featloc
from featloc.cli.main import main
from featloc.detection import DetectionError
from featloc.detection.detector import combined_time, detect, detection_reference, scale_factor, with_geometry
from featloc.detection.hypotheses import mode_segments
from featloc.detection.model_order import select_model_order
from featloc.io.files import write_trace
from featloc.model.scenario import MeasurementSpec
from featloc.simulation.noise import add_noise
from featloc.simulation.simulate import simulate_trace

TRUE_SEQ = ("flat", "slope", "flat")


@pytest.fixture(scope="module")
def open_ledge(ledge):
    """The ledge scenario without a [features] sequence: detection must find it."""
    return ledge.with_sequence(None)


@pytest.fixture(scope="module")
def clean(open_ledge, ledge_trace):
    trace, truth = ledge_trace
    return detect(open_ledge, trace, method="relaxation"), trace, truth


@pytest.fixture(scope="module")
def flat_only(open_ledge):
    trace, _ = simulate_trace(open_ledge, [], sequence=("flat",))
    return detect(open_ledge, trace, method="relaxation"), trace


@pytest.mark.slow
def test_noise_free_ledge(clean):
    res, _, truth = clean
    assert res.sequence == TRUE_SEQ and not res.sequence_given
    assert np.all(np.abs(res.tau0 - truth.tau) < 0.01), res.tau0
    assert res.delta0.shape == (2, 3)
    assert res.t.shape == (380,) and res.u.shape == (380, 2) and res.v.shape == (380, 3)
    loc = res.localization
    assert loc.converged, loc.reason
    assert np.all(np.abs(loc.tau - truth.tau) < 1e-3), loc.tau
    assert [(f.from_mode, f.to_mode) for f in loc.features] == [("flat", "slope"), ("slope", "flat")]
    assert res.relaxation.converged, res.relaxation.message  # (timing is benchmarks/detect.py's)


@pytest.mark.slow
def test_geometric_stage_is_the_default_and_positions_come_from_the_reconstruction(open_ledge, ledge_trace):
    """No sequence, no method: the geometric stage proposes the sequence and tau0 (no relaxation runs), the
    localization refines the times, the positions are the reconstructed surface's corners."""
    trace, truth = ledge_trace
    for sigma in (0.0, 0.005):
        noisy = add_noise(trace, sigma, seed=2) if sigma else trace
        res = detect(open_ledge, noisy)
        assert res.method == "geometric" and res.relaxation is None and res.geometry is not None
        assert res.sequence == TRUE_SEQ and not res.sequence_given
        loc = res.localization
        assert loc.converged, loc.reason
        times = np.array([f.time for f in loc.features])
        positions = np.array([f.position for f in loc.features])
        np.testing.assert_allclose(positions, res.geometry.positions)
        tol_t, tol_p = (1e-3, 1e-5) if sigma == 0 else (15e-3, 5e-4)  # the convex corner's geometric time
        assert np.all(np.abs(times - truth.tau) < tol_t), (sigma, times - truth.tau)
        assert np.all(np.linalg.norm(positions - truth.positions, axis=1) < tol_p), (sigma, positions)
        parts = res.choice.removeprefix("times: ").split("; positions: reconstructed surface")[0].split(", ")
        assert len(parts) == 2 and set(parts) <= {"geometric", "combined"}, res.choice
        for k, part in enumerate(parts):  # each time is the geometric one, or its combination with the fit's
            both = combined_time(res.geometry.tau[k], res.geometry.tau_std[k], loc.tau[k], loc.tau_std[k])
            assert (both is None) == (part == "geometric"), (part, both)
            expected = res.geometry.tau[k] if both is None else both[0]
            np.testing.assert_allclose(times[k], expected)
        assert res.to_dict()["method"] == "geometric" and res.to_dict()["geometry"]["sequence"] == list(TRUE_SEQ)


def test_combined_time_weights_by_variance_and_falls_back_on_disagreement():
    """The model fit's time joins the geometric one only where they agree; the weights are the inverse
    variances, the standard error the correlation-free bound (the weighted mean of the two)."""
    t, s = combined_time(0.100, 0.002, 0.103, 0.001)  # 3 ms apart, 1.34 ms SE of the difference: consistent
    np.testing.assert_allclose(t, 0.8 * 0.103 + 0.2 * 0.100)
    np.testing.assert_allclose(s, 0.8 * 0.001 + 0.2 * 0.002)
    assert 0.100 < t < 0.103 and 0.001 < s < 0.002
    assert combined_time(0.100, 0.002, 0.110, 0.001) is None  # 10 ms apart: 4.5 SE, the fit disagrees
    assert combined_time(0.100, 0.002, 0.110, 0.001, consistency=5.0) is not None
    for bad in ((np.nan, 0.002, 0.1, 0.001), (0.1, np.nan, 0.1, 0.001), (0.1, 0.002, 0.1, 0.0),
                (0.1, np.inf, 0.1, 0.001)):
        assert combined_time(*bad) is None, bad


def test_with_geometry_combines_only_a_converged_fit():
    """Per feature: combined where the converged fit agrees, geometric where it disagrees, the fit's own time
    where the geometric one is not finite; positions always from the reconstruction when placed; and an
    unconverged fit is never mixed in."""
    from types import SimpleNamespace

    from featloc.estimation.results import Feature

    def feature(i, t, s):
        return Feature(index=i, time=t, time_std=s, position=np.zeros(2), position_std=np.zeros(2),
                       tip=np.zeros(3), q=np.zeros(3), from_mode="a", to_mode="b")

    geo = SimpleNamespace(tau=np.array([0.100, 0.200, np.nan]), tau_std=np.array([0.002, 0.002, np.nan]),
                          tau_std_shared=np.array([0.0, 0.0, np.nan]),
                          positions=np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]),
                          position_std=np.full((3, 2), 1e-4), position_cov_shared=np.zeros((3, 2, 2)))
    fit = [feature(0, 0.103, 0.001), feature(1, 0.230, 0.001), feature(2, 0.300, 0.001)]
    loc, choice = with_geometry(SimpleNamespace(features=list(fit), converged=True), geo)
    assert choice == ("times: combined, geometric, localization; positions: reconstructed surface; "
                      "standard errors x 9.53 (the two times disagree beyond them)")
    np.testing.assert_allclose([f.time for f in loc.features], [0.8 * 0.103 + 0.2 * 0.100, 0.200, 0.300])
    np.testing.assert_allclose([f.position for f in loc.features], geo.positions)
    loc, choice = with_geometry(SimpleNamespace(features=list(fit), converged=False), geo)
    assert choice == "times: geometric, geometric, localization; positions: reconstructed surface"
    np.testing.assert_allclose([f.time for f in loc.features], [0.100, 0.200, 0.300])


def test_scale_factor_is_the_birge_ratio_of_the_two_times():
    """sqrt(mean z²) over the features with both times, z the difference over its SE; never below 1."""
    assert scale_factor([0.1, 0.2], [0.001, 0.001], [0.1, 0.2], [0.001, 0.001]) == 1.0
    s = math.hypot(0.003, 0.004)
    got = scale_factor([0.1, 0.2, np.nan], [0.003, 0.003, 0.003], [0.1 + 4 * s, 0.2 - 2 * s, 0.5],
                       [0.004, 0.004, 0.004])
    np.testing.assert_allclose(got, math.sqrt((16 + 4) / 2))
    assert scale_factor([np.nan], [0.001], [0.1], [0.001]) == 1.0


def test_with_geometry_widens_the_errors_when_the_two_times_disagree():
    """Two features whose geometric and model times differ by 6 SE of their difference: every reported time SE
    and position SE is widened by the trace's scale factor (here 6), all but the part of a position's that the
    user's stated uncertainties make (``position_cov_shared``), and the estimates are those of the unscaled
    rule.  An unconverged fit says nothing (factor 1)."""
    from types import SimpleNamespace

    from featloc.estimation.results import Feature

    def feature(i, t, s):
        return Feature(index=i, time=t, time_std=s, position=np.zeros(2), position_std=np.zeros(2),
                       tip=np.zeros(3), q=np.zeros(3), from_mode="a", to_mode="b")

    s = math.hypot(0.002, 0.001)
    geo = SimpleNamespace(tau=np.array([0.100, 0.200, np.nan]), tau_std=np.array([0.002, 0.002, np.nan]),
                          tau_std_shared=np.zeros(3), positions=np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]),
                          position_std=np.full((3, 2), 1e-4), position_cov_shared=np.zeros((3, 2, 2)))
    geo.position_cov_shared[0, 0, 0] = 0.6e-4**2  # of corner 1's x SE of 1e-4, 0.8e-4 is the line fits'
    fit = [feature(0, 0.100 + 6 * s, 0.001), feature(1, 0.200 - 6 * s, 0.001), feature(2, 0.300, 0.001)]
    loc, choice = with_geometry(SimpleNamespace(features=list(fit), converged=True), geo)
    assert choice == ("times: geometric, geometric, localization; positions: reconstructed surface; "
                      "standard errors x 6.00 (the two times disagree beyond them)")
    np.testing.assert_allclose([f.time for f in loc.features], [0.100, 0.200, 0.300])
    np.testing.assert_allclose([f.time_std for f in loc.features], [0.012, 0.012, 0.006])
    # the corners come from the same line fits as the geometric times: their standard errors widen alike
    expected = 6.0 * geo.position_std
    expected[0, 0] = math.hypot(6.0 * 0.8e-4, 0.6e-4)
    np.testing.assert_allclose([f.position_std for f in loc.features], expected)
    loc, choice = with_geometry(SimpleNamespace(features=list(fit), converged=False), geo)
    np.testing.assert_allclose([f.time_std for f in loc.features], [0.002, 0.002, 0.001])
    np.testing.assert_allclose([f.position_std for f in loc.features], geo.position_std)


def test_with_geometry_weighs_by_what_the_model_fit_does_not_share():
    """The part of a geometric time's SE that comes from the mode angles' own uncertainty (the user's
    angle_std) moves the model fit's time too, which takes the same angles: the two are weighed by the rest,
    and the shared part is added back to the combined SE."""
    from types import SimpleNamespace

    from featloc.estimation.results import Feature

    fit = [Feature(index=0, time=0.103, time_std=0.001, position=np.zeros(2), position_std=np.zeros(2),
                   tip=np.zeros(3), q=np.zeros(3), from_mode="a", to_mode="b")]
    shared = 0.003
    geo = SimpleNamespace(tau=np.array([0.100]), tau_std=np.array([math.hypot(0.002, shared)]),
                          tau_std_shared=np.array([shared]), positions=np.array([[1.0, 2.0]]),
                          position_std=np.full((1, 2), 1e-4), position_cov_shared=np.zeros((1, 2, 2)))
    loc, choice = with_geometry(SimpleNamespace(features=list(fit), converged=True), geo)
    assert choice.startswith("times: combined")
    f = loc.features[0]
    np.testing.assert_allclose(f.time, 0.8 * 0.103 + 0.2 * 0.100)  # the weights of SEs 2 and 1 ms, as if exact
    # widened by the scale factor of the one pair (its difference over the SE of the unshared parts)
    scale = 0.003 / math.hypot(0.002, 0.001)
    np.testing.assert_allclose(f.time_std, math.hypot(scale * (0.8 * 0.001 + 0.2 * 0.002), shared))
    # counted as independent, the same SE would have moved the time almost onto the model fit's
    geo.tau_std_shared = np.array([0.0])
    loc, _ = with_geometry(SimpleNamespace(features=list(fit), converged=True), geo)
    assert abs(loc.features[0].time - 0.103) < abs(f.time - 0.103)


def test_a_model_fit_that_diverges_leaves_the_geometric_features():
    """The 3R finger's hole at sigma = 0.05 rad (seed 101): the model's simulation diverges at the geometric
    start, so the fit has no trajectory.  The user still gets the geometry's corners, and the result says the
    fit did not converge."""
    sc = featloc.load_scenario(LEDGE.parent / "surfaces" / "hole_finger3r.toml")
    sc = sc.replace(measurement=MeasurementSpec(smoothing_sigma="auto"))
    trace, truth = simulate_trace(sc, sc.simulation.tau, noise=0.05, seed=101)
    res = detect(sc, trace)
    loc = res.localization
    assert not loc.converged and "diverged" in loc.reason and loc.trajectory is None
    assert res.choice == "times: geometric, geometric, geometric, geometric; positions: reconstructed surface"
    np.testing.assert_allclose([f.time for f in loc.features], res.geometry.tau)
    np.testing.assert_allclose([f.position for f in loc.features], res.geometry.positions)
    assert np.all(np.abs(np.array([f.time for f in loc.features]) - truth.tau) < 15e-3)
    assert [(f.from_mode, f.to_mode) for f in loc.features] == list(zip(sc.sequence[:-1], sc.sequence[1:], strict=True))
    for f in loc.features:  # the tip where the measured joints put it at that time
        np.testing.assert_allclose(f.tip, sc.robot.tip_position(f.q))
        assert np.linalg.norm(f.tip[[0, 2]] - f.position) < sc.robot.tip_radius + 3e-3


@pytest.mark.slow
def test_a_failed_relaxation_with_a_given_sequence_falls_back_to_scored_starts(monkeypatch):
    """Where the relaxation cannot run (seen: its own start diverged on a MuJoCo friction trace), a given
    sequence is still localized from the first guesses that need no relaxation; with no sequence the error
    stands, since nothing else proposes one where geometry is blind."""
    import featloc.detection.detector as detector
    from featloc.detection.relaxation import RelaxationError

    sc = featloc.load_scenario(LEDGE.parent / "surfaces" / "friction_finger3r.toml")
    trace, truth = simulate_trace(sc, [0.29], noise=0.005, seed=3)  # far from the evenly spaced guess, 0.19 s

    def diverging(*args, **kwargs):
        raise RelaxationError("the relaxed trajectory diverges at u = u_d, v = 0")

    monkeypatch.setattr(detector, "relax", diverging)
    res = detect(sc, trace, method="relaxation")
    assert res.method == "starts" and res.relaxation is None and "the relaxation failed" in res.start
    assert res.sequence == tuple(sc.sequence)
    assert np.all(np.abs(res.localization.tau - truth.tau) < 5e-3), (res.localization.tau, truth.tau)
    # the global search over the switch times (dp_start) is what finds it: the other guesses that need no
    # relaxation are far off, and so is their fit
    from featloc.detection.hypotheses import reference_starts, spread_guess

    assert res.start.startswith("dynamic programming"), res.start
    ref = detection_reference(sc, trace)
    others = {"evenly spaced": spread_guess(ref.t0, ref.tf, 1), **reference_starts(ref, 1)}
    assert all(abs(t[0] - 0.29) > 0.05 for t in others.values()), others
    monkeypatch.setattr(detector, "_dp_starts", lambda *args: {})
    assert abs(detect(sc, trace, refine=False, method="relaxation").localization.tau[0] - 0.29) > 0.05
    with pytest.raises(RelaxationError):  # with no sequence nothing else proposes one to the relaxation
        detect(sc.replace(sequence=None), trace, method="relaxation")


@pytest.mark.slow
def test_a_given_sequence_geometry_cannot_see_is_localized_from_the_starts(monkeypatch):
    """A friction change with its sequence given: "auto" takes the first guesses that need no relaxation (the
    global search over the switch times among them) and never relaxes; "starts" without a sequence is an
    error that says what to give."""
    import featloc.detection.detector as detector

    sc = featloc.load_scenario(LEDGE.parent / "surfaces" / "friction_finger3r.toml")
    trace, truth = simulate_trace(sc, sc.simulation.tau, noise=0.005, seed=2)

    def no_relaxation(*args, **kwargs):
        raise AssertionError("relaxed")

    monkeypatch.setattr(detector, "relax", no_relaxation)
    res = detect(sc, trace)
    assert res.method == "starts" and "relaxation failed" not in res.start
    assert np.all(np.abs(res.localization.tau - truth.tau) < 5e-3), (res.localization.tau, truth.tau)
    with pytest.raises(DetectionError, match="method 'starts' localizes a given sequence"):
        detect(sc.replace(sequence=None), trace, method="starts")


def test_geometry_blind_cases(ledge):
    """Partial kinematics and friction changes are what the geometric stage cannot see."""
    from featloc.detection.detector import geometry_blind

    assert not geometry_blind(ledge, ledge.sequence)
    assert geometry_blind(ledge.replace(measurement=MeasurementSpec(measured_joints=("joint1",))), ledge.sequence)
    fr = featloc.load_scenario(LEDGE.parent / "surfaces" / "friction_finger3r.toml")
    assert geometry_blind(fr, fr.sequence) and geometry_blind(fr, None)
    bump = featloc.load_scenario(LEDGE.parent / "surfaces" / "bump_omni.toml")
    assert not geometry_blind(bump, None)  # flat and top: one angle, one friction, one geometric class
    with pytest.raises(DetectionError, match="method must be"):
        detect(ledge, simulate_trace(ledge, ledge.simulation.tau)[0], method="magic")


@pytest.mark.slow
def test_noisy_ledge(open_ledge, ledge_trace):
    """sigma = 0.005 rad, Gaussian smoothing of 5 samples (paper Sec. III), by the relaxation."""
    trace, truth = ledge_trace
    noisy = add_noise(trace, 0.005, seed=1)
    sc = open_ledge.replace(measurement=MeasurementSpec(smoothing_sigma=5.0))
    res = detect(sc, noisy, method="relaxation")
    assert res.sequence == TRUE_SEQ
    assert np.all(np.abs(res.tau0 - truth.tau) < 0.01), res.tau0
    assert res.localization.converged, res.localization.reason
    assert np.all(np.abs(res.localization.tau - truth.tau) < 0.01), res.localization.tau


@pytest.mark.slow
def test_flat_only_trace_has_no_feature(flat_only):
    res, _ = flat_only
    assert res.sequence == ("flat",)
    assert res.tau0.size == 0 and res.localization.converged and res.localization.features == []


@pytest.mark.slow
def test_given_sequence_is_kept(ledge, clean):
    """With the scenario's sequence, detection keeps it and only estimates the impulse times."""
    _, trace, truth = clean
    res = detect(ledge, trace, localize_result=False, method="relaxation")
    assert res.sequence_given and res.sequence == TRUE_SEQ
    assert np.all(np.abs(res.tau0 - truth.tau) < 0.01)
    assert res.localization is None


def test_mode_segments_fills_ambiguous_stretches_and_merges_short_runs():
    t = np.arange(100) * 1e-3
    w = np.zeros((100, 2))
    w[:, 1] = 1.0  # mode "b" (column 1) everywhere ...
    w[40:80] = [1.0, 0.0]  # ... "a" on [40, 80) ms
    w[55:60] = [0.0, 1.0]  # a 5 ms blip of "b" inside: merged away
    seq, sw = mode_segments(t, w, ("a", "b"), smoothing_window=0.001, min_segment=0.01)
    assert seq == ("b", "a", "b") and np.allclose(sw, [0.040, 0.080])
    # an uninformative stretch (modes indistinguishable) inside "a" where the weights fell back to "b"
    w2 = w.copy()
    w2[52:67] = [0.0, 1.0]
    sep = np.ones(100)
    sep[50:69] = 0.01
    seq = mode_segments(t, w2, ("a", "b"), smoothing_window=0.001, min_segment=0.01)[0]
    assert seq == ("b", "a", "b", "a", "b")
    seq, sw = mode_segments(t, w2, ("a", "b"), smoothing_window=0.001, min_segment=0.01, separation=sep)
    assert seq == ("b", "a", "b") and np.allclose(sw, [0.040, 0.080])


@pytest.mark.slow
def test_bic_selects_the_number_of_features(open_ledge, clean, flat_only):
    det_flat, flat_trace = flat_only
    det_ledge, ledge_trace, _ = clean
    flat = select_model_order(open_ledge, flat_trace, detection=det_flat, max_iter=4)
    ledge = select_model_order(open_ledge, ledge_trace, detection=det_ledge, max_iter=4)
    assert [c.K for c in flat.table] == [0, 1, 2] and [c.K for c in ledge.table] == [0, 1, 2]
    assert flat.choice.K == 0 and flat.choice.sequence == ("flat",)
    assert ledge.choice.K == 2 and ledge.choice.sequence == TRUE_SEQ
    assert all(np.isfinite(c.bic) for c in flat.table + ledge.table)
    # the ledge's two-impulse fit is far better than the single-mode one; the flat trace's single mode is exact
    assert ledge.table[2].rss < 1e-2 * ledge.table[0].rss and flat.table[0].rss < 1.0


@pytest.mark.slow
def test_cli_detect(tmp_path, flat_only):
    """``featloc detect`` on a scenario without [features] sequence: JSON with the hypothesis and the fit."""
    _, trace = flat_only
    src = LEDGE.read_text()
    assert 'sequence = ["flat", "slope", "flat"]' in src
    (tmp_path / "ledge.toml").write_text(src.replace('sequence = ["flat", "slope", "flat"]\n', ""))
    shutil.copy(LEDGE.parent / "qd.csv", tmp_path / "qd.csv")
    write_trace(tmp_path / "flat.csv", trace)
    out = tmp_path / "out.json"
    code = main(["detect", str(tmp_path / "ledge.toml"), str(tmp_path / "flat.csv"), "--json", str(out),
                 "--plot", str(tmp_path / "relax.png")])
    assert code == 0
    data = json.loads(out.read_text())
    assert data["sequence"] == ["flat"] and data["tau0"] == [] and data["converged"] is True
    for key in ("tau", "delta", "tau_std", "features", "cost"):
        assert key in data
    assert (tmp_path / "relax.png").stat().st_size > 0


def test_reduced_starts_remove_impulses_so_that_the_sequence_remains():
    """Backward elimination: the 4-corner fit seeds the ledge with any two adjacent impulses removed (each
    removal drops the mode after the impulse), and the 3-impulse staircase with the last one removed."""
    from types import SimpleNamespace

    from featloc.detection.model_order import reduced_starts

    fit = SimpleNamespace(sequence=("flat", "slope", "flat", "slope", "flat"), tau=np.array([0.1, 0.16, 0.247, 0.329]))
    ledge = sorted(tuple(v) for v in reduced_starts(fit, ("flat", "slope", "flat")).values())
    assert ledge == [(0.1, 0.16), (0.1, 0.329), (0.247, 0.329)]
    three = list(reduced_starts(fit, ("flat", "slope", "flat", "slope")).values())
    assert len(three) == 1 and np.allclose(three[0], [0.1, 0.16, 0.247])
    assert reduced_starts(fit, ("flat", "slope")) == {}  # three removals: beyond max_removed
    assert reduced_starts(fit, ("slope", "flat", "slope")) == {}  # the first mode cannot change


def test_fit_schedule_is_the_nearest_schedule_of_the_given_sequence():
    """The converged relaxation can mix the modes (weights hovering near 1/2 where the model fits the data only
    approximately): the dominant-mode segmentation then switches back and forth, the nearest schedule of the
    given sequence (max of the integrated active weight) switches once."""
    from featloc.detection.hypotheses import fit_schedule

    t = np.arange(200) * 1e-3
    rng = np.random.default_rng(3)
    w = np.zeros((200, 2))
    w[:, 0] = np.clip(0.05 + 0.05 * rng.standard_normal(200), 0, 1)  # "rough" (column 0) absent ...
    w[90:, 0] = np.clip(0.65 + 0.1 * rng.standard_normal(110), 0, 1)  # ... then present but diluted
    w[130:150, 0] = 0.42  # a 20 ms excursion below 1/2
    w[:, 1] = 1.0 - w[:, 0]
    seq = mode_segments(t, w, ("rough", "smooth"))[0]
    assert len(seq) > 2  # the dominant-mode reading adds switches
    sw = fit_schedule(t, w, ("rough", "smooth"), ("smooth", "rough"))
    assert sw.shape == (1,) and abs(sw[0] - 0.090) <= 0.002, sw
    # two switches of a three-mode sequence whose last mode has the same dynamics as the first ("bottom" of a
    # hole = "flat"): the relaxation gives all of its weight to one of them, the evidence is pooled
    w3 = np.zeros((200, 3))
    w3[:, 2] = 1.0
    w3[60:120] = [1.0, 0.0, 0.0]
    sw = fit_schedule(t, w3, ("down", "bottom", "flat"), ("flat", "down", "bottom"),
                      equivalent={"bottom": ("flat",), "flat": ("bottom",)})
    assert np.allclose(sw, [0.060, 0.120]), sw
    # intervals where the modes cannot be told apart carry no evidence: a wrong weight there does not move
    # the switch, which goes to the largest impulse spike inside the stretch
    w4 = w3.copy()
    w4[100:140] = [0.0, 0.0, 1.0]
    sep = np.ones(200)
    sep[100:140] = 0.01
    spikes = np.zeros(200)
    spikes[125] = 1.0
    sw = fit_schedule(t, w4, ("down", "bottom", "flat"), ("flat", "down", "bottom"), separation=sep,
                      impulse_signal=spikes, equivalent={"bottom": ("flat",), "flat": ("bottom",)})
    assert np.allclose(sw, [0.060, 0.125]), sw
    assert fit_schedule(t, w3, ("down", "bottom", "flat"), ("flat",)).size == 0


def test_refine_start_chooses_per_feature_among_the_candidate_times(ledge, ledge_trace):
    """One impulse time of the start is wrong, the right one is among the candidates (e.g. another hypothesis'
    time for that feature): the coordinate descent of the plastic-impact cost takes it, the other is kept."""
    from featloc.detection.detector import detection_reference
    from featloc.detection.hypotheses import refine_start, scored_start

    trace, truth = ledge_trace
    ref = detection_reference(ledge, trace)
    start = np.array([truth.tau[0], truth.tau[1] + 0.04])
    cost0 = scored_start(ledge, ref, TRUE_SEQ, {"s": start})[0]
    cost, tau, delta, changed = refine_start(ledge, ref, TRUE_SEQ, start, [0.15, truth.tau[1], 0.30, 0.36])
    assert changed and cost < cost0
    assert np.allclose(tau, truth.tau), tau
    assert delta.shape == (2, 3)
    # nothing better among the candidates: unchanged
    cost2, tau2, _, changed2 = refine_start(ledge, ref, TRUE_SEQ, tau, [0.05, 0.36])
    assert not changed2 and np.allclose(tau2, tau) and cost2 == pytest.approx(cost)


@pytest.mark.slow
def test_given_sequence_start_from_the_schedule(ledge, ledge_trace):
    """With a given sequence the nearest schedule is one of the first guesses, and the chosen start is at
    least as cheap as every hypothesis."""
    from featloc.detection.detector import detection_reference
    from featloc.detection.hypotheses import scored_start, start_hypotheses

    trace, truth = ledge_trace
    res = detect(ledge, trace, localize_result=False, method="relaxation")
    assert res.schedule_times is not None and np.all(np.abs(res.schedule_times - truth.tau) < 0.01)
    ref = detection_reference(ledge, trace)
    starts = start_hypotheses(res, ref, 2)
    assert "mode schedule" in starts
    chosen = scored_start(ledge, ref, TRUE_SEQ, {"chosen": res.start_tau0})[0]
    assert all(chosen <= scored_start(ledge, ref, TRUE_SEQ, {k: v})[0] + 1e-12 for k, v in starts.items())
    assert res.to_dict()["schedule_times"] == res.schedule_times.tolist()


def test_model_order_stops_after_orders_that_only_overfit():
    """The forward pass stops after ``patience`` orders that fit better than the best yet lose on BIC; a failed
    fit (worse than the best's) does not count, so a trace whose K = 1 and 2 fits failed still gets K = 4 tried
    (the model-order study saw three such 4-corner traces chosen as K = 0 under a plain count)."""
    from featloc.detection.model_order import stop_growing
    from featloc.detection.results import Candidate

    def row(K, rss, bic):
        return Candidate(("flat",) * (K + 1), K, rss / 2, rss, 4 * K, bic, True, np.zeros(K))

    overfit = [row(0, 100.0, 10.0), row(1, 90.0, 12.0), row(2, 85.0, 15.0)]
    assert stop_growing(overfit, 2) and not stop_growing(overfit[:2], 2) and stop_growing(overfit[:2], 1)
    failed = [row(0, 3844.0, 67.0), row(1, 3948.0, 89.9), row(2, 3945.0, 109.2)]
    assert not stop_growing(failed, 2) and not stop_growing(failed, 1)
    assert stop_growing([row(0, 100.0, 10.0), row(1, 120.0, 30.0), row(2, 80.0, 5.0), row(3, 79.0, 9.0),
                         row(4, 78.0, 13.0)], 2)  # counted above the best (K = 2) only


def _mirrored_case(src, dst):
    """The MuJoCo benchmark folder ``src`` mirrored in x into ``dst``: its planar robot (links along -z at zero,
    joints about y, inertias symmetric about the links) is its own mirror image with ``q -> -q``, so negating the
    measured and the desired angles and the modes' angles is exactly MuJoCo's mirrored world, the tip moving
    towards -x."""
    dst.mkdir()
    shutil.copy(src / "robot.urdf", dst / "robot.urdf")
    for name in ("trace.csv", "qd.csv"):
        lines = (src / name).read_text().splitlines()
        rows = [line.split(",") for line in lines[1:]]
        (dst / name).write_text("\n".join([lines[0]] + [",".join([r[0]] + [repr(-float(x)) for x in r[1:]])
                                                          for r in rows]) + "\n")
    text = (src / "scenario.toml").read_text()
    negated = re.sub(r"^(angle_deg\s*=\s*)(\S+)", lambda m: f"{m.group(1)}{-float(m.group(2))}", text, flags=re.M)
    (dst / "scenario.toml").write_text(negated)
    return dst


def test_a_trace_mirrored_in_x_gives_the_mirrored_estimates(tmp_path):
    """Nothing in featloc may assume that the tip travels towards +x (every trace of the MuJoCo benchmark does):
    the mirror image of a benchmark trace (``--seed 1`` mm025: the 3R finger, noise 0.005 rad, stick-slip up a
    59° flank) must give the same sequence with no sequence given, and the same times and mirrored corners,
    through the geometric stage and the model fit."""
    src = Path(__file__).parent / "data" / "mismatch_seed1_mm025"
    dst = _mirrored_case(src, tmp_path / "mirrored")
    runs = []
    for d in (src, dst):
        sc = featloc.load_scenario(d / "scenario.toml")
        trace = featloc.read_trace(d / "trace.csv")
        assert d == src or np.array_equal(trace.q, -featloc.read_trace(src / "trace.csv").q)
        runs.append((detect(sc, trace), detect(sc.replace(sequence=None), trace, localize_result=False)))
    (given, found), (given_m, found_m) = runs
    assert found_m.sequence == found.sequence and given_m.sequence == given.sequence
    np.testing.assert_allclose(found_m.tau0, found.tau0, atol=1e-9)
    feats, feats_m = given.localization.features, given_m.localization.features
    assert len(feats) == len(feats_m) == 2 and given_m.localization.converged == given.localization.converged
    for f, g in zip(feats, feats_m, strict=True):
        assert abs(g.time - f.time) < 1e-6 and abs(g.time_std - f.time_std) < 1e-6
        np.testing.assert_allclose(np.asarray(g.position)[:2], np.asarray(f.position)[:2] * [-1, 1], atol=1e-7)
    np.testing.assert_allclose(given_m.localization.tau, given.localization.tau, atol=1e-6)


def test_the_segments_own_angles_widen_the_reported_errors_not_the_estimates(ledge, ledge_trace):
    """A user who wrote the slope 3° off (σ = 0.005 rad): ``detect``'s geometric stage sees its segment turn from
    the mode angle (``angle_from_path``, the default), and the reported features' standard errors grow while
    their times and positions stay what they are with the prior alone (that part is shared with the model fit,
    so it changes neither the combination's weights nor the scale factor)."""
    import dataclasses

    trace, truth = ledge_trace
    modes = dict(ledge.modes)
    modes["slope"] = dataclasses.replace(modes["slope"], angle_deg=modes["slope"].angle_deg + 3.0)
    off = dataclasses.replace(ledge, modes=modes)
    noisy = add_noise(trace, 0.005, seed=3)
    seen = detect(off, noisy)
    prior = detect(off, noisy, geometry_options={"angle_from_path": False})
    slope = seen.geometry.lines[1]
    assert slope.label == "slope" and 2.0 < math.degrees(slope.angle_std) < 4.0
    assert prior.geometry.lines[1].angle_std == 0.0
    a, b = seen.localization.features, prior.localization.features
    np.testing.assert_allclose([f.time for f in a], [f.time for f in b], rtol=0, atol=1e-12)
    np.testing.assert_allclose([f.position for f in a], [f.position for f in b], rtol=0, atol=1e-12)
    assert all(fa.time_std >= fb.time_std for fa, fb in zip(a, b, strict=True))
    assert all(np.all(fa.position_std >= fb.position_std - 1e-15) for fa, fb in zip(a, b, strict=True))
    # the corners are 0.37 and 0.51 mm off: 1.9 SE with the prior alone, within 1 SE with the slope's own angle
    err = np.linalg.norm(np.array([f.position for f in a]) - truth.positions, axis=1)
    assert np.max(err / np.linalg.norm([f.position_std for f in b], axis=1)) > 1.5
    assert np.max(err / np.linalg.norm([f.position_std for f in a], axis=1)) < 1.2
