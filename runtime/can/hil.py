"""Hardware in the loop: simulated MIT actuators that answer on a CAN bus from the MuJoCo twin.

For every motor of a motor map a responder decodes the command frames addressed to it with its
model's quantisation and ranges (:func:`~.mit.decode_command`: clamped, 12/16-bit), applies the MIT
law ``t = t_ff + kp (p - p_meas) + kd (v - v_meas)`` clamped to +-t_max, through gear and direction
to the twin's joint, and answers with an encoded state reply exactly as its maker's firmware would:
reply id and byte 0, wrapped position, Damiao status nibble / AK error byte, temperatures. It answers
the enter / exit motor mode, set-zero and (Damiao) clear-error frames with a state reply; a motor
that is not in motor mode ignores command frames without answering (Damiao, AK). The controller
sees frames only: it cannot tell this from hardware.

Threads. One thread receives the frames and hands each to the simulated motor it addresses; one
physics owner steps the twin. On python-can's ``virtual`` interface every bus's frames arrive in
one receive queue (:func:`_share_virtual_queue`), so one thread serves all the buses: a tick then
waits for one thread's wake-up instead of one per bus, and no two bus threads contend for the GIL
(Panda's two buses at 500 Hz, 4 alternating 15 s pairs: CAN cycle p50 242 against 331 us, lower in
every pair; missed replies 0.013 against 0.041 %). Buses with file descriptors (udp_multicast,
socketcan) are likewise served by one thread waiting on all of them with ``select``. Any other bus
class has a thread of its own (a bus is one wire: per-motor threads would each receive a copy of
every frame and only add GIL contention).

- real time (default): the twin follows the wall clock in ``physics_dt`` steps, each motor
  applying its latest command (the MIT law evaluated at every physics step, as the motor's own
  fast loop does). The physics is advanced on demand: before a frame is handled (and at least
  every 10 ms without frames) the receiving thread steps the twin up to the current wall time, so
  a command is answered at once with the state at its arrival and then applied from the next
  physics step -- the same as a free-running physics thread, without one more thread competing for
  the GIL at 1 kHz. The arm rests (physics paused) until a motor first enters motor mode, as an
  unbraked arm rests on its stand.
- lock-step (``lockstep=True``, deterministic, for tests): time only advances with the commands.
  When every motor has received its command of a tick (a *batch*), the receiving thread steps the
  physics one control period with the new commands and then sends every reply, so a reply carries
  the state one period after its command, exactly what ``MujocoTwin.write`` then ``read`` give: the
  same policy through HIL follows the direct-twin trajectory up to quantisation. The batch count is
  published through :attr:`HilSimulator.sync` (a :class:`~.sync.LockStep`) for the CanBackend's
  simulated-time deadline. Special frames are answered at once and do not advance time.

Fault injection (:class:`Faults`, parsed from ``drop=0.02,delay_us=300,jitter_us=100,dead=joint4@2.0,
error=joint2@1.5,stuck=joint3@1.0,noise=0.001``); times are simulated time (s) of the twin, which
starts at 0 and runs once the motors are enabled, so they match the control loop's clock. A fault at
time 0 is active from the start, start-up queries included.

- ``drop=P``: every frame, command or reply, is lost with probability P (a command lost is neither
  applied nor answered: the motor keeps its previous one).
- ``delay_us=D``, ``jitter_us=J``: every reply leaves D + uniform(-J, J) us late (>= 0). In
  lock-step a reply later than the controller's deadline is released at the deadline of the batch
  it would reach the controller in (this batch's, or that of the batch D later in simulated time):
  it arrives late, as in real time, and a delay of several periods leaves the controller without
  replies for those periods.
- ``dead=JOINT@T``: from T the motor is silent and produces no torque (power lost).
- ``error=JOINT@T``: from T the motor reports an error (Damiao status 0xA over-current, AK / MyActuator
  error code 2), applies no torque and answers every frame with that status; Damiao's clear-error
  frame clears it.
- ``stuck=JOINT@T``: from T the position reading freezes while the reported velocity and torque keep
  following the motor (a stuck encoder count with the drive's velocity observer still running).
- ``jump=JOINT@T``: from T the position reading is off by p_max / 2 motor-side (a slipped magnet).
- ``overheat=JOINT@T``: from T the reported temperature rises at OVERHEAT_RATE_C_PER_S to the motor's
  ``temperature_max`` plus OVERHEAT_PLATEAU_C: past the controller's stop, the drive still works.
- ``noise=STD``: Gaussian noise (rad, joint side) on every position reading.
- ``bus_error=BUS@T``: at T an error frame (bus-off) appears on that bus (virtual interface only).

Every random draw comes from one generator per motor seeded from ``seed``, so lock-step runs repeat
exactly.
"""

from __future__ import annotations

