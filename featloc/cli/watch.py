"""``featloc watch``: online detection (:mod:`featloc.online`) on a trace, also while it is being written (a CSV,
or a ROS 2 bag being recorded).
"""

from __future__ import annotations

import time


def _samples(args, robot):
    """``(t, q)`` per sample of ``args.trace``: followed as it grows (CSV, ROS 2 bag), or read whole (CSV, NPZ,
    bags)."""
    from pathlib import Path

    from featloc.io import rosbag
    from featloc.io.files import is_npz, read_trace
    from featloc.io.follow import follow_trace, is_ros2_storage

    path = Path(args.trace)
    if (rosbag.is_bag(path) and not (args.follow and is_ros2_storage(path))) or (path.is_file() and is_npz(path)):
        if args.follow:
            raise ValueError(f"{path}: --follow reads CSV traces and ROS 2 bags (a folder, or its .db3 / .mcap "
                             "file); a ROS 1 bag or NPZ file is read whole (drop --follow to replay it)")
        trace = read_trace(path, robot, topic=args.topic)
        yield from zip(trace.t.tolist(), trace.q, strict=True)
        return
    yield from follow_trace(path, robot, topic=args.topic, follow=args.follow, idle_timeout=args.idle_timeout,
                            poll=args.poll)


def cmd_watch(args) -> int:
    from featloc.io.atomic import atomic_write_text, to_json
    from featloc.io.scenario_toml import load_scenario
    from featloc.online import OnlineDetector

    sc = load_scenario(args.scenario)
    overrides = {k: getattr(args, k) for k in ("window", "every", "settle") if getattr(args, k) is not None}
    det = OnlineDetector(sc, **overrides)
    o = det.options
    print(f"watching {args.trace}: window {o.window * 1e3:g} ms, refit every {o.every * 1e3:g} ms, "
          f"settle {o.settle * 1e3:g} ms", flush=True)
    wall0 = stream0 = None
    for t, q in _samples(args, sc.robot):
        if args.realtime:  # replay: push each sample when the wall clock reaches its stream time
            if wall0 is None:
                wall0, stream0 = time.perf_counter(), t
            delay = (t - stream0) - (time.perf_counter() - wall0)
            if delay > 0:
                time.sleep(delay)
        for ev in det.push(t, q):
            print(ev.line(), flush=True)
    for ev in det.finish():
        print(ev.line(), flush=True)
    st = det.stats
    kinds = [ev.kind for ev in det.events]
    fit_ms = 1e3 * sorted(st.fit_times)[len(st.fit_times) // 2] if st.fit_times else float("nan")
    print(f"{len(det.features)} feature(s) ({kinds.count('new')} new, {kinds.count('revised')} revised, "
          f"{kinds.count('retracted')} retracted); {st.fits} fits (median {fit_ms:.1f} ms), compute "
          f"{st.compute:.3f} s for {st.duration:.3f} s of trace ({st.compute_per_second:.2f} s per s)", flush=True)
    if args.json:
        doc = {"scenario": str(args.scenario), "trace": str(args.trace), "options": o.__dict__,
               "events": [ev.to_dict() for ev in det.events], "features": [ev.to_dict() for ev in det.features],
               "stats": st.to_dict()}
        atomic_write_text(args.json, to_json(doc))
        print(f"wrote {args.json}", flush=True)
    return 0


def register_cli(subparsers) -> None:
    from featloc.cli.common import add_trace_arguments

    w = subparsers.add_parser(
        "watch", help="online detection: print features as the trace's samples arrive (--follow: a CSV still "
                      "being written, or a ROS 2 bag being recorded)",
        description="Online detection (featloc.online, docs/online.md): each sample is pushed as it is read; "
                    "every event (new, revised, retracted feature) is printed as one line when it happens. "
                    "CSV traces and ROS 2 bags (sqlite3 or MCAP: the bag's folder, or its storage file) can be "
                    "followed while they grow; ROS 1 bags and NPZ files are read whole and replayed.")
    w.add_argument("scenario")
    add_trace_arguments(w)
    w.add_argument("--follow", action="store_true",
                   help="keep reading the CSV or ROS 2 bag as it grows (and wait for it to appear); stop after "
                        "--idle-timeout, or when the recorder closes the bag (its metadata.yaml appears)")
    w.add_argument("--idle-timeout", type=float, default=2.0,
                   help="with --follow: seconds without a new sample after which the stream is over (default 2)")
    w.add_argument("--poll", type=float, default=0.005, help="with --follow: polling interval (s, default 0.005)")
    w.add_argument("--realtime", action="store_true",
                   help="replay at real speed: push each sample when the wall clock reaches its time")
    w.add_argument("--window", type=float, default=None, help="sliding window (s, default 0.16)")
    w.add_argument("--every", type=float, default=None, help="refit cadence in seconds of data (default 0.03)")
    w.add_argument("--settle", type=float, default=None, help="data needed after a corner to emit it (s, default 0.04)")
    w.add_argument("--json", default=None, help="write the events, features and compute to this JSON (atomically)")
    w.set_defaults(func=cmd_watch)
