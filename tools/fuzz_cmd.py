"""`tether fuzz`: adversarial command campaigns against the safety layer in the MuJoCo twin.

``--robot``, ``--rate`` and ``--seed`` take comma-separated lists: one campaign per combination, run one
after another or, with ``--ray``, as Ray tasks (a local instance on 127.0.0.1, or ``--address``'s cluster),
with the same results (a campaign depends on its robot, attack, rate and seed only).
"""

from __future__ import annotations

import argparse
import math
from typing import TYPE_CHECKING

from tether.tools.cli import EXIT_FAILED, EXIT_OK, CommandError, emit_json, info
from tether.tools.cluster import add_ray_arguments, ray_arguments

if TYPE_CHECKING:
    from tether.policies.tasks import DomainRandomization
    from tether.robots import Robot
    from tether.runtime.fuzz import Mismatch


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fuzz", help="attack the safety layer in the twin; exit 1 on any violation",
                       description="Run attacks (random, bang-bang, limits, collision, nan, plane, tcp-whip, sweep, "
                                   "all) through the safety layer in the MuJoCo twin and count guarantee violations "
                                   "(joint limits, self-collision, and the safety planes and TCP speed limit of "
                                   "--safety-config, checked in MuJoCo's own state).")
    p.add_argument("--robot", required=True, help="robot name (see `tether robots`), URDF path or robot TOML; a "
                                                  "comma-separated list runs a campaign on each")
    p.add_argument("--attack", default="all",
                   help="random | bang-bang | limits | collision | nan | plane | tcp-whip | sweep | all (default all)")
    p.add_argument("--ticks", type=int, default=5000, help="control ticks (default 5000)")
    p.add_argument("--rate", default="500", help="control rate in Hz, 250-1000 (default 500); a comma-separated "
                                                 "list runs a campaign at each")
    p.add_argument("--physics-dt", type=float, default=0.001, help="physics step in s, 1 ms or finer")
    p.add_argument("--seed", default="0", help="seed (default 0); a comma-separated list runs a campaign with each")
    p.add_argument("--safety-config", help="SafetyConfig TOML")
    p.add_argument("--stop-every", type=int, default=0, metavar="TICKS",
                   help="also an operator stop every TICKS ticks while the attack drives the arm, categories "
                        "1 and 2 in turn (reset once it has ended, and the attack goes on); default: none")
    p.add_argument("--mismatch", metavar="SPEC", default="off",
                   help="run each episode on a twin that differs from the layer's model, drawn per episode: "
                        "off (default) | default (the declared robustness envelope: mass and inertia x0.75-1.25, "
                        "a payload up to the robot's rated one, 0-1 tick of command latency, friction and damping "
                        "x0.5-2, position/velocity noise and quantisation steps of an MIT reply) | "
                        "[default,]KEY=LO:HI|KEY=VALUE,... with KEY one of " + ", ".join(MISMATCH_KEYS)
                        + ". Each key is at one end of its range in half the episodes. The layer keeps the "
                          "nominal model (plus a payload it declares: [safety] payload_kg) and plans for the "
                          "envelope its [safety] table declares (model_mass_error, payload_max_kg, latency_ticks, "
                          "q/dq noise and quantum, friction_error); the monitor checks the twin's own state. Outside "
                          "the declared envelope the guarantee is not claimed (violations are counted, not "
                          "excused); where the model error its momentum observer estimates leaves the envelope, "
                          "the layer stops (cause model_mismatch, naming the joint and the size)")
    p.add_argument("--log", metavar="PATH.rrd", help="record the campaign to a Rerun recording (fuzz layout: "
                                                     "each episode's attack and every stop as events; one campaign)")
    add_ray_arguments(p, "campaigns")
    p.add_argument("--json", action="store_true", help="print one JSON object (several campaigns: "
                                                       "{\"campaigns\": [...], \"total_violations\": N})")
    p.set_defaults(func=run)


#: the twin's perturbations --mismatch can draw (tether.runtime.mujoco_backend.Perturbations' fields)
MISMATCH_KEYS = ("mass_scale", "payload_kg", "friction_scale", "extra_friction_nm", "damping_scale", "q_noise_std",
                 "dq_noise_std", "tau_noise_std", "latency_ticks", "q_quantum", "dq_quantum")


