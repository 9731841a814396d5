"""``featloc localize``.
"""

from __future__ import annotations

from featloc.cli.common import (
    add_convex_argument,
    add_smoothing_argument,
    add_trace_arguments,
    exit_status,
    parse_delta,
    parse_floats,
    print_summary,
    with_convex,
    write_result,
)
from featloc.estimation.problem import DEFAULT_SUBSTEPS


def cmd_localize(args) -> int:
    from featloc.estimation.localization import localize
    from featloc.io.files import read_trace
    from featloc.io.scenario_toml import load_scenario

    sc = with_convex(load_scenario(args.scenario), args).with_smoothing(args.smoothing)
    trace = read_trace(args.trace, sc.robot, topic=args.topic)
    res = localize(sc, trace, args.tau0, args.delta0, substeps=args.substeps, tol=args.tol,
                   max_iter=args.max_iter, steepest_descent_iterations=args.sd_iterations, loss=args.loss)
    print_summary(res)
    if args.json:
        write_result(res, args.json)
        print(f"wrote {args.json}")
    if args.plot:
        from featloc.viz.figures import plot_localization

        plot_localization(res, args.plot, trace=trace, robot=sc.robot)
        print(f"wrote {args.plot}")
    return exit_status(res, "localize")


def register_cli(sub) -> None:
    """``featloc localize``."""
    loc = sub.add_parser("localize", help="localize features from initial impulse times (Section II-B)")
    loc.add_argument("scenario")
    add_trace_arguments(loc)
    loc.add_argument("--tau0", type=lambda v: parse_floats(v, "--tau0"), required=True)
    loc.add_argument("--delta0", type=parse_delta, default=None)
    add_smoothing_argument(loc)
    loc.add_argument("--substeps", type=int, default=DEFAULT_SUBSTEPS,
                     help=f"RK4 steps per sample (default {DEFAULT_SUBSTEPS})")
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
