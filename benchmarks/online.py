"""Online-mode benchmark (issue 18 part 2): :class:`featloc.online.OnlineDetector` replayed at real speed.

Each trace is replayed sample by sample: a sample is pushed when the wall clock reaches its stream time (with
``--fast``, at once: then the latency is data latency plus compute, in stream time).  Traces:

* featloc's simulated surfaces ``examples/scenarios/surfaces/{ledge,bump,hole}_{finger3r,omni}.toml`` at the
  scenario's tau, noise 0, 0.005 and 0.02 rad, seeds 1 and 2 (``--quick``: noise 0.005, seed 1);
* the independent MuJoCo traces of ``benchmarks/mismatch/out`` (``--mismatch DIR``; friction-only traces are
  skipped: geometry is blind to them; absent: skipped with a message), read as ``benchmarks/accuracy.py`` does,
  without their sequence.

Per true corner: **latency**, from the moment it is crossed (the wall time at which the replay reaches the true
corner time) to the wall time the push reporting it (``"new"``) returned; **lost** (no final feature within
``--tol`` of it), **duplicates** (more than one), **spurious** final features (no true corner within ``--tol``).
Per trace: **compute per second of trace** (all push/finish time over the trace's duration), and the
**agreement with the offline estimate** (``fit_geometry`` on the whole trace, same corner matched by time):
|Δtau| and |Δposition|; and the error vs truth of both (and the offline fit's own lost / duplicate / spurious corners).

With ``--through-bag`` the samples take the path of a live robot: another process records each trace into a
ROS 2 bag at real speed (:func:`featloc.io.rosbag.record_trace`: sqlite3, every message committed, or MCAP,
every message a record flushed) and the
detector is fed by :func:`featloc.io.follow.follow_bag` polling that bag, as ``featloc watch BAG --follow``
does; the latency then includes the recorder's commit and the follower's poll (5 ms).

Run:  python -m benchmarks.online [--quick] [--fast] [--through-bag [sqlite3|mcap]] [--mismatch DIR] [--json OUT.json]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: the replay must not compete with BLAS threads

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.append(str(HERE.parent))  # benchmarks.accuracy; featloc itself comes from the environment

SURFACES = ("ledge_finger3r", "ledge_omni", "bump_finger3r", "bump_omni", "hole_finger3r", "hole_omni")


def replay(detector, t: np.ndarray, q: np.ndarray, fast: bool) -> tuple[list[tuple[float, object]], float]:
    """Push every sample; returns ``([(wall time the push returned, event)], wall0)``; wall times relative to
    the moment the replay started, in stream time from ``t[0]`` (with ``fast``: stream time plus compute)."""
    out = []
    wall0 = time.perf_counter()
    spent = 0.0
    for ti, qi in zip(t, q, strict=True):
        if not fast:
            delay = (ti - t[0]) - (time.perf_counter() - wall0)
            if delay > 0:
                time.sleep(delay)
        start = time.perf_counter()
        events = detector.push(ti, qi)
        spent = time.perf_counter() - start
        now = (time.perf_counter() - wall0) if not fast else (ti - t[0]) + spent
        out.extend((now, ev) for ev in events)
    start = time.perf_counter()
    events = detector.finish()
    now = (time.perf_counter() - wall0) if not fast else (t[-1] - t[0]) + time.perf_counter() - start
    out.extend((now, ev) for ev in events)
    return out, wall0


_RECORDER = """
import sys, time
import featloc
from featloc.io.rosbag import record_trace, typestore
trace = featloc.read_trace(sys.argv[1])
typestore(2)  # built before the clock starts, as a recorder is running before the robot moves
print(time.perf_counter(), flush=True)  # the recording starts (CLOCK_MONOTONIC: the same clock as the reader's)
record_trace(trace, sys.argv[2], realtime=True, storage=sys.argv[3])
"""


def replay_through_bag(detector, trace, storage: str = "sqlite3") -> tuple[list[tuple[float, object]], float]:
    """As :func:`replay` at real speed, but through a ROS 2 bag that another process records while
    :func:`featloc.io.follow.follow_bag` follows it; wall times relative to the start of the recording."""
    import subprocess
    import tempfile

    from featloc.io.files import write_trace
    from featloc.io.follow import follow_bag

    with tempfile.TemporaryDirectory() as tmp:
        src, bag = Path(tmp) / "trace.csv", Path(tmp) / "bag"
        write_trace(src, trace)
        rec = subprocess.Popen([sys.executable, "-c", _RECORDER, str(src), str(bag), storage], stdout=subprocess.PIPE,
                               text=True, env={**os.environ, "PYTHONPATH": str(HERE.parent)})
        try:
            wall0 = float(rec.stdout.readline())
            out = []
            for ti, qi in follow_bag(bag, detector.scenario.robot, follow=True, idle_timeout=5.0):
                events = detector.push(ti + float(trace.t[0]), qi)  # bag times start at 0: the trace's own
                now = time.perf_counter() - wall0
                out.extend((now, ev) for ev in events)
            events = detector.finish()
            now = time.perf_counter() - wall0
            out.extend((now, ev) for ev in events)
        finally:
            rec.wait(timeout=60)
    return out, wall0


def _match(a: np.ndarray, b: np.ndarray, tol: float) -> list[tuple[int, int]]:
    """One-to-one pairs (i, j) of times a[i], b[j] within ``tol``, nearest first."""
    pairs = sorted((abs(x - y), i, j) for i, x in enumerate(a) for j, y in enumerate(b) if abs(x - y) <= tol)
    used_i, used_j, out = set(), set(), []
    for _, i, j in pairs:
        if i not in used_i and j not in used_j:
            used_i.add(i)
            used_j.add(j)
            out.append((i, j))
    return out


def run_case(name: str, scenario, trace, tau_true, pos_true, fast: bool, tol: float,
             through_bag: str | None = None) -> dict:
    from featloc.detection.geometric import fit_geometry
    from featloc.online import OnlineDetector

    tau_true = np.asarray(tau_true, float)
    pos_true = np.asarray(pos_true, float).reshape(-1, 2)
    det = OnlineDetector(scenario)
    t = np.asarray(trace.t)
    q = np.asarray(trace.reordered(scenario.robot.joint_names).q
                   if set(trace.joint_names) == set(scenario.robot.joint_names) else trace.q)
    if through_bag:
        timed, _ = replay_through_bag(det, featloc_trace(t, q, scenario.robot.joint_names), through_bag)
    else:
        timed, _ = replay(det, t, q, fast)
    feats = det.features
    f_tau = np.array([f.time for f in feats])
    f_pos = np.array([f.position for f in feats]).reshape(-1, 2)
    rec: dict = {"name": name, "n_true": int(tau_true.size), "n_online": len(feats),
                 "compute_per_s": det.stats.compute_per_second, "fits": det.stats.fits,
                 "kinds": [ev.kind for _, ev in timed]}
    # events in order, ids once: the invariants the tests also check
    news = [ev for _, ev in timed if ev.kind == "new"]
    rec["reported_twice"] = len(news) - len({ev.id for ev in news})
    pairs = _match(tau_true, f_tau, tol)
    hits = {i for i, _ in pairs}
    rec["lost"] = int(tau_true.size - len(hits))
    near = [int(np.sum(np.abs(f_tau - x) <= tol)) for x in tau_true]
    rec["duplicates"] = int(sum(max(n - 1, 0) for n in near))
    rec["spurious"] = int(sum(1 for x in f_tau if not np.any(np.abs(tau_true - x) <= tol)))
    first_new = {}
    for wall, ev in timed:
        if ev.kind == "new" and ev.id not in first_new:
            first_new[ev.id] = wall
    rec["latency_ms"] = [1e3 * (first_new[feats[j].id] - (tau_true[i] - t[0])) for i, j in pairs]
    rec["online_tau_err_ms"] = [1e3 * abs(f_tau[j] - tau_true[i]) for i, j in pairs]
    rec["online_pos_err_mm"] = [1e3 * float(np.linalg.norm(f_pos[j] - pos_true[i])) for i, j in pairs]
    off = fit_geometry(scenario, trace)
    o_tau, o_pos = np.asarray(off.tau, float), np.asarray(off.positions, float).reshape(-1, 2)
    ok = np.isfinite(o_tau)
    o_tau, o_pos = o_tau[ok], o_pos[ok]
    opairs = _match(tau_true, o_tau, tol)
    rec["offline_tau_err_ms"] = [1e3 * abs(o_tau[j] - tau_true[i]) for i, j in opairs]
    rec["offline_pos_err_mm"] = [1e3 * float(np.linalg.norm(o_pos[j] - pos_true[i])) for i, j in opairs]
    rec["offline_lost"] = int(tau_true.size - len(opairs))
    rec["offline_spurious"] = int(sum(1 for x in o_tau if not np.any(np.abs(tau_true - x) <= tol)))
    rec["offline_duplicates"] = int(sum(max(int(np.sum(np.abs(o_tau - x) <= tol)) - 1, 0) for x in tau_true))
    agree = _match(f_tau, o_tau, tol)
    rec["d_tau_ms"] = [1e3 * abs(f_tau[i] - o_tau[j]) for i, j in agree]
    rec["d_pos_mm"] = [1e3 * float(np.linalg.norm(f_pos[i] - o_pos[j])) for i, j in agree]
    return rec


def featloc_trace(t, q, names):
    from featloc.io.trace import Trace

    return Trace(np.asarray(t, float), np.asarray(q, float), tuple(names), "replay")


def simulated_cases(quick: bool):
    import featloc
    from featloc.resources import bundled_path

    noises = (0.005,) if quick else (0.0, 0.005, 0.02)
    seeds = (1,) if quick else (1, 2)
    for surf in SURFACES:
        sc = featloc.load_scenario(bundled_path("scenarios", "surfaces", f"{surf}.toml"))
        for noise in noises:
            for seed in seeds if noise > 0 else (1,):
                trace, truth = featloc.simulate_trace(sc, sc.simulation.tau, noise=noise, seed=seed)
                yield f"{surf} noise {noise} seed {seed}", "simulated", sc, trace, truth.tau, truth.positions


def mismatch_cases(root: Path, quick: bool):
    from benchmarks.accuracy import load_case

    if not root.is_dir():
        print(f"mismatch traces: {root} absent, skipped (python -m benchmarks.mismatch.generate makes them)",
              flush=True)
        return
    dirs = sorted(d for d in root.iterdir() if (d / "truth.json").is_file())
    n = 0
    for d in dirs:
        truth = json.loads((d / "truth.json").read_text())
        if truth["surface"] == "friction":  # friction changes have no corner: geometry (and online) is blind
            continue
        if quick and n >= 12:
            break
        n += 1
        sc, trace, truth = load_case(d, with_sequence=False)
        yield (f"{truth['id']} {truth['surface']} noise {truth['noise_rad']}", "mismatch", sc, trace, truth["tau"],
               truth["positions"])


def _pct(values, p: float) -> str:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return f"{np.percentile(v, p):.2f}" if v.size else "–"


def table(records: list[dict]) -> str:
    head = ("| traces | set | true corners | lost | dup. | spurious | offline lost / dup. / spurious "
            "| revised / retracted | latency ms median / p95 "
            "| compute s per s median / max | online vs offline \\|Δτ\\| ms median / p95 | \\|Δpos\\| mm median / p95 "
            "| \\|τ err\\| ms online / offline (median) | \\|pos err\\| mm online / offline (median) |")
    rows = [head, "|" + "---|" * (head.count("|") - head.count("\\|") * 1 - 1)]
    groups = [(s, [r for r in records if r["set"] == s]) for s in ("simulated", "mismatch")]
    groups.append(("all", records))
    for label, rs in groups:
        if not rs:
            continue

        def cat(key, rs=rs):
            return [x for r in rs for x in r[key]]

        kinds = [k for r in rs for k in r["kinds"]]
        cps = [r["compute_per_s"] for r in rs]
        rows.append(
            f"| {len(rs)} | {label} | {sum(r['n_true'] for r in rs)} | {sum(r['lost'] for r in rs)} | "
            f"{sum(r['duplicates'] + r['reported_twice'] for r in rs)} | {sum(r['spurious'] for r in rs)} | "
            f"{sum(r['offline_lost'] for r in rs)} / {sum(r['offline_duplicates'] for r in rs)} / "
            f"{sum(r['offline_spurious'] for r in rs)} | "
            f"{kinds.count('revised')} / {kinds.count('retracted')} | "
            f"{_pct(cat('latency_ms'), 50)} / {_pct(cat('latency_ms'), 95)} | "
            f"{np.median(cps):.2f} / {np.max(cps):.2f} | {_pct(cat('d_tau_ms'), 50)} / {_pct(cat('d_tau_ms'), 95)} | "
            f"{_pct(cat('d_pos_mm'), 50)} / {_pct(cat('d_pos_mm'), 95)} | "
            f"{_pct(cat('online_tau_err_ms'), 50)} / {_pct(cat('offline_tau_err_ms'), 50)} | "
            f"{_pct(cat('online_pos_err_mm'), 50)} / {_pct(cat('offline_pos_err_mm'), 50)} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer traces (noise 0.005 seed 1; 12 mismatch traces)")
    ap.add_argument("--fast", action="store_true", help="no sleeping: latency in stream time (data + compute)")
    ap.add_argument("--through-bag", nargs="?", const="sqlite3", default=None, choices=["sqlite3", "mcap"],
                    help="feed the detector through a ROS 2 bag (sqlite3, the default, or mcap) that another "
                         "process records at real speed")
    ap.add_argument("--mismatch", type=Path, default=HERE / "mismatch" / "out", help="MuJoCo trace folders")
    ap.add_argument("--no-mismatch", action="store_true", help="only featloc's simulated traces")
    ap.add_argument("--tol", type=float, default=0.02, help="matching tolerance in time (s), default 0.02")
    ap.add_argument("--json", type=Path, default=None, help="write the per-trace records here (atomically)")
    args = ap.parse_args(argv)
    from featloc.io.atomic import atomic_write_text, to_json

    records = []
    sources = [simulated_cases(args.quick)]
    if not args.no_mismatch:
        sources.append(mismatch_cases(args.mismatch, args.quick))
    start = time.perf_counter()
    for source in sources:
        for name, kind, sc, trace, tau, pos in source:
            rec = run_case(name, sc, trace, tau, pos, args.fast, args.tol, args.through_bag)
            rec["set"] = kind
            records.append(rec)
            lat = rec["latency_ms"]
            print(f"{name}: {rec['n_online']}/{rec['n_true']} features, lost {rec['lost']}, spurious "
                  f"{rec['spurious']}, latency {np.round(lat, 0).tolist()} ms, compute {rec['compute_per_s']:.2f} "
                  "s per s", flush=True)
    mode = (f"real speed, through a ROS 2 {args.through_bag} bag being recorded" if args.through_bag else
            "fast (no sleeping; latency in stream time + compute)" if args.fast else "real speed")
    print(f"\n{len(records)} traces, replay at {mode}, {time.perf_counter() - start:.0f} s\n")
    print(table(records))
    if args.json:
        atomic_write_text(args.json, to_json({"mode": mode, "records": records}))
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
