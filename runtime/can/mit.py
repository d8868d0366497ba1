"""MIT actuator protocol codec (CubeMars AK, Damiao DM, MyActuator MIT mode).

Everything here is pure: bytes in, numbers out. The python-can side lives in :mod:`.frames`.

Frames (8 data bytes, big-endian bit packing)::

    command: position 16 | velocity 12 | kp 12 | kd 12 | torque 12
             b0 b1 = p; b2 = v[11:4]; b3 = v[3:0] kp[11:8]; b4 = kp[7:0];
             b5 = kd[11:4]; b6 = kd[3:0] t[11:8]; b7 = t[7:0]
    reply:   id 8 | position 16 | velocity 12 | torque 12 | byte 6 | byte 7
             b0 = id; b1 b2 = p; b3 = v[11:4]; b4 = v[3:0] t[11:8]; b5 = t[7:0]

Quantisation: clamp to [lo, hi], ``u = floor((x - lo) * (2**bits - 1) / (hi - lo))``; inverse
``x = u * (hi - lo) / (2**bits - 1) + lo``. A decoded value is therefore within one step
``(hi - lo) / (2**bits - 1)`` below the (clamped) original.

Makers' conventions assumed here (firmware can be configured otherwise; the motor map says what the
ids actually are, see :mod:`.motor_map`):

* CubeMars AK (MIT mode): commands on CAN id = motor id (1..0x7F); replies are sent on the host
  ("master") id configured in the motor, 0x000 by default, so all AK motors of a bus share one reply
  id and byte 0 (= motor id) tells them apart. Byte 6 = driver temperature (int8, degC), byte 7 =
  error code (:class:`CubeMarsError`). AK firmware is classic CAN only.
* Damiao DM: commands on ESC_ID, replies on MST_ID (commonly ESC_ID + 0x10). Byte 0 = status << 4 |
  (ESC_ID & 0x0F) (:class:`DamiaoStatus`); byte 6 = MOS temperature, byte 7 = rotor (coil)
  temperature (uint8, degC). Damiao also runs CAN FD.
* MyActuator (MIT mode): commands on 0x400 + id, replies on 0x500 + id. Assumed reply layout (not
  verified against a unit): byte 0 = motor id, byte 6 = temperature (int8, degC), byte 7 = error code
  (0 = no error, any other value an error). Classic CAN only.

Special frames (sent on the command id): 7 x 0xFF then 0xFC enter motor mode, 0xFD exit, 0xFE set
zero, 0xFB clear error (Damiao only). A regular command can collide with them (p, v, kp, kd all at
their maximum and t at u = 0xFFC..0xFFE): :func:`encode_command` nudges kd down one step then.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Collection
from dataclasses import dataclass
from typing import Literal, overload

import numpy as np
import numpy.typing as npt

__all__ = [
    "MAKERS",
    "MIT_FRAME_BYTES",
    "MOTOR_MODELS",
    "CubeMarsError",
    "DamiaoStatus",
    "FrameError",
    "FrameErrorReason",
    "Maker",
    "MotorCommand",
    "MotorModel",
    "MotorReply",
    "PositionUnwrapper",
    "ReplyError",
    "SpecialFrame",
    "classify_special",
    "custom_model",
    "decode_command",
    "decode_reply",
    "encode_command",
    "encode_reply",
    "float_to_uint",
    "get_model",
    "is_special",
    "reply_id_byte",
    "special_frame",
    "uint_to_float",
    "wrap_position",
]

MIT_FRAME_BYTES = 8

Maker = Literal["cubemars", "damiao", "myactuator"]
MAKERS: tuple[str, ...] = ("cubemars", "damiao", "myactuator")
_FD_MAKERS = frozenset({"damiao"})

ArrayLike = float | int | npt.ArrayLike


# --------------------------------------------------------------------------------------------- models


@dataclass(frozen=True, slots=True)
class MotorModel:
    """An MIT-protocol motor's encoding ranges (motor side, before any external gear).

    Positions are +-``p_max`` rad, velocities +-``v_max`` rad/s, torques +-``t_max`` Nm, gains
    ``0..kp_max`` Nm/rad and ``0..kd_max`` Nm s/rad.
    """

    name: str
    p_max: float
    v_max: float
    t_max: float
    kp_max: float = 500.0
    kd_max: float = 5.0
    maker: str = "cubemars"
    temperature_warn: float = 70.0  # degC: a warning (the firmware cuts out near temperature_max)
    temperature_max: float = 85.0  # degC: a stop before the firmware's own over-temperature cut-out

    def __post_init__(self) -> None:
        if self.maker not in MAKERS:
            raise ValueError(f"motor model {self.name!r}: unknown maker {self.maker!r} (one of {MAKERS})")
        for key in ("p_max", "v_max", "t_max", "kp_max", "kd_max"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"motor model {self.name!r}: {key} must be a finite number, got {value!r}")
            if value <= 0:
                # The range is [-x, x] (or [0, x] for gains): min < max means x > 0.
                raise ValueError(f"motor model {self.name!r}: {key} must be > 0 (min < max), got {value!r}")

    @property
    def supports_fd(self) -> bool:
        """Whether the maker's firmware accepts CAN FD frames (Damiao does; AK and MyActuator do not)."""
        return self.maker in _FD_MAKERS

    def step(self, field: str) -> float:
        """One quantisation step of ``field`` ("p", "v", "kp", "kd" or "t") in its unit."""
        lo, hi, bits = self._range(field)
        return (hi - lo) / ((1 << bits) - 1)

    def _range(self, field: str) -> tuple[float, float, int]:
        if field == "p":
            return -self.p_max, self.p_max, 16
        if field == "v":
            return -self.v_max, self.v_max, 12
        if field == "t":
            return -self.t_max, self.t_max, 12
        if field == "kp":
            return 0.0, self.kp_max, 12
        if field == "kd":
            return 0.0, self.kd_max, 12
        raise ValueError(f"unknown field {field!r} (p, v, kp, kd, t)")


