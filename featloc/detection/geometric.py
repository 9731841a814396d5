"""Model-free geometric stage: the tip-centre path of the measured joints, fitted as a polyline.

No dynamics, no initial guess.  The steps (issue 15):

1. **Path.**  The measured joints are mapped to model coordinates (``Robot.measured_to_model``), smoothed
   along time by a Gaussian filter of ``smoothing_sigma`` samples (default chosen from a robust estimate of
   the joint noise, the MAD of third differences, and below 500 Hz from the sample step), and forward
   kinematics (``Robot.tip_positions``) gives the path of the tip-sphere *centre* in the world x–z plane.
2. **Segmented fit.**  The path is cut into contiguous segments, each a straight line, by dynamic programming
   over all cuts (exact and global).  A segment's cost is the sum of squared perpendicular distances of its
   samples to its line, O(1) from prefix sums of moments, so the DP is O(n² · classes) in vectorized numpy.
   Angles are either the scenario's mode angles (``angles="scenario"``: each segment's direction is one of
   them, adjacent segments differ, free offset) or free (``angles="free"``: total least squares, with
   standard errors of angle and offset).  With no sequence, the number of segments is chosen by a BIC-type
   penalty, on the path with its slow stretches resampled by arc length (a sample slower than the median
   counts as its share of a median step: a start from rest, creep or stick-slip puts many samples on a short
   stretch whose contact-mechanics wobble would otherwise pay for a segment), and the cuts of the chosen
   segments are then placed on the samples themselves; a segment that spans less than half the path a
   minimum segment covers at the median speed is a tip held still, no face, and goes to its neighbours; a
   segment between two parallel faces that are (nearly) one line, and above them, is no surface either (a face
   joining them would be as long as their offset over the sine of its turn): where the scenario's modes can
   close the surface at less cost (a bump's far flank the tip overshot), the closing face is inserted, else the
   path left the face there and came back (a hop) and the two are one face fitted without that stretch,
   reported as an *excursion*; with a sequence, exactly that sequence is fitted (labels fixed in order).
3. **Corners.**  A corner is the intersection of adjacent *contact* lines (the centre lines moved by the tip
   radius ``r`` against their normals, i.e. onto the surface); its time ``tau`` is when the centre path
   crosses the corner's bisector (the line through the corner along ``n1 + n2``).  These are the definitions
   of ``featloc.mujoco_validation`` and of ``featloc.simulation.Truth``.  Without smoothing (a noise-free
   trace) ``tau`` is the path's own crossing, interpolated between samples.  With smoothing it is the zero
   of a continuous piecewise-quadratic fit (knot at the crossing) to the *raw* path's signed distance from
   the bisector over ``6 sigma + guard`` samples each side: the smoothed path's crossing is biased by the
   speed change at the corner (measured +0.8 ms at σ_G = 5 on the Omni ledge, -0.1 ms with the fit).
   Standard errors: the line fits' covariance propagated to the corner (finite differences), and for ``tau``
   the corner's error along the path over the speed, combined with the local fit's own error.  A segment at a
   mode angle its own samples turn away from takes that turn as its mode angle's uncertainty
   (``angle_from_path``).

Physics of the transitions.  On a face the sphere centre slides on a line ``r`` above the surface.  At a
concave corner the centre path has a kink; at a convex corner a real sphere rolls around the edge and its
centre follows an arc of radius ``r`` (half-length ``r θ/2`` each side of the bisector, up to
``r (1/cos(θ/2) - 1)`` inside the two lines, θ the turn angle), and the Gaussian smoothing rounds any kink
over a few ``sigma``.  Neither is a straight line, so a segment's *line fit* leaves out a guard of
``ceil(1.5 sigma) + arc + 1`` samples at each inner end, ``arc`` being the samples of the arc that deviate
from their line by more than the smoothed noise; the corners then come from the lines alone and are not
biased by the transition (a rolling 8 mm sphere: < 0.02 mm).  The *DP* leaves out only the arc part: the
excluded samples are charged only their expected noise cost, so a long guard would hide misfit (it hid a
bump's 14 mm top at σ = 0.02 rad); the smoothing's rounding costs every segmentation with a corner there
alike.  No guard is ever more than half a segment, and the first/last ``2 sigma`` samples (a smoothed end
carries the padded end sample's noise) are left out everywhere.

Noise and penalty.  Line fits are on the smoothed path; the penalty uses the *raw* (unsmoothed) path's noise:
``noise_sigma`` is the median over short windows of the residual RMS of a local straight-line fit to the raw
path (robust to the few windows holding a corner, and independent of the fit being penalized), floored at
:data:`NOISE_FLOOR`.  A misfit passes the smoothing unchanged while white noise is reduced to ``Σw²`` of its
variance (``Σw² = 1/(2√π sigma)``), so the cost is ``Σ r² / noise_sigma²`` (r the smoothed residuals) and the
BIC penalty per segment is ``p · log(n Σw²)`` (``n Σw²`` effectively independent samples; ``p`` = 2
parameters for a scenario angle: the cut and the offset; 3 for a free angle).  With free angles, adjacent
lines must turn by ``min_angle`` and by 3 standard errors, else the fit is redone with one segment fewer.

What geometry cannot see.  A friction change (two modes of the same angle) has no corner: this stage cannot
detect or localize it and returns nothing for it (such transitions are listed in
:attr:`GeometricResult.unseen` when a sequence is given).  Partial kinematics (only some joints measured)
give no path at all: that is the dynamics' ground (``featloc.relaxation`` / ``featloc.localization``).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from featloc.estimation.reference import joint_noise, median_step, rate_scale, sample_times
from featloc.estimation.statistics import correlation_time
from featloc.io.trace import Trace
from featloc.model.robot import Robot
from featloc.model.scenario import Mode, Scenario

__all__ = [
    "ANGLE_STD",
    "GeometricError",
    "GeometricResult",
    "NOISE_FLOOR",
    "SegmentLine",
    "auto_filter",
    "auto_smoothing_sigma",
    "fit_geometry",
]

NOISE_FLOOR = 1e-5
"""Smallest tip-path noise (m) used for the penalty: a noise-free trace is not fitted to rounding errors."""

RESOLUTION = 2e-4
"""Default ``resolution`` of :func:`fit_geometry` (m): the unit of misfit of the segmentation's penalty is
``max(noise_sigma, resolution)``.  Soft contact, fingertip compliance and surface finish bend a traced face by
tens of micrometres; on a noise-free trace the penalty in units of the (tiny) noise would cut each face into
extra segments (MuJoCo benchmark, 12 noise-free ledge/bump/hole traces: the right segments in 2 of 12 at
1e-5 m, 3 at 5e-5, 6 at 1e-4, 9 at 2e-4; noisy traces unchanged).  It does not enter the standard errors."""

ANGLE_STD = None
"""Default ``angle_std`` of :func:`fit_geometry`: ``None``, each mode's own ``[modes.X] angle_std_deg`` (how well
the user knows that slope, 0 unless given), for the standard errors (with ``angle_from_path``, at least what the
segment's own line shows).  On the MuJoCo benchmark (angles written to
1°) an SD of 1° brings the geometric stage's time errors within 2 SE from 66-72 % to 86-89 % (docs/geometric.md).
That part of a corner's time SE is ``GeometricResult.tau_std_shared``: the model fit takes the same angles, so
``detect``'s combination weighs the two times by the rest (otherwise it leaned on the model fit, whose own
standard errors are too small on such data, and its low-noise medians got worse).  Estimating each face's
direction as the inverse-variance mean of the mode's angle and its free line fit's was measured too and not
kept: better noise-free, worse at 0.005-0.05 rad."""

_ANGLE_TOL = 1e-9  # rad: mode angles closer than this are one geometric class
_LOCAL_WINDOW = 20  # samples of the local line fits of the noise estimate
_HELD_FRACTION = 0.5  # of a minimum segment's path at the median speed: less is a tip held still (_held)
_MISASSIGNED_Z = 3.0  # standard errors by which a segment's own line must be nearer another class (_misassigned)
_EXCURSION_RATIO = 0.3  # a face between its corners shorter than this share of the path along it is none (_excursion)


class GeometricError(ValueError):
    """Bad input to the geometric stage (trace, sequence or options); the message says what was expected."""


# --------------------------------------------------------------------------------------------------------
# Result
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SegmentLine:
    """One fitted segment: the *contact* (surface) line ``n · p = offset`` with ``n = (-sin a, cos a)``.

    ``angle`` (rad, from +x towards +z, as :class:`featloc.model.scenario.Mode`) and ``offset`` (m) with their
    standard errors (``angle_std`` of a scenario angle is how well the user knows it: :func:`fit_geometry`'s
    ``angle_std``, by default the mode's ``angle_std_deg``, 0 unless given);
    the tip-centre line is ``n · p = offset + r``.
    ``t_start``/``t_end`` (s) and ``i_start``/``i_end`` (sample indices, end exclusive) delimit the segment;
    ``n_fit`` samples (the segment without its guards) entered the fit, with residual RMS ``rms`` (m).
    ``centroid`` (x, z) is the mean of the fitted centre-path samples projected onto the contact line.
    """

    label: str
    angle: float
    angle_std: float
    offset: float
    offset_std: float
    t_start: float
    t_end: float
    i_start: int
    i_end: int
    n_fit: int
    rms: float
    centroid: tuple[float, float]

    @property
    def normal(self) -> np.ndarray:
        """Unit normal (x, z), pointing away from the surface."""
        return np.array([-math.sin(self.angle), math.cos(self.angle)])

    @property
    def tangent(self) -> np.ndarray:
        """Unit tangent (x, z)."""
        return np.array([math.cos(self.angle), math.sin(self.angle)])

    @property
    def angle_deg(self) -> float:
        return math.degrees(self.angle)


@dataclass(frozen=True, eq=False)
class GeometricResult:
    """Result of :func:`fit_geometry`.

    Attributes:
        sequence: label of each fitted segment: mode names (``angles="scenario"`` or a given sequence), else
            ``"free0"``, ``"free1"``, ...  Consecutive modes of the same angle are one segment.
        tau: (k,) corner times (s): when the centre path crosses each corner's bisector; ``nan`` if the
            smoothed path does not cross it between the middles of the two segments (a corner far off the
            path: nearly parallel free lines), or if it crosses it no later than the previous corner's
            (a segment too short to time both its ends): the timed corners are in order.
        tau_std: (k,) standard errors of ``tau`` (s); ``nan`` with ``tau``.
        tau_std_shared: (k,) the part of ``tau_std`` that comes from the mode angles' own uncertainty
            (``angle_std``; 0 when the angles are exact or fitted freely), the tip radius's and the tip's
            sinking into the faces (``radius_std``, ``penetration_std``): ``tau_std² = independent² + shared²``.
            The model fit takes the same angles and rigid contact, so
            :func:`featloc.detection.detector.with_geometry` combines the two times by the independent part.
        positions: (k, 2) corners (x, z) on the surface: intersections of adjacent contact lines (m).
        position_std: (k, 2) standard errors of ``positions`` (m).
        position_cov: (k, 2, 2) covariances of ``positions`` (m²).
        position_cov_shared: (k, 2, 2) the part of ``position_cov`` from what the user states they know only
            so well (``angle_std``, ``radius_std``, ``penetration_std``), not from the path's own scatter.
        lines: the segments (:class:`SegmentLine`), k + 1 of them.
        change_indices: (k,) first sample of each new segment (DP cut).
        bic: penalized cost of the segmentation (normalized cost + penalty × segments), also for a given
            sequence, so that fits of one trace with different sequences can be compared (lower is better;
            the guards, and so the costs, depend on the largest turn, so compare sequences with equal turns).
        cost: normalized cost ``Σ r² / noise_sigma²`` of the selected segmentation.
        penalty: penalty per segment used (normalized cost units).
        noise_sigma: estimated tip-path noise per raw sample (m), as used for the penalty.
        joint_noise: (n,) estimated joint noise (rad), (:func:`featloc.estimation.reference.joint_noise`).
        smoothing_sigma: Gaussian filter SD (samples) used.
        guard: samples left out of each segment's line fit at each inner end (the DP leaves out only the
            rolling-arc part of it, see the module docstring).
        min_segment: minimum segment length (samples).
        angles: ``"scenario"`` or ``"free"``.
        tip_radius: r (m) used for the contact lines.
        path: (N, 3) smoothed centre path, columns t, x, z.
        transitions: for a given sequence, the index (0-based, in that sequence) of the transition each
            corner is; ``None`` otherwise.
        unseen: transitions of the given sequence that geometry cannot see (same angle: friction changes).
        elapsed: wall time of the fit (s).
        excursions: ``(t_start, t_end)`` (s) of each stretch where the path left a face and came back to it (no
            sequence given): a segment found between two parallel faces that no face can join.  Those faces are
            one segment, fitted without the stretch's samples, and no feature is reported in it.  Mostly the tip
            off the surface (a hop, a jolt as stick-slip lets go); on the MuJoCo benchmark also a bump or hole
            whose other flank the path does not resolve (flown over, or lost in noise).
    """

    sequence: tuple[str, ...]
    tau: np.ndarray
    tau_std: np.ndarray
    tau_std_shared: np.ndarray
    positions: np.ndarray
    position_std: np.ndarray
    position_cov: np.ndarray
    position_cov_shared: np.ndarray
    lines: tuple[SegmentLine, ...]
    change_indices: np.ndarray
    bic: float
    cost: float
    penalty: float
    noise_sigma: float
    joint_noise: np.ndarray
    smoothing_sigma: float
    guard: int
    min_segment: int
    angles: str
    tip_radius: float
    path: np.ndarray
    transitions: tuple[int, ...] | None
    unseen: tuple[int, ...]
    elapsed: float
    excursions: tuple[tuple[float, float], ...] = ()

    @property
    def n_corners(self) -> int:
        return int(self.tau.shape[0])

    def surface_polyline(self) -> np.ndarray:
        """The reconstructed surface (k + 2, 2): contact point under the first path sample, the corners, the
        contact point under the last sample (each end projected onto its contact line), for plotting."""
        first, last = self.lines[0], self.lines[-1]
        r = self.tip_radius
        ends = []
        for ln, p in ((first, self.path[0, 1:]), (last, self.path[-1, 1:])):
            q = p - r * ln.normal
            ends.append(q - (ln.normal @ q - ln.offset) * ln.normal)
        return np.vstack([ends[0], self.positions.reshape(-1, 2), ends[1]])

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "sequence": list(self.sequence), "tau": self.tau.tolist(), "tau_std": self.tau_std.tolist(),
            "tau_std_shared": self.tau_std_shared.tolist(),
            "positions": self.positions.tolist(), "position_std": self.position_std.tolist(),
            "lines": [{"label": ln.label, "angle_deg": ln.angle_deg, "angle_std_deg": math.degrees(ln.angle_std),
                       "offset": ln.offset, "offset_std": ln.offset_std, "t_start": ln.t_start,
                       "t_end": ln.t_end, "rms": ln.rms} for ln in self.lines],
            "change_indices": self.change_indices.tolist(), "bic": self.bic, "noise_sigma": self.noise_sigma,
            "joint_noise": self.joint_noise.tolist(), "smoothing_sigma": self.smoothing_sigma,
            "guard": self.guard, "min_segment": self.min_segment, "angles": self.angles,
            "transitions": None if self.transitions is None else list(self.transitions),
            "unseen": list(self.unseen), "excursions": [list(e) for e in self.excursions],
            "elapsed": self.elapsed,
        }


# --------------------------------------------------------------------------------------------------------
# Noise and smoothing
# --------------------------------------------------------------------------------------------------------


def auto_smoothing_sigma(noise: float, dt: float | None = None) -> float:
    """Default Gaussian smoothing (samples) for a joint noise of ``noise`` rad on samples ``dt`` s apart: none
    below 1e-5 rad (a noise-free or finely quantized trace), 5 samples (the paper's) at 0.005 rad, growing as the
    square root of the noise, between 2 and 12 samples, times :func:`featloc.estimation.reference.rate_scale`
    (below 500 Hz, fewer samples)."""
    if not math.isfinite(noise) or noise <= 1e-5:
        return 0.0
    return float(np.clip(5.0 * math.sqrt(noise / 0.005), 2.0, 12.0)) * rate_scale(dt)


def auto_filter(q_meas: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """What ``smoothing_sigma="auto"`` of :func:`fit_geometry` takes from measured angles ``q_meas`` (N, n)
    stamped ``t`` (N,): the sample times (:func:`featloc.estimation.reference.sample_times`, as the model fit's
    reference takes them), the joint noise on them (:func:`joint_noise`) and :func:`auto_smoothing_sigma` of its
    largest value and the median sample step.  Returns ``(times, joint noise, sigma)``."""
    times = sample_times(t, q_meas)[0]
    jn = joint_noise(q_meas, times)
    return times, jn, auto_smoothing_sigma(float(jn.max()), median_step(times))


def _filter_weight_sq(sigma: float) -> float:
    """Σ w² of the (normalized) Gaussian filter of SD ``sigma`` samples: the variance ratio of smoothed
    to raw white noise; 1 without smoothing."""
    if sigma <= 0:
        return 1.0
    r = int(4.0 * sigma + 0.5)  # scipy's truncate = 4
    x = np.arange(-r, r + 1)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    w /= w.sum()
    return float(np.sum(w * w))


def _local_noise(p: np.ndarray, window: int = _LOCAL_WINDOW) -> float:
    """Median over disjoint windows of the residual SD of a local total-least-squares line (m), corrected
    for the 2 fitted parameters: the raw path's perpendicular noise (plus any short-scale misfit)."""
    n = p.shape[0] // window
    if n < 1:
        return 0.0
    w = p[: n * window].reshape(n, window, 2)
    c = w - w.mean(axis=1, keepdims=True)
    a = np.einsum("kij,kij->k", c[..., :1], c[..., :1])
    b = np.einsum("kij,kij->k", c[..., :1], c[..., 1:])
    d = np.einsum("kij,kij->k", c[..., 1:], c[..., 1:])
    lam = 0.5 * (a + d) - np.sqrt(0.25 * (a - d) ** 2 + b * b)
    var = np.maximum(lam, 0.0) / (window - 2)
    return float(math.sqrt(np.median(var)))


# --------------------------------------------------------------------------------------------------------
# Segment costs from prefix sums
# --------------------------------------------------------------------------------------------------------


class _Moments:
    """Prefix sums of a (centred) path: any window's moments in O(1).  Free angle: 1, x, z, x², xz, z²; a
    fixed angle: the distance along its normal and its square (cached per angle)."""

    def __init__(self, p: np.ndarray, on: np.ndarray | None = None):
        # on: the samples that count (None: all); the others add nothing to any window's moments
        self.p = p if on is None else p * on[:, None]
        x, z = self.p[:, 0], self.p[:, 1]
        cols = np.stack([x, z, x * x, x * z, z * z])
        self.S = np.concatenate([np.zeros((5, 1)), np.cumsum(cols, axis=1)], axis=1)
        self.count = None if on is None else np.concatenate([[0], np.cumsum(on, dtype=int)])
        self._fixed: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def counted(self, win: _Windows) -> np.ndarray:
        """Samples that count in each window of ``win``."""
        return win.m if self.count is None else np.maximum(win.diff(self.count), 1)

    def cost_fixed(self, win: _Windows, angle: float) -> np.ndarray:
        """Σ (n·p - mean)² over each window of ``win`` for the normal n of ``angle``."""
        if angle not in self._fixed:
            d = self.p @ np.array([-math.sin(angle), math.cos(angle)])
            self._fixed[angle] = (np.concatenate([[0.0], np.cumsum(d)]), np.concatenate([[0.0], np.cumsum(d * d)]))
        s1, s2 = self._fixed[angle]
        sd = win.diff(s1)
        return np.maximum(win.diff(s2) - sd * sd / self.counted(win), 0.0)

    def cost_free(self, win: _Windows) -> np.ndarray:
        """Smallest eigenvalue of each window's scatter matrix (total least squares)."""
        sx, sz, sxx, sxz, szz = (win.diff(S) for S in self.S)
        m = self.counted(win)
        a = sxx - sx * sx / m
        b = sxz - sx * sz / m
        d = szz - sz * sz / m
        return np.maximum(0.5 * (a + d) - np.sqrt(0.25 * (a - d) ** 2 + b * b), 0.0)


class _Windows:
    """Fit windows [lo, hi) of the segments [a_i, b_j) of a DP block (a: rows, b: columns).  Away from the
    diagonal the guards are not shortened, so lo depends on a only and hi on b only and a window sum of a
    prefix array is an outer difference; the rows ``>= r0`` (short segments) are gathered one by one."""

    def __init__(self, a: np.ndarray, b: np.ndarray, n: int, guard: int, end_guard: int, min_seg: int,
                 excluded_cost: float):
        self.a, self.b = a, b
        self.lo_u = np.clip(a + np.where(a > 0, guard, end_guard), 0, n)  # clipped: only near rows overflow
        self.hi_u = np.clip(b - np.where(b < n, guard, end_guard), 0, n)
        near = 4 * (guard + end_guard + _MIN_FIT) + 4  # longer segments are never shortened
        self.r0 = int(np.searchsorted(a, b[0] - near))
        lo_s, hi_s = _fit_bounds(a[self.r0:, None], b[None, :], n, guard, end_guard)
        m = np.empty((a.size, b.size), dtype=int)
        m[:] = self.hi_u[None, :] - self.lo_u[:, None]
        m[self.r0:] = hi_s - lo_s
        length = b[None, :] - a[:, None]
        self.ok = (length >= min_seg) & (m >= _MIN_FIT)
        self.lo_s = np.where(self.ok[self.r0:], lo_s, 0)
        self.hi_s = np.where(self.ok[self.r0:], hi_s, _MIN_FIT)
        self.m = np.where(self.ok, m, _MIN_FIT)
        self.extra = (length - self.m) * excluded_cost

    def diff(self, P: np.ndarray) -> np.ndarray:
        """``P[hi] - P[lo]`` for every window (inf-free: invalid windows give a dummy sum)."""
        out = P[self.hi_u][None, :] - P[self.lo_u][:, None]
        out[self.r0:] = P[self.hi_s] - P[self.lo_s]
        return out


# --------------------------------------------------------------------------------------------------------
# Dynamic programming
# --------------------------------------------------------------------------------------------------------


_MIN_FIT = 5  # samples a segment keeps for its fit when its guards are shortened


def _fit_bounds(a, b, n: int, guard: int, end_guard: int = 0):
    """Samples [lo, hi) of segment [a, b) that enter its fit: a guard at each inner end (not at the trace's
    ends, where ``end_guard`` samples are left out: a smoothed end carries the padded end sample's noise),
    shortened on a short segment so that at least half of it (and ``_MIN_FIT`` samples) remain: the excluded
    samples are charged only the expected noise, so a segment must not hide its misfit in them."""
    a = np.asarray(a)
    b = np.asarray(b)
    keep = np.maximum(_MIN_FIT, (b - a + 1) // 2)  # never exclude more than half of a segment
    g = np.minimum(guard, np.maximum(b - a - keep - 2 * end_guard, 0) // 2)
    lo = a + np.where(a > 0, g, end_guard)
    hi = b - np.where(b < n, g, end_guard)
    return lo, hi


@dataclass
class _Problem:
    mom: _Moments
    n: int
    guard: int
    end_guard: int
    min_seg: int
    excluded_cost: float  # normalized cost charged per excluded sample
    scale: float  # 1 / noise_sigma²
    # with a given sequence: the path, and how far along its line a segment must carry the tip (0: no bound)
    travel_path: np.ndarray | None = None
    min_travel: float = 0.0

    def windows(self, a: np.ndarray, b: np.ndarray) -> _Windows:
        """Fit windows of the segments [a_i, b_j) (1-D arrays, a increasing)."""
        return _Windows(a, b, self.n, self.guard, self.end_guard, self.min_seg, self.excluded_cost)

    def costs(self, win: _Windows, angle: float | None) -> np.ndarray:
        """Normalized cost (len(a), len(b)) of the segments of ``win``; inf where too short (in samples, or in
        the tip's travel along the line when ``min_travel`` is set).  Samples that do not count (off the surface)
        are charged as excluded ones, whatever the segment holding them."""
        c = self.mom.cost_free(win) if angle is None else self.mom.cost_fixed(win, angle)
        ok = win.ok if self.min_travel <= 0 else win.ok & (self._travel(win, angle) >= self.min_travel)
        if self.mom.count is None:
            return np.where(ok, c * self.scale + win.extra, np.inf)
        m = self.mom.counted(win)
        return np.where(ok & (m >= 2), c * self.scale + win.extra + (win.m - m) * self.excluded_cost, np.inf)

    def _travel(self, win: _Windows, angle: float | None) -> np.ndarray:
        """How far the tip moves from the first to the last sample of each segment of ``win``: along the line
        of ``angle``, or straight (a free line)."""
        p = self.travel_path
        last = np.minimum(win.b, self.n) - 1
        if angle is None:
            return np.linalg.norm(p[last][None, :, :] - p[win.a][:, None, :], axis=2)
        s = p @ np.array([math.cos(angle), math.sin(angle)])
        return np.abs(s[last][None, :] - s[win.a][:, None])


def _chunks(pr: _Problem, start: int):
    """Column blocks [b0, b1) of segment ends, at most ``min_seg`` wide: every start ``a <= b - min_seg`` of a
    block's segments lies before the block, so the DP values it needs are final."""
    b0 = start
    while b0 <= pr.n:
        b1 = min(b0 + pr.min_seg, pr.n + 1)
        yield b0, b1
        b0 = b1


def _dp_classes(pr: _Problem, angles: Sequence[float | None], penalty: float, adjacent_differ: bool = True):
    """Free number of segments, each of one class (an angle, or ``None`` for a free angle), adjacent classes
    different unless not ``adjacent_differ`` (one free class).  Returns (cuts, class per segment, unpenalized
    cost)."""
    n, M = pr.n, len(angles)
    F = np.full((n + 1, M), np.inf)
    arg_a = np.zeros((n + 1, M), dtype=int)
    arg_m = np.full((n + 1, M), -1, dtype=int)
    # G[a, m]: best cost of a prefix ending at a whose last class differs from m (0 at a = 0: empty prefix)
    G = np.full((n + 1, M), np.inf)
    Garg = np.full((n + 1, M), -1, dtype=int)
    G[0] = 0.0
    for b0, b1 in _chunks(pr, pr.min_seg):
        a = np.arange(0, b1 - pr.min_seg)
        b = np.arange(b0, b1)
        win = pr.windows(a, b)
        for m in range(M):
            c = pr.costs(win, angles[m]) + G[a, m][:, None]
            j = np.argmin(c, axis=0)
            F[b0:b1, m] = c[j, np.arange(b.size)] + penalty
            arg_a[b0:b1, m] = a[j]
            arg_m[b0:b1, m] = Garg[a[j], m]
        if M == 1:
            if not adjacent_differ:
                G[b0:b1, 0], Garg[b0:b1, 0] = F[b0:b1, 0], 0
        else:
            Fb = F[b0:b1]
            order = np.argsort(Fb, axis=1)
            rows = np.arange(b1 - b0)
            best, second = order[:, 0], order[:, 1]
            G[b0:b1] = Fb[rows, best][:, None]
            Garg[b0:b1] = best[:, None]
            G[b0 + rows, best] = Fb[rows, second]
            Garg[b0 + rows, best] = second
    m = int(np.argmin(F[n]))
    total = float(F[n, m])
    if not math.isfinite(total):
        raise GeometricError("no segmentation satisfies the minimum segment length; shorten min_segment")
    cuts, labels = [], []
    b_ = n
    while b_ > 0:
        labels.append(m)
        a_ = int(arg_a[b_, m])
        m_prev = int(arg_m[b_, m])
        if a_ > 0:
            cuts.append(a_)
        b_, m = a_, m_prev
    return cuts[::-1], labels[::-1], total - len(labels) * penalty


def _dp_sequence(pr: _Problem, angles: Sequence[float | None]):
    """Exactly ``len(angles)`` segments in that order.  Returns (cuts, cost)."""
    n, K = pr.n, len(angles)
    F = np.full((K + 1, n + 1), np.inf)  # F[k, b]: best cost of k segments covering [0, b)
    F[0, 0] = 0.0
    arg = np.zeros((K + 1, n + 1), dtype=int)
    for b0, b1 in _chunks(pr, pr.min_seg):
        a = np.arange(0, b1 - pr.min_seg)
        b = np.arange(b0, b1)
        win = pr.windows(a, b)
        cache: dict[float | None, np.ndarray] = {}
        for k in range(1, K + 1):
            if b1 <= pr.min_seg * k:
                break
            ang = angles[k - 1]
            if ang not in cache:
                cache[ang] = pr.costs(win, ang)
            c = cache[ang] + F[k - 1, a][:, None]
            j = np.argmin(c, axis=0)
            F[k, b0:b1] = c[j, np.arange(b.size)]
            arg[k, b0:b1] = a[j]
    total = float(F[K, n])
    if not math.isfinite(total):
        raise GeometricError(f"the trace ({n} samples) is too short for {K} segments of at least "
                             f"{pr.min_seg} samples; shorten min_segment")
    cuts = []
    b_ = n
    for k in range(K, 1, -1):
        b_ = int(arg[k, b_])
        cuts.append(b_)
    return cuts[::-1], total


# --------------------------------------------------------------------------------------------------------
# Line fits, corners, times
# --------------------------------------------------------------------------------------------------------


def _fit_line(p: np.ndarray, angle: float | None):
    """(angle, centre offset at the centroid line, centroid, residual var, Σ s²) of samples ``p`` (m, 2)."""
    cen = p.mean(axis=0)
    c = p - cen
    if angle is None:
        S = c.T @ c
        w, v = np.linalg.eigh(S)
        t = v[:, 1]
        if t[0] < 0 or (t[0] == 0 and t[1] < 0):  # direction of travel along +x by convention
            t = -t
        angle = math.atan2(t[1], t[0])
    nrm = np.array([-math.sin(angle), math.cos(angle)])
    tan = np.array([math.cos(angle), math.sin(angle)])
    d = c @ nrm
    s = c @ tan
    return angle, float(nrm @ cen), cen, d, float(s @ s)


def _fit_face(p: np.ndarray, off: np.ndarray, angle: float | None):
    """:func:`_fit_line` of the samples ``p`` that are not ``off`` (all of them when fewer than 2 are left: a
    fit window all off the surface, the cuts placed again around an excursion), and how many entered it."""
    on = p[~off]
    if on.shape[0] < 2:
        on = p
    return _fit_line(on, angle), on.shape[0]


def _line_variances(d: np.ndarray, ss: float, free: bool, noise: float, w2: float) -> tuple[float, float]:
    """(variance of the normal shift at the centroid, variance of the angle) of a line fitted to ``m``
    smoothed samples with residuals ``d`` (in path order) and tangential spread ``ss = Σ s²``.  The smoothed
    residual variance is at least the smoothed noise ``noise² w2``.  The residuals count as ``m / c``
    independent samples, ``c`` their correlation time (:func:`featloc.estimation.statistics.correlation_time`,
    at most ``m / 4`` lags), at least the smoothing's ``1/w2``: on the MuJoCo benchmark only 63-70 % of the
    corners' time errors were within 2 standard errors with the smoothing's correlation alone
    (docs/geometric.md)."""
    m = d.size
    c = max(1.0 / w2, correlation_time(d, max_lag=m // 4) if m >= 8 else 1.0)
    # the fit absorbs ~c samples' worth of residual per parameter
    dof = max(m - (2 if free else 1) * c, 0.25 * m, 1.0)
    var_s = max(float(d @ d) / dof, noise**2 * w2)
    var_shift = var_s / max(m / c, 1.0)
    var_ang = var_s * c / max(ss, 1e-30) if free else 0.0
    return var_shift, var_ang


def _angle_bias_sq(p: np.ndarray, off: np.ndarray, angle: float, noise: float, w2: float) -> float:
    """A method-of-moments estimate of the squared error of the mode ``angle`` (rad²) that a segment's samples
    ``p`` (those not ``off``, as :func:`_fit_face`) show: ``(θ_free - angle)² - var(θ_free)``, at least 0, with
    ``θ_free`` their own total-least-squares line's angle (the difference taken modulo π: a line has no
    direction) and its variance from :func:`_line_variances`."""
    (free, _, _, d, ss), _ = _fit_face(p, off, None)
    diff = (free - angle + 0.5 * math.pi) % math.pi - 0.5 * math.pi
    return max(diff * diff - _line_variances(d, ss, True, noise, w2)[1], 0.0)


def _free_lines(path: np.ndarray, cuts, n: int, guard: int, end_guard: int, noise: float,
                w2: float) -> list[tuple[float, float]]:
    """(angle, variance of the angle) of each segment's own free line, the segments cut at ``cuts``."""
    bounds = [0, *cuts, n]
    fits = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        lo, hi = (int(x) for x in _fit_bounds(a, b, n, guard, end_guard))
        ang, _, _, d, ss = _fit_line(path[lo:hi], None)
        fits.append((ang, _line_variances(d, ss, True, noise, w2)[1]))
    return fits


def _weak_turn(path: np.ndarray, cuts, n: int, guard: int, end_guard: int, noise: float, w2: float,
               min_angle: float) -> bool:
    """Whether two adjacent free lines of the segments cut at ``cuts`` turn by less than ``min_angle`` or
    than 3 standard errors of the turn: no corner that can be localized."""
    fits = _free_lines(path, cuts, n, guard, end_guard, noise, w2)
    for (a1, v1), (a2, v2) in zip(fits[:-1], fits[1:], strict=True):
        if abs(a2 - a1) < max(min_angle, 3.0 * math.sqrt(v1 + v2)):
            return True
    return False


def _misassigned(path: np.ndarray, cuts, n: int, guard: int, end_guard: int, noise: float, w2: float,
                 cls: Sequence[int], angles: Sequence[float], z_min: float = _MISASSIGNED_Z):
    """The segment, cut at ``cuts`` and of classes ``cls``, whose own free line is nearer another class's
    angle than its own by the most standard errors of that line's angle, at least ``z_min``; as (segment,
    nearest class), or ``None``.  The classes are chosen on the arc-resampled path and the cuts then placed
    on the samples, which can move a cut far enough that a segment's class no longer describes it."""
    worst, out = z_min, None
    for k, (ang, var) in enumerate(_free_lines(path, cuts, n, guard, end_guard, noise, w2)):
        near = min(range(len(angles)), key=lambda c: abs(ang - angles[c]))
        z = (abs(ang - angles[cls[k]]) - abs(ang - angles[near])) / max(math.sqrt(var), 1e-12)
        if z >= worst:
            worst, out = z, (k, near)
    return out


def _held_travel(path: np.ndarray, min_seg: int) -> float:
    """How far along its line a face must carry the tip: :data:`_HELD_FRACTION` of the path a minimum segment
    covers at the median speed (less is a tip held still)."""
    return _HELD_FRACTION * min_seg * float(np.median(np.linalg.norm(np.diff(path, axis=0), axis=1)))


def _held(path: np.ndarray, bounds: Sequence[int], angles: Sequence[float | None], min_seg: int) -> list[int]:
    """Segments whose samples ``[bounds[k], bounds[k+1])`` span less than :func:`_held_travel` along their line:
    the tip stood (nearly) still there."""
    travel = _held_travel(path, min_seg)
    out = []
    for k, ang in enumerate(angles):
        if ang is None:
            continue
        s = path[bounds[k]:bounds[k + 1]] @ np.array([math.cos(ang), math.sin(ang)])
        if s.size and float(s.max() - s.min()) < travel:
            out.append(k)
    return out


def _faces(path: np.ndarray, bounds: Sequence[int], angles: Sequence[float], n: int, guard: int,
           end_guard: int, off: np.ndarray) -> list[tuple[int, float, bool, bool]] | None:
    """For each inner segment k: (k, its face's length between its corners with its neighbours over the path its
    samples trace along it, whether its neighbours are of one angle, whether most of its samples lie above them
    then).  The lines are the centre lines, of the scenario's ``angles``, fitted without the samples ``off``;
    ``None`` when a segment has too few samples for its line."""
    lines = []
    for k in range(len(bounds) - 1):
        lo, hi = (int(x) for x in _fit_bounds(bounds[k], bounds[k + 1], n, guard, end_guard))
        keep = ~off[lo:hi]
        if np.count_nonzero(keep) < 2:
            return None
        ang, c_off = _fit_line(path[lo:hi][keep], angles[k])[:2]
        lines.append((ang, c_off))
    out = []
    for k in range(1, len(lines) - 1):
        u = np.array([math.cos(lines[k][0]), math.sin(lines[k][0])])
        if u @ (path[bounds[k + 2] - 1] - path[bounds[k - 1]]) < 0:  # along the travel (a path towards -x)
            u = -u
        face = float((_intersect(lines[k], lines[k + 1]) - _intersect(lines[k - 1], lines[k])) @ u)
        seg = path[bounds[k]:bounds[k + 1]]
        s = seg @ u
        extent = float(s.max() - s.min())
        same = abs(lines[k - 1][0] - lines[k + 1][0]) <= _ANGLE_TOL
        a = lines[k - 1][0]
        above = same and bool(np.mean(seg @ np.array([-math.sin(a), math.cos(a)])
                                      > 0.5 * (lines[k - 1][1] + lines[k + 1][1])) >= 0.5)
        out.append((k, face / extent if extent > 0 else math.inf, same, above))
    return out


def _excursion(path: np.ndarray, bounds: Sequence[int], angles: Sequence[float], n: int, guard: int,
               end_guard: int, off: np.ndarray, ratio: float = _EXCURSION_RATIO) -> int | None:
    """The inner segment between two of one angle whose face, between its corners with them, is shorter than
    ``ratio`` of the path its samples trace along it (or runs backwards), the most so; ``None`` if none is.

    Two parallel faces joined by a single third one are as far apart as that face is long times the sine of
    its turn: where the neighbours are (nearly) one line, the path between them left the surface and came back
    to it (a hop off the face, a jolt as stick-slip lets go: the MuJoCo benchmark's tips rose 1-10 mm for
    15-60 ms) instead of tracing a face.  Only a segment mostly above the two (on the air side) is taken: one
    inside the material is part of a feature the fit missed."""
    faces = _faces(path, bounds, angles, n, guard, end_guard, off) or []
    worst, out = ratio, None
    for k, r, same, above in faces:
        if same and above and r < worst:
            worst, out = r, k
    return out


def _consistent(path: np.ndarray, bounds: Sequence[int], angles: Sequence[float], n: int, guard: int,
                end_guard: int, off: np.ndarray, ratio: float = _EXCURSION_RATIO) -> bool:
    """Whether every inner segment's face, between its corners, is at least ``ratio`` of the path its samples
    trace along it (in order): the segments can be faces of one surface."""
    faces = _faces(path, bounds, angles, n, guard, end_guard, off)
    return faces is not None and all(r >= ratio for _, r, _, _ in faces)


def _off_face(path: np.ndarray, bounds: Sequence[int], angles: Sequence[float], a: int, b: int,
              off: np.ndarray, threshold: float) -> tuple[int, int]:
    """The excursion ``[a, b)`` (a segment left out) as the stretch where the tip was off the face: from the
    first to the last sample more than ``threshold`` above the centre line of the segment that now holds it
    (fitted without the samples ``off``), grown over its neighbours while they stay above.  The cuts around
    the segment left out were where the fit chose, not where the tip left the face.  Updates ``off``."""
    k = int(np.searchsorted(bounds, a, side="right")) - 1
    lo, hi = bounds[k], bounds[k + 1]
    keep = ~off[lo:hi]
    if np.count_nonzero(keep) < 2:
        return a, b
    ang, c_off = _fit_line(path[lo:hi][keep], angles[k])[:2]
    above = path @ np.array([-math.sin(ang), math.cos(ang)]) - c_off > threshold
    inside = a + np.flatnonzero(above[a:b])
    if inside.size == 0:
        return a, b
    off[a:b] = False
    a, b = int(inside[0]), int(inside[-1]) + 1
    while a > lo and above[a - 1]:
        a -= 1
    while b < hi and above[b]:
        b += 1
    off[a:b] = True
    return a, b


def _largest_turn(angles: Sequence[float], cls: Sequence[int]) -> float:
    """Largest |angle change| (rad) between adjacent segments of classes ``cls``; 0 for one segment."""
    return max((abs(angles[c1] - angles[c0]) for c0, c1 in zip(cls[:-1], cls[1:], strict=True)), default=0.0)


def _bridged_turn(angles: Sequence[float], cls: Sequence[int]) -> float | None:
    """Largest turn (rad) of ``cls`` once every adjacent pair that some mode's angle lies strictly between (a
    bump's up flank straight into its down flank) has that face inserted, the one that leaves the smaller turns;
    ``None`` when no pair has one."""
    turns, any_between = [], False
    for c0, c1 in itertools.pairwise(cls):
        a0, a1 = angles[c0], angles[c1]
        inner = [max(abs(y - a0), abs(a1 - y)) for y in angles if min(a0, a1) < y < max(a0, a1)]
        any_between |= bool(inner)
        turns.append(min(inner) if inner else abs(a1 - a0))
    return max(turns) if any_between else None


def _slow_resampled(path: np.ndarray) -> np.ndarray:
    """``path`` with its slow stretches resampled by arc length: a sample counts as its step of arc length in
    median steps, at most one, and the path is interpolated at whole counts.  Where the tip is slow (a start
    from rest, creep, stick-slip, a flank climbed slowly) many samples lie on a short stretch of path; counted
    one by one, their contact-mechanics deviations from a line of a few tenths of a millimetre pay for an extra
    segment (the MuJoCo benchmark's extra 1-2 mm stubs).  Samples at the median speed or faster are kept."""
    step = np.linalg.norm(np.diff(path, axis=0), axis=1)
    ds = float(np.median(step))
    if not ds > 0:
        return path
    u = np.concatenate([[0.0], np.cumsum(np.minimum(1.0, step / ds))])
    ui = np.arange(0.0, u[-1] + 1e-9, 1.0)
    return np.column_stack([np.interp(ui, u, path[:, 0]), np.interp(ui, u, path[:, 1])])


def _intersect(l1, l2) -> np.ndarray:
    """Intersection of lines given as (angle, offset): ``n(angle) · p = offset``."""
    a1, c1 = l1
    a2, c2 = l2
    N = np.array([[-math.sin(a1), math.cos(a1)], [-math.sin(a2), math.cos(a2)]])
    if abs(math.sin(a2 - a1)) < 1e-9:  # parallel: no corner
        return np.full(2, np.nan)
    return np.linalg.solve(N, np.array([c1, c2]))


def _corner_cov(seg1, seg2, var_radius: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corner of two contact lines, its 2x2 covariance and the part of it from the user's own uncertainty of the
    mode angles, the tip radius and the tip's sinking.  Each ``seg`` is (angle, offset, centroid, var_angle,
    var_shift, mode_angle, var_sink): the line through ``centroid`` (on the contact line) with normal shift
    ``var_shift`` and rotation ``var_angle`` about it, independent; ``mode_angle``: the angle is the
    scenario's, so ``var_angle`` is the user's uncertainty of it; ``var_sink``: how deep the tip may sink into
    this face (a normal shift of its own).  ``var_radius``: the tip radius's variance, which moves both contact
    lines together (each is its centre line moved by the radius)."""

    def line(angle, dshift, cen, dangle):
        a = angle + dangle
        n = np.array([-math.sin(a), math.cos(a)])
        return a, float(n @ cen) + dshift

    def corner(x):
        return _intersect(line(seg1[0], x[1] - x[4], seg1[2], x[0]), line(seg2[0], x[3] - x[4], seg2[2], x[2]))

    P = corner(np.zeros(5))
    J = np.zeros((2, 5))
    for i, h in enumerate((1e-6, 1e-9, 1e-6, 1e-9, 1e-9)):
        e = np.zeros(5)
        e[i] = h
        J[:, i] = (corner(e) - corner(-e)) / (2 * h)
    C = np.diag([seg1[3], seg1[4] + seg1[6], seg2[3], seg2[4] + seg2[6], var_radius])
    shared = np.diag([seg1[3] if seg1[5] else 0.0, seg1[6], seg2[3] if seg2[5] else 0.0, seg2[6], var_radius])
    return P, J @ C @ J.T, J @ shared @ J.T


def _crossing(t: np.ndarray, p: np.ndarray, P: np.ndarray, u: np.ndarray, i0: int, lo: int, hi: int):
    """Time at which ``(p(t) - P) · u`` changes sign from - to +, nearest to sample ``i0`` within [lo, hi);
    linear interpolation.  Returns (time, index) or (nan, -1)."""
    d = (p[lo:hi] - P) @ u
    idx = np.flatnonzero((d[:-1] < 0) & (d[1:] >= 0))
    if idx.size == 0:
        return float("nan"), -1
    j = int(idx[np.argmin(np.abs(idx + lo - i0))])
    d0, d1 = d[j], d[j + 1]
    f = 0.0 if d1 == d0 else -d0 / (d1 - d0)
    i = j + lo
    return float(t[i] + f * (t[i + 1] - t[i])), i


def _hinge_time(t: np.ndarray, d: np.ndarray, t_guess: float, dt: float):
    """Zero crossing of a continuous piecewise-quadratic fit to ``d(t)`` (the raw path's signed distance from
    the bisector): ``d = a_k (t - tau) + b_k (t - tau)²`` on each side k of ``tau``, by least squares, ``tau``
    scanned on a grid of dt/4 within 3 samples of ``t_guess`` and refined by a parabola through the best three.
    Unlike the crossing of a smoothed path it is not biased by the speed change at the corner.  Returns
    (tau, variance of tau from the fit (s²), speed |d'| at tau) or None when the fit is degenerate."""
    if t.size < 8:
        return None

    def solve(tau):
        x = t - tau
        before = x < 0
        X = np.column_stack([np.where(before, x, 0.0), np.where(before, x * x, 0.0),
                             np.where(before, 0.0, x), np.where(before, 0.0, x * x)])
        try:
            coef = np.linalg.solve(X.T @ X, X.T @ d)
        except np.linalg.LinAlgError:
            return np.inf, np.zeros(4), X
        res = d - X @ coef
        return float(res @ res), coef, X

    grid = t_guess + dt * np.arange(-12, 13) / 4.0
    rss = np.array([solve(g)[0] for g in grid])
    if not np.all(np.isfinite(rss)):
        return None
    j = int(np.clip(np.argmin(rss), 1, grid.size - 2))
    y0, y1, y2 = rss[j - 1], rss[j], rss[j + 1]
    den = y0 - 2.0 * y1 + y2
    h = grid[1] - grid[0]
    tau = grid[j] + (0.5 * h * (y0 - y2) / den if den > 0 else 0.0)
    rs, coef, X = solve(tau)
    x = t - tau
    slope = np.where(x < 0, coef[0] + 2 * coef[1] * x, coef[2] + 2 * coef[3] * x)
    J = np.column_stack([-slope, X])
    dof = max(t.size - 5, 1)
    try:
        cov = (rs / dof) * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return None
    speed = 0.5 * (abs(coef[0]) + abs(coef[2]))
    if not (np.isfinite(cov[0, 0]) and speed > 0):
        return None
    return float(tau), float(max(cov[0, 0], 0.0)), float(speed)


# --------------------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------------------


def _aligned_q(trace: Trace, robot: Robot) -> np.ndarray:
    if not isinstance(trace, Trace):
        raise GeometricError(f"fit_geometry expects a featloc Trace, got {type(trace).__name__}")
    names = tuple(robot.joint_names)
    where = trace.source or "trace"
    if trace.n_joints != len(names):
        raise GeometricError(f"{where}: {trace.n_joints} joint column(s) ({', '.join(trace.joint_names)}), but "
                             f"robot {robot.name!r} has {len(names)} free joints ({', '.join(names)}); the "
                             "geometric stage needs all joints measured (partial kinematics give no tip path)")
    if trace.joint_names == names:
        return np.array(trace.q)
    if set(trace.joint_names) == set(names):
        return np.array(trace.reordered(names).q)
    if trace.joint_names == tuple(f"q{i}" for i in range(1, len(names) + 1)):
        return np.array(trace.q)
    raise GeometricError(f"{where}: joint columns {', '.join(trace.joint_names)} are not the free joints of "
                         f"robot {robot.name!r} ({', '.join(names)})")


def _classes(modes: Sequence[Mode]) -> tuple[list[float], list[list[str]]]:
    """Distinct contact-mode angles (geometric classes) and the mode names of each, in file order."""
    angles: list[float] = []
    names: list[list[str]] = []
    for m in modes:
        if not m.contact:
            continue
        for i, a in enumerate(angles):
            if abs(a - m.angle) < _ANGLE_TOL:
                names[i].append(m.name)
                break
        else:
            angles.append(m.angle)
            names.append([m.name])
    return angles, names


def _resolve_sequence(scenario: Scenario, sequence) -> tuple[str, ...] | None:
    if sequence is None:
        return None
    if isinstance(sequence, str):
        if sequence == "scenario":
            if scenario.sequence is None:
                raise GeometricError(f"sequence='scenario' but scenario {scenario.name!r} has no [features] "
                                     "sequence; pass the mode names or None (automatic)")
            return tuple(scenario.sequence)
        raise GeometricError(f"sequence must be a list of mode names, 'scenario' or None, got the string "
                             f"{sequence!r}")
    seq = tuple(sequence)
    if not seq:
        raise GeometricError("sequence is empty; pass at least one mode name, or None (automatic)")
    for i, s in enumerate(seq):
        if not isinstance(s, str) or s not in scenario.modes:
            raise GeometricError(f"sequence entry {i + 1} {s!r} is not a mode of scenario {scenario.name!r}; "
                                 f"modes: {', '.join(scenario.modes)}")
        if i and s == seq[i - 1]:
            raise GeometricError(f"sequence entries {i} and {i + 1} are both {s!r}; consecutive segments must be "
                                 "different modes")
    return seq


# --------------------------------------------------------------------------------------------------------
# Main entry
# --------------------------------------------------------------------------------------------------------


def fit_geometry(scenario: Scenario, trace: Trace, *, sequence: Sequence[str] | str | None = None,
                 angles: str = "scenario", smoothing_sigma: str | float = "auto",
                 penalty: str | float = "bic", min_segment: float | None = None,
                 guard: int | None = None, min_angle: float = 2.0,
                 resolution: float = RESOLUTION, count: str = "arc",
                 angle_std: float | None = ANGLE_STD, radius_std: float | None = None,
                 penetration_std: float | None = None, guard_turn: str = "found",
                 angle_from_path: bool = True) -> GeometricResult:
    """Fit the tip-centre path of ``trace`` as a polyline of straight segments; corners on the surface.

    Args:
        scenario: gives the robot (kinematics, tip radius, measured->model map) and the modes (angles).
        trace: measured joint angles, all joints of the robot (columns by name, or ``q1..qn`` in order).
        sequence: ``None``: number and labels of segments found by the penalized fit; ``"scenario"``: the
            scenario's ``[features] sequence``; or a list of mode names to fit exactly in that order.
            Consecutive modes of the same angle (a friction change) are one segment (see ``unseen``).
        angles: ``"scenario"``: segment directions are mode angles, offsets free; ``"free"``: directions
            estimated too (total least squares, with standard errors).
        smoothing_sigma: Gaussian filter SD in samples, or ``"auto"`` (:func:`auto_filter`:
            :func:`auto_smoothing_sigma` of the largest :func:`joint_noise` and the median sample step).
        penalty: ``"bic"`` (``p · log(n Σw²)`` per segment, ``p`` = 2 or 3 parameters) or a number (normalized
            cost units per segment).  With a given sequence it only enters ``bic``.
        min_segment: minimum segment duration (s); default 15 ms.  A segment shorter than ``2 guard + 5``
            samples has its guards shortened to keep 5 samples in its fit.
        guard: samples left out of a segment's line fit (and, when given, of the DP's cost) at each inner
            end; default ``ceil(1.5 sigma) + arc + 1`` from the smoothing, the tip radius, the largest turn
            between modes and the path speed (module docstring).
        min_angle: degrees; with free angles and no sequence, adjacent segments must turn by at least this
            much and by 3 standard errors of the turn (else the fit is redone with one segment fewer): a
            smaller turn is no corner that can be localized.
        resolution: m; the segmentation's misfit is counted in units of ``max(noise, resolution)``
            (:data:`RESOLUTION`: a traced face is straight only to tens of micrometres).  0: the noise alone.
        angle_std: degrees; with ``angles="scenario"``, the SD of the mode angles as the user knows them:
            the lines keep their mode's angle, and this SD enters the standard errors of the corners and their
            times (``tau_std_shared``).  ``None`` (:data:`ANGLE_STD`): each mode's ``angle_std_deg`` (for a
            segment of several modes of one angle, the largest); a number: that SD for every mode; 0: exact.
        radius_std: m; how well the tip radius is known (SD): it moves every contact line, and so the corners
            and the lines' offsets, and enters their standard errors (a corner's time hardly: the corner moves
            along its bisector's normal).  ``None``: the robot's ``[robot] tip_radius_std`` (default 0).
        penetration_std: m; how deep the tip may sink into each face, independently per face (SD; soft
            contact: the centre line of a face lies that much nearer the surface than the tip radius says, and
            by another amount on the next face, which moves their corner along the path by their difference over
            ``2 sin(turn / 2)``).  It enters every line offset's, corner's and time's standard error, as a part
            the model fit shares (``tau_std_shared``: its rigid contact does not see the sinking either), so no
            estimate depends on it.  ``None``: the scenario's ``[contact] penetration_std`` (default 0).
        guard_turn: with no sequence and the scenario's angles, which turn sets the default guard.  ``"found"``:
            the largest turn between adjacent segments of the fit, which starts with that of ``"modes"`` and is
            redone with the guard of the turns it found until they need no longer one (a given sequence of those
            segments gets the same guard; a long guard hides misfit: a 93° guard took in a hole's 57° flank and
            its bottom).  ``"modes"``: the largest turn between any two modes, one pass (what
            :class:`featloc.online.OnlineDetector` uses: the refits cost its window fits 2.4× the time).
        angle_from_path: with the scenario's angles, a segment whose own samples turn away from its mode's angle
            shows how far off that angle is: the squared difference between its free line's angle and the mode's,
            less the free angle's variance (:func:`_angle_bias_sq`), is a floor on the variance of the mode angle
            used for the standard errors (with ``angle_std``'s, the larger), in the part the model fit shares
            (``tau_std_shared``), so no estimate depends on it.  It makes honest the standard errors of a segment
            that is no face of that angle (a flight's curl fitted as the last face of a bump put its corners 25-42
            mm off with 0.7-3 mm standard errors).  ``False``: the prior alone.
        count: how the samples count when the number of segments is chosen (no sequence).  ``"arc"``: a
            sample slower than the median counts as its share of a median step of arc length, so that a slow
            stretch (a start from rest, creep) cannot buy a segment with many samples on a millimetre of path;
            a real face traced slowly then needs the path length of ``min_segment`` at the median speed.
            ``"samples"``: each sample once (what :class:`featloc.online.OnlineDetector` uses: in its short
            windows a steep flank climbed at a quarter of the median speed fell below a segment; measured in
            docs/online.md).  The cuts are always placed on the samples themselves.

    Returns:
        :class:`GeometricResult`.  Speed: 60-150 ms for a 0.5 s trace at 1 kHz, O(n²) in the samples
        (docs/geometric.md).

    Raises:
        GeometricError: wrong joint count or names, too short a trace, unknown sequence names, bad options.
    """
    t_start = time.perf_counter()
    if not isinstance(scenario, Scenario):
        raise GeometricError(f"fit_geometry expects a featloc Scenario, got {type(scenario).__name__}")
    min_ang = math.radians(_non_negative(min_angle, f"min_angle must be a number of degrees >= 0, got {min_angle!r}"))
    if angle_std is not None:
        angle_std = _non_negative(angle_std, f"angle_std must be a number of degrees >= 0 or None, got {angle_std!r}")
    if radius_std is None:
        radius_std = float(scenario.robot.tip_radius_std)
    var_r = _non_negative(radius_std, f"radius_std must be a number of metres >= 0 or None, got {radius_std!r}") ** 2
    if penetration_std is None:
        penetration_std = float(scenario.contact.penetration_std)
    var_pen = _non_negative(penetration_std, "penetration_std must be a number of metres >= 0 or None, got "
                                             f"{penetration_std!r}") ** 2

    def var_prior(label: str) -> float:
        # the user's SD of a segment's mode angle; a segment stands for every mode of that angle
        if angle_std is not None:
            return math.radians(angle_std) ** 2
        own = scenario.modes[label]
        return max([math.radians(own.angle_std_deg) ** 2] + [
            math.radians(md.angle_std_deg) ** 2 for md in scenario.modes.values()
            if md.contact and abs(md.angle - own.angle) < _ANGLE_TOL])
    if angles not in ("scenario", "free"):
        raise GeometricError(f"angles must be 'scenario' or 'free', got {angles!r}")
    if guard_turn not in ("found", "modes"):
        raise GeometricError(f"guard_turn must be 'found' or 'modes', got {guard_turn!r}")
    if count not in ("arc", "samples"):
        raise GeometricError(f"count must be 'arc' or 'samples', got {count!r}")
    if not isinstance(angle_from_path, bool):
        raise GeometricError(f"angle_from_path must be True or False, got {angle_from_path!r}")
    robot = scenario.robot
    q_meas = _aligned_q(trace, robot)
    t = np.array(trace.t)
    N = t.shape[0]
    if N < 20:
        raise GeometricError(f"{trace.source or 'trace'}: {N} samples; the geometric fit needs at least 20")
    dt = median_step(t)
    seq = _resolve_sequence(scenario, sequence)

    # 1. path
    q = robot.measured_to_model(q_meas)
    t, jn, auto_sigma = auto_filter(q_meas, t)
    if isinstance(smoothing_sigma, str):
        if smoothing_sigma != "auto":
            raise GeometricError(f"smoothing_sigma must be 'auto' or a number >= 0 (samples), got "
                                 f"{smoothing_sigma!r}")
        sigma = auto_sigma
    else:
        sigma = float(smoothing_sigma)
        if not math.isfinite(sigma) or sigma < 0:
            raise GeometricError(f"smoothing_sigma must be 'auto' or a number >= 0 (samples), got {smoothing_sigma!r}")
    raw = robot.tip_positions(q)[:, [0, 2]]
    qs = gaussian_filter1d(q, sigma, axis=0, mode="nearest") if sigma > 0 else q
    path = robot.tip_positions(qs)[:, [0, 2]] if sigma > 0 else raw
    w2 = _filter_weight_sq(sigma)
    noise = max(_local_noise(raw), NOISE_FLOOR)
    misfit_unit = max(noise, _non_negative(resolution, f"resolution must be a length >= 0 (m), got {resolution!r}"))
    r = float(robot.tip_radius)

    # 2. classes, guard, problem
    all_angles, class_names = _classes(list(scenario.modes.values()))
    if not all_angles:
        raise GeometricError(f"scenario {scenario.name!r} has no contact mode: no surface line to fit")
    if seq is not None:
        merged: list[tuple[str, float, list[int]]] = []  # (label, angle, transitions merged into it)
        transitions: list[int] = []
        unseen: list[int] = []
        for i, name in enumerate(seq):
            a = scenario.modes[name].angle
            if merged and abs(merged[-1][1] - a) < _ANGLE_TOL:
                unseen.append(i - 1)
                continue
            if merged:
                transitions.append(i - 1)
            merged.append((name, a, []))
        seg_labels = [m[0] for m in merged]
        seg_angles: list[float | None] = [m[1] for m in merged] if angles == "scenario" else [None] * len(merged)
    speed = np.linalg.norm(np.diff(path, axis=0), axis=1) / np.diff(t)
    v = float(np.median(speed))
    if seq is not None and len(merged) > 1:  # largest turn of the given sequence
        dtheta = max(abs(m1[1] - m0[1]) for m0, m1 in zip(merged[:-1], merged[1:], strict=True))
    elif len(all_angles) > 1:  # any two modes could be adjacent
        dtheta = max(abs(a - b) for a in all_angles for b in all_angles)
    else:
        dtheta = math.radians(30.0)
    if guard is not None and int(guard) < 0:
        raise GeometricError(f"guard must be >= 0 samples, got {guard!r}")

    def guards(turn: float) -> tuple[int, int]:
        """(line-fit guard, DP guard) in samples for corners that turn by at most ``turn`` (rad)."""
        if guard is not None:
            return int(guard), int(guard)
        # the part of a rolling arc (half-length r θ/2 each side of the bisector) that deviates from its line
        # by more than the smoothed noise (s²/2r at arc length s from the tangent point)
        eps = max(noise * math.sqrt(w2), 1e-5)
        arc_len = max(0.0, r * turn / 2.0 - math.sqrt(2.0 * r * eps))
        arc = 0 if v <= 0 else int(math.ceil(arc_len / (v * dt)))
        # The DP leaves out only the rolling-arc part (a guard hides its samples' misfit, so it must be short);
        # the smoothing's rounding of a corner costs every cut there alike.  The line fits use the full guard.
        return int(math.ceil(1.5 * sigma)) + arc + 1, arc + 1

    g, g_dp = guards(dtheta)
    if min_segment is None:
        min_seg = max(int(round(0.015 / dt)), _MIN_FIT + 2)
    else:
        ms = float(min_segment)
        if not math.isfinite(ms) or ms <= 0:
            raise GeometricError(f"min_segment must be a duration > 0 (s), got {min_segment!r}")
        min_seg = max(int(round(ms / dt)), _MIN_FIT)
    if N < min_seg:
        raise GeometricError(f"{trace.source or 'trace'}: {N} samples is shorter than one segment "
                             f"({min_seg} samples); shorten min_segment")
    centre = path.mean(axis=0)
    end_g = int(math.ceil(2.0 * sigma))
    mom = _Moments(path - centre)
    path_sel, N_sel, mom_sel = path, N, mom
    resampled = _slow_resampled(path) if seq is None and count == "arc" else path
    if resampled is not path and resampled.shape[0] >= 2 * min_seg:
        path_sel, N_sel, mom_sel = resampled, resampled.shape[0], _Moments(resampled - centre)

    def problems(g_dp: int) -> tuple[_Problem, _Problem]:
        """The cuts' problem (misfit in units of the noise) and the segment count's (of the resolution, on the
        resampled path): a cut placed to the resolution only would let a line fit take in its neighbour's samples."""
        pr = _Problem(mom, N, g_dp, end_g, min_seg, w2, 1.0 / noise**2)
        if misfit_unit == noise and mom_sel is mom:
            return pr, pr
        return pr, _Problem(mom_sel, N_sel, g_dp, end_g, min_seg, w2, 1.0 / misfit_unit**2)

    pr, pr_select = problems(g_dp)
    n_eff = max(N * w2, 2.0)  # the penalty counts the trace's samples; the resampling only weighs the misfit
    p_par = 2 if angles == "scenario" else 3
    if isinstance(penalty, str):
        if penalty != "bic":
            raise GeometricError(f"penalty must be 'bic' or a number >= 0, got {penalty!r}")
        pen = p_par * math.log(n_eff)
    else:
        pen = float(penalty)
        if not math.isfinite(pen) or pen < 0:
            raise GeometricError(f"penalty must be 'bic' or a number >= 0, got {penalty!r}")

    off = np.zeros(N, dtype=bool)  # samples of the path off the surface (no sequence: _excursion)
    excursions: list[tuple[float, float]] = []
    if seq is not None:
        # A tip held still (a start from rest, the controller settling) is jitter that a line of any angle fits
        # for free, so with the sequence given a face could be put there, and the face it stands for fitted
        # nowhere: each face must carry the tip at least _held_travel, as _held asks of a face found with no sequence.
        # Where the trace is too slow for that (the whole sequence cannot be placed so), it is fitted without it.
        try:
            cuts, cost = _dp_sequence(dataclasses.replace(pr, travel_path=path,
                                                          min_travel=_held_travel(path, min_seg)), seg_angles)
        except GeometricError:
            cuts, cost = _dp_sequence(pr, seg_angles)
        bic = cost + pen * len(seg_labels)
        labels = seg_labels
        fit_angles = seg_angles
        trans: tuple[int, ...] | None = tuple(transitions)
    else:
        if angles == "scenario":
            cuts, cls, cost = _dp_classes(pr_select, all_angles, pen)
            # The guard was that of the largest turn between any two modes; where the segments found turn less,
            # it hid their neighbours' misfit (a 7.5 mm tip's 93° guard took in a hole's 57° flank and its
            # bottom).  Fitted again with the guard of the turns found, until a fit's own turns need no longer
            # guard than it had (the guard a given sequence of those segments gets); the last such fit is kept.
            # One segment has no inner end, so no guard.
            def refit(turn: float):
                """The segments chosen with the guard of ``turn``: (g, g_dp, pr, pr_select, cuts, cls, cost), the
                largest turn of that fit, and whether that turn needs no more guard than it had."""
                g2, g_dp2 = guards(turn)
                pr2, select2 = problems(g_dp2)
                cuts2, cls2, cost2 = _dp_classes(select2, all_angles, pen)
                turn2 = _largest_turn(all_angles, cls2)
                return (g2, g_dp2, pr2, select2, cuts2, cls2, cost2), turn2, guards(turn2)[1] <= g_dp2

            tried = {dtheta}
            turn = _largest_turn(all_angles, cls)
            while guard_turn == "found" and len(cls) > 1 and turn not in tried and guards(turn)[1] < g_dp:
                tried.add(turn)
                state, turn, own = refit(turn)
                if own:
                    g, g_dp, pr, pr_select, cuts, cls, cost = state
            # A pair that turns back (a bump's up flank into its down flank) needs the guard of its whole turn, and
            # that guard can hide the face between (on the MuJoCo benchmark 14 samples each side of a hole's
            # down-up cut, 28 of the bottom's 62), so the loop above keeps it.  Where a mode lies between
            # the pair's angles, the fit is tried once more with the guard of the turns left were it inserted, and
            # kept if its own turns need no more (docs/geometric.md).
            bridged = _bridged_turn(all_angles, cls)
            if guard_turn == "found" and bridged is not None and guards(bridged)[1] < g_dp:
                state, _, own = refit(bridged)
                if own:
                    g, g_dp, pr, pr_select, cuts, cls, cost = state
            fit_angles = [all_angles[c] for c in cls]
            labels = _label_classes(scenario, cls, all_angles, class_names)
        else:
            cuts, cls, cost = _dp_classes(pr_select, [None], pen, adjacent_differ=False)
            # adjacent free lines closer than min_angle are not a corner: one segment fewer, until none is
            while len(cuts) and _weak_turn(path_sel, cuts, N_sel, g, end_g, noise, w2, min_ang):
                cuts, cost = _dp_sequence(pr_select, [None] * len(cuts))
            fit_angles = [None] * (len(cuts) + 1)
            labels = [f"free{i}" for i in range(len(cuts) + 1)]

        def on_surface(off: np.ndarray) -> _Problem:
            """The cuts' problem without the samples ``off``."""
            return dataclasses.replace(pr, mom=_Moments(path - centre, ~off))

        def placed(classes: list[int], problem: _Problem = pr):
            """Equal neighbours merged and the cuts placed again on the samples: (classes, angles, cuts, cost,
            labels)."""
            merged = [c for i, c in enumerate(classes) if i == 0 or c != classes[i - 1]]
            fit = [all_angles[c] for c in merged]
            return (merged, fit, *_dp_sequence(problem, fit),
                    _label_classes(scenario, merged, all_angles, class_names))

        def in_misfit_units(off: np.ndarray) -> _Problem:
            """:func:`on_surface` with the misfit counted in units of the resolution (the segment count's)."""
            return dataclasses.replace(on_surface(off), scale=1.0 / misfit_unit**2)

        def left_out(cls: list[int], cuts: list[int], k: int, off: np.ndarray, final=on_surface):
            """Segment ``k`` of ``cls`` (cut at ``cuts``) taken out as an excursion: its samples marked in ``off``,
            the cuts placed again with them charged as excluded ones wherever they fall (counted, they would
            pull a cut into the next face), the stretch grown to where the tip was off the joined face
            (:func:`_off_face`), and the cuts placed once more on ``final(off)``.  Returns (that placement,
            (first sample, end sample) of the stretch)."""
            bounds = [0, *cuts, N]
            off[bounds[k]:bounds[k + 1]] = True
            out = [c for i, c in enumerate(cls) if i != k]
            _, fa, cu, _, _ = placed(out, on_surface(off))
            a, b = _off_face(path, [0, *cu, N], fa, bounds[k], bounds[k + 1], off,
                             max(3.0 * noise * math.sqrt(w2), resolution))
            return placed(out, final(off)), (a, b)

        def completion(cls: list[int], cuts: list[int], k: int) -> list[int] | None:
            """The classes ``cls`` (cut at ``cuts``) with the face(s) that bring segment ``k`` back to its
            neighbours' line inserted (a bump's or hole's other flank, with or without a top), when the best such
            completion explains the data better than an excursion there: by the cost in units of the misfit, each
            segment charged the penalty, and the excursion's samples charged as outliers spread evenly over its
            height (``2 ln(H / (u sqrt(2 pi)))`` each against a sample on a face, u the misfit unit) plus one
            penalty.  ``None``: the excursion (also when no mode turns back, as on a ledge)."""
            a, x = all_angles[cls[k - 1]], all_angles[cls[k]]
            back = [y for y in range(len(all_angles)) if (all_angles[y] - a) * (x - a) < 0]
            if not back:
                return None
            unit = in_misfit_units(off)
            best, best_j = None, math.inf
            for y in back:
                for ins in ([y], [cls[k - 1], y]):
                    cand = placed(cls[:k + 1] + ins + cls[k + 1:], unit)
                    if not _consistent(path, [0, *cand[2], N], cand[1], N, g, end_g, off):
                        continue  # no surface: a face shorter than the path along it, or reversed
                    j = cand[3] + pen * len(cand[0])
                    if j < best_j:
                        best, best_j = cand, j
            if best is None:
                return None
            trial = off.copy()
            exc, (a_t, b_t) = left_out(cls, cuts, k, trial, in_misfit_units)
            j_seg = int(np.searchsorted(exc[2], a_t, side="right"))
            nrm = np.array([-math.sin(exc[1][j_seg]), math.cos(exc[1][j_seg])])
            lo, hi = ([0, *exc[2], N][j_seg], [0, *exc[2], N][j_seg + 1])
            c_line = _fit_face(path[lo:hi], trial[lo:hi], exc[1][j_seg])[0][1]
            height = float(np.max(path[a_t:b_t] @ nrm - c_line))
            per = max(0.0, 2.0 * math.log(max(height, 1e-12) / (misfit_unit * math.sqrt(2.0 * math.pi))))
            j_exc = exc[3] + pen * (len(exc[0]) + 1) + per * (b_t - a_t)
            return best[0] if best_j < j_exc else None

        if pr_select is not pr:  # the chosen segments' cuts and cost, with the noise
            cuts, cost = _dp_sequence(pr, fit_angles)
            bad = _misassigned(path, cuts, N, g, end_g, noise, w2, cls, all_angles) \
                if angles == "scenario" else None
            if bad is not None:
                # the segment its cuts no longer fit takes its own line's nearest class (merged with an equal
                # neighbour) and the cuts are placed again, once: repeated, each new placement could move
                # another segment off its class, and on the MuJoCo benchmark it lost true corners (docs/geometric.md)
                cls, fit_angles, cuts, cost, labels = placed([bad[1] if i == bad[0] else c for i, c in enumerate(cls)])
        held = _held(path, [0, *cuts, N], fit_angles, min_seg) if angles == "scenario" else []
        if held and len(held) < len(cls):
            # a tip held still (a start from rest, the controller settling at the end) is a cluster of jitter
            # that a line of any class fits: it is no face; its neighbours take its samples (once)
            cls, fit_angles, cuts, cost, labels = placed([c for i, c in enumerate(cls) if i not in held])
        while angles == "scenario" and len(cls) > 2:
            # a segment that cannot be a face between its two parallel neighbours: a face the fit missed (closed
            # by the modes where that costs less), else the path off the face (a hop): the neighbours are one
            # face, fitted without the stretch off it
            k = _excursion(path, [0, *cuts, N], fit_angles, N, g, end_g, off)
            if k is None:
                break
            completed = completion(cls, cuts, k)
            if completed is not None:  # consistent, so no segment of it is one to take out: the loop ends
                cls, fit_angles, cuts, cost, labels = placed(completed, on_surface(off))
                continue
            (cls, fit_angles, cuts, cost, labels), (a_k, b_k) = left_out(cls, cuts, k, off)
            excursions.append((float(t[a_k]), float(t[b_k - 1])))
        bic = cost + pen * len(labels)
        trans, unseen = None, []

    # 3. lines
    bounds = [0, *cuts, N]
    lines: list[SegmentLine] = []
    seg_unc = []
    for k in range(len(labels)):
        a, b = bounds[k], bounds[k + 1]
        lo, hi = (int(x) for x in _fit_bounds(a, b, N, g, end_g))
        (ang, c_off, cen, d, ss), m = _fit_face(path[lo:hi], off[lo:hi], fit_angles[k])
        var_shift, var_ang = _line_variances(d, ss, fit_angles[k] is None, noise, w2)
        if fit_angles[k] is not None:
            # the mode's angle is the user's, known to angle_std: its error moves the corner like a fitted one's;
            # the segment's own samples bound from below how far off it is
            var_ang = var_prior(labels[k])
            if angle_from_path:
                var_ang = max(var_ang, _angle_bias_sq(path[lo:hi], off[lo:hi], float(ang), noise, w2))
        nrm = np.array([-math.sin(ang), math.cos(ang)])
        cen_contact = cen - r * nrm
        offset = c_off - r
        # offset about the origin: c = n·cen, so var(c) = var_shift + (t·cen)² var_angle
        tan = np.array([math.cos(ang), math.sin(ang)])
        off_std = math.sqrt(var_shift + (tan @ cen_contact) ** 2 * var_ang + var_r + var_pen)
        lines.append(SegmentLine(label=labels[k], angle=float(ang), angle_std=math.sqrt(var_ang),
                                 offset=float(offset), offset_std=off_std, t_start=float(t[a]),
                                 t_end=float(t[b - 1]), i_start=int(a), i_end=int(b), n_fit=int(m),
                                 rms=math.sqrt(float(d @ d) / max(m, 1)),
                                 centroid=(float(cen_contact[0]), float(cen_contact[1]))))
        seg_unc.append((ang, offset, cen_contact, var_ang, var_shift, fit_angles[k] is not None, var_pen))

    # corners and times
    K = len(lines) - 1
    hinge_window = int(round(6 * sigma)) + g  # samples each side, capped by the segments' middles
    tau = np.full(K, np.nan)
    tau_std = np.full(K, np.nan)
    tau_shared = np.full(K, np.nan)
    pos = np.zeros((K, 2))
    cov = np.zeros((K, 2, 2))
    cov_shared = np.zeros((K, 2, 2))
    for k in range(K):
        P, C, C_shared = _corner_cov(seg_unc[k], seg_unc[k + 1], var_r)
        pos[k], cov[k], cov_shared[k] = P, C, C_shared
        u = lines[k].tangent + lines[k + 1].tangent
        u /= np.linalg.norm(u)
        # the centre path crosses the bisector of the contact corner: same line for the centre corner
        lo = (bounds[k] + bounds[k + 1]) // 2
        hi = min((bounds[k + 1] + bounds[k + 2]) // 2 + 1, N)
        if u @ (path[hi - 1] - path[lo]) < 0:  # u along the direction of travel (a path towards -x)
            u = -u
        tk, i = _crossing(t, path, P, u, bounds[k + 1], lo, hi)
        if i < 0:
            # a flight over a convex corner parallel to the face before it joins that face's segment, and
            # the path crosses the bisector in the segment's first half: search both segments whole
            lo, hi = bounds[k], bounds[k + 2]
            tk, i = _crossing(t, path, P, u, bounds[k + 1], lo, hi)
        if i < 0:  # the smoothed path does not cross the bisector within the two segments
            continue
        j0, j1 = max(i - 1, 0), min(i + 2, N - 1)
        sp = abs(float(u @ (path[j1] - path[j0]) / (t[j1] - t[j0])))
        var_t = noise**2 * w2 / sp**2 if sp > 0 else float("inf")
        w_lo, w_hi = max(lo, i - hinge_window), min(hi, i + hinge_window + 1, N)
        # without smoothing (a noise-free trace) the path's own crossing is exact; else a local fit of the raw
        # path, since the smoothed crossing is biased by the speed change at the corner
        hinge = _hinge_time(t[w_lo:w_hi], (raw[w_lo:w_hi] - P) @ u, tk, dt) if sigma > 0 else None
        if hinge is not None and abs(hinge[0] - tk) < 3 * dt:
            tk, var_t, sp = hinge
        tau[k] = tk
        tau_std[k] = math.sqrt(var_t + float(u @ C @ u) / sp**2) if sp > 0 else float("inf")
        tau_shared[k] = math.sqrt(max(float(u @ C_shared @ u), 0.0)) / sp if sp > 0 else float("inf")
    _untime_out_of_order(tau, tau_std, tau_shared)
    std = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0)).reshape(K, 2)
    out_path = np.column_stack([t, path])
    return GeometricResult(
        sequence=tuple(labels), tau=tau, tau_std=tau_std, tau_std_shared=tau_shared, positions=pos,
        position_std=std, position_cov=cov, position_cov_shared=cov_shared,
        lines=tuple(lines), change_indices=np.asarray(cuts, dtype=int), bic=float(bic), cost=float(cost),
        penalty=float(pen), noise_sigma=float(noise), joint_noise=jn, smoothing_sigma=float(sigma), guard=int(g),
        min_segment=int(min_seg), angles=angles, tip_radius=r, path=out_path, transitions=trans,
        unseen=tuple(unseen), excursions=tuple(excursions), elapsed=time.perf_counter() - t_start)


def _untime_out_of_order(tau: np.ndarray, *stds: np.ndarray) -> None:
    """Leave untimed (``nan``, in ``tau`` and each of ``stds``, in place) every corner whose crossing is not
    after the previous timed one's: the tip crosses the corners in order, so of such a pair neither crossing
    can be trusted.  A corner the path does not cross between its segments' middles is searched for over both
    segments whole, and two neighbours' searches overlap there: seen where the segments between corners are a
    few samples long (a noisy bump's top and far flank, 7 samples each at 500 Hz), each found its crossing on
    the other side of its neighbour's."""
    while True:
        timed = np.flatnonzero(np.isfinite(tau))
        bad = [k for a, b in zip(timed[:-1], timed[1:], strict=True) if tau[b] <= tau[a] for k in (a, b)]
        if not bad:
            return
        for arr in (tau, *stds):
            arr[bad] = np.nan


def _non_negative(value, message: str) -> float:
    """``value`` as a finite float >= 0, else a :class:`GeometricError` with ``message``."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = float("nan")
    if not math.isfinite(x) or x < 0:
        raise GeometricError(message)
    return x


def _label_classes(scenario: Scenario, cls: Sequence[int], angles: Sequence[float],
                   names: Sequence[Sequence[str]]) -> list[str]:
    """Mode names for a sequence of geometric classes.  If the scenario's own sequence has the same angle
    pattern, its names; else, per class, the default mode if it has that angle, else the first such mode."""
    if scenario.sequence is not None:
        sc_cls = []
        for name in scenario.sequence:
            a = scenario.modes[name].angle
            c = next((i for i, x in enumerate(angles) if abs(x - a) < _ANGLE_TOL), -1)
            if not sc_cls or sc_cls[-1][0] != c:
                sc_cls.append((c, name))
        if [c for c, _ in sc_cls] == list(cls):
            return [name for _, name in sc_cls]
    out = []
    for c in cls:
        out.append(scenario.default if scenario.default in names[c] else names[c][0])
    return out