def mismatch_ranges(spec: str, robot: Robot) -> DomainRandomization | None:
    """``--mismatch SPEC`` on ``robot`` as per-episode ranges (None: off), or CommandError."""
    from tether.policies.tasks import DomainRandomization, TaskError

    spec = str(spec).strip()
    if spec == "off":
        return None
    rated = robot.config.payload_kg or 0.0
    default = DomainRandomization(mass_scale=(0.75, 1.25), payload_kg=(0.0, rated), friction_scale=(0.5, 2.0),
                                  extra_friction_nm=(0.0, 0.05), damping_scale=(0.5, 2.0), latency_ticks=(0, 1),
                                  q_noise_std=(0.0, 1e-4), dq_noise_std=(0.0, 5e-3), q_quantum=(0.0, 4e-4),
                                  dq_quantum=(0.0, 5e-3))
    first = spec.split(",")[0].strip()
    if "=" not in first and first not in ("default", "off"):
        raise CommandError(f"--mismatch: unknown preset {first!r}; choose off, default or KEY=LO:HI,...")
    try:
        return DomainRandomization.parse(spec, presets={"default": default, "off": DomainRandomization()})
    except TaskError as exc:
        raise CommandError(f"--mismatch: {str(exc).replace('randomization ', '')}") from None


def _mismatch(spec: str, robot: Robot) -> Mismatch | None:
    from tether.runtime.fuzz import Mismatch

    ranges = mismatch_ranges(spec, robot)
    if ranges is None:
        return None
    nominal = type(ranges)().to_dict()
    used = {k: v for k, v in ranges.to_dict().items() if v != nominal[k]}
    return Mismatch(lambda rng: ranges.sample(rng, ends=0.5), used)


def _list(value: str, flag: str, parse: type) -> list:
    try:
        items = [parse(x) for x in str(value).split(",")]
    except ValueError:
        what = {int: "an integer", float: "a number"}.get(parse, "a value")
        raise CommandError(f"{flag} {value!r}: expected {what} or a comma-separated list of them") from None
    return list(dict.fromkeys(items))


def campaign(cell: dict) -> dict:
    """One campaign of ``tether fuzz`` (a Ray task with --ray): its result as ``FuzzResult.as_dict()``."""
    from tether.robots import load
    from tether.runtime.fuzz import run_campaign
    from tether.safety import SafetyConfig

    config = SafetyConfig.from_toml(cell["safety_config"]) if cell["safety_config"] else None
    robot = load(cell["robot"])
    rec = on_tick = None
    if cell.get("log"):  # a recording of the campaign (fuzz layout)
        from tether.runtime.fuzz_recording import fuzz_recorder
        from tether.safety import SafetyLayer

        cfg = config or SafetyConfig()
        names = SafetyLayer(robot, cfg, dt=1.0 / cell["rate"]).constraint_names  # the campaign's layers' names
        try:
            rec, on_tick = fuzz_recorder(robot, cell["log"], rate_hz=cell["rate"], attack=cell["attack"],
                                         seed=cell["seed"], constraint_names=names, collision_distances={
                                             "collision_influence_distance_m": cfg.collision_influence_distance,
                                             "collision_min_distance_m": cfg.collision_min_distance})
        except (OSError, RuntimeError, ValueError) as exc:
            raise CommandError(str(exc)) from None
    try:
        res = run_campaign(robot, cell["attack"], ticks=cell["ticks"], rate_hz=cell["rate"], seed=cell["seed"],
                           physics_dt=cell["physics_dt"], config=config, stops_at=cell["stops"], on_tick=on_tick,
                           mismatch=_mismatch(cell.get("mismatch", "off"), robot))
    finally:
        if rec is not None:
            rec.close()
    d = res.as_dict()
    if rec is not None:
        d["log"], d["log_bytes_per_tick"] = cell["log"], rec.log_bytes_per_tick
    return d


