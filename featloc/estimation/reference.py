"""The continuous reference trajectory ``x_r(t) = (q_r(t), qdot_r(t))`` of the least-squares cost (paper eq. 4).

Pipeline (paper Sec. III): a :class:`featloc.io.trace.Trace` -> conversion to model coordinates
(:meth:`featloc.model.robot.Robot.measured_to_model`, e.g. the PHANToM Omni's absolute elbow encoder) -> optional
Gaussian smoothing along time (``sigma`` in samples) -> an interpolating spline, whose derivative supplies the
joint velocities.  :class:`Reference` is the result.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from scipy.interpolate import PPoly, make_interp_spline
from scipy.ndimage import gaussian_filter1d

from featloc.io.trace import MIN_TRACE_SAMPLES, Trace, TraceError
from featloc.util import suggest

if TYPE_CHECKING:  # pragma: no cover
    from featloc.model.robot import Robot


# --------------------------------------------------------------------------------------------------------
# Continuous reference
# --------------------------------------------------------------------------------------------------------


NOISE_FLOOR = 1e-4  # rad: a trace whose estimated noise is below this is taken as noise-free (not smoothed)
# sigma_G = 5 samples at 0.005 rad (the paper's setting), and it grows as noise^(2/5): the rate of the
# bias-variance optimal bandwidth of a kernel smoother for a signal with bounded second derivative
AUTO_SMOOTHING_ANCHOR = (0.005, 5.0)
AUTO_SMOOTHING_RANGE = (1.0, 15.0)  # samples
AUTO_SMOOTHING_STEP = 2e-3
"""The longest sample step (s) the automatic smoothings were chosen at: the MuJoCo benchmark's traces are at 500 Hz
and 1 kHz.  Both rules count samples, so at a lower rate their filter spans more time.  For a longer step,
:func:`rate_scale` shrinks the sample count as ``(AUTO_SMOOTHING_STEP / dt)^(4/5)``, the bias-variance rate of a
kernel smoother's bandwidth in samples (``h ∝ (noise² dt)^(1/5)`` in time) for the same noise per sample.  Measured
on the benchmark (docs/mismatch_history.md): at 200 and 250 Hz the counted filter broke segmentations, and applied
from 1 kHz down the same rate took too much smoothing off the 500 Hz traces (their p95 at sigma >= 0.02 went from
23 to 65 ms), so between 500 Hz and 1 kHz the count stays as it is."""


STEADY_STEPS = 0.01
"""Sample times whose steps all lie within this share of their median step are taken as evenly spaced."""


def _steady(t: np.ndarray) -> bool:
    d = np.diff(t)
    med = float(np.median(d)) if d.size else 0.0
    return not (med > 0 and np.any(np.abs(d / med - 1.0) > STEADY_STEPS))


def _third_differences(q: np.ndarray, t: np.ndarray | None) -> np.ndarray:
    """Third differences of ``q`` (N, n) along its rows; with uneven sample times ``t``, the third divided
    differences times ``6 dt^3`` (``dt`` the median step), which are the same on an even grid."""
    if t is None or _steady(t):
        return np.diff(q, n=3, axis=0)
    t = np.asarray(t, float)
    d = q
    for k in (1, 2, 3):
        d = np.diff(d, axis=0) / (t[k:] - t[:-k])[:, None]
    return d * 6.0 * median_step(t) ** 3


def joint_noise(q: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
    """A robust SD (rad) of white noise per column of sampled joint angles ``q`` (N, n): third differences
    remove a smooth motion (their signal part is dt^3 times the jerk) and turn white noise of SD s into a
    series of SD sqrt(20) s; the median absolute deviation ignores the few large ones at corners.  With the
    sample times ``t`` (N,), uneven ones (lost samples, a recorder sampling irregularly) are differenced by
    their times: counted in sample order, the motion between uneven samples would pass for noise."""
    q = np.asarray(q, float)
    if q.ndim != 2 or q.shape[0] < 8:
        return np.zeros(q.shape[1] if q.ndim == 2 else 1)
    d3 = _third_differences(q, t)
    mad = np.median(np.abs(d3 - np.median(d3, axis=0)), axis=0)
    return 1.4826 * mad / math.sqrt(20.0)


def sample_times(t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, bool]:
    """The times to take the samples ``q`` (N, n) at, from their stamps ``t`` (N,): the stamps, or the even
    grid fitted to them by least squares where the stamps jitter about an even rate (each within half a step of
    that grid, so no sample is lost) and the angles are smoother in sample order than in the stamps' time (their
    third differences' median absolute deviation less than half).  That is a recorder stamping samples taken at
    a steady rate when it receives them: through the jittered stamps the velocities are off by the jitter over
    the step (seen on the MuJoCo benchmark, seed 0, stamps off by up to 0.3 steps: detection with no sequence
    lost the four friction changes it finds at sigma <= 0.005; on the fitted grid it finds the three noise-free
    ones, while at 0.005 rad the noise hides the jitter from this test).  Samples truly taken at uneven times,
    and traces with lost samples, keep their stamps.  Returns (times, whether they are the fitted grid)."""
    t = np.asarray(t, float)
    q = np.asarray(q, float).reshape(t.size, -1)
    if t.size < 8 or _steady(t):
        return t, False
    i = np.arange(t.size, dtype=float)
    slope, intercept = np.polyfit(i, t, 1)
    grid = intercept + slope * i
    if not (slope > 0 and np.max(np.abs(t - grid)) < 0.5 * slope):
        return t, False
    if estimate_noise(q) < 0.5 * estimate_noise(q, t):  # the roughness in sample order, and in the stamps' time
        return grid, True
    return t, False


def median_step(t: np.ndarray) -> float:
    """The median step (s) of sample times ``t``; nan for fewer than two."""
    t = np.asarray(t, float)
    return float(np.median(np.diff(t))) if t.size > 1 else math.nan


def estimate_noise(q: np.ndarray, t: np.ndarray | None = None) -> float:
    """The measurement noise of a trace (rad): the median over joints of :func:`joint_noise` (``t``: the
    sample times, see there)."""
    return float(np.median(joint_noise(q, t)))


def rate_scale(dt: float | None) -> float:
    """The factor on an automatic smoothing's sample count for a sample step ``dt`` (s): 1 up to
    :data:`AUTO_SMOOTHING_STEP` (and 1 % over it, for stamps rounded on the way), ``(AUTO_SMOOTHING_STEP / dt)^(4/5)``
    beyond it; 1 where ``dt`` is unknown."""
    if dt is None or not math.isfinite(dt) or dt <= AUTO_SMOOTHING_STEP * 1.01:
        return 1.0
    return (AUTO_SMOOTHING_STEP / dt) ** 0.8


def auto_smoothing(noise: float, dt: float | None = None) -> float:
    """The Gaussian filter's SD (samples) for white noise of SD ``noise`` (rad) on samples ``dt`` (s) apart: 0 below
    :data:`NOISE_FLOOR`, else ``5 (noise / 0.005)^(2/5)`` clipped to 1..15 samples, times :func:`rate_scale`."""
    if not (noise >= NOISE_FLOOR):
        return 0.0
    s0, g0 = AUTO_SMOOTHING_ANCHOR
    lo, hi = AUTO_SMOOTHING_RANGE
    return float(np.clip(g0 * (noise / s0) ** 0.4, lo, hi)) * rate_scale(dt)


def _checked_sigma(smoothing_sigma) -> float:
    """The Gaussian filter's SD in samples: a finite number >= 0, else a ValueError saying so."""
    sigma = float(smoothing_sigma)
    if not math.isfinite(sigma) or sigma < 0:
        raise ValueError(f"smoothing_sigma must be a finite number >= 0 (samples), got {smoothing_sigma}")
    return sigma


