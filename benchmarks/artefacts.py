"""Recorded-trace artefacts on the model-mismatch benchmark: featloc on the same MuJoCo traces as recorders hand
them over.

    python benchmarks/artefacts.py [--traces DIR] [--kinds none timestamps ...] [--workers 2] [--out DIR]

Each kind writes a copy of every trace folder of ``--traces`` (what a user brings: ``robot.urdf``, ``qd.csv``,
``scenario.toml``, with MuJoCo's ``truth.json``) with ``trace.csv`` changed as a recorder would change it, into
``OUT/<kind>/``, and runs ``accuracy.py``'s pipeline and geometric stage on it, with and without the sequence (the
same ``run_task``, scoring and timeouts).  The kinds:

- ``none``: the trace as generated;
- ``timestamps``: each time stamp off by U(-0.3, 0.3) sample steps (a driver stamping late or early), the angles
  as they were;
- ``nonuniform``: the angles sampled at those jittered instants (linear interpolation of the trace) and stamped
  with them;
- ``quant12`` / ``quant14``: the angles rounded to 2π/4096 (12-bit encoders, 1.5 mrad) or 2π/16384 (0.38 mrad);
- ``drop5``: 5 % of the samples lost at random (first and last kept);
- ``rate200``: every fifth sample of a 1 kHz trace and every second of a 500 Hz one (200 and 250 Hz);
- ``rate100``: every tenth sample of a 1 kHz trace and every fifth of a 500 Hz one (100 Hz);
- ``offset``: every joint's encoder zero off by +0.5° (``trace.csv`` and ``qd.csv``, since the controller tracks
  the command through the same encoders): forward kinematics of the measured angles is then not the tip's path;
- ``command_early``: ``trace.csv`` as it was, but ``qd.csv``'s times 5 ms early (the commanded path logged on
  another clock, or stamped when sent rather than when applied): only the model fit reads it;
- ``mirror``: the traces of the planar robots (links along -z at zero, joints about y, inertias symmetric about
  their axes: the generated arms and the 3R finger; checked on each URDF) mirrored in x: ``q -> -q`` in
  ``trace.csv`` and ``qd.csv``, the mode angles negated in ``scenario.toml``, the true corners mirrored.  That is
  exactly MuJoCo's mirrored world, the tip travelling towards -x, so every estimate should be the original one
  (positions mirrored): the script counts the runs whose sequence, time errors (to 0.01 ms) and position errors
  (to 0.01 mm) are the unchanged trace's.

Prints, per kind, the pipeline and the geometric stage on ledges, bumps and holes at σ ≤ 0.005 and at σ ≥ 0.02
(|τ error| and position error, median / p95, features pooled), detection with no sequence (the right sequence),
and the runs that failed (an error or a timeout).  Per-run results go to ``OUT/artefacts.json``.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: one BLAS thread per worker process

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import xml.etree.ElementTree as ET  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.append(str(HERE.parent))  # benchmarks.accuracy; featloc itself comes from the environment

KINDS = ("none", "timestamps", "nonuniform", "quant12", "quant14", "drop5", "rate200", "rate100", "mirror",
         "command_early", "offset")
OFFSET = math.radians(0.5)  # rad: an encoder's zero off by half a degree
DECIMATION = {"rate200": (5, 2), "rate100": (10, 5)}  # every k-th sample of a 1 kHz and of a 500 Hz trace
COMMAND_EARLY = 0.005  # s: the commanded path's clock ahead of the measured one
JITTER = 0.3  # sample steps, either way
DROP = 0.05  # share of samples lost


def _read_csv(path: Path) -> tuple[str, np.ndarray]:
    lines = path.read_text().splitlines()
    return lines[0], np.array([[float(x) for x in line.split(",")] for line in lines[1:] if line.strip()])


def _write_csv(path: Path, header: str, rows: np.ndarray) -> None:
    path.write_text(header + "\n" + "\n".join(",".join(repr(float(x)) for x in row) for row in rows) + "\n")


def recorded(t: np.ndarray, q: np.ndarray, kind: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The samples ``(t, q)`` as the recorder of ``kind`` hands them over (``mirror`` aside)."""
    dt = float(np.median(np.diff(t)))
    if kind == "timestamps":
        return t + rng.uniform(-JITTER, JITTER, t.size) * dt, q
    if kind == "nonuniform":
        ti = t + rng.uniform(-JITTER, JITTER, t.size) * dt
        ti[0], ti[-1] = t[0], t[-1]
        return ti, np.column_stack([np.interp(ti, t, q[:, j]) for j in range(q.shape[1])])
    if kind.startswith("quant"):
        step = 2.0 * math.pi / 2 ** int(kind[len("quant"):])
        return t, np.round(q / step) * step
    if kind == "drop5":
        keep = rng.random(t.size) >= DROP
        keep[0] = keep[-1] = True
        return t[keep], q[keep]
    if kind in DECIMATION:
        k = DECIMATION[kind][0 if dt < 1.5e-3 else 1]
        return t[::k], q[::k]
    if kind == "none":
        return t, q
    raise ValueError(f"unknown kind {kind!r}")


