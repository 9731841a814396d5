"""``featloc simulate``.
"""

from __future__ import annotations

from featloc.cli.common import parse_delta, parse_floats
from featloc.io.atomic import atomic_write_text, to_json


def cmd_simulate(args) -> int:
    from featloc.io.files import write_trace
    from featloc.io.scenario_toml import load_scenario
    from featloc.simulation.simulate import simulate_trace

    sc = load_scenario(args.scenario)
    tau = args.tau if args.tau is not None else list(sc.simulation.tau)
    if not tau and sc.sequence and len(sc.sequence) > 1:
        raise ValueError(f"{args.scenario}: give --tau or [simulation] tau (impulse times)")
    sim = sc.simulation
    noise = sim.noise if args.noise is None else args.noise
    seed = sim.seed if args.seed is None else args.seed
    trace, truth = simulate_trace(sc, tau, args.delta, t0=args.t0, tf=args.tf, dt=args.dt, noise=noise, seed=seed)
    write_trace(args.out, trace)
    print(f"wrote {args.out}: {trace.n_samples} samples of {trace.n_joints} joints, t = {trace.t0:g} .. "
          f"{trace.tf:g} s, noise sigma = {noise:g} rad")
    if args.truth:
        atomic_write_text(args.truth, to_json(truth.to_dict()))
        print(f"wrote {args.truth}")
    for k, (t, pos) in enumerate(zip(truth.tau, truth.positions, strict=True)):
        print(f"  corner {k + 1}: tau = {t:.4f} s at x = {pos[0] * 1e3:8.3f} mm, z = {pos[1] * 1e3:8.3f} mm")
    return 0


def register_cli(sub) -> None:
    """``featloc simulate``."""
    s = sub.add_parser("simulate", help="simulate a trace with known truth (plastic impacts unless --delta)")
    s.add_argument("scenario")
    s.add_argument("--tau", type=lambda v: parse_floats(v, "--tau"), default=None,
                   help="impulse times, e.g. 0.247,0.329")
    s.add_argument("--delta", type=parse_delta, default=None, help="velocity impulses 'a,b,c;d,e,f' (default: plastic)")
    s.add_argument("--t0", type=float, default=None)
    s.add_argument("--tf", type=float, default=None)
    s.add_argument("--dt", type=float, default=None)
    s.add_argument("--noise", type=float, default=None, help="Gaussian noise sigma on the joint angles, rad")
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--out", required=True, help="trace CSV to write")
    s.add_argument("--truth", default=None, help="truth JSON to write")
    s.set_defaults(func=cmd_simulate)
