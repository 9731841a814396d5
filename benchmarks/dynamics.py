"""Micro-benchmark of one mode's dynamics evaluations (featloc.model.dynamics.ModeDynamics).

Times (median over repeats, microseconds per call):

* ``md.f``                              the vector field (one KKT solve)
* ``md.derivatives``                    f, analytic D1f (Pinocchio derivatives + implicit differentiation), D2f
* finite-difference D1f                 central differences of ``md.f`` (2 * nx calls), the baseline
* ``md.second_derivative`` forward      FD of the analytic Jacobian (nx Jacobians; A given, as adjoints.py does)
* ``md.second_derivative`` central      (2 * nx Jacobians)
* ``pin.aba`` / ``pin.computeABADerivatives``  raw C++ calls, for the scale of the Python/numpy overhead

then the analytic-vs-FD Jacobian speed ratio and accuracy, the native kernels' cost per state (f inside an RK4
segment, D1f, D1f + D1^2 a, batched as the adjoints call them) with the Python/native ratios, and a cProfile of
2000 ``md.derivatives`` calls.

Run:  python benchmarks/dynamics.py [--quick] [--scenario PATH]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import statistics
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

from featloc.io.scenario_toml import load_scenario
from featloc.model.system import hybrid_system
from featloc.simulation.simulate import simulate_trace

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SCENARIO = ROOT / "examples" / "scenarios" / "ledge_finger3r.toml"


def time_per_call(fn, number: int, repeat: int) -> tuple[float, float]:
    """(median, min) seconds per call over ``repeat`` blocks of ``number`` calls (after one warm-up)."""
    fn()
    per = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        per.append((time.perf_counter() - t0) / number)
    return statistics.median(per), min(per)


def fd_jacobian(md, x, t, ws, h=1e-6):
    """Central-difference D1f from 2 * nx evaluations of md.f (relative step h * max(1, |x_k|))."""
    nx = x.size
    A = np.empty((nx, nx))
    for k in range(nx):
        hk = h * max(1.0, abs(x[k]))
        xp = x.copy()
        xp[k] += hk
        xm = x.copy()
        xm[k] -= hk
        A[:, k] = (md.f(xp, t, ws) - md.f(xm, t, ws)) / (2.0 * hk)
    return A


def fd_time_partial(md, x, t, ws, h=1e-6):
    return (md.f(x, t + h, ws) - md.f(x, t - h, ws)) / (2.0 * h)


def rel_diff(a, b, floor_frac=1e-3):
    """(max |a-b| / max|a|, max elementwise |a-b| / max(|a|, floor_frac * max|a|))."""
    a, b = np.asarray(a), np.asarray(b)
    scale = max(float(np.max(np.abs(a))), 1e-300)
    d = np.abs(a - b)
    return float(np.max(d) / scale), float(np.max(d / np.maximum(np.abs(a), floor_frac * scale)))


def native_section(md, x, t, truth, sc, k: int, repeat: int, t_f: float, t_d: float, t_sf: float) -> None:
    """The native kernels (backend/cpp/kernels.cpp) per state, batched as adjoints.py calls them, vs the Python path
    per call above: f inside one native RK4 segment, D1f and D1f + D1^2 a (forward differences) per state."""
    from featloc.backend import native as _native
    from featloc.model.dynamics import desired_arrays

    print()
    try:
        lib = _native.load()
    except _native.NativeUnavailableError as exc:
        print(f"native kernels unavailable: {exc}")
        return
    native = _native.NativeRobot(lib, sc.robot)
    params = md.native_params()
    rng = np.random.default_rng(0)
    X = x + 0.01 * rng.standard_normal((k, x.size))
    ts = t + 1e-4 * np.arange(k)
    qd, qd_dot = desired_arrays(md.controller.desired, ts)
    qd_mid, _ = desired_arrays(md.controller.desired, ts[:-1] + 5e-5)
    print(f"Native kernels ({k} states per call, {_native.threads()} thread(s); per state)")
    rows = []
    for label, fn, per in (
            ("f (one RK4 segment, 4 f per step)",
             lambda: native.simulate(params, ts, qd, qd_mid, x), 4 * (k - 1)),
            ("D1f + D2f", lambda: native.linearize(params, X, qd, qd_dot), k),
            ("D1f + D2f + D1^2 a (forward differences)",
             lambda: native.linearize(params, X, qd, qd_dot, second=True, fd_step=md.fd_step), k)):
        med, _ = time_per_call(fn, 3, repeat)
        rows.append(med / per)
        print(f"  {label:44s} {med / per * 1e6:9.2f} us")
    print(f"  Python / native: f {t_f / rows[0]:.0f}x, D1f {t_d / rows[1]:.0f}x, "
          f"D1f + D1^2 a {(t_d + t_sf) / rows[2]:.0f}x")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer calls and repeats")
    ap.add_argument("--scenario", default=str(DEFAULT_SCENARIO))
    ap.add_argument("--profile-calls", type=int, default=2000)
    args = ap.parse_args(argv)

    t_start = time.perf_counter()
    sc = load_scenario(args.scenario)
    _, truth = simulate_trace(sc, sc.simulation.tau, noise=0.0)
    system = hybrid_system(sc, sc.sequence)
    md = system.modes[0]
    ws = md.workspace()
    x = np.asarray(truth.x0, float)
    t = float(sc.simulation.t0) + 0.01
    n, nx = md.nv, md.nx
    model = sc.robot.model
    data = model.createData()
    q, v = x[:n].copy(), x[n:].copy()
    tau = pin.rnea(model, data, q, v, np.zeros(n))  # any torque; aba/ABA derivatives cost does not depend on it

    scale = 0.2 if args.quick else 1.0
    repeat = 5 if args.quick else 9

    def nb(k):
        return max(int(k * scale), 3)

    _, A0, _ = md.derivatives(x, t, ws)
    cases = [
        ("md.f", lambda: md.f(x, t, ws), nb(2000)),
        ("md.derivatives (analytic D1f)", lambda: md.derivatives(x, t, ws), nb(1000)),
        (f"FD D1f (central, {2 * nx} x md.f)", lambda: fd_jacobian(md, x, t, ws), nb(200)),
        ("md.second_derivative forward (A given)", lambda: md.second_derivative(x, t, ws, A=A0), nb(150)),
        ("md.second_derivative forward (A=None)", lambda: md.second_derivative(x, t, ws), nb(150)),
        ("md.second_derivative central", lambda: md.second_derivative(x, t, ws, central=True), nb(80)),
        ("pin.aba", lambda: pin.aba(model, data, q, v, tau), nb(20000)),
        ("pin.computeABADerivatives", lambda: pin.computeABADerivatives(model, data, q, v, tau), nb(20000)),
    ]
    results = {}
    print(f"featloc dynamics micro-benchmark  (scenario {Path(args.scenario).name}, mode {md.name!r}, "
          f"n={n}, nx={nx}, repeats={repeat}{', quick' if args.quick else ''})")
    print(f"numpy {np.__version__}, pinocchio {pin.__version__}")
    print()
    print(f"{'call':44s} {'median us':>11s} {'min us':>10s} {'calls/rep':>10s}")
    for name, fn, number in cases:
        med, mn = time_per_call(fn, number, repeat)
        results[name] = med
        print(f"{name:44s} {med * 1e6:11.1f} {mn * 1e6:10.1f} {number:10d}")

    t_f = results["md.f"]
    t_d = results["md.derivatives (analytic D1f)"]
    t_fd = results[f"FD D1f (central, {2 * nx} x md.f)"]
    t_aba = results["pin.aba"]
    t_abad = results["pin.computeABADerivatives"]
    t_sf = results["md.second_derivative forward (A given)"]
    t_sc = results["md.second_derivative central"]

    # accuracy of the analytic Jacobian against central differences of md.f
    f_an, A_an, ft_an = md.derivatives(x, t, ws)
    A_fd = fd_jacobian(md, x, t, ws)
    ft_fd = fd_time_partial(md, x, t, ws)
    accA = rel_diff(A_an, A_fd)
    accT = rel_diff(ft_an, ft_fd)
    # second derivative: forward vs central
    T_f = md.second_derivative(x, t, ws, A=A_an)
    T_c = md.second_derivative(x, t, ws, central=True)
    accH = rel_diff(T_c, T_f)

    print()
    print("Ratios (measured in this run)")
    print(f"  FD D1f time / analytic md.derivatives time     : {t_fd / t_d:8.2f}x  "
          f"(analytic is {t_fd / t_d:.2f}x faster)")
    print(f"  md.derivatives / md.f                           : {t_d / t_f:8.2f}x")
    print(f"  FD D1f / md.f                                   : {t_fd / t_f:8.2f}x  (ideal {2 * nx})")
    print(f"  md.second_derivative forward / md.derivatives   : {t_sf / t_d:8.2f}x  (ideal {nx})")
    print(f"  md.second_derivative central / md.derivatives   : {t_sc / t_d:8.2f}x  (ideal {2 * nx})")
    print(f"  md.f / pin.aba                                  : {t_f / t_aba:8.1f}x")
    print(f"  md.derivatives / pin.computeABADerivatives      : {t_d / t_abad:8.1f}x")
    print()
    print("Accuracy (analytic vs central FD of md.f, h = 1e-6 * max(1, |x_k|))")
    print(f"  D1f: max|dA|/max|A| = {accA[0]:.2e}; max elementwise rel (floor 1e-3 max|A|) = {accA[1]:.2e}")
    print(f"  D2f: max|dft|/max|ft| = {accT[0]:.2e}; elementwise = {accT[1]:.2e}")
    print(f"  D1^2 a forward vs central: max|dT|/max|T| = {accH[0]:.2e}; elementwise = {accH[1]:.2e}")

    native_section(md, x, t, truth, sc, nb(400), repeat, t_f, t_d, t_sf)

    # where the time goes
    ncalls = max(int(args.profile_calls * (0.25 if args.quick else 1.0)), 100)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(ncalls):
        md.derivatives(x, t, ws)
    prof.disable()
    s = io.StringIO()
    st = pstats.Stats(prof, stream=s).sort_stats("tottime")
    st.print_stats(8)
    print()
    print(f"cProfile of {ncalls} md.derivatives calls, top 8 by tottime:")
    lines = s.getvalue().splitlines()
    start = next((i for i, ln in enumerate(lines) if ln.strip().startswith("ncalls")), 0)
    for ln in lines[max(start - 3, 0):]:
        if ln.strip():
            print("  " + ln)

    # a short, computed statement of what dominates.  Boost.Python functions are not profiled separately:
    # their time is charged to the featloc caller's tottime, so the Pinocchio share is measured directly by
    # replaying the Pinocchio calls one md.derivatives makes.
    total = st.total_tt
    by = {"featloc Python (incl. Pinocchio C++ calls)": 0.0, "numpy": 0.0, "scipy (q_d(t) spline)": 0.0,
          "other": 0.0}
    for k, val in st.stats.items():
        fname = k[0]
        if "featloc" in fname:
            by["featloc Python (incl. Pinocchio C++ calls)"] += val[2]
        elif "scipy" in fname:
            by["scipy (q_d(t) spline)"] += val[2]
        elif "numpy" in fname or "numpy" in k[2]:
            by["numpy"] += val[2]
        else:
            by["other"] += val[2]
    frame = model.frames[sc.robot.tip_frame_id]
    LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    eye, zero = np.eye(n), np.zeros(n)
    a_dummy = np.zeros(n)

    def pin_only():
        fid = sc.robot.tip_frame_id
        pin.computeJointJacobians(model, data, q)
        pin.getFrameJacobian(model, data, fid, LWA)
        pin.forwardKinematics(model, data, q, v, zero)
        pin.getFrameVelocity(model, data, fid, LWA)
        pin.getFrameClassicalAcceleration(model, data, fid, LWA)
        pin.crba(model, data, q)
        pin.rnea(model, data, q, v, zero)
        pin.computeGeneralizedGravity(model, data, q)
        pin.computeRNEADerivatives(model, data, q, v, a_dummy)
        pin.computeGeneralizedGravityDerivatives(model, data, q)
        pin.computeForwardKinematicsDerivatives(model, data, q, v, a_dummy)
        pin.getPointClassicAccelerationDerivatives(model, data, frame.parentJoint, frame.placement, LWA)
        for j in range(n):
            pin.computeForwardKinematicsDerivatives(model, data, q, eye[j], zero)
            pin.getPointVelocityDerivatives(model, data, frame.parentJoint, frame.placement, LWA)

    t_pin, _ = time_per_call(pin_only, nb(2000), repeat)
    print()
    print("Where md.derivatives spends its time (tottime share of the profile):")
    for name, val in by.items():
        print(f"  {name:45s} {val / total * 100:5.1f}%")
    print(f"  The {12 + 2 * n} Pinocchio calls of one md.derivatives, replayed alone (incl. their Python binding "
          f"overhead): {t_pin * 1e6:.1f} us = {t_pin / t_d * 100:.0f}% of md.derivatives ({t_d * 1e6:.1f} us);")
    print(f"  the remaining {100 - t_pin / t_d * 100:.0f}% is Python/numpy glue (small-array allocation, "
          f"np.linalg.solve, triu, outer, the q_d(t) spline).  A bare computeABADerivatives is "
          f"{t_abad * 1e6:.1f} us.")

    print()
    print("Summary (markdown)")
    print()
    print("| call | median µs | ratio |")
    print("|---|---:|---:|")
    print(f"| `md.f` | {t_f * 1e6:.1f} | 1 |")
    print(f"| `md.derivatives` (analytic D1f) | {t_d * 1e6:.1f} | {t_d / t_f:.1f}× f |")
    print(f"| FD D1f, central ({2 * nx} × f) | {t_fd * 1e6:.1f} | {t_fd / t_f:.1f}× f |")
    print(f"| `second_derivative` forward | {t_sf * 1e6:.1f} | {t_sf / t_d:.1f}× D1f |")
    print(f"| `second_derivative` central | {t_sc * 1e6:.1f} | {t_sc / t_d:.1f}× D1f |")
    print(f"| `pin.aba` | {t_aba * 1e6:.2f} | f is {t_f / t_aba:.0f}× |")
    print(f"| `pin.computeABADerivatives` | {t_abad * 1e6:.2f} | D1f is {t_d / t_abad:.0f}× |")
    print()
    print(f"Analytic D1f is {t_fd / t_d:.2f}× faster than central FD; max rel. difference "
          f"{accA[0]:.1e} (normwise), {accA[1]:.1e} (elementwise).")
    print(f"(total benchmark time {time.perf_counter() - t_start:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
