"""CAN cycle of HIL: Panda's 7 motors (shipped map: two CAN FD buses) at 500 Hz and 1 kHz, the simulated
actuators in their own process (what `tether hil` runs) and, as the baseline, in this one.

The real control loop (policy ``hold``, SafetyLayer, RealTimeClock, no recorder) drives the HIL
simulated actuators through the CanBackend for ``--seconds`` at each rate, twice:

- ``two_process`` (the goals' figures): `tether can-sim` as a child process, over python-can's
  ``udp_multicast`` kept on this host (TTL 0, a multicast group per bus for this run).
- ``in_process``: the simulator's threads in this process on the ``virtual`` bus (one GIL for both).

Reported per rate and mode:

- ``cycle_us``: first command sent -> last reply received (bus timestamps), over the ticks that got
  every reply: p50 / p99.
- ``missed_reply_fraction``: replies not in by the deadline (0.6 of the period after the tick
  started) / replies expected; ``late_reply_fraction``: of those, the ones that came before the next tick.
- ``overrun_fraction``: ticks that finished after their deadline / ticks.
- ``baseline``: the same loop on the MuJoCo twin directly, in the same run (tick time and overruns
  without CAN), so that machine load shows on both sides alike.

Goals (reported, not asserted; for a 2-core machine): two processes at 500 Hz, missed replies
<= 0.1 % and overruns <= 0.5 %; 1 kHz is reported as measured. The machine's load when each run
ended is in ``load_avg_1m``: on a shared machine the figures follow it.
"""

from __future__ import annotations

import argparse
import uuid
from typing import Any

GOALS = {"missed_reply_fraction": 0.001, "overrun_fraction": 0.005}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=30.0, help="run length per rate, wall s (default 30)")
    p.add_argument("--rates", default="500,1000", help="control rates, Hz (default 500,1000)")
    p.add_argument("--policy", default="hold")
    p.add_argument("--no-baseline", action="store_true", help="skip the in-process and direct-twin baseline runs")


