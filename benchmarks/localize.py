"""Benchmark of feature localization (featloc.estimation.localization), measured in one run.

(a) ours (``localize``: steepest descent then Newton on the adjoint gradient and Hessian) vs
    ``scipy.optimize.minimize(method="BFGS")`` with finite-difference gradients of ``pb.cost`` -- same problem
    (the default RK4 steps per sample), same initial guess, BFGS capped at maxiter=200 and a wall-time guard;
(b) real-time factor = wall time of our localization / trace duration (0.38 s), median of the repeats, at the
    default 1 RK4 step per sample and at 2; and the same localization on the Python path (``FEATLOC_NATIVE=0``,
    the reference implementation of the native kernels) for the native/Python ratio;
(c) time of one gradient+Hessian evaluation ``pb.derivatives(p, hessian=True)`` vs the sample step dt
    (substeps=1), with the exponent of a log-log fit;
(d) the same time vs the number of impulses K = 1..6 on the 0.38 s trace (sequences alternating flat/slope,
    tau_1 = 0.1 s and the others evenly up to 0.35 s, so that the swept span [tau_1, tf] is the same);
(e) one gradient+Hessian evaluation / one forward simulation ``pb.trajectory(p)`` (the paper counts
    n(2n+1) = 42 integrations vs n = 6 for the forward pass, i.e. 7x);
(f) convergence with 1 and 2 RK4 steps per sample on noisy traces (sigma = 0.1 rad): the default's reason;
(g) speed on noisy traces, side by side: the exact Hessian (Theorems 1-3) and the Gauss-Newton Omega (no
    D1^2 f) at 2 and 1 RK4 steps per sample, and the default "auto" (Gauss-Newton, then exact near the end),
    from the fixed far start of (a) and from the geometric stage's times (the pipeline's start), on the
    noise-free trace and on sigma = 0.05 rad traces (sigma_G = 5):
    real-time factor, iterations and |tau error|; with the time of one iteration against one forward
    simulation, and the share of the kernels that call Pinocchio;
(h) the whole pipeline on a 0.5 s trace, no sequence given: ``detect`` (geometric stage + localization), the
    geometric stage alone, and the geometric stage + one model fit per feature on its window;
(i) where a default fit's time goes (the geometric start, noise-free and sigma = 0.005 / 0.05 rad, 6 seeds):
    the simulations (line-search trials and x0's head included), the Gauss-Newton and the exact evaluations of
    gradient + Hessian, and the rest, each as a share of the trace's duration; and two floors at the same
    iteration counts: every derivative free, and every derivative costing one gradient (psi alone, no Omega).

Run:  python benchmarks/localize.py [--quick] [--accounting-only] [--scenario PATH] [--bfgs-wall SECONDS]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import time
import warnings
from pathlib import Path

import numpy as np
import scipy
from scipy.optimize import minimize

from featloc.estimation.localization import localize
from featloc.estimation.problem import DEFAULT_SUBSTEPS, LocalizationProblem, build_problem
from featloc.estimation.reference import make_reference, scenario_reference
from featloc.io.scenario_toml import load_scenario
from featloc.simulation.simulate import simulate_trace

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SCENARIO = ROOT / "examples" / "scenarios" / "ledge_finger3r.toml"
TAU0 = [0.27, 0.35]
DTS = (2e-3, 1e-3, 5e-4, 2.5e-4)
KS = (1, 2, 3, 4, 5, 6)


class _WallTimeError(Exception):
    pass


def timed(fn, repeat: int) -> tuple[float, object]:
    """(median seconds over ``repeat`` calls, last return value)."""
    ts, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def loglog_slope(x, y) -> float:
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def run_bfgs(pb, p0, maxiter: int, wall: float):
    """BFGS with scipy's 2-point finite-difference gradient of pb.cost; stops at ``wall`` seconds."""
    state = {"nfev": 0, "best": (np.inf, p0.copy()), "nit": 0, "bad": 0}
    start = time.perf_counter()

    def fun(p):
        if time.perf_counter() - start > wall:
            raise _WallTimeError
        state["nfev"] += 1
        try:
            c = float(pb.cost(p))
        except (ValueError, FloatingPointError):  # impulse times out of order / outside horizon, divergence
            state["bad"] += 1
            return 1e6
        if not np.isfinite(c):
            state["bad"] += 1
            return 1e6
        if c < state["best"][0]:
            state["best"] = (c, np.array(p, float))
        return c

    def cb(xk):
        state["nit"] += 1

    reason = ""
    res = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            res = minimize(fun, p0, method="BFGS", callback=cb, options={"maxiter": maxiter, "gtol": 1e-5})
            reason = res.message
            p = res.x
        except _WallTimeError:
            reason = f"wall-time guard ({wall:.0f} s) hit"
            p = state["best"][1]
    elapsed = time.perf_counter() - start
    try:
        cost = float(pb.cost(p))
    except (ValueError, FloatingPointError):
        cost = state["best"][0]
    return {"p": p, "cost": cost, "nit": state["nit"], "nfev": state["nfev"], "elapsed": elapsed,
            "reason": str(reason), "bad": state["bad"], "success": bool(res is not None and res.success)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, shorter BFGS guard")
    ap.add_argument("--scenario", default=str(DEFAULT_SCENARIO))
    ap.add_argument("--bfgs-wall", type=float, default=None, help="BFGS wall-time guard, s (60; quick 15)")
    ap.add_argument("--accounting-only", action="store_true", help="section (i) alone")
    args = ap.parse_args(argv)
    repeat = 1 if args.quick else 3
    wall = args.bfgs_wall if args.bfgs_wall is not None else (15.0 if args.quick else 60.0)
    t_start = time.perf_counter()

    sc = load_scenario(args.scenario)
    if args.accounting_only:
        fit_accounting(sc, n_seeds=2 if args.quick else 6)
        print(f"\n(total benchmark time {time.perf_counter() - t_start:.0f} s)")
        return 0
    trace, truth = simulate_trace(sc, sc.simulation.tau, noise=0.0)
    duration = float(trace.t[-1] - trace.t[0])
    ref = make_reference(trace, sc.robot)
    K0 = len(truth.tau)
    delta0 = truth.delta + 0.05 * np.sign(truth.delta)
    tau0 = np.asarray(TAU0, float)
    p0 = np.concatenate((tau0, delta0.ravel()))
    SS = DEFAULT_SUBSTEPS
    pb2 = build_problem(sc, ref, substeps=SS)
    print(f"featloc localization benchmark  (scenario {Path(args.scenario).name}, trace {duration:.2f} s at "
          f"dt={sc.simulation.dt:g}, K={K0}, true tau={truth.tau.tolist()}, repeats={repeat}"
          f"{', quick' if args.quick else ''})")
    print(f"numpy {np.__version__}, scipy {scipy.__version__}")

    # (a) + (b) ---------------------------------------------------------------------------------------------
    print(f"\n(a) ours vs scipy BFGS (FD gradients), substeps={SS}, tau0={TAU0}, delta0 = truth.delta + 0.05 sign")
    ours = localize(sc, trace, tau0=tau0, delta0=delta0, reference=ref, substeps=SS)
    ours_cost_check = pb2.cost(np.concatenate((ours.tau, ours.delta.ravel())))
    n_der = len(ours.history["cost"])
    print(f"  ours : cost {ours.cost:.6e} (re-evaluated {ours_cost_check:.6e}), iterations {ours.iterations}, "
          f"converged {ours.converged} ({ours.reason}), wall {ours.elapsed_s:.2f} s, "
          f"tau {np.round(ours.tau, 5).tolist()}, |tau-tau*|max {np.max(np.abs(ours.tau - truth.tau)):.2e}")
    print(f"         methods: {' '.join(m[0] for m in ours.history['method'])}  "
          f"(s=steepest, n=newton); {n_der} gradient+Hessian evaluations")
    bf = run_bfgs(pb2, p0, 200, wall)
    bf_tau = bf["p"][:K0]
    print(f"  BFGS : cost {bf['cost']:.6e}, iterations {bf['nit']}, cost evaluations {bf['nfev']} "
          f"({bf['bad']} infeasible), wall {bf['elapsed']:.2f} s, stop: {bf['reason']}; "
          f"tau {np.round(bf_tau, 5).tolist()}, |tau-tau*|max {np.max(np.abs(bf_tau - truth.tau)):.2e}")
    cost_true = pb2.cost(np.concatenate((truth.tau, truth.delta.ravel())))
    p_cost0 = pb2.cost(p0)
    print(f"  initial cost {p_cost0:.6e}; cost at the true (tau, delta) {cost_true:.6e}")
    r_time = bf["elapsed"] / ours.elapsed_s
    r_cost = bf["cost"] / ours.cost
    print(f"  ratio BFGS/ours: wall {r_time:.2f}x, final cost {r_cost:.3g}x, iterations "
          f"{bf['nit']}/{ours.iterations}")
    print("\n(b) real-time factor (localization wall time / trace duration, median of the repeats)")
    walls = {}
    for ss in (2, 1):
        runs = [localize(sc, trace, tau0=tau0, delta0=delta0, reference=ref, substeps=ss) for _ in range(repeat)]
        walls[ss] = statistics.median(r.elapsed_s for r in runs)
        r = runs[0]
        print(f"  substeps={ss}: {walls[ss]:.3f} s / {duration:.2f} s = {walls[ss] / duration:.2f}  ({r.iterations} "
              f"iterations, converged {r.converged}, |tau-tau*|max {np.max(np.abs(r.tau - truth.tau)):.2e} s; "
              f"walls {', '.join(f'{x.elapsed_s:.3f}' for x in runs)} s)")
    saved = os.environ.get("FEATLOC_NATIVE")
    os.environ["FEATLOC_NATIVE"] = "0"
    try:
        slow = localize(sc, trace, tau0=tau0, delta0=delta0, reference=ref, substeps=SS)
    finally:
        if saved is None:
            os.environ.pop("FEATLOC_NATIVE")
        else:
            os.environ["FEATLOC_NATIVE"] = saved
    r_native = slow.elapsed_s / walls[SS]
    print(f"  Python path (FEATLOC_NATIVE=0), substeps={SS}: {slow.elapsed_s:.2f} s ({slow.iterations} iterations, "
          f"|tau - native tau|max {np.max(np.abs(slow.tau - ours.tau)):.1e} s): native is {r_native:.1f}x faster")

    # (c) ---------------------------------------------------------------------------------------------------
    print("\n(c) gradient+Hessian time vs dt (substeps=1, evaluated at the true tau, delta)")
    rows_c = []
    for dt in DTS:
        tr, th = simulate_trace(sc, sc.simulation.tau, dt=dt)
        pb = build_problem(sc, make_reference(tr, sc.robot), substeps=1)
        p = np.concatenate((th.tau, th.delta.ravel()))
        t_d, _ = timed(lambda: pb.derivatives(p, hessian=True), repeat)
        t_f, _ = timed(lambda: pb.trajectory(p), repeat)
        rows_c.append((dt, pb.grid.size, t_d, t_f))
        print(f"  dt={dt:<8g} N={pb.grid.size:5d}  derivatives {t_d:7.3f} s  trajectory {t_f:6.3f} s  "
              f"({t_d / pb.grid.size * 1e3:.2f} ms per grid point)")
    exp_c = loglog_slope([1 / r[0] for r in rows_c], [r[2] for r in rows_c])
    exp_cf = loglog_slope([1 / r[0] for r in rows_c], [r[3] for r in rows_c])
    print(f"  log-log fit: derivatives time ~ (1/dt)^{exp_c:.2f}; trajectory ~ (1/dt)^{exp_cf:.2f}")

    # (d) ---------------------------------------------------------------------------------------------------
    print(f"\n(d) gradient+Hessian time vs number of impulses K (same {duration:.2f} s trace, substeps=1)")
    ref1 = ref
    rows_d = []
    for K in KS:
        seq = tuple("flat" if i % 2 == 0 else "slope" for i in range(K + 1))
        pb = build_problem(sc, ref1, seq, substeps=1)
        # tau_1 fixed at 0.1 s, the others spread after it: the sweeps run from tf back to tau_1 (nothing
        # before it depends on a parameter), so every K integrates over the same span
        tau = np.linspace(0.10, 0.35, K) if K > 1 else np.array([0.10])
        p = np.concatenate((tau, np.zeros(K * pb.m)))
        t_d, _ = timed(lambda: pb.derivatives(p, hessian=True), repeat)
        rows_d.append((K, p.size, t_d))
        print(f"  K={K}  params={p.size:2d}  derivatives {t_d:6.3f} s  ({t_d / rows_d[0][2]:.2f}x K=1)"
              f"  seq={','.join(seq)}")
    exp_d = loglog_slope([r[0] for r in rows_d], [r[2] for r in rows_d])
    print(f"  log-log fit: time ~ K^{exp_d:.2f}")

    # (e) ---------------------------------------------------------------------------------------------------
    print(f"\n(e) one gradient+Hessian evaluation / one forward simulation (substeps={SS} problem of (a))")
    p_true = np.concatenate((truth.tau, truth.delta.ravel()))
    t_de, _ = timed(lambda: pb2.derivatives(p_true, hessian=True), repeat)
    t_ge, _ = timed(lambda: pb2.derivatives(p_true, hessian=False), repeat)
    t_fe, _ = timed(lambda: pb2.trajectory(p_true), repeat)
    nx = 2 * sc.robot.nv
    n_paper = 42  # the paper's integration count for gradient + Hessian (as stated in the issue), vs nx = 6
    paper = n_paper / nx
    print(f"  trajectory {t_fe:.3f} s, gradient only {t_ge:.3f} s, gradient+Hessian {t_de:.3f} s")
    print(f"  gradient+Hessian / trajectory = {t_de / t_fe:.1f}x  (paper's count n(2n+1)/n = "
          f"{n_paper}/{nx} = {paper:.0f}x); gradient / trajectory = {t_ge / t_fe:.1f}x")

    # (f) ---------------------------------------------------------------------------------------------------
    n_f = 4 if args.quick else 12
    print(f"\n(f) 1 vs 2 RK4 steps per sample on {n_f} noisy traces (sigma = 0.1 rad, sigma_G = 5; the stress "
          "study's seeds 1000...): the default (1) must converge as often as 2")
    from featloc.model.scenario import MeasurementSpec

    sc_n = sc.replace(measurement=MeasurementSpec(smoothing_sigma=5.0))
    rows_f = {1: [], 2: []}
    for seed in range(1000, 1000 + n_f):
        tr_n, th_n = simulate_trace(sc_n, sc_n.simulation.tau, noise=0.1, seed=seed)
        d0 = th_n.delta + 0.05 * np.sign(th_n.delta)
        for ss in (1, 2):
            r = localize(sc_n, tr_n, tau0=tau0, delta0=d0, substeps=ss)
            rows_f[ss].append((r.converged, r.elapsed_s))
    for ss in (1, 2):
        conv = sum(c for c, _ in rows_f[ss])
        wall_f = statistics.median(w for _, w in rows_f[ss])
        print(f"  substeps={ss}: {conv}/{n_f} converged, median wall {wall_f:.2f} s")

    rows_g = speed_on_noise(sc, TAU0, n_seeds=1 if args.quick else 3)
    rows_h = pipeline_speed(sc, n_seeds=1 if args.quick else 3)
    rows_i = fit_accounting(sc, n_seeds=2 if args.quick else 6)

    total = time.perf_counter() - t_start
    # summary -----------------------------------------------------------------------------------------------
    print("\n## Summary (markdown)\n")
    print(f"Scenario `{Path(args.scenario).name}`, {duration:.2f} s trace, K={K0}, numpy {np.__version__}, "
          f"scipy {scipy.__version__}{', quick mode' if args.quick else ''}.\n")
    print("| item | ours | baseline | ratio |")
    print("|---|---:|---:|---:|")
    print(f"| (a) final cost (substeps={SS}) | {ours.cost:.4e} | BFGS+FD {bf['cost']:.4e} | {r_cost:.3g}× |")
    print(f"| (a) iterations | {ours.iterations} | {bf['nit']} ({bf['nfev']} cost evals) | – |")
    guard = "guard" in bf["reason"]
    print(f"| (a) wall time | {ours.elapsed_s:.1f} s | {bf['elapsed']:.1f} s{' (guard)' if guard else ''} | "
          f"{r_time:.2f}×{' (lower bound)' if guard else ''} |")
    print(f"| (a) max abs tau error | {np.max(np.abs(ours.tau - truth.tau)):.1e} s | "
          f"{np.max(np.abs(bf_tau - truth.tau)):.1e} s | – |")
    for ss in (2, 1):
        label = " (default)" if ss == SS else ""
        print(f"| (b) real-time factor, substeps={ss}{label} | {walls[ss] / duration:.2f} | – | – |")
    print(f"| (b) native kernels vs Python path, substeps={SS} | {walls[SS]:.2f} s | {slow.elapsed_s:.2f} s | "
          f"{r_native:.1f}× |")
    print(f"| (f) converged on sigma = 0.1 traces, substeps 1 vs 2 | {sum(c for c, _ in rows_f[1])}/{n_f} | "
          f"{sum(c for c, _ in rows_f[2])}/{n_f} | – |")
    for dt, N, t_d, _t_f in rows_c:
        print(f"| (c) grad+Hess, dt={dt:g} (N={N}) | {t_d:.2f} s | – | – |")
    print(f"| (c) exponent, time ∝ (1/dt)^p | p = {exp_c:.2f} | – | – |")
    for K, npar, t_d in rows_d:
        print(f"| (d) grad+Hess, K={K} ({npar} params) | {t_d:.2f} s | – | {t_d / rows_d[0][2]:.2f}× K=1 |")
    print(f"| (d) exponent, time ∝ K^p | p = {exp_d:.2f} | – | – |")
    print(f"| (e) grad+Hess / forward simulation | {t_de / t_fe:.1f}× | paper count {paper:.0f}× | – |")
    for (name, noise, start), v in rows_g.items():
        print(f"| (g) {name}, sigma {noise:g}, {start} start: real-time factor / iterations / max abs tau error | "
              f"{v['rtf']:.2f} / {v['iterations']:.0f} / {v['err_ms']:.2f} ms | – | – |")
    for noise, v in rows_h.items():
        print(f"| (h) pipeline (no sequence) on a {v['duration']:.2f} s trace, sigma {noise:g}: time / duration, "
              f"detect / geometric stage alone / geometric + windows | {v['rtf']:.2f} / {v['rtf_geometric']:.2f} / "
              f"{v['rtf_windows']:.2f} | – | – |")
    for noise, v in rows_i.items():
        print(f"| (i) sigma {noise:g}, geometric start: real-time factor = simulations + Gauss-Newton + exact + rest; "
              f"floors: derivatives free / each one gradient | {v['rtf']:.2f} = {v['sim']:.2f} + {v['gn']:.2f} + "
              f"{v['exact']:.2f} + {v['rest']:.2f}; {v['free']:.2f} / {v['gradient']:.2f} | – | – |")
    print(f"\n(total benchmark time {total:.0f} s)")
    return 0


VARIANTS = (("exact Hessian, 2 steps", "exact", 2), ("Gauss-Newton, 2 steps", "gauss-newton", 2),
            ("exact Hessian, 1 step", "exact", 1), ("Gauss-Newton, 1 step", "gauss-newton", 1),
            ("auto (default), 1 step", "auto", 1))


def speed_on_noise(sc, tau_fixed, n_seeds: int) -> dict:
    """(g): every variant on the same traces, in one run; medians over the seeds."""
    import cProfile
    import pstats

    from featloc.detection.geometric import fit_geometry
    from featloc.model.scenario import MeasurementSpec

    print(f"\n(g) speed on noisy traces: {len(VARIANTS)} variants x (noise-free + sigma = 0.05 rad, {n_seeds} "
          "seed(s)) x (fixed start, geometric start); rtf = wall / duration (the geometric stage's time included "
          "in the geometric start's)")
    traces = []
    for noise in (0.0, 0.05):
        scn = sc.replace(measurement=MeasurementSpec(smoothing_sigma=5.0 if noise else 0.0))
        for seed in range(n_seeds if noise else 1):
            tr, th = simulate_trace(scn, scn.simulation.tau, noise=noise, seed=seed)
            traces.append((noise, seed, scn, tr, th))
    rows = {}
    for name, model, ss in VARIANTS:
        for start in ("fixed", "geometric"):
            per_noise: dict = {}
            for noise, _seed, scn, tr, th in traces:
                t0 = time.perf_counter()
                if start == "fixed":
                    tau0, d0 = np.asarray(tau_fixed, float), th.delta + 0.05 * np.sign(th.delta)
                else:
                    tau0, d0 = fit_geometry(scn, tr, sequence="scenario").tau, None
                r = localize(scn, tr, tau0=tau0, delta0=d0, substeps=ss, hessian_model=model)
                wall = time.perf_counter() - t0
                per_noise.setdefault(noise, []).append(
                    (wall / float(tr.t[-1] - tr.t[0]), r.iterations, float(np.max(np.abs(r.tau - th.tau))) * 1e3,
                     r.converged))
            for noise, vals in per_noise.items():
                rtf = statistics.median(v[0] for v in vals)
                its = statistics.median(v[1] for v in vals)
                err = statistics.median(v[2] for v in vals)
                rows[(name, noise, start)] = {"rtf": rtf, "iterations": its, "err_ms": err}
                print(f"  {name:22s} sigma {noise:<5g} {start:9s} start: rtf {rtf:5.2f} (each "
                      f"{', '.join(f'{v[0]:.2f}' for v in vals)}), iterations {', '.join(str(v[1]) for v in vals)}, "
                      f"max|tau err| {', '.join(f'{v[2]:.2f}' for v in vals)} ms, converged "
                      f"{sum(v[3] for v in vals)}/{len(vals)}")
    # one iteration against one forward simulation, on the first noisy trace, and where the time goes
    noise, seed, scn, tr, th = traces[1] if len(traces) > 1 else traces[0]
    ref = scenario_reference(scn, tr)
    for name, model, ss in VARIANTS[:2]:
        pb = build_problem(scn, ref, substeps=ss, estimate_x0=True, hessian_model=model)
        p = pb.pack(th.tau, th.delta)
        t_d, _ = timed(lambda: pb.derivatives(p, hessian=True), 5)
        t_f, _ = timed(lambda: pb.trajectory(p), 5)
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(3):
            pb.derivatives(p, hessian=True)
        prof.disable()
        st = pstats.Stats(prof).stats
        total = sum(v[2] for v in st.values())  # tottime summed = the profiled wall
        kern: dict = {}
        for (path, _line, func), v in st.items():  # the ctypes calls are timed in their native.py callers
            if path.endswith("native.py") and func in ("simulate", "linearize", "backward", "transition"):
                kern[func] = kern.get(func, 0.0) + v[2]
        pin = 100 * (kern.get("simulate", 0.0) + kern.get("linearize", 0.0)) / total
        eig = 100 * (kern.get("backward", 0.0) + kern.get("transition", 0.0)) / total
        what = "dynamics, D1f, D1^2 f" if model == "exact" else "dynamics, D1f"
        print(f"  {name}: one gradient+Hessian {t_d * 1e3:.1f} ms = {t_d / t_f:.1f} x one forward simulation "
              f"({t_f * 1e3:.1f} ms, with x0 fitted); of it, kernels that call Pinocchio ({what}) {pin:.0f} %, "
              f"Eigen-only sweeps {eig:.0f} %, Python and the reference spline the rest")
    return rows


def pipeline_speed(sc, n_seeds: int) -> dict:
    """(h): ``detect`` with no sequence on a 0.5 s trace (the scenario's surface, simulated 0.5 s long): the
    default pipeline (geometric stage + one model fit over the trace), the geometric stage alone
    (``localize_result=False``), and the geometric stage + one model fit per feature on its own window
    (:func:`featloc.estimation.windows.localize_windows`)."""
    from featloc.detection.detector import detect
    from featloc.estimation.windows import localize_windows
    from featloc.model.scenario import MeasurementSpec

    print(f"\n(h) the whole pipeline (no sequence given) on a 0.5 s trace, {n_seeds} seed(s) per noise level: "
          "time / trace duration")
    rows = {}
    t0 = sc.simulation.t0
    for noise in (0.0, 0.005, 0.05):
        scn = sc.replace(measurement=MeasurementSpec(smoothing_sigma="auto" if noise < 0.05 else 5.0))
        scn = scn.replace(sequence=None)
        vals = []
        for seed in range(n_seeds):
            tr, th = simulate_trace(sc, sc.simulation.tau, tf=t0 + 0.5, noise=noise, seed=seed)
            duration = float(tr.t[-1] - tr.t[0])
            w0 = time.perf_counter()
            res = detect(scn, tr)
            wall = time.perf_counter() - w0
            w0 = time.perf_counter()
            geo = detect(scn, tr, localize_result=False)
            wall_geo = time.perf_counter() - w0
            win = localize_windows(scn, tr, geo.tau0, sequence=geo.sequence) if geo.tau0.size else None
            wall_win = time.perf_counter() - w0
            right = tuple(res.sequence) == tuple(sc.sequence)
            err = (float(np.max(np.abs(np.asarray(res.localization.tau) - th.tau))) * 1e3
                   if right and res.localization is not None else float("nan"))
            err_w = (float(np.max(np.abs(win.tau - th.tau))) * 1e3 if right and win is not None else float("nan"))
            vals.append((wall / duration, wall_geo / duration, wall_win / duration, right, duration, err, err_w))
        rows[noise] = {"rtf": statistics.median(v[0] for v in vals),
                       "rtf_geometric": statistics.median(v[1] for v in vals),
                       "rtf_windows": statistics.median(v[2] for v in vals), "duration": vals[0][4]}
        print(f"  sigma {noise:<5g}: detect (default) {', '.join(f'{v[0]:.2f}' for v in vals)}; geometric stage "
              f"alone {', '.join(f'{v[1]:.2f}' for v in vals)}; geometric + windows "
              f"{', '.join(f'{v[2]:.2f}' for v in vals)}; sequence right {sum(v[3] for v in vals)}/{len(vals)}; "
              f"model max|tau err| whole {', '.join(f'{v[5]:.2f}' for v in vals)} ms, windows "
              f"{', '.join(f'{v[6]:.2f}' for v in vals)} ms")
    return rows


@contextlib.contextmanager
def _counted(times: dict, counts: dict):
    """Time and count every simulation and every gradient + Hessian evaluation of the LocalizationProblems
    solved inside (by the Hessian model evaluated); the methods are restored on exit."""
    cls = LocalizationProblem
    trajectory, derivatives = cls.trajectory, cls.derivatives

    def add(key, t0):
        times[key] = times.get(key, 0.0) + time.perf_counter() - t0
        counts[key] = counts.get(key, 0) + 1

    def timed_trajectory(self, p, ws=None):
        t0 = time.perf_counter()
        out = trajectory(self, p, ws)
        add("sim", t0)
        return out

    def timed_derivatives(self, p, hessian=True, ws=None, traj=None):
        if traj is None:  # its simulation counts as one
            traj = timed_trajectory(self, p, ws)
        t0 = time.perf_counter()
        out = derivatives(self, p, hessian, ws, traj)
        add("exact" if self.hessian_model in ("exact", "auto") else "gn", t0)
        return out

    cls.trajectory, cls.derivatives = timed_trajectory, timed_derivatives
    try:
        yield
    finally:
        cls.trajectory, cls.derivatives = trajectory, derivatives


def fit_accounting(sc, n_seeds: int) -> dict:
    """(i): the default fit from the geometric start on the Section III trace, its wall time split into the
    simulations, the Gauss-Newton and exact gradient + Hessian evaluations and the rest (the geometric stage,
    setup, Newton steps, standard errors, features); and the floors at the same iteration counts: the
    simulations and the rest alone, and with each evaluation costing one gradient (psi's sweep, no Omega),
    measured on each trace at its result.  Medians over the seeds, as shares of the trace's duration."""
    from featloc.detection.geometric import fit_geometry
    from featloc.model.scenario import MeasurementSpec

    print(f"\n(i) where the default fit's time goes, the geometric start, {n_seeds} seeds per noise level "
          "(shares of the trace's duration)")
    rows = {}
    for noise in (0.0, 0.005, 0.05):
        scn = sc.replace(measurement=MeasurementSpec(smoothing_sigma=5.0 if noise else 0.0))
        vals = []
        for seed in range(n_seeds if noise else 1):
            tr, _th = simulate_trace(scn, scn.simulation.tau, noise=noise, seed=seed)
            duration = float(tr.t[-1] - tr.t[0])
            times: dict = {}
            counts: dict = {}
            w0 = time.perf_counter()
            with _counted(times, counts):
                r = localize(scn, tr, tau0=fit_geometry(scn, tr, sequence="scenario").tau)
            wall = time.perf_counter() - w0
            pb = r.problem
            p = pb.pack(r.tau, r.delta, r.x0)
            ws = pb.system.workspace()
            traj = pb.trajectory(p, ws)
            t_grad, _ = timed(lambda: pb.derivatives(p, hessian=False, ws=ws, traj=traj), 5)
            sim, gn, ex = (times.get(k, 0.0) for k in ("sim", "gn", "exact"))
            n_der = counts.get("gn", 0) + counts.get("exact", 0)
            rest = wall - sim - gn - ex
            vals.append({"rtf": wall / duration, "sim": sim / duration, "gn": gn / duration, "exact": ex / duration,
                         "rest": rest / duration, "free": (sim + rest) / duration,
                         "gradient": (sim + rest + n_der * t_grad) / duration, "iterations": r.iterations,
                         "n_sim": counts.get("sim", 0), "n_gn": counts.get("gn", 0), "n_exact": counts.get("exact", 0)})
            v = vals[-1]
            print(f"  sigma {noise:<5g} seed {seed}: rtf {v['rtf']:.3f} in {v['iterations']} iterations = "
                  f"{v['n_sim']} simulations {v['sim']:.3f} + {v['n_gn']} Gauss-Newton {v['gn']:.3f} + "
                  f"{v['n_exact']} exact {v['exact']:.3f} + rest {v['rest']:.3f}; one gradient "
                  f"{t_grad * 1e3:.2f} ms, one Gauss-Newton {1e3 * gn / max(v['n_gn'], 1):.2f} ms, one exact "
                  f"{1e3 * ex / max(v['n_exact'], 1):.2f} ms, one simulation {1e3 * sim / max(v['n_sim'], 1):.2f} ms")
        rows[noise] = {k: statistics.median(v[k] for v in vals) for k in vals[0]}
        m = rows[noise]
        print(f"  sigma {noise:<5g} median: rtf {m['rtf']:.3f} = simulations {m['sim']:.3f} + Gauss-Newton "
              f"{m['gn']:.3f} + exact {m['exact']:.3f} + rest {m['rest']:.3f}; at these iteration counts, "
              f"derivatives free {m['free']:.3f}, each derivative one gradient {m['gradient']:.3f}")
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
