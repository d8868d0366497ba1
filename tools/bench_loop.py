"""Control loop in real time and in simulated time, each with logging on and off in the same run.

The ``sine`` policy on the MuJoCo twin (its sweeps keep position, collision and torque constraints
active), every safety constraint on (default SafetyConfig), no violation monitor (a deployment
does not run one). Real time without / with logging, then pairs of simulated-time runs without /
with logging, so that machine load affects both sides alike.

- ``tick_us``: compute of a tick (read .. record), not the wait or the recorder's slack-time sends.
- ``overrun_fraction``: ticks that finished after their deadline / ticks.
- ``realtime_factor``: simulated seconds / wall seconds (real time: ~1, less after skipped periods).
- ``logging_overhead_fraction``: the wall time per simulated tick that logging adds (1 - factor_on /
  factor_off in simulated time, the median over ``--sim-repeats`` pairs of adjacent runs, each
  pair's order alternating; ``..._runs``: each pair's, ``..._of_medians``: from the two medians):
  every cost, the recorder's encoder thread competing for the cores included. ``logging_us_per_tick`` is the
  direct cost in real time: the mean append (in the tick) plus sends (in the slack, where they
  only matter if they make a tick late: compare the overruns).
- ``realtime.machine_baseline``: the same real-time clock (same rate, same PM QoS request) with a
  tick that only spins for the median tick compute of the run without logging, half before and
  half after the run with logging: the overruns and wake-up delays any loop of that duty cycle gets
  from this machine (a shared VM deschedules a vCPU for up to ~10 ms). Tether's overrun fraction
  is judged against the goal; the baseline says how much of it the machine alone accounts for.

Goals (reported, not asserted; for Panda on a 2-core machine): tick p99 <= 300 us
and overruns <= 0.1 % in real time at 1 kHz, simulated >= 20x real time at 500 Hz, logging <= 10 %.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

GOALS = {"tick_p99_us": 300.0, "overrun_fraction": 0.001, "simulated_realtime_factor": 20.0,
         "logging_overhead_fraction": 0.10}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="panda")
    p.add_argument("--rate", type=float, default=1000.0, help="real-time control rate, Hz (default 1000)")
    p.add_argument("--sim-rate", type=float, default=500.0, help="simulated-time control rate, Hz (default 500, "
                                                                 "the rate of the 20x goal)")
    p.add_argument("--seconds", type=float, default=30.0, help="length of each run: wall s in real time, "
                                                               "simulated s in simulated time (default 30)")
    p.add_argument("--policy", default="sine")
    # one pair's ratio moves by +-0.2 with the machine's speed (seconds apart): the median of 9 pairs
    # has about 3/4 the spread of the median of 5 (~30 s of wall time more)
    p.add_argument("--sim-repeats", type=int, default=9, help="pairs of simulated-time runs without and with "
                                                              "logging, adjacent, in alternating order; medians are "
                                                              "reported (default 9)")


def _one(robot: Any, policy: str, rate: float, seconds: float, realtime: bool, logging: bool,
         tmp: Path) -> dict[str, Any]:
    from tether.tools.deploy_cmd import make_loop

    log = tmp / f"bench-{'rt' if realtime else 'sim'}-{int(logging)}.rrd" if logging else None
    loop, _ = make_loop(robot, policy, rate, realtime=realtime, log_path=log, monitor=False)
    t0 = time.perf_counter()
    s = loop.run(duration_s=seconds)
    wall = time.perf_counter() - t0
    return {
        "rate_hz": rate,
        "ticks": s.ticks,
        "tick_us": s.tick_us,
        "stage_us": s.stage_us,
        "overrun_fraction": s.overruns / s.ticks if s.ticks else None,
        "overruns": s.overruns,
        "realtime_factor": s.realtime_factor,
        "wall_s": wall,
        "stops": s.stops,
        "interventions_total": s.interventions["total"],
        "_mean": s.mean_us,
        "cpu_latency": s.cpu_latency,
        "log_bytes": log.stat().st_size if log is not None and log.exists() else None,
    }


class _EmptyLoop(NamedTuple):
    seconds: float
    late_us: np.ndarray  # how long after its release each tick started
    overruns: int
    skipped: int
    cpu_latency: str | None


def _empty_loop(rate_hz: float, seconds: float, busy_s: float) -> _EmptyLoop:
    """:class:`~tether.runtime.loop.RealTimeClock` ticking for ``seconds`` of wall time, each tick
    spinning for ``busy_s`` and doing nothing else."""
    from tether.runtime.loop import RealTimeClock

    clock = RealTimeClock(rate_hz)
    busy_ns, end_ns = int(busy_s * 1e9), int(seconds * 1e9)
    late_ns: list[int] = []
    clock.start()
    try:
        t0, period = clock.t0_ns, clock.period_ns
        while True:
            start = time.perf_counter_ns()
            if start - t0 >= end_ns:
                break
            late_ns.append(start - (t0 + clock.index * period))
            while time.perf_counter_ns() - start < busy_ns:
                pass
            clock.wait()
    finally:
        clock.stop()
    return _EmptyLoop(seconds, np.asarray(late_ns, dtype=float) * 1e-3, clock.overruns, clock.skipped,
                      clock.cpu_latency.status if clock.cpu_latency is not None else None)


def _baseline_summary(parts: list[_EmptyLoop], busy_s: float) -> dict[str, Any]:
    """One summary of one or more empty-loop runs, as if they were one."""
    from tether.runtime.loop import _percentiles_us

    n = sum(len(x.late_us) for x in parts)
    over = sum(x.overruns for x in parts)
    return {
        "seconds": sum(x.seconds for x in parts), "busy_us": busy_s * 1e6, "ticks": n, "overruns": over,
        "overrun_fraction": over / n if n else None, "skipped_periods": sum(x.skipped for x in parts),
        "wake_late_us": _percentiles_us(np.concatenate([x.late_us for x in parts])),
        "cpu_latency": parts[0].cpu_latency,
    }


def machine_baseline(rate_hz: float, seconds: float, busy_s: float) -> dict[str, Any]:
    """A real-time loop on :class:`~tether.runtime.loop.RealTimeClock` whose tick spins for
    ``busy_s`` and does nothing else, for ``seconds`` of wall time: its overruns come from the
    machine (preemption, wake-up latency), not from tether. ``wake_late_us``: how long after its
    release each tick started."""
    return _baseline_summary([_empty_loop(rate_hz, seconds, busy_s)], busy_s)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from tether.robots import load
    from tether.runtime.loop import check_rate

    check_rate(args.rate)
    check_rate(args.sim_rate)
    robot = load(args.robot)
    with tempfile.TemporaryDirectory(prefix="tether-bench-loop-") as d:
        tmp = Path(d)
        rt_off = _one(robot, args.policy, args.rate, args.seconds, True, False, tmp)
        # the machine's own overruns next to the real-time runs, at their duty cycle (the median
        # compute of a tick without logging)
        busy_s = rt_off["tick_us"]["p50"] * 1e-6
        base_a = _empty_loop(args.rate, args.seconds / 2, busy_s)
        rt_on = _one(robot, args.policy, args.rate, args.seconds, True, True, tmp)
        base_b = _empty_loop(args.rate, args.seconds / 2, busy_s)
        # a simulated run takes a few wall seconds: machine noise moves one run by +-10 %, so the
        # runs alternate and the medians are compared
        offs, ons = [], []
        for i in range(max(1, args.sim_repeats)):
            for logging in ((False, True) if i % 2 == 0 else (True, False)):  # a linear drift cancels out
                (ons if logging else offs).append(_one(robot, args.policy, args.sim_rate, args.seconds, False,
                                                       logging, tmp))
    m_on, m_off = rt_on.pop("_mean"), rt_off.pop("_mean")
    for x in offs + ons:
        x.pop("_mean")
    sim_off = sorted(offs, key=lambda x: x["realtime_factor"])[len(offs) // 2]
    sim_on = sorted(ons, key=lambda x: x["realtime_factor"])[len(ons) // 2]
    sim_on["realtime_factor_runs"] = [x["realtime_factor"] for x in ons]
    sim_off["realtime_factor_runs"] = [x["realtime_factor"] for x in offs]
    # each pair's runs are adjacent in time: the median of the pairs' ratios is the same-run figure
    # (the machine's speed drifts by up to 2x within minutes, so the two medians may come from
    # different phases; that ratio is reported too)
    pair_overheads = [1.0 - on["realtime_factor"] / off["realtime_factor"] for on, off in zip(ons, offs, strict=True)]
    throughput = float(np.median(pair_overheads))
    of_medians = 1.0 - sim_on["realtime_factor"] / sim_off["realtime_factor"]
    direct = {"append": m_on.get("record", 0.0), "sends_in_slack": m_on.get("service", 0.0),
              "tick_without_logging": m_off["tick"]}
    baseline = {**_baseline_summary([base_a, base_b], busy_s),
                "halves_overrun_fraction": [x.overruns / len(x.late_us) if len(x.late_us) else None
                                            for x in (base_a, base_b)]}
    realtime = {**rt_on, "without_logging": {k: rt_off[k] for k in ("tick_us", "overrun_fraction",
                                                                       "realtime_factor", "stops")},
                "machine_baseline": baseline}
    simulated = {**sim_on, "without_logging": {k: sim_off[k] for k in ("tick_us", "overrun_fraction",
                                                                         "realtime_factor", "realtime_factor_runs",
                                                                         "stops")}}
    goals = {
        "tick_p99_us": {"goal": f"<= {GOALS['tick_p99_us']:g}", "value": rt_on["tick_us"]["p99"],
                        "met": rt_on["tick_us"]["p99"] <= GOALS["tick_p99_us"]},
        "overrun_fraction": {"goal": f"<= {GOALS['overrun_fraction']:g}", "value": rt_on["overrun_fraction"],
                             "met": rt_on["overrun_fraction"] <= GOALS["overrun_fraction"],
                             # an empty loop of the same duty cycle on the same clock, same run
                             "machine_baseline": baseline["overrun_fraction"]},
        "simulated_realtime_factor": {"goal": f">= {GOALS['simulated_realtime_factor']:g} at {args.sim_rate:g} Hz",
                                      "value": sim_on["realtime_factor"],
                                      "met": sim_on["realtime_factor"] >= GOALS["simulated_realtime_factor"]},
        "logging_overhead_fraction": {"goal": f"<= {GOALS['logging_overhead_fraction']:g}", "value": throughput,
                                      "met": throughput <= GOALS["logging_overhead_fraction"]},
    }
    return {
        "benchmark": "loop", "robot": robot.name, "policy": args.policy, "seconds": args.seconds,
        "realtime": realtime, "simulated": simulated,
        "logging_overhead_fraction": throughput, "logging_overhead_fraction_runs": pair_overheads,
        "logging_overhead_fraction_of_medians": of_medians, "logging_us_per_tick": direct,
        "goals": goals,
    }


def print_human(r: dict[str, Any]) -> None:
    def line(name: str, x: dict[str, Any]) -> str:
        t = x["tick_us"]
        return (f"{name:<26} tick p50 {t['p50']:6.0f} p99 {t['p99']:6.0f} max {t['max']:7.0f} us   "
                f"overruns {x['overrun_fraction'] * 100:6.3f} %   {x['realtime_factor']:.2f}x real time")

    print(f"loop benchmark: {r['robot']}, policy {r['policy']}, {r['seconds']:g} s per run "
          f"(load {r['machine']['load_avg_1m']:.2f} on {r['machine']['cpus']} cpus, {r['machine']['cpu_model']})")
    for key in ("realtime", "simulated"):
        x = r[key]
        print(line(f"{key} {x['rate_hz']:g} Hz, logging", x))
        print(line(f"{key} {x['rate_hz']:g} Hz, no logging", x["without_logging"]))
    b = r["realtime"]["machine_baseline"]
    if b["ticks"]:
        print(f"{'machine baseline (empty tick)':<26} busy {b['busy_us']:6.0f} us per tick, wake-up late p99 "
              f"{b['wake_late_us']['p99']:5.0f} max {b['wake_late_us']['max']:7.0f} us   overruns "
              f"{b['overrun_fraction'] * 100:6.3f} %   (what the machine alone gives a loop of this duty cycle)")
    d = r["logging_us_per_tick"]
    print(f"logging overhead: {r['logging_overhead_fraction'] * 100:.1f} % of the wall time per tick (simulated); "
          f"real time: append {d['append']:.1f} us in the tick + sends {d['sends_in_slack']:.1f} us in the slack "
          f"(tick without logging {d['tick_without_logging']:.0f} us)")
    for k, g in r["goals"].items():
        print(f"  goal {k} {g['goal']}: {g['value']:.4g} {'met' if g['met'] else 'NOT met'}")
