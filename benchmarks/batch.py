"""Benchmark of ``featloc batch``: throughput (traces per second) against the number of workers, one run.

A folder of N short simulated ledge traces (the Section III finger, ``tf`` = 0.12 s, noise-free, corners at
slightly different times per trace so no two traces are the same) is generated in a temporary directory with
its ``scenario.toml``, then :func:`featloc.batch.run_batch` (detection + localization per trace, as
``featloc batch``) runs it

* in the current process (``workers=1``),
* on a local process pool (``workers=2``; the pool's start-up is part of the measured time, as for a user),
* on a Dask ``distributed.LocalCluster`` with 2 single-threaded worker processes (``scheduler=`` its address;
  the cluster is started once, before any clock starts, and its start-up time is printed separately), unless
  ``--no-dask`` or Dask is not installed,

each into a fresh output folder (the batch is resumable: a folder with results would be skipped), in
``--repeat`` interleaved rounds, each starting with the next mode (in-process, pool, Dask; pool, Dask,
in-process; ...), because the 2 cores are shared with other jobs whose load comes and goes.  Printed: every
run's wall time, traces per second, time per trace in its worker and the load average when it started; then a
table of each mode's fastest round with the speed-up over ``workers=1`` measured in the same run.

The pool's and Dask's workers run single-threaded BLAS (``featloc.batch.WORKER_ENV``; Dask sets the same).  So
that the speed-up measures the parallelism alone, this script sets the same variables for itself (the
in-process run) before numpy is imported; ``--blas-default`` leaves OpenBLAS's default threads in this process.

Run:  python benchmarks/batch.py [--quick] [--traces N] [--repeat R] [--no-dask] [--blas-default] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

BLAS_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
if "--blas-default" not in sys.argv[1:]:  # before numpy is imported: it reads them once, at import
    for _var in BLAS_VARS:
        os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

import featloc  # noqa: E402
from featloc.batch import run_batch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "examples" / "scenarios" / "ledge_finger3r.toml"
TF = 0.12  # s: a short trace (~7 s of detection + localization each on this machine)
TAU = (0.04, 0.08)
SHIFT = 0.002  # s between the corner times of consecutive traces


def make_folder(folder: Path, n: int) -> None:
    """``folder/scenario.toml`` (+ its desired trajectory) and ``n`` simulated traces ``trace_XX.csv``."""
    shutil.copy(SCENARIO, folder / "scenario.toml")
    shutil.copy(SCENARIO.parent / "qd.csv", folder / "qd.csv")
    sc = featloc.load_scenario(folder / "scenario.toml")
    for i in range(n):
        tau = [t + SHIFT * (i % 5) for t in TAU]
        trace, _ = featloc.simulate_trace(sc, tau, tf=TF)
        featloc.write_trace(folder / f"trace_{i:02d}.csv", trace)


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and of its reaped children (the pool's workers, once the
    pool has shut down; not Dask's, which the cluster's nannies reap)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def timed_batch(folder: Path, out: Path, **kw) -> dict:
    """Run the batch into ``out`` (fresh); wall and CPU time and the rows' outcome."""
    start, cpu0 = time.perf_counter(), _cpu_s()
    summary = run_batch(folder, out, quiet=True, **kw)
    wall = time.perf_counter() - start
    cpu = _cpu_s() - cpu0
    ok = sum(r["status"] == "ok" for r in summary.rows)
    conv = sum(bool(r["converged"]) for r in summary.rows)
    per_trace = [r["elapsed_s"] for r in summary.rows if r["status"] == "ok"]
    counted = "scheduler" not in kw  # Dask's worker processes are not our children
    return {"wall_s": wall, "cpu_s": cpu if counted else None, "traces": len(summary.rows), "ok": ok, "converged": conv,
            "traces_per_s": len(summary.rows) / wall, "mean_trace_s": float(np.mean(per_trace)) if per_trace else None,
            "errors": [r["error"] for r in summary.failed]}


def _cores(r: dict) -> str:
    return "-" if r["cpu_s"] is None else f"{r['cpu_s'] / r['wall_s']:.2f}"