def run(args: argparse.Namespace) -> int:
    from tether.robots import load
    from tether.runtime.fuzz import ATTACKS
    from tether.safety import SafetyConfig

    robots = _list(args.robot, "--robot", str)
    rates = _list(args.rate, "--rate", float)
    seeds = _list(args.seed, "--seed", int)
    if args.attack not in (*ATTACKS, "all"):
        raise CommandError(f"unknown attack '{args.attack}' (choose from {', '.join((*ATTACKS, 'all'))})")
    if args.ticks < 1:
        raise CommandError("--ticks must be >= 1")
    for rate in rates:
        if not 250.0 <= rate <= 1000.0:
            raise CommandError(f"--rate {rate:g} Hz is outside 250-1000 Hz")
    if args.stop_every < 0:
        raise CommandError("--stop-every must be >= 0 (0: no operator stops)")
    if not 0 < args.physics_dt <= 0.001:
        raise CommandError("--physics-dt must be in (0, 0.001] s")
    for rate in rates:
        steps = round(1.0 / rate / args.physics_dt)
        if abs(steps * args.physics_dt - 1.0 / rate) > 1e-9:
            raise CommandError(f"--physics-dt {args.physics_dt:g} s does not divide the period {1.0 / rate:g} s")
    address = ray_arguments(args)
    log_path = None
    if args.log:
        if args.ray or len(robots) * len(rates) * len(seeds) > 1:
            raise CommandError("--log records one campaign: one robot, rate and seed, without --ray")
        from tether.tools.deploy_cmd import check_log_path

        log_path = str(check_log_path(args.log))
    for name in robots:
        mismatch_ranges(args.mismatch, load(name))  # an unknown robot or a bad spec: exit 2 before any campaign
    if args.safety_config:
        SafetyConfig.from_toml(args.safety_config)
    stops = None
    if args.stop_every:
        ticks = range(args.stop_every, args.ticks, args.stop_every)
        stops = {t: 1 + (n % 2) for n, t in enumerate(ticks)}
    cells = [{"robot": robot, "attack": args.attack, "ticks": args.ticks, "rate": rate, "seed": seed,
              "physics_dt": args.physics_dt, "safety_config": args.safety_config, "stops": stops, "log": log_path,
              "mismatch": args.mismatch}
             for robot in robots for rate in rates for seed in seeds]
    if not args.json:
        info(f"fuzzing {', '.join(robots)} with '{args.attack}' for {args.ticks} ticks at "
             f"{', '.join(f'{r:g}' for r in rates)} Hz" + (f" ({len(cells)} campaigns on Ray)" if args.ray else "")
             + " ...")
    if args.ray:
        from tether.tools.cluster import ray_map

        results = ray_map(campaign, cells, address=address, workers=args.workers,
                          what="tether fuzz --ray")
    else:
        results = [campaign(cell) for cell in cells]
    total = sum(sum(d["violations"].values()) for d in results)
    if args.json:
        emit_json(results[0] if len(results) == 1 else {"campaigns": results, "total_violations": total})
    else:
        for d in results:
            if len(results) > 1:
                print(f"== {d['robot']} at {d['rate_hz']:g} Hz, seed {d['seed']}")
            _print_campaign(d)
        print("OK: no violation" if total == 0 else "FAILED: the guarantee was violated")
        if log_path is not None:
            print(f"recording: {log_path}\n  open it: tether inspect {log_path} --web   (or --open)")
    return EXIT_OK if total == 0 else EXIT_FAILED


def _print_campaign(d: dict) -> None:
    print(f"ticks {d['ticks']} ({d['episodes']} episodes), {d['ticks_per_s']:.0f} ticks/s")
    print("violations: " + ", ".join(f"{k} {v}" for k, v in d["violations"].items()))
    for k, v in d["first_violations"].items():
        print(f"  first {k}: {v}")
    if d.get("mismatch"):
        print("twin mismatch per episode: " + ", ".join(f"{k} {lo:g}..{hi:g}" for k, (lo, hi) in d["mismatch"].items()))
    bad = {a: {k: v for k, v in c.items() if v} for a, c in d.get("violations_by_attack", {}).items()}
    for a, c in bad.items():
        if c:
            print(f"  under {a}: " + ", ".join(f"{k} {v}" for k, v in c.items()))
    print(f"interventions {d['interventions']} ticks; stops {d['stops']} "
          + (f"({', '.join(f'{k} {v}' for k, v in d['stops_by_cause'].items())})" if d["stops"] else ""))
    m = d["smallest_margins"]
    print(f"smallest margins: position {m['position_rad']:.4f} rad, "
          f"velocity {m['velocity_fraction']:.3f} of v_max, "
          f"torque {m['torque_fraction']:.3f} of tau_max, collision {m['collision_distance_m'] * 1e3:.1f} mm"
          + (f", plane {m['plane_distance_m'] * 1e3:.1f} mm"
             if m.get("plane_distance_m") not in (None, math.inf) else "")
          + (f", TCP speed {m['tcp_speed_fraction']:.3f} under its limit"
             if m.get("tcp_speed_fraction") not in (None, math.inf) else ""))
