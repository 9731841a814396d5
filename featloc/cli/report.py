"""``featloc report``.
"""

from __future__ import annotations

import numpy as np

from featloc.estimation.problem import DEFAULT_SUBSTEPS
from featloc.viz.report import run_report

# ------------------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------------------


def cmd_report(args) -> int:
    from featloc.cli.common import exit_status, print_features

    opts = {"tol": args.tol, "max_iter": args.max_iter}
    if args.sd_iterations is not None:
        opts["steepest_descent_iterations"] = args.sd_iterations
    rep = run_report(args.scenario, args.trace, args.out, tau0=args.tau0, delta0=args.delta0, truth=args.truth,
                     substeps=args.substeps, smoothing_sigma=args.smoothing, quiet=args.quiet,
                     animate=not args.no_animation, topic=args.topic, **opts)
    res = rep.result
    if not args.quiet:
        print(f"{'converged' if res.converged else 'NOT converged'} after {res.iterations} iterations "
              f"({res.elapsed_s:.2f} s): J = {res.cost:.6g}, |DJ| = {res.grad_norm:.3g}")
        truth = None
        if rep.truth is not None:
            from types import SimpleNamespace

            truth = SimpleNamespace(tau=np.asarray(rep.truth["tau"], float),
                                    positions=np.asarray(rep.truth["positions"], float))
        print_features(res, truth)
        print(f"wrote {rep.out}/: index.html, result.json, scene.html, figures/ "
              f"({', '.join(p.name for k, p in rep.files.items() if p.parent.name == 'figures')})")
        print(f"open {rep.index.resolve().as_uri()}")
    return exit_status(res, "report")


def register_cli(subparsers) -> None:
    from featloc.cli.common import add_smoothing_argument, add_trace_arguments, parse_delta, parse_floats

    r = subparsers.add_parser(
        "report", help="detect (unless --tau0), localize, and write figures, a 3D page and index.html",
        description="Run detection (unless --tau0 is given) and localization on a trace and write a report "
                    "directory: index.html (features table, 3D view, figures), result.json, scene.html, figures/.")
    r.add_argument("scenario")
    add_trace_arguments(r)
    r.add_argument("--out", required=True, help="report directory (created)")
    r.add_argument("--tau0", type=lambda v: parse_floats(v, "--tau0"), default=None,
                   help="initial impulse times, e.g. 0.27,0.35 (default: from detection)")
    r.add_argument("--delta0", type=parse_delta, default=None)
    r.add_argument("--truth", default=None, help="truth JSON from 'featloc simulate --truth' (compared in the report)")
    add_smoothing_argument(r)
    r.add_argument("--substeps", type=int, default=DEFAULT_SUBSTEPS,
                   help=f"RK4 steps per sample (default {DEFAULT_SUBSTEPS})")
    r.add_argument("--tol", type=float, default=1e-5)
    r.add_argument("--max-iter", type=int, default=60)
    r.add_argument("--sd-iterations", type=int, default=None)
    r.add_argument("--no-animation", action="store_true", help="no trace playback in the 3D page")
    r.add_argument("--quiet", action="store_true", help="no progress bars or summary (for scripts)")
    r.set_defaults(func=cmd_report)