def _m(name: str, v_max: float, t_max: float, maker: str) -> MotorModel:
    return MotorModel(name=name, p_max=12.5, v_max=v_max, t_max=t_max, kp_max=500.0, kd_max=5.0, maker=maker)


MOTOR_MODELS: dict[str, MotorModel] = {
    m.name: m
    for m in (
        _m("AK80-9", 50.0, 18.0, "cubemars"),
        _m("AK10-9", 50.0, 65.0, "cubemars"),
        _m("AK70-10", 50.0, 25.0, "cubemars"),
        _m("DM4310", 30.0, 10.0, "damiao"),
        _m("DM4340", 10.0, 28.0, "damiao"),
        _m("DM8009", 45.0, 54.0, "damiao"),
    )
}


def get_model(name: str) -> MotorModel:
    """The registered model called ``name`` (case-insensitive, e.g. "ak80-9"); KeyError lists them."""
    for key, model in MOTOR_MODELS.items():
        if key.lower() == name.lower():
            return model
    raise KeyError(f"unknown motor model {name!r}; known: {', '.join(MOTOR_MODELS)} (or 'custom')")


def custom_model(
    p_max: float,
    v_max: float,
    t_max: float,
    kp_max: float = 500.0,
    kd_max: float = 5.0,
    maker: str = "cubemars",
    name: str = "custom",
) -> MotorModel:
    """A model with user-given ranges (the firmware's P_MAX, V_MAX, T_MAX, KP_MAX, KD_MAX).

    Raises ValueError unless each range is finite with min < max (i.e. each value > 0).
    """
    return MotorModel(name=name, p_max=p_max, v_max=v_max, t_max=t_max, kp_max=kp_max, kd_max=kd_max, maker=maker)


# --------------------------------------------------------------------------------------- quantisation


