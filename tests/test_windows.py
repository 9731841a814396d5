"""Local-window localization (featloc.estimation.windows) and Reference.window, against known truth."""

from __future__ import annotations

import numpy as np
import pytest

from featloc.estimation.localization import localize
from featloc.estimation.reference import make_reference
from featloc.estimation.results import LocalizationError
from featloc.estimation.windows import feature_windows, localize_windows
from featloc.io.trace import TraceError


def test_feature_windows_stop_at_the_neighbours_midpoints_and_the_ends():
    w = feature_windows([0.10, 0.13, 0.30], 0.0, 0.32, half_width=0.04)
    np.testing.assert_allclose(w, [[0.06, 0.115], [0.115, 0.17], [0.26, 0.32]])
    np.testing.assert_allclose(feature_windows([0.01], 0.0, 0.5, 0.04), [[0.0, 0.05]])
    with pytest.raises(LocalizationError, match="half_width"):
        feature_windows([0.1], 0.0, 0.5, half_width=0.0)


def test_reference_window_keeps_the_smoothed_samples(ledge, ledge_trace):
    trace, _ = ledge_trace
    ref = make_reference(trace, ledge.robot, smoothing_sigma=5.0)
    part = ref.window(0.2, 0.3)
    t = np.asarray(ref.samples.t)
    sel = (t >= 0.2 - 1e-12) & (t <= 0.3 + 1e-12)
    np.testing.assert_array_equal(part.samples.q, ref.samples.q[sel])
    assert part.t0 == pytest.approx(t[sel][0]) and part.tf == pytest.approx(t[sel][-1])
    assert part.smoothing_sigma == 5.0 and part.raw is not None and part.raw.n_samples == int(sel.sum())
    np.testing.assert_array_equal(part.weights, ref.weights)
    with pytest.raises(TraceError, match="holds 1 sample"):
        ref.window(0.2, 0.2)


@pytest.mark.slow
def test_windows_recover_the_true_times_from_a_rough_start(ledge, ledge_trace):
    trace, truth = ledge_trace
    tau0 = truth.tau + np.array([0.004, -0.004])
    res = localize_windows(ledge, trace, tau0)
    assert res.converged, res.reason
    assert [f.index for f in res.features] == [0, 1]
    np.testing.assert_allclose(res.tau, truth.tau, atol=5e-4)
    # the whole-trace fit of the same trace: the windows agree with it (each window fits its own x0)
    whole = localize(ledge, trace, tau0)
    np.testing.assert_allclose(res.tau, whole.tau, atol=3e-4)
    pos = np.array([f.position for f in res.features])
    np.testing.assert_allclose(pos, truth.positions, atol=1e-3)
    assert np.all(np.isfinite(res.tau_std)) and np.all(res.tau_std > 0)
    assert np.all(res.windows[:, 0] < tau0) and np.all(tau0 < res.windows[:, 1])
    d = res.to_dict()
    assert len(d["fits"]) == 2 and d["converged"]


def test_windows_check_their_inputs(ledge, ledge_trace):
    trace, truth = ledge_trace
    with pytest.raises(LocalizationError, match="sequence needs 3 modes"):
        localize_windows(ledge, trace, truth.tau, sequence=("flat", "slope"))
    with pytest.raises(LocalizationError, match="finite"):
        localize_windows(ledge, trace, [truth.tau[0], np.nan])
    with pytest.raises(LocalizationError, match="estimate_x0"):
        localize_windows(ledge, trace, truth.tau, estimate_x0=False)


def test_a_window_too_short_is_a_note_not_an_exception(ledge, ledge_trace):
    trace, truth = ledge_trace
    res = localize_windows(ledge, trace, truth.tau, half_width=0.002)
    assert res.fits == [None, None] and not res.converged
    assert all("not fitted" in n for n in res.notes) and np.all(np.isnan(res.tau))
