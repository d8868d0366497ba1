"""CAN cycle on python-can's virtual bus: Panda's 7 motors (shipped map: two CAN FD buses) at 500 Hz and 1 kHz.

The real control loop (policy ``hold``, SafetyLayer, RealTimeClock, no recorder) drives the HIL
simulated actuators (real time, threads in this process) through the CanBackend for ``--seconds``
at each rate. Reported per rate:

- ``cycle_us``: first command sent -> last reply received (bus timestamps), over the ticks that got
  every reply: p50 / p99.
- ``missed_reply_fraction``: replies not in by the deadline (0.6 of the period after the tick
  started) / replies expected; ``late_reply_fraction``: of those, the ones that came before the next tick.
- ``overrun_fraction``: ticks that finished after their deadline / ticks.
- ``baseline``: the same loop on the MuJoCo twin directly, in the same run (tick time and overruns
  without CAN), so that machine load shows on both sides alike.

Goals (reported, not asserted; for a 2-core machine): at 500 Hz missed replies
<= 0.1 % and overruns <= 0.5 %; 1 kHz is reported as measured. The controller and the simulated
motors share one Python process (the virtual bus works within a process only), so every frame
costs GIL time on both sides; with vcan, ``tether can-sim`` in another process takes half of that.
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
    p.add_argument("--no-baseline", action="store_true", help="skip the direct-twin baseline runs")


def _can_run(robot: Any, rate: float, seconds: float, policy: str) -> dict[str, Any]:
    from tether.policies.builtin import make_policy
    from tether.runtime.can import MotorMap
    from tether.runtime.can.backend import CanBackend
    from tether.runtime.can.hil import HilSimulator, override_buses
    from tether.runtime.loop import ControlLoop, RealTimeClock
    from tether.safety import SafetyLayer

    mm = MotorMap.shipped("panda")
    run = uuid.uuid4().hex[:8]
    mm = override_buses(mm, channels={n: f"bench-{n}-{run}" for n in mm.buses})
    sim = HilSimulator(robot, mm, rate)
    sim.start()
    sim_latency = sim.cpu_latency.status if sim.cpu_latency is not None else None
    try:
        backend = CanBackend(robot, mm, rate, startup_timeout_s=0.2)
        layer = SafetyLayer(backend.safety_robot, dt=1.0 / rate)
        loop = ControlLoop(backend, make_policy(policy, robot, rate), layer, rate, clock=RealTimeClock(rate),
                           policy_budget_s=1.0 / rate, handle_signals=False)
        s = loop.run(duration_s=seconds)
    finally:
        sim.stop()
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
        "simulator_lag_events": sim.lag_events,
        "cpu_latency": {"controller": s.cpu_latency, "simulated_motors": sim_latency},
        "bus_load": st["bus_load"],
    }


def _twin_run(robot: Any, rate: float, seconds: float, policy: str) -> dict[str, Any]:
    from tether.policies.builtin import make_policy
    from tether.runtime.loop import ControlLoop, RealTimeClock
    from tether.runtime.mujoco_backend import MujocoTwin
    from tether.safety import SafetyLayer

    loop = ControlLoop(MujocoTwin(robot), make_policy(policy, robot, rate), SafetyLayer(robot, dt=1.0 / rate), rate,
                       clock=RealTimeClock(rate), policy_budget_s=1.0 / rate, handle_signals=False)
    s = loop.run(duration_s=seconds)
    return {"overrun_fraction": s.overruns / s.ticks if s.ticks else None, "tick_us": s.tick_us, "stops": s.stops}


def run(args: argparse.Namespace) -> dict[str, Any]:
    from tether.robots import load
    from tether.runtime.loop import check_rate

    rates = [check_rate(float(r)) for r in str(args.rates).split(",") if r.strip()]
    robot = load("panda")
    out: dict[str, Any] = {"benchmark": "can", "robot": "panda", "policy": args.policy, "seconds": args.seconds,
                           "interface": "virtual"}
    for rate in rates:
        r = _can_run(robot, rate, args.seconds, args.policy)
        if not args.no_baseline:
            r["baseline"] = _twin_run(robot, rate, args.seconds, args.policy)
        out[f"{rate:g}"] = r
    if "500" in out:
        x = out["500"]
        out["goals"] = {k: {"goal": f"<= {g:g} at 500 Hz", "value": x[k], "met": x[k] is not None and x[k] <= g}
                        for k, g in GOALS.items()}
    return out


def print_human(r: dict[str, Any]) -> None:
    print(f"CAN benchmark: panda, 7 motors on 2 virtual CAN FD buses, policy {r['policy']}, {r['seconds']:g} s per "
          f"rate (load {r['machine']['load_avg_1m']:.2f} on {r['machine']['cpus']} cpus)")
    for key, x in r.items():
        if not isinstance(x, dict) or "cycle_us" not in x:
            continue
        c = x["cycle_us"]
        cyc = f"cycle p50 {c['p50']:.0f} us p99 {c['p99']:.0f} us" if c["p50"] is not None else "cycle n/a"
        base = x.get("baseline")
        b = f"; twin alone: overruns {base['overrun_fraction'] * 100:.2f} %" if base else ""
        print(f"{key:>5} Hz: {cyc}; missed replies {x['missed_reply_fraction'] * 100:.3f} % "
              f"(late {x['late_reply_fraction'] * 100:.3f} %); overruns {x['overrun_fraction'] * 100:.2f} %{b}")
    for k, g in r.get("goals", {}).items():
        print(f"  goal {k} {g['goal']}: {g['value']:.4g} {'met' if g['met'] else 'NOT met'}")