import contextlib
import heapq
import math
import queue
import select
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can
import can.interfaces.virtual as can_virtual
import mujoco
import numpy as np

from tether.robots.errors import TetherError

from ..cpu_latency import CpuLatencyRequest
from .frames import Payload
from .mit import (
    MIT_FRAME_BYTES,
    CubeMarsError,
    DamiaoStatus,
    SpecialFrame,
    classify_special,
    command_values,
    encode_reply,
)
from .motor_map import BusConfig, JointMotor, MotorMap
from .sync import LockStep
from .udp import MOTORS, open_bus

if TYPE_CHECKING:
    from tether.robots import Robot
    from tether.runtime.mujoco_backend import MujocoTwin, Perturbations

__all__ = ["FAULT_KEYS", "FaultSpecError", "Faults", "HilError", "HilSimulator", "override_buses"]

#: the temperature (degC) simulated motors report
TEMPERATURE_C = 35.0
#: real time: at most this much simulated time (s) is caught up at once; a longer stall resynchronises
MAX_CATCH_UP_S = 0.5
#: real time: a bus thread without frames advances the physics at least this often (s)
IDLE_ADVANCE_S = 0.01
#: ``overheat=``: the reported temperature rises this fast (degC/s) from TEMPERATURE_C
OVERHEAT_RATE_C_PER_S = 200.0
#: ``overheat=``: the temperature settles this far (degC) above the motor's temperature_max
OVERHEAT_PLATEAU_C = 5.0
_JOINT_FAULTS = ("dead", "error", "stuck", "jump", "overheat")
_SCALAR_FAULTS = ("drop", "delay_us", "jitter_us", "noise")
FAULT_KEYS = (*_SCALAR_FAULTS, *_JOINT_FAULTS, "bus_error")
#: error code a simulated motor reports for ``error=`` (by maker)
_ERROR_CODE = {"damiao": int(DamiaoStatus.OVER_CURRENT), "cubemars": int(CubeMarsError.OVER_CURRENT),
               "myactuator": 0x02}

BusFactory = Callable[[BusConfig], can.BusABC]


class FaultSpecError(TetherError, ValueError):
    """A fault spec that cannot be parsed or names an unknown joint / bus."""


class HilError(TetherError):
    """The simulator cannot run (a bus that cannot be opened, ...)."""


@dataclass(frozen=True)
class Faults:
    """Faults to inject (module doc). Joint faults are (joint, time s) pairs."""

    drop: float = 0.0
    delay_us: float = 0.0
    jitter_us: float = 0.0
    noise: float = 0.0
    dead: tuple[tuple[str, float], ...] = ()
    error: tuple[tuple[str, float], ...] = ()
    stuck: tuple[tuple[str, float], ...] = ()
    jump: tuple[tuple[str, float], ...] = ()
    overheat: tuple[tuple[str, float], ...] = ()
    bus_error: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        if not (isinstance(self.drop, int | float) and 0.0 <= self.drop < 1.0):
            raise FaultSpecError(f"drop must be a probability in [0, 1), got {self.drop!r}")
        for key in ("delay_us", "jitter_us", "noise"):
            v = getattr(self, key)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise FaultSpecError(f"{key} must be a finite number >= 0, got {v!r}")

    @classmethod
    def parse(cls, spec: str | None) -> Faults:
        """``"drop=0.02,delay_us=300,dead=joint4@2.0"`` -> Faults; FaultSpecError names the bad item."""
        if spec is None or not spec.strip():
            return cls()
        scalars: dict[str, float] = {}
        lists: dict[str, list[tuple[str, float]]] = {k: [] for k in (*_JOINT_FAULTS, "bus_error")}
        for item in spec.split(","):
            item = item.strip()
            if not item:
                continue
            key, sep, value = item.partition("=")
            key, value = key.strip(), value.strip()
            if not sep or not value:
                raise FaultSpecError(f"fault {item!r}: expected KEY=VALUE (keys: {', '.join(FAULT_KEYS)})")
            if key in _SCALAR_FAULTS:
                if key in scalars:
                    raise FaultSpecError(f"fault {key!r} given twice")
                try:
                    x = float(value)
                except ValueError:
                    raise FaultSpecError(f"fault {item!r}: {value!r} is not a number") from None
                if not math.isfinite(x):
                    raise FaultSpecError(f"fault {item!r}: must be finite")
                scalars[key] = x
            elif key in lists:
                what = "BUS" if key == "bus_error" else "JOINT"
                name, at, t = value.partition("@")
                name = name.strip()
                if not name:
                    raise FaultSpecError(f"fault {item!r}: expected {key}={what}@TIME_S")
                try:
                    when = float(t) if at else 0.0
                except ValueError:
                    raise FaultSpecError(f"fault {item!r}: time {t!r} is not a number (s)") from None
                if not (math.isfinite(when) and when >= 0):
                    raise FaultSpecError(f"fault {item!r}: time must be >= 0 s")
                lists[key].append((name, when))
            else:
                raise FaultSpecError(f"unknown fault {key!r} in {item!r} (keys: {', '.join(FAULT_KEYS)})")
        return cls(**scalars, **{k: tuple(v) for k, v in lists.items()})  # type: ignore[arg-type]

    def check(self, motor_map: MotorMap) -> None:
        """FaultSpecError unless every named joint and bus is in the map."""
        for key in _JOINT_FAULTS:
            for name, _ in getattr(self, key):
                if name not in motor_map.joints:
                    raise FaultSpecError(f"fault {key}={name}: no joint {name!r} in the motor map "
                                         f"(joints: {', '.join(motor_map.joints)})")
        for name, _ in self.bus_error:
            if name not in motor_map.buses:
                raise FaultSpecError(f"fault bus_error={name}: no bus {name!r} in the motor map "
                                     f"(buses: {', '.join(motor_map.buses)})")

    @property
    def any(self) -> bool:
        return self != Faults()

    def as_dict(self) -> dict[str, Any]:
        """Only what is set (JSON-friendly)."""
        out: dict[str, Any] = {}
        for key in _SCALAR_FAULTS:
            if getattr(self, key):
                out[key] = getattr(self, key)
        for key in (*_JOINT_FAULTS, "bus_error"):
            if getattr(self, key):
                out[key] = [f"{n}@{t:g}" for n, t in getattr(self, key)]
        return out


