"""Local-window localization: one short fit per feature, each from its own initial state (beyond the paper).

The paper fits the whole trace from one initial state.  On data the model was not made from (another arm's
masses, soft friction, a controller that is not quite the scenario's), the model's state drifts from the
measured one over a long horizon, and every impulse time after the drift absorbs part of it.  Here each
feature ``k`` is fitted on its own window ``[a_k, b_k]`` around its first guess ``tau0_k``: the two modes either
side of it, its impulse time and jump, and the state at ``a_k`` free (:func:`featloc.estimation.localization.localize`
with ``estimate_x0``).  The model then only has to be right for a few tens of milliseconds, and a window's
cost does not depend on the trace's length, so the fits are also cheaper than one over the whole trace.

A window reaches ``half_width`` either side of ``tau0_k``, but never past the midpoint to a neighbouring first
guess (so that no window holds two features) nor past the trace's ends.  The reference of a window is the
trace's reference restricted to its samples (:meth:`featloc.estimation.reference.Reference.window`: smoothed
once, over the whole trace).

Measured, and why :func:`featloc.detection.detect` does not use them by default: on featloc's own traces the
windows agree with the whole-trace fit (Section III ledge, sigma = 0.005 rad: -0.90 / -1.78 ms against
-0.91 / -1.59 ms) at a fraction of its time on noisy traces (``benchmarks/localize.py`` (h)); on the 60
independent MuJoCo traces of ``benchmarks/accuracy.py`` (``--methods windows geometric``) they lose to the
geometric stage (ledges, bumps, holes at sigma <= 0.005: |tau error| 2.36 / 15.7 ms median / p95 against
0.96 / 10.7 ms): a model that is wrong stays wrong over 80 ms.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from featloc.estimation.localization import localize
from featloc.estimation.results import Feature, LocalizationError, LocalizationResult
from featloc.io.trace import TraceError

DEFAULT_HALF_WIDTH = 0.04  # s: an impulse's effect on a finger's state settles within ~20 ms at 1 kHz
MIN_SIDE_SAMPLES = 8  # samples a window needs on each side of its tau0: x0 and delta each need a few


@dataclass
class WindowedLocalization:
    """Outcome of :func:`localize_windows`: one :class:`LocalizationResult` per feature, and their union.

    ``fits[k]`` is feature ``k``'s own fit (``None`` when its window could not be fitted: ``notes[k]`` says why),
    on the window ``windows[k] = (a_k, b_k)``.  ``tau``, ``tau_std`` and ``features`` gather them in time order,
    with ``nan`` (and no feature) for a window that failed."""

    sequence: tuple[str, ...]
    tau0: np.ndarray
    windows: np.ndarray  # (K, 2) s
    fits: list[LocalizationResult | None]
    notes: list[str]
    elapsed_s: float
    tau: np.ndarray = field(init=False)
    tau_std: np.ndarray = field(init=False)
    features: list[Feature] = field(init=False)

    def __post_init__(self) -> None:
        # a feature's time, not tau[0]: a window crossing a convex corner as a chamfer has two impulses
        ok = [f is not None and bool(f.features) for f in self.fits]
        self.tau = np.array([f.features[0].time if good else np.nan for f, good in zip(self.fits, ok, strict=True)])
        self.tau_std = np.array([f.features[0].time_std if good else np.nan
                                 for f, good in zip(self.fits, ok, strict=True)])
        feats = []
        for k, fit in enumerate(self.fits):
            if fit is not None and fit.features:
                feat = fit.features[0]
                feats.append(Feature(k, feat.time, feat.time_std, feat.position, feat.position_std, feat.tip,
                                     feat.q, feat.from_mode, feat.to_mode))
        self.features = feats

    @property
    def converged(self) -> bool:
        """Every window's fit converged."""
        return bool(self.fits) and all(f is not None and f.converged for f in self.fits)

    @property
    def iterations(self) -> int:
        """Iterations summed over the windows."""
        return int(sum(f.iterations for f in self.fits if f is not None))

    @property
    def reason(self) -> str:
        """Each window's outcome, in one line."""
        return "; ".join(f"window {k + 1}: " + (f.reason if f is not None else note)
                         for k, (f, note) in enumerate(zip(self.fits, self.notes, strict=True)))

    def to_dict(self) -> dict:
        """JSON-ready summary (each window's fit as :meth:`LocalizationResult.to_dict`)."""
        return {"sequence": list(self.sequence), "tau0": self.tau0.tolist(), "windows": self.windows.tolist(),
                "tau": [None if not np.isfinite(t) else float(t) for t in self.tau],
                "tau_std": [None if not np.isfinite(s) else float(s) for s in self.tau_std],
                "features": [f.to_dict() for f in self.features], "converged": self.converged,
                "iterations": self.iterations, "reason": self.reason, "elapsed_s": self.elapsed_s,
                "fits": [None if f is None else f.to_dict() for f in self.fits]}


