"""`tether hil` (controller + simulated actuators on one bus) and `tether can-sim` (the actuators alone).

Shared CAN helpers for `tether deploy --backend can` live here too: motor-map arguments, bus overrides,
building the CAN control loop. Every argument is checked before a bus is opened or anything moves
(exit 2, one line); a start-up refusal (a motor silent, in error or outside its limits) is exit 2 as
well, with nothing enabled and nothing recorded.
"""

from __future__ import annotations

import argparse
import signal
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tether.tools.cli import EXIT_FAILED, EXIT_OK, CommandError, emit_json, info

if TYPE_CHECKING:
    from tether.robots import Robot
    from tether.runtime.can import MotorMap
    from tether.runtime.can.backend import CanBackend
    from tether.runtime.can.hil import Faults, HilSimulator
    from tether.runtime.loop import ControlLoop
    from tether.runtime.recorder import Recorder

DEFAULT_DURATION_S = 5.0
MAP_CHECK_HELP = ("before the run, hold the arm at rest for 0.3 s, then step each joint by 0.03 rad (0.15 s each), "
                  "and refuse a motor map the model does not explain (a flipped direction, a zero offset, a gear "
                  "ratio), naming the joint")
EXIT_INTERRUPTED = 130

VCAN_HELP = """\
Driving the simulated actuators from another process needs a bus both can reach. python-can's
`virtual` interface lives inside one process; Linux vcan is a kernel bus (not on every machine):

  sudo modprobe vcan
  sudo ip link add dev vcan0 type vcan && sudo ip link set vcan0 mtu 72 up   # mtu 72 allows CAN FD
  sudo ip link add dev vcan1 type vcan && sudo ip link set vcan1 mtu 72 up   # one per bus of the map

  tether can-sim --robot panda --interface socketcan --channel vcan0,vcan1            # terminal 1
  tether deploy --robot panda --policy hold --backend can --motors panda \\
      --interface socketcan --channel vcan0,vcan1                                    # terminal 2

--channel lists one channel per [[bus]] of the motor map, in its order (or NAME=CHANNEL items).
The same deploy command drives real actuators on can0/can1 (`--channel can0,can1`, bitrate set with
`ip link set can0 type can bitrate 1000000 dbitrate 5000000 fd on`).

Without vcan, python-can's udp_multicast crosses processes on this machine (TTL 0: the datagrams
never leave it); give one multicast group per bus, the same on both sides:

  tether can-sim --robot panda --interface udp_multicast --channel 239.255.0.1,239.255.0.2
  tether deploy --robot panda --policy hold --backend can --motors panda \\
      --interface udp_multicast --channel 239.255.0.1,239.255.0.2

`tether hil` does this by itself: it starts can-sim as its child (--parent) on groups of its own.
"""


# ------------------------------------------------------------------------ shared CAN arguments


def add_bus_arguments(p: argparse.ArgumentParser, *, motors_default: bool = True) -> None:
    p.add_argument("--motors", metavar="MAP.toml",
                   help="motor map: a TOML file or the name of a shipped map" +
                        (" (default: the robot's shipped map)" if motors_default else " (required)"))
    p.add_argument("--interface", metavar="NAME", help="put every bus of the map on this python-can interface "
                                                        "(virtual, socketcan, pcan, ...)")
    p.add_argument("--channel", metavar="CH[,CH...]", help="one channel per bus of the map, in its order, or "
                                                           "NAME=CHANNEL items (e.g. vcan0,vcan1)")


def load_motor_map(spec: str | None, robot_name: str) -> MotorMap:
    """--motors: a file, a shipped map's name, or (None) the robot's shipped map; CommandError otherwise."""
    from tether.runtime.can import MotorMap, MotorMapError, shipped_map_names

    try:
        if spec is None:
            if robot_name not in shipped_map_names():
                raise CommandError(f"no shipped motor map for robot {robot_name!r} (shipped: "
                                   f"{', '.join(shipped_map_names())}); pass --motors MAP.toml")
            return MotorMap.shipped(robot_name)
        path = Path(spec).expanduser()
        if path.is_file():
            return MotorMap.load(path)
        if spec in shipped_map_names():
            return MotorMap.shipped(spec)
        raise CommandError(f"--motors {spec!r}: no such file (shipped maps: {', '.join(shipped_map_names())})")
    except MotorMapError as exc:
        raise CommandError(str(exc)) from None


