"""``featloc batch``.
"""

from __future__ import annotations

import sys

from featloc.batch import run_batch, summary_table
from featloc.cli.common import add_smoothing_argument
from featloc.estimation.problem import DEFAULT_SUBSTEPS


def cmd_batch(args) -> int:
    summary = run_batch(args.source, args.out, workers=args.workers, scheduler=args.scheduler,
                        substeps=args.substeps, quiet=args.quiet, topic=args.topic, smoothing=args.smoothing)
    print(summary_table(summary.rows))
    n_conv = sum(1 for r in summary.rows if r["converged"])
    print(f"{len(summary.rows)} traces: {summary.ran} run, {summary.skipped} already done (skipped), "
          f"{n_conv} converged, {len(summary.failed)} failed ({summary.elapsed_s:.1f} s); "
          f"wrote {summary.out}/summary.json, summary.csv")
    for r in summary.failed:
        print(f"featloc batch: {r['name']}: {r['error']}", file=sys.stderr)
    return 0 if summary.all_converged else 1


def register_cli(subparsers) -> None:
    b = subparsers.add_parser("batch", help="detect and localize many traces (process pool or Dask), resumable")
    b.add_argument("source", help="folder of traces (*.csv, *.bag, ROS 2 bag folders) with scenario.toml, or a "
                                  "TOML/JSON/CSV manifest")
    b.add_argument("--out", required=True, help="result folder: one <trace>.json per trace, summary.json/.csv")
    b.add_argument("--workers", type=int, default=None, help="local worker processes (default: CPU count)")
    b.add_argument("--scheduler", default=None, help="Dask distributed scheduler address, e.g. tcp://host:8786")
    b.add_argument("--substeps", type=int, default=DEFAULT_SUBSTEPS, help="RK4 steps per sample of the localization")
    add_smoothing_argument(b)
    b.add_argument("--topic", default=None,
                   help="JointState topic of every ROS bag trace without its own manifest topic (default: each "
                        "bag's only JointState topic)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=cmd_batch)