# ------------------------------------------------------------------------------- simulated motor


@dataclass
class _MotorStats:
    commands: int = 0
    replies: int = 0
    specials: int = 0
    dropped_commands: int = 0
    dropped_replies: int = 0
    late_replies: int = 0
    ignored: int = 0  # command frames while not in motor mode


@dataclass
class _SimMotor:
    index: int
    jm: JointMotor
    bus: int
    rng: np.random.Generator
    enabled: bool = False
    error: int = 0  # 0 = none, else the maker's code
    cmd: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)  # p, v, kp, kd, t (motor side)
    zero: float = 0.0  # rad motor side, from set-zero
    t_applied: float = 0.0  # Nm motor side
    dead_at: float | None = None
    error_at: float | None = None
    error_fired: bool = False
    stuck_at: float | None = None
    stuck_p: float | None = None
    jump_at: float | None = None
    overheat_at: float | None = None
    stats: _MotorStats = field(default_factory=_MotorStats)

    def dead(self, t: float) -> bool:
        return self.dead_at is not None and t >= self.dead_at

    def temperature(self, t: float) -> float:
        """degC now: TEMPERATURE_C, rising at OVERHEAT_RATE_C_PER_S from an ``overheat`` fault on to
        its plateau."""
        if self.overheat_at is None or t < self.overheat_at:
            return TEMPERATURE_C
        top = self.jm.temperature_limits[1] + OVERHEAT_PLATEAU_C
        return min(TEMPERATURE_C + OVERHEAT_RATE_C_PER_S * (t - self.overheat_at), top)

    def update_faults(self, t: float) -> None:
        if self.error_at is not None and not self.error_fired and t >= self.error_at:
            self.error_fired = True
            self.error = _ERROR_CODE[self.jm.model.maker]



@dataclass
class _SimBus:
    config: BusConfig
    index: int
    motors: dict[int, _SimMotor]  # command id -> motor
    handle: can.BusABC | None = None
    send_lock: threading.Lock = field(default_factory=threading.Lock)
    delayed: list[tuple[float, int, can.Message]] = field(default_factory=list)  # heap (due perf_counter s)
    error_at: list[float] = field(default_factory=list)
    frames: int = 0