def override_bus_arguments(mm: MotorMap, interface: str | None, channel: str | None, *,
                           unique_virtual: bool) -> MotorMap:
    """Apply --interface / --channel; with ``unique_virtual`` a virtual bus without an explicit channel
    gets a channel name unique to this run (python-can's virtual buses are per process)."""
    import can.interfaces

    from tether.runtime.can.hil import override_buses

    names = list(mm.buses)
    if interface is not None and interface not in can.interfaces.VALID_INTERFACES:
        raise CommandError(f"--interface {interface!r} is not a python-can interface (known: "
                           f"{', '.join(sorted(can.interfaces.VALID_INTERFACES))})")
    channels: dict[str, str | int] = {}
    if channel is not None:
        items = [c.strip() for c in channel.split(",") if c.strip()]
        if items and all("=" in c for c in items):
            for c in items:
                k, _, v = c.partition("=")
                if k.strip() not in mm.buses:
                    raise CommandError(f"--channel {c!r}: no bus {k.strip()!r} in the motor map (buses: "
                                       f"{', '.join(names)})")
                channels[k.strip()] = v.strip()
        elif len(items) != len(names) or any("=" in c for c in items):
            raise CommandError(f"--channel {channel!r}: the motor map has {len(names)} bus"
                               f"{'es' if len(names) != 1 else ''} ({', '.join(names)}): give one channel each, "
                               f"in that order" + (" (e.g. vcan0,vcan1)" if len(names) == 2 else ""))
        else:
            channels = dict(zip(names, items, strict=True))
    if interface is not None and interface != "virtual" and not channels:
        raise CommandError(f"--interface {interface} needs --channel (one per bus of the map: {', '.join(names)})")
    out = override_buses(mm, interface, channels or None)
    if unique_virtual:
        run = uuid.uuid4().hex[:8]
        extra = {n: f"{b.channel}-{run}" for n, b in out.buses.items()
                 if b.interface == "virtual" and n not in channels}
        if extra:
            out = override_buses(out, None, {**channels, **extra})
    return out


def loopback_buses(mm: MotorMap) -> MotorMap:
    """Every bus of ``mm`` on udp_multicast, each on a multicast group of its own picked for this run
    (IPv4 local scope 239.255.0.0/16; :func:`~tether.runtime.can.udp.open_bus` keeps it on this host)."""
    import secrets

    from tether.runtime.can.hil import override_buses

    n = len(mm.buses)
    a, b = secrets.randbelow(256), secrets.randbelow(256 - n)
    return override_buses(mm, "udp_multicast", {name: f"239.255.{a}.{b + i}" for i, name in enumerate(mm.buses)})


def check_map(mm: MotorMap, robot: Robot, rate_hz: float) -> None:
    """Map vs robot and bus load at the rate, as CommandErrors (what CanBackend checks first)."""
    from tether.runtime.can import BusLoadError, MotorMapError

    try:
        mm.validate_against(robot)
        mm.check_bus_load(rate_hz)
    except (MotorMapError, BusLoadError) as exc:
        raise CommandError(str(exc)) from None


def check_can_log(path: str | None) -> Path | None:
    """--can-log: .blf or .asc, not a directory, in a folder that can be written."""
    if path is None:
        return None
    import os

    from tether.runtime.can.backend import CAN_LOG_SUFFIXES

    p = Path(path).expanduser()
    if p.suffix.lower() not in CAN_LOG_SUFFIXES:
        raise CommandError(f"--can-log {path!r}: must end in {' or '.join(CAN_LOG_SUFFIXES)}")
    if p.is_dir():
        raise CommandError(f"--can-log {path!r} is a directory")
    anc = p.parent if str(p.parent) else Path(".")
    while not anc.exists() and anc.parent != anc:
        anc = anc.parent
    if not anc.is_dir() or not os.access(anc, os.W_OK):
        raise CommandError(f"--can-log {path!r}: cannot write in {anc}")
    return p


def parse_faults(spec: str | None, mm: MotorMap) -> Faults:
    from tether.runtime.can.hil import Faults, FaultSpecError

    try:
        faults = Faults.parse(spec)
        faults.check(mm)
    except FaultSpecError as exc:
        raise CommandError(f"--faults: {exc}") from None
    return faults


def flush_can_events(backend: CanBackend, rec: Recorder | None) -> None:
    """The CAN backend's events (missed replies held, shutdown, ...) into the recording."""
    events = backend.drain_events()
    if rec is None or rec.closed:
        return
    for tick, stamp, level, text in events:
        rec.event(tick, stamp, level, text)