def _can_run(robot: Any, rate: float, seconds: float, policy: str, two_process: bool) -> dict[str, Any]:
    import os

    from tether.policies.builtin import make_policy
    from tether.runtime.can import MotorMap
    from tether.runtime.can.backend import CanBackend
    from tether.runtime.can.hil import HilSimulator, override_buses
    from tether.runtime.loop import ControlLoop, RealTimeClock
    from tether.safety import SafetyLayer
    from tether.tools.hil_cmd import loopback_buses
    from tether.tools.sim_process import SimProcess

    mm = MotorMap.shipped("panda")
    if two_process:
        mm = loopback_buses(mm)
        sim: Any = SimProcess(["--robot", robot.name, "--rate", f"{rate:g}", "--interface", "udp_multicast",
                               "--channel", ",".join(f"{n}={b.channel}" for n, b in mm.buses.items())])
    else:
        run = uuid.uuid4().hex[:8]
        mm = override_buses(mm, channels={n: f"bench-{n}-{run}" for n in mm.buses})
        sim = HilSimulator(robot, mm, rate)
    sim.start()
    try:
        backend = CanBackend(robot, mm, rate, startup_timeout_s=0.2)
        layer = SafetyLayer(backend.safety_robot, dt=1.0 / rate)
        loop = ControlLoop(backend, make_policy(policy, robot, rate), layer, rate, clock=RealTimeClock(rate),
                           policy_budget_s=1.0 / rate, handle_signals=False, overrun_guard=None)
        s = loop.run(duration_s=seconds)
    finally:
        final = sim.stop()
    if two_process:
        final = final or {}
        sim_stats = {"pid": final.get("pid"), "lag_events": final.get("lag_events"),
                     "cpu_latency": final.get("cpu_latency"), "returncode": sim.returncode}
    else:
        sim_stats = {"pid": os.getpid(), "lag_events": sim.lag_events,
                     "cpu_latency": sim.cpu_latency.status if sim.cpu_latency is not None else None}
    st = backend.stats()
    expected = st["command_ticks"] * len(st["missed_replies"])
    late = sum(st["late_replies"].values())
    cyc = st["cycle_us"] or {}
    return {
        "cycle_us": {"p50": cyc.get("p50"), "p99": cyc.get("p99")},
        "missed_reply_fraction": st["missed_reply_fraction"],
        "late_reply_fraction": late / expected if expected else 0.0,
        "overrun_fraction": s.overruns / s.ticks if s.ticks else None,
        "ticks": s.ticks,
        "overruns": s.overruns,
        "tick_us": s.tick_us,
        "write_us": s.stage_us.get("write"),
        "missed_replies": st["missed_replies"],
        "max_stale_ticks": max(st["max_stale_ticks"].values(), default=0),
        "faults": st["faults"],
        "stops": s.stops,
        "simulator": sim_stats,
        "cpu_latency_controller": s.cpu_latency,
        "bus_load": st["bus_load"],
        "interface": "udp_multicast" if two_process else "virtual",
        "load_avg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }


def _twin_run(robot: Any, rate: float, seconds: float, policy: str) -> dict[str, Any]:
    import os

    from tether.policies.builtin import make_policy
    from tether.runtime.loop import ControlLoop, RealTimeClock
    from tether.runtime.mujoco_backend import MujocoTwin
    from tether.safety import SafetyLayer

    loop = ControlLoop(MujocoTwin(robot), make_policy(policy, robot, rate), SafetyLayer(robot, dt=1.0 / rate), rate,
                       clock=RealTimeClock(rate), policy_budget_s=1.0 / rate, handle_signals=False, overrun_guard=None)
    s = loop.run(duration_s=seconds)
    return {"overrun_fraction": s.overruns / s.ticks if s.ticks else None, "tick_us": s.tick_us, "stops": s.stops,
            "load_avg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}


def run(args: argparse.Namespace) -> dict[str, Any]:
    from tether.robots import load
    from tether.runtime.loop import check_rate

    rates = [check_rate(float(r)) for r in str(args.rates).split(",") if r.strip()]
    robot = load("panda")
    out: dict[str, Any] = {"benchmark": "can", "robot": "panda", "policy": args.policy, "seconds": args.seconds}
    from tether.policies.builtin import make_policy
    from tether.runtime.preflight import preflight

    for rate in rates:
        # what `tether hil` checks before it starts
        checked = preflight(robot, make_policy(args.policy, robot, rate, 0), rate)
        r = _can_run(robot, rate, args.seconds, args.policy, two_process=True)
        r["preflight"] = checked.as_dict()
        if not args.no_baseline:
            r["in_process"] = _can_run(robot, rate, args.seconds, args.policy, two_process=False)
            r["baseline"] = _twin_run(robot, rate, args.seconds, args.policy)
        if not checked.ok and checked.max_rate_hz:
            r["at_held_rate"] = _can_run(robot, checked.max_rate_hz, args.seconds, args.policy, two_process=True)
            r["at_held_rate"]["rate_hz"] = checked.max_rate_hz
        out[f"{rate:g}"] = r
    if "500" in out:
        x = out["500"]
        # where the pre-flight refuses 500 Hz the goals apply at the rate it holds
        y, where = (x["at_held_rate"], f"at {x['at_held_rate']['rate_hz']:g} Hz (the pre-flight refused 500)"
                    ) if "at_held_rate" in x else (x, "at 500 Hz")
        out["goals"] = {k: {"goal": f"<= {g:g} {where}", "value": y[k], "met": y[k] is not None and y[k] <= g}
                        for k, g in GOALS.items()}
    return out


def print_human(r: dict[str, Any]) -> None:
    print(f"CAN benchmark: panda, 7 motors on 2 CAN FD buses, policy {r['policy']}, {r['seconds']:g} s per "
          f"rate and mode (load {r['machine']['load_avg_1m']:.2f} on {r['machine']['cpus']} cpus)")
    for key, x in r.items():
        if not isinstance(x, dict) or "cycle_us" not in x:
            continue
        for mode, y in (("two processes", x), ("in process", x.get("in_process"))):
            if y is None:
                continue
            c = y["cycle_us"]
            cyc = f"cycle p50 {c['p50']:.0f} us p99 {c['p99']:.0f} us" if c["p50"] is not None else "cycle n/a"
            print(f"{key:>5} Hz {mode} ({y['interface']}, load {y['load_avg_1m']:.2f}): {cyc}; missed replies "
                  f"{y['missed_reply_fraction'] * 100:.3f} % (late {y['late_reply_fraction'] * 100:.3f} %); "
                  f"overruns {y['overrun_fraction'] * 100:.2f} %")
        pf = x.get("preflight")
        if pf:
            print(f"{key:>5} Hz pre-flight: control p99 {pf['control_p99_us']:.0f} us of {pf['period_us']:.0f}; "
                  f"{'held' if pf['ok'] else 'refused, holds ' + str(pf['max_rate_hz']) + ' Hz'}")
        held = x.get("at_held_rate")
        if held:
            print(f"  at {held['rate_hz']:g} Hz two processes: missed replies "
                  f"{held['missed_reply_fraction'] * 100:.3f} %; overruns {held['overrun_fraction'] * 100:.2f} %")
        base = x.get("baseline")
        if base:
            print(f"{key:>5} Hz twin alone: overruns {base['overrun_fraction'] * 100:.2f} %")
    for k, g in r.get("goals", {}).items():
        print(f"  goal {k} {g['goal']}: {g['value']:.4g} {'met' if g['met'] else 'NOT met'}")