class HilSimulator:
    """Simulated MIT actuators for every motor of ``motor_map``, answering from a MuJoCo twin.

    Args:
        robot: the robot (the twin is built from it; the map is validated against it).
        motor_map: the motors to simulate (and the buses they answer on).
        rate_hz: the controller's rate (Hz): the lock-step batch period and the reply deadline.
        lockstep: deterministic mode (module doc); :attr:`sync` is then the clock to give the CanBackend.
        physics_dt: twin timestep (s); in lock-step it must divide the control period.
        faults: what to inject (:class:`Faults` or its spec string).
        q0, dq0: the twin's initial state (default: the robot's home, at rest).
        perturbations: MuJoCo twin perturbations (mass, friction, ...; see ``MujocoTwin``).
        seed: seeds every fault draw and the twin's noise.
        reply_deadline_fraction: the controller's deadline (fraction of the period), for lock-step delays.
        cpu_latency_us: real time: from start to stop, hold a PM QoS request keeping CPU wake-up latency
            within this (us; None: no request), as the real-time control loop does (every frame wakes
            a thread: :mod:`tether.runtime.cpu_latency`); ``cpu_latency.status`` says if it is held.
        bus_factory: BusConfig -> can.BusABC (default :func:`.udp.open_bus` on the motors' side).
        twin_kwargs: ``robot.twin`` arguments of the simulated arm (armature, damping, frictionloss).
    """

    def __init__(self, robot: Robot, motor_map: MotorMap, rate_hz: float, *, lockstep: bool = False,
                 physics_dt: float = 0.001, faults: Faults | str | None = None, q0: np.ndarray | None = None,
                 dq0: np.ndarray | None = None, perturbations: Perturbations | None = None, seed: int = 0,
                 reply_deadline_fraction: float = 0.6, bus_factory: BusFactory | None = None,
                 cpu_latency_us: int | None = 0, twin_kwargs: Mapping[str, Any] | None = None) -> None:
        from tether.runtime.mujoco_backend import MujocoTwin, check_physics_dt

        if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate must be > 0 Hz, got {rate_hz!r}")
        self.robot = robot
        self.motor_map = motor_map
        self.rate_hz = float(rate_hz)
        self.control_dt = 1.0 / self.rate_hz
        self.lockstep = bool(lockstep)
        self.faults = faults if isinstance(faults, Faults) else Faults.parse(faults)
        self.faults.check(motor_map)
        joints = motor_map.validate_against(robot).joints
        self.substeps = check_physics_dt(physics_dt, self.control_dt) if self.lockstep else 1
        self.physics_dt = float(physics_dt)
        self.sync: LockStep | None = (LockStep(self.control_dt, reply_deadline_fraction * self.control_dt)
                                      if self.lockstep else None)
        if self.sync is not None:
            self.sync.on_deadline(self._release_late)
        # one MujocoTwin write per physics step (the MIT law is evaluated at every step), so a twin
        # perturbation's latency_ticks counts physics steps here
        self.twin: MujocoTwin = MujocoTwin(robot, physics_dt=physics_dt, control_dt=physics_dt,
                                           perturbations=perturbations, seed=seed, q0=q0, dq0=dq0,
                                           **dict(twin_kwargs or {}))
        self.bus_factory: BusFactory = bus_factory or (lambda b: open_bus(b, MOTORS))
        self.seed = int(seed)
        buses = list(motor_map.buses.values())
        index = {b.name: i for i, b in enumerate(buses)}
        seeds = np.random.SeedSequence(self.seed).spawn(len(joints))
        self._motors = [_SimMotor(i, jm, index[jm.bus], np.random.default_rng(s))
                        for i, (jm, s) in enumerate(zip(joints, seeds, strict=True))]
        by_name = {m.jm.joint: m for m in self._motors}
        for name, t in self.faults.dead:
            m = by_name[name]
            m.dead_at = t if m.dead_at is None else min(m.dead_at, t)
        for name, t in self.faults.error:
            m = by_name[name]
            m.error_at = t if m.error_at is None else min(m.error_at, t)
        for name, t in self.faults.stuck:
            m = by_name[name]
            m.stuck_at = t if m.stuck_at is None else min(m.stuck_at, t)
        for name, t in self.faults.jump:
            m = by_name[name]
            m.jump_at = t if m.jump_at is None else min(m.jump_at, t)
        for name, t in self.faults.overheat:
            m = by_name[name]
            m.overheat_at = t if m.overheat_at is None else min(m.overheat_at, t)
        self._buses = [_SimBus(b, i, {m.jm.command_id: m for m in self._motors if m.bus == i})
                       for i, b in enumerate(buses)]
        for name, t in self.faults.bus_error:
            self._buses[index[name]].error_at.append(t)
        n = len(self._motors)
        self._q = np.zeros(n)  # rad, joint positions (unwrapped, the twin's)
        self._dq = np.zeros(n)
        self._t = 0.0  # s, twin time of the published state
        self._tau = np.zeros(robot.nv)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.serving_threads = 0  # threads receiving frames, once started (one for all virtual buses)
        self._pending: dict[int, bool] = {}  # lock-step: motor index -> answers this batch
        self._late: list[tuple[int, _SimBus, can.Message]] = []  # lock-step: (release batch, bus, reply)
        self._seq = 0
        self.batches = 0
        self.physics_steps = 0
        self.lag_events = 0  # real time: the physics was held up > MAX_CATCH_UP_S and resynchronised
        self.errors: list[str] = []
        #: called under the lock once the replies of the frames at hand are sent (and after an idle
        #: advance): work on the physics steps that need not delay a reply (a monitor's checks)
        self.after_replies: Callable[[], None] | None = None
        self._wall0: float | None = None  # real time: perf_counter at simulated time 0 (the first enable)
        tw = self.twin.twin
        self._base_damping = tw.model.dof_damping[tw.dof_adr].copy()  # the joints' own (Nm s/rad)
        self._damping = np.zeros(n)  # the motors' MIT damping, joint side (Nm s/rad)
        p = self.twin.perturbations
        self._fast_step = not (p.tau_noise_std or p.latency_ticks or p.torque_offset_nm)
        self.cpu_latency = (CpuLatencyRequest(cpu_latency_us) if cpu_latency_us is not None and not self.lockstep
                            else None)
        self._state = "created"

    # ------------------------------------------------------------------ lifecycle
    @property
    def time(self) -> float:
        """Simulated time (s)."""
        return self._t

    @property
    def started(self) -> bool:
        return self._state == "started"

    @property
    def commands_received(self) -> int:
        """Command frames the first motor has received (the controller's tick, seen from the motors)."""
        return self._motors[0].stats.commands

    def start(self) -> None:
        if self._state != "created":
            raise RuntimeError(f"HilSimulator.start: simulator is {self._state}")
        self.twin.start()
        self._publish()
        try:
            for b in self._buses:
                try:
                    b.handle = self.bus_factory(b.config)
                except (can.CanError, OSError, ValueError, ImportError) as exc:
                    c = b.config
                    raise HilError(f"cannot open bus {c.name!r} ({c.interface} channel {c.channel!r}) for the "
                                   f"simulated motors: {exc}") from None
        except BaseException:
            self._close_buses()
            self._state = "stopped"
            raise
        self._state = "started"
        if self.cpu_latency is not None:
            self.cpu_latency.acquire()
        shared = [b for b in self._buses if isinstance(b.handle, can_virtual.VirtualBus)]
        if len(shared) < 2 or not _share_virtual_queue([b.handle for b in shared]):  # type: ignore[misc]
            shared = []
        polled = [b for b in self._buses if b not in shared and _fileno(b.handle) >= 0]
        if len(polled) < 2:
            polled = []
        groups = [g for g in (shared, polled) if g]
        groups += [[b] for b in self._buses if b not in shared and b not in polled]
        self.serving_threads = len(groups)
        for g in groups:
            name = "hil-" + "+".join(b.config.name for b in g)
            self._threads.append(threading.Thread(target=self._serve, args=(g,), name=name, daemon=True))
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        """Stop the threads and close the buses (idempotent)."""
        if self._state == "stopped":
            return
        self._state = "stopped"
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._close_buses()
        if self.cpu_latency is not None:
            self.cpu_latency.release()
        with contextlib.suppress(Exception):
            self.twin.stop()

    def _close_buses(self) -> None:
        for b in self._buses:
            if b.handle is not None:
                with contextlib.suppress(Exception):
                    b.handle.shutdown()
                b.handle = None

    def __enter__(self) -> HilSimulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ state and physics
    def _publish(self) -> None:
        tw = self.twin.twin
        self._q[:] = tw.data.qpos[tw.qpos_adr]
        self._dq[:] = tw.data.qvel[tw.dof_adr]
        self._t = float(tw.data.time)

    def _torques(self) -> np.ndarray:
        """Each motor's MIT law at the published state -> joint torques (Nm). The law's damping on the
        measured velocity (``-kd v``) is the twin's joint damping instead (integrated implicitly, as a
        motor's fast current loop keeps it stable where an explicit 1 ms step would not)."""
        t_now = self._t
        torques = []  # joint side, in motor order (= joint order); one numpy write at the end
        damping = self._damping
        for m in self._motors:
            m.update_faults(t_now)
            if not m.enabled or m.error or m.dead(t_now):
                m.t_applied = 0.0
                torques.append(0.0)
                damping[m.index] = 0.0
                continue
            jm = m.jm
            p_cmd, v_cmd, kp, kd, t = m.cmd
            g = jm.gear_ratio
            if kp or kd:
                d = jm.direction
                p_meas = _wrap(d * (self._q[m.index] - jm.zero_offset) * g - m.zero, jm.model.p_max)
                t += kp * (p_cmd - p_meas) + kd * v_cmd
            damping[m.index] = kd * g * g
            t_max = jm.model.t_max
            t = min(max(t, -t_max), t_max)
            m.t_applied = t
            torques.append(jm.direction * g * t)
        tw = self.twin.twin
        tw.model.dof_damping[tw.dof_adr] = self._base_damping + damping
        tau = self._tau
        tau[:] = torques
        return tau

    def _step(self) -> None:
        """One physics step with the motors' current commands (the caller holds the lock)."""
        tau = self._torques()
        mt = self.twin
        if self._fast_step:  # MujocoTwin.write without its per-call checks (no latency / torque noise)
            tw = mt.twin
            tw.data.ctrl[:] = tau
            mujoco.mj_step(tw.model, tw.data)
            cb = mt.on_substep
            if cb is not None:
                cb(tw)
        else:
            mt.write(tau.copy())
        self.physics_steps += 1
        self._publish()

    def _advance(self) -> None:
        """Real time: step the twin up to the wall clock (the caller holds the lock)."""
        if self._wall0 is None:
            return
        target = int((time.perf_counter() - self._wall0) / self.physics_dt)
        n = target - self.physics_steps
        cap = max(1, int(MAX_CATCH_UP_S / self.physics_dt))
        if n > cap:  # held up for longer than the cap: resynchronise instead of a long burst
            self.lag_events += 1
            self._wall0 += (n - cap) * self.physics_dt
            n = cap
        self._steps(n)

    def _steps(self, n: int) -> None:
        """``n`` physics steps; one ``mj_step(nstep=n)`` when nothing needs the steps one by one
        (torque mode everywhere, no per-step callback, no latency / torque-noise perturbation)."""
        if n <= 0:
            return
        mt = self.twin
        if n == 1 or not self._fast_step or mt.on_substep is not None or any(
                m.cmd[2] or m.cmd[3] for m in self._motors):
            for _ in range(n):
                self._step()
            return
        tau = self._torques()
        tw = mt.twin
        tw.data.ctrl[:] = tau
        mujoco.mj_step(tw.model, tw.data, nstep=n)
        self.physics_steps += n
        self._publish()

    # ------------------------------------------------------------------ frames
    def _receiver(self, buses: list[_SimBus]) -> Callable[[float], tuple[_SimBus | None, can.Message | None]]:
        """``receive(timeout_s) -> (bus, frame)`` over ``buses``: one bus; virtual buses sharing one
        queue (a frame's ``channel`` says its bus); or buses with file descriptors (udp_multicast,
        socketcan), waited for together with one ``select``."""
        if len(buses) == 1:
            b0, h0 = buses[0], buses[0].handle
            return lambda t: (b0, h0.recv(t))  # type: ignore[union-attr]
        if isinstance(buses[0].handle, can_virtual.VirtualBus):
            h0 = buses[0].handle
            route = {b.handle.channel_id: b for b in buses}  # type: ignore[union-attr]

            def shared(t: float) -> tuple[_SimBus | None, can.Message | None]:
                msg = h0.recv(t)
                return (route.get(msg.channel) if msg is not None else None), msg

            return shared
        by_fd = {_fileno(b.handle): b for b in buses}
        fds = list(by_fd)
        ready: list[_SimBus] = []

        def polled(t: float) -> tuple[_SimBus | None, can.Message | None]:
            while True:
                while ready:
                    b = ready[-1]
                    msg = b.handle.recv(0.0)  # type: ignore[union-attr]
                    if msg is not None:
                        return b, msg
                    ready.pop()
                r = select.select(fds, [], [], t)[0]
                if not r:
                    return None, None
                ready.extend(by_fd[fd] for fd in r)
                t = 0.0

        return polled

    def _serve(self, buses: list[_SimBus]) -> None:
        """Receive and answer the frames of ``buses`` (several: one thread waits for all of them, see
        :meth:`_receiver`)."""
        pc = time.perf_counter
        receive = self._receiver(buses)
        try:
            while not self._stop.is_set():
                timeout = IDLE_ADVANCE_S
                for b in buses:
                    if b.delayed:
                        timeout = max(0.0, min(timeout, b.delayed[0][0] - pc()))
                try:
                    b, msg = receive(timeout)
                except (can.CanError, OSError, ValueError):
                    if self._stop.is_set():
                        return
                    raise
                for d in buses:
                    if d.delayed:
                        now = pc()
                        while d.delayed and d.delayed[0][0] <= now:
                            self._send(d, heapq.heappop(d.delayed)[2])
                if msg is not None:
                    # every frame already on the wire, under one hold of the lock; the replies after it
                    replies = []
                    with self._lock:
                        while msg is not None:
                            reply = self._on_frame(b, msg) if b is not None else None
                            if reply is not None:
                                replies.append((b, reply))
                            b, msg = receive(0.0)
                    for rb, reply in replies:
                        self._send(rb, reply)
                elif not self.lockstep:
                    with self._lock:
                        self._advance()
                hook = self.after_replies
                if hook is not None:
                    with self._lock:
                        hook()
        except Exception as exc:  # noqa: BLE001
            if not self._stop.is_set():
                self.errors.append(f"bus {'+'.join(b.config.name for b in buses)}: {exc!r}")

    def _send(self, b: _SimBus, msg: can.Message) -> None:
        with b.send_lock:
            if b.handle is None:
                return
            try:
                b.handle.send(msg, timeout=0.01)
            except can.CanError as exc:
                if len(self.errors) < 100:
                    self.errors.append(f"bus {b.config.name}: send failed: {exc}")
                return
        b.frames += 1

    def _on_frame(self, b: _SimBus, msg: can.Message) -> can.Message | None:
        """Handle a received frame; returns the reply to send now, if any (the caller sends it
        once it has released the lock: another bus's thread need not wait for the send)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return None
        m = b.motors.get(msg.arbitration_id)
        if m is None:
            return None
        data = bytes(msg.data)
        if len(data) > MIT_FRAME_BYTES and msg.is_fd and not any(data[MIT_FRAME_BYTES:]):
            data = data[:MIT_FRAME_BYTES]
        with self._lock:
            if not self.lockstep:
                self._advance()
            t_now = self._t
            m.update_faults(t_now)
            if b.error_at:
                for tb in list(b.error_at):
                    if t_now >= tb:
                        b.error_at.remove(tb)
                        self._send(b, can.Message(arbitration_id=0x040, is_error_frame=True, is_extended_id=True,
                                                  data=bytes(8)))  # socketcan CAN_ERR_BUSOFF class
            kind = classify_special(data)
            if kind is not None:
                m.stats.specials += 1
                if m.dead(t_now):
                    return None
                return self._answer(b, m) if self._special(m, kind) else None
            if len(data) != MIT_FRAME_BYTES:
                return None
            if self.lockstep and m.index in self._pending:
                self._complete_batch()  # a second command for this motor: the last batch is over
            m.stats.commands += 1
            answers = False
            if not m.dead(t_now):
                if self.faults.drop and m.rng.random() < self.faults.drop:
                    m.stats.dropped_commands += 1
                elif m.error:
                    answers = True  # a motor in error answers with its status, torque stays off
                elif m.enabled:
                    m.cmd = command_values(m.jm.model, data)  # 8 bytes, not special: checked above
                    answers = True
                else:
                    m.stats.ignored += 1
            if self.lockstep:
                self._pending[m.index] = answers
                if len(self._pending) == len(self._motors):
                    self._complete_batch()
                return None
            return self._answer(b, m) if answers else None

    def _special(self, m: _SimMotor, kind: SpecialFrame) -> bool:
        """Apply a special frame; True if the motor answers it."""
        if kind is SpecialFrame.ENTER_MOTOR_MODE:
            if not m.error:
                m.enabled = True
                m.cmd = (0.0, 0.0, 0.0, 0.0, 0.0)
                if not self.lockstep and self._wall0 is None:
                    self._wall0 = time.perf_counter() - self.physics_steps * self.physics_dt
        elif kind is SpecialFrame.EXIT_MOTOR_MODE:
            m.enabled = False
            m.cmd = (0.0, 0.0, 0.0, 0.0, 0.0)
        elif kind is SpecialFrame.SET_ZERO:
            jm = m.jm
            m.zero = jm.direction * (self._q[m.index] - jm.zero_offset) * jm.gear_ratio
        elif kind is SpecialFrame.CLEAR_ERROR:
            if m.jm.model.maker != "damiao":
                return False  # not a special frame for AK / MyActuator firmware
            m.error = 0
        return True

    def _reply(self, m: _SimMotor) -> can.Message:
        jm, model = m.jm, m.jm.model
        t_now = self._t
        g, d = jm.gear_ratio, jm.direction
        p = d * (self._q[m.index] - jm.zero_offset) * g - m.zero
        if m.stuck_at is not None and t_now >= m.stuck_at:
            if m.stuck_p is None:
                m.stuck_p = p
            p = m.stuck_p
        if m.jump_at is not None and t_now >= m.jump_at:
            p += 0.5 * model.p_max
        if self.faults.noise:
            p += m.rng.normal(0.0, self.faults.noise * g)
        v = d * self._dq[m.index] * g
        if model.maker == "damiao":
            status = m.error or int(DamiaoStatus.ENABLED if m.enabled else DamiaoStatus.DISABLED)
        else:
            status = m.error
        hot = m.temperature(t_now)
        data = encode_reply(model, m.jm.motor_id, _wrap(p, model.p_max), v, m.t_applied, temperature=hot,
                            status=status, rotor_temperature=hot if model.maker == "damiao" else None)
        fd = self._buses[m.bus].config.fd
        return can.Message(arbitration_id=jm.reply_id, data=Payload(data), is_extended_id=False, is_fd=fd,
                           bitrate_switch=fd)

    def _delay_s(self, m: _SimMotor) -> float:
        f = self.faults
        if not (f.delay_us or f.jitter_us):
            return 0.0
        j = m.rng.uniform(-f.jitter_us, f.jitter_us) if f.jitter_us else 0.0
        return max(0.0, f.delay_us + j) * 1e-6

    def _answer(self, b: _SimBus, m: _SimMotor) -> can.Message | None:
        """The reply to send now (None: dropped, or delayed by the fault; real time)."""
        if self.faults.drop and m.rng.random() < self.faults.drop:
            m.stats.dropped_replies += 1
            return None
        msg = self._reply(m)
        m.stats.replies += 1
        delay = 0.0 if self.lockstep else self._delay_s(m)
        if delay > 0:
            self._seq += 1
            heapq.heappush(b.delayed, (time.perf_counter() + delay, self._seq, msg))
            return None
        return msg

    def _release_late(self, batch: int) -> None:
        """Lock-step: the controller's deadline of ``batch`` (1-based) passed: send the replies due by then."""
        with self._lock:
            due = [x for x in self._late if x[0] <= batch]
            if due:
                self._late = [x for x in self._late if x[0] > batch]
                for _, b, msg in due:
                    self._send(b, msg)

    def _complete_batch(self) -> None:
        """Lock-step: step one control period, then answer the batch (caller holds the lock)."""
        self._release_late(self.batches)  # a controller that never marks its deadline gets them now
        self._steps(self.substeps)
        deadline = self.sync.reply_deadline_s if self.sync is not None else math.inf
        for i in sorted(self._pending):
            if not self._pending[i]:
                continue
            m = self._motors[i]
            b = self._buses[m.bus]
            if self.faults.drop and m.rng.random() < self.faults.drop:
                m.stats.dropped_replies += 1
                continue
            msg = self._reply(m)
            m.stats.replies += 1
            delay = self._delay_s(m)
            if delay >= deadline:
                # simulated latency in ticks: released after the controller's deadline of the batch the
                # reply reaches it in (this batch's, or a later one's for a delay beyond a period)
                m.stats.late_replies += 1
                self._late.append((self.batches + 1 + int((delay - deadline) / self.control_dt), b, msg))
            else:
                self._send(b, msg)
        self._pending.clear()
        self.batches += 1
        if self.sync is not None:
            self.sync.batch_done()

    # ------------------------------------------------------------------ statistics
    def stats(self) -> dict[str, Any]:
        """What the simulated motors saw and did (per joint) and the physics counters."""
        return {
            "motors": {m.jm.joint: {**m.stats.__dict__, "enabled": m.enabled, "error": m.error}
                       for m in self._motors},
            "frames_sent": {b.config.name: b.frames for b in self._buses},
            "physics_steps": self.physics_steps,
            "batches": self.batches,
            "sim_time_s": self._t,
            "lag_events": self.lag_events,
            "lockstep": self.lockstep,
            "faults": self.faults.as_dict(),
            "errors": list(self.errors),
            "cpu_latency": self.cpu_latency.status if self.cpu_latency is not None else None,
        }

    def joint_positions(self) -> np.ndarray:
        """The twin's joint positions now (rad), ``joint_names`` order."""
        with self._lock:
            return self._q.copy()


