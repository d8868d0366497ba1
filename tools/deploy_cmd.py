"""`tether deploy`: run a policy on a backend through the safety layer at a fixed rate, record every tick.

Every argument is checked before anything is built or moves (exit 2, one line). Exit codes: 0 done;
1 the violation monitor counted a broken guarantee; 2 bad input; 130 interrupted (SIGINT/SIGTERM:
controlled stop first, then the recording is closed complete).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime as _dt
import math
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tether.tools.cli import EXIT_FAILED, EXIT_OK, CommandError, emit_json, info

if TYPE_CHECKING:
    from tether.robots import Robot
    from tether.runtime.loop import ControlLoop, Progress, RunSummary
    from tether.runtime.mujoco_backend import Perturbations
    from tether.runtime.recorder import Recorder

BACKENDS = ("mujoco", "can")
DEFAULT_RATE_HZ = 500.0
DEFAULT_DURATION_S = 5.0
EXIT_INTERRUPTED = 130
#: perturbation flag -> (Perturbations field, unit for --help)
PERTURBATION_FLAGS = {
    "mass_scale": ("x", "scale every link's mass and inertia"),
    "twin_payload": ("kg", "the twin's actual payload at the end-effector (default: the declared --payload)"),
    "friction_scale": ("x", "scale joint friction"),
    "extra_friction": ("Nm", "friction added on every joint"),
    "damping_scale": ("x", "scale joint damping"),
    "q_noise": ("rad", "std of position sensor noise"),
    "dq_noise": ("rad/s", "std of velocity sensor noise"),
    "tau_noise": ("Nm", "std of actuator torque error (after safety)"),
    "latency": ("ticks", "command latency"),
    "q_quantum": ("rad", "position reading rounded to this step (an encoder's or an MIT reply's)"),
    "dq_quantum": ("rad/s", "velocity reading rounded to this step"),
}
_FIELD = {"twin_payload": "payload_kg", "extra_friction": "extra_friction_nm", "q_noise": "q_noise_std",
          "dq_noise": "dq_noise_std", "tau_noise": "tau_noise_std", "latency": "latency_ticks"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("deploy", help="run a policy on the MuJoCo twin or CAN actuators behind the safety layer",
                       description="Run a policy at a fixed rate: read -> policy -> safety -> write -> record. "
                                   "Exit 0 done, 1 a guarantee violation was seen or sustained overruns stopped "
                                   "the run, 2 bad input or a rate the pre-flight refuses, 130 interrupted.")
    p.add_argument("--robot", required=True, help="robot name (see `tether robots`), URDF path or robot TOML")
    p.add_argument("--policy", required=True,
                   help="zero | hold | pd:<target>[@wn] (pd:home, pd:q1,q2,...; wn in rad/s) | sine | random | "
                        "ARTIFACT_DIR")
    p.add_argument("--backend", default="mujoco", help="mujoco (the twin) or can (MIT actuators on CAN buses: needs "
                                                       "--motors; always real time; see `tether can-sim --help`)")
    p.add_argument("--rate", metavar="HZ", help="control rate, 100-1000 (default: a policy artifact's own rate, "
                                                "else 500)")
    p.add_argument("--duration", default=str(DEFAULT_DURATION_S), metavar="S", help="run length in s (default 5)")
    p.add_argument("--realtime", action="store_true", help="run on the wall clock (default: simulated time, "
                                                             "as fast as possible)")
    p.add_argument("--log", metavar="PATH.rrd", help="recording path (default runs/<robot>-<policy>-<time>.rrd)")
    p.add_argument("--cpu-latency-us", default="0", metavar="US|off", help=CPU_LATENCY_HELP)
    p.add_argument("--no-log", action="store_true", help="do not record")
    p.add_argument("--spawn", action="store_true", help="also stream to a Rerun viewer started on 127.0.0.1")
    p.add_argument("--connect", metavar="URL", help="also stream to a viewer at rerun+http://127.0.0.1:PORT/proxy")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--safety-config", metavar="TOML", help="SafetyConfig file ([safety] table)")
    add_payload_arguments(p)
    p.add_argument("--seed", default="0", help="seed of the random policy and the noise (default 0)")
    p.add_argument("--physics-dt", default="0.001", metavar="S", help="physics step; must divide the period "
                                                                      "(default 0.001)")
    p.add_argument("--policy-budget", metavar="S", help="a policy call longer than this is late; 3 late calls "
                                                        "in a row stop the robot (default: half the period)")
    p.add_argument("--stop-timeout", default="5", metavar="S", help="after Ctrl-C, tick at most this long for "
                                                                    "the stop to reach rest (default 5)")
    p.add_argument("--twin-config", metavar="TOML", help="the twin's joint dynamics, payload and latency "
                                                        "(a file `tether identify` writes)")
    add_preflight_arguments(p)
    c = p.add_argument_group("CAN backend (--backend can)")
    from tether.tools.hil_cmd import add_bus_arguments

    add_bus_arguments(c, motors_default=False)
    c.add_argument("--can-log", metavar="PATH.blf", help="log every CAN frame (.blf or .asc, python-can's logger)")
    c.add_argument("--stale-ticks", default="20", metavar="N", help="a motor silent for more than N ticks stops the "
                                                                   "robot (default 20)")
    c.add_argument("--map-check", action="store_true", help=hil_cmd_help())
    g = p.add_argument_group("perturbations (the twin differs from the model)")
    for flag, (unit, text) in PERTURBATION_FLAGS.items():
        g.add_argument("--" + flag.replace("_", "-"), metavar=unit.upper().replace("/", "_"), help=f"{text} ({unit})")
    p.set_defaults(func=run_deploy)


def hil_cmd_help() -> str:
    from tether.tools.hil_cmd import MAP_CHECK_HELP

    return MAP_CHECK_HELP


# ------------------------------------------------------------------------ pre-flight


def add_preflight_arguments(p: argparse.ArgumentParser) -> None:
    """``--no-preflight`` and ``--preflight-share``: every real-time command has them."""
    p.add_argument("--no-preflight", action="store_true",
                   help="real time: skip the pre-flight check that this machine holds the rate (the summary and "
                        "the recording say it was skipped)")
    p.add_argument("--preflight-share", default="0.5", metavar="FRACTION",
                   help="real time: refuse a rate whose control part (read -> policy -> safety -> write) takes more "
                        "than this share of the period at p99 in a 1 s simulated pre-flight (default 0.5)")
    p.add_argument("--overrun-stop", default="1,3", metavar="PERCENT,N|off",
                   help="real time: stop (category 2, cause overrun) when more than PERCENT %% of the ticks of any "
                        "1 s overrun, or N in a row (default 1,3; off: only count them)")


def overrun_guard_arg(value: str | None, rate_hz: float) -> Any:
    """``--overrun-stop``: an OverrunGuard at ``rate_hz``, or None for ``off``."""
    from tether.runtime.loop import OverrunGuard

    text = (value or "1,3").strip().lower()
    if text == "off":
        return None
    parts = text.split(",")
    if len(parts) != 2:
        raise CommandError(f"--overrun-stop {value!r}: expected PERCENT,N (e.g. 1,3) or off")
    pct = number(parts[0], "--overrun-stop PERCENT", nonneg=True, maximum=99)
    n = number(parts[1], "--overrun-stop N", positive=True, integer=True, maximum=10**6)
    return OverrunGuard(rate_hz, max_fraction=pct / 100.0, max_consecutive=n)  # type: ignore[operator, arg-type]


PREFLIGHT_SKIPPED_WARNING = "pre-flight skipped (--no-preflight): nothing checked that this machine holds the rate"


def preflight_or_refuse(robot: Robot, policy: Any, rate_hz: float, *, no_preflight: bool = False,
                        share: float = 0.5, safety_config: Any = None, seed: int = 0, physics_dt: float = 0.001,
                        monitor: bool = True, quiet: bool = False) -> dict[str, Any]:
    """The pre-flight of a real-time run (``deploy --realtime``, ``deploy --backend can``, ``hil``),
    before anything is built or moves: the configuration for 1 s in simulated time on the twin
    (:func:`tether.runtime.preflight.preflight`). A rate the machine cannot hold is a CommandError
    (exit 2) naming the rate it holds and the costliest stage. Returns what goes into the summary
    and the recording: the measurement, or ``{"skipped": True, "warning": ...}``."""
    if no_preflight:
        return {"skipped": True, "warning": PREFLIGHT_SKIPPED_WARNING}
    from tether.runtime.preflight import PreflightRefused, preflight

    if not quiet:
        info(f"pre-flight: 1 s of this run in simulated time at {rate_hz:g} Hz ...")
    if isinstance(policy, str):
        from tether.policies.builtin import make_policy

        policy = make_policy(policy, robot, rate_hz, seed)
    result = preflight(robot, policy, rate_hz, safety_config=safety_config, seed=seed, physics_dt=physics_dt,
                       monitor=monitor, share=share)
    try:
        result.check()
    except PreflightRefused as exc:
        raise CommandError(f"{exc} (--no-preflight runs anyway)") from None
    if not quiet:
        info(f"  {result.message()}: held")
    return {"skipped": False, **result.as_dict()}


def preflight_note(rec: Recorder | None, checked: dict[str, Any] | None) -> None:
    """A skipped pre-flight is a WARN event at the start of the recording."""
    if rec is not None and checked is not None and checked.get("skipped"):
        rec.event(0, 0.0, "WARN", PREFLIGHT_SKIPPED_WARNING)


# ------------------------------------------------------------------------ argument checks


def add_payload_arguments(p: argparse.ArgumentParser) -> None:
    """``--payload KG`` and ``--payload-com X,Y,Z``: the declared payload (the safety layer's model)."""
    p.add_argument("--payload", metavar="KG", help="declared payload at the end-effector frame: the safety layer's "
                   "model carries it (as an arm's set-load; [safety] payload_kg); at most the robot's rated payload. "
                   "On the twin the twin carries it too, unless --twin-payload gives the twin another (a wrong "
                   "declaration, which the layer's observer must catch)")
    p.add_argument("--payload-com", metavar="X,Y,Z", help="the declared payload's centre of mass in the end-effector "
                   "frame, m (default 0,0,0; [safety] payload_com)")


def declared_payload(args: argparse.Namespace, config: Any, robot: Robot) -> Any:
    """The SafetyConfig with ``--payload`` / ``--payload-com`` applied (they replace the TOML's), its
    declared payload checked against the robot's rated one; CommandError naming the flag."""
    from tether.safety import SafetyConfig

    config = config if config is not None else SafetyConfig()
    changes: dict[str, Any] = {}
    if args.payload is not None:
        changes["payload_kg"] = number(args.payload, "--payload", nonneg=True)
    if args.payload_com is not None:
        parts = str(args.payload_com).split(",")
        if len(parts) != 3:
            raise CommandError(f"--payload-com {args.payload_com!r}: expected X,Y,Z (m, end-effector frame)")
        changes["payload_com"] = tuple(number(x, "--payload-com") for x in parts)
    if changes:
        config = config.with_(**changes)
    rated_kg = robot.config.payload_kg
    if rated_kg is not None and config.payload_kg > rated_kg:
        raise CommandError(f"--payload {config.payload_kg:g} kg exceeds {robot.name}'s rated payload {rated_kg:g} kg "
                           "(robot.payload_kg)")
    return config


CPU_LATENCY_HELP = ("real time: while the run lasts, hold a Linux PM QoS request that keeps every CPU's wake-up "
                    "latency within US microseconds (default 0: idle CPUs poll instead of halting; off: no "
                    "request); needs write access to /dev/cpu_dma_latency, else the summary says it is not held")


def cpu_latency_arg(value: str | None) -> int | None:
    """``--cpu-latency-us``: microseconds (an integer >= 0) or ``off`` (None)."""
    if value is None or value.strip().lower() == "off":
        return None
    from tether.runtime.cpu_latency import MAX_LATENCY_US

    return number(value, "--cpu-latency-us", nonneg=True, integer=True,  # type: ignore[return-value]
                  maximum=MAX_LATENCY_US)


INT64_MAX = 2**63 - 1


def number(value: str | None, flag: str, *, positive: bool = False, nonneg: bool = False,
           integer: bool = False, fraction: bool = False, maximum: float | None = None) -> float | int | None:
    """A flag's value as a finite number (``fraction``: in (0, 1]; at most ``maximum`` if given), or
    CommandError naming the flag."""
    if value is None:
        return None
    exact: int | None = None
    if integer:  # "9007199254740993" stays that integer (a float would round it to ...992)
        with contextlib.suppress(TypeError, ValueError):
            exact = int(str(value).strip())
    try:
        x = float(value) if exact is None else float(exact)
    except (TypeError, ValueError):
        raise CommandError(f"{flag} {value!r} is not a number") from None
    except OverflowError:
        raise CommandError(f"{flag} {value} is too large") from None
    if not math.isfinite(x):
        raise CommandError(f"{flag} must be finite, got {value}")
    if positive and x <= 0:
        raise CommandError(f"{flag} must be > 0, got {value}")
    if nonneg and x < 0:
        raise CommandError(f"{flag} must be >= 0, got {value}")
    if fraction and not 0 < x <= 1:
        raise CommandError(f"{flag} must be in (0, 1], got {value}")
    if maximum is not None and x > maximum:
        raise CommandError(f"{flag} must be <= {int(maximum) if integer else format(maximum, 'g')}, got {value}")
    if integer:
        if x != int(x):
            raise CommandError(f"{flag} must be an integer, got {value}")
        n = exact if exact is not None else int(x)
        if abs(n) > INT64_MAX:  # seeds and counts go to torch / numpy as 64-bit integers
            raise CommandError(f"{flag} must be at most {INT64_MAX}, got {value}")
        return n
    return x


def check_run_length_args(duration_s: float, stop_timeout_s: float, rate_hz: float) -> None:
    """``--duration`` and ``--stop-timeout`` within the loop's longest run, before anything is built."""
    from tether.runtime.loop import LoopConfigError, check_run_length, duration_ticks, stop_phase_ticks

    try:
        check_run_length(duration_ticks(duration_s, rate_hz), stop_phase_ticks(stop_timeout_s, rate_hz), rate_hz)
    except LoopConfigError as exc:
        raise CommandError(f"--duration / --stop-timeout: {exc}") from None


def collision_distances(layer: Any) -> dict[str, float]:
    """The layer's collision influence and minimum distances, for the recording's distance plot."""
    cfg = layer.config
    return {"collision_influence_distance_m": float(cfg.collision_influence_distance),
            "collision_min_distance_m": float(cfg.collision_min_distance)}


def check_log_path(path: str | os.PathLike[str]) -> Path:
    """A recording path that can be written: ends in .rrd, not a directory, its folder writable.

    Writes (and removes) a probe file in the nearest existing folder, so a read-only file system or
    /proc is caught even for root; creates nothing else (the recorder makes missing folders).
    """
    p = Path(path).expanduser()
    if p.suffix != ".rrd":
        raise CommandError(f"--log {str(path)!r}: a recording must end in .rrd")
    if p.is_dir():
        raise CommandError(f"--log {str(path)!r} is a directory")
    if p.exists() and not os.access(p, os.W_OK):
        raise CommandError(f"--log {str(path)!r}: file exists and is not writable")
    parent = p.parent if str(p.parent) else Path(".")
    anc = parent
    while not anc.exists():
        if anc.parent == anc:
            break
        anc = anc.parent
    if not anc.is_dir():
        raise CommandError(f"--log {str(path)!r}: {anc} is not a directory")
    try:
        with tempfile.TemporaryFile(dir=anc, prefix=".tether-probe-"):
            pass
    except OSError as exc:
        raise CommandError(f"--log {str(path)!r}: cannot write in {anc} ({exc.strerror or exc})") from None
    return p


def default_log_path(robot: str, policy_spec: str, root: Path = Path("runs")) -> Path:
    from tether.policies.builtin import policy_label

    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = root / f"{robot}-{policy_label(policy_spec)}-{stamp}"
    path, n = base.with_suffix(".rrd"), 1
    while path.exists():
        path, n = Path(f"{base}-{n}.rrd"), n + 1
    return path


def twin_config_arg(path: str | None, robot: Robot) -> Any:
    """--twin-config as a TwinConfig checked against ``robot`` (None: the robot's own twin)."""
    if path is None:
        return None
    from tether.runtime.twin_config import TwinConfig

    cfg = TwinConfig.load(path)  # TwinConfigError (a TetherError): one line, exit 2
    cfg.check_robot(robot)
    return cfg


def perturbations_from_args(args: argparse.Namespace) -> Perturbations:
    from tether.runtime.mujoco_backend import MAX_LATENCY_TICKS, Perturbations

    values: dict[str, Any] = {}
    for flag in PERTURBATION_FLAGS:
        raw = getattr(args, flag)
        x = number(raw, "--" + flag.replace("_", "-"), nonneg=True, integer=flag == "latency",
                   maximum=MAX_LATENCY_TICKS if flag == "latency" else None)
        if x is not None:
            values[_FIELD.get(flag, flag)] = x
    if values.get("mass_scale") == 0:
        raise CommandError("--mass-scale must be > 0")
    return Perturbations(**values)


# ------------------------------------------------------------------------ building a run


def make_loop(robot: Robot, policy_spec: str, rate_hz: float, *, realtime: bool = False,
              log_path: Path | None = None, safety_config: Any = None, seed: int = 0, physics_dt: float = 0.001,
              perturbations: Perturbations | None = None, monitor: bool = True, spawn: bool = False,
              connect_url: str | None = None, policy_budget_s: float | None = None, stop_timeout_s: float = 5.0,
              progress: Any = None, run_info: dict[str, Any] | None = None, cpu_latency_us: int | None = 0,
              log_robot: bool = True, overrun_guard: Any = "default",
              twin_config: Any = None) -> tuple[ControlLoop, Recorder | None]:
    """The loop of one deploy on the MuJoCo twin (also used by `tether bench loop`)."""
    from tether.policies.builtin import make_policy
    from tether.runtime.loop import ControlLoop, RealTimeClock, SimulatedClock, make_recorder_stages
    from tether.runtime.monitor import ViolationMonitor
    from tether.runtime.mujoco_backend import MujocoTwin
    from tether.runtime.recorder import Recorder
    from tether.safety import SafetyLayer

    policy = make_policy(policy_spec, robot, rate_hz, seed)
    period = 1.0 / rate_hz
    twin_kwargs: dict[str, Any] = {}
    if twin_config is not None:  # the identified twin: its joints, payload and latency
        perturbations = twin_config.perturbations(rate_hz, perturbations)
        twin_kwargs = twin_config.twin_kwargs(robot)
    backend = MujocoTwin(robot, physics_dt=physics_dt, control_dt=period, perturbations=perturbations, seed=seed,
                         **twin_kwargs)
    layer = SafetyLayer(robot, safety_config, dt=period)
    mon = ViolationMonitor.for_layer(layer) if monitor else None
    rec = None
    if log_path is not None or spawn or connect_url:
        info_dict = {"policy": policy_spec, "backend": backend.name, "clock": "realtime" if realtime else "simulated",
                     "seed": seed, "physics_dt_s": physics_dt,
                     "perturbations": backend.perturbations.as_dict(), "kind": "deploy",
                     "twin_config": twin_config.to_dict() if twin_config is not None else None,
                     **collision_distances(layer), **(run_info or {})}
        try:
            rec = Recorder(robot, rate_hz=rate_hz, constraint_names=layer.constraint_names, path=log_path,
                           spawn=spawn, connect_url=connect_url, run_info=info_dict, deferred_send=True,
                           stages=make_recorder_stages(mon is not None), log_robot=log_robot)
        except (OSError, RuntimeError, ValueError) as exc:
            raise CommandError(str(exc)) from None
    # Real time on the in-process twin: spin through the whole slack instead of sleeping. No other
    # thread of this process needs the GIL between ticks (the recorder sends in the slack before the
    # wait; Rerun's encoder is native), and a core that never sleeps keeps its caches and clock up:
    # `tether bench loop`-style A/B, 1 kHz sine, 6 s runs alternating: tick p50 -13 %, overruns
    # about half. The CAN backend keeps the short spin: its simulated motors are threads here.
    clock = (RealTimeClock(rate_hz, spin_s=period, cpu_latency_us=cpu_latency_us) if realtime
             else SimulatedClock(rate_hz))
    loop = ControlLoop(backend, policy, layer, rate_hz, recorder=rec, monitor=mon, clock=clock,
                       policy_budget_s=policy_budget_s, stop_timeout_s=stop_timeout_s, progress=progress,
                       overrun_guard=overrun_guard)
    return loop, rec


# ------------------------------------------------------------------------ the command


def run_deploy(args: argparse.Namespace) -> int:
    # 1. every argument, cheapest first; nothing is built yet
    if args.backend not in BACKENDS:
        raise CommandError(f"--backend {args.backend!r} is not available; choose: {', '.join(BACKENDS)}")
    if args.backend == "can":
        return run_deploy_can(args)
    for flag in ("motors", "interface", "channel", "can_log"):
        if getattr(args, flag) is not None:
            raise CommandError(f"--{flag.replace('_', '-')} needs --backend can")
    from tether.runtime.mujoco_backend import BackendConfigError, check_physics_dt

    rate = checked_rate(number(args.rate, "--rate") if args.rate is not None else _default_rate(args.policy))
    duration = number(args.duration, "--duration", positive=True)
    physics_dt = number(args.physics_dt, "--physics-dt", positive=True)
    try:
        check_physics_dt(physics_dt, 1.0 / rate)
    except BackendConfigError as exc:
        raise CommandError(f"--physics-dt: {exc}") from None
    seed = number(args.seed, "--seed", nonneg=True, integer=True)
    budget = number(args.policy_budget, "--policy-budget", positive=True)
    stop_timeout = number(args.stop_timeout, "--stop-timeout", positive=True)
    check_run_length_args(duration, stop_timeout, rate)
    cpu_latency = cpu_latency_arg(args.cpu_latency_us)
    share = number(args.preflight_share, "--preflight-share", fraction=True)
    guard = overrun_guard_arg(args.overrun_stop, rate)
    perturbations = perturbations_from_args(args)
    if args.no_log and args.log:
        raise CommandError("--log and --no-log contradict each other")
    if args.connect:
        from tether.runtime.recorder import check_loopback_url

        try:
            check_loopback_url(args.connect)
        except ValueError as exc:
            raise CommandError(f"--connect: {exc}") from None
    log_path = None if args.no_log else check_log_path(args.log) if args.log else None
    if args.safety_config and not Path(args.safety_config).is_file():
        raise CommandError(f"--safety-config {args.safety_config!r}: no such file")
    # 2. what the arguments name (unknown robot / policy / bad config: TetherError -> exit 2)
    from tether.policies.builtin import make_policy
    from tether.robots import load
    from tether.safety import SafetyConfig

    robot = load(args.robot)
    safety_config = declared_payload(args, SafetyConfig.from_toml(args.safety_config) if args.safety_config else None,
                                     robot)
    if args.twin_payload is None and safety_config.payload_kg > 0:  # the twin stands for the arm: it carries it
        perturbations = dataclasses.replace(perturbations, payload_kg=safety_config.payload_kg)
    twin_config = twin_config_arg(args.twin_config, robot)
    make_policy(args.policy, robot, rate, seed)  # checks the spec before anything is built
    if log_path is None and not args.no_log:
        log_path = check_log_path(default_log_path(robot.name, args.policy))
    # 3. real time: the pre-flight (nothing is built or written before it passes)
    checked = None
    if args.realtime:
        checked = preflight_or_refuse(robot, args.policy, rate, no_preflight=args.no_preflight, share=share,
                                      safety_config=safety_config, seed=seed, physics_dt=physics_dt,
                                      quiet=args.json)
    # 4. build and run
    progress = None if args.json else _progress_printer(duration)
    loop, rec = None, None
    try:
        loop, rec = make_loop(robot, args.policy, rate, realtime=args.realtime, log_path=log_path,
                              safety_config=safety_config, seed=seed, physics_dt=physics_dt,
                              perturbations=perturbations, spawn=args.spawn, connect_url=args.connect,
                              policy_budget_s=budget, stop_timeout_s=stop_timeout, progress=progress,
                              cpu_latency_us=cpu_latency, overrun_guard=guard, twin_config=twin_config,
                              run_info={"preflight": checked} if checked is not None else None)
        preflight_note(rec, checked)
        if not args.json:
            where = f" -> {log_path}" if log_path else ""
            info(f"deploy: {robot.name}, policy {args.policy}, {rate:g} Hz, {duration:g} s on the MuJoCo twin "
                 f"({'real time' if args.realtime else 'simulated time'}){where}")
            if perturbations.any:
                info(f"  perturbations: {perturbations.as_dict()}")
            info("  running (Ctrl-C: controlled stop)")
        summary = loop.run(duration_s=duration)
    finally:
        if rec is not None:
            rec.close()  # also when building or a Ctrl-C before the loop took over failed
    out = summary.as_dict()
    out["log_bytes_per_tick"] = rec.log_bytes_per_tick if rec is not None else None
    out["preflight"] = checked
    if args.json:
        emit_json(out)
    else:
        print_summary(summary, args.realtime, out["log_bytes_per_tick"], checked)
    return exit_code(summary)


def checked_rate(rate: float) -> float:
    """A control rate (Hz) the loop runs at, or CommandError naming --rate."""
    from tether.runtime.loop import check_rate

    try:
        return check_rate(rate)
    except ValueError as exc:
        raise CommandError(f"--rate: {exc}") from None


def _default_rate(policy_spec: str) -> float:
    """A trained artifact runs at the rate it was trained at (another rate is refused when it loads)."""
    if Path(policy_spec).is_dir():
        from tether.policies.artifact import manifest_rate_hz

        rate = manifest_rate_hz(policy_spec)
        if rate is not None:
            return rate
    return DEFAULT_RATE_HZ


def run_deploy_can(args: argparse.Namespace) -> int:
    """`tether deploy --backend can`: the same loop on MIT actuators (real time, stop at the end)."""
    from tether.policies.builtin import make_policy
    from tether.robots import load
    from tether.safety import SafetyConfig
    from tether.tools import hil_cmd

    if args.motors is None:
        raise CommandError("--backend can needs --motors MAP.toml (or the name of a shipped map, e.g. --motors panda)")
    used = [f"--{f.replace('_', '-')}" for f in PERTURBATION_FLAGS if getattr(args, f) is not None]
    if args.twin_config is not None:
        used.append("--twin-config")
    if used:
        raise CommandError(f"{', '.join(used)}: perturbations change the MuJoCo twin; --backend can drives real motors")
    rate = checked_rate(number(args.rate, "--rate") if args.rate is not None else _default_rate(args.policy))
    duration = number(args.duration, "--duration", positive=True)
    seed = number(args.seed, "--seed", nonneg=True, integer=True)
    budget = number(args.policy_budget, "--policy-budget", positive=True)
    stop_timeout = number(args.stop_timeout, "--stop-timeout", positive=True)
    check_run_length_args(duration, stop_timeout, rate)
    share = number(args.preflight_share, "--preflight-share", fraction=True)
    guard = overrun_guard_arg(args.overrun_stop, rate)
    stale = number(args.stale_ticks, "--stale-ticks", positive=True, integer=True)
    if args.no_log and args.log:
        raise CommandError("--log and --no-log contradict each other")
    log_path = None if args.no_log else check_log_path(args.log) if args.log else None
    can_log = hil_cmd.check_can_log(args.can_log)
    if args.safety_config and not Path(args.safety_config).is_file():
        raise CommandError(f"--safety-config {args.safety_config!r}: no such file")
    robot = load(args.robot)
    mm = hil_cmd.load_motor_map(args.motors, robot.name)
    mm = hil_cmd.override_bus_arguments(mm, args.interface, args.channel, unique_virtual=False)
    hil_cmd.check_map(mm, robot, rate)
    safety_config = declared_payload(args, SafetyConfig.from_toml(args.safety_config) if args.safety_config else None,
                                     robot)
    make_policy(args.policy, robot, rate, seed)
    if log_path is None and not args.no_log:
        log_path = check_log_path(default_log_path(robot.name, args.policy))
    cpu_latency = cpu_latency_arg(args.cpu_latency_us)
    # the pre-flight before the bus is opened: a refused rate sends no frame
    checked = preflight_or_refuse(robot, args.policy, rate, no_preflight=args.no_preflight, share=share,
                                  safety_config=safety_config, seed=seed, quiet=args.json)
    progress = None if args.json else _progress_printer(duration)
    loop, backend, rec = hil_cmd.build_can_loop(
        robot, mm, rate, args.policy, realtime=True, log_path=log_path, can_log=can_log, safety_config=safety_config,
        seed=seed, stale_ticks=stale, policy_budget_s=budget, stop_timeout_s=stop_timeout, progress=progress,
        cpu_latency_us=cpu_latency, run_info={"preflight": checked}, overrun_guard=guard, map_check=args.map_check)
    preflight_note(rec, checked)
    try:
        if not args.json:
            buses = ", ".join(f"{b.name} ({b.interface} {b.channel}, {backend.bus_loads[b.name] * 100:.0f} %)"
                              for b in mm.buses.values())
            info(f"deploy: {robot.name}, policy {args.policy}, {rate:g} Hz, {duration:g} s on CAN: {buses}"
                 + (f" -> {log_path}" if log_path else ""))
            hil_cmd.print_startup_notes(backend, loop.layer)
            info("  running (Ctrl-C: controlled stop)")
        summary = loop.run(duration_s=duration)
    finally:
        if rec is not None:
            rec.close()
    out = summary.as_dict()
    out["can"] = backend.stats()
    out["log_bytes_per_tick"] = rec.log_bytes_per_tick if rec is not None else None
    out["preflight"] = checked
    if args.json:
        emit_json(out)
    else:
        print_summary(summary, True, out["log_bytes_per_tick"], checked)
        hil_cmd.print_can(out["can"])
    return exit_code(summary)


def exit_code(s: RunSummary) -> int:
    """130 interrupted; 1 a guarantee violation was seen or the run stopped for sustained overruns; else 0."""
    if s.interrupted:
        return EXIT_INTERRUPTED
    if s.violations and any(s.violations.values()):
        return EXIT_FAILED
    if any(st.get("cause") == "overrun" for st in s.stops):
        return EXIT_FAILED
    return EXIT_OK


def _progress_printer(duration: float):
    def show(p: Progress) -> None:
        stop = f"  stop: {p.stop}" if p.stop else ""
        info(f"  t = {p.time_s:5.1f} / {duration:g} s  tick {p.tick}  interventions {p.interventions}  "
             f"overruns {p.overruns}{stop}")

    return show


def _fmt_us(p: dict[str, float] | None) -> str:
    return "n/a" if not p else f"p50 {p['p50']:.0f} us, p99 {p['p99']:.0f} us, max {p['max']:.0f} us"


def print_summary(s: RunSummary, realtime: bool, log_bytes_per_tick: float | None = None,
                  preflight: dict[str, Any] | None = None) -> None:
    how = "real time" if realtime else f"simulated time, {s.realtime_factor or 0:.1f}x real time"
    rate = f"{s.rate_hz:.1f} Hz" if s.rate_hz else "n/a"
    print(f"ran {s.ticks} ticks at {rate} (nominal {s.nominal_rate_hz:g} Hz; {how}; {s.wall_s:.1f} s wall)")
    if s.interrupted:
        rest = {True: "reached rest", False: "did NOT reach rest within the timeout", None: ""}[s.stop_reached_rest]
        print(f"interrupted by {s.interrupted}: controlled stop, {rest}")
    if preflight is not None:
        print(f"WARNING: {preflight['warning']}" if preflight.get("skipped") else
              f"pre-flight: control p99 {preflight['control_p99_us']:.0f} us of the {preflight['period_us']:.0f} us "
              f"period (limit {preflight['share'] * 100:g} %), held")
    print(f"tick compute: {_fmt_us(s.tick_us)}; overruns {s.overruns}"
          + (f" ({s.skipped_periods} periods skipped)" if s.skipped_periods else ""))
    print(f"control part (read -> write): {_fmt_us(s.control_us)}; bookkeeping (monitor, record, sends): "
          f"{_fmt_us(s.bookkeeping_us)}")
    if s.cpu_latency is not None:
        print(f"CPU wake-up latency request: {s.cpu_latency}")
    print("stages: " + "; ".join(f"{k} p50 {v['p50']:.0f} / p99 {v['p99']:.0f} us" for k, v in s.stage_us.items()))
    inter = {k: v for k, v in s.interventions.items() if k != "total"}
    top = sorted(inter.items(), key=lambda kv: -kv[1])[:6]
    print(f"interventions: {s.interventions['total']} of {s.ticks} ticks with a constraint active"
          + (": " + ", ".join(f"{k} {v}" for k, v in top) + (" ..." if len(inter) > len(top) else "") if top else ""))
    if s.stops:
        for st, t in zip(s.stops, s.stop_times_s, strict=True):
            print(f"stop at tick {st['tick']} ({t:.3f} s): category {st['category']}: {st['reason']}")
    else:
        print("stops: none")
    if s.violations is not None:
        bad = {k: v for k, v in s.violations.items() if v}
        if bad:
            print("VIOLATIONS: " + ", ".join(f"{k} {v} ({s.first_violations.get(k, '')})" for k, v in bad.items()))
        else:
            print(f"violations: none ({', '.join(s.violations)})")
    if s.log:
        size = f" ({log_bytes_per_tick:.0f} bytes per tick past the robot's meshes)" if log_bytes_per_tick else ""
        print(f"recording: {s.log}{size}\n  open it: tether inspect {s.log} --web   (or --open, or: rerun {s.log})")