def _can_recorder(backend: CanBackend, **kwargs: Any) -> Recorder:
    """A Recorder that takes the backend's pending events in before it closes."""
    from tether.runtime.recorder import Recorder

    class CanRecorder(Recorder):
        def close(self, timeout_s: float = 5.0) -> None:
            if not self.closed:
                flush_can_events(backend, self)
            super().close(timeout_s)

    return CanRecorder(**kwargs)


def build_can_loop(robot: Robot, mm: MotorMap, rate_hz: float, policy_spec: str, *, realtime: bool = True,
                   sim: HilSimulator | None = None, log_path: Path | None = None, can_log: Path | None = None,
                   safety_config: Any = None, seed: int = 0, stale_ticks: int = 20,
                   policy_budget_s: float | None = None, stop_timeout_s: float = 5.0, stop_at_end: bool = True,
                   progress: Callable[[Any], None] | None = None, monitor: bool = True,
                   run_info: dict[str, Any] | None = None, cpu_latency_us: int | None = 0,
                   sensor_noise: float = 0.0, map_check: bool = False, startup_timeout_s: float | None = None,
                   overrun_guard: Any = "default") -> tuple[ControlLoop, CanBackend, Recorder | None]:
    """Start a CanBackend (start-up refusal -> CommandError, nothing enabled or recorded), then the
    safety layer with the motors' torque limits, the monitor (on the simulator's twin when there is
    one), the recorder and the loop. The caller runs the loop (which stops the backend at the end).
    ``map_check``: first hold the arm at rest, step each joint, and refuse a map the model does not explain
    (:mod:`tether.tools.map_check`; CommandError naming the joint, the motors left off)."""
    from tether.policies.builtin import make_policy
    from tether.runtime.can.backend import CanBackend, CanBackendError, CanStartupError
    from tether.runtime.loop import ControlLoop, RealTimeClock, SimulatedClock, make_recorder_stages
    from tether.runtime.monitor import ViolationMonitor
    from tether.safety import SafetyLayer

    policy = make_policy(policy_spec, robot, rate_hz, seed)
    if safety_config is None:
        safety_config = can_safety_config()
    try:
        backend = CanBackend(robot, mm, rate_hz, stale_ticks=stale_ticks, can_log=can_log,
                             sync=sim.sync if sim is not None else None,
                             startup_timeout_s=startup_timeout_s or (0.2 if sim is not None else 0.05),
                             sensor_noise=sensor_noise)
    except CanBackendError as exc:
        raise CommandError(str(exc)) from None
    try:
        backend.start()
    except CanStartupError as exc:
        raise CommandError(f"start-up refused: {exc}") from None
    rec = None
    try:
        layer = SafetyLayer(backend.safety_robot, safety_config, dt=1.0 / rate_hz)
        backend.check_layer(layer)
        if map_check:
            from tether.tools.map_check import MapCheckError, check_map

            check_clock = RealTimeClock(rate_hz, cpu_latency_us=cpu_latency_us) if realtime else SimulatedClock(rate_hz)
            # its own layer (the run's starts clean), without the momentum observer: the check is
            # the model test here and names the joint from the motion and the gravity residual
            # (the observer would stop first and name the joint the error couples into)
            import dataclasses

            check_config = dataclasses.replace(safety_config, observer_bandwidth_hz=0.0)
            try:
                check_map(backend, SafetyLayer(backend.safety_robot, check_config, dt=1.0 / rate_hz),
                                  check_clock)
            except MapCheckError as exc:
                raise CommandError(f"start-up refused: {exc}") from None
        mon = ViolationMonitor.for_layer(layer) if monitor else None
        if mon is not None and sim is not None:
            sim.twin.on_substep = lambda tw: mon.check_state(tw, backend.tick)
        if log_path is not None:
            info_dict = {"policy": policy_spec, "backend": "can", "clock": "realtime" if realtime else "simulated",
                         "seed": seed, "motor_map": mm.source, "bus_load": backend.bus_loads,
                         "tau_max_reduced": backend.warnings, "kind": "hil" if sim is not None else "deploy",
                         "collision_influence_distance_m": float(layer.config.collision_influence_distance),
                         "collision_min_distance_m": float(layer.config.collision_min_distance), **(run_info or {})}
            try:
                rec = _can_recorder(backend, robot=robot, rate_hz=rate_hz, constraint_names=layer.constraint_names,
                                    path=log_path, run_info=info_dict, deferred_send=True,
                                    stages=make_recorder_stages(mon is not None))
            except (OSError, RuntimeError, ValueError) as exc:
                raise CommandError(str(exc)) from None

        def on_progress(p: Any) -> None:
            flush_can_events(backend, rec)
            if progress is not None:
                progress(p)

        clock = RealTimeClock(rate_hz, cpu_latency_us=cpu_latency_us) if realtime else SimulatedClock(rate_hz)
        loop = ControlLoop(backend, policy, layer, rate_hz, recorder=rec, monitor=mon, clock=clock,
                           policy_budget_s=policy_budget_s, stop_timeout_s=stop_timeout_s, stop_at_end=stop_at_end,
                           progress=on_progress, overrun_guard=overrun_guard)
    except BaseException:
        if rec is not None:
            rec.close()
        backend.stop()
        raise
    return loop, backend, rec


