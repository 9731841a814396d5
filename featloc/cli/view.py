"""``featloc view``.
"""

from __future__ import annotations

from featloc.viz.view3d import build_scene, load_view_data, meshcat_visualizer, write_static_html

# ------------------------------------------------------------------------------------------------------------
# CLI: featloc view
# ------------------------------------------------------------------------------------------------------------


def cmd_view(args) -> int:
    import sys
    import time

    sc, data = load_view_data(args.result, scenario=args.scenario, trace=args.trace, truth=args.truth,
                              substeps=args.substeps)
    if args.html:
        out = write_static_html(args.html, sc.robot, data, animate=not args.no_animation)
        print(f"wrote {out} (self-contained, open it in a browser)")
        return 0
    with meshcat_visualizer() as vis:
        build_scene(vis, sc.robot, data, animate=not args.no_animation)
        print(f"featloc view: open {vis.url()} in a browser (Ctrl-C to stop)", flush=True)
        try:
            if args.duration is None:
                while True:
                    time.sleep(3600)
            else:
                time.sleep(max(args.duration, 0.0))
        except KeyboardInterrupt:
            print("featloc view: stopped", file=sys.stderr)
    return 0


def register_cli(subparsers) -> None:
    v = subparsers.add_parser("view", help="3D view of a result (Meshcat): on localhost, or --html for a static page",
                              description="Show a localization result in 3D with Meshcat: the robot playing back "
                                          "the trace, the measured and fitted tip paths, the features and the "
                                          "reconstructed surface.")
    v.add_argument("result", help="result JSON (from 'featloc report' or 'featloc localize --json')")
    v.add_argument("--scenario", default=None, help="scenario TOML (default: the one recorded in the result)")
    v.add_argument("--trace", default=None, help="trace CSV/NPZ (default: the one recorded in the result)")
    v.add_argument("--truth", default=None, help="truth JSON from 'featloc simulate --truth' (shown in green)")
    v.add_argument("--substeps", type=int, default=None, help="RK4 steps per sample for the fitted path")
    v.add_argument("--html", default=None, metavar="OUT.html", help="write a self-contained static page instead")
    v.add_argument("--no-animation", action="store_true", help="do not add the trace playback")
    v.add_argument("--duration", type=float, default=None, help="serve for this many seconds, then exit "
                                                                  "(default: until Ctrl-C)")
    v.set_defaults(func=cmd_view)
