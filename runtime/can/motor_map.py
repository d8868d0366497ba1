"""Per-robot motor map: which MIT motor drives which joint, on which CAN bus, and how.

A map is a TOML file (shipped ones live in ``runtime/motors/``)::

    [robot]
    name = "panda"

    [[bus]]
    name = "can0"
    interface = "virtual"          # any python-can interface: socketcan, pcan, slcan, gs_usb, ...
    channel = "panda_can0"         # socketcan: "can0"; pcan: "PCAN_USBBUS1"; slcan: "/dev/ttyACM0"
    bitrate = 1000000              # bit/s (nominal bitrate with CAN FD)
    fd = true                      # optional, default false
    data_bitrate = 5000000         # bit/s, CAN FD only (required with fd = true)
    rate_hz = 1000                 # default control rate for this bus (the bus-load check uses it)
    options = {}                   # optional extra keyword arguments for can.Bus (interface specific)

    [joints.panda_joint1]
    bus = "can0"                   # optional when the map has one bus
    command_id = 0x01              # 11-bit id the motor listens on
    reply_id = 0x11                # 11-bit id the motor answers on
    model = "DM8009"               # AK80-9, AK10-9, AK70-10, DM4310, DM4340, DM8009 or "custom"
    direction = 1                  # +1 or -1 (default +1)
    zero_offset = 0.0              # rad, joint position at motor position 0 (default 0)
    gear_ratio = 2.0               # motor turns per joint turn, > 0 (default 1)
    # motor_id = 1                 # optional: the id in reply byte 0 when it is not derivable
    # stop_kd = 10.0               # optional: Nm s/rad joint side, the damping (MIT kp = 0) a stop or a
    #                              # fault leaves the motor in (default: half the motor's kd range,
    #                              # at most tau_max / v_max)
    # max_reply_age = 0.005        # optional: s, a reply this long after its command is a fault (default: 5 periods)
    # temperature_warn = 70.0      # optional: degC, a warning (default: the motor model's)
    # temperature_max = 80.0       # optional: degC, a stop (default: the motor model's)
    # [joints.<name>.custom]       # only with model = "custom":
    # p_max = 12.5, v_max = 30.0, t_max = 10.0, kp_max = 500.0, kd_max = 5.0, maker = "damiao"

Joint <-> motor conversions (g = gear_ratio, d = direction; gear losses are not modelled)::

    q   = d * p / g + zero_offset        p     = d * (q - zero_offset) * g
    dq  = d * v / g                      v     = d * dq * g
    tau = d * g * t                      t     = d * tau / g
    K_joint = g**2 * kp                  kp    = K_joint / g**2    (likewise kd)

Motor position is reported within +-p_max, so a joint position is unambiguous only within
``zero_offset +- p_max / g`` (:attr:`JointMotor.q_window`); beyond it :class:`~.mit.PositionUnwrapper`
tracks turns, which requires starting inside the window.
"""

from __future__ import annotations

import importlib.resources
import math
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import can.interfaces
import numpy as np
import numpy.typing as npt

from . import busload
from .mit import (
    MAKERS,
    MotorModel,
    MotorReply,
    custom_model,
    decode_reply,
    encode_command,
    get_model,
    reply_id_byte,
)

__all__ = [
    "BusConfig",
    "JointMotor",
    "MapValidation",
    "MotorMap",
    "MotorMapError",
    "shipped_map_names",
    "shipped_map_path",
]

MAX_STD_ID = 0x7FF
#: default stop damping: this fraction of the motor's kd range (motor side), through the gear
STOP_KD_FRACTION = 0.5
_TOP_KEYS = {"robot", "bus", "joints"}
_ROBOT_KEYS = {"name"}
_BUS_KEYS = {"name", "interface", "channel", "bitrate", "fd", "data_bitrate", "rate_hz", "options"}
_JOINT_KEYS = {
    "bus",
    "command_id",
    "reply_id",
    "model",
    "direction",
    "zero_offset",
    "gear_ratio",
    "motor_id",
    "custom",
    "stop_kd",
    "max_reply_age",
    "temperature_warn",
    "temperature_max",
}
_CUSTOM_KEYS = {"p_max", "v_max", "t_max", "kp_max", "kd_max", "maker"}
_MAX_BITRATE = 1_000_000  # classic CAN / FD nominal phase
_MAX_DATA_BITRATE = 8_000_000  # the fastest FD transceivers (ISO 11898-2:2016 SIC)


