"""`tether fuzz`: adversarial command campaigns against the safety layer in the MuJoCo twin."""

from __future__ import annotations

import argparse

from tether.tools.cli import EXIT_FAILED, EXIT_OK, CommandError, emit_json, info


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fuzz", help="attack the safety layer in the twin; exit 1 on any violation",
                       description="Run attacks (random, bang-bang, limits, collision, nan, all) through the "
                                   "safety layer in the MuJoCo twin and count guarantee violations.")
    p.add_argument("--robot", required=True, help="robot name (see `tether robots`), URDF path or robot TOML")
    p.add_argument("--attack", default="all", help="random | bang-bang | limits | collision | nan | all")
    p.add_argument("--ticks", type=int, default=5000, help="control ticks (default 5000)")
    p.add_argument("--rate", type=float, default=500.0, help="control rate in Hz, 250-1000 (default 500)")
    p.add_argument("--physics-dt", type=float, default=0.001, help="physics step in s, 1 ms or finer")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--safety-config", help="SafetyConfig TOML")
    p.add_argument("--stop-every", type=int, default=0, metavar="TICKS",
                   help="also an operator stop every TICKS ticks while the attack drives the arm, categories "
                        "1 and 2 in turn (reset once it has ended, and the attack goes on); default: none")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tether.robots import load
    from tether.runtime.fuzz import ATTACKS, run_campaign
    from tether.safety import SafetyConfig

    if args.attack not in (*ATTACKS, "all"):
        raise CommandError(f"unknown attack '{args.attack}' (choose from {', '.join((*ATTACKS, 'all'))})")
    if args.ticks < 1:
        raise CommandError("--ticks must be >= 1")
    if not 250.0 <= args.rate <= 1000.0:
        raise CommandError(f"--rate {args.rate:g} Hz is outside 250-1000 Hz")
    if args.stop_every < 0:
        raise CommandError("--stop-every must be >= 0 (0: no operator stops)")
    if not 0 < args.physics_dt <= 0.001:
        raise CommandError("--physics-dt must be in (0, 0.001] s")
    steps = round(1.0 / args.rate / args.physics_dt)
    if abs(steps * args.physics_dt - 1.0 / args.rate) > 1e-9:
        raise CommandError(f"--physics-dt {args.physics_dt:g} s does not divide the period {1.0 / args.rate:g} s")
    robot = load(args.robot)
    config = SafetyConfig.from_toml(args.safety_config) if args.safety_config else None
    if not args.json:
        info(f"fuzzing {robot.name} with '{args.attack}' for {args.ticks} ticks at {args.rate:g} Hz ...")
    stops = None
    if args.stop_every:
        ticks = range(args.stop_every, args.ticks, args.stop_every)
        stops = {t: 1 + (n % 2) for n, t in enumerate(ticks)}
    res = run_campaign(robot, args.attack, ticks=args.ticks, rate_hz=args.rate, seed=args.seed,
                       physics_dt=args.physics_dt, config=config, stops_at=stops)
    d = res.as_dict()
    if args.json:
        emit_json(d)
    else:
        print(f"ticks {d['ticks']} ({d['episodes']} episodes), {d['ticks_per_s']:.0f} ticks/s")
        print("violations: " + ", ".join(f"{k} {v}" for k, v in d["violations"].items()))
        for k, v in d["first_violations"].items():
            print(f"  first {k}: {v}")
        print(f"interventions {d['interventions']} ticks; stops {d['stops']} "
              + (f"({', '.join(f'{k} {v}' for k, v in d['stops_by_cause'].items())})" if d["stops"] else ""))
        m = d["smallest_margins"]
        print(f"smallest margins: position {m['position_rad']:.4f} rad, "
              f"velocity {m['velocity_fraction']:.3f} of v_max, "
              f"torque {m['torque_fraction']:.3f} of tau_max, collision {m['collision_distance_m'] * 1e3:.1f} mm")
        print("OK: no violation" if res.total_violations == 0 else "FAILED: the guarantee was violated")
    return EXIT_OK if res.total_violations == 0 else EXIT_FAILED
