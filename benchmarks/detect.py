"""Benchmark of feature detection: featloc's impulse times against an offline change-point detector, one run.

On the same simulated traces (each shipped scenario, several seeds, Gaussian joint-angle noise sigma = 0.005 rad),
compare the absolute error of the impulse times found by

* **featloc**, the pipeline of ``examples/_common.py``: ``featloc.detection.detect`` with the scenario's mode
  sequence (relaxation -> tau0), the cheapest of its hypotheses (``initial_guess``), then
  ``featloc.localize``.  Both the detection's own ``tau0`` and the localized ``tau`` are scored;
* **ruptures** ``Dynp`` (optimal segmentation by dynamic programming, given the true number of changes K) on the
  smoothed joint velocities ``qdot_r(t)`` of the same reference featloc fits (Gaussian smoothing, 5 samples, as
  the examples use for noisy traces), every velocity column divided by its standard deviation over the trace.
  Two segment costs:

  - ``linear``: per segment and joint, a straight line in t fitted by least squares (sum of the squared
    residuals over the joints; ruptures' ``CostLinear`` with regressors (1, t), summed over the joints and
    computed in O(1) per segment from cumulative sums).  Between features the velocities drift smoothly (the
    controller accelerates the finger), so a constant-per-segment model would spend its change points on that
    drift; a local linear trend absorbs it, while both kinds of feature change the line: a corner's impulse is
    a jump of the velocity, a friction change a kink (a jump of the acceleration).
  - ``l2``: piecewise-constant mean (ruptures' built-in ``"l2"``), the default a user would try first.

Errors are matched in time order (both methods return K times); a change point at sample index b (the first
sample of the new segment) is the time midway between samples b-1 and b.  Wall times: featloc's detection
(relaxation + hypothesis) and localization; ruptures' reference + ``Dynp`` fit/predict.

Run:  python benchmarks/detect.py [--quick] [--seeds N] [--noise 0.005] [--json OUT.json]
      python benchmarks/detect.py --from-json OUT.json     # the tables of a saved run again
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import ruptures as rpt
from ruptures.base import BaseCost

import featloc
from featloc.detection.detector import detect
from featloc.model.scenario import MeasurementSpec

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))
from _common import LOCALIZE, initial_guess  # noqa: E402  (the examples' pipeline, shared on purpose)

SURFACES = ROOT / "examples" / "scenarios" / "surfaces"
SCENARIOS = (ROOT / "examples" / "scenarios" / "ledge_finger3r.toml",
             *(SURFACES / f"{kind}_{robot}.toml" for robot in ("finger3r", "omni")
               for kind in ("ledge", "bump", "hole", "friction")))
QUICK_SCENARIOS = (SCENARIOS[0], SURFACES / "friction_finger3r.toml", SURFACES / "hole_omni.toml")
SMOOTHING = 5.0  # samples, as examples/_common.py for noisy traces
MIN_SIZE = 5  # samples per ruptures segment: a jump blurred by the smoothing spans ~2 sigma either side


class CostPiecewiseLinear(BaseCost):
    """Segment cost: residual sum of squares of a least-squares line in t, summed over the columns.

    ruptures' ``CostLinear`` fits one output; this is the same model for every velocity column at once.  The
    sums of 1, t, t^2, y, t y and y^2 are kept cumulatively, so each segment costs O(columns), not a fit.
    """

    model = "piecewise_linear"
    min_size = 3

    def fit(self, signal: np.ndarray) -> CostPiecewiseLinear:
        """``signal``: (n_samples, 1 + n_columns), the first column t, then the outputs."""
        self.signal = signal  # ruptures reads its length
        t = np.asarray(signal[:, 0], float)
        y = np.asarray(signal[:, 1:], float)
        t = (t - t.mean()) / (t.std() or 1.0)  # conditioning of the 2x2 normal equations

        def cum(a):
            return np.concatenate((np.zeros((1, *a.shape[1:])), np.cumsum(a, axis=0)))

        self._s1, self._st, self._stt = cum(np.ones_like(t)), cum(t), cum(t * t)
        self._sy, self._sty, self._syy = cum(y), cum(t[:, None] * y), cum(y * y)
        return self

    def error(self, start: int, end: int) -> float:
        """Residual sum of squares of the per-column line fits on samples ``start:end``."""
        n = self._s1[end] - self._s1[start]
        st = self._st[end] - self._st[start]
        stt = self._stt[end] - self._stt[start]
        sy = self._sy[end] - self._sy[start]
        sty = self._sty[end] - self._sty[start]
        syy = self._syy[end] - self._syy[start]
        det = n * stt - st * st
        if det <= 1e-12 * max(n * stt, 1.0):  # too short to fit a line: a constant
            return float(np.sum(syy - sy * sy / n))
        # RSS = syy - b^T A^-1 b with A = [[n, st], [st, stt]], b = (sy, sty)
        explained = (stt * sy * sy - 2 * st * sy * sty + n * sty * sty) / det
        return float(np.sum(syy - explained))


def velocity_signal(sc, trace) -> tuple[np.ndarray, np.ndarray]:
    """``(t, qdot)`` of the smoothed reference at the samples, measured joints only, each column / its std."""
    ref = featloc.make_reference(trace, sc.robot, smoothing_sigma=sc.measurement.smoothing_sigma,
                                 measured_joints=sc.measurement.measured_joints)
    t = np.asarray(trace.t, float)
    qd = np.asarray(ref.qdot(t), float).reshape(t.size, -1)
    measured = np.asarray(ref.weights, float)[ref.n:] > 0
    qd = qd[:, measured]
    return t, qd / np.where(qd.std(axis=0) > 0, qd.std(axis=0), 1.0)


def ruptures_times(t: np.ndarray, qd: np.ndarray, K: int, cost: str) -> np.ndarray:
    """K change times of ``Dynp`` with ``cost`` ("linear": :class:`CostPiecewiseLinear`, else a ruptures
    model name) on the velocity signal."""
    if cost == "linear":
        algo = rpt.Dynp(custom_cost=CostPiecewiseLinear(), min_size=MIN_SIZE, jump=1).fit(np.column_stack((t, qd)))
    else:
        algo = rpt.Dynp(model=cost, min_size=MIN_SIZE, jump=1).fit(qd)
    bkps = np.asarray(algo.predict(n_bkps=K)[:-1], int)  # the last "breakpoint" is the end of the signal
    return 0.5 * (t[bkps - 1] + t[bkps])


def mean_abs_ms(est, truth) -> float:
    est, truth = np.sort(np.asarray(est, float)), np.asarray(truth, float)
    if est.size != truth.size:
        return float("nan")
    return float(np.mean(np.abs(est - truth)) * 1e3)


def run_one(path: Path, seed: int, noise: float, costs: tuple[str, ...]) -> dict:
    """Simulate one trace of ``path`` and score featloc and ruptures on it."""
    sc = featloc.load_scenario(path)
    trace, truth = featloc.simulate_trace(sc, sc.simulation.tau, noise=noise, seed=seed)
    if noise > 0:
        sc = sc.replace(measurement=MeasurementSpec(smoothing_sigma=SMOOTHING))
    K = int(truth.tau.size)
    out: dict = {"scenario": label(path), "seed": seed, "K": K, "truth": truth.tau.tolist()}
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        det = detect(sc, trace, localize_result=False)
        t_det = time.perf_counter() - start
        tau0, delta0, origin = initial_guess(sc, trace, det)
        res = featloc.localize(sc, trace, tau0, delta0, sequence=det.sequence, **LOCALIZE)
    t_all = time.perf_counter() - start
    out["featloc"] = {"tau0": np.asarray(det.tau0, float).tolist(), "start": np.asarray(tau0, float).tolist(),
                      "start_origin": origin, "tau": np.asarray(res.tau, float).tolist(),
                      "converged": bool(res.converged), "err_tau0_ms": mean_abs_ms(det.tau0, truth.tau),
                      "err_ms": mean_abs_ms(res.tau, truth.tau), "detect_s": t_det, "wall_s": t_all}
    for cost in costs:
        start = time.perf_counter()
        t, qd = velocity_signal(sc, trace)
        tau = ruptures_times(t, qd, K, cost)
        out[f"ruptures_{cost}"] = {"tau": tau.tolist(), "err_ms": mean_abs_ms(tau, truth.tau),
                                   "wall_s": time.perf_counter() - start}
    return out


def label(path: Path) -> str:
    """``paper/<stem>`` for examples/scenarios/*.toml, ``surfaces/<stem>`` for the surface scenarios."""
    return ("surfaces/" if path.parent.name == "surfaces" else "paper/") + path.stem


def _mean(values) -> float:
    values = [v for v in values if np.isfinite(v)]
    return statistics.fmean(values) if values else float("nan")


HIT_MS = 5.0  # a trace counts as "found" when its mean absolute impulse-time error is at most this


def print_tables(runs: list[dict], n_seeds: int) -> None:
    """The per-scenario table of mean errors, ratios and wall times, then the robustness table (median error,
    traces found within ``HIT_MS``), from the records of :func:`run_one`."""
    names = list(dict.fromkeys(r["scenario"] for r in runs))  # scenario order of the run
    methods = {"featloc tau0": lambda r: r["featloc"]["err_tau0_ms"], "featloc": lambda r: r["featloc"]["err_ms"],
               "rpt linear": lambda r: r["ruptures_linear"]["err_ms"], "rpt l2": lambda r: r["ruptures_l2"]["err_ms"]}
    print("\nmean absolute impulse-time error [ms] and mean wall time [s] per trace "
          f"({n_seeds} seed(s) each); ratio = ruptures / featloc (localized)")
    head = (f"| {'scenario':<27} | K | featloc tau0 | featloc | rpt linear | rpt l2 | ratio linear | ratio l2 "
            f"| t featloc det+loc | t rpt linear | t rpt l2 |")
    print(head)
    print("|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|")
    for name in [*names, "all"]:
        rs = runs if name == "all" else [r for r in runs if r["scenario"] == name]
        e_f0, e_f, e_lin, e_l2 = (_mean(f(r) for r in rs) for f in methods.values())
        t_d = _mean(r["featloc"]["detect_s"] for r in rs)
        t_f = _mean(r["featloc"]["wall_s"] for r in rs)
        t_lin = _mean(r["ruptures_linear"]["wall_s"] for r in rs)
        t_l2 = _mean(r["ruptures_l2"]["wall_s"] for r in rs)
        n_conv = sum(r["featloc"]["converged"] for r in rs)
        conv = "" if n_conv == len(rs) else f" ({n_conv}/{len(rs)} conv.)"
        K = "" if name == "all" else rs[0]["K"]
        print(f"| {name:<27} | {K:1} | {e_f0:12.2f} | {e_f:7.2f}{conv} | {e_lin:10.2f} | {e_l2:6.2f} | "
              f"{e_lin / e_f:11.1f}x | {e_l2 / e_f:7.1f}x | {t_d:6.1f} + {t_f - t_d:5.1f} s | {t_lin:10.2f} s | "
              f"{t_l2:6.2f} s |")
    print(f"\nrobustness over all {len(runs)} traces: median of the per-trace mean absolute error [ms] and traces "
          f"found (per-trace error <= {HIT_MS:g} ms)")
    print("| method | median error [ms] | found |")
    print("|---|---|---|")
    for label_, f in methods.items():
        errs = [f(r) for r in runs]
        hits = sum(1 for e in errs if np.isfinite(e) and e <= HIT_MS)
        print(f"| {label_} | {statistics.median(errs):.2f} | {hits}/{len(errs)} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help=f"{len(QUICK_SCENARIOS)} scenarios, 1 seed")
    ap.add_argument("--seeds", type=int, default=None, help="seeds 1..N per scenario (default 3; quick 1)")
    ap.add_argument("--noise", type=float, default=0.005, help="joint-angle noise sigma, rad (default 0.005)")
    ap.add_argument("--json", default=None, help="write every run's times and errors to this JSON file")
    ap.add_argument("--from-json", default=None, metavar="RUN.json",
                    help="print the tables of a run saved with --json (no computation)")
    args = ap.parse_args(argv)
    if args.from_json:
        try:
            doc = json.loads(Path(args.from_json).read_text(encoding="utf-8"))
            runs, seeds = doc["runs"], doc["seeds"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            ap.error(f"--from-json {args.from_json}: not a saved run of this benchmark ({type(exc).__name__}: {exc})")
        print(f"{args.from_json}: {len(runs)} traces, noise sigma = {doc.get('noise')} rad, seeds {seeds}")
        print_tables(runs, len(seeds))
        return 0
    if args.seeds is not None and args.seeds < 1:
        ap.error(f"--seeds must be >= 1, got {args.seeds}")
    if not args.noise > 0:
        ap.error(f"--noise must be > 0 (the smoothing of noisy traces is part of the comparison), got {args.noise}")
    seeds = range(1, (args.seeds or (1 if args.quick else 3)) + 1)
    scenarios = QUICK_SCENARIOS if args.quick else SCENARIOS
    costs = ("linear", "l2")
    t_start = time.perf_counter()
    print(f"featloc detection vs ruptures Dynp (known K): {len(scenarios)} scenarios x {len(seeds)} seed(s), "
          f"noise sigma = {args.noise:g} rad, smoothing {SMOOTHING:g} samples")
    print(f"numpy {np.__version__}, ruptures {rpt.__version__}, featloc {featloc.__version__}\n")
    runs = []
    for path in scenarios:
        for seed in seeds:
            r = run_one(path, seed, args.noise, costs)
            runs.append(r)
            f = r["featloc"]
            print(f"  {r['scenario']:<26} seed {seed}: featloc tau0 {f['err_tau0_ms']:6.2f} ms, localized "
                  f"{f['err_ms']:6.2f} ms{'' if f['converged'] else ' (not converged)'} ({f['wall_s']:5.1f} s); "
                  + ", ".join(f"ruptures {c} {r[f'ruptures_{c}']['err_ms']:6.2f} ms "
                              f"({r[f'ruptures_{c}']['wall_s']:.2f} s)" for c in costs), flush=True)
    print_tables(runs, len(seeds))
    total = time.perf_counter() - t_start
    print(f"\n(total benchmark time {total:.0f} s)")
    if args.json:
        doc = {"noise": args.noise, "seeds": list(seeds), "smoothing_sigma": SMOOTHING, "min_size": MIN_SIZE,
               "costs": list(costs), "runs": runs, "total_s": total}
        Path(args.json).write_text(json.dumps(doc, indent=2), encoding="utf-8")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
