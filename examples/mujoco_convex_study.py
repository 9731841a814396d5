"""What limits featloc's accuracy at convex corners of MuJoCo traces: tip radius, pressing force and speed.

At a convex corner featloc's rigid model has a kink of the tip-centre path and an instantaneous plastic impact.
MuJoCo's sphere instead rolls around the edge (its centre on an arc of radius r, ~ r * angle / speed long) or,
when the pressing cannot supply the centripetal force ``m_n v^2 / r``, leaves the surface and lands later.  This
study varies only what a user of featloc controls and measures, per case, the time and position errors of every
feature against MuJoCo's truth (``featloc.simulation.mujoco``) together with what MuJoCo's tip did at the convex
corner: the roll-over interval (the tip centre in the wedge of the two face normals, where the closest surface
point is the edge), the lift-off (gap > 10 um: start, landing, height), the measured normal force before the
corner, and the rolling criterion ``m_n v^2 / (r F)`` (> 1: the pressing cannot keep the sphere on the edge).

Studies (``--study``):

* ``radius``: the finger3r ledge with ``[robot] tip_radius`` r = 0.5-12 mm.  The scenarios define the *tip-centre*
  path (``examples/make_surfaces.py``) and the surface is that path offset by r, so changing r in the
  scenario changes only the surface (MuJoCo's and featloc's reported points) and the sphere: desired path and
  featloc's times are unchanged.
* ``force``: the Omni ledge re-planned (``make_surfaces.make`` into the output folder, not the shipped files)
  for a planned normal force F = 1 (shipped), 1.5, 2, 2.5, 3 N (the Phantom Omni's specified peak force is
  3.3 N, its continuous force 0.88 N).
* ``speed``: the Omni ledge re-planned at 0.1 m/s instead of 0.15 (F = 1 N).
* ``omni_radius``: the Omni ledge (shipped plan) with r = 8 mm instead of 4.
* ``surfaces``: the Omni bump and hole, shipped (F = 1 N) and re-planned for F = 3 N (does detection converge
  on the bump when the tip stays on the surface?).

Every case is written to ``DIR/cases/<name>.json`` when done and skipped when present (resumable; ``--force``
recomputes); ``DIR/results.json`` collects them and the table is printed.  One MuJoCo case with two fits takes
10-50 s on a shared core (all 16: 6 min).

    python examples/mujoco_convex_study.py [--study radius force speed omni_radius surfaces] [--out DIR] [--force]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import tomllib

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE / "scenarios"))
from _common import scenario_path  # noqa: E402
from mujoco_validation import run_scenario  # noqa: E402

from featloc.io.atomic import atomic_write_text, to_json  # noqa: E402
from featloc.io.scenario_toml import scenario_from_dict  # noqa: E402
from featloc.model.scenario import CONVEX_MODELS  # noqa: E402

GAP = 1e-5  # m: the tip is "off" the surface when its gap exceeds 10 um (as MujocoRun.separated_s)


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    study: str
    kind: str
    robot: str
    tip_radius: float | None = None  # m; None: the scenario's
    force: float | None = None  # N: re-plan the desired path for this normal force (make_surfaces.make)
    speed: float | None = None  # m/s: re-plan for this speed


CASES = (
    *(Case(f"ledge_finger3r_r{r:g}mm", "radius", "ledge", "finger3r", tip_radius=r * 1e-3)
      for r in (0.5, 2.0, 4.0, 8.0, 12.0)),
    Case("ledge_omni_F1N", "force", "ledge", "omni"),
    *(Case(f"ledge_omni_F{f:g}N", "force", "ledge", "omni", force=f) for f in (1.5, 2.0, 2.5, 3.0)),
    Case("ledge_omni_v0.1", "speed", "ledge", "omni", speed=0.1),
    Case("ledge_omni_r8mm", "omni_radius", "ledge", "omni", tip_radius=0.008),
    Case("bump_omni_F1N", "surfaces", "bump", "omni"),
    Case("bump_omni_F3N", "surfaces", "bump", "omni", force=3.0),
    Case("hole_omni_F1N", "surfaces", "hole", "omni"),
    Case("hole_omni_F3N", "surfaces", "hole", "omni", force=3.0),
)
STUDIES = tuple(dict.fromkeys(c.study for c in CASES))


def load_case_scenario(case: Case, out: Path):
    """The scenario of ``case``: the shipped surface scenario, re-planned (force, speed) into ``out/plans`` by
    ``make_surfaces.make`` if asked, and with ``[robot] tip_radius`` replaced if asked."""
    path = scenario_path(case.kind, case.robot)
    if case.force is not None or case.speed is not None:
        import make_surfaces as ms

        rb = {"finger3r": ms.FINGER, "omni": ms.OMNI}[case.robot]
        changes = {k: v for k, v in (("force", case.force), ("speed", case.speed)) if v is not None}
        path = ms.make(case.kind, dataclasses.replace(rb, **changes), out=out / "plans" / case.name)
    with open(path, "rb") as fh:
        doc = tomllib.load(fh)
    if case.tip_radius is not None:
        doc["robot"]["tip_radius"] = case.tip_radius
    return scenario_from_dict(doc, path.parent, source=f"{path} ({case.name})", path=path), doc


def _crossings(t: np.ndarray, s: np.ndarray) -> list[float]:
    """Times at which ``s`` changes sign (linear interpolation)."""
    i = np.flatnonzero(np.sign(s[:-1]) != np.sign(s[1:]))
    return [float(t[j] + s[j] / (s[j] - s[j + 1]) * (t[j + 1] - t[j])) for j in i if s[j] != s[j + 1]]


def convex_corner_analysis(sc, run) -> list[dict]:
    """What MuJoCo's tip does at every convex corner of the run (times relative to the truth tau, ms)."""
    surf, robot = run.surface, sc.robot
    t = run.trace.t
    c = run.tip[:, [0, 2]]
    r = float(robot.tip_radius)
    gap = surf.distance(c) - r
    q_model = robot.measured_to_model(run.trace.q)
    data = robot.create_data()
    out = []
    for k in range(surf.K):
        if not surf.angles[k + 1] < surf.angles[k] - 1e-12:
            continue
        p, t1, t2 = surf.corners[k], surf.tangent(k), surf.tangent(k + 1)
        tau = float(run.truth.tau[k])
        # in the wedge of the two face normals (the closest surface point is the edge): (c-p).t1 > 0 > (c-p).t2
        a = _crossings(t, (c - p) @ t1)
        b = _crossings(t, (c - p) @ t2)
        t_on = min(a, key=lambda x: abs(x - tau)) if a else float("nan")
        t_off = min(b, key=lambda x: abs(x - tau)) if b else float("nan")
        # lift-off at the corner: every sample with gap > GAP from 5 ms before the wedge to 2 ms before the next
        # feature (a bounce at a following concave corner is not this corner's flight), at most 150 ms
        t_end = tau + 0.15 if k + 1 >= surf.K else min(tau + 0.15, float(run.truth.tau[k + 1]) - 0.002)
        win = (t >= t_on - 0.005) & (t <= t_end)
        off = np.flatnonzero(win & (gap > GAP))
        if off.size:
            i1 = off[-1] + 1 if off[-1] + 1 < t.size else off[-1]
            lift = {"lift_ms": (t[off[0]] - tau) * 1e3, "land_ms": (t[i1] - tau) * 1e3,
                    "off_ms": off.size * float(t[1] - t[0]) * 1e3, "max_gap_mm": float(gap[off].max() * 1e3)}
        else:
            lift = {"lift_ms": float("nan"), "land_ms": float("nan"), "off_ms": 0.0,
                    "max_gap_mm": float(max(gap[win].max(), 0.0) * 1e3)}
        # pressing before the corner: mean normal force on the incoming face, 30-5 ms before the edge
        tk_prev = float(run.truth.tau[k - 1]) if k > 0 else float(t[0])
        before = (t >= max(tk_prev + 0.01, t_on - 0.03)) & (t <= t_on - 0.005)
        force = float(run.normal_force[before].mean()) if before.any() else float("nan")
        # speed and effective mass along the corner's bisector normal at the truth time
        j = int(np.clip(np.searchsorted(t, tau), 1, t.size - 2))
        v = (c[j + 1] - c[j - 1]) / (t[j + 1] - t[j - 1])
        n = surf.normal(k) + surf.normal(k + 1)
        n3 = np.array([n[0], 0.0, n[1]]) / np.linalg.norm(n)
        M = pin.crba(robot.model, data, q_model[j])
        M = np.triu(M) + np.triu(M, 1).T
        J = robot.tip_jacobian(q_model[j])[:3]
        m_n = 1.0 / float(n3 @ J @ np.linalg.solve(M, J.T) @ n3)
        speed = float(np.linalg.norm(v))
        turn = float(surf.angles[k] - surf.angles[k + 1])
        # the desired path's depth under MuJoCo's tip on the incoming face (the PD's "pressing"), mm
        mid = np.flatnonzero(before)
        depth = float("nan")
        if mid.size:
            i = mid[mid.size // 2]
            qd = np.asarray(sc.controller.desired.q(t[i]), float)
            pd = robot.tip_position(qd)[[0, 2]]
            depth = float((c[i] - pd) @ surf.normal(k) * 1e3)
        out.append({"k": k + 1, "turn_deg": float(np.degrees(turn)), "speed": speed, "m_n_kg": m_n,
                    "force_N": force, "desired_depth_mm": depth,
                    "roll_criterion": m_n * speed ** 2 / (r * force) if r > 0 and force > 0 else float("inf"),
                    "arc_ms": r * turn / speed * 1e3, "wedge_on_ms": (t_on - tau) * 1e3,
                    "wedge_off_ms": (t_off - tau) * 1e3, **lift})
    return out


def run_study_case(case: Case, out: Path, convex: str = "kink") -> dict:
    start = time.perf_counter()
    sc, _ = load_case_scenario(case, out)
    res = run_scenario(sc, case.kind, case.robot, from_truth=True, keep_run=True, convex=convex)
    run = res.pop("run")
    res.update({"name": case.name, "study": case.study, "tip_radius": float(sc.robot.tip_radius),
                "planned_force": case.force if case.force is not None else
                {"finger3r": 0.3, "omni": 1.0}[case.robot],
                "planned_speed": case.speed if case.speed is not None else {"finger3r": 0.16, "omni": 0.15}[case.robot],
                "convex": convex_corner_analysis(sc, run), "elapsed_s": time.perf_counter() - start})
    return res


def table(results: list[dict]) -> str:
    rows = ["| case | r [mm] | F plan [N] | v [m/s] | feature | τ err [ms] | pos err [mm] | conv | from truth+5ms: "
            "τ err [ms] | pos err [mm] |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for c in results:
        ft = c.get("from_truth", {}).get("features", [])
        for i, f in enumerate(c["features"]):
            g = ft[i] if i < len(ft) else {"tau_err_ms": float("nan"), "pos_err_mm": float("nan")}
            rows.append(f"| {c['name']} | {c['tip_radius'] * 1e3:g} | {c['planned_force']:g} | "
                        f"{c['planned_speed']:g} | {f['k']}: {f['from']}→{f['to']} | {f['tau_err_ms']:+.2f} | "
                        f"{f['pos_err_mm']:.3f} | {'yes' if c['converged'] else 'no'} | {g['tau_err_ms']:+.2f} | "
                        f"{g['pos_err_mm']:.3f} |")
    rows += ["", "| case | corner | v [m/s] | m_n [kg] | F before [N] | desired depth [mm] | m_n v²/(r F) | "
             "r·θ/v [ms] | in wedge [ms] | lift-off / last off [ms] | off [ms] | max gap [mm] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in results:
        for a in c["convex"]:
            lift = "–" if a["off_ms"] == 0 else f"{a['lift_ms']:+.0f} / {a['land_ms']:+.0f}"
            rows.append(f"| {c['name']} | {a['k']} | {a['speed']:.3f} | {a['m_n_kg']:.4f} | {a['force_N']:.2f} | "
                        f"{a['desired_depth_mm']:.2f} | {a['roll_criterion']:.2f} | {a['arc_ms']:.1f} | "
                        f"{a['wedge_on_ms']:+.1f} / {a['wedge_off_ms']:+.1f} | {lift} | {a['off_ms']:.0f} | "
                        f"{a['max_gap_mm']:.3f} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--study", nargs="*", default=list(STUDIES), choices=STUDIES)
    ap.add_argument("--cases", nargs="*", default=None, metavar="NAME", help="subset of case names")
    ap.add_argument("--out", default="mujoco-convex-study")
    ap.add_argument("--force", action="store_true", help="recompute cases already in DIR/cases")
    ap.add_argument("--convex", default="kink", choices=CONVEX_MODELS,
                    help="featloc's convex-corner model (default kink: the paper's, whose bias this study measures)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    results = []
    for case in CASES:
        if case.study not in args.study or (args.cases and case.name not in args.cases):
            continue
        f = out / "cases" / f"{case.name}.json"
        if f.exists() and not args.force:
            res = json.loads(f.read_text(encoding="utf-8"))
        else:
            res = run_study_case(case, out, args.convex)
            atomic_write_text(f, to_json(res))
            print(f"{case.name}: {res['elapsed_s']:.0f} s", flush=True)
        results.append(res)
    print(table(results))
    atomic_write_text(out / "results.json", to_json({"cases": results}))
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