def mirror_symmetric(urdf: Path) -> bool:
    """Whether the robot is its own mirror image in x with ``q -> -q``: every joint revolute about y (or fixed),
    every joint and inertial origin on the z axis with no rotation, no ixy/ixz/iyz products."""
    root = ET.parse(urdf).getroot()

    def on_z(el) -> bool:
        o = el.find("origin")
        if o is None:
            return True
        xyz = [float(v) for v in o.get("xyz", "0 0 0").split()]
        rpy = [float(v) for v in o.get("rpy", "0 0 0").split()]
        return xyz[0] == 0.0 and xyz[1] == 0.0 and not any(rpy)

    for j in root.iter("joint"):
        axis = [float(v) for v in (j.find("axis").get("xyz") if j.find("axis") is not None else "1 0 0").split()]
        if j.get("type") != "fixed" and (j.get("type") != "revolute" or axis[0] != 0.0 or axis[2] != 0.0):
            return False
        if not on_z(j):
            return False
    for inertial in root.iter("inertial"):
        inertia = inertial.find("inertia")
        if not on_z(inertial) or any(float(inertia.get(k, "0")) != 0.0 for k in ("ixy", "ixz", "iyz")):
            return False
    return True


def _rewrite(src: Path, dst: Path, name: str, change) -> None:
    """``src / name`` (a CSV of times and angles) into ``dst / name`` with ``(t, q) -> change(t, q)``."""
    header, rows = _read_csv(src / name)
    _write_csv(dst / name, header, np.column_stack(change(rows[:, 0], rows[:, 1:])))


def write_kind(src: Path, dst: Path, kind: str, index: int) -> bool:
    """The folder ``src`` as the recorder ``kind`` hands it over, into ``dst``; False when ``kind`` does not apply
    (a mirror of a robot that is not its own mirror image)."""
    if kind == "mirror" and not mirror_symmetric(src / "robot.urdf"):
        return False
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("robot.urdf", "qd.csv", "scenario.toml", "truth.json"):
        shutil.copy(src / name, dst / name)
    if kind == "command_early":
        shutil.copy(src / "trace.csv", dst / "trace.csv")
        _rewrite(src, dst, "qd.csv", lambda t, q: (t - COMMAND_EARLY, q))
        return True
    if kind == "offset":
        for name in ("trace.csv", "qd.csv"):  # the controller tracks the command through the same encoders
            _rewrite(src, dst, name, lambda t, q: (t, q + OFFSET))
        return True
    if kind == "mirror":
        for name in ("trace.csv", "qd.csv"):
            _rewrite(src, dst, name, lambda t, q: (t, -q))
        text = (src / "scenario.toml").read_text()
        (dst / "scenario.toml").write_text(
            re.sub(r"^(angle_deg\s*=\s*)(\S+)", lambda m: f"{m.group(1)}{-float(m.group(2)):g}", text, flags=re.M))
        truth = json.loads((src / "truth.json").read_text())
        for key in ("positions", "tip_at_tau"):
            truth[key] = [[-p[0], *p[1:]] for p in truth[key]]
        truth["angles_deg"] = [-a for a in truth["angles_deg"]]
        (dst / "truth.json").write_text(json.dumps(truth))
        return True
    header, rows = _read_csv(src / "trace.csv")
    t, q = recorded(rows[:, 0], rows[:, 1:], kind, np.random.default_rng([index, KINDS.index(kind)]))
    _write_csv(dst / "trace.csv", header, np.column_stack((t, q)))
    return True


def _same(a: dict, b: dict) -> bool:
    """Two runs of one trace with the same outcome: sequence, time errors (0.01 ms), position errors (0.01 mm)."""
    if ("error" in a) != ("error" in b) or a.get("sequence") != b.get("sequence"):
        return False
    for key, tol in (("tau_err_ms", 0.01), ("pos_err_mm", 0.01), ("det_tau_err_ms", 0.01)):
        x, y = np.asarray(a.get(key, []), float), np.asarray(b.get(key, []), float)
        if x.shape != y.shape or not np.allclose(np.nan_to_num(x, nan=1e9), np.nan_to_num(y, nan=1e9), atol=tol):
            return False
    return True


