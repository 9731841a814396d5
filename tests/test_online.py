"""Online mode (featloc.online, featloc watch): emission on simulated traces, bad samples, the revise/retract
rules on scripted fits, the CSV follower, and a real-speed replay through a file written by another process."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import featloc
from featloc.detection.geometric import GeometricError
from featloc.io.follow import follow_csv
from featloc.io.trace import TraceError
from featloc.online import FeatureEvent, OnlineDetector, OnlineError, OnlineOptions
from featloc.resources import bundled_path

REPO = Path(__file__).resolve().parent.parent


def _scenario(name: str):
    return featloc.load_scenario(bundled_path("scenarios", "surfaces", f"{name}.toml"))


def _run(det: OnlineDetector, trace) -> list[FeatureEvent]:
    events = det.push_many(trace.t, trace.q)
    return events + det.finish()


def _check_stream(events: list[FeatureEvent], truth_tau, tol_ms: float) -> None:
    """Every true corner reported once ("new"), in time order, nothing else, nothing retracted."""
    news = [ev for ev in events if ev.kind == "new"]
    assert [ev.kind for ev in events if ev.kind == "retracted"] == []
    assert len({ev.id for ev in news}) == len(news), "a feature reported twice"
    times = [ev.time for ev in news]
    assert times == sorted(times), "features not emitted in time order"
    assert [ev.reported_at for ev in events] == sorted(ev.reported_at for ev in events)
    assert len(news) == len(truth_tau), f"emitted {times}, truth {list(truth_tau)}"
    err = np.abs(np.array(times) - np.asarray(truth_tau)) * 1e3
    assert np.all(err < tol_ms), f"time errors {err} ms"


@pytest.mark.parametrize("name", ["ledge_finger3r", "bump_omni", "hole_finger3r"])
def test_simulated_corners_emitted_once_in_order(name):
    sc = _scenario(name)
    trace, truth = featloc.simulate_trace(sc, sc.simulation.tau, noise=0.001, seed=3)
    det = OnlineDetector(sc)
    events = _run(det, trace)
    _check_stream(events, truth.tau, tol_ms=3.0)
    pos = np.array([f.position for f in det.features])
    assert np.all(np.linalg.norm(pos - truth.positions, axis=1) < 1.5e-3)
    for ev in events:  # reported after the corner, with at least `settle` of data (none is end-of-stream here)
        assert ev.reported_at >= ev.time + det.options.settle - 1e-9
        assert ev.to_dict()["id"] == ev.id and json.dumps(ev.to_dict())
    st = det.stats
    assert st.fits > 5 and st.failed_fits == 0 and 0 < st.compute_per_second < 5


def test_noise_free_ledge_is_exact_and_cheap(ledge):
    trace, truth = featloc.simulate_trace(ledge, ledge.simulation.tau, noise=0.0)
    det = OnlineDetector(ledge)
    events = _run(det, trace)
    _check_stream(events, truth.tau, tol_ms=0.5)
    assert det.features[0].from_mode == "flat" and det.features[0].to_mode == "slope"
    # a push between refits costs microseconds; the fits set the compute
    assert det.stats.compute < 2 * sum(det.stats.fit_times) + 0.05


# ------------------------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------------------------


def test_bad_samples_raise_clear_errors(ledge):
    det = OnlineDetector(ledge)
    det.push(0.0, [0.1, 0.2, 0.3])
    with pytest.raises(OnlineError, match="strictly increasing"):
        det.push(0.0, [0.1, 0.2, 0.3])
    with pytest.raises(OnlineError, match="strictly increasing"):
        det.push(-1.0, [0.1, 0.2, 0.3])
    with pytest.raises(OnlineError, match="finite"):
        det.push(float("nan"), [0.1, 0.2, 0.3])
    with pytest.raises(OnlineError, match="3 angles, one per joint .*joint1, joint2, joint3"):
        det.push(0.001, [0.1, 0.2])
    with pytest.raises(OnlineError, match="joint 'joint2' is not finite"):
        det.push(0.001, [0.1, float("nan"), 0.3])
    with pytest.raises(OnlineError, match="must be a number"):
        det.push("soon", [0.1, 0.2, 0.3])
    with pytest.raises(OnlineError, match="push_many expects"):
        det.push_many([0.002, 0.003], [[0.1, 0.2, 0.3]])
    det.push(0.001, [0.1, 0.2, 0.3])  # the rejected samples left no trace: the stream goes on
    det.finish()
    with pytest.raises(OnlineError, match="after finish"):
        det.push(0.002, [0.1, 0.2, 0.3])
    assert issubclass(OnlineError, ValueError)


def test_bad_options_and_blind_scenarios(ledge):
    with pytest.raises(OnlineError, match="window"):
        OnlineDetector(ledge, window=0.05)
    with pytest.raises(OnlineError, match="every must be a duration"):
        OnlineDetector(ledge, every=0)
    with pytest.raises(OnlineError, match="unknown option"):
        OnlineDetector(ledge, windw=0.2)
    with pytest.raises(OnlineError, match="smoothing_sigma"):
        OnlineOptions(smoothing_sigma="lots")
    partial = ledge.replace(measurement=ledge.measurement.__class__(
        **{**ledge.measurement.__dict__, "measured_joints": ("joint1",)}))
    with pytest.raises(OnlineError, match="geometric stage is blind"):
        OnlineDetector(partial)
    with pytest.raises(OnlineError, match="friction changes"):
        OnlineDetector(_scenario("friction_finger3r"))


# ------------------------------------------------------------------------------------------------------------
# the rules, on scripted fits
# ------------------------------------------------------------------------------------------------------------


def _scripted(script):
    """A fitter returning, on its k-th call, the corners ``script[k]`` (list of (tau, x)); the rest: none."""
    calls = []

    def fit(scenario, trace, **kw):
        k = len(calls)
        calls.append(float(trace.t[-1]))
        corners = script[k] if k < len(script) else []
        if corners is None:
            raise GeometricError("scripted failure")
        n = len(corners)
        labels = ["flat", "slope"] * (n + 1)
        return SimpleNamespace(
            n_corners=n, tau=np.array([c[0] for c in corners]), tau_std=np.full(n, 0.5e-3),
            positions=np.array([[c[1], 0.0] for c in corners]).reshape(n, 2), position_std=np.full((n, 2), 1e-4),
            lines=[SimpleNamespace(label=labels[i]) for i in range(n + 1)])

    return fit, calls


def _feed(det, tf: float, dt: float = 0.001):
    out = []
    for t in np.arange(0.0, tf, dt):
        out.extend(det.push(float(t), [0.0, 0.0, 0.0]))
    return out


def test_rules_emit_revise_retract(ledge):
    # fits end at 0.070, 0.095, 0.120, ... (every 25 ms once lead + settle = 70 ms of data are there)
    c = (0.05, 0.10)
    moved = (0.056, 0.10)  # +6 ms: beyond max(2 SE, 1 ms) = 1 ms
    script = [[c], [c], [c], [moved], [(0.0502, 0.10)], [moved], [moved], [], [], []]
    fit, calls = _scripted(script)
    det = OnlineDetector(ledge, fit=fit, window=0.3, every=0.025)  # not yet full: the corner stays covered to the end
    events = _feed(det, 0.32)
    assert calls[:3] == pytest.approx([0.070, 0.095, 0.120])
    kinds = [(ev.kind, round(ev.reported_at, 3)) for ev in events]
    # new: the 2nd fit agrees with the 1st and the data extend settle (40 ms) past 0.05
    # one fit moving it (0.145) or jittering back (0.170) revises nothing; two in a row agreeing (0.195, 0.220)
    # do; then two fits covering it without it (0.245, 0.270) retract it
    assert kinds == [("new", 0.095), ("revised", 0.22), ("retracted", 0.27)]
    new, rev, ret = events
    assert new.id == rev.id == ret.id == 0
    assert rev.time == pytest.approx(0.056) and rev.revision == 1 and "+6.00 ms" in rev.reason
    assert ret.time == pytest.approx(0.056) and "not found by the last 2 fits" in ret.reason
    assert det.features == []


def test_rules_one_sighting_is_not_enough_and_failed_fits_neither_confirm_nor_deny(ledge):
    c = (0.05, 0.1)
    fit, _ = _scripted([[c], None, [(0.0535, 0.1)], [(0.0534, 0.1)], [c]])
    det = OnlineDetector(ledge, fit=fit, window=0.2, every=0.025)
    events = _feed(det, 0.2)
    # fit 2 fails (no information); fit 3 disagrees with fit 1 by 3.5 ms; fit 4 agrees with fit 3: new at 0.145
    assert [(ev.kind, round(ev.reported_at, 3)) for ev in events] == [("new", 0.145)]
    assert events[0].time == pytest.approx(0.0534)
    assert det.stats.failed_fits == 1


def test_rules_final_after_leaving_window_and_no_double_report(ledge):
    c = (0.05, 0.1)
    # the corner is found by every fit until it leaves the trusted part of the window, then a fit finds a
    # corner 10 ms off it: matched to the final feature, not reported again
    fit, _ = _scripted([[c]] * 6 + [[(0.06, 0.1)]] * 6)
    det = OnlineDetector(ledge, fit=fit, window=0.1, every=0.025, settle=0.04, lead=0.03)
    events = _feed(det, 0.3) + det.finish()
    assert [ev.kind for ev in events] == ["new"]


def test_finish_emits_a_corner_confirmed_too_late_to_settle(ledge):
    fit, _ = _scripted([[], [(0.08, 0.1)], [(0.08, 0.1)]])
    det = OnlineDetector(ledge, fit=fit, window=0.2, every=0.025)
    events = _feed(det, 0.1)  # fits at 0.070, 0.095: the corner has 15 ms of data after it
    assert events == []
    events = det.finish()  # the last fit confirms it: emitted, saying why
    assert [ev.kind for ev in events] == ["new"] and "end of stream" in events[0].reason
    assert det.finish() == []


# ------------------------------------------------------------------------------------------------------------
# the CSV follower
# ------------------------------------------------------------------------------------------------------------


def test_follow_csv_holds_a_partial_line_and_stops_when_idle(tmp_path, ledge):
    path = tmp_path / "live.csv"
    chunks = iter(["# comment\nt,joint1,joint2,joint3\n0,0.1,0.2,0.3\n0.00", "1,0.1,0.2,", "0.3\n\n0.002,1,2,3\n"])
    clock = [0.0]

    def sleep(dt):  # the "writer": each poll appends the next chunk (a line split across writes)
        clock[0] += dt
        piece = next(chunks, None)
        if piece is not None:
            with open(path, "a") as fh:
                fh.write(piece)

    rows = list(follow_csv(path, ledge.robot, follow=True, idle_timeout=0.05, poll=0.01, sleep=sleep,
                           clock=lambda: clock[0]))
    assert [t for t, _ in rows] == [0.0, 0.001, 0.002]
    assert rows[1][1].tolist() == [0.1, 0.2, 0.3]


def test_follow_csv_keeps_a_last_row_without_newline_once_the_writer_is_idle(tmp_path, ledge):
    path = tmp_path / "done.csv"
    path.write_text("t,joint1,joint2,joint3\n0,0.1,0.2,0.3\n0.001,0.4,0.5,0.6")
    clock = [0.0]

    def sleep(dt):
        clock[0] += dt

    rows = list(follow_csv(path, ledge.robot, follow=True, idle_timeout=0.02, poll=0.01, sleep=sleep,
                           clock=lambda: clock[0]))
    assert [t for t, _ in rows] == [0.0, 0.001] and rows[1][1].tolist() == [0.4, 0.5, 0.6]


def test_follow_csv_errors_name_file_and_line(tmp_path, ledge):
    path = tmp_path / "bad.csv"
    path.write_text("t,joint1,joint2,joint3\n0,0,0,0\n0.001,0,nan,0\n")
    with pytest.raises(TraceError, match=r"bad.csv: line 3, column 'joint2': non-finite"):
        list(follow_csv(path, ledge.robot))
    path.write_text("t,joint1,joint2,joint3\n0.001,0,0,0\n0.001,0,0,0\n")
    with pytest.raises(TraceError, match="line 3, column 't': times must be strictly increasing"):
        list(follow_csv(path, ledge.robot))
    path.write_text("t,joint1,joint9,joint3\n")
    with pytest.raises(TraceError, match="unknown joint column 'joint9'"):
        list(follow_csv(path, ledge.robot))
    with pytest.raises(TraceError, match="no header .* within the idle timeout"):
        list(follow_csv(tmp_path / "never.csv", ledge.robot, follow=True, idle_timeout=0.02, poll=0.005))


# ------------------------------------------------------------------------------------------------------------
# real-speed replay through a file another process writes
# ------------------------------------------------------------------------------------------------------------

_WRITER = """
import sys, time
src, dst = sys.argv[1], sys.argv[2]
lines = open(src).read().splitlines(keepends=True)
with open(dst, "w") as f:
    f.write(lines[0]); f.flush()
    w0 = time.perf_counter(); t0 = float(lines[1].split(",")[0])
    for ln in lines[1:]:
        delay = (float(ln.split(",")[0]) - t0) - (time.perf_counter() - w0)
        if delay > 0:
            time.sleep(delay)
        f.write(ln); f.flush()