def can_safety_config() -> Any:
    """The SafetyConfig of a CAN run without ``--safety-config``: a motor fault, a late controller or
    a state outside the safe set is a category-2 stop (brake, then hold with gravity compensation; a
    faulted motor is damped), since MIT actuators have no brakes and a category 0/1 stop ends in
    motor-side damping alone. Without a valid state (``invalid_state``) nothing can be held: 1."""
    from tether.safety import SafetyConfig

    defaults = SafetyConfig().stop_category
    return SafetyConfig(stop_category={**defaults, "fault": 2, "watchdog": 2, "outside_safe_set": 2})


def print_startup_notes(backend: CanBackend, layer: Any) -> None:
    """Reduced torque limits, and what a category 0/1 stop means without brakes (stderr)."""
    for w in backend.warnings:
        info(f"  {w}")
    off = sorted(c for c, cat in layer.config.stop_category.items() if cat in (0, 1))
    if off:
        info(f"  note: MIT actuators have no holding brakes; stops of category 0/1 ({', '.join(off)}) end in "
             "motor-side damping (kp = 0, kd = stop_kd): an arm under gravity sinks slowly (stop_category = 2 "
             "holds it with gravity compensation)")


def print_can(can_stats: dict[str, Any]) -> None:
    loads = ", ".join(f"{k} {v * 100:.0f} %" for k, v in can_stats["bus_load"].items())
    missed = can_stats["missed_replies"]
    worst = max(can_stats["max_stale_ticks"].values(), default=0)
    cyc = can_stats["cycle_us"]
    cycle = f"cycle p50 {cyc['p50']:.0f} us, p99 {cyc['p99']:.0f} us" if cyc else "cycle: simulated time"
    print(f"can: {len(missed)} motors, bus load {loads}; missed replies {sum(missed.values())} "
          f"({can_stats['missed_reply_fraction'] * 100:.3f} %, at most {worst} in a row); {cycle}")
    for w in can_stats["warnings"]:
        print(f"can: {w}")
    for f in can_stats["faults"]:
        print(f"can fault at tick {f['tick']}: {f['motor']}: {f['reason']}")
    final = can_stats.get("final_state") or {}
    if any(v != "torque" for v in final.values()):
        print("can: final state: " + "; ".join(f"{k} {v}" for k, v in final.items()))


# ------------------------------------------------------------------------ tether hil

TWIN_CONFIG_HELP = "the simulated arm's joint dynamics, payload and latency (a file `tether identify` writes)"