def _print_run(mode: str, workers: int, rnd: int, r: dict) -> None:
    cpu = "" if r["cpu_s"] is None else f", CPU {r['cpu_s'] / r['traces']:.1f} s per trace ({_cores(r)} cores used)"
    print(f"  round {rnd}  {mode:<18} workers={workers}: {r['wall_s']:6.1f} s, {r['traces_per_s']:.3f} traces/s, "
          f"{r['mean_trace_s'] or float('nan'):.1f} s per trace in its worker{cpu} ({r['ok']}/{r['traces']} ok, "
          f"{r['converged']} converged; load {r['load']:.1f})", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 traces, 1 round")
    ap.add_argument("--traces", type=int, default=None, help="number of traces N (default 8; quick 4)")
    ap.add_argument("--repeat", type=int, default=None,
                    help="rounds of all modes, interleaved; the table uses each mode's fastest (default 2; quick 1)")
    ap.add_argument("--no-dask", action="store_true", help="skip the Dask LocalCluster run")
    ap.add_argument("--blas-default", action="store_true",
                    help="keep OpenBLAS's default threads in this process (the in-process run)")
    ap.add_argument("--json", default=None, help="write the measurements to this JSON file")
    args = ap.parse_args(argv)
    n = args.traces if args.traces is not None else (4 if args.quick else 8)
    if n < 2:
        ap.error(f"--traces must be >= 2 (two workers need two traces), got {n}")
    repeat = args.repeat if args.repeat is not None else (1 if args.quick else 2)
    if repeat < 1:
        ap.error(f"--repeat must be >= 1, got {repeat}")
    use_dask = not args.no_dask
    if use_dask:
        try:
            import distributed
        except ImportError:
            print("(Dask distributed not installed: no LocalCluster run)")
            use_dask = False
    import featloc.detection  # noqa: F401  (import once here, not inside the first timed run)

    t_start = time.perf_counter()
    load0 = os.getloadavg()
    print(f"featloc batch throughput: {n} traces of {TF:g} s ({SCENARIO.name}, noise-free), {os.cpu_count()} CPUs, "
          f"{repeat} interleaved round(s), load average {load0[0]:.2f} at start")
    print("this process: " + ", ".join(f"{v}={os.environ.get(v, 'unset')}" for v in BLAS_VARS)
          + "; pool and Dask workers: 1 thread each")
    modes = [("in-process", 1), ("process pool", 2)] + ([("dask LocalCluster", 2)] if use_dask else [])
    results: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="featloc-batch-bench-") as tmp:
        folder = Path(tmp) / "traces"
        folder.mkdir()
        make_folder(folder, n)
        cluster, startup = None, None
        if use_dask:  # one cluster for every round; its start-up is not part of a batch's time
            t0 = time.perf_counter()
            cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                               dashboard_address=None, host="127.0.0.1")
            startup = time.perf_counter() - t0
            print(f"  dask LocalCluster: 2 worker processes x 1 thread, started in {startup:.1f} s (not counted)")
        try:
            for rnd in range(1, repeat + 1):
                k = (rnd - 1) % len(modes)  # each round starts with another mode: the others' load drifts
                for mode, workers in modes[k:] + modes[:k]:
                    kw = {"scheduler": cluster.scheduler_address} if mode.startswith("dask") else {"workers": workers}
                    load = os.getloadavg()[0]
                    r = timed_batch(folder, Path(tmp) / f"out-{mode.split()[0]}-{rnd}", **kw)
                    r.update(mode=mode, workers=workers, round=rnd, load=load)
                    results.append(r)
                    _print_run(mode, workers, rnd, r)
        finally:
            if cluster is not None:
                cluster.close()
    load1 = os.getloadavg()
    best = {m: min((r for r in results if r["mode"] == m), key=lambda r: r["wall_s"]) for m, _ in modes}
    base = best["in-process"]["traces_per_s"]
    print(f"\nload average {load1[0]:.2f} at the end; per mode its fastest of {repeat} round(s); speed-up = traces/s "
          "over the in-process run (workers=1)")
    print("| mode | workers | wall [s] | traces/s | s per trace in its worker | CPU s per trace | cores used "
          "| speed-up | walls of all rounds [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for m, workers in modes:
        r = best[m]
        walls = ", ".join(f"{x['wall_s']:.1f}" for x in results if x["mode"] == m)
        per = r["mean_trace_s"] or float("nan")
        cpu = "-" if r["cpu_s"] is None else f"{r['cpu_s'] / r['traces']:.1f}"
        print(f"| {m} | {workers} | {r['wall_s']:.1f} | {r['traces_per_s']:.3f} | {per:.1f} | {cpu} | {_cores(r)} "
              f"| {r['traces_per_s'] / base:.2f}x | {walls} |")
    errors = [(r["mode"], e) for r in results for e in r["errors"]]
    for mode, e in errors:
        print(f"error ({mode}): {e}")
    total = time.perf_counter() - t_start
    print(f"\n(total benchmark time {total:.0f} s)")
    if args.json:
        doc = {"traces": n, "tf": TF, "cpus": os.cpu_count(), "repeat": repeat, "load_start": load0[0],
               "load_end": load1[0], "blas_env": {v: os.environ.get(v) for v in BLAS_VARS},
               "dask_startup_s": startup, "runs": results,
               "speedup": {m: best[m]["traces_per_s"] / base for m, _ in modes}, "total_s": total}
        Path(args.json).write_text(json.dumps(doc, indent=2), encoding="utf-8")
        print(f"wrote {args.json}")
    return 0 if not errors else 1


if __name__ == "__main__":
    raise SystemExit(main())