def _ppoly_of(t: np.ndarray, y: np.ndarray, k: int) -> PPoly:
    """Interpolating spline of degree ``k`` (not-a-knot ends) through ``(t, y)``, as one PPoly over (N, m)."""
    b = make_interp_spline(t, y, k=k, axis=0)
    cols = [PPoly.from_spline((b.t, b.c[:, j], b.k)) for j in range(y.shape[1])]
    return PPoly(np.stack([p.c for p in cols], axis=-1), cols[0].x, extrapolate=False)


class Reference:
    """Continuous reference ``x_r(t) = (q_r(t), qdot_r(t))`` and its time derivative (paper Sec. III).

    ``q_r`` is an interpolating spline of degree 5 (quintic, not-a-knot ends; degree 3 when asked or for
    fewer than 6 samples) through the (converted, smoothed) samples; ``qdot_r`` is its exact derivative.
    The quintic is C4, so ``qdot_r`` and ``d qdot_r / dt`` are continuous and smooth (C3, C2), which keeps
    adaptive integrators of the cost and adjoint equations happy.  All joints (and both halves of the state)
    are one piecewise polynomial, so evaluation at thousands of points is a single vectorised call.

    Evaluating outside ``[t0, tf]`` (beyond a round-off tolerance) raises :class:`ValueError`.

    Attributes: ``t0``, ``tf``, ``n`` (joints), ``nx = 2 n``, ``joint_names``, ``samples`` (the trace the
    spline interpolates: model coordinates, after smoothing), ``weights`` (2n,) state weights: 1 for the
    measured joints (both ``q`` and ``qdot``), 0 for unmeasured ones, ``spline_degree``.

    Provenance (optional, set by :func:`make_reference`; ``None`` / 0 for a reference built directly from
    prepared samples): ``raw`` (the measured trace before conversion and smoothing, in measured coordinates),
    ``smoothing_sigma`` (the Gaussian filter's SD in samples, ``mode="nearest"``) and ``q_from_measured``
    (the linear map to model coordinates, ``q_model = q_from_measured @ q_raw``).  With them the reference is
    a known linear function of the raw samples, which :mod:`featloc.estimation.uncertainty` uses to propagate the
    measurement noise to the estimates.
    """

    __slots__ = ("_samples", "_weights", "_x", "_xdot", "_t0", "_tf", "_tol", "_k", "_raw", "_sigma_g", "_qfm",
                 "_smoothing")

    def __init__(self, samples: Trace, weights: Sequence[float] | None = None, *, spline_degree: int = 5,
                 raw: Trace | None = None, smoothing_sigma: float = 0.0,
                 q_from_measured: np.ndarray | None = None, smoothing: dict | None = None):
        if not isinstance(samples, Trace):
            raise TypeError(f"Reference needs a Trace, got {type(samples).__name__}")
        if spline_degree not in (3, 5):
            raise ValueError(f"spline_degree must be 3 or 5, got {spline_degree}")
        where = samples.source or "trace"
        if samples.n_samples < MIN_TRACE_SAMPLES:
            raise TraceError(f"{where}: only {samples.n_samples} sample(s); a reference needs at least "
                             f"{MIN_TRACE_SAMPLES}")
        n = samples.n_joints
        w = np.ones(2 * n) if weights is None else np.array(weights, dtype=float)
        if w.shape != (2 * n,) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError(f"weights must be {2 * n} finite numbers >= 0, got {w!r}")
        w.flags.writeable = False
        k = spline_degree if samples.n_samples > spline_degree else 3
        p = _ppoly_of(np.asarray(samples.t), np.asarray(samples.q), k)
        d = p.derivative()
        dd = d.derivative()
        pad = np.zeros((1, *d.c.shape[1:]))
        x = PPoly(np.concatenate([p.c, np.concatenate([pad, d.c])], axis=-1), p.x, extrapolate=False)
        pad2 = np.zeros((1, *dd.c.shape[1:]))
        xdot = PPoly(np.concatenate([d.c, np.concatenate([pad2, dd.c])], axis=-1), d.x, extrapolate=False)
        self._samples = samples
        self._weights = w
        self._x = x
        self._xdot = xdot
        self._t0 = samples.t0
        self._tf = samples.tf
        self._tol = 1e-9 * max(1.0, abs(self._t0), abs(self._tf))
        if raw is not None:
            if not isinstance(raw, Trace):
                raise TypeError(f"raw must be a Trace, got {type(raw).__name__}")
            if raw.q.shape != samples.q.shape or not np.array_equal(raw.t, samples.t):
                raise ValueError(f"raw trace {raw.q.shape} must have the samples' shape {samples.q.shape} and times")
        qfm = None
        if q_from_measured is not None:
            qfm = np.array(q_from_measured, dtype=float)
            if qfm.shape != (n, n) or not np.all(np.isfinite(qfm)):
                raise ValueError(f"q_from_measured must be a finite ({n}, {n}) matrix, got shape {qfm.shape}")
            qfm.flags.writeable = False
        self._raw = raw
        self._sigma_g = _checked_sigma(smoothing_sigma)
        self._qfm = qfm
        self._smoothing = dict(smoothing) if smoothing is not None else {
            "setting": self._sigma_g, "noise_estimate": float("nan"), "sigma_G": self._sigma_g}
        self._k = k

    def __setattr__(self, name, value):
        if hasattr(self, "_k"):
            raise AttributeError("Reference is immutable")
        object.__setattr__(self, name, value)

    # -- properties ------------------------------------------------------------------------------------
    @property
    def smoothing(self) -> dict:
        """How the samples were smoothed: ``setting`` (``"auto"`` or the number asked for), ``noise_estimate``
        (rad, :func:`estimate_noise` of the measured trace) and ``sigma_G`` (the filter's SD used, samples)."""
        return dict(self._smoothing)

    @property
    def t0(self) -> float:
        return self._t0

    @property
    def tf(self) -> float:
        return self._tf

    @property
    def n(self) -> int:
        return self._samples.n_joints

    @property
    def nx(self) -> int:
        return 2 * self._samples.n_joints

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._samples.joint_names

    @property
    def samples(self) -> Trace:
        return self._samples

    @property
    def weights(self) -> np.ndarray:
        return self._weights

    @property
    def spline_degree(self) -> int:
        return self._k

    @property
    def raw(self) -> Trace | None:
        """The measured trace the reference was built from (measured coordinates, unsmoothed), if known."""
        return self._raw

    @property
    def smoothing_sigma(self) -> float:
        """SD (samples) of the Gaussian filter applied to the converted samples (0: none)."""
        return self._sigma_g

    @property
    def q_from_measured(self) -> np.ndarray:
        """``(n, n)`` map from measured to model coordinates (identity when none was given)."""
        return np.eye(self.n) if self._qfm is None else self._qfm

    # -- evaluation ------------------------------------------------------------------------------------
    def _clip(self, t):
        ta = np.asarray(t, dtype=float)
        lo, hi = self._t0 - self._tol, self._tf + self._tol
        if ta.ndim == 0:
            tv = float(ta)
            if not (lo <= tv <= hi):
                raise ValueError(f"reference evaluated at t = {tv!r}, outside its range "
                                 f"[{self._t0!r}, {self._tf!r}]")
            return min(max(tv, self._t0), self._tf)
        if ta.size and not (np.all(ta >= lo) and np.all(ta <= hi)):
            bad = ta[(ta < lo) | (ta > hi) | np.isnan(ta)].ravel()
            raise ValueError(f"reference evaluated at t = {bad[0]!r}, outside its range "
                             f"[{self._t0!r}, {self._tf!r}]")
        return np.clip(ta, self._t0, self._tf)

    def __call__(self, t) -> np.ndarray:
        """``x_r(t) = (q_r, qdot_r)``: (2n,) for scalar ``t``, (..., 2n) for an array."""
        return self._x(self._clip(t))

    def dot(self, t) -> np.ndarray:
        """``d x_r / dt = (qdot_r, qddot_r)``, same shapes as :meth:`__call__`."""
        return self._xdot(self._clip(t))

    def q(self, t) -> np.ndarray:
        return self(t)[..., : self.n]

    def qdot(self, t) -> np.ndarray:
        return self(t)[..., self.n:]

    def window(self, t_start: float, t_end: float) -> Reference:
        """The reference restricted to the samples in ``[t_start, t_end]``: the same (already smoothed) samples,
        weights and smoothing record, with a spline through only those samples.  The samples are not filtered
        again, so the window has no filter edge of its own (only the spline's ends, as any reference)."""
        t = np.asarray(self._samples.t, float)
        sel = np.flatnonzero((t >= t_start - self._tol) & (t <= t_end + self._tol))
        where = self._samples.source or "trace"
        if sel.size < MIN_TRACE_SAMPLES:
            raise TraceError(f"{where}: the window {t_start:g} .. {t_end:g} s holds {sel.size} sample(s) of the "
                             f"trace ({self._t0:g} .. {self._tf:g} s); a reference needs at least {MIN_TRACE_SAMPLES}")
        part = slice(int(sel[0]), int(sel[-1]) + 1)
        s = self._samples
        raw = None if self._raw is None else Trace(self._raw.t[part], self._raw.q[part], self._raw.joint_names,
                                                   self._raw.source)
        return Reference(Trace(s.t[part], s.q[part], s.joint_names, s.source), self._weights, spline_degree=self._k,
                         raw=raw, smoothing_sigma=self._sigma_g, q_from_measured=self._qfm, smoothing=self._smoothing)

    def __repr__(self) -> str:
        return (f"Reference(n={self.n}, t=[{self.t0:g}, {self.tf:g}], samples={self._samples.n_samples}, "
                f"degree={self._k}, weights={self._weights.tolist()})")


