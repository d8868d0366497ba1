"""The CAN bus backend: MIT-protocol actuators behind the runtime's :class:`~tether.runtime.backend.Backend`.

What goes on the bus, and when::

    CanBackend(...)   nothing is opened. The motor map is validated against the robot (every joint
                      mapped once, ids, torque: where motor t_max x gear is below the robot's tau_max
                      the limit is reduced: ``tau_max``, ``safety_robot``, ``warnings``) and the bus
                      load at the control rate is checked (BusLoadError above the threshold, with the
                      load and what would fit).
    start()           opens every bus and asks each motor for its state with the *exit motor mode*
                      frame (0xFD). That frame turns torque off, so it is safe whatever a previous
                      session left behind, and CubeMars, Damiao and MyActuator answer it with a state
                      reply. Up to ``startup_attempts`` tries of ``startup_timeout_s``. Refuses
                      (:class:`CanStartupError`, buses closed) if a motor is silent, reports an error,
                      or reads outside its joint limits. No command frame has been sent then.
    first write()     enables: enter motor mode (0xFC) to every motor, the replies checked again
                      (silent, error, not enabled, outside limits, a round trip above
                      max_reply_age: exit motor mode to all and a BackendFault; no command is sent),
                      then the first command follows within microseconds (an unbraked arm must not
                      wait at zero torque). The handshake has its own timeout
                      (``startup_timeout_s``): ``enabled_now`` tells the control tick, which starts
                      the layer's watchdog after it. Enabling happens here and not in start() because the control loop
                      warms up for ~1 s (numba, policy) between start() and its first tick: an enabled
                      MIT motor would hold zero torque all that time (an unbraked arm falls) and a
                      motor with a CAN timeout configured would trip.
    each tick         read() drains replies that came after the last deadline and returns every
                      motor's newest reading; write(tau) sends every command (torque mode: p = v =
                      kp = kd = 0, t = direction * tau / gear), then collects replies until
                      ``tick start + reply_deadline_fraction * period`` (the tick starts at read()).
    stop()            zero torque to the motors, exit motor mode, close the buses and the CAN log.
                      Idempotent and never raises (it also runs on exceptions and after Ctrl-C: the
                      control loop calls it in a ``finally``).

Quantisation. The firmware floors (``u = floor((x - lo) / step)``), so the backend rounds what it
sends (half a step added before encoding) and takes every reading at the middle of its step: a
motor at rest reads 0 rad/s, not -step/2 (-0.012 rad/s for an AK80-9, above the safety layer's
0.01 rad/s rest threshold: a stop would never reach rest).

Staleness and faults. A motor that has not answered by the deadline is stale for the tick and keeps
its last reading (libfranka reuses the last command the same way); after more than ``stale_ticks``
consecutive stale ticks it is a fault. Faults found while collecting -- that, an error status
(Damiao status nibble, AK / MyActuator error byte), a reply outside the joint limits or a saturated
velocity reading, an encoder whose position stops agreeing with its velocity (stuck), an error frame
or a python-can error (bus-off, send failure) -- are raised as :class:`BackendFault` naming the joint
(``motor``) from write(), after every command of the tick is on the bus; the control loop turns it
into the safety layer's fault stop. read() never raises a fault: the layer keeps getting states for
its controlled stop, and each fault is raised once. A faulted motor's reading is never trusted
again: from its fault on it reads its last good reading, at rest (:attr:`untrusted` says which; the
control tick tells the layer, ``SafetyLayer.mark_unknown``). Reply latency: MIT replies carry no
sequence number, so it is measured where it shows, the enable handshake's round trip and the first
reply to a command (a reply ``max_reply_age`` or more after its command is a fault); a motor over its
map's ``temperature_max`` (reply bytes 6/7) is a fault, one over ``temperature_warn`` a warning.

MIT actuators have no holding brake: a faulted motor, and every motor while ``write(tau,
brake=True)`` (the layer's category 0/1 end), gets motor-side damping: kp = 0, kd = ``stop_kd``
(joint side; default half the motor's kd range, at most tau_max / v_max so that up to v_max the
damping torque stays inside the layer's torque limit) with ``tau`` as feed-forward. Stop category
2 (the CAN default for faults) holds the healthy joints with gravity compensation.

Reduced torque limits reach the safety layer through :attr:`CanBackend.safety_robot`: a copy of the
robot (own Pinocchio data) whose ``limits.tau_max`` is the reduced one; build the layer with it
(``SafetyLayer(backend.safety_robot, ...)``) and :meth:`CanBackend.check_layer` refuses a layer
allowed more torque than the motors give. Per-joint reduction cannot be expressed with SafetyConfig's
single ``torque_derating`` fraction without derating every joint.

Deterministic mode: with ``sync`` (a :class:`~.sync.LockStep` from a lock-step HIL simulator) the
deadline is in simulated time: write() waits until the simulator has finished the batch, then takes
what is on the bus, so results do not depend on machine load; ``time`` is then simulated time.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from tether.robots.errors import TetherError
from tether.runtime.backend import Backend, BackendFault, BackendStateError, JointState

from .frames import Payload, open_can_logger
from .mit import (
    MIT_FRAME_BYTES,
    MotorReply,
    PositionUnwrapper,
    ReplyError,
    SpecialFrame,
    TorqueCommandEncoder,
    decode_reply,
    encode_command,
    special_frame,
)
from .motor_map import BusConfig, JointMotor, MapValidation, MotorMap
from .sync import LockStep
from .udp import open_bus

if TYPE_CHECKING:
    from tether.robots import Robot

__all__ = [
    "CAN_LOG_SUFFIXES",
    "CanBackend",
    "CanBackendError",
    "CanStartupError",
    "MotorStats",
    "default_bus_factory",
]

CAN_LOG_SUFFIXES = (".blf", ".asc")
MODES = ("torque", "impedance")
#: consecutive fresh readings kept per motor for the encoder check (ring length, ticks)
_RING = 1024
#: a reading older than this many periods is late (a motor map's ``max_reply_age`` overrides it)
DEFAULT_MAX_REPLY_AGE_PERIODS = 5
#: the encoder check's allowance for position noise: this many standard deviations of a difference of two readings
_NOISE_SIGMAS = 6.0

BusFactory = Callable[[BusConfig], can.BusABC]


class CanBackendError(TetherError):
    """A CAN backend argument that cannot work (mode, deadline, log path, ...)."""


class CanStartupError(CanBackendError):
    """start() refused to enable: ``motor`` (joint name, or None for a bus) and ``reason``. Nothing was
    enabled and every bus is closed again."""

    def __init__(self, reason: str, motor: str | None = None) -> None:
        self.reason = reason
        self.motor = motor
        super().__init__(f"{motor}: {reason}" if motor else reason)


def default_bus_factory(bus: BusConfig) -> can.BusABC:
    """``can.Bus(**bus.bus_kwargs())`` (``udp_multicast`` kept on this host: :func:`.udp.open_bus`)."""
    return open_bus(bus)


@dataclass
class MotorStats:
    """Per-motor counters of a run."""

    frames_sent: int = 0
    frames_received: int = 0
    missed_replies: int = 0  # command ticks without a reply by the deadline
    late_replies: int = 0  # of those, replies that came after the deadline (before the next read)
    bad_frames: int = 0  # replies that could not be decoded
    max_stale_ticks: int = 0  # longest run of consecutive missed replies
    reply_us: list[float] = field(default_factory=list)  # per tick: first command sent -> this reply (bus stamps)


@dataclass
class _Motor:
    """One joint's motor with its conversions precomputed and its latest reading (joint side)."""

    index: int
    jm: JointMotor
    bus: int
    describe: str
    lo: float  # joint limits (rad), with the tolerance
    hi: float
    q_min: float
    q_max: float
    t_per_tau: float  # motor Nm per joint Nm: direction / gear
    v_sat: float  # |v_motor| at or above this reads as saturated (rad/s, motor side)
    unwrapper: PositionUnwrapper
    half: tuple[float, float, float, float, float]  # half a quantisation step of p, v, kp, kd, t (motor side)
    encode_torque: TorqueCommandEncoder  # torque-mode command frames (p = v = kp = kd = 0)
    stats: MotorStats = field(default_factory=MotorStats)
    q: float = math.nan  # rad
    dq: float = 0.0  # rad/s
    tau: float = 0.0  # Nm
    reply: MotorReply | None = None
    reply_stamp: float = 0.0  # the reply's bus timestamp (s, time.time() epoch on virtual / socketcan)
    fresh: bool = False  # answered since the last command
    missed: bool = False  # missed the last deadline (a reply arriving before the next read is late)
    stale: int = 0  # consecutive command ticks without any reply
    stale_since: int = -1  # batch of the first missed reply of the current run
    faulted: bool = False
    q_good: float = math.nan  # rad: the last reading every check passed (what a faulted motor keeps)
    dq_good: float = 0.0
    tau_good: float = 0.0
    answered_since_fault: bool = False  # a faulted motor that still answers (its drive takes damping)
    stop_kd: float = 0.0  # Nm s/rad motor side: the damping a stop or a fault leaves the motor in
    hot_warned: bool = False
    max_age_ticks: int = 1  # max_reply_age in periods (rounded up)
    first_reply: int = -1  # the batch in which the first reply to a command came
    # encoder check: per batch (mod _RING) the reading q (rad) and the running integral of dq dt (rad)
    enc_batch: list[int] = field(default_factory=lambda: [-1] * _RING)
    enc_epoch: list[int] = field(default_factory=lambda: [-1] * _RING)
    enc_q: list[float] = field(default_factory=lambda: [0.0] * _RING)
    enc_int: list[float] = field(default_factory=lambda: [0.0] * _RING)
    #: the running sum of |dq change| dt / 2 (rad): how far the trapezoid may be from the true integral
    enc_slack: list[float] = field(default_factory=lambda: [0.0] * _RING)
    enc_last: int = -1  # batch of the last entry
    enc_n: int = 0  # epoch: a gap longer than the window starts a new integral
    enc_dq: float = 0.0  # rad/s at the last entry
    enc_t: list[float] = field(default_factory=lambda: [0.0] * _RING)  # s: backend time of each entry


