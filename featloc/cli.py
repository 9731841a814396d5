"""Command line: ``featloc simulate | localize | demo``.

Every command reads the scenario TOML; outputs are written atomically, inputs are never modified.  Errors in
the inputs are reported in one line naming the file and key, with exit status 2; a localization that does
not converge exits with status 1 after writing its JSON.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

import numpy as np

from ._io import atomic_write_text, to_json

# Modules that add their own subcommands with ``register_cli(subparsers)`` (each sets ``func`` to a
# ``f(args) -> int``), so that features live in the module of their concept, not in one big CLI file.
PLUGIN_MODULES: tuple[str, ...] = ("featloc.report", "featloc.view3d", "featloc.detection", "featloc.batch",
                                   "featloc._native")


def _floats(text: str, what: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected comma-separated numbers, got {text!r}") from None


def _delta(text: str) -> list[list[float]]:
    """``a,b,c;d,e,f``: one impulse per ';'-separated group."""
    return [_floats(group, "--delta") for group in text.split(";") if group.strip()]


def cmd_simulate(args) -> int:
    from .measurement import write_trace
    from .scenario import load_scenario
    from .simulation import simulate_trace

    sc = load_scenario(args.scenario)
    tau = args.tau if args.tau is not None else list(sc.simulation.tau)
    if not tau and sc.sequence and len(sc.sequence) > 1:
        raise ValueError(f"{args.scenario}: give --tau or [simulation] tau (impulse times)")
    sim = sc.simulation
    noise = sim.noise if args.noise is None else args.noise
    seed = sim.seed if args.seed is None else args.seed
    trace, truth = simulate_trace(sc, tau, args.delta, t0=args.t0, tf=args.tf, dt=args.dt, noise=noise, seed=seed)
    write_trace(args.out, trace)
    print(f"wrote {args.out}: {trace.n_samples} samples of {trace.n_joints} joints, t = {trace.t0:g} .. "
          f"{trace.tf:g} s, noise sigma = {noise:g} rad")
    if args.truth:
        atomic_write_text(args.truth, to_json(truth.to_dict()))
        print(f"wrote {args.truth}")
    for k, (t, pos) in enumerate(zip(truth.tau, truth.positions, strict=True)):
        print(f"  corner {k + 1}: tau = {t:.4f} s at x = {pos[0] * 1e3:8.3f} mm, z = {pos[1] * 1e3:8.3f} mm")
    return 0


def print_features(result, truth=None, file=sys.stdout) -> None:
    """A readable table of the features (with the truth when known)."""
    head = f"{'feature':>8} {'from->to':>16} {'tau [s]':>9} {'+-':>8} {'x [mm]':>9} {'z [mm]':>9}"
    if truth is not None:
        head += f" {'true tau':>9} {'err [ms]':>9} {'pos err [mm]':>12}"
    print(head, file=file)
    for f in result.features:
        line = (f"{f.index + 1:>8} {f.from_mode + '->' + f.to_mode:>16} {f.time:9.4f} {f.time_std:8.1e} "
                f"{f.position[0] * 1e3:9.3f} {f.position[1] * 1e3:9.3f}")
        if truth is not None:
            err = np.linalg.norm(f.position - truth.positions[f.index]) * 1e3
            line += f" {truth.tau[f.index]:9.4f} {(f.time - truth.tau[f.index]) * 1e3:9.3f} {err:12.3f}"
        print(line, file=file)


def _write_result(result, path) -> None:
    atomic_write_text(path, to_json(result.to_dict()))


def cmd_localize(args) -> int:
    from .localization import localize
    from .measurement import read_trace
    from .scenario import load_scenario

    sc = with_convex(load_scenario(args.scenario), args)
    trace = read_trace(args.trace, sc.robot, topic=args.topic)
    res = localize(sc, trace, args.tau0, args.delta0, substeps=args.substeps, tol=args.tol,
                   max_iter=args.max_iter, steepest_descent_iterations=args.sd_iterations, loss=args.loss)
    print_summary(res)
    if args.json:
        _write_result(res, args.json)
        print(f"wrote {args.json}")
    if args.plot:
        from .visualization import plot_localization

        plot_localization(res, args.plot, trace=trace, robot=sc.robot)
        print(f"wrote {args.plot}")
    return exit_status(res, "localize")


def add_convex_argument(parser) -> None:
    """``--convex``: override the scenario's ``[features] convex`` (see :func:`with_convex`)."""
    from .scenario import CONVEX_MODELS

    parser.add_argument("--convex", choices=CONVEX_MODELS, default=None,
                        help="how the tip crosses a convex corner: a kink (the paper), a round tip's roll as a "
                             "chamfer, a flight, or auto (the kink, or chamfer or flight per corner, by BIC); default: "
                             "the scenario's [features] convex")


def with_convex(scenario, args):
    """The scenario with ``--convex`` applied, if given."""
    return scenario if getattr(args, "convex", None) is None else scenario.replace(convex=args.convex)


def add_trace_arguments(parser) -> None:
    """The positional ``trace`` and ``--topic`` of every command that reads one trace."""
    parser.add_argument("trace", help="trace CSV/NPZ, or a ROS 1 .bag / ROS 2 bag folder (sensor_msgs/JointState)")
    parser.add_argument("--topic", default=None,
                        help="JointState topic of a ROS bag trace (default: the bag's only JointState topic)")


def print_summary(res, label: str = "") -> None:
    """One line on the optimizer's outcome, then the table of features."""
    print(f"{label}{'converged' if res.converged else 'NOT converged'} after {res.iterations} iterations "
          f"({res.elapsed_s:.2f} s): J = {res.cost:.6g}, |DJ| = {res.grad_norm:.3g}")
    print_features(res)