def _fileno(handle: can.BusABC | None) -> int:
    """The bus's file descriptor for ``select`` (-1: none; only where select takes sockets: POSIX)."""
    if handle is None or sys.platform == "win32":
        return -1
    try:
        return int(handle.fileno())
    except (NotImplementedError, AttributeError, OSError, ValueError, TypeError):
        return -1


def _wrap(p: float, p_max: float) -> float:
    return (p + p_max) % (2.0 * p_max) - p_max


def override_buses(motor_map: MotorMap, interface: str | None = None,
                   channels: Mapping[str, str | int] | None = None) -> MotorMap:
    """The map with every bus on ``interface`` and/or the given channel per bus name."""
    from dataclasses import replace

    buses = {}
    for name, b in motor_map.buses.items():
        kw: dict[str, Any] = {}
        if interface is not None:
            kw["interface"] = interface
        if channels is not None and name in channels:
            kw["channel"] = channels[name]
        buses[name] = replace(b, **kw) if kw else b
    return MotorMap(robot_name=motor_map.robot_name, buses=buses, joints=dict(motor_map.joints),
                    source=motor_map.source)


def _share_virtual_queue(handles: list[can_virtual.VirtualBus]) -> bool:
    """Make ``handles`` (python-can virtual buses on distinct channels) receive into one queue, so
    that one thread can wait for a frame on any of them. A sent frame reaches every other bus
    instance of its channel through that instance's queue, listed in the channel (python-can 4's
    ``VirtualBus.queue`` and ``.channel``); the shared queue replaces each handle's own in its
    channel's list, so each bus still skips its own frames. Returns False, changing nothing, where
    the bus objects are not laid out so (another python-can): each bus keeps its own thread then."""
    channels = [getattr(h, "channel_id", None) for h in handles]
    if len(set(channels)) != len(handles):
        return False
    with can_virtual.channels_lock:
        for h in handles:
            q, members = getattr(h, "queue", None), getattr(h, "channel", None)
            if not (isinstance(members, list) and any(x is q for x in members) and isinstance(q, queue.Queue)):
                return False
        first = handles[0].queue
        shared = type(first)(first.maxsize)
        for h in handles:
            members = h.channel
            members[next(i for i, x in enumerate(members) if x is h.queue)] = shared
            h.queue = shared
    return True