def _f2u(x: float, lo: float, hi: float, bits: int) -> int:
    """Scalar fast path of :func:`float_to_uint` (numpy scalars cost ~10x more per call)."""
    if x != x:  # NaN
        raise ValueError("float_to_uint: NaN cannot be encoded")
    top = (1 << bits) - 1
    if x <= lo:
        return 0
    if x >= hi:
        return top
    return min(int((x - lo) * top / (hi - lo)), top)  # int() is floor here: the operand is >= 0


def _u2f(u: int, lo: float, hi: float, bits: int) -> float:
    return u * (hi - lo) / ((1 << bits) - 1) + lo


@overload
def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int: ...
@overload
def float_to_uint(x: npt.ArrayLike, lo: float, hi: float, bits: int) -> int | np.ndarray: ...
def float_to_uint(x: npt.ArrayLike, lo: float, hi: float, bits: int) -> int | np.ndarray:
    """Clamp ``x`` to [lo, hi] and quantise to an unsigned ``bits``-bit code (floor, as the firmware).

    Scalars give an ``int``, arrays an int64 array. NaN raises ValueError (never put NaN on a bus).
    """
    if not hi > lo:
        raise ValueError(f"float_to_uint: need lo < hi, got [{lo}, {hi}]")
    if isinstance(x, float | int):
        return _f2u(float(x), lo, hi, bits)
    top = (1 << bits) - 1
    xa = np.asarray(x, dtype=np.float64)
    if np.isnan(xa).any():
        raise ValueError("float_to_uint: NaN cannot be encoded")
    xc = np.clip(xa, lo, hi)
    u = np.floor((xc - lo) * top / (hi - lo))
    # (hi - lo) * top / (hi - lo) can land one ulp under `top` for some ranges: pin the end exactly.
    u = np.where(xc >= hi, top, np.clip(u, 0, top)).astype(np.int64)
    return int(u) if u.ndim == 0 else u


@overload
def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float: ...
@overload
def uint_to_float(u: npt.ArrayLike, lo: float, hi: float, bits: int) -> float | np.ndarray: ...
def uint_to_float(u: npt.ArrayLike, lo: float, hi: float, bits: int) -> float | np.ndarray:
    """Inverse of :func:`float_to_uint`: ``u * (hi - lo) / (2**bits - 1) + lo``."""
    top = (1 << bits) - 1
    if isinstance(u, int):
        if not 0 <= u <= top:
            raise ValueError(f"uint_to_float: code {u} out of range 0..{top}")
        return _u2f(u, lo, hi, bits)
    ua = np.asarray(u)
    if ((ua < 0) | (ua > top)).any():
        raise ValueError(f"uint_to_float: code out of range 0..{top}")
    x = ua.astype(np.float64) * (hi - lo) / top + lo
    return float(x) if x.ndim == 0 else x


# ----------------------------------------------------------------------------------------- errors


class FrameErrorReason(enum.StrEnum):
    """Why a frame was rejected (stable strings, for logs and tests)."""

    SHORT_FRAME = "short frame"
    LONG_FRAME = "long frame"
    UNKNOWN_ID = "unknown id"
    ERROR_STATUS = "error status"
    UNKNOWN_STATUS = "unknown status"
    SPECIAL_FRAME = "special frame"


class FrameError(ValueError):
    """A frame that cannot be used. ``reason`` is a :class:`FrameErrorReason`; ``reply`` is the decoded
    reply when the frame itself was well formed (e.g. an error status), else None."""

    def __init__(self, reason: FrameErrorReason, message: str, reply: MotorReply | None = None) -> None:
        super().__init__(f"{reason.value}: {message}")
        self.reason = reason
        self.reply = reply


class ReplyError(FrameError):
    """A motor reply that was rejected (short frame, unknown id, error status, ...)."""


# -------------------------------------------------------------------------------- status / errors