@dataclass
class _Bus:
    config: BusConfig
    index: int
    motors: list[_Motor]
    # reply arbitration id -> (damiao: key is byte 0's low nibble, else byte 0) -> motor
    route: dict[int, tuple[bool, dict[int, _Motor]]]
    handle: can.BusABC | None = None
    fd: bool = False
    error_frames: int = 0
    unknown_frames: int = 0


class CanBackend(Backend):
    """MIT actuators on one or more CAN buses (see the module doc for the whole sequence).

    Args:
        robot: the robot; every vector is in ``robot.joint_names`` order.
        motor_map: a :class:`MotorMap` or the path of its TOML file.
        rate_hz: control rate (Hz): the period of the deadline and the bus-load check.
        stale_ticks: a motor without a reply for more than this many consecutive ticks is a fault.
        reply_deadline_fraction: replies are collected until this fraction of the period after the
            tick started (0 < f < 1).
        mode: "torque" (kp = kd = 0) or "impedance": the motors' own PD with ``stiffness`` (Nm/rad)
            and ``damping`` (Nm s/rad), joint side, around the last reading (target q and dq = the
            reading, so at the instant of the command the torque is exactly the safe one; between
            ticks the motor's fast loop resists deviations from it).
        can_log: a .blf or .asc path: every frame sent and received, readable by ``can.LogReader``
            (:func:`~.frames.read_can_log` also reads an .asc's error frame ids).
        bus_factory: BusConfig -> can.BusABC (default ``can.Bus(**bus.bus_kwargs())``).
        sync: a :class:`LockStep` of a lock-step simulator: simulated-time deadlines (module doc).
        bus_load_threshold: refuse a map whose bus load at ``rate_hz`` is above this fraction.
        startup_timeout_s, startup_attempts: how long each start-up query / enable waits (s), how
            often a silent motor is asked.
        position_tolerance: rad (m) beyond the joint limits a reply may read before it is a fault.
        encoder_window_s, encoder_tolerance: the stuck-encoder check compares the position change over
            the window (s) with the integrated velocity; a difference above the tolerance (rad, plus
            10 % of the integrated motion) is a fault. None disables the check.
        lockstep_timeout_s: with ``sync``, the wall time to wait for the simulator before giving up on
            a batch (its replies count as missed).
        max_events: at most this many events are kept for :meth:`drain_events` (the rest are counted).
    """

    def __init__(self, robot: Robot, motor_map: MotorMap | str | Path, rate_hz: float, *, stale_ticks: int = 20,
                 reply_deadline_fraction: float = 0.6, mode: str = "torque",
                 stiffness: Sequence[float] | np.ndarray | float | None = None,
                 damping: Sequence[float] | np.ndarray | float | None = None,
                 can_log: str | Path | None = None, bus_factory: BusFactory | None = None,
                 sync: LockStep | None = None, bus_load_threshold: float = 0.8, startup_timeout_s: float = 0.05,
                 startup_attempts: int = 3, position_tolerance: float = 0.02,
                 encoder_window_s: float | None = 0.1, encoder_tolerance: float = 0.02,
                 lockstep_timeout_s: float = 5.0, max_events: int = 1000, sensor_noise: float = 0.0,
                 max_reply_age_s: float | None = None) -> None:
        if isinstance(rate_hz, bool) or not isinstance(rate_hz, int | float) or not (
                math.isfinite(rate_hz) and rate_hz > 0):
            raise CanBackendError(f"rate must be > 0 Hz, got {rate_hz!r}")
        if isinstance(stale_ticks, bool) or not isinstance(stale_ticks, int) or stale_ticks < 1:
            raise CanBackendError(f"stale_ticks must be an integer >= 1, got {stale_ticks!r}")
        if not (isinstance(reply_deadline_fraction, int | float) and 0.0 < reply_deadline_fraction < 1.0):
            raise CanBackendError(f"reply_deadline_fraction must be in (0, 1), got {reply_deadline_fraction!r}")
        if mode not in MODES:
            raise CanBackendError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        for name, v in (("startup_timeout_s", startup_timeout_s), ("position_tolerance", position_tolerance),
                        ("sensor_noise", sensor_noise),
                        ("encoder_tolerance", encoder_tolerance), ("lockstep_timeout_s", lockstep_timeout_s)):
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise CanBackendError(f"{name} must be a finite number >= 0, got {v!r}")
        if encoder_window_s is not None and not (isinstance(encoder_window_s, int | float) and encoder_window_s > 0):
            raise CanBackendError(f"encoder_window_s must be > 0 s or None, got {encoder_window_s!r}")
        if not isinstance(startup_attempts, int) or startup_attempts < 1:
            raise CanBackendError(f"startup_attempts must be an integer >= 1, got {startup_attempts!r}")
        self._robot = robot
        self.motor_map = motor_map if isinstance(motor_map, MotorMap) else MotorMap.load(motor_map)
        self.rate_hz = float(rate_hz)
        self.control_dt: float | None = 1.0 / self.rate_hz
        self.stale_ticks = stale_ticks
        self.reply_deadline_fraction = float(reply_deadline_fraction)
        self.mode = mode
        self.sync = sync
        if sync is not None and abs(sync.control_dt - self.control_dt) > 1e-9 * self.control_dt:
            raise CanBackendError(f"lock-step simulator steps {sync.control_dt:g} s per batch, the control period "
                                  f"is {self.control_dt:g} s")
        self.startup_timeout_s = float(startup_timeout_s)
        self.startup_attempts = startup_attempts
        self.position_tolerance = float(position_tolerance)
        self.encoder_tolerance = float(encoder_tolerance)
        self.sensor_noise = float(sensor_noise)
        # a difference of two noisy readings has sqrt(2) x the noise
        self._encoder_allowance = self.encoder_tolerance + _NOISE_SIGMAS * math.sqrt(2.0) * self.sensor_noise
        # a noisy reading of a joint at its limit is no fault: the fault is a reading no noise explains
        self._reading_allowance = self.position_tolerance + _NOISE_SIGMAS * self.sensor_noise
        if max_reply_age_s is None:
            max_reply_age_s = DEFAULT_MAX_REPLY_AGE_PERIODS / self.rate_hz
        if not (isinstance(max_reply_age_s, int | float) and math.isfinite(max_reply_age_s) and max_reply_age_s > 0):
            raise CanBackendError(f"max_reply_age_s must be > 0 s, got {max_reply_age_s!r}")
        self.encoder_ticks = (None if encoder_window_s is None
                              else max(3, min(_RING - 2, round(encoder_window_s * self.rate_hz))))
        self.lockstep_timeout_s = float(lockstep_timeout_s)
        self.bus_factory: BusFactory = bus_factory or default_bus_factory
        self.can_log_path = _check_can_log(can_log)

        # -- the map against the robot, then the bus load (both raise before anything is opened)
        self.validation: MapValidation = self.motor_map.validate_against(robot)
        self.bus_loads: dict[str, float] = self.motor_map.check_bus_load(self.rate_hz, bus_load_threshold)
        nv = robot.nv
        self.tau_max = np.array(self.validation.tau_max, dtype=float)  # Nm, reduced where the motors are weaker
        self.tau_capacity = np.array([j.tau_max_joint for j in self.validation.joints])  # Nm, motor t_max x gear
        self.warnings: list[str] = list(self.validation.warnings)
        self.reduced = bool(np.any(self.tau_max < np.asarray(robot.limits.tau_max) - 1e-12))
        self._safety_robot: Robot | None = None
        k = np.zeros(nv) if stiffness is None else np.broadcast_to(np.asarray(stiffness, dtype=float), (nv,)).copy()
        d = np.zeros(nv) if damping is None else np.broadcast_to(np.asarray(damping, dtype=float), (nv,)).copy()
        if not (np.isfinite(k).all() and np.isfinite(d).all() and (k >= 0).all() and (d >= 0).all()):
            raise CanBackendError("impedance stiffness and damping must be finite and >= 0")
        if mode == "torque" and (k.any() or d.any()):
            raise CanBackendError("stiffness / damping need mode='impedance'")
        self.stiffness, self.damping = k, d

        lim = robot.limits
        buses = list(self.motor_map.buses.values())
        bus_index = {b.name: i for i, b in enumerate(buses)}
        self._motors: list[_Motor] = []
        for i, jm in enumerate(self.validation.joints):
            b = buses[bus_index[jm.bus]]
            desc = (f"{jm.model.name} command id 0x{jm.command_id:03X} reply id 0x{jm.reply_id:03X} on bus "
                    f"{b.name!r} ({b.interface} {b.channel})")
            m = jm.model
            self._motors.append(_Motor(
                index=i, jm=jm, bus=bus_index[jm.bus], describe=desc,
                lo=float(lim.q_min[i]) - self._reading_allowance, hi=float(lim.q_max[i]) + self._reading_allowance,
                q_min=float(lim.q_min[i]), q_max=float(lim.q_max[i]),
                t_per_tau=jm.direction / jm.gear_ratio, v_sat=m.v_max - 1.5 * m.step("v"),
                unwrapper=PositionUnwrapper(m.p_max),
                half=tuple(0.5 * m.step(f) for f in ("p", "v", "kp", "kd", "t")),  # type: ignore[arg-type]
                encode_torque=TorqueCommandEncoder(m), stop_kd=self._stop_kd(jm, i) / jm.gear_ratio**2,
                max_age_ticks=max(1, math.ceil((jm.max_reply_age if jm.max_reply_age is not None else
                                                max_reply_age_s) * self.rate_hz - 1e-9))))
        self._buses: list[_Bus] = []
        for i, b in enumerate(buses):
            ms = [m for m in self._motors if m.bus == i]
            route: dict[int, tuple[bool, dict[int, _Motor]]] = {}
            for m in ms:
                damiao = m.jm.model.maker == "damiao"
                key = m.jm.reply_key[1]
                route.setdefault(m.jm.reply_id, (damiao, {}))[1][key] = m
            self._buses.append(_Bus(config=b, index=i, motors=ms, route=route, fd=b.fd))
        self._bus_names = [b.config.name for b in self._buses]

        self._last_brake = False
        #: True after the write() that enabled the motors (its handshake is no late tick)
        self.enabled_now = False
        self._final_states: dict[str, str] = {}
        self._state = "created"
        self._enabled = False
        self._enable_failed = False
        self._t0 = 0.0
        self._tick = 0  # read() calls since start
        self._current_tick = 0  # the control tick being run (see ``tick``)
        self._batches = 0  # command batches sent
        self._tick_start = 0.0
        self._pending_faults: deque[BackendFault] = deque()
        self._faults: list[dict[str, Any]] = []
        self._events: deque[tuple[int, float, str, str]] = deque()
        self._events_dropped = 0
        self.max_events = int(max_events)
        self._cycles_us: list[float] = []
        self._brake_ticks = 0
        self._skipped_periods = 0
        self._logger: can.Listener | None = None
        self._logged_frames = 0
        self._positions = np.zeros(nv)
        self._dq = np.zeros(nv)
        self._tau = np.zeros(nv)
        self._shutdown: dict[str, Any] = {}

    def _stop_kd(self, jm: JointMotor, i: int) -> float:
        """Joint-side stop damping (Nm s/rad): the map's, else the motor's default capped at tau_max /
        v_max, so that up to v_max the damping torque stays inside the torque limit the layer enforces."""
        if jm.stop_kd is not None:
            return jm.stop_kd
        v_max = float(self._robot.limits.v_max[i])
        cap = float(self.tau_max[i]) / v_max if v_max > 0 else math.inf
        return min(jm.stop_kd_joint, cap)

    # ------------------------------------------------------------------ Backend
    @property
    def robot(self) -> Robot:
        return self._robot

    @property
    def name(self) -> str:
        return "can"

    @property
    def time(self) -> float:
        """Seconds since start: simulated (batches x period) with ``sync``, else wall time."""
        if self.sync is not None:
            return self._batches * self.control_dt  # type: ignore[operator]
        return 0.0 if self._state == "created" else time.perf_counter() - self._t0

    @property
    def started(self) -> bool:
        return self._state == "started"

    @property
    def tick(self) -> int:
        """Index of the current control tick: the command batches written before its read() (the control
        loop's warm-up read writes nothing, so this is the loop's own tick index)."""
        return self._current_tick

    @property
    def enabled(self) -> bool:
        """True once motor mode was entered (the first write), until stop()."""
        return self._enabled

    @property
    def untrusted(self) -> np.ndarray:
        """Per joint: True where the motor faulted (its reading is frozen at the last good one and
        must not be trusted; see ``SafetyLayer.mark_unknown``)."""
        return np.array([m.faulted for m in self._motors], dtype=bool)

    def motor_states(self) -> dict[str, str]:
        """What each motor is doing now, by joint: ``torque`` (commanded), ``damping`` (MIT kp = 0,
        kd = stop_kd: a faulted motor that still answers, or every motor while the brake is engaged),
        ``error: ...`` (it reports an error: its drive is off, the joint is free) or ``silent`` (no
        answer since its fault: no torque can be assumed, the joint is free)."""
        out = {}
        for m in self._motors:
            r = m.reply
            if not self._enabled:
                state = "off"
            elif m.faulted and r is not None and not r.ok and m.answered_since_fault:
                state = f"error: {r.status_text} (drive off, joint free)"
            elif m.faulted and not m.answered_since_fault:
                state = "silent (no answer since its fault: joint free)"
            elif m.faulted or self._last_brake:
                state = f"damping (kd {m.stop_kd * m.jm.gear_ratio**2:g} Nm s/rad)"
            else:
                state = "torque"
            out[m.jm.joint] = state
        return out

    def set_control_period(self, dt: float) -> None:
        """The loop's period (s) must be the one the backend was built for (deadline, bus load)."""
        if abs(dt - self.control_dt) > 1e-9 * dt:  # type: ignore[operator]
            raise CanBackendError(f"control period {dt:g} s differs from the CAN backend's {self.control_dt:g} s "
                                  f"({self.rate_hz:g} Hz)")

    def advance(self, periods: int) -> None:
        """An overrun skipped ``periods`` periods: the motors hold their last command by themselves."""
        self._skipped_periods += max(0, int(periods))

    @property
    def safety_robot(self) -> Robot:
        """The robot to build the SafetyLayer with: the robot itself, or a copy whose ``limits.tau_max``
        is reduced to what the motors deliver (see the module doc)."""
        if not self.reduced:
            return self._robot
        if self._safety_robot is None:
            from tether.robots import JointLimits

            r = self._robot.copy()
            lim = self._robot.limits
            tau = np.minimum(np.asarray(lim.tau_max, dtype=float), self.tau_max)
            tau.setflags(write=False)
            r.limits = JointLimits(q_min=lim.q_min, q_max=lim.q_max, v_max=lim.v_max, tau_max=tau)
            self._safety_robot = r
        return self._safety_robot

    def check_layer(self, layer: Any) -> None:
        """Refuse a safety layer allowed more torque than the motors deliver (``layer.tau_max``, Nm)."""
        over = np.asarray(layer.tau_max, dtype=float) > self.tau_capacity * (1 + 1e-9)
        if over.any():
            i = int(np.argmax(over))
            raise CanBackendError(f"the safety layer allows {self._robot.joint_names[i]} {layer.tau_max[i]:g} Nm, its "
                                  f"motor gives {self.tau_capacity[i]:g} Nm: build the layer with "
                                  "CanBackend.safety_robot")

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        if self._state == "started":
            raise BackendStateError("CanBackend.start: already started")
        if self._state == "stopped":
            raise BackendStateError("CanBackend.start: a stopped CAN backend cannot be restarted; build a new one")
        try:
            self._open()
            self._t0 = time.perf_counter()
            self._query()
        except BaseException:
            self._close()
            self._state = "stopped"
            raise
        self._state = "started"
        for w in self.warnings:
            self._event("WARN", f"can: {w}")

    def _open(self) -> None:
        if self.can_log_path is not None:
            self.can_log_path.parent.mkdir(parents=True, exist_ok=True)
            try:
                self._logger = open_can_logger(self.can_log_path)
            except (OSError, ValueError) as exc:
                raise CanBackendError(f"CAN log {self.can_log_path}: {exc}") from None
        for b in self._buses:
            try:
                b.handle = self.bus_factory(b.config)
            except (can.CanError, OSError, ValueError, ImportError) as exc:
                c = b.config
                raise CanStartupError(f"cannot open bus {c.name!r} ({c.interface} channel {c.channel!r}): {exc}; "
                                      "nothing was enabled") from None

    def _query(self) -> None:
        """State of every motor via exit motor mode (torque off), then the start-up checks."""
        ms = self._motors
        for m in ms:
            m.reply, m.fresh = None, False
        silent = list(ms)
        for _ in range(self.startup_attempts):
            self._send_special(silent, SpecialFrame.EXIT_MOTOR_MODE)
            self._collect_until(time.perf_counter() + self.startup_timeout_s, silent)
            silent = [m for m in ms if m.reply is None]
            if not silent:
                break
        if silent:
            m = silent[0]
            more = f" (also silent: {', '.join(x.jm.joint for x in silent[1:])})" if len(silent) > 1 else ""
            raise CanStartupError(f"no reply to {self.startup_attempts} state queries of "
                                  f"{self.startup_timeout_s * 1e3:g} ms ({m.describe}); check power, wiring, ids "
                                  f"and bitrate; nothing was enabled{more}", m.jm.joint)
        self._check_startup_replies("state query")
        for m in ms:
            m.fresh = False
            m.q_good, m.dq_good, m.tau_good = m.q, m.dq, m.tau
        self._publish()

    def _check_startup_replies(self, what: str) -> None:
        for m in self._motors:
            r = m.reply
            assert r is not None
            if not r.ok:
                raise CanStartupError(f"reports {r.status_text} (status 0x{r.status:X}) in its reply to the {what} "
                                      f"({m.describe}); clear the error before enabling; nothing was enabled",
                                      m.jm.joint)
            if not m.lo <= m.q <= m.hi:
                raise CanStartupError(f"reads {m.q:.4f} rad, outside its joint limits [{m.q_min:.4f}, {m.q_max:.4f}] "
                                      f"rad ({m.describe}); move it inside (or check zero_offset, direction and "
                                      "gear_ratio in the motor map); nothing was enabled", m.jm.joint)

    def _enable(self) -> None:
        """Enter motor mode everywhere and check the replies; on any problem exit motor mode again."""
        ms = self._motors
        for m in ms:
            m.reply, m.fresh = None, False
        self._enabled = True  # from here on stop() exits motor mode
        # the round trip of the handshake is the reply latency (MIT replies carry no sequence number:
        # a constant latency of a few periods is invisible once commands stream); a slow one is asked
        # again, as a scheduling hiccup must not refuse a healthy bus
        age = {m.index: math.inf for m in ms}
        for _ in range(self.startup_attempts):
            sent = time.time()
            for m in ms:
                m.reply, m.fresh = None, False
            self._send_special(ms, SpecialFrame.ENTER_MOTOR_MODE)
            self._collect_until(time.perf_counter() + self.startup_timeout_s, ms)
            for m in ms:
                if m.reply is not None:
                    a = m.reply_stamp - sent
                    age[m.index] = min(age[m.index], a if -10.0 < a < 10.0 else 0.0)  # another epoch: no age
            if self.sync is not None or all(age[m.index] <= m.max_age_ticks * self.control_dt for m in ms):  # type: ignore[operator]
                break
        problem: tuple[str, str] | None = None
        for m in ms:
            r = m.reply
            limit = m.max_age_ticks * self.control_dt  # type: ignore[operator]
            if r is not None and self.sync is None and age[m.index] > limit:
                problem = (m.jm.joint, f"answered enter motor mode after {age[m.index] * 1e3:.1f} ms at best of "
                                       f"{self.startup_attempts}, above max_reply_age {limit * 1e3:g} ms: every "
                                       f"reading would be that old ({m.describe})")
            elif r is None:
                problem = (m.jm.joint, f"no reply to enter motor mode within {self.startup_timeout_s * 1e3:g} ms "
                                       f"({m.describe})")
            elif not r.ok:
                problem = (m.jm.joint, f"reports {r.status_text} (status 0x{r.status:X}) on enabling ({m.describe})")
            elif r.enabled is False:
                problem = (m.jm.joint, f"did not enable: reports {r.status_text} ({m.describe})")
            elif not m.lo <= m.q <= m.hi:
                problem = (m.jm.joint, f"reads {m.q:.4f} rad on enabling, outside its joint limits "
                                       f"[{m.q_min:.4f}, {m.q_max:.4f}] rad ({m.describe})")
            if problem:
                break
        for m in ms:
            m.fresh = False
        if problem is not None:
            self._send_special(ms, SpecialFrame.EXIT_MOTOR_MODE)
            self._enabled = False
            self._enable_failed = True
            for m in ms:
                m.faulted = True
            self._publish()
            joint, reason = problem
            self._faults.append({"tick": self._current_tick, "motor": joint, "reason": reason})
            raise BackendFault(f"{reason}; motor mode exited on every motor, no command was sent", joint)
        self._publish()

    # ------------------------------------------------------------------ tick
    def read(self) -> JointState:
        if self._state != "started":
            raise BackendStateError(f"CanBackend.read: backend is {self._state}, call start() first")
        self._tick_start = time.perf_counter()
        self._tick += 1
        self._current_tick = self._batches
        if self._batches:
            late = self._drain()
            if late:
                for m in late:
                    if m.missed:
                        m.missed = False
                        m.stats.late_replies += 1
                    self._end_stale(m)
                    self._check_first_reply(m, late=True)
                self._check_fresh(self._batches, late)
                self._publish()
        return JointState(self._robot.configuration(self._positions), self._dq.copy(), self._tau.copy(),
                          self.time)

    def write(self, tau: np.ndarray, brake: bool = False) -> None:
        if self._state != "started":
            raise BackendStateError(f"CanBackend.write: backend is {self._state}, call start() first")
        tau = np.asarray(tau, dtype=float)
        nv = self._robot.nv
        if tau.shape != (nv,) or not np.isfinite(tau).all():
            if self._enabled:
                self._send_commands(np.zeros(nv), torque_only=True)
            raise BackendFault(f"refused torque command of shape {tau.shape} (finite: {bool(np.isfinite(tau).all())});"
                               " sent zero torque")
        if brake:
            self._brake_ticks += 1
        self._last_brake = brake
        self.enabled_now = False
        if not self._enabled:
            if self._enable_failed:
                return  # enabling failed: the motors stay off
            self._enable()
            self.enabled_now = True
        t_first = time.time()
        self._send_commands(tau, damp_all=brake)
        self._collect_batch(t_first)
        if self._pending_faults:
            fault = self._pending_faults.popleft()
            fault.sent = True  # every command of the tick is on the bus: the monitor checks what was sent
            raise fault

    def _send_commands(self, tau: np.ndarray, *, torque_only: bool = False, damp_all: bool = False) -> None:
        """One command per motor: torque (or impedance) mode; motor-side damping (kp = 0, kd = stop_kd,
        the torque as feed-forward) for a faulted motor and, with ``damp_all``, for every motor."""
        ms = self._motors
        for m in ms:
            m.fresh = False
        imp = self.mode == "impedance" and not torque_only
        stamp = time.time()
        for b in self._buses:
            for m in b.motors:
                jm = m.jm
                hp, hv, hkp, hkd, ht = m.half
                t = float(tau[m.index]) * m.t_per_tau + ht  # + half a step: the firmware floors, so this rounds
                if damp_all or m.faulted:
                    data = encode_command(jm.model, 0.0, 0.0, 0.0, m.stop_kd + hkd, t)
                elif imp:
                    g, dirn = jm.gear_ratio, jm.direction
                    p = dirn * (m.q - jm.zero_offset) * g
                    data = encode_command(jm.model, _wrap(p, jm.model.p_max) + hp, dirn * m.dq * g + hv,
                                          self.stiffness[m.index] / g**2 + hkp, self.damping[m.index] / g**2 + hkd, t)
                else:
                    data = m.encode_torque(t)
                msg = can.Message(arbitration_id=jm.command_id, data=Payload(data), is_extended_id=False, is_fd=b.fd,
                                  bitrate_switch=b.fd, timestamp=stamp, channel=b.index, is_rx=False)
                self._send(b, msg, m)
        self._batches += 1

    def _send(self, b: _Bus, msg: can.Message, m: _Motor | None) -> None:
        try:
            b.handle.send(msg, timeout=0.002)  # type: ignore[union-attr]
        except can.CanError as exc:
            who = m.jm.joint if m is not None else ", ".join(x.jm.joint for x in b.motors)
            self._queue_fault(f"bus {b.config.name!r}: send failed ({exc})", who)
            return
        if m is not None:
            m.stats.frames_sent += 1
        if self._logger is not None:
            self._logger.on_message_received(msg)
            self._logged_frames += 1

    def _send_special(self, motors: Sequence[_Motor], kind: SpecialFrame) -> None:
        stamp = time.time()
        for m in motors:
            b = self._buses[m.bus]
            msg = can.Message(arbitration_id=m.jm.command_id, data=Payload(special_frame(kind)), is_extended_id=False,
                              is_fd=b.fd, bitrate_switch=b.fd, timestamp=stamp, channel=b.index, is_rx=False)
            self._send(b, msg, m)

    def _collect_batch(self, t_first: float) -> None:
        """Replies to the batch just sent, until the deadline; then staleness and the checks."""
        ms = self._motors
        if self.sync is not None:
            if not self.sync.wait(self._batches, self.lockstep_timeout_s):
                self._event("WARN", f"can: lock-step simulator did not finish batch {self._batches} within "
                                    f"{self.lockstep_timeout_s:g} s")
            self._drain()
            self.sync.deadline_passed(self._batches)
        else:
            deadline = self._tick_start + self.reply_deadline_fraction * self.control_dt  # type: ignore[operator]
            self._collect_until(deadline, ms)
        batch = self._batches
        last = 0.0
        complete = True
        timed = self.sync is None
        for m in ms:
            if m.fresh:
                last = max(last, m.reply_stamp)
                if timed:
                    m.stats.reply_us.append((m.reply_stamp - t_first) * 1e6)
                self._end_stale(m)
                self._check_first_reply(m, late=False)
                continue
            complete = False
            m.missed = True
            m.stats.missed_replies += 1
            if m.stale == 0:
                m.stale_since = batch
            m.stale += 1
            m.stats.max_stale_ticks = max(m.stats.max_stale_ticks, m.stale)
            if m.stale > self.stale_ticks and not m.faulted:
                self._fault(m, f"no reply for {m.stale} consecutive ticks (stale_ticks {self.stale_ticks}) since "
                               f"tick {m.stale_since - 1} ({m.describe})")
        if complete and self.sync is None and last > 0:
            c = (last - t_first) * 1e6
            if -1e5 < c < 1e6:  # a device clock on another epoch: no cycle time rather than a wrong one
                self._cycles_us.append(max(c, 0.0))
        self._check_fresh(batch, ms)
        self._publish()

    def _check_first_reply(self, m: _Motor, late: bool) -> None:
        """The reply latency, from the first reply to a command: MIT replies carry no sequence number,
        so once commands stream a constant latency reads as on-time replies; the first one shows it."""
        if m.first_reply >= 0:
            return
        m.first_reply = self._batches
        lag = self._batches - 1 + (1 if late else 0)  # periods from the first command (batch 1)
        if lag > m.max_age_ticks and not m.faulted:
            limit = m.max_age_ticks * self.control_dt * 1e3  # type: ignore[operator]
            self._fault(m, f"replies late: the first reply to a command came {lag} periods after it, above "
                           f"max_reply_age {limit:g} ms ({m.describe})")

    def _end_stale(self, m: _Motor) -> None:
        if m.stale:
            if not m.faulted:
                n = m.stale
                self._event("WARN", f"can: {m.jm.joint}: {n} repl{'y' if n == 1 else 'ies'} missed from tick "
                                    f"{m.stale_since - 1}, held its last reading")
            m.stale = 0

    def _collect_until(self, deadline: float, motors: Sequence[_Motor]) -> None:
        """Receive on every bus until each of ``motors`` has answered or ``deadline`` (perf_counter s)."""
        waiting = {m.index for m in motors if not m.fresh}
        pc = time.perf_counter
        while waiting:
            got = False
            # only the buses that still owe replies: an empty poll costs python-can a queue.Empty
            # exception (time under the GIL that the simulated motors also need); frames on the others
            # are taken at the next read()
            owing = {self._motors[i].bus for i in waiting}
            for b in self._buses:
                if b.index not in owing:
                    continue
                h = b.handle
                while True:
                    try:
                        msg = h.recv(0.0)  # type: ignore[union-attr]
                    except can.CanError as exc:
                        self._bus_fault(b, f"receive failed ({exc})")
                        msg = None
                    if msg is None:
                        break
                    got = True
                    m = self._on_frame(b, msg)
                    if m is not None:
                        waiting.discard(m.index)
            if not waiting:
                return
            remaining = deadline - pc()
            if remaining <= 0:
                return
            if got:
                continue
            # block on the first bus that still owes replies, until a frame or the deadline: every frame
            # wakes us and the loop above drains the owing buses, so the others wait at most one frame
            b = self._buses[min(owing)]
            try:
                msg = b.handle.recv(remaining)  # type: ignore[union-attr]
            except can.CanError as exc:
                self._bus_fault(b, f"receive failed ({exc})")
                return
            if msg is not None:
                m = self._on_frame(b, msg)
                if m is not None:
                    waiting.discard(m.index)

    def _drain(self) -> list[_Motor]:
        """Everything already received; returns the motors it updated."""
        out: list[_Motor] = []
        for b in self._buses:
            while True:
                try:
                    msg = b.handle.recv(0.0)  # type: ignore[union-attr]
                except can.CanError as exc:
                    self._bus_fault(b, f"receive failed ({exc})")
                    break
                if msg is None:
                    break
                m = self._on_frame(b, msg)
                if m is not None:
                    out.append(m)
        return out

    def _on_frame(self, b: _Bus, msg: can.Message) -> _Motor | None:
        """Route and decode one received frame; returns the motor it updated."""
        if self._logger is not None:
            msg.channel = b.index
            self._logger.on_message_received(msg)
            self._logged_frames += 1
        if msg.is_error_frame:
            b.error_frames += 1
            self._bus_fault(b, f"error frame on the bus (id 0x{msg.arbitration_id:X}, data {bytes(msg.data).hex()})")
            return None
        if msg.is_remote_frame or msg.is_extended_id:
            b.unknown_frames += 1
            return None
        entry = b.route.get(msg.arbitration_id)
        data = bytes(msg.data)
        if entry is None or not data:
            b.unknown_frames += 1
            return None
        damiao, table = entry
        m = table.get(data[0] & 0x0F if damiao else data[0])
        if m is None:
            b.unknown_frames += 1
            return None
        if len(data) > MIT_FRAME_BYTES and msg.is_fd and not any(data[MIT_FRAME_BYTES:]):
            data = data[:MIT_FRAME_BYTES]
        try:
            r = decode_reply(m.jm.model, data, check_status=False)
        except ReplyError as exc:
            m.stats.bad_frames += 1
            if m.stats.bad_frames <= 3:
                self._event("WARN", f"can: {m.jm.joint}: bad reply frame {data.hex(' ')}: {exc}")
            return None
        m.stats.frames_received += 1
        m.reply = r
        m.reply_stamp = msg.timestamp
        m.fresh = True
        if m.faulted:  # a faulted reading is never trusted again: q, dq and tau stay the last good ones
            m.answered_since_fault = True
            return m
        # the firmware floors: the middle of the step is the unbiased reading (at rest v reads 0, not -step/2)
        hp, hv, _, _, ht = m.half
        p = m.unwrapper.update(r.position + hp)
        jm = m.jm
        m.q = jm.direction * p / jm.gear_ratio + jm.zero_offset
        m.dq = jm.direction * (r.velocity + hv) / jm.gear_ratio
        m.tau = jm.direction * jm.gear_ratio * (r.torque + ht)
        return m

    def _check_fresh(self, batch: int, motors: Sequence[_Motor]) -> None:
        """Error status, limits, saturation and the encoder check on fresh readings (of ``batch``)."""
        ew = self.encoder_ticks
        t = self._reading_time(batch) if ew is not None else 0.0  # one clock read for the batch's readings
        for m in motors:
            if not m.fresh or m.faulted:
                continue
            r = m.reply
            assert r is not None
            if not r.ok:
                self._fault(m, f"reports {r.status_text} (status 0x{r.status:X}) ({m.describe})")
                continue
            if not m.lo <= m.q <= m.hi:
                self._fault(m, f"reply outside the joint limits: {m.q:.4f} rad not in [{m.q_min:.4f}, {m.q_max:.4f}] "
                               f"(tolerance {self._reading_allowance:g} rad) ({m.describe})")
                continue
            warn, top = m.jm.temperature_limits
            hot = max(r.temperature, r.rotor_temperature or -math.inf)
            if hot >= top:
                self._fault(m, f"over-temperature: {hot:.0f} degC >= temperature_max {top:g} degC ({m.describe})")
                continue
            if hot >= warn and not m.hot_warned:
                m.hot_warned = True
                self._event("WARN", f"can: {m.jm.joint}: temperature {hot:.0f} degC >= temperature_warn {warn:g} degC "
                                    f"(a stop at {top:g} degC)")
            if abs(r.velocity) >= m.v_sat:
                self._fault(m, f"velocity reading saturated at {r.velocity:+.2f} rad/s (motor range +-"
                               f"{m.jm.model.v_max:g} rad/s): the joint moves faster than it can report ({m.describe})")
                continue
            if ew is not None:
                self._encoder_check(m, batch, ew, t)
            if not m.faulted:
                m.q_good, m.dq_good, m.tau_good = m.q, m.dq, m.tau

    def _encoder_check(self, m: _Motor, batch: int, window: int, t: float) -> None:
        """Position change over ``window`` batches vs the trapezoid integral of the velocity readings
        (a stuck or jumping encoder breaks it; quantisation and the configured sensor noise stay below,
        and the tolerance widens by how unsure the trapezoid is where the velocity changes fast).
        The integral runs over the backend's time ``t`` (s) of the batch's readings, so periods skipped
        after an overrun count."""
        last = m.enc_last
        if batch == last:
            return  # a second reading within one batch: the first one is in the ring
        if last < 0 or batch - last > window:
            m.enc_n += 1  # start over after a long gap: no integral across it
            integral = slack = 0.0
        else:
            j = last % _RING
            step = t - m.enc_t[j]
            integral = m.enc_int[j] + 0.5 * (m.enc_dq + m.dq) * step
            # a velocity that changes a lot between readings (a loop that rings, readings late on a
            # busy machine) leaves the trapezoid unsure by up to half the change times the step
            slack = m.enc_slack[j] + 0.5 * abs(m.dq - m.enc_dq) * step
        i = batch % _RING
        m.enc_batch[i], m.enc_epoch[i], m.enc_q[i], m.enc_int[i], m.enc_t[i] = batch, m.enc_n, m.q, integral, t
        m.enc_slack[i] = slack
        m.enc_last, m.enc_dq = batch, m.dq
        k = (batch - window) % _RING
        if m.enc_batch[k] != batch - window or m.enc_epoch[k] != m.enc_n:
            return
        moved = m.q - m.enc_q[k]
        expected = integral - m.enc_int[k]
        tolerance = self._encoder_allowance + slack - m.enc_slack[k]
        if abs(moved - expected) > tolerance + 0.1 * abs(expected):
            self._fault(m, f"encoder inconsistent (stuck?): position moved {moved:+.4f} rad in "
                           f"{(t - m.enc_t[k]) * 1e3:.0f} ms while its velocity integrates to "
                           f"{expected:+.4f} rad (tolerance {tolerance:.4f} rad) ({m.describe})")

    def _reading_time(self, batch: int) -> float:
        """Backend time (s) of a reading of ``batch``: simulated, or wall time with the skipped periods."""
        if self.sync is not None:
            return batch * self.control_dt  # type: ignore[operator]
        return time.perf_counter() - self._t0

    def _publish(self) -> None:
        for m in self._motors:
            self._positions[m.index] = m.q
            self._dq[m.index] = m.dq
            self._tau[m.index] = m.tau

    # ------------------------------------------------------------------ faults and events
    def _mark_faulted(self, m: _Motor) -> None:
        """From now on the motor's reading is its last good one, at rest (never the faulted reply)."""
        m.faulted = True
        m.q, m.dq, m.tau = m.q_good, 0.0, m.tau_good

    def _fault(self, m: _Motor, reason: str) -> None:
        self._mark_faulted(m)
        self._faults.append({"tick": self._current_tick, "motor": m.jm.joint, "reason": reason})
        self._queue_fault(reason, m.jm.joint)

    def _queue_fault(self, reason: str, motor: str | None) -> None:
        self._pending_faults.append(BackendFault(reason, motor))

    def _bus_fault(self, b: _Bus, reason: str) -> None:
        live = [m for m in b.motors if not m.faulted]
        if not live:
            return
        for m in live:
            self._mark_faulted(m)
        who = ", ".join(m.jm.joint for m in b.motors)
        text = f"bus {b.config.name!r} ({b.config.interface} {b.config.channel}): {reason}"
        self._faults.append({"tick": self._current_tick, "motor": who, "reason": text})
        self._queue_fault(text, who)

    def _event(self, level: str, text: str) -> None:
        if len(self._events) >= self.max_events:
            self._events_dropped += 1
            return
        self._events.append((self._current_tick, self.time, level, text))

    def drain_events(self) -> list[tuple[int, float, str, str]]:
        """CAN events since the last call: (tick, backend time s, level, text); for a recorder."""
        out = list(self._events)
        self._events.clear()
        return out

    def report_fault(self, reason: str, motor: str | None = None) -> None:
        """A fault seen off the bus (a HIL harness: the simulated motors' process ended), raised from the
        next write() as the bus's own faults are. Safe from another thread (deque and list appends)."""
        self._faults.append({"tick": self._current_tick, "motor": motor, "reason": reason})
        self._queue_fault(reason, motor)

    @property
    def faults(self) -> list[dict[str, Any]]:
        """Every fault so far: {tick, motor, reason}."""
        return list(self._faults)

    # ------------------------------------------------------------------ stop
    def stop(self) -> None:
        """Zero torque, exit motor mode, close the buses and the log. Idempotent, never raises."""
        if self._state == "stopped":
            return
        was = self._state
        self._state = "stopped"
        if was != "started":
            self._close()
            return
        with contextlib.suppress(Exception):
            self._final_states = self.motor_states()  # what the run's stop left each motor in
            self._event("INFO", "can: final state: " + "; ".join(f"{k} {v}" for k, v in self._final_states.items()))
        confirmed = 0
        with contextlib.suppress(Exception):
            if self._enabled:
                self._send_commands(np.zeros(self._robot.nv), torque_only=True)
                self._collect_until(time.perf_counter() + 0.2 * self.control_dt, self._motors)  # type: ignore[operator]
            ms = self._motors
            for m in ms:
                m.reply, m.fresh = None, False
            self._send_special(ms, SpecialFrame.EXIT_MOTOR_MODE)
            self._collect_until(time.perf_counter() + self.startup_timeout_s, ms)
            confirmed = sum(m.reply is not None for m in ms)
            self._shutdown = {"zero_torque": self._enabled, "exit_motor_mode": len(ms), "confirmed": confirmed}
            silent = [m.jm.joint for m in ms if m.reply is None]
            also = f" (silent: {', '.join(silent)})" if silent else ""
            self._event("INFO" if not silent else "WARN",
                        f"can: shutdown: {'zero torque, then ' if self._enabled else ''}exit motor mode sent to "
                        f"{len(ms)} motors, {confirmed} confirmed{also}")
        self._enabled = False
        self._close()

    def _close(self) -> None:
        for b in self._buses:
            if b.handle is not None:
                with contextlib.suppress(Exception):
                    b.handle.shutdown()
                b.handle = None
        if self._logger is not None:
            with contextlib.suppress(Exception):
                self._logger.stop()
            self._logger = None

    # ------------------------------------------------------------------ statistics
    def stats(self) -> dict[str, Any]:
        """The ``can`` object of the HIL / deploy JSON (per-motor counters by joint name)."""
        ms = self._motors
        names = [m.jm.joint for m in ms]
        missed = sum(m.stats.missed_replies for m in ms)
        expected = self._command_ticks * len(ms)
        cyc = np.asarray(self._cycles_us)
        cycle = None
        if len(cyc) and self.sync is None:
            p50, p99 = np.percentile(cyc, [50, 99])
            cycle = {"p50": float(p50), "p99": float(p99), "max": float(cyc.max())}
        return {
            "reply_us": {n: _p50_p99(m.stats.reply_us) for n, m in zip(names, ms, strict=True)},
            "frames_sent": {n: m.stats.frames_sent for n, m in zip(names, ms, strict=True)},
            "frames_received": {n: m.stats.frames_received for n, m in zip(names, ms, strict=True)},
            "missed_replies": {n: m.stats.missed_replies for n, m in zip(names, ms, strict=True)},
            "late_replies": {n: m.stats.late_replies for n, m in zip(names, ms, strict=True)},
            "max_stale_ticks": {n: m.stats.max_stale_ticks for n, m in zip(names, ms, strict=True)},
            "missed_reply_fraction": missed / expected if expected else 0.0,
            "command_ticks": self._command_ticks,
            "cycle_us": cycle,
            "bus_load": dict(self.bus_loads),
            "tau_max": {n: float(t) for n, t in zip(names, self.tau_max, strict=True)},
            "warnings": list(self.warnings),
            "faults": self.faults,
            "unknown_frames": {b.config.name: b.unknown_frames for b in self._buses},
            "error_frames": {b.config.name: b.error_frames for b in self._buses},
            "brake_ticks": self._brake_ticks,
            "skipped_periods": self._skipped_periods,
            "can_log": str(self.can_log_path) if self.can_log_path else None,
            "logged_frames": self._logged_frames,
            "shutdown": dict(self._shutdown),
            "final_state": dict(self._final_states) or self.motor_states(),
            "deterministic": self.sync is not None,
        }

    @property
    def _command_ticks(self) -> int:
        """Command batches sent while running (the shutdown's zero-torque batch excluded)."""
        return self._batches - (1 if self._shutdown.get("zero_torque") else 0)


def _p50_p99(x: list[float]) -> dict[str, float] | None:
    """p50 / p99 of the plausible values (a device clock on another epoch gives none)."""
    a = np.asarray(x)
    a = a[(a > -1e5) & (a < 1e6)]
    if not len(a):
        return None
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": float(p50), "p99": float(p99)}


def _wrap(p: float, p_max: float) -> float:
    return (p + p_max) % (2.0 * p_max) - p_max


def _check_can_log(path: str | Path | None) -> Path | None:
    if path is None:
        return None
    p = Path(path).expanduser()
    if p.suffix.lower() not in CAN_LOG_SUFFIXES:
        raise CanBackendError(f"CAN log {str(path)!r} must end in {' or '.join(CAN_LOG_SUFFIXES)}")
    if p.is_dir():
        raise CanBackendError(f"CAN log {str(path)!r} is a directory")
    return p