class MotorMapError(ValueError):
    """A motor map that cannot be used. ``key`` names the offending key (e.g. "joints.j1.gear_ratio")."""

    def __init__(self, key: str, message: str, source: str | None = None) -> None:
        where = f"{source}: " if source else ""
        super().__init__(f"motor map {where}{key}: {message}" if key else f"motor map {where}{message}")
        self.key = key
        self.source = source


# ------------------------------------------------------------------------------------ data classes


@dataclass(frozen=True)
class BusConfig:
    """One CAN bus: python-can ``interface`` and ``channel``, ``bitrate`` bit/s (nominal for FD),
    ``data_bitrate`` bit/s (FD), default control ``rate_hz``, extra can.Bus ``options``."""

    name: str
    interface: str
    channel: str | int
    bitrate: int
    rate_hz: float
    fd: bool = False
    data_bitrate: int | None = None
    options: Mapping[str, Any] = field(default_factory=dict)

    def load(self, motors: int, rate_hz: float | None = None) -> float:
        """Bus load (fraction) of ``motors`` MIT motors at ``rate_hz`` (default: this bus's rate)."""
        return busload.bus_load(motors, rate_hz or self.rate_hz, self.bitrate, self.fd, self.data_bitrate)

    def describe(self) -> str:
        return busload.describe_bus(self.bitrate, self.fd, self.data_bitrate)

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``can.Bus(**kwargs)``."""
        kw: dict[str, Any] = {"interface": self.interface, "channel": self.channel, "bitrate": self.bitrate}
        if self.fd:
            kw["fd"] = True
            kw["data_bitrate"] = self.data_bitrate
        kw.update(self.options)
        return kw


@dataclass(frozen=True)
class JointMotor:
    """The motor behind one joint, with the joint <-> motor conversions (module docstring).

    Every conversion works elementwise on numpy arrays as well as on floats.
    """

    joint: str
    bus: str
    command_id: int
    reply_id: int
    model: MotorModel
    motor_id: int
    direction: int = 1
    zero_offset: float = 0.0
    gear_ratio: float = 1.0
    stop_kd: float | None = None  # Nm s/rad joint side (None: STOP_KD_FRACTION of the motor's kd range)
    max_reply_age: float | None = None  # s (None: the backend's default, a few periods)
    temperature_warn: float | None = None  # degC (None: the motor model's)
    temperature_max: float | None = None  # degC (None: the motor model's)

    @property
    def stop_kd_joint(self) -> float:
        """The damping (Nm s/rad, joint side) a stop or a fault leaves this motor in (MIT kp = 0)."""
        if self.stop_kd is not None:
            return self.stop_kd
        return STOP_KD_FRACTION * self.model.kd_max * self.gear_ratio**2

    @property
    def temperature_limits(self) -> tuple[float, float]:
        """(warning, stop) temperatures in degC: the map's, else the motor model's."""
        warn = self.temperature_warn if self.temperature_warn is not None else self.model.temperature_warn
        top = self.temperature_max if self.temperature_max is not None else self.model.temperature_max
        return warn, top

    # -- joint <-> motor
    def position_to_joint(self, p_motor: npt.ArrayLike) -> Any:
        """Joint position (rad) from motor position (rad, unwrapped)."""
        return self.direction * np.asarray(p_motor) / self.gear_ratio + self.zero_offset

    def position_to_motor(self, q: npt.ArrayLike) -> Any:
        """Motor position (rad) for joint position ``q`` (rad)."""
        return self.direction * (np.asarray(q) - self.zero_offset) * self.gear_ratio

    def velocity_to_joint(self, v_motor: npt.ArrayLike) -> Any:
        """Joint velocity (rad/s) from motor velocity (rad/s)."""
        return self.direction * np.asarray(v_motor) / self.gear_ratio

    def velocity_to_motor(self, dq: npt.ArrayLike) -> Any:
        """Motor velocity (rad/s) for joint velocity ``dq`` (rad/s)."""
        return self.direction * np.asarray(dq) * self.gear_ratio

    def torque_to_motor(self, tau_joint: npt.ArrayLike) -> Any:
        """Motor torque (Nm) that produces joint torque ``tau_joint`` (Nm)."""
        return self.direction * np.asarray(tau_joint) / self.gear_ratio

    def torque_to_joint(self, t_motor: npt.ArrayLike) -> Any:
        """Joint torque (Nm) from motor torque (Nm)."""
        return self.direction * np.asarray(t_motor) * self.gear_ratio

    def gain_to_motor(self, k_joint: npt.ArrayLike) -> Any:
        """Motor kp (Nm/rad) or kd (Nm s/rad) giving joint stiffness / damping ``k_joint``."""
        return np.asarray(k_joint) / self.gear_ratio**2

    # -- ranges on the joint side
    @property
    def tau_max_joint(self) -> float:
        """Largest joint torque the motor can be commanded (Nm): t_max * gear_ratio."""
        return self.model.t_max * self.gear_ratio

    @property
    def v_max_joint(self) -> float:
        """Largest joint velocity the reply can report (rad/s): v_max / gear_ratio."""
        return self.model.v_max / self.gear_ratio

    @property
    def q_window(self) -> tuple[float, float]:
        """Joint positions (rad) the motor's single +-p_max reading covers without unwrapping."""
        half = self.model.p_max / self.gear_ratio
        return self.zero_offset - half, self.zero_offset + half

    @property
    def reply_key(self) -> tuple[int, int]:
        """(reply CAN id, reply byte-0 id): what identifies this motor's replies on its bus."""
        return self.reply_id, reply_id_byte(self.model.maker, self.motor_id)

    # -- frames
    def encode_torque(self, tau_joint: float) -> bytes:
        """Command frame for pure torque control (kp = kd = 0) of joint torque ``tau_joint`` Nm."""
        return encode_command(self.model, 0.0, 0.0, 0.0, 0.0, float(self.torque_to_motor(tau_joint)))

    def encode_impedance(self, q: float, dq: float, k: float, d: float, tau_ff: float = 0.0) -> bytes:
        """Command frame for joint-space impedance: target ``q`` rad, ``dq`` rad/s, stiffness ``k``
        Nm/rad, damping ``d`` Nm s/rad, feed-forward ``tau_ff`` Nm (all joint side).

        The target position is taken modulo the motor's +-p_max window (the firmware compares it with
        its wrapped reading), so keep ``q`` inside :attr:`q_window` in impedance mode.
        """
        return encode_command(
            self.model,
            float(self.position_to_motor(q)),
            float(self.velocity_to_motor(dq)),
            float(self.gain_to_motor(k)),
            float(self.gain_to_motor(d)),
            float(self.torque_to_motor(tau_ff)),
        )

    def decode_reply(self, data: bytes, *, check_status: bool = True) -> MotorReply:
        """Decode this motor's reply (raises ReplyError for another motor's id or an error status)."""
        return decode_reply(self.model, data, self.motor_id, check_status=check_status)