def _align_to_robot(trace: Trace, robot: Robot) -> Trace:
    names = tuple(robot.joint_names)
    where = trace.source or "trace"
    if trace.n_joints != len(names):
        raise TraceError(f"{where}: {trace.n_joints} joint column(s) {', '.join(trace.joint_names)}, but "
                         f"robot {robot.name!r} has {len(names)} free joints: {', '.join(names)}")
    if trace.joint_names == names:
        return trace
    if set(trace.joint_names) == set(names):
        return trace.reordered(names)
    generic = tuple(f"q{i}" for i in range(1, len(names) + 1))
    if trace.joint_names == generic:
        return Trace(trace.t, trace.q, names, trace.source)
    unknown = [n for n in trace.joint_names if n not in names]
    raise TraceError(f"{where}: joint column {unknown[0]!r} is not a free joint of robot {robot.name!r} "
                     f"({', '.join(names)}){suggest(unknown[0], names)}")


def make_reference(trace: Trace, robot: Robot | None = None, *, smoothing_sigma: float | str = 0.0,
                   measured_joints: Sequence[str] = (), spline_degree: int = 5,
                   velocity_weight: float = 1.0) -> Reference:
    """Build the continuous reference from a measured trace (paper Sec. III).

    1. With ``robot``: align the columns to ``robot.joint_names`` and convert the measured angles to model
       coordinates with ``robot.measured_to_model``.
    2. ``smoothing_sigma > 0``: Gaussian filter along time, ``sigma`` in samples
       (``scipy.ndimage.gaussian_filter1d``, ``mode="nearest"``); the paper uses 5.  ``"auto"``: from the
       noise estimated on the trace (:func:`estimate_noise`, :func:`auto_smoothing`); a noise-free trace is
       not smoothed.  The reference records both (:attr:`Reference.smoothing`).
    3. Interpolating spline of degree ``spline_degree`` (5 or 3) through the result; see :class:`Reference`.

    ``measured_joints`` (names) selects the joints whose ``q`` and ``qdot`` enter the cost (weight 1 on ``q``,
    ``velocity_weight`` on ``qdot``); the others get weight 0.  Empty means all joints are measured.
    ``velocity_weight`` 1 is the paper's ``Q = I``.  The reference's ``qdot`` is not measured but the spline's
    derivative, and across an impulse its error is of the size of the jump (the position's is ``dt`` times
    that): on the clean Section III trace it alone put tau_2 0.19 ms early, 0.04 ms with weight 0.
    """
    if not isinstance(trace, Trace):
        raise TypeError(f"make_reference expects a Trace, got {type(trace).__name__}")
    auto = isinstance(smoothing_sigma, str)
    if auto and smoothing_sigma != "auto":
        raise ValueError(f"smoothing_sigma must be 'auto' or a number >= 0 (samples), got {smoothing_sigma!r}")
    qfm = None
    if robot is not None:
        trace = _align_to_robot(trace, robot)
        q = np.asarray(robot.measured_to_model(np.array(trace.q)), dtype=float).reshape(trace.q.shape)
        qfm = np.asarray(robot.q_from_measured, dtype=float)
    else:
        q = np.array(trace.q)
    t, regularized = sample_times(trace.t, trace.q)
    noise = estimate_noise(trace.q, t)  # in measured coordinates: the encoders' noise
    sigma = auto_smoothing(noise, median_step(t)) if auto else _checked_sigma(smoothing_sigma)
    if sigma > 0:
        q = gaussian_filter1d(q, sigma, axis=0, mode="nearest")
    samples = Trace(t, q, trace.joint_names, trace.source)

    names = samples.joint_names
    if isinstance(measured_joints, str):
        measured_joints = (measured_joints,)
    measured = tuple(measured_joints)
    for name in measured:
        if name not in names:
            raise ValueError(f"measured joint {name!r} is not a joint of the trace/robot "
                             f"({', '.join(names)}){suggest(str(name), names)}")
    if measured:
        m = np.array([1.0 if n in measured else 0.0 for n in names])
    else:
        m = np.ones(len(names))
    vw = float(velocity_weight)
    if not math.isfinite(vw) or vw < 0:
        raise ValueError(f"velocity_weight must be a finite number >= 0, got {velocity_weight}")
    raw = Trace(t, trace.q, trace.joint_names, trace.source) if regularized else trace
    return Reference(samples, np.concatenate([m, vw * m]), spline_degree=spline_degree, raw=raw,
                     smoothing_sigma=sigma, q_from_measured=qfm,
                     smoothing={"setting": "auto" if auto else sigma, "noise_estimate": noise, "sigma_G": sigma,
                                "times": "even grid fitted to the stamps" if regularized else "stamps"})


def scenario_reference(scenario, trace: Trace) -> Reference:
    """:func:`make_reference` with the scenario's robot and ``[measurement]`` settings."""
    ms = scenario.measurement
    return make_reference(trace, scenario.robot, smoothing_sigma=ms.smoothing_sigma,
                          measured_joints=ms.measured_joints, velocity_weight=ms.velocity_weight)