class DamiaoStatus(enum.IntEnum):
    """Damiao reply byte 0, high nibble."""

    DISABLED = 0x0
    ENABLED = 0x1
    OVER_VOLTAGE = 0x8
    UNDER_VOLTAGE = 0x9
    OVER_CURRENT = 0xA
    MOS_OVER_TEMPERATURE = 0xB
    COIL_OVER_TEMPERATURE = 0xC
    COMMUNICATION_LOST = 0xD
    OVERLOAD = 0xE

    @property
    def is_error(self) -> bool:
        return self >= 0x8

    @property
    def text(self) -> str:
        return _DAMIAO_TEXT[self]


_DAMIAO_TEXT = {
    DamiaoStatus.DISABLED: "disabled",
    DamiaoStatus.ENABLED: "enabled",
    DamiaoStatus.OVER_VOLTAGE: "over-voltage",
    DamiaoStatus.UNDER_VOLTAGE: "under-voltage",
    DamiaoStatus.OVER_CURRENT: "over-current",
    DamiaoStatus.MOS_OVER_TEMPERATURE: "MOS over-temperature",
    DamiaoStatus.COIL_OVER_TEMPERATURE: "coil over-temperature",
    DamiaoStatus.COMMUNICATION_LOST: "communication lost",
    DamiaoStatus.OVERLOAD: "overload",
}


class CubeMarsError(enum.IntEnum):
    """CubeMars AK MIT reply byte 7 (error code)."""

    NONE = 0
    MOTOR_OVER_TEMPERATURE = 1
    OVER_CURRENT = 2
    OVER_VOLTAGE = 3
    UNDER_VOLTAGE = 4
    ENCODER_FAULT = 5
    MOSFET_OVER_TEMPERATURE = 6
    MOTOR_STALL = 7

    @property
    def text(self) -> str:
        return _CUBEMARS_TEXT[self]


_CUBEMARS_TEXT = {
    CubeMarsError.NONE: "no error",
    CubeMarsError.MOTOR_OVER_TEMPERATURE: "motor over-temperature",
    CubeMarsError.OVER_CURRENT: "over-current",
    CubeMarsError.OVER_VOLTAGE: "over-voltage",
    CubeMarsError.UNDER_VOLTAGE: "under-voltage",
    CubeMarsError.ENCODER_FAULT: "encoder fault",
    CubeMarsError.MOSFET_OVER_TEMPERATURE: "MOSFET over-temperature",
    CubeMarsError.MOTOR_STALL: "motor stall",
}


@functools.cache
def _status_text(maker: str, status: int) -> tuple[str, bool, bool]:
    """(text, is_error, known) for a status value of ``maker`` (memoised: every reply needs it)."""
    if maker == "damiao":
        try:
            s = DamiaoStatus(status)
        except ValueError:
            return f"unknown status 0x{status:X}", True, False
        return s.text, s.is_error, True
    if maker == "cubemars":
        try:
            e = CubeMarsError(status)
        except ValueError:
            return f"unknown error code {status}", True, False
        return e.text, e != 0, True
    return ("no error", False, True) if status == 0 else (f"error code 0x{status:02X}", True, True)


def reply_id_byte(maker: str, motor_id: int) -> int:
    """The id a reply carries in byte 0 for ``motor_id`` (Damiao: low nibble of ESC_ID)."""
    return motor_id & 0x0F if maker == "damiao" else motor_id & 0xFF


# ----------------------------------------------------------------------------------------- frames


@dataclass(frozen=True, slots=True)
class MotorCommand:
    """A decoded command (motor side): position rad, velocity rad/s, gains Nm/rad and Nm s/rad,
    feed-forward torque Nm. The motor applies ``t + kp (p - p_meas) + kd (v - v_meas)``."""

    position: float
    velocity: float
    kp: float
    kd: float
    torque: float