@dataclass
class MapValidation:
    """Outcome of :meth:`MotorMap.validate_against`: ``tau_max`` (Nm, robot joint order) reduced where
    the motors cannot deliver the robot's limit, ``warnings`` to show the user (limits reduced, readings
    that saturate), ``info`` (ranges that rely on unwrapping) and the motors in robot joint order."""

    tau_max: np.ndarray
    warnings: list[str]
    info: list[str]
    joints: list[JointMotor]


class _Limits(Protocol):
    tau_max: np.ndarray
    q_min: np.ndarray
    q_max: np.ndarray


class RobotLike(Protocol):
    """What :meth:`MotorMap.validate_against` needs of a robot (tether.robots.Robot has it)."""

    name: str
    joint_names: Sequence[str]
    limits: _Limits


# ------------------------------------------------------------------------------------------- map


@dataclass
class MotorMap:
    """A robot's motor map: buses (by name) and joint motors (by joint name, in file order)."""

    robot_name: str
    buses: dict[str, BusConfig]
    joints: dict[str, JointMotor]
    source: str | None = None

    # -- loading
    @classmethod
    def load(cls, path: str | Path) -> MotorMap:
        """Read and validate a TOML motor map (MotorMapError names the offending key)."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as e:
            raise MotorMapError("", f"cannot read {path}: {e}", str(path)) from e
        return cls.from_toml(text, source=str(path))

    @classmethod
    def from_toml(cls, text: str, source: str | None = None) -> MotorMap:
        """Parse TOML text (a duplicated joint table is a TOML error, reported with its line)."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise MotorMapError("", f"invalid TOML: {e}", source) from e
        return cls.from_dict(data, source=source)

    @classmethod
    def shipped(cls, name: str) -> MotorMap:
        """A map shipped with tether (``runtime/motors/<name>.toml``)."""
        return cls.load(shipped_map_path(name))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str | None = None) -> MotorMap:
        """Build and validate a map from parsed TOML (layout in the module docstring)."""
        p = _Parser(source)
        if not isinstance(data, Mapping):
            raise p.err("", "must be a table")
        p.no_unknown(data, _TOP_KEYS, "")
        robot = p.table(data, "robot", "")
        p.no_unknown(robot, _ROBOT_KEYS, "robot")
        robot_name = p.string(robot, "name", "robot")

        raw_buses = p.req(data, "bus", "")
        if isinstance(raw_buses, Mapping) or not isinstance(raw_buses, list) or not raw_buses:
            raise p.err("bus", "must be a non-empty array of tables ([[bus]])")
        buses: dict[str, BusConfig] = {}
        channels: dict[tuple[str, str], str] = {}
        for i, raw in enumerate(raw_buses):
            bus = p.bus(raw, f"bus[{i}]")
            if bus.name in buses:
                raise p.err(f"bus[{i}].name", f"duplicate bus name {bus.name!r}")
            chan = (bus.interface, str(bus.channel))
            if chan in channels:
                raise p.err(
                    f"bus[{i}].channel",
                    f"bus {bus.name!r} uses the same {bus.interface} channel {bus.channel!r} as bus "
                    f"{channels[chan]!r} (one physical bus: list its motors under one [[bus]])",
                )
            channels[chan] = bus.name
            buses[bus.name] = bus

        raw_joints = p.table(data, "joints", "")
        if not raw_joints:
            raise p.err("joints", "no joints")
        joints: dict[str, JointMotor] = {}
        for jname, raw in raw_joints.items():
            joints[jname] = p.joint(jname, raw, buses)

        mm = cls(robot_name=robot_name, buses=buses, joints=joints, source=source)
        mm._check_ids(p)
        return mm

    def _check_ids(self, p: _Parser) -> None:
        for i, bus in enumerate(self.buses.values()):
            on_bus = self.joints_on(bus.name)
            if not on_bus:
                raise p.err(f"bus[{i}]", f"bus {bus.name!r} has no joints")
            commands: dict[int, str] = {}
            for j in on_bus:
                if j.command_id in commands:
                    raise p.err(
                        f"joints.{j.joint}.command_id",
                        f"0x{j.command_id:03X} on bus {bus.name!r} is also {commands[j.command_id]!r}'s",
                    )
                commands[j.command_id] = j.joint
            replies: dict[int, list[JointMotor]] = {}
            for j in on_bus:
                _check_reply(p, j, bus.name, commands, replies.setdefault(j.reply_id, []))
                replies[j.reply_id].append(j)

    # -- queries
    def joints_on(self, bus: str) -> list[JointMotor]:
        """Joint motors on bus ``bus``, in file order."""
        return [j for j in self.joints.values() if j.bus == bus]

    def ordered(self, joint_names: Iterable[str]) -> list[JointMotor]:
        """The joint motors in the order of ``joint_names`` (KeyError for an unmapped joint)."""
        return [self.joints[n] for n in joint_names]

    @property
    def default_rate_hz(self) -> float:
        """The lowest of the buses' rates: the control rate every bus was sized for."""
        return min(b.rate_hz for b in self.buses.values())

    def bus_loads(self, rate_hz: float | None = None) -> dict[str, float]:
        """Load (fraction) per bus at ``rate_hz`` (default: each bus's own ``rate_hz``)."""
        return {n: b.load(len(self.joints_on(n)), rate_hz) for n, b in self.buses.items()}

    def check_bus_load(self, rate_hz: float | None = None, threshold: float = 0.8) -> dict[str, float]:
        """Load per bus; raises :class:`~.busload.BusLoadError` (the worst bus's numbers, every
        overloaded bus in the message) if any bus exceeds ``threshold``."""
        loads: dict[str, float] = {}
        errors: list[busload.BusLoadError] = []
        for name, bus in self.buses.items():
            try:
                loads[name] = busload.check_bus_load(
                    len(self.joints_on(name)),
                    rate_hz or bus.rate_hz,
                    bus.bitrate,
                    bus.fd,
                    bus.data_bitrate,
                    threshold,
                    bus=name,
                )
            except busload.BusLoadError as e:
                errors.append(e)
        if errors:
            worst = max(errors, key=lambda e: e.load)
            msg = "; ".join(str(e) for e in errors)
            raise busload.BusLoadError(
                f"motor map {self.robot_name!r}: {msg}",
                load=worst.load,
                threshold=threshold,
                motors=worst.motors,
                rate_hz=worst.rate_hz,
                max_motors=worst.max_motors,
                max_rate_hz=worst.max_rate_hz,
                bus=worst.bus,
            )
        return loads

    # -- against a robot
    def validate_against(self, robot: RobotLike) -> MapValidation:
        """Check the map fits ``robot`` (duck-typed: ``name``, ``joint_names``, ``limits.tau_max``,
        ``limits.q_min``, ``limits.q_max``, optionally ``limits.v_max``; arrays in joint order).

        Raises MotorMapError if the robot name differs, a joint is unmapped or the map has extra
        joints. Returns ``tau_max`` reduced to what motor torque x gear ratio can deliver, with a
        warning per reduced joint, and notes for joint ranges that need unwrapping.
        """
        src = self.source
        if _norm(robot.name) != _norm(self.robot_name):
            raise MotorMapError("robot.name", f"map is for {self.robot_name!r}, robot is {robot.name!r}", src)
        names = list(robot.joint_names)
        missing = [n for n in names if n not in self.joints]
        extra = [n for n in self.joints if n not in names]
        if missing:
            raise MotorMapError("joints", f"robot joints not mapped: {', '.join(missing)}", src)
        if extra:
            raise MotorMapError("joints", f"joints not in robot {robot.name!r}: {', '.join(extra)}", src)
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise MotorMapError("joints", f"robot lists joints more than once: {', '.join(dup)}", src)
        n = len(names)
        lim = robot.limits
        tau = np.array(lim.tau_max, dtype=np.float64, copy=True).reshape(-1)
        q_min = np.asarray(lim.q_min, dtype=np.float64).reshape(-1)
        q_max = np.asarray(lim.q_max, dtype=np.float64).reshape(-1)
        v_max = getattr(lim, "v_max", None)
        v_max = None if v_max is None else np.asarray(v_max, dtype=np.float64).reshape(-1)
        for arr, what in ((tau, "tau_max"), (q_min, "q_min"), (q_max, "q_max"), (v_max, "v_max")):
            if arr is not None and arr.shape != (n,):
                raise ValueError(f"robot.limits.{what} has shape {arr.shape}, expected ({n},)")
        warnings: list[str] = []
        info: list[str] = []
        ordered = self.ordered(names)
        for i, j in enumerate(ordered):
            cap = j.tau_max_joint
            if not tau[i] <= cap * (1 + 1e-9):
                warnings.append(
                    f"{j.joint}: {j.model.name} ({j.model.t_max:g} Nm) x gear {j.gear_ratio:g} gives "
                    f"{cap:g} Nm < tau_max {tau[i]:g} Nm; tau_max reduced to {cap:g} Nm"
                )
                tau[i] = cap
            if v_max is not None and v_max[i] > j.v_max_joint * (1 + 1e-9):
                warnings.append(
                    f"{j.joint}: {j.model.name} reports at most {j.model.v_max:g} rad/s / gear "
                    f"{j.gear_ratio:g} = {j.v_max_joint:.4g} rad/s < v_max {v_max[i]:.4g} rad/s; "
                    "faster motion reads as saturated"
                )
            lo, hi = j.q_window
            if q_min[i] < lo or q_max[i] > hi:
                info.append(
                    f"{j.joint}: joint range [{q_min[i]:.4g}, {q_max[i]:.4g}] rad exceeds the motor's "
                    f"single-reading window [{lo:.4g}, {hi:.4g}] rad (+-{j.model.p_max:g} rad / gear "
                    f"{j.gear_ratio:g}); positions beyond it are tracked by unwrapping, so start inside it"
                )
        return MapValidation(tau_max=tau, warnings=warnings, info=info, joints=ordered)