def exit_status(res, command: str) -> int:
    """0 when the localization converged; else 1, with the reason on stderr."""
    if not res.converged:
        print(f"featloc {command}: not converged: {res.reason}", file=sys.stderr)
        return 1
    return 0


def cmd_demo(args) -> int:
    """Simulate the Section III ledge with noise; detect its features from the trace alone (relaxation, Sec.
    II-A: mode sequence and first guesses), localize them (Sec. II-B), print and save the result."""
    from .detection import detect
    from .measurement import write_trace
    from .scenario import MeasurementSpec, load_scenario
    from .simulation import simulate_trace

    scenario = Path(__file__).resolve().parent.parent / "examples" / "scenarios" / "ledge_finger3r.toml"
    sc = load_scenario(scenario)
    out = Path(args.out)
    print(f"featloc demo: {sc.name} ({scenario.name}), noise sigma = {args.noise:g} rad, seed {args.seed}")
    trace, truth = simulate_trace(sc, sc.simulation.tau, noise=args.noise, seed=args.seed)
    if args.noise > 0:
        sc = sc.replace(measurement=MeasurementSpec(smoothing_sigma=5.0))
    write_trace(out / "trace.csv", trace)
    atomic_write_text(out / "truth.json", to_json(truth.to_dict()))
    # the user gives no sequence and no initial guess: both come from the relaxation
    det = detect(sc.with_sequence(None), trace, substeps=args.substeps)
    res = det.localization
    print(f"detected sequence {' -> '.join(det.sequence)} (true: {' -> '.join(truth.sequence)}); "
          f"first guesses tau0 = {np.round(det.tau0, 3).tolist()} s ({det.elapsed_s - res.elapsed_s:.1f} s)")
    print(f"localization {'converged' if res.converged else 'NOT converged'} after {res.iterations} iterations "
          f"({res.elapsed_s:.1f} s): |DJ| = {res.grad_norm:.2g}")
    same = tuple(det.sequence) == tuple(truth.sequence)
    print_features(res, truth if same else None)
    doc = res.to_dict()
    doc["detection"] = {"sequence": list(det.sequence), "tau0": det.tau0.tolist(), "delta0": det.delta0.tolist()}
    atomic_write_text(out / "result.json", to_json(doc))
    written = ["trace.csv", "truth.json", "result.json"]
    from .visualization import plot_localization

    plot_localization(res, out / "localization.png", truth=truth, trace=trace, robot=sc.robot)
    written.append("localization.png")
    print(f"wrote {', '.join(written)} to {out}/")
    if not res.converged:
        print(f"featloc demo: not converged: {res.reason}", file=sys.stderr)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="featloc", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="simulate a trace with known truth (plastic impacts unless --delta)")
    s.add_argument("scenario")
    s.add_argument("--tau", type=lambda v: _floats(v, "--tau"), default=None, help="impulse times, e.g. 0.247,0.329")
    s.add_argument("--delta", type=_delta, default=None, help="velocity impulses 'a,b,c;d,e,f' (default: plastic)")
    s.add_argument("--t0", type=float, default=None)
    s.add_argument("--tf", type=float, default=None)
    s.add_argument("--dt", type=float, default=None)
    s.add_argument("--noise", type=float, default=None, help="Gaussian noise sigma on the joint angles, rad")
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--out", required=True, help="trace CSV to write")
    s.add_argument("--truth", default=None, help="truth JSON to write")
    s.set_defaults(func=cmd_simulate)

    loc = sub.add_parser("localize", help="localize features from initial impulse times (Section II-B)")
    loc.add_argument("scenario")
    add_trace_arguments(loc)
    loc.add_argument("--tau0", type=lambda v: _floats(v, "--tau0"), required=True)
    loc.add_argument("--delta0", type=_delta, default=None)
    loc.add_argument("--substeps", type=int, default=2, help="RK4 steps per sample (default 2)")
    loc.add_argument("--tol", type=float, default=1e-5, help="stop when |DJ| < tol")
    loc.add_argument("--max-iter", type=int, default=60)
    loc.add_argument("--loss", default="squared",
                     help="running cost: the paper's squared error, or robust pseudo-Huber for traces with outliers")
    loc.add_argument("--sd-iterations", type=int, default=None,
                     help="fixed number of steepest-descent iterations before Newton (default: automatic)")
    add_convex_argument(loc)
    loc.add_argument("--json", default=None)
    loc.add_argument("--plot", default=None)
    loc.set_defaults(func=cmd_localize)

    d = sub.add_parser("demo", help="simulate the Section III ledge with noise and localize it")
    d.add_argument("--out", default="featloc-demo")
    d.add_argument("--noise", type=float, default=0.005)
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--substeps", type=int, default=2)
    d.set_defaults(func=cmd_demo)
    for module in PLUGIN_MODULES:
        try:
            importlib.import_module(module).register_cli(sub)
        except ImportError as exc:  # keep the other commands usable; say why this one is missing when asked
            name = module.rsplit(".", 1)[-1]
            stub = sub.add_parser(name, help=f"(unavailable: {exc})")
            stub.set_defaults(func=lambda args, _exc=exc, _m=module: _unavailable(_m, _exc))
    return p


def _unavailable(module: str, exc: Exception) -> int:
    print(f"featloc: {module} could not be imported: {exc}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from ._native import NativeUnavailableError

    try:
        return args.func(args)
    # every input error of featloc is a ValueError subclass; NativeUnavailableError: FEATLOC_NATIVE=require and
    # the kernels would not build or load
    except (ValueError, FileNotFoundError, NativeUnavailableError) as exc:
        print(f"featloc {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