@dataclass(frozen=True, slots=True)
class MotorReply:
    """A decoded reply (motor side, before gear / direction / offset).

    ``position`` is the wrapped reading in [-p_max, p_max] rad (see :class:`PositionUnwrapper`),
    ``velocity`` rad/s, ``torque`` Nm. ``temperature`` degC is byte 6 (Damiao: MOS; others: driver),
    ``rotor_temperature`` degC is Damiao's byte 7 (None for other makers). ``status`` is Damiao's status
    nibble or the AK / MyActuator error code (byte 7). ``enabled`` is known for Damiao only.
    """

    motor_id: int
    position: float
    velocity: float
    torque: float
    temperature: float
    rotor_temperature: float | None
    status: int
    status_text: str
    ok: bool
    enabled: bool | None


def _check_len(data: bytes, what: str, cls: type[FrameError]) -> None:
    if len(data) < MIT_FRAME_BYTES:
        raise cls(FrameErrorReason.SHORT_FRAME, f"{what} has {len(data)} bytes, expected {MIT_FRAME_BYTES}")
    if len(data) > MIT_FRAME_BYTES:
        raise cls(FrameErrorReason.LONG_FRAME, f"{what} has {len(data)} bytes, expected {MIT_FRAME_BYTES}")


def _finite(name: str, x: float) -> float:
    x = float(x)
    if x != x:
        raise ValueError(f"encode: {name} is NaN")
    return x


def _byte(x: float, lo: int, hi: int) -> int:
    return min(max(round(x), lo), hi)


def encode_command(model: MotorModel, p: float, v: float, kp: float, kd: float, t: float) -> bytes:
    """Pack one MIT command: position ``p`` rad, velocity ``v`` rad/s, ``kp`` Nm/rad, ``kd`` Nm s/rad,
    feed-forward torque ``t`` Nm (motor side). Values outside the model's ranges are clamped."""
    pu = _f2u(_finite("p", p), -model.p_max, model.p_max, 16)
    vu = _f2u(_finite("v", v), -model.v_max, model.v_max, 12)
    kpu = _f2u(_finite("kp", kp), 0.0, model.kp_max, 12)
    kdu = _f2u(_finite("kd", kd), 0.0, model.kd_max, 12)
    tu = _f2u(_finite("t", t), -model.t_max, model.t_max, 12)
    if pu == 0xFFFF and vu == 0xFFF and kpu == 0xFFF and kdu == 0xFFF and 0xFFB <= tu <= 0xFFE:
        kdu = 0xFFE  # would read as a special frame (7 x 0xFF + 0xFB..0xFE): one kd step less
    return bytes(
        (
            pu >> 8,
            pu & 0xFF,
            vu >> 4,
            ((vu & 0xF) << 4) | (kpu >> 8),
            kpu & 0xFF,
            kdu >> 4,
            ((kdu & 0xF) << 4) | (tu >> 8),
            tu & 0xFF,
        )
    )


def decode_command(model: MotorModel, data: bytes | bytearray) -> MotorCommand:
    """Unpack a command as the motor would (what a simulated motor needs).

    Raises FrameError for a frame that is not 8 bytes or is a special frame (check
    :func:`classify_special` first).
    """
    data = bytes(data)
    _check_len(data, "command", FrameError)
    special = classify_special(data)
    if special is not None:
        raise FrameError(FrameErrorReason.SPECIAL_FRAME, f"command is the {special.name} special frame")
    return MotorCommand(*command_values(model, data))


def command_values(model: MotorModel, data: bytes | bytearray) -> tuple[float, float, float, float, float]:
    """``(p, v, kp, kd, t)`` of an 8-byte command frame that is not a special frame (the caller has
    checked both, as a simulated motor does per frame): :func:`decode_command` without the checks."""
    pu = (data[0] << 8) | data[1]
    vu = (data[2] << 4) | (data[3] >> 4)
    kpu = ((data[3] & 0xF) << 8) | data[4]
    kdu = (data[5] << 4) | (data[6] >> 4)
    tu = ((data[6] & 0xF) << 8) | data[7]
    return (_u2f(pu, -model.p_max, model.p_max, 16), _u2f(vu, -model.v_max, model.v_max, 12),
            _u2f(kpu, 0.0, model.kp_max, 12), _u2f(kdu, 0.0, model.kd_max, 12),
            _u2f(tu, -model.t_max, model.t_max, 12))


