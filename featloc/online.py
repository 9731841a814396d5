"""Online detection: features emitted while the trace is still arriving (issue 18).

:class:`OnlineDetector` is fed one sample at a time (:meth:`OnlineDetector.push`) and keeps a sliding window
of the last ``window`` seconds.  Every ``every`` seconds of new data it refits the window with the model-free
geometric stage (:func:`featloc.detection.geometric.fit_geometry`, no sequence: the penalized fit chooses the
segments) and reconciles the window's corners with the features it tracks.  The rules (docs/online.md):

* **Trust.**  A corner of a fit counts only if the window holds at least ``lead`` seconds of data before it
  (the window's first segment is cut by the window, so a corner near its start rests on a stub of a line).
* **Identity.**  A corner is the same feature as a tracked one when their times differ by at most
  ``match_tol``; matching is one-to-one, nearest first.  A corner matching no tracked feature starts a new
  (pending) one.  So a feature is reported once, under one stable id, whatever the fits do.
* **Agreement.**  Two estimates agree when they have the same mode pair, their times differ by at most
  ``max(2 SE, 1 ms)`` (SE the larger ``tau_std`` of the two) and their positions by at most
  ``max(2 SE, 0.5 mm)`` (SE the largest coordinate ``position_std``).  The floors are ``min_agree`` and
  ``min_agree_position``.
* **Emission** (``"new"``).  A pending feature is emitted once the data extend at least ``settle`` past it and
  the last two fits both found it and agree.
* **Revision** (``"revised"``).  An emitted feature is revised when the last two fits agree with each other
  but not with what was reported (time moved beyond the rule, or another mode pair); the reason says which.
* **Retraction** (``"retracted"``).  An emitted feature is retracted when two fits in a row that fully cover
  it (its time between ``lead`` after the window's start and ``settle`` before its end) no longer find it.
  Should two fits in a row find it again, it comes back as ``"revised"`` (same id), saying so.
* **Final.**  Once a feature is less than ``lead`` after the window's start no fit can judge it: it is final.
  :meth:`OnlineDetector.finish` (end of stream) makes a last fit, emits the pending features it confirms
  (with less than ``settle`` of data after them if the stream ended) and makes everything final.

Smoothing: ``smoothing_sigma="auto"`` is estimated per fit until the window is first full, then frozen (as
:func:`featloc.detection.geometric.auto_filter` of that window) so that consecutive fits
use one filter and differ only by their data.

What it cannot do: the geometric stage needs the whole tip path, so a scenario that measures only some joints
(or features that are friction changes, which have no corner) are blind to it; such a scenario raises
:class:`OnlineError` at construction.  Mode names: a window sees only part of the surface, so no sequence is
passed to its fits; a feature's modes are the fit's labels of its two segments (the scenario's default mode
of each angle, or the first mode of that angle), so modes of equal angle share one name (a bump's top reads
``flat``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from featloc.detection.detector import geometry_blind
from featloc.detection.geometric import GeometricError, GeometricResult, auto_filter, fit_geometry
from featloc.io.trace import Trace
from featloc.model.scenario import Scenario

__all__ = ["FeatureEvent", "OnlineDetector", "OnlineError", "OnlineOptions", "OnlineStats"]

_MIN_FIT_SAMPLES = 20  # fit_geometry's own minimum
_LIVE = ("pending", "emitted", "retracted")  # states a fit can still change


class OnlineError(ValueError):
    """Bad input to the online detector (a sample, an option or the scenario); the message says what was
    expected."""


@dataclass(frozen=True)
class OnlineOptions:
    """Settings of :class:`OnlineDetector` (seconds unless said otherwise).

    Attributes:
        window: length of the sliding window refitted (s).  The fit is O(n²) in its samples: 0.16 s at 1 kHz
            takes about 15 ms on this project's reference machine.
        every: refit cadence, in seconds of new data.  ``window`` and ``every`` set the compute per second of
            trace: about (fit time) / ``every``.
        settle: data needed after a corner before it is emitted (s).
        lead: data needed in the window before a corner for the corner to be trusted (s).
        match_tol: largest time difference (s) between a fit's corner and a tracked feature that are the same.
        min_agree: time floor of the agreement rule ``max(2 SE, min_agree)`` (s).
        min_agree_position: position floor of the agreement rule (m).
        smoothing_sigma: ``"auto"`` (estimated until the window is first full, then frozen) or samples.
        min_segment: passed to :func:`fit_geometry` (s; ``None``: its default, 15 ms).
    """

    window: float = 0.16
    every: float = 0.03
    settle: float = 0.04
    lead: float = 0.03
    match_tol: float = 0.015
    min_agree: float = 0.001
    min_agree_position: float = 0.0005
    smoothing_sigma: str | float = "auto"
    min_segment: float | None = None

    def __post_init__(self):
        for name in ("window", "every", "settle", "lead", "match_tol", "min_agree",
                     "min_agree_position"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not (math.isfinite(v) and v > 0):
                raise OnlineError(f"OnlineOptions.{name} must be a duration > 0 (s), got {v!r}")
        if self.window < self.settle + self.lead + self.every:
            raise OnlineError(f"OnlineOptions.window ({self.window} s) must be at least settle + lead + every "
                              f"({self.settle + self.lead + self.every:.3g} s): else no fit covers a corner")
        s = self.smoothing_sigma
        if isinstance(s, str):
            if s != "auto":
                raise OnlineError(f"OnlineOptions.smoothing_sigma must be 'auto' or samples >= 0, got {s!r}")
        elif isinstance(s, bool) or not isinstance(s, (int, float)) or not (math.isfinite(s) and s >= 0):
            raise OnlineError(f"OnlineOptions.smoothing_sigma must be 'auto' or samples >= 0, got {s!r}")


@dataclass(frozen=True)
class FeatureEvent:
    """One report of the online detector.

    Attributes:
        kind: ``"new"`` (first report), ``"revised"`` (a new estimate replaces the reported one) or
            ``"retracted"`` (the feature is withdrawn; the estimate is the last reported one).
        id: stable feature id (0, 1, ... in order of first sighting); every event of a feature carries it.
        time, time_std: corner time and its standard error (s).
        position, position_std: corner (x, z) on the surface and standard errors (m).
        from_mode, to_mode: the fit's labels of the segments before and after the corner.
        reported_at: stream time (s) of the sample whose push produced the event.
        reason: why (for ``"revised"``/``"retracted"``, and for emissions at the end of the stream).
        revision: 0 for ``"new"``, then 1, 2, ... per revision of this feature.
    """

    kind: str
    id: int
    time: float
    time_std: float
    position: tuple[float, float]
    position_std: tuple[float, float]
    from_mode: str
    to_mode: str
    reported_at: float
    reason: str = ""
    revision: int = 0

    def to_dict(self) -> dict:
        """JSON-ready dict (plain floats and strings)."""
        return {"kind": self.kind, "id": self.id, "time": self.time, "time_std": self.time_std,
                "position": list(self.position), "position_std": list(self.position_std),
                "from_mode": self.from_mode, "to_mode": self.to_mode, "reported_at": self.reported_at,
                "reason": self.reason, "revision": self.revision}

    def line(self) -> str:
        """One readable line (the CLI's output)."""
        text = (f"{self.kind:9s} #{self.id:<3d} t = {self.time:.4f} s +- {self.time_std * 1e3:.2f} ms  "
                f"x = {self.position[0] * 1e3:8.3f} mm  z = {self.position[1] * 1e3:8.3f} mm  "
                f"{self.from_mode}->{self.to_mode}  (at t = {self.reported_at:.4f} s)")
        return f"{text}  {self.reason}" if self.reason else text


@dataclass
class OnlineStats:
    """Compute of an :class:`OnlineDetector` so far: ``fits`` refits, their wall times ``fit_times`` (s), all
    compute inside push/finish ``compute`` (s), the stream ``duration`` (s) seen, and failed fits."""

    fits: int = 0
    failed_fits: int = 0
    fit_times: list[float] = field(default_factory=list)
    compute: float = 0.0
    duration: float = 0.0

    @property
    def compute_per_second(self) -> float:
        """Compute time per second of trace (must stay below 1 to keep up)."""
        return self.compute / self.duration if self.duration > 0 else float("nan")

    def to_dict(self) -> dict:
        ft = np.asarray(self.fit_times)
        return {"fits": self.fits, "failed_fits": self.failed_fits, "compute_s": self.compute,
                "duration_s": self.duration, "compute_per_second": self.compute_per_second,
                "fit_median_s": float(np.median(ft)) if ft.size else None,
                "fit_max_s": float(ft.max()) if ft.size else None}


@dataclass
class _Estimate:
    time: float
    time_std: float
    position: tuple[float, float]
    position_std: tuple[float, float]
    modes: tuple[str, str]


@dataclass
class _Track:
    id: int
    latest: _Estimate
    previous: _Estimate | None = None  # the fit before, when it found the feature too
    reported: _Estimate | None = None
    seen: int = -1  # number of the last fit that found it
    state: str = "pending"  # pending | emitted | retracted | final | dropped
    misses: int = 0  # fits in a row that covered it and did not find it
    revisions: int = 0


class OnlineDetector:
    """Sliding-window geometric detection of corners on a stream of joint samples.

    Args:
        scenario: the robot (kinematics, tip radius) and the modes (angles) of the geometric fit.
        options: :class:`OnlineOptions`; keyword arguments override its fields (``window=0.2``, ...).
        fit: the window fitter, called as ``fit(scenario, trace, smoothing_sigma=..., min_segment=...,
            count="samples", guard_turn="modes", angle_from_path=False)``; it must return what
            :func:`fit_geometry` returns (``tau``, ``tau_std``, ``positions``, ``position_std``, ``lines``
            labels) and raise :class:`GeometricError` for a window it cannot fit.  Default :func:`fit_geometry`;
            another fitter (or a scripted one, in the tests) can be plugged in.

    Use :meth:`push` (or :meth:`push_many`) per sample as it arrives and :meth:`finish` at the end of the
    stream; each returns the :class:`FeatureEvent` s it produced.  :attr:`features` is the current list of
    reported features (latest estimate, not retracted), :attr:`events` every event so far, :attr:`stats` the
    compute.  The rules are in the module docstring.

    Raises:
        OnlineError: a scenario the geometric stage is blind to, bad options, or (from :meth:`push`) a bad
            sample.
    """

    def __init__(self, scenario: Scenario, options: OnlineOptions | None = None, *,
                 fit: Callable[..., GeometricResult] = fit_geometry, **overrides):
        if not isinstance(scenario, Scenario):
            raise OnlineError(f"OnlineDetector expects a featloc Scenario, got {type(scenario).__name__}")
        opts = options if options is not None else OnlineOptions()
        if overrides:
            unknown = sorted(set(overrides) - set(OnlineOptions.__dataclass_fields__))
            if unknown:
                raise OnlineError(f"unknown option(s) {', '.join(unknown)}; expected fields of OnlineOptions: "
                                  f"{', '.join(OnlineOptions.__dataclass_fields__)}")
            opts = OnlineOptions(**{**opts.__dict__, **overrides})
        measured = scenario.measurement.measured_joints
        if measured and set(measured) != set(scenario.robot.joint_names):
            raise OnlineError(f"scenario {scenario.name!r} measures only joints {', '.join(measured)} of "
                              f"{', '.join(scenario.robot.joint_names)}: the geometric stage is blind (it needs "
                              "the whole tip path); use the offline 'featloc detect' (dynamics) instead")
        if geometry_blind(scenario, scenario.sequence):
            raise OnlineError(f"scenario {scenario.name!r}: its features are friction changes between modes of "
                              "one angle, which have no corner: the geometric stage (and so online mode) is blind")
        self.scenario = scenario
        self.options = opts
        self._fitter = fit
        self.joint_names: tuple[str, ...] = tuple(scenario.robot.joint_names)
        n = len(self.joint_names)
        self._t = np.empty(1024)
        self._q = np.empty((1024, n))
        self._lo = 0  # first sample of the window
        self._hi = 0  # one past the last sample
        self._t0: float | None = None
        self._last_fit_end = -math.inf
        self._sigma: float | None = None if opts.smoothing_sigma == "auto" else float(opts.smoothing_sigma)
        self._tracks: list[_Track] = []
        self._n_fits = 0  # successful fits (numbers the fits for "two fits in a row")
        self._finished = False
        self.events: list[FeatureEvent] = []
        self.stats = OnlineStats()
        self.last_fit: GeometricResult | None = None

    # ---------------------------------------------------------------------------------------------------
    # input
    # ---------------------------------------------------------------------------------------------------

    def push(self, t: float, q: Sequence[float] | np.ndarray) -> list[FeatureEvent]:
        """Add one sample: time ``t`` (s, strictly increasing) and ``q``, the angles of all robot joints in
        :attr:`joint_names` order (rad).  Returns the events this sample produced (often none)."""
        start = time.perf_counter()
        if self._finished:
            raise OnlineError("push after finish(): the stream is closed; make a new OnlineDetector")
        try:
            tf = float(t)
        except (TypeError, ValueError):
            raise OnlineError(f"sample time must be a number (s), got {t!r}") from None
        if not math.isfinite(tf):
            raise OnlineError(f"sample time must be finite, got {tf!r}")
        if self._hi > 0 and not tf > self._t[self._hi - 1]:
            raise OnlineError(f"sample times must be strictly increasing: t = {tf!r} after "
                              f"t = {float(self._t[self._hi - 1])!r}")
        try:
            qa = np.asarray(q, dtype=float)
        except (TypeError, ValueError):
            raise OnlineError(f"sample at t = {tf!r}: q must be {len(self.joint_names)} numbers "
                              f"({', '.join(self.joint_names)}), got {q!r}") from None
        if qa.shape != (len(self.joint_names),):
            raise OnlineError(f"sample at t = {tf!r}: q must be {len(self.joint_names)} angles, one per joint "
                              f"({', '.join(self.joint_names)}), got shape {qa.shape}")
        bad = np.flatnonzero(~np.isfinite(qa))
        if bad.size:
            raise OnlineError(f"sample at t = {tf!r}: joint {self.joint_names[int(bad[0])]!r} is not finite "
                              f"({float(qa[bad[0]])})")
        self._append(tf, qa)
        events: list[FeatureEvent] = []
        if tf - self._last_fit_end >= self.options.every - 1e-12 and self._ready():
            events = self._refit(tf, final=False)
        self.stats.compute += time.perf_counter() - start
        return events

    def push_many(self, t: Sequence[float] | np.ndarray, Q: Sequence[Sequence[float]] | np.ndarray
                  ) -> list[FeatureEvent]:
        """:meth:`push` each row of ``Q`` (N, n) at the times ``t`` (N,); the events of all of them."""
        t = np.asarray(t, dtype=float)
        Q = np.asarray(Q, dtype=float)
        if t.ndim != 1 or Q.ndim != 2 or Q.shape[0] != t.shape[0]:
            raise OnlineError(f"push_many expects t (N,) and Q (N, {len(self.joint_names)}), got shapes "
                              f"{t.shape} and {Q.shape}")
        out: list[FeatureEvent] = []
        for ti, qi in zip(t, Q, strict=True):
            out.extend(self.push(ti, qi))
        return out

    def finish(self) -> list[FeatureEvent]:
        """End of stream: a last fit of the window, emitting the pending features it confirms; every feature is
        final afterwards.  Returns the events; further pushes raise :class:`OnlineError`."""
        if self._finished:
            return []
        start = time.perf_counter()
        events: list[FeatureEvent] = []
        if self._hi - self._lo >= _MIN_FIT_SAMPLES:
            events = self._refit(float(self._t[self._hi - 1]), final=True)
        for tr in self._tracks:
            if tr.state == "emitted":
                tr.state = "final"
            elif tr.state == "pending":
                tr.state = "dropped"
        self._finished = True
        self.stats.compute += time.perf_counter() - start
        return events

    # ---------------------------------------------------------------------------------------------------
    # state
    # ---------------------------------------------------------------------------------------------------

    @property
    def features(self) -> list[FeatureEvent]:
        """The features reported and not retracted, in time order: the latest event of each."""
        latest: dict[int, FeatureEvent] = {}
        for ev in self.events:
            latest[ev.id] = ev
        return sorted((ev for ev in latest.values() if ev.kind != "retracted"), key=lambda ev: ev.time)

    @property
    def window_start(self) -> float:
        """Stream time of the window's first sample (``nan`` before any sample)."""
        return float(self._t[self._lo]) if self._hi > self._lo else float("nan")

    def _append(self, t: float, q: np.ndarray) -> None:
        if self._t0 is None:
            self._t0 = t
        if self._hi == self._t.shape[0]:  # make room: drop what left the window, grow if still full
            keep = self._hi - self._lo
            cap = self._t.shape[0] if keep < self._t.shape[0] // 2 else 2 * self._t.shape[0]
            nt, nq = np.empty(cap), np.empty((cap, self._q.shape[1]))
            nt[:keep], nq[:keep] = self._t[self._lo:self._hi], self._q[self._lo:self._hi]
            self._t, self._q, self._lo, self._hi = nt, nq, 0, keep
        self._t[self._hi] = t
        self._q[self._hi] = q
        self._hi += 1
        # trim: the window holds the samples of the last `window` seconds
        cut = t - self.options.window
        while self._lo < self._hi - 1 and self._t[self._lo] < cut:
            self._lo += 1
        self.stats.duration = t - self._t0

    def _ready(self) -> bool:
        n = self._hi - self._lo
        span = self._t[self._hi - 1] - self._t[self._lo]
        return n >= _MIN_FIT_SAMPLES and span >= self.options.lead + self.options.settle

    # ---------------------------------------------------------------------------------------------------
    # fits
    # ---------------------------------------------------------------------------------------------------

    def _fit(self) -> GeometricResult | None:
        t = self._t[self._lo:self._hi]
        q = self._q[self._lo:self._hi]
        full = t[-1] - (self._t0 or t[0]) >= self.options.window
        sigma: str | float
        if self._sigma is not None:
            sigma = self._sigma
        else:
            sigma = auto_filter(q, t)[2]  # fit_geometry's "auto"
            if full:  # freeze the filter once the window is first full
                self._sigma = sigma
        trace = Trace(t, q, self.joint_names, source="online window")
        start = time.perf_counter()
        try:
            # each sample counts once: in a short window a steep flank climbed slowly must still make a segment
            # (counted by arc length, 14 more of 244 corners were lost in benchmarks/online.py)
            # and one pass with the guard of the largest turn between modes (fit_geometry's guard_turn); the
            # standard errors that decide agreement and revision keep the prior angle SD alone, as they were
            # measured (benchmarks/online.py), not fit_geometry's floor from each segment's own angle
            res = self._fitter(self.scenario, trace, smoothing_sigma=sigma, min_segment=self.options.min_segment,
                               count="samples", guard_turn="modes", angle_from_path=False)
        except GeometricError:
            # a window the fit cannot segment (e.g. shorter than its minimum segment): no information
            self.stats.failed_fits += 1
            return None
        finally:
            self.stats.fit_times.append(time.perf_counter() - start)
            self.stats.fits += 1
        return res

    def _refit(self, now: float, final: bool) -> list[FeatureEvent]:
        self._last_fit_end = now
        opts = self.options
        res = self._fit()
        self.last_fit = res
        w0 = float(self._t[self._lo])
        # features that left the trusted part of the window are final: no fit can judge them any more
        for tr in self._tracks:
            if tr.state in _LIVE and tr.latest.time < w0 + opts.lead:
                tr.state = {"pending": "dropped", "emitted": "final"}.get(tr.state, tr.state)
        if res is None:  # a failed fit carries no information: it neither confirms nor contradicts
            return []
        self._n_fits += 1
        corners = self._trusted(res, w0)
        # one-to-one matching, nearest first; final features take part so that a corner on one is not new
        cand = [tr for tr in self._tracks if tr.state in _LIVE or tr.state == "final"]
        pairs = sorted((abs(c.time - tr.latest.time), i, j) for i, c in enumerate(corners)
                       for j, tr in enumerate(cand))
        used_c: set[int] = set()
        match: dict[int, _Estimate] = {}
        for d, i, j in pairs:
            if d <= opts.match_tol and i not in used_c and cand[j].id not in match:
                used_c.add(i)
                match[cand[j].id] = corners[i]
        events: list[FeatureEvent] = []
        for tr in cand:
            if tr.state not in _LIVE:
                continue
            est = match.get(tr.id)
            if est is None:
                if w0 + opts.lead <= tr.latest.time <= now - opts.settle:  # the fit covered it and missed it
                    tr.misses += 1
                if tr.misses >= 2 and tr.state == "emitted":
                    tr.state = "retracted"
                    events.append(self._event("retracted", tr, tr.reported, now,
                                              f"not found by the last {tr.misses} fits that cover it"))
                elif tr.misses >= 2 and tr.state == "pending":
                    tr.state = "dropped"
                continue
            tr.misses = 0
            tr.previous = tr.latest if tr.seen == self._n_fits - 1 else None
            tr.latest, tr.seen = est, self._n_fits
            events.extend(self._judge(tr, now, final))
        for i, c in enumerate(corners):
            if i not in used_c:
                tr = _Track(id=len(self._tracks), latest=c, seen=self._n_fits)
                self._tracks.append(tr)
                events.extend(self._judge(tr, now, final))
        self.events.extend(events)
        return events

    def _judge(self, tr: _Track, now: float, final: bool) -> list[FeatureEvent]:
        """The event, if any, that the latest estimate of ``tr`` calls for (rules: module docstring)."""
        opts = self.options
        new = tr.latest
        confirmed = tr.previous is not None and self._agree(tr.previous, new)
        settled = now >= new.time + opts.settle
        if tr.state == "pending":
            # at the end of the stream no more data will come: a confirmed feature need not wait for `settle`
            if (settled and confirmed) or (final and (confirmed or settled)):
                tr.state, tr.reported = "emitted", new
                why = "" if settled and confirmed else \
                    "end of stream" + ("" if confirmed else ": seen by the last fit only")
                return [self._event("new", tr, new, now, why)]
            return []
        if tr.state == "retracted":  # found again: withdrawn too early
            if settled and confirmed:
                tr.state, tr.reported = "emitted", new
                tr.revisions += 1
                return [self._event("revised", tr, new, now, "found again by two fits in a row after its "
                                                             "retraction")]
            return []
        if tr.reported is not None and confirmed and not self._agree(tr.reported, new):
            why = self._why_moved(new, tr.reported)
            tr.reported = new
            tr.revisions += 1
            return [self._event("revised", tr, new, now, why)]
        return []

    def _tolerances(self, a: _Estimate, b: _Estimate) -> tuple[float, float]:
        """Largest time (s) and position (m) differences of two estimates that agree: 2 SE, with floors."""
        se_t = max(a.time_std, b.time_std)
        se_p = max(*a.position_std, *b.position_std)
        return (max(2.0 * se_t, self.options.min_agree) if math.isfinite(se_t) else math.inf,
                max(2.0 * se_p, self.options.min_agree_position) if math.isfinite(se_p) else math.inf)

    def _agree(self, a: _Estimate, b: _Estimate) -> bool:
        tol_t, tol_p = self._tolerances(a, b)
        return (a.modes == b.modes and abs(a.time - b.time) <= tol_t
                and math.dist(a.position, b.position) <= tol_p)

    def _why_moved(self, new: _Estimate, old: _Estimate) -> str:
        if new.modes != old.modes:
            return f"two fits agree on modes {new.modes[0]}->{new.modes[1]}, not {old.modes[0]}->{old.modes[1]}"
        tol_t, tol_p = self._tolerances(new, old)
        dt, dp = new.time - old.time, math.dist(new.position, old.position)
        if abs(dt) > tol_t:
            return f"two fits agree on a time {dt * 1e3:+.2f} ms from the reported one (tolerance {tol_t * 1e3:.2f} ms)"
        return f"two fits agree on a position {dp * 1e3:.2f} mm from the reported one (tolerance {tol_p * 1e3:.2f} mm)"

    def _trusted(self, res: GeometricResult, w0: float) -> list[_Estimate]:
        """The fit's timed corners with at least ``lead`` of data before them in the window."""
        out = []
        for k in range(res.n_corners):
            tau = float(res.tau[k])
            if not math.isfinite(tau) or tau < w0 + self.options.lead:
                continue
            out.append(_Estimate(tau, float(res.tau_std[k]),
                                 (float(res.positions[k, 0]), float(res.positions[k, 1])),
                                 (float(res.position_std[k, 0]), float(res.position_std[k, 1])),
                                 (res.lines[k].label, res.lines[k + 1].label)))
        return out

    @staticmethod
    def _event(kind: str, tr: _Track, est: _Estimate, now: float, reason: str) -> FeatureEvent:
        return FeatureEvent(kind=kind, id=tr.id, time=est.time, time_std=est.time_std, position=est.position,
                            position_std=est.position_std, from_mode=est.modes[0], to_mode=est.modes[1],
                            reported_at=now, reason=reason, revision=tr.revisions)