"""


_BAG_WRITER = """
import sys
import featloc
from featloc.io.rosbag import record_trace
record_trace(featloc.read_trace(sys.argv[1]), sys.argv[2], realtime=True, storage=sys.argv[3])  # message by message
"""


def _watch_live(tmp_path: Path, live: Path, writer: str, idle_timeout: str, *writer_args: str):
    """``featloc watch SCENARIO LIVE --follow`` while ``writer`` (a script: source CSV, destination) writes the
    bump trace at real speed in another process; the watch's events checked against the truth."""
    name = "bump_finger3r"
    sc = _scenario(name)
    trace, truth = featloc.simulate_trace(sc, sc.simulation.tau, noise=0.001, seed=2)
    src, out = tmp_path / "src.csv", tmp_path / "events.json"
    featloc.write_trace(src, trace)
    watch = subprocess.Popen(
        [sys.executable, "-m", "featloc.cli", "watch", str(bundled_path("scenarios", "surfaces", f"{name}.toml")),
         str(live), "--follow", "--idle-timeout", idle_timeout, "--json", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
        env={**__import__("os").environ, "PYTHONPATH": str(REPO)})
    try:
        first = watch.stdout.readline()  # the watcher is ready (imports done): start writing
        assert first.startswith("watching"), first + watch.stderr.read()
        start = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", writer, str(src), str(live), *writer_args], timeout=60)
        assert done.returncode == 0
        written = time.perf_counter() - start
        rest, err = watch.communicate(timeout=60)
    finally:
        watch.kill()
    assert watch.returncode == 0, err
    assert written >= trace.tf - trace.t0 - 0.01  # the writer really took the trace's duration
    doc = json.loads(out.read_text())
    events = [FeatureEvent(**{**e, "position": tuple(e["position"]), "position_std": tuple(e["position_std"])})
              for e in doc["events"]]
    return trace, truth, events, doc, rest


@pytest.mark.slow
def test_watch_follows_a_file_written_at_real_speed(tmp_path):
    trace, truth, events, doc, rest = _watch_live(tmp_path, tmp_path / "live.csv", _WRITER, "0.5")
    _check_stream(events, truth.tau, tol_ms=3.0)
    printed = [ln for ln in rest.splitlines() if ln.startswith(("new", "revised", "retracted"))]
    assert printed == [ev.line() for ev in events]
    # the compute per second of trace is measured by benchmarks/online.py, not asserted in a timed test
    assert doc["stats"]["fits"] > 5 and math.isclose(doc["stats"]["duration_s"], trace.tf - trace.t0)


@pytest.mark.slow
@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_watch_follows_a_ros2_bag_while_it_is_recorded(tmp_path, storage):
    """The same through a ROS 2 bag that another process records at real speed; the watch ends when the
    recorder writes metadata.yaml, well before its idle timeout."""
    pytest.importorskip("rosbags")
    start = time.perf_counter()
    trace, truth, events, doc, _ = _watch_live(tmp_path, tmp_path / "rec", _BAG_WRITER, "30", storage)
    assert time.perf_counter() - start < 25  # it did not wait for the 30 s idle timeout
    _check_stream(events, np.asarray(truth.tau) - trace.t0, tol_ms=3.0)  # bag times start at the first message
    assert doc["stats"]["fits"] > 5 and math.isclose(doc["stats"]["duration_s"], trace.tf - trace.t0, rel_tol=1e-6)