def feature_windows(tau0, t0: float, tf: float, half_width: float = DEFAULT_HALF_WIDTH) -> np.ndarray:
    """``(K, 2)`` windows: ``tau0_k -/+ half_width``, cut at the midpoints to the neighbours and at ``t0, tf``."""
    tau0 = np.asarray(tau0, float).ravel()
    if not (np.isfinite(half_width) and half_width > 0):
        raise LocalizationError(f"half_width must be a number of seconds > 0, got {half_width!r}")
    if not tau0.size:
        return np.zeros((0, 2))
    mid = 0.5 * (tau0[:-1] + tau0[1:])
    lo = np.maximum(tau0 - half_width, np.concatenate(([t0], mid)))
    hi = np.minimum(tau0 + half_width, np.concatenate((mid, [tf])))
    return np.column_stack((lo, hi))


def localize_windows(scenario, trace, tau0, *, sequence=None, reference=None,
                     half_width: float = DEFAULT_HALF_WIDTH, substeps: int = 1, **options) -> WindowedLocalization:
    """Localize each feature on its own window around ``tau0`` (see the module docstring).

    ``sequence`` (default: the scenario's) has one mode more than ``tau0`` has times; ``reference`` defaults to
    the scenario's reference of ``trace``.  Other options go to :func:`localize` (e.g. ``hessian_model``,
    ``convex``, ``delta_window``); ``estimate_x0`` is always on, since a window starts inside a segment.
    A window too short to fit (fewer than ``MIN_SIDE_SAMPLES`` samples on a side of its ``tau0``, or a fit
    that cannot start) gives ``fits[k] = None`` and a note, not an exception."""
    from featloc.estimation.reference import scenario_reference

    start = time.perf_counter()
    seq = tuple(sequence if sequence is not None else (scenario.sequence or ()))
    tau0 = np.asarray(tau0, float).ravel()
    if len(seq) != tau0.size + 1:
        raise LocalizationError(f"tau0 has {tau0.size} time(s), so the sequence needs {tau0.size + 1} modes; got "
                                f"{len(seq)} ({' -> '.join(seq) or 'none'})")
    if not np.all(np.isfinite(tau0)):
        raise LocalizationError(f"tau0 must be finite times (s), got {tau0.tolist()}")
    if "estimate_x0" in options:
        raise LocalizationError("localize_windows always fits each window's initial state: drop estimate_x0")
    if reference is None:
        reference = scenario_reference(scenario, trace)
    windows = feature_windows(tau0, reference.t0, reference.tf, half_width)
    fits, notes = [], []
    t = np.asarray(reference.samples.t, float)
    for k, (a, b) in enumerate(windows):
        before = int(np.count_nonzero((t >= a) & (t < tau0[k])))
        after = int(np.count_nonzero((t > tau0[k]) & (t <= b)))
        if min(before, after) < MIN_SIDE_SAMPLES:
            fits.append(None)
            notes.append(f"not fitted ({a:.4f} .. {b:.4f} s): {before} sample(s) before and {after} after tau0 = "
                         f"{tau0[k]:.4f} s, fewer than the {MIN_SIDE_SAMPLES} a side needs")
            continue
        try:
            ref_k = reference.window(a, b)
            fit = localize(scenario, None, [tau0[k]], reference=ref_k, sequence=seq[k:k + 2], estimate_x0=True,
                           substeps=substeps, **options)
            fits.append(fit)
            notes.append("")
        except (LocalizationError, TraceError) as exc:
            fits.append(None)
            notes.append(f"not fitted ({a:.4f} .. {b:.4f} s): {exc}")
    return WindowedLocalization(seq, tau0, windows, fits, notes, time.perf_counter() - start)
