"""``featloc detect``.
"""

from __future__ import annotations

from featloc.estimation.problem import DEFAULT_SUBSTEPS
from featloc.viz.figures import plot_detection

# --------------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------------


def cmd_detect(args) -> int:
    from featloc.cli.common import exit_status, print_summary, with_convex, write_result
    from featloc.io.files import read_trace
    from featloc.io.scenario_toml import load_scenario

    sc = with_convex(load_scenario(args.scenario), args).with_smoothing(args.smoothing)
    trace = read_trace(args.trace, sc.robot, topic=args.topic)
    from featloc.detection import detect  # looked up per call: featloc.detection.detect is the entry point

    res = detect(sc, trace, substeps=args.substeps, max_passes=args.max_passes)
    rel, geo = res.relaxation, res.geometry
    if rel is not None:
        print(f"relaxation: {rel.passes} passes, {rel.evaluations} L-BFGS-B evaluations ({rel.elapsed_s:.1f} s): "
              f"{rel.message}")
    if geo is not None:
        print(f"geometric stage: {len(geo.lines)} segments, {len(geo.tau)} corners ({geo.elapsed:.2f} s), path noise "
              f"{geo.noise_sigma * 1e3:.3g} mm, smoothing {geo.smoothing_sigma:g} samples")
        for a, b in geo.excursions:
            print(f"  excursion from t = {a:.3f} to {b:.3f} s: the path left the face and came back, no face fits "
                  "it (a hop off the surface, or a feature it does not resolve); no feature reported there")
    if res.friction is not None:
        sel = res.friction
        ranked = sorted(sel.candidates, key=lambda c: c.bic)
        print(f"friction: {len(ranked)} hypotheses fitted ({sel.elapsed_s:.1f} s), by BIC: "
              + "; ".join(f"{' -> '.join(c.sequence)} {c.bic:.1f}" for c in ranked))
    print(f"hypothesis: sequence {' -> '.join(res.sequence)}{' (given)' if res.sequence_given else ''}, "
          f"tau0 = {[round(float(x), 4) for x in res.tau0]}")
    loc = res.localization
    if loc is None:
        print("no feature to localize")
        if args.json:
            write_result(res, args.json)
            print(f"wrote {args.json}")
        return 0
    print_summary(loc, "localization: ")
    if res.choice:
        print(f"features: {res.choice}")
    if args.json:
        write_result(res, args.json)
        print(f"wrote {args.json}")
    if args.plot:
        plot_detection(res, args.plot)
        print(f"wrote {args.plot}")
    return exit_status(loc, "detect")


def register_cli(subparsers) -> None:
    from featloc.cli.common import add_convex_argument, add_smoothing_argument, add_trace_arguments

    d = subparsers.add_parser("detect", help="detect features (the geometric stage, or the relaxation of Sec. II-A "
                                             "where geometry is blind), then localize them")
    d.add_argument("scenario")
    add_trace_arguments(d)
    add_convex_argument(d)
    add_smoothing_argument(d)
    d.add_argument("--substeps", type=int, default=DEFAULT_SUBSTEPS, help="RK4 steps per sample of the localization")
    d.add_argument("--max-passes", type=int, default=1,
                   help="warm-start linearization passes of the relaxation (before its Gauss-Newton phase)")
    d.add_argument("--json", default=None)
    d.add_argument("--plot", default=None)
    d.set_defaults(func=cmd_detect)