def _check_reply(p: _Parser, j: JointMotor, bus: str, commands: Mapping[int, str], sharing: list[JointMotor]) -> None:
    """A reply id must not be a command id on the bus (that motor would obey the replies), and motors
    sharing a reply id must be of one maker with distinct byte-0 ids (AK motors all answer on the
    host id; Damiao motors may share an MST_ID)."""
    key = f"joints.{j.joint}.reply_id"
    rid = f"0x{j.reply_id:03X} on bus {bus!r}"
    if j.reply_id in commands:
        raise p.err(key, f"{rid} is {commands[j.reply_id]!r}'s command id (it would take replies for commands)")
    for other in sharing:
        if other.model.maker != j.model.maker:
            raise p.err(
                key,
                f"{rid} is shared with {other.joint!r} of another maker "
                f"({other.model.maker} vs {j.model.maker}): replies would be ambiguous",
            )
        if other.reply_key == j.reply_key:
            raise p.err(
                key,
                f"{rid} with byte-0 id 0x{j.reply_key[1]:02X} is also {other.joint!r}'s: replies would be ambiguous",
            )


def _norm(name: str) -> str:
    return name.strip().lower().replace("-", "_")


# ------------------------------------------------------------------------------------ shipped maps


def shipped_map_path(name: str) -> Path:
    """Path of the map shipped for robot ``name`` (FileNotFoundError lists the shipped ones)."""
    path = Path(str(importlib.resources.files("tether.runtime").joinpath("motors", f"{name}.toml")))
    if not path.is_file():
        raise FileNotFoundError(f"no shipped motor map {name!r}; shipped: {', '.join(shipped_map_names())}")
    return path