class TorqueCommandEncoder:
    """``encode_command(model, 0, 0, 0, 0, t)`` for a stream of torques ``t`` (Nm, motor side).

    In torque mode (p = v = kp = kd = 0) the first six bytes never change, so they are encoded once
    and each call packs only the 12-bit torque (the controller sends one per motor per tick).
    """

    def __init__(self, model: MotorModel) -> None:
        self._prefix = encode_command(model, 0.0, 0.0, 0.0, 0.0, 0.0)[:6]  # kd = 0: byte 6 holds only t
        self._lo, self._hi = -model.t_max, model.t_max

    def __call__(self, t: float) -> bytes:
        tu = _f2u(_finite("t", t), self._lo, self._hi, 12)
        return self._prefix + bytes((tu >> 8, tu & 0xFF))


def encode_reply(
    model: MotorModel,
    motor_id: int,
    p: float,
    v: float,
    t: float,
    temperature: float = 25.0,
    status: int | None = None,
    rotor_temperature: float | None = None,
) -> bytes:
    """Pack a reply as ``model``'s maker would (what a simulated motor sends).

    ``p`` rad (wrap it into +-p_max first, as the firmware does; out-of-range values clamp), ``v``
    rad/s, ``t`` Nm, temperatures degC (rounded, clamped to the byte's range). ``status``: Damiao status
    nibble (default ENABLED) or AK / MyActuator error code (default 0). ``rotor_temperature`` is
    Damiao's byte 7 (defaults to ``temperature``).
    """
    pu = _f2u(_finite("p", p), -model.p_max, model.p_max, 16)
    vu = _f2u(_finite("v", v), -model.v_max, model.v_max, 12)
    tu = _f2u(_finite("t", t), -model.t_max, model.t_max, 12)
    b0, b6, b7 = _reply_bytes(model.maker, motor_id, status, temperature, rotor_temperature)
    return bytes((b0, pu >> 8, pu & 0xFF, vu >> 4, ((vu & 0xF) << 4) | (tu >> 8), tu & 0xFF, b6, b7))


@functools.lru_cache(maxsize=1024)
def _reply_bytes(maker: str, motor_id: int, status: int | None, temperature: float,
                 rotor_temperature: float | None) -> tuple[int, int, int]:
    """Bytes 0, 6 and 7 of a reply (id / status, temperatures): the same for every reply of a motor
    in one state, so memoised (a simulated motor sends one per command)."""
    if maker == "damiao":
        st = int(DamiaoStatus.ENABLED if status is None else status)
        if not 0 <= st <= 0xF:
            raise ValueError(f"encode_reply: Damiao status must be a nibble, got {st}")
        if not 0 <= motor_id <= 0x7FF:
            raise ValueError(f"encode_reply: motor id {motor_id} outside 0..0x7FF")
        rotor = temperature if rotor_temperature is None else rotor_temperature
        return ((st << 4) | reply_id_byte("damiao", motor_id), _byte(_finite("temperature", temperature), 0, 255),
                _byte(_finite("rotor_temperature", rotor), 0, 255))
    st = 0 if status is None else int(status)
    if not 0 <= st <= 0xFF:
        raise ValueError(f"encode_reply: error code must be a byte, got {st}")
    if not 0 <= motor_id <= 0xFF:
        raise ValueError(f"encode_reply: motor id {motor_id} outside 0..0xFF")
    return motor_id, _byte(_finite("temperature", temperature), -128, 127) & 0xFF, st  # byte 6: int8