def summary(results: list[dict], kinds: list[str]) -> str:
    """Markdown: per kind and method, the two target rows and detection."""
    rows = ["| kind | method | ledges, bumps, holes σ ≤ 0.005: τ med / p95 [ms], pos med / p95 [mm] | … σ ≥ 0.02 | "
            "detection, no sequence | failed runs | same as unchanged |", "|---|---|---|---|---|---|---|"]
    base = {(r["id"], r["method"], r["with_sequence"]): r for r in results if r["kind"] == "none"}
    for kind in kinds:
        for method in ("pipeline", "geometric"):
            sel = [r for r in results if r["kind"] == kind and r["method"] == method]
            cells = []
            for pred in (lambda r: r["noise_rad"] <= 0.005, lambda r: r["noise_rad"] >= 0.02):
                ok = [r for r in sel if r["with_sequence"] and r.get("matched") and r["surface"] != "friction"
                      and pred(r)]
                tau = np.abs(np.concatenate([r["tau_err_ms"] for r in ok])) if ok else np.zeros(0)
                pos = np.concatenate([r["pos_err_mm"] for r in ok]) if ok else np.zeros(0)
                fin = np.isfinite(tau) & np.isfinite(pos)
                tau, pos = tau[fin], pos[fin]
                cells.append(f"{np.median(tau):.2f} / {np.percentile(tau, 95):.1f}, {np.median(pos):.2f} / "
                             f"{np.percentile(pos, 95):.2f}"
                             f" ({tau.size})" if tau.size else "–")
            det = [r for r in sel if not r["with_sequence"]]
            right = sum(1 for r in det if r.get("count_ok") and r.get("types_ok"))
            failed = sum(1 for r in sel if "error" in r)
            same = [_same(r, base[(r["id"], r["method"], r["with_sequence"])]) for r in sel
                    if (r["id"], r["method"], r["with_sequence"]) in base]
            rows.append(f"| {kind} | {method} | {cells[0]} | {cells[1]} | {right}/{len(det)} | {failed} | "
                        f"{sum(same)}/{len(same)} |")
    return "\n".join(rows)


def main(argv=None) -> None:
    from benchmarks.accuracy import DEFAULT_TRACES, run_all

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--traces", type=Path, default=DEFAULT_TRACES, help="directory of trace folders (generated)")
    ap.add_argument("--kinds", nargs="*", default=list(KINDS), choices=KINDS)
    ap.add_argument("--out", type=Path, default=None, help="where the changed folders go (default: TRACES_artefacts)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=300.0, help="s per trace and method")
    ap.add_argument("--tables-from", type=Path, default=None, help="only print the table of this artefacts.json")
    args = ap.parse_args(argv)
    if args.tables_from:
        doc = json.loads(args.tables_from.read_text())
        print(summary(doc["results"], doc["kinds"]))
        return
    kinds = list(dict.fromkeys(["none", *args.kinds]))  # the unchanged traces are the reference
    out = args.out or args.traces.with_name(args.traces.name + "_artefacts")
    folders = sorted(p for p in args.traces.glob("mm*") if (p / "truth.json").exists())
    if not folders:
        raise SystemExit(f"no trace folders in {args.traces} (python -m benchmarks.mismatch.generate --out ...)")
    results: list[dict] = []
    start = time.perf_counter()
    for kind in kinds:
        dirs = [out / kind / f.name for i, f in enumerate(folders) if write_kind(f, out / kind / f.name, kind, i)]
        tasks = [(str(d), m, s) for d in dirs for m in ("pipeline", "geometric") for s in (True, False)]
        t0 = time.perf_counter()
        recs = run_all(tasks, args.workers, args.timeout, lambda rec: None)
        for rec in recs:
            rec["kind"] = kind
        results += recs
        print(f"{kind}: {len(dirs)} traces, {len(tasks)} runs in {time.perf_counter() - t0:.0f} s", flush=True)
    path = out / "artefacts.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"traces": str(args.traces), "kinds": kinds, "results": results}))
    tmp.replace(path)
    print(f"\n{summary(results, kinds)}\n\n({len(results)} runs in {time.perf_counter() - start:.0f} s; {path})")


if __name__ == "__main__":
    main()