def shipped_map_names() -> list[str]:
    """Robot names with a shipped motor map."""
    folder = importlib.resources.files("tether.runtime").joinpath("motors")
    return sorted(Path(str(f)).stem for f in folder.iterdir() if str(f).endswith(".toml"))


# ------------------------------------------------------------------------------------------ parser


class _Parser:
    """Typed key access with errors that name the key."""

    def __init__(self, source: str | None) -> None:
        self.source = source

    def err(self, key: str, message: str) -> MotorMapError:
        return MotorMapError(key, message, self.source)

    @staticmethod
    def _k(prefix: str, key: str) -> str:
        return f"{prefix}.{key}" if prefix else key

    def no_unknown(self, tbl: Mapping[str, Any], allowed: set[str], prefix: str) -> None:
        for key in tbl:
            if key not in allowed:
                raise self.err(self._k(prefix, key), f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def req(self, tbl: Mapping[str, Any], key: str, prefix: str) -> Any:
        if key not in tbl:
            raise self.err(self._k(prefix, key), "missing")
        return tbl[key]

    def table(self, tbl: Mapping[str, Any], key: str, prefix: str) -> Mapping[str, Any]:
        v = self.req(tbl, key, prefix)
        if not isinstance(v, Mapping):
            raise self.err(self._k(prefix, key), f"must be a table, got {_t(v)}")
        return v

    def string(self, tbl: Mapping[str, Any], key: str, prefix: str) -> str:
        v = self.req(tbl, key, prefix)
        if not isinstance(v, str) or not v.strip():
            raise self.err(self._k(prefix, key), f"must be a non-empty string, got {v!r}")
        return v

    def integer(self, tbl: Mapping[str, Any], key: str, prefix: str, lo: int, hi: int, default: Any = ...) -> int:
        if key not in tbl and default is not ...:
            return default
        v = self.req(tbl, key, prefix)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(self._k(prefix, key), f"must be an integer, got {_t(v)} {v!r}")
        if not lo <= v <= hi:
            raise self.err(self._k(prefix, key), f"must be in {lo:#x}..{hi:#x} ({lo}..{hi}), got {v}")
        return v

    def number(
        self,
        tbl: Mapping[str, Any],
        key: str,
        prefix: str,
        default: Any = ...,
        positive: bool = False,
        hi: float = math.inf,
    ) -> float:
        if key not in tbl and default is not ...:
            return default
        v = self.req(tbl, key, prefix)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.err(self._k(prefix, key), f"must be a number, got {_t(v)} {v!r}")
        if not math.isfinite(v):
            raise self.err(self._k(prefix, key), f"must be finite, got {v}")
        if positive and not v > 0:
            raise self.err(self._k(prefix, key), f"must be > 0, got {v}")
        if v > hi:
            raise self.err(self._k(prefix, key), f"must be <= {hi:g}, got {v}")
        return float(v)

    def boolean(self, tbl: Mapping[str, Any], key: str, prefix: str, default: bool) -> bool:
        v = tbl.get(key, default)
        if not isinstance(v, bool):
            raise self.err(self._k(prefix, key), f"must be true or false, got {_t(v)} {v!r}")
        return v

    def bus(self, raw: Any, prefix: str) -> BusConfig:
        if not isinstance(raw, Mapping):
            raise self.err(prefix, f"must be a table, got {_t(raw)}")
        self.no_unknown(raw, _BUS_KEYS, prefix)
        name = self.string(raw, "name", prefix)
        interface = self.string(raw, "interface", prefix)
        if interface not in can.interfaces.VALID_INTERFACES:
            known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
            raise self.err(f"{prefix}.interface", f"unknown python-can interface {interface!r} (known: {known})")
        channel = self.req(raw, "channel", prefix)
        if isinstance(channel, bool) or not isinstance(channel, str | int) or channel == "":
            raise self.err(f"{prefix}.channel", f"must be a string or an integer, got {channel!r}")
        bitrate = self.integer(raw, "bitrate", prefix, 10_000, _MAX_BITRATE)
        fd = self.boolean(raw, "fd", prefix, False)
        data_bitrate: int | None = None
        if fd:
            if "data_bitrate" not in raw:
                raise self.err(f"{prefix}.data_bitrate", "missing (required with fd = true)")
            data_bitrate = self.integer(raw, "data_bitrate", prefix, bitrate, _MAX_DATA_BITRATE)
        elif "data_bitrate" in raw:
            raise self.err(f"{prefix}.data_bitrate", "only allowed with fd = true")
        rate_hz = self.number(raw, "rate_hz", prefix, positive=True, hi=10_000.0)
        options = raw.get("options", {})
        if not isinstance(options, Mapping):
            raise self.err(f"{prefix}.options", f"must be a table, got {_t(options)}")
        return BusConfig(
            name=name,
            interface=interface,
            channel=channel,
            bitrate=bitrate,
            rate_hz=rate_hz,
            fd=fd,
            data_bitrate=data_bitrate,
            options=dict(options),
        )

    def model(self, raw: Mapping[str, Any], prefix: str) -> MotorModel:
        name = self.string(raw, "model", prefix)
        if name.lower() != "custom":
            if "custom" in raw:
                raise self.err(f"{prefix}.custom", f'only allowed with model = "custom" (model is {name!r})')
            try:
                return get_model(name)
            except KeyError as e:
                raise self.err(f"{prefix}.model", str(e.args[0])) from e
        cp = f"{prefix}.custom"
        c = self.req(raw, "custom", prefix)
        if not isinstance(c, Mapping):
            raise self.err(cp, f"must be a table, got {_t(c)}")
        self.no_unknown(c, _CUSTOM_KEYS, cp)
        maker = self.string(c, "maker", cp)
        if maker not in MAKERS:
            raise self.err(f"{cp}.maker", f"unknown maker {maker!r} (one of {', '.join(MAKERS)})")
        vals = {
            "p_max": self.number(c, "p_max", cp, default=12.5, positive=True),
            "v_max": self.number(c, "v_max", cp, positive=True),
            "t_max": self.number(c, "t_max", cp, positive=True),
            "kp_max": self.number(c, "kp_max", cp, default=500.0, positive=True),
            "kd_max": self.number(c, "kd_max", cp, default=5.0, positive=True),
        }
        return custom_model(maker=maker, name=f"custom({maker})", **vals)

    def joint(self, jname: str, raw: Any, buses: Mapping[str, BusConfig]) -> JointMotor:
        prefix = f"joints.{jname}"
        if not isinstance(raw, Mapping):
            raise self.err(prefix, f"must be a table, got {_t(raw)}")
        self.no_unknown(raw, _JOINT_KEYS, prefix)
        if "bus" not in raw and len(buses) == 1:
            bus_name = next(iter(buses))
        else:
            bus_name = self.string(raw, "bus", prefix)
            if bus_name not in buses:
                raise self.err(f"{prefix}.bus", f"unknown bus {bus_name!r} (buses: {', '.join(buses)})")
        bus = buses[bus_name]
        model = self.model(raw, prefix)
        if bus.fd and not model.supports_fd:
            raise self.err(
                f"{prefix}.model",
                f"{model.name} ({model.maker}) is classic CAN only, but bus {bus_name!r} has fd = true "
                "(FD frames would cause error frames on its controller)",
            )
        command_id = self.integer(raw, "command_id", prefix, 0, MAX_STD_ID)
        reply_id = self.integer(raw, "reply_id", prefix, 0, MAX_STD_ID)
        maker = model.maker
        if "motor_id" in raw:
            motor_id = self.integer(raw, "motor_id", prefix, 0, 0xFF)
        elif maker == "myactuator":
            motor_id = command_id - 0x400
            if not 1 <= motor_id <= 0xFF:
                raise self.err(
                    f"{prefix}.command_id", f"MyActuator MIT commands use 0x400 + id, got 0x{command_id:03X}"
                )
        else:
            motor_id = command_id
        if maker == "myactuator" and reply_id != 0x500 + motor_id:
            raise self.err(
                f"{prefix}.reply_id",
                f"MyActuator MIT replies use 0x500 + id = 0x{0x500 + motor_id:03X}, got 0x{reply_id:03X}",
            )
        if maker == "cubemars" and motor_id > 0xFF:
            raise self.err(f"{prefix}.command_id", f"AK motor ids fit in reply byte 0 (<= 0xFF), got 0x{motor_id:03X}")
        if command_id == reply_id:
            raise self.err(f"{prefix}.reply_id", f"same as command_id 0x{command_id:03X}")
        direction = raw.get("direction", 1)
        if isinstance(direction, bool) or direction not in (1, -1) or not isinstance(direction, int):
            raise self.err(f"{prefix}.direction", f"must be +1 or -1, got {direction!r}")
        zero_offset = self.number(raw, "zero_offset", prefix, default=0.0)
        gear_ratio = self.number(raw, "gear_ratio", prefix, default=1.0, positive=True)
        stop_kd = self.number(raw, "stop_kd", prefix, default=None, positive=True)
        if stop_kd is not None and stop_kd / gear_ratio**2 > model.kd_max:
            raise self.err(f"{prefix}.stop_kd", f"{stop_kd:g} Nm s/rad is above what the motor encodes "
                           f"({model.kd_max:g} x gear_ratio^2 = {model.kd_max * gear_ratio**2:g})")
        max_age = self.number(raw, "max_reply_age", prefix, default=None, positive=True)
        t_warn = self.number(raw, "temperature_warn", prefix, default=None, positive=True)
        t_max = self.number(raw, "temperature_max", prefix, default=None, positive=True)
        w, top = (t_warn or model.temperature_warn), (t_max or model.temperature_max)
        if not w < top:
            raise self.err(f"{prefix}.temperature_warn", f"{w:g} degC must be below temperature_max {top:g} degC")
        return JointMotor(
            joint=jname,
            bus=bus_name,
            command_id=command_id,
            reply_id=reply_id,
            model=model,
            motor_id=motor_id,
            direction=direction,
            zero_offset=zero_offset,
            gear_ratio=gear_ratio,
            stop_kd=stop_kd,
            max_reply_age=max_age,
            temperature_warn=t_warn,
            temperature_max=t_max,
        )


def _t(v: Any) -> str:
    return {bool: "boolean", int: "integer", float: "float", str: "string", list: "array", dict: "table"}.get(
        type(v), type(v).__name__
    )