def decode_reply(
    model: MotorModel,
    data: bytes | bytearray,
    expected_id: int | Collection[int] | None = None,
    *,
    check_status: bool = True,
) -> MotorReply:
    """Unpack a reply frame.

    ``expected_id``: the motor id(s) this reply may come from (Damiao: ESC_ID; compared on its low
    nibble as the motor does). Raises :class:`ReplyError` with ``reason`` SHORT_FRAME / LONG_FRAME (not
    8 bytes), SPECIAL_FRAME (an echoed special frame), UNKNOWN_ID (byte 0 not expected), and, when
    ``check_status``, ERROR_STATUS / UNKNOWN_STATUS (the motor reports a fault; ``.reply`` holds the
    decoded frame so the caller can still log it).
    """
    if type(data) is not bytes:
        data = bytes(data)
    _check_len(data, "reply", ReplyError)
    if classify_special(data) is not None:
        raise ReplyError(FrameErrorReason.SPECIAL_FRAME, f"reply {data.hex(' ')} is a special frame")
    maker = model.maker
    if maker == "damiao":
        motor_id, status = data[0] & 0x0F, data[0] >> 4
    else:
        motor_id, status = data[0], data[7]
    if expected_id is not None and not (isinstance(expected_id, int) and motor_id == reply_id_byte(maker, expected_id)):
        ids = [expected_id] if isinstance(expected_id, int) else list(expected_id)
        allowed = {reply_id_byte(maker, i) for i in ids}
        if motor_id not in allowed:
            want = ", ".join(f"0x{i:02X}" for i in sorted(allowed))
            raise ReplyError(FrameErrorReason.UNKNOWN_ID, f"reply from motor id 0x{motor_id:02X}, expected {want}")
    pu = (data[1] << 8) | data[2]
    vu = (data[3] << 4) | (data[4] >> 4)
    tu = ((data[4] & 0xF) << 8) | data[5]
    text, is_error, known = _status_text(maker, status)
    if maker == "damiao":
        temperature, rotor = float(data[6]), float(data[7])
        enabled: bool | None = status == DamiaoStatus.ENABLED
    else:
        temperature = float(data[6] - 256 if data[6] > 127 else data[6])
        rotor, enabled = None, None
    reply = MotorReply(
        motor_id=motor_id,
        position=_u2f(pu, -model.p_max, model.p_max, 16),
        velocity=_u2f(vu, -model.v_max, model.v_max, 12),
        torque=_u2f(tu, -model.t_max, model.t_max, 12),
        temperature=temperature,
        rotor_temperature=rotor,
        status=status,
        status_text=text,
        ok=not is_error,
        enabled=enabled,
    )
    if check_status and is_error:
        reason = FrameErrorReason.ERROR_STATUS if known else FrameErrorReason.UNKNOWN_STATUS
        raise ReplyError(reason, f"motor id 0x{motor_id:02X} ({model.name}) reports {text}", reply)
    return reply


# --------------------------------------------------------------------------------- special frames


class SpecialFrame(enum.IntEnum):
    """Last byte of the special frames (the first seven are 0xFF)."""

    CLEAR_ERROR = 0xFB  # Damiao only
    ENTER_MOTOR_MODE = 0xFC
    EXIT_MOTOR_MODE = 0xFD
    SET_ZERO = 0xFE


_SPECIAL_PREFIX = b"\xff" * 7


def special_frame(kind: SpecialFrame, model: MotorModel | None = None) -> bytes:
    """The 8 bytes of a special frame. CLEAR_ERROR is refused for non-Damiao models."""
    kind = SpecialFrame(kind)
    if kind is SpecialFrame.CLEAR_ERROR and model is not None and model.maker != "damiao":
        raise ValueError(f"clear-error frame is Damiao only; {model.name} is {model.maker}")
    return _SPECIAL_PREFIX + bytes((int(kind),))


def classify_special(data: bytes | bytearray) -> SpecialFrame | None:
    """Which special frame ``data`` is, or None for anything else (including wrong lengths)."""
    if len(data) != MIT_FRAME_BYTES or data[:7] != _SPECIAL_PREFIX:  # bytes or bytearray: no copy
        return None
    try:
        return SpecialFrame(data[7])
    except ValueError:
        return None


