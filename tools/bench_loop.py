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

- ``floor``: the work any implementation of the tick must do, measured in the same run on the
  states of a simulated run of the same configuration: the physics substeps of one period
  (``mj_step``), the Pinocchio terms the layer needs (M^-1, the bias forces h(q, dq), the hull
  distances of the checked pairs), the policy's forward pass and, on ticks where a constraint was
  active, one dense QP of the layer's size (daqp through tether.safety.qp: the box and one row per
  joint). ``tick_over_floor``: tick p50 / floor p50 and tick p99 / floor p99 (each run with logging);
  ``control_over_floor``: the same for the control part alone.
- ``control_us`` / ``bookkeeping_us``: each tick split into its control part (read -> policy ->
  safety -> write) and its bookkeeping (monitor, record, and the slack's sends and progress).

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
         "logging_overhead_fraction": 0.10, "tick_over_floor_p50": 1.5, "tick_over_floor_p99": 2.5}
#: simulated ticks whose states the floor is measured on
FLOOR_TICKS = 2000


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
    # the bench counts overruns: a sustained run of them must not end the measured run
    loop, _ = make_loop(robot, policy, rate, realtime=realtime, log_path=log, monitor=False, overrun_guard=None)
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
        "control_us": s.control_us,
        "bookkeeping_us": s.bookkeeping_us,
    }


def floor(robot: Any, policy_spec: str, rate_hz: float, ticks: int = FLOOR_TICKS) -> dict[str, Any]:
    """The floor's parts (see the module doc), each timed on the states of ``ticks`` simulated ticks
    of the configuration; per-tick sums give the floor's p50/p99 (us)."""
    import mujoco
    import pinocchio as pin

    from tether.runtime.loop import _percentiles_us
    from tether.runtime.policy import Observation
    from tether.runtime.tick import ControlTick
    from tether.safety import qp
    from tether.tools.deploy_cmd import make_loop

    loop, _ = make_loop(robot, policy_spec, rate_hz, monitor=False, overrun_guard=None)
    backend, layer = loop.backend, loop.layer
    backend.start()
    tick = ControlTick(backend, loop.policy, layer)
    states = []
    for k in range(ticks):
        cmd = tick.run(k, k / rate_hz)
        st = tick.state
        states.append((st.q.copy(), st.dq.copy(), st.tau_measured.copy(), cmd.tau.copy(), bool(cmd.report.active)))
    backend.stop()
    pc = time.perf_counter_ns
    nv, n = robot.nv, len(states)
    parts = {p: np.zeros(n) for p in ("physics", "pinocchio", "policy", "qp")}
    # physics: one period of substeps from each visited state with its torque, on a fresh twin
    twin = robot.twin(timestep=backend.physics_dt)
    m, d = twin.model, twin.data
    model, data = robot.model, robot.model.createData()
    col = robot.collision
    policy = loop.policy
    policy.reset()
    sense = np.zeros(2 * nv, dtype=np.int32)
    for i, (q, dq, tau_m, tau, active) in enumerate(states):
        twin.set_state(q, dq)
        d.ctrl[:] = tau
        t0 = pc()
        mujoco.mj_step(m, d, nstep=backend.substeps)
        t1 = pc()
        minv = pin.computeMinverse(model, data, q)
        h = pin.nonLinearEffects(model, data, q, dq)
        if col.pairs:
            col.compute(q)
        t2 = pc()
        policy.act(Observation(q, dq, tau_m, i / rate_hz, i, robot))
        t3 = pc()
        parts["physics"][i] = (t1 - t0) * 1e-3
        parts["pinocchio"][i] = (t2 - t1) * 1e-3
        parts["policy"][i] = (t3 - t2) * 1e-3
        if active:  # one QP: the command's minimal change under the box and one row per joint
            minv = np.ascontiguousarray(np.triu(minv) + np.triu(minv, 1).T)
            H = np.ascontiguousarray(np.linalg.inv(minv))
            qdd = minv @ (tau - h)
            bu = np.concatenate([layer.tau_max, qdd - 0.1 * np.abs(qdd) - 1e-3])  # every row binds a little
            bl = np.concatenate([-layer.tau_max, qdd - 10.0 * np.abs(qdd) - 10.0])
            f = -(H @ tau)
            t4 = pc()
            qp.solve(H, f, minv, bu, bl, sense)
            parts["qp"][i] = (pc() - t4) * 1e-3
    total = sum(parts.values())
    return {"ticks": n, "active_fraction": float(np.mean([s[4] for s in states])),
            "floor_us": _percentiles_us(total), "parts_us": {k: _percentiles_us(v) for k, v in parts.items()}}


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
    # the floor on the same machine, right after the runs, at each run's rate
    floors = {"realtime": floor(robot, args.policy, args.rate)}
    floors["simulated"] = floor(robot, args.policy, args.sim_rate) if args.sim_rate != args.rate else floors["realtime"]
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
    for key, x in (("realtime", realtime), ("simulated", simulated)):
        f = floors[key]["floor_us"]
        x["floor"] = floors[key]
        x["tick_over_floor"] = {"p50": x["tick_us"]["p50"] / f["p50"], "p99": x["tick_us"]["p99"] / f["p99"]}
        x["control_over_floor"] = {"p50": x["control_us"]["p50"] / f["p50"], "p99": x["control_us"]["p99"] / f["p99"]}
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
    for p in ("p50", "p99"):
        v = simulated["tick_over_floor"][p]
        goals[f"tick_over_floor_{p}"] = {"goal": f"<= {GOALS['tick_over_floor_' + p]:g} (simulated, logging)",
                                         "value": v, "met": v <= GOALS["tick_over_floor_" + p],
                                         "realtime": realtime["tick_over_floor"][p]}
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
    for key in ("realtime", "simulated"):
        x = r[key]
        f = x["floor"]["floor_us"]
        print(f"{key}: control part p50 {x['control_us']['p50']:.0f} p99 {x['control_us']['p99']:.0f} us, bookkeeping "
              f"p50 {x['bookkeeping_us']['p50']:.0f} p99 {x['bookkeeping_us']['p99']:.0f} us; floor p50 {f['p50']:.0f} "
              f"p99 {f['p99']:.0f} us; tick over floor p50 {x['tick_over_floor']['p50']:.2f}x "
              f"p99 {x['tick_over_floor']['p99']:.2f}x")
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
