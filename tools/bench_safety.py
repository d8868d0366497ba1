"""`tether bench safety`: time SafetyLayer.filter on states where its constraints are active.

For each robot, fuzz campaigns (``limits``, ``collision`` and ``bang-bang`` attacks) run in the
twin; every ``filter`` call is timed in place, on consecutive states as in a real control loop,
and the statistics are taken over the ticks where the layer changed the command (its constraints
active: barrier rows, the QP). The same campaigns run again with self-collision off, in the same
process, and once more with a second layer that has safety planes and a TCP speed limit
configured, timed on the same states (``cartesian``: what configuring them costs a tick), and once
more with a second layer without the momentum observer (``observer``: what it costs a tick). Also
reported: the campaigns' throughput in ticks per second (physics and the independent monitor
included).

Baseline in the same run (ratios; this machine's speed swings 1.5-2x within minutes): the same
campaigns once more with :class:`tools.cbf_prototype.DirectCbfQp`, a direct Python CBF-QP over every
pair (the issue's reference), timed on the same states as the layer, alternating which goes first.
``baseline`` gives both medians from that run and their ratio, ``speedup_p50``.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

ATTACKS = ("limits", "collision", "bang-bang")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", action="append", help="robot (repeat; default: every supported robot)")
    p.add_argument("--rate", type=float, default=1000.0, help="control rate in Hz (default 1000)")
    p.add_argument("--ticks", type=int, default=3000, help="ticks per campaign (default 3000)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--no-baseline", action="store_true", help="skip the direct CBF-QP prototype's run")


def _stats(us: np.ndarray) -> dict[str, float]:
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)), "calls": int(len(us))}


def _campaigns(robot: Any, config: Any, args: argparse.Namespace) -> tuple[dict[str, float], list[float]]:
    from tether.runtime.fuzz import run_campaign

    times, tps = [], []
    for attack in ATTACKS:
        res = run_campaign(robot, attack, ticks=args.ticks, rate_hz=args.rate, seed=args.seed, config=config)
        times.append(res.filter_us_samples[res.acted])
        tps.append(res.ticks_per_s)
    return _stats(np.concatenate(times)), tps


def _baseline(robot: Any, config: Any, args: argparse.Namespace) -> dict[str, Any]:
    """The layer and the direct CBF-QP prototype timed on the same states of the same campaigns."""
    from tether.runtime.fuzz import run_campaign

    from .cbf_prototype import DirectCbfQp

    def prototype() -> Any:
        return DirectCbfQp(robot, 1.0 / args.rate, d_min=config.collision_min_distance,
                           d_influence=config.collision_influence_distance).filter

    layer_us, proto_us = [], []
    for attack in ATTACKS:
        res = run_campaign(robot, attack, ticks=args.ticks, rate_hz=args.rate, seed=args.seed, config=config,
                           baseline=prototype)
        layer_us.append(res.filter_us_samples[res.acted])
        proto_us.append(res.baseline_us_samples[res.acted])
    a, b = _stats(np.concatenate(layer_us)), _stats(np.concatenate(proto_us))
    return {"filter_us": a, "prototype_us": b, "speedup_p50": b["p50"] / a["p50"], "speedup_p99": b["p99"] / a["p99"]}


def cartesian_config(robot: Any) -> Any:
    """A table 0.2 m under the home posture's end effector, a wall 0.3 m in front of it, and a TCP
    speed limit of 1 m/s: the Cartesian constraints as a user would configure them."""
    from tether.safety import SafetyConfig, SafetyPlane

    x, _y, z = robot.frame_placement(robot.home)[:3, 3]
    planes = (SafetyPlane(point=(0.0, 0.0, z - 0.2), normal=(0.0, 0.0, 1.0), name="table"),
              SafetyPlane(point=(x + 0.3, 0.0, 0.0), normal=(-1.0, 0.0, 0.0), name="wall"))
    return SafetyConfig(planes=planes, tcp_speed_max=1.0)


def _same_states(robot: Any, args: argparse.Namespace, config: Any, other: Any) -> tuple[dict, dict]:
    """A layer of ``config`` drives the twin through the campaigns; one of ``other`` filters each
    of its states too (alternating which goes first): both timed on the ticks where the first acted."""
    from tether.runtime.fuzz import run_campaign
    from tether.safety import SafetyLayer

    dt = 1.0 / args.rate

    def second() -> Any:
        layer, tick = SafetyLayer(robot, other, dt=dt), [0]

        def f(q: np.ndarray, dq: np.ndarray, cmd: object) -> object:
            tick[0] += 1
            return layer.filter(q, dq, cmd, now=tick[0] * dt)
        return f

    first_us, other_us = [], []
    for attack in ATTACKS:
        res = run_campaign(robot, attack, ticks=args.ticks, rate_hz=args.rate, seed=args.seed, config=config,
                           baseline=second)
        first_us.append(res.filter_us_samples[res.acted])
        other_us.append(res.baseline_us_samples[res.acted])
    return _stats(np.concatenate(first_us)), _stats(np.concatenate(other_us))


def _cartesian_cost(robot: Any, args: argparse.Namespace) -> dict[str, Any]:
    """The layer with and without the Cartesian constraints, timed on the same states of the same
    campaigns (the one with them drives the twin, so that every state is inside both layers' safe
    sets): what configuring them costs a tick."""
    from tether.safety import SafetyConfig

    config = cartesian_config(robot)
    b, a = _same_states(robot, args, config, SafetyConfig())
    return {"filter_us": a, "filter_us_with_cartesian": b, "cost_p50": b["p50"] / a["p50"] - 1.0,
            "constraints": [p.name for p in config.planes] + ["tcp_speed"]}


def _observer_cost(robot: Any, args: argparse.Namespace) -> dict[str, Any]:
    """The layer with its momentum observer (the default) and without it (``observer_bandwidth_hz
    = 0``), timed on the same states of the same campaigns: what the observer costs a tick."""
    from tether.safety import SafetyConfig

    b, a = _same_states(robot, args, SafetyConfig(), SafetyConfig(observer_bandwidth_hz=0.0))
    return {"filter_us_without_observer": a, "filter_us": b, "cost_p50": b["p50"] / a["p50"] - 1.0}


def run(args: argparse.Namespace) -> dict[str, Any]:
    from tether.robots import SUPPORTED, load
    from tether.runtime.fuzz import run_campaign
    from tether.safety import SafetyConfig

    out: dict[str, Any] = {"robots": {}, "rate_hz": args.rate, "ticks_per_campaign": args.ticks}
    all_tps: list[float] = []
    for name in args.robot or list(SUPPORTED):
        robot = load(name)
        run_campaign(robot, "random", ticks=20, rate_hz=args.rate)  # load the compiled kernels
        full, tps = _campaigns(robot, SafetyConfig(), args)
        no_col, _ = _campaigns(robot, SafetyConfig(self_collision=False), args)
        all_tps += tps
        cfg = SafetyConfig()
        rated = cfg.payload_max_kg if cfg.payload_max_kg is not None else (robot.config.payload_kg or 0.0)
        # the declared envelope the barriers planned for in these figures (their price)
        envelope = {"model_mass_error": cfg.model_mass_error, "payload_max_kg": rated,
                    "latency_ticks": cfg.latency_ticks, "sample_and_hold": cfg.sample_and_hold,
                    "q_quantum": cfg.q_quantum, "friction_error": cfg.friction_error}
        out["robots"][name] = {"filter_us": full, "filter_us_without_collision": no_col, "envelope": envelope}
        if not args.no_baseline:
            out["robots"][name]["baseline"] = _baseline(robot, SafetyConfig(), args)
        out["robots"][name]["cartesian"] = _cartesian_cost(robot, args)
        out["robots"][name]["observer"] = _observer_cost(robot, args)
    out["fuzz_ticks_per_s"] = float(np.median(all_tps)) if all_tps else 0.0
    out["goal"] = {"panda": {"filter_us": {"p50": 60.0, "p99": 200.0}}}
    return out


def print_human(result: dict[str, Any]) -> None:
    print(f"SafetyLayer.filter at {result['rate_hz']:.0f} Hz on ticks where it acted (us per call)")
    print(f"{'robot':<18}{'p50':>8}{'p99':>8}{'calls':>8}    without self-collision {'p50':>6}{'p99':>8}")
    for name, r in result["robots"].items():
        a, b = r["filter_us"], r["filter_us_without_collision"]
        print(f"{name:<18}{a['p50']:>8.1f}{a['p99']:>8.1f}{a['calls']:>8}    {'':>22}{b['p50']:>6.1f}{b['p99']:>8.1f}")
    for name, r in result["robots"].items():
        if "baseline" in r:
            b = r["baseline"]
            print(f"{name}: direct CBF-QP prototype on the same states p50 {b['prototype_us']['p50']:.1f} us, "
                  f"layer {b['filter_us']['p50']:.1f} us: {b['speedup_p50']:.1f}x faster")
    for name, r in result["robots"].items():
        c = r["cartesian"]
        print(f"{name}: with safety planes and a TCP speed limit p50 {c['filter_us_with_cartesian']['p50']:.1f} us, "
              f"without {c['filter_us']['p50']:.1f} us on the same states: {100 * c['cost_p50']:+.1f} %")
    for name, r in result["robots"].items():
        o = r["observer"]
        print(f"{name}: with the momentum observer p50 {o['filter_us']['p50']:.1f} us, without "
              f"{o['filter_us_without_observer']['p50']:.1f} us on the same states: {100 * o['cost_p50']:+.1f} %")
    print(f"fuzz campaign throughput: {result['fuzz_ticks_per_s']:.0f} ticks/s (median over campaigns)")