def register(sub: argparse._SubParsersAction) -> None:
    from tether.tools.deploy_cmd import CPU_LATENCY_HELP

    p = sub.add_parser("hil", help="rehearse a CAN deploy: the controller and simulated MIT actuators on one bus",
                       description="Hardware in the loop: the CAN backend, control loop and safety layer drive "
                                   "simulated MIT actuators that answer on the bus from the MuJoCo twin, with "
                                   "optional faults. In real time the actuators run in a process of their own "
                                   "(`tether can-sim`, started and stopped by this command) on python-can's "
                                   "udp_multicast kept on this machine, or on --interface/--channel (e.g. socketcan "
                                   "vcan0); --in-process and --lockstep run them as threads of this process on the "
                                   "virtual bus. Exit 0 done, 1 a guarantee violation was seen or the actuators' "
                                   "process ended during the run, 2 bad input or start-up refused, 130 interrupted.",
                       epilog="faults: drop=P, delay_us=US, jitter_us=US, noise=RAD, dead=JOINT@S, error=JOINT@S, "
                              "stuck=JOINT@S, jump=JOINT@S, overheat=JOINT@S, bus_error=BUS@S (comma-separated; "
                              "times in s of simulated time, 0 = from the start)")
    p.add_argument("--robot", required=True, help="robot name (see `tether robots`), URDF path or robot TOML")
    p.add_argument("--policy", required=True, help="zero | hold | pd:<target>[@wn] | sine | random | ARTIFACT_DIR")
    p.add_argument("--rate", metavar="HZ", help="control rate, 100-1000 (default: a policy artifact's own rate, "
                                                "else the motor map's bus rate)")
    p.add_argument("--duration", default=str(DEFAULT_DURATION_S), metavar="S", help="run length in s (default 5)")
    add_bus_arguments(p)
    p.add_argument("--faults", metavar="SPEC", help="faults to inject, e.g. drop=0.02,delay_us=300,dead=joint4@2.0")
    p.add_argument("--lockstep", action="store_true", help="deterministic: simulated time, the actuators step "
                                                           "one control period per command batch (default: real time; "
                                                           "in this process)")
    p.add_argument("--in-process", action="store_true", help="real time with the actuators as threads of this "
                                                             "process on the virtual bus (default: a `tether can-sim` "
                                                             "process)")
    p.add_argument("--log", metavar="PATH.rrd", help="record the run")
    p.add_argument("--twin-config", metavar="TOML", help=TWIN_CONFIG_HELP)
    from tether.tools.deploy_cmd import add_preflight_arguments

    add_preflight_arguments(p)
    p.add_argument("--can-log", metavar="PATH.blf", help="log every CAN frame (.blf or .asc, python-can's logger)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--seed", default="0", help="seed of the policy and the faults (default 0)")
    p.add_argument("--safety-config", metavar="TOML", help="SafetyConfig file ([safety] table)")
    p.add_argument("--stale-ticks", default="20", metavar="N", help="a motor silent for more than N ticks stops "
                                                                   "the robot (default 20)")
    p.add_argument("--map-check", action="store_true", help=MAP_CHECK_HELP)
    p.add_argument("--policy-budget", metavar="S", help="a policy call longer than this is late; 3 late calls "
                                                        "in a row stop the robot (default: half the period)")
    p.add_argument("--stop-timeout", default="5", metavar="S", help="tick at most this long for a stop to reach "
                                                                    "rest (default 5)")
    p.add_argument("--cpu-latency-us", default="0", metavar="US|off", help=CPU_LATENCY_HELP)
    p.set_defaults(func=run_hil)

    q = sub.add_parser("can-sim", help="simulated MIT actuators alone, answering on a CAN bus (until Ctrl-C)",
                       description="Run the simulated actuators of a motor map from the MuJoCo twin in real time, "
                                   "so that a separate `tether deploy --backend can` (or `tether hil`, which starts "
                                   "one itself) can drive them. Exit 0 done, 1 the simulator failed or (with "
                                   "--monitor) a guarantee violation was seen, 2 bad input or a bus that cannot be "
                                   "opened.",
                       epilog=VCAN_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    q.add_argument("--robot", required=True, help="robot name (see `tether robots`), URDF path or robot TOML")
    q.add_argument("--rate", metavar="HZ", help="the controller's rate, for the bus-load check and the monitor "
                                                "(default: the motor map's bus rate)")
    add_bus_arguments(q)
    q.add_argument("--faults", metavar="SPEC", help="faults to inject (as for `tether hil`)")
    q.add_argument("--seed", default="0", help="seed of the faults (default 0)")
    q.add_argument("--duration", metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    q.add_argument("--json", action="store_true", help="print one JSON object at the end")
    q.add_argument("--cpu-latency-us", default="0", metavar="US|off", help=CPU_LATENCY_HELP)
    q.add_argument("--monitor", action="store_true", help="check the twin after every physics step against the "
                                                          "safety layer's limits (position, velocity, contacts, "
                                                          "planes) and report the violations")
    q.add_argument("--safety-config", metavar="TOML", help="SafetyConfig file whose limits --monitor checks")
    q.add_argument("--twin-config", metavar="TOML", help=TWIN_CONFIG_HELP)
    q.add_argument("--parent", action="store_true", help="run as the child of another process (`tether hil` "
                                                         "does this): one JSON line {\"ready\": ...} on stdout once "
                                                         "the buses are open, stop when standard input closes")
    q.set_defaults(func=run_can_sim)


def _common(args: argparse.Namespace, *, unique_virtual: bool,
            cross_process: bool = False) -> tuple[Robot, MotorMap, float]:
    from tether.robots import load
    from tether.tools.deploy_cmd import checked_rate, number

    rate = number(getattr(args, "rate", None), "--rate")
    robot = load(args.robot)
    mm = load_motor_map(args.motors, robot.name)
    policy = getattr(args, "policy", None)
    if rate is None and policy is not None and Path(policy).is_dir():
        from tether.tools.deploy_cmd import _default_rate

        rate = _default_rate(policy)  # a trained artifact runs at its own rate
    if rate is None:
        rate = mm.default_rate_hz
    rate = checked_rate(rate)
    if cross_process and args.interface is None:
        if args.channel is not None:
            raise CommandError("--channel needs --interface (the simulated actuators' process is reached over "
                               "udp_multicast groups of this run by default)")
        mm = loopback_buses(mm)
    else:
        mm = override_bus_arguments(mm, args.interface, args.channel, unique_virtual=unique_virtual)
    check_map(mm, robot, rate)
    return robot, mm, rate


def run_hil(args: argparse.Namespace) -> int:
    from tether.tools.deploy_cmd import (
        _progress_printer,
        check_log_path,
        check_run_length_args,
        cpu_latency_arg,
        exit_code,
        number,
        overrun_guard_arg,
        preflight_note,
        preflight_or_refuse,
        print_summary,
    )
    from tether.tools.sim_process import SimProcess, describe_exit

    duration = number(args.duration, "--duration", positive=True)
    seed = number(args.seed, "--seed", nonneg=True, integer=True)
    stale = number(args.stale_ticks, "--stale-ticks", positive=True, integer=True)
    budget = number(args.policy_budget, "--policy-budget", positive=True)
    stop_timeout = number(args.stop_timeout, "--stop-timeout", positive=True)
    cpu_latency = cpu_latency_arg(args.cpu_latency_us)
    log_path = check_log_path(args.log) if args.log else None
    can_log = check_can_log(args.can_log)
    if args.safety_config and not Path(args.safety_config).is_file():
        raise CommandError(f"--safety-config {args.safety_config!r}: no such file")
    two_process = not (args.in_process or args.lockstep)
    if two_process and args.interface == "virtual":
        raise CommandError("--interface virtual works within one process only: add --in-process, or drive "
                           "`tether can-sim` over udp_multicast (the default) or socketcan")
    robot, mm, rate = _common(args, unique_virtual=not two_process, cross_process=two_process)
    check_run_length_args(duration, stop_timeout, rate)
    faults = parse_faults(args.faults, mm)
    from tether.policies.builtin import make_policy
    from tether.safety import SafetyConfig

    safety_config = SafetyConfig.from_toml(args.safety_config) if args.safety_config else None
    make_policy(args.policy, robot, rate, seed)  # checks the spec before anything is built
    share = number(args.preflight_share, "--preflight-share", fraction=True)
    guard = overrun_guard_arg(args.overrun_stop, rate)
    checked = None if args.lockstep else preflight_or_refuse(
        robot, args.policy, rate, no_preflight=args.no_preflight, share=share, safety_config=safety_config,
        seed=seed, quiet=args.json)
    physics_dt = 0.001
    if two_process:
        child: Any = SimProcess(_can_sim_args(args, mm, rate))
        sim = None
    else:
        from tether.runtime.can.hil import HilSimulator

        sim = HilSimulator(robot, mm, rate, lockstep=args.lockstep, faults=faults, seed=seed,
                           cpu_latency_us=cpu_latency, physics_dt=physics_dt,
                           **_sim_twin(args.twin_config, robot, physics_dt))
        child = None
    realtime = not args.lockstep
    ended: list[str] = []
    (child or sim).start()
    try:
        progress = None if args.json else _progress_printer(duration)
        loop, backend, rec = build_can_loop(
            robot, mm, rate, args.policy, realtime=realtime, sim=sim, log_path=log_path, can_log=can_log,
            safety_config=safety_config, seed=seed, stale_ticks=stale, policy_budget_s=budget,
            stop_timeout_s=stop_timeout, progress=progress, cpu_latency_us=cpu_latency, sensor_noise=faults.noise,
            map_check=args.map_check, startup_timeout_s=0.2 if child is not None else None,
            run_info={"hil": True, "faults": faults.as_dict(), "lockstep": args.lockstep, "preflight": checked,
                      "simulated_motors": "process" if child is not None else "threads", "physics_dt_s": physics_dt},
            overrun_guard=guard)
        preflight_note(rec, checked)
        if child is not None:
            def on_child_exit(how: str) -> None:
                ended.append(how)
                backend.report_fault(f"the simulated actuators' process (tether can-sim, pid {child.pid}) ended "
                                     f"during the run: {how}", ", ".join(robot.joint_names))

            child.on_exit(on_child_exit)
            if not child.running:
                on_child_exit("it ended before the run started")
        if not args.json:
            buses = ", ".join(f"{b.name} ({b.interface} {b.channel}, {backend.bus_loads[b.name] * 100:.0f} %)"
                              for b in mm.buses.values())
            where = (f"actuators in process {child.pid}" if child is not None else "actuators in this process")
            info(f"hil: {robot.name}, policy {args.policy}, {rate:g} Hz, {duration:g} s, "
                 f"{'lock-step simulated time' if args.lockstep else 'real time'}, {where}; buses {buses}"
                 + (f"; faults {args.faults}" if faults.any else "") + (f" -> {log_path}" if log_path else ""))
            print_startup_notes(backend, loop.layer)
            info("  running (Ctrl-C: controlled stop)")
        try:
            summary = loop.run(duration_s=duration)
        finally:
            if rec is not None:
                rec.close()
    finally:
        (child or sim).stop()
    out = summary.as_dict()
    if child is not None:
        final = child.final or {}
        simulator = {k: v for k, v in final.items() if k not in ("robot", "violations", "first_violation")}
        simulator["process"] = {"pid": child.pid, "returncode": child.returncode, "ended_during_run": ended[0]
                                if ended else None}
        twin_violations = final.get("violations") or {}
        out["violations"] = {k: out["violations"].get(k, 0) + twin_violations.get(k, 0)
                             for k in {**out["violations"], **twin_violations}}
        if final.get("first_violation"):
            simulator["first_violation"] = final["first_violation"]
    else:
        simulator = sim.stats()  # type: ignore[union-attr]
    out["can"] = {**backend.stats(), "simulator": simulator}
    out["log_bytes_per_tick"] = rec.log_bytes_per_tick if rec is not None else None
    out["preflight"] = checked
    if args.json:
        emit_json(out)
    else:
        print_summary(summary, realtime, out["log_bytes_per_tick"], checked)
        print_can(out["can"])
        if child is not None:
            proc, sd = simulator["process"], out["can"]["shutdown"]
            sent = sum(m["replies"] for m in simulator.get("motors", {}).values())
            print(f"simulated actuators: process {proc['pid']}, {sent} replies sent, "
                  f"{describe_exit(proc['returncode']) if proc['returncode'] is not None else 'not ended'}; "
                  f"shutdown confirmed by {sd.get('confirmed', 0)} of {len(mm.joints)} motors")
            for k, where in simulator.get("first_violation", {}).items():
                print(f"twin (in the actuators' process): {k}: {where}")
    if ended:
        info(f"hil: the simulated actuators' process (pid {child.pid}) ended during the run: {ended[0]}")
        return EXIT_FAILED
    if any(out["violations"].values()) and not summary.interrupted:
        return EXIT_FAILED  # the twin's, seen in the actuators' process
    return exit_code(summary)


def _sim_twin(twin_config_path: str | None, robot: Robot, physics_dt: float) -> dict[str, Any]:
    """The simulated arm's ``HilSimulator`` arguments from ``--twin-config`` (none: the nominal twin).
    The simulated motors step the twin every physics step: its latency counts those."""
    from tether.tools.deploy_cmd import twin_config_arg

    twin_config = twin_config_arg(twin_config_path, robot)
    if twin_config is None:
        return {}
    return {"perturbations": twin_config.perturbations(1.0 / physics_dt), "twin_kwargs": twin_config.twin_kwargs(robot)}


def _can_sim_args(args: argparse.Namespace, mm: MotorMap, rate_hz: float) -> list[str]:
    """The `tether can-sim` arguments that simulate ``mm``'s motors for this `tether hil` run."""
    interfaces = {b.interface for b in mm.buses.values()}
    out = ["--robot", args.robot, "--rate", f"{rate_hz:g}", "--interface", interfaces.pop(),
           "--channel", ",".join(f"{n}={b.channel}" for n, b in mm.buses.items()),
           "--seed", str(args.seed), "--cpu-latency-us", str(args.cpu_latency_us), "--monitor"]
    if args.motors:
        out += ["--motors", args.motors]
    if args.faults:
        out += ["--faults", args.faults]
    if args.safety_config:
        out += ["--safety-config", args.safety_config]
    if args.twin_config:
        out += ["--twin-config", args.twin_config]
    return out


# ------------------------------------------------------------------------ tether can-sim


def run_can_sim(args: argparse.Namespace) -> int:
    import os
    import sys

    from tether.runtime.can.hil import HilError, HilSimulator
    from tether.tools.deploy_cmd import cpu_latency_arg, number

    seed = number(args.seed, "--seed", nonneg=True, integer=True)
    duration = number(args.duration, "--duration", positive=True)
    cpu_latency = cpu_latency_arg(args.cpu_latency_us)
    if args.safety_config and not Path(args.safety_config).is_file():
        raise CommandError(f"--safety-config {args.safety_config!r}: no such file")
    robot, mm, rate = _common(args, unique_virtual=False)
    faults = parse_faults(args.faults, mm)
    sim = HilSimulator(robot, mm, rate, faults=faults, seed=seed, cpu_latency_us=cpu_latency,
                       **_sim_twin(args.twin_config, robot, 0.001))
    mon, check_pending = _twin_monitor(robot, rate, args.safety_config, sim) if args.monitor else (None, None)
    done = threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            previous[s] = signal.signal(s, lambda *_: done.set())
    try:
        try:
            sim.start()
        except HilError as exc:
            raise CommandError(str(exc)) from None
        buses = ", ".join(f"{b.name} = {b.interface} {b.channel}" for b in mm.buses.values())
        if args.parent:
            # the handshake: the buses are open and every frame from now on is answered
            emit_json({"ready": True, "pid": os.getpid(), "buses": {n: {"interface": b.interface, "channel": b.channel}
                                                                     for n, b in mm.buses.items()}})
            sys.stdout.flush()
            threading.Thread(target=_until_eof, args=(done,), name="can-sim-stdin", daemon=True).start()
        else:
            info(f"can-sim: {len(mm.joints)} simulated {robot.name} motors on {buses}"
                 + (f"; faults {args.faults}" if faults.any else "")
                 + (f"; for {duration:g} s" if duration else "; Ctrl-C stops"))
            if sim.cpu_latency is not None:
                info(f"  CPU wake-up latency request: {sim.cpu_latency.status}")
        end = None if duration is None else time.monotonic() + duration
        while not done.is_set() and (end is None or time.monotonic() < end):
            done.wait(0.2 if end is None else max(0.0, min(0.2, end - time.monotonic())))
    finally:
        sim.stop()
        for s, h in previous.items():
            signal.signal(s, h)
    stats = {"pid": os.getpid(), **sim.stats()}
    if mon is not None:
        check_pending()  # type: ignore[misc]  # the steps since the last replies
        stats["violations"] = mon.as_dict()
        stats["first_violation"] = dict(mon.first)
    if args.json or args.parent:
        emit_json({"robot": robot.name, "buses": {n: {"interface": b.interface, "channel": b.channel}
                                                   for n, b in mm.buses.items()}, **stats})
    else:
        for joint, st in stats["motors"].items():
            info(f"  {joint}: {st['commands']} commands, {st['replies']} replies, {st['specials']} special frames")
    if stats["errors"]:
        info("can-sim: " + "; ".join(stats["errors"][:3]))
        return EXIT_FAILED
    if mon is not None and mon.total:
        info("can-sim: guarantee violations: " + "; ".join(f"{k}: {v}" for k, v in mon.first.items()))
        return EXIT_FAILED
    return EXIT_OK


def _until_eof(done: threading.Event) -> None:
    """Set ``done`` when standard input closes (the parent ended, whichever way)."""
    import sys

    try:
        while sys.stdin.buffer.read(4096):
            pass
    except (OSError, ValueError):
        pass
    done.set()


def _twin_monitor(robot: Robot, rate_hz: float, safety_config: str | None,
                  sim: HilSimulator) -> tuple[Any, Callable[[], None]]:
    """A ViolationMonitor on the simulator's twin, with the limits the controller's layer enforces. Each
    physics step's state is copied as it is stepped and checked once the replies at hand are sent (off
    the reply path); the tick it names is the command frames the first motor has received."""
    from tether.runtime.monitor import ViolationMonitor
    from tether.runtime.mujoco_backend import SubstepStates
    from tether.safety import SafetyConfig, SafetyLayer

    config = SafetyConfig.from_toml(safety_config) if safety_config else None
    mon = ViolationMonitor.for_layer(SafetyLayer(robot, config, dt=1.0 / rate_hz))
    states = SubstepStates(sim.twin.twin)
    sim.twin.on_substep = lambda _tw: states.keep()

    def check() -> None:
        mon.check_states(states, sim.commands_received)
        states.clear()

    sim.after_replies = check
    return mon, check