def is_special(data: bytes | bytearray) -> bool:
    """True if ``data`` is one of the special frames."""
    return classify_special(data) is not None


# ------------------------------------------------------------------------------------- unwrapping


class PositionUnwrapper:
    """Turns readings wrapped into [-p_max, p_max] into a continuous multi-turn position (rad).

    A wrap is detected when consecutive readings jump by more than ``p_max`` (half the 2 p_max
    period), so the true motion between two readings must stay under ``p_max`` (12.5 rad per tick at
    the usual ranges: 12,500 rad/s at 1 kHz). Works on scalars or on arrays (one element per motor).
    The first reading is taken to lie in turn ``initial_turns`` (0: within [-p_max, p_max]); it must be
    known at start-up because a single wrapped reading cannot tell turns apart.
    """

    def __init__(self, p_max: float, initial_turns: int | npt.ArrayLike = 0) -> None:
        if not (math.isfinite(p_max) and p_max > 0):
            raise ValueError(f"PositionUnwrapper: p_max must be finite and > 0, got {p_max}")
        self.p_max = float(p_max)
        self.period = 2.0 * self.p_max
        self._initial_turns = np.asarray(initial_turns, dtype=np.float64)
        self._last: np.ndarray | float | None = None
        self._offset: np.ndarray | float | None = None

    def reset(self, initial_turns: int | npt.ArrayLike = 0) -> None:
        """Forget history; the next reading lies in turn ``initial_turns``."""
        self._initial_turns = np.asarray(initial_turns, dtype=np.float64)
        self._last = self._offset = None

    @property
    def turns(self) -> np.ndarray | None:
        """Whole periods (2 p_max) added so far, or None before the first reading."""
        if self._offset is None:
            return None
        return np.rint(np.asarray(self._offset) / self.period).astype(np.int64)

    def update(self, wrapped: ArrayLike) -> float | np.ndarray:
        """Feed the next reading(s) (rad); returns the continuous position(s) (rad)."""
        if isinstance(wrapped, float | int) and not isinstance(wrapped, bool) and self._initial_turns.ndim == 0:
            return self._update_scalar(float(wrapped))
        w = np.asarray(wrapped, dtype=np.float64)
        if self._last is None or self._offset is None:
            self._offset = np.broadcast_to(self._initial_turns * self.period, w.shape).astype(np.float64)
        else:
            if w.shape != np.shape(self._last):
                raise ValueError(f"PositionUnwrapper: shape changed from {np.shape(self._last)} to {w.shape}")
            d = w - self._last
            # jumped up by ~one period: the motor crossed -p_max going down, and vice versa
            self._offset = self._offset - self.period * (d > self.p_max) + self.period * (d < -self.p_max)
        self._last = w.copy()
        out = w + self._offset
        return float(out) if out.ndim == 0 else out

    def _update_scalar(self, w: float) -> float:
        """:meth:`update` for one motor (plain floats: ~10x cheaper than the array path per call)."""
        last, off = self._last, self._offset
        if last is None or off is None:
            o = float(self._initial_turns) * self.period
        else:
            if isinstance(last, np.ndarray) and last.ndim != 0:
                raise ValueError(f"PositionUnwrapper: shape changed from {np.shape(last)} to ()")
            o = float(off)
            d = w - float(last)
            if d > self.p_max:
                o -= self.period
            elif d < -self.p_max:
                o += self.period
        self._last, self._offset = w, o
        return w + o


def wrap_position(p: ArrayLike, p_max: float) -> float | np.ndarray:
    """Wrap a continuous position (rad) into [-p_max, p_max), as the firmware reports it."""
    x = (np.asarray(p, dtype=np.float64) + p_max) % (2.0 * p_max) - p_max
    return float(x) if x.ndim == 0 else x
