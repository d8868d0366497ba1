"""MIT actuator protocol codec: quantisation, command / reply frames, special frames, unwrapping,
and one round trip over a real python-can virtual bus."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tether.runtime.can import (
    MOTOR_MODELS,
    CubeMarsError,
    DamiaoStatus,
    FrameError,
    FrameErrorReason,
    MotorModel,
    PositionUnwrapper,
    ReplyError,
    SpecialFrame,
    TorqueCommandEncoder,
    classify_special,
    command_values,
    custom_model,
    decode_command,
    decode_reply,
    encode_command,
    encode_reply,
    float_to_uint,
    get_model,
    is_special,
    make_message,
    message_payload,
    special_frame,
    uint_to_float,
    wrap_position,
)

MODELS: list[MotorModel] = [
    *MOTOR_MODELS.values(),
    custom_model(p_max=4 * math.pi, v_max=21.0, t_max=7.5, kp_max=250.0, kd_max=2.5, maker="myactuator"),
]
MODEL_IDS = [m.name if m.name != "custom" else "custom-myactuator" for m in MODELS]


def _within_one_step(decoded: float, x: float, lo: float, hi: float, bits: int) -> bool:
    """floor quantisation: decoded lies in (clamped - step, clamped]."""
    step = (hi - lo) / ((1 << bits) - 1)
    xc = min(max(x, lo), hi)
    tol = 1e-9 * max(1.0, abs(lo), abs(hi))
    return xc - step - tol <= decoded <= xc + tol


# ------------------------------------------------------------------------------------ models


def test_registry_ranges_match_facts() -> None:
    expected = {
        "AK80-9": (50, 18, "cubemars"),
        "AK10-9": (50, 65, "cubemars"),
        "AK70-10": (50, 25, "cubemars"),
        "DM4310": (30, 10, "damiao"),
        "DM4340": (10, 28, "damiao"),
        "DM8009": (45, 54, "damiao"),
    }
    assert set(MOTOR_MODELS) == set(expected)
    for name, (v, t, maker) in expected.items():
        m = MOTOR_MODELS[name]
        assert (m.p_max, m.v_max, m.t_max, m.kp_max, m.kd_max, m.maker) == (12.5, v, t, 500, 5, maker)
    assert get_model("dm4310") is MOTOR_MODELS["DM4310"]
    with pytest.raises(KeyError, match="AK80-9"):
        get_model("AK80-6")
    assert MOTOR_MODELS["DM8009"].supports_fd and not MOTOR_MODELS["AK80-9"].supports_fd


@pytest.mark.parametrize(
    "kwargs, key",
    [
        ({"v_max": -1.0}, "v_max"),
        ({"t_max": 0.0}, "t_max"),
        ({"p_max": math.inf}, "p_max"),
        ({"kd_max": math.nan}, "kd_max"),
        ({"maker": "tmotor"}, "maker"),
    ],
)
def test_custom_model_validated(kwargs: dict, key: str) -> None:
    base = {"p_max": 12.5, "v_max": 30.0, "t_max": 10.0}
    with pytest.raises(ValueError, match=key):
        custom_model(**{**base, **kwargs})


# ------------------------------------------------------------------------------- quantisation


def test_float_to_uint_ends_and_clamping() -> None:
    assert float_to_uint(-12.5, -12.5, 12.5, 16) == 0
    assert float_to_uint(12.5, -12.5, 12.5, 16) == 0xFFFF
    assert float_to_uint(-100.0, -12.5, 12.5, 16) == 0
    assert float_to_uint(1e9, -12.5, 12.5, 16) == 0xFFFF
    assert float_to_uint(math.inf, 0.0, 500.0, 12) == 0xFFF
    # floor((0 + 12.5) * 65535 / 25) = floor(32767.5) = 32767
    assert float_to_uint(0.0, -12.5, 12.5, 16) == 32767
    assert uint_to_float(0, -54.0, 54.0, 12) == -54.0
    assert uint_to_float(0xFFF, -54.0, 54.0, 12) == pytest.approx(54.0, abs=1e-12)
    with pytest.raises(ValueError, match="NaN"):
        float_to_uint(math.nan, -1.0, 1.0, 12)
    with pytest.raises(ValueError):
        uint_to_float(0x1000, -1.0, 1.0, 12)


def test_float_to_uint_vectorised_matches_scalar() -> None:
    xs = np.linspace(-60.0, 60.0, 1001)
    us = float_to_uint(xs, -54.0, 54.0, 12)
    assert isinstance(us, np.ndarray)
    assert us.tolist() == [float_to_uint(float(x), -54.0, 54.0, 12) for x in xs]
    back = uint_to_float(us, -54.0, 54.0, 12)
    assert isinstance(back, np.ndarray) and back.shape == xs.shape


@settings(max_examples=300, deadline=None)
@given(
    lo=st.floats(-1e3, 1e3),
    width=st.floats(1e-3, 2e3),
    bits=st.sampled_from([12, 16]),
    frac=st.floats(-0.5, 1.5),
)
def test_quantisation_round_trip_within_one_step(lo: float, width: float, bits: int, frac: float) -> None:
    hi = lo + width
    x = lo + frac * width
    u = float_to_uint(x, lo, hi, bits)
    assert 0 <= u <= (1 << bits) - 1
    assert float_to_uint(np.array([x]), lo, hi, bits)[0] == u  # scalar fast path == numpy path
    assert uint_to_float(np.array([u]), lo, hi, bits)[0] == uint_to_float(u, lo, hi, bits)
    assert _within_one_step(uint_to_float(u, lo, hi, bits), x, lo, hi, bits)


# -------------------------------------------------------------------------------- command frames


def test_command_bytes_hand_computed_zero_ak80_9() -> None:
    # AK80-9, everything zero:
    #   p  = floor((0 + 12.5) * 65535 / 25)  = floor(32767.5) = 32767 = 0x7FFF
    #   v  = floor((0 + 50) * 4095 / 100)    = floor(2047.5)  = 2047  = 0x7FF
    #   kp = kd = 0 = 0x000
    #   t  = floor((0 + 18) * 4095 / 36)     = floor(2047.5)  = 2047  = 0x7FF
    #   bytes: 7F FF | 7F | F0 (v low nibble F, kp high nibble 0) | 00 | 00 | 07 (kd low 0, t high 7) | FF
    data = encode_command(get_model("AK80-9"), 0.0, 0.0, 0.0, 0.0, 0.0)
    assert data == bytes.fromhex("7F FF 7F F0 00 00 07 FF")


def test_command_bytes_hand_computed_dm4310() -> None:
    # DM4310 (p +-12.5, v +-30, kp 0..500, kd 0..5, t +-10), p=1, v=-3, kp=10, kd=0.5, t=2:
    #   p  = floor(13.5 * 65535 / 25) = floor(35388.9) = 35388 = 0x8A3C
    #   v  = floor(27 * 4095 / 60)    = floor(1842.75) = 1842  = 0x732
    #   kp = floor(10 * 4095 / 500)   = floor(81.9)    = 81    = 0x051
    #   kd = floor(0.5 * 4095 / 5)    = floor(409.5)   = 409   = 0x199
    #   t  = floor(12 * 4095 / 20)    = 2457 (exact)           = 0x999
    #   bytes: 8A 3C | 73 | 2|0 -> 20 | 51 | 19 | 9|9 -> 99 | 99
    model = get_model("DM4310")
    data = encode_command(model, 1.0, -3.0, 10.0, 0.5, 2.0)
    assert data == bytes.fromhex("8A 3C 73 20 51 19 99 99")
    cmd = decode_command(model, data)
    assert cmd.position == pytest.approx(35388 * 25 / 65535 - 12.5)
    assert cmd.velocity == pytest.approx(1842 * 60 / 4095 - 30)
    assert cmd.kp == pytest.approx(81 * 500 / 4095)
    assert cmd.kd == pytest.approx(409 * 5 / 4095)
    assert cmd.torque == pytest.approx(2.0)


def test_command_ends_of_ranges() -> None:
    m = get_model("DM8009")
    assert encode_command(m, -12.5, -45.0, 0.0, 0.0, -54.0) == bytes(8)
    # all at their maximum except t: FF FF | FF | FF | FF | FF | F0 | 00
    assert encode_command(m, 12.5, 45.0, 500.0, 5.0, -54.0) == bytes.fromhex("FF FF FF FF FF FF F0 00")


@pytest.mark.parametrize("model", MODELS, ids=MODEL_IDS)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_command_round_trip_every_model(model: MotorModel, data: st.DataObject) -> None:
    def f(lo: float, hi: float) -> float:
        # up to 20 % beyond both ends, to exercise clamping
        span = hi - lo
        return data.draw(st.floats(lo - 0.2 * span, hi + 0.2 * span, allow_nan=False))

    p, v = f(-model.p_max, model.p_max), f(-model.v_max, model.v_max)
    kp, kd, t = f(0.0, model.kp_max), f(0.0, model.kd_max), f(-model.t_max, model.t_max)
    frame = encode_command(model, p, v, kp, kd, t)
    assert len(frame) == 8 and not is_special(frame)
    cmd = decode_command(model, frame)
    assert _within_one_step(cmd.position, p, -model.p_max, model.p_max, 16)
    assert _within_one_step(cmd.velocity, v, -model.v_max, model.v_max, 12)
    assert _within_one_step(cmd.kp, kp, 0.0, model.kp_max, 12)
    assert _within_one_step(cmd.torque, t, -model.t_max, model.t_max, 12)
    # kd loses one more step only when the frame would otherwise read as a special frame
    kd_tol_steps = 2 if frame[:6] == b"\xff" * 6 and frame[6] == 0xEF else 1
    assert cmd.kd <= min(max(kd, 0.0), model.kd_max) + 1e-9
    assert cmd.kd >= min(max(kd, 0.0), model.kd_max) - kd_tol_steps * model.step("kd") - 1e-9


@pytest.mark.parametrize("model", MODELS, ids=MODEL_IDS)
@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_torque_encoder_and_command_values_match_the_full_codec(model: MotorModel, data: st.DataObject) -> None:
    """The controller's torque-mode encoder and the simulated motor's unchecked decode are the full
    codec's results byte for byte / bit for bit (they only skip work that cannot change them)."""
    span = 2.0 * model.t_max
    t = data.draw(st.floats(-model.t_max - 0.2 * span, model.t_max + 0.2 * span, allow_nan=False))
    frame = encode_command(model, 0.0, 0.0, 0.0, 0.0, t)
    assert TorqueCommandEncoder(model)(t) == frame
    def f(hi: float, lo: float | None = None) -> float:
        lo = -hi if lo is None else lo
        return data.draw(st.floats(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), allow_nan=False))

    any_frame = encode_command(model, f(model.p_max), f(model.v_max), f(model.kp_max, 0.0), f(model.kd_max, 0.0),
                               f(model.t_max))
    # decode_command returns command_values: check it against the frame's bit fields decoded with the
    # array path of uint_to_float (its own code), value for value
    b = any_frame
    fields = [((b[0] << 8) | b[1], -model.p_max, model.p_max, 16), ((b[2] << 4) | (b[3] >> 4), -model.v_max,
              model.v_max, 12), (((b[3] & 0xF) << 8) | b[4], 0.0, model.kp_max, 12),
              ((b[5] << 4) | (b[6] >> 4), 0.0, model.kd_max, 12), (((b[6] & 0xF) << 8) | b[7], -model.t_max,
              model.t_max, 12)]
    expected = tuple(float(uint_to_float(np.array([u]), lo, hi, bits)[0]) for u, lo, hi, bits in fields)
    assert command_values(model, any_frame) == expected
    c = decode_command(model, any_frame)
    assert (c.position, c.velocity, c.kp, c.kd, c.torque) == expected
    with pytest.raises(ValueError, match="t is NaN"):
        TorqueCommandEncoder(model)(math.nan)


def test_command_rejects_nan_and_bad_frames() -> None:
    m = get_model("AK10-9")
    with pytest.raises(ValueError, match="t is NaN"):
        encode_command(m, 0.0, 0.0, 0.0, 0.0, math.nan)
    with pytest.raises(FrameError) as e:
        decode_command(m, b"\x00" * 7)
    assert e.value.reason is FrameErrorReason.SHORT_FRAME
    with pytest.raises(FrameError) as e:
        decode_command(m, special_frame(SpecialFrame.ENTER_MOTOR_MODE))
    assert e.value.reason is FrameErrorReason.SPECIAL_FRAME


# ---------------------------------------------------------------------------------- reply frames


def test_reply_bytes_hand_computed_damiao() -> None:
    # DM4310, ESC_ID 1, enabled (status 1): byte0 = 1 << 4 | 1 = 0x11
    #   p = 0 -> 0x7FFF; v = 0 -> floor(30 * 4095 / 60) = 2047 = 0x7FF; t = 0 -> 0x7FF
    #   b3 = v >> 4 = 0x7F; b4 = (v & 0xF) << 4 | t >> 8 = 0xF7; b5 = t & 0xFF = 0xFF
    #   b6 = MOS 30 degC = 0x1E; b7 = rotor 25 degC = 0x19
    model = get_model("DM4310")
    data = encode_reply(model, 1, 0.0, 0.0, 0.0, temperature=30, rotor_temperature=25)
    assert data == bytes.fromhex("11 7F FF 7F F7 FF 1E 19")
    r = decode_reply(model, data, expected_id=1)
    assert r.motor_id == 1 and r.status == DamiaoStatus.ENABLED and r.enabled is True and r.ok
    assert r.temperature == 30 and r.rotor_temperature == 25
    assert r.position == pytest.approx(32767 * 25 / 65535 - 12.5)
    assert abs(r.position) <= model.step("p")


def test_reply_bytes_hand_computed_ak() -> None:
    # AK80-9, motor 3: p = 12.5 -> 0xFFFF; v = -50 -> 0x000; t = +18 -> 0xFFF
    #   b0 = 03; b1 b2 = FF FF; b3 = 00; b4 = 0 << 4 | 0xF = 0F; b5 = FF; b6 = 40 degC = 28; b7 = 00
    model = get_model("AK80-9")
    data = encode_reply(model, 3, 12.5, -50.0, 18.0, temperature=40)
    assert data == bytes.fromhex("03 FF FF 00 0F FF 28 00")
    r = decode_reply(model, data, expected_id=3)
    assert (r.motor_id, r.position, r.velocity, r.torque) == (3, 12.5, -50.0, pytest.approx(18.0))
    assert r.temperature == 40 and r.rotor_temperature is None and r.enabled is None
    assert r.status == 0 and r.status_text == "no error" and r.ok
    # AK's byte 6 is a signed temperature
    cold = decode_reply(model, encode_reply(model, 3, 0, 0, 0, temperature=-10), 3)
    assert cold.temperature == -10


@pytest.mark.parametrize("model", MODELS, ids=MODEL_IDS)
@settings(max_examples=100, deadline=None)
@given(
    fp=st.floats(-1.0, 1.0),
    fv=st.floats(-1.0, 1.0),
    ft=st.floats(-1.0, 1.0),
    temp=st.integers(0, 120),
    motor_id=st.integers(1, 0x0F),
)
def test_reply_round_trip_every_model(
    model: MotorModel, fp: float, fv: float, ft: float, temp: int, motor_id: int
) -> None:
    p, v, t = fp * model.p_max, fv * model.v_max, ft * model.t_max
    r = decode_reply(model, encode_reply(model, motor_id, p, v, t, temperature=temp), expected_id=motor_id)
    assert r.motor_id == motor_id and r.ok
    assert r.temperature == temp
    assert _within_one_step(r.position, p, -model.p_max, model.p_max, 16)
    assert _within_one_step(r.velocity, v, -model.v_max, model.v_max, 12)
    assert _within_one_step(r.torque, t, -model.t_max, model.t_max, 12)


def test_reply_clamps_out_of_range_values() -> None:
    model = get_model("DM4340")
    r = decode_reply(model, encode_reply(model, 2, 99.0, -99.0, 99.0), expected_id=2)
    assert r.position == 12.5 and r.velocity == -10.0 and r.torque == pytest.approx(28.0)


@pytest.mark.parametrize(
    "status, text",
    [
        (DamiaoStatus.OVER_VOLTAGE, "over-voltage"),
        (DamiaoStatus.UNDER_VOLTAGE, "under-voltage"),
        (DamiaoStatus.OVER_CURRENT, "over-current"),
        (DamiaoStatus.MOS_OVER_TEMPERATURE, "MOS over-temperature"),
        (DamiaoStatus.COIL_OVER_TEMPERATURE, "coil over-temperature"),
        (DamiaoStatus.COMMUNICATION_LOST, "communication lost"),
        (DamiaoStatus.OVERLOAD, "overload"),
    ],
)
def test_damiao_error_status_rejected_with_reason(status: DamiaoStatus, text: str) -> None:
    model = get_model("DM8009")
    data = encode_reply(model, 5, 0.0, 0.0, 0.0, status=status)
    assert data[0] == (int(status) << 4) | 5
    with pytest.raises(ReplyError) as e:
        decode_reply(model, data, expected_id=5)
    assert e.value.reason is FrameErrorReason.ERROR_STATUS
    assert text in str(e.value) and "0x05" in str(e.value)
    assert e.value.reply is not None and e.value.reply.status == status and not e.value.reply.ok
    # the caller may ask for the frame anyway (e.g. to log it)
    r = decode_reply(model, data, expected_id=5, check_status=False)
    assert not r.ok and r.status_text == text and r.enabled is False


def test_damiao_disabled_is_not_an_error_and_unknown_status_is() -> None:
    model = get_model("DM4310")
    r = decode_reply(model, encode_reply(model, 1, 0, 0, 0, status=DamiaoStatus.DISABLED), 1)
    assert r.ok and r.enabled is False and r.status_text == "disabled"
    with pytest.raises(ReplyError) as e:
        decode_reply(model, encode_reply(model, 1, 0, 0, 0, status=0x3), 1)
    assert e.value.reason is FrameErrorReason.UNKNOWN_STATUS and "0x3" in str(e.value)


@pytest.mark.parametrize("code", [c for c in CubeMarsError if c != 0])
def test_ak_error_code_rejected(code: CubeMarsError) -> None:
    model = get_model("AK70-10")
    with pytest.raises(ReplyError) as e:
        decode_reply(model, encode_reply(model, 4, 0, 0, 0, status=code), 4)
    assert e.value.reason is FrameErrorReason.ERROR_STATUS and code.text in str(e.value)


def test_malformed_replies_rejected_with_reason() -> None:
    ak, dm = get_model("AK80-9"), get_model("DM4310")
    good = encode_reply(ak, 2, 0.1, 0.2, 0.3)
    cases = [
        (ak, good[:7], 2, FrameErrorReason.SHORT_FRAME, "7 bytes"),
        (ak, b"", 2, FrameErrorReason.SHORT_FRAME, "0 bytes"),
        (ak, good + b"\x00", 2, FrameErrorReason.LONG_FRAME, "9 bytes"),
        (ak, good, 3, FrameErrorReason.UNKNOWN_ID, "0x02"),
        (ak, good, {1, 3, 4}, FrameErrorReason.UNKNOWN_ID, "0x02"),
        # Damiao compares the low nibble of ESC_ID: id 0x12 answers as 2, so 0x13 (-> 3) is unknown
        (dm, encode_reply(dm, 0x12, 0, 0, 0), 0x13, FrameErrorReason.UNKNOWN_ID, "0x02"),
        (ak, special_frame(SpecialFrame.ENTER_MOTOR_MODE), 2, FrameErrorReason.SPECIAL_FRAME, "special"),
    ]
    for model, data, expected, reason, text in cases:
        with pytest.raises(ReplyError) as e:
            decode_reply(model, data, expected_id=expected)
        assert e.value.reason is reason, (data, expected)
        assert text in str(e.value)
    assert decode_reply(ak, good, expected_id=[1, 2]).motor_id == 2
    assert decode_reply(dm, encode_reply(dm, 0x12, 0, 0, 0), expected_id=0x12).motor_id == 2


# --------------------------------------------------------------------------------- special frames


def test_special_frames() -> None:
    assert special_frame(SpecialFrame.ENTER_MOTOR_MODE) == bytes.fromhex("FF FF FF FF FF FF FF FC")
    assert special_frame(SpecialFrame.EXIT_MOTOR_MODE) == bytes.fromhex("FF FF FF FF FF FF FF FD")
    assert special_frame(SpecialFrame.SET_ZERO) == bytes.fromhex("FF FF FF FF FF FF FF FE")
    assert special_frame(SpecialFrame.CLEAR_ERROR, get_model("DM4310")) == bytes.fromhex("FF" * 7 + "FB")
    with pytest.raises(ValueError, match="Damiao only"):
        special_frame(SpecialFrame.CLEAR_ERROR, get_model("AK80-9"))
    for kind in SpecialFrame:
        assert classify_special(special_frame(kind)) is kind
    assert classify_special(b"\xff" * 8) is None
    assert classify_special(b"\xff" * 7) is None
    assert classify_special(bytes.fromhex("FF FF FF FF FF FF FE FC")) is None
    assert not is_special(encode_command(get_model("AK80-9"), 0, 0, 0, 0, 0))


@pytest.mark.parametrize("t_code", [0xFFB, 0xFFC, 0xFFD, 0xFFE])
def test_command_never_collides_with_special_frames(t_code: int) -> None:
    m = get_model("DM4340")
    t = uint_to_float(t_code, -m.t_max, m.t_max, 12) + 1e-9  # lands on t_code after floor
    frame = encode_command(m, 12.5, 10.0, 500.0, 5.0, t)
    assert not is_special(frame)
    assert frame == b"\xff" * 6 + bytes((0xEF, t_code & 0xFF))  # kd one step lower, t untouched


# ------------------------------------------------------------------------------------ unwrapping


def test_unwrap_across_the_wrap() -> None:
    u = PositionUnwrapper(12.5)
    out = [u.update(p) for p in (12.0, 12.4, -12.4, -12.0, -12.4, 12.4, 12.0)]
    assert out == pytest.approx([12.0, 12.4, 12.6, 13.0, 12.6, 12.4, 12.0])
    assert int(u.turns) == 0
    u.reset(initial_turns=-1)
    assert u.update(0.0) == pytest.approx(-25.0)
    assert wrap_position(13.0, 12.5) == pytest.approx(-12.0)


@settings(max_examples=100, deadline=None)
@given(
    start=st.floats(-100.0, 100.0),
    steps=st.lists(st.floats(-11.0, 11.0), min_size=1, max_size=200),
    model_name=st.sampled_from(sorted(MOTOR_MODELS)),
)
def test_unwrap_random_multi_turn_trajectory(start: float, steps: list[float], model_name: str) -> None:
    """True motion -> wrapped, quantised reply -> unwrapped == true motion within one step."""
    model = MOTOR_MODELS[model_name]
    truth = start + np.concatenate([[0.0], np.cumsum(steps)])
    period = 2 * model.p_max
    # the start-up turn must be known (one wrapped reading cannot tell turns apart)
    turns0 = round((truth[0] - wrap_position(truth[0], model.p_max)) / period)
    u = PositionUnwrapper(model.p_max, initial_turns=turns0)
    step = model.step("p")
    for x in truth:
        reply = decode_reply(model, encode_reply(model, 1, wrap_position(x, model.p_max), 0.0, 0.0), 1)
        assert abs(u.update(reply.position) - x) <= step + 1e-9


@settings(max_examples=100, deadline=None)
@given(start=st.integers(-8, 8), moves=st.lists(st.sampled_from([-1, 1]), min_size=1, max_size=50))
def test_unwrap_readings_on_the_seam(start: int, moves: list[int]) -> None:
    """Positions exactly on +-p_max (the same point) and small steps around them."""
    p_max = 12.5
    truth = [p_max * (2 * start + 1)]
    for m in moves:
        truth.append(truth[-1] + m * 0.3)
        truth.append(p_max * (2 * round((truth[-1] - p_max) / (2 * p_max)) + 1))  # back on a seam
    u = PositionUnwrapper(p_max, initial_turns=round((truth[0] - wrap_position(truth[0], p_max)) / 25))
    for x in truth:
        assert u.update(wrap_position(x, p_max)) == pytest.approx(x, abs=1e-9)


def test_unwrap_vectorised() -> None:
    rng = np.random.default_rng(0)
    n, ticks, p_max = 7, 2000, 12.5
    vel = rng.uniform(-8.0, 8.0, n)  # rad per tick, well under p_max
    truth = vel[None, :] * np.arange(ticks)[:, None] + rng.uniform(-5, 5, n)
    u = PositionUnwrapper(p_max)
    out = np.array([u.update(wrap_position(row, p_max)) for row in truth])
    assert np.allclose(out, truth, atol=1e-9)
    assert isinstance(out[0], np.ndarray)
    with pytest.raises(ValueError, match="shape"):
        u.update(np.zeros(3))


# ------------------------------------------------------------------------------ python-can frames


@pytest.mark.parametrize("fd", [False, True])
def test_round_trip_over_python_can_virtual_bus(fd: bool) -> None:
    """Host sends a command; a 'motor' on the same virtual channel decodes it and answers."""
    model = get_model("DM4310")
    channel = f"test_can_mit_roundtrip_{int(fd)}"
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    motor = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        cmd_id, reply_id = 0x01, 0x11
        host.send(make_message(cmd_id, encode_command(model, 0.5, 1.0, 20.0, 0.3, -2.0), fd=fd))
        msg = motor.recv(timeout=2.0)
        assert msg is not None and msg.is_fd == fd and not msg.is_extended_id
        cmd = decode_command(model, message_payload(msg, cmd_id))
        assert cmd.torque == pytest.approx(-2.0, abs=model.step("t"))
        assert cmd.kp == pytest.approx(20.0, abs=model.step("kp"))
        motor.send(make_message(reply_id, encode_reply(model, cmd_id, 0.25, -1.5, cmd.torque, 33), fd=fd))
        back = host.recv(timeout=2.0)
        assert back is not None and back.arbitration_id == reply_id
        r = decode_reply(model, message_payload(back, reply_id), expected_id=cmd_id)
        assert r.motor_id == 1 and r.temperature == 33
        assert r.position == pytest.approx(0.25, abs=model.step("p"))
        assert r.velocity == pytest.approx(-1.5, abs=model.step("v"))
        assert host.recv(timeout=0.0) is None  # nothing echoed back to the sender
    finally:
        host.shutdown()
        motor.shutdown()


def test_message_helpers_check_ids() -> None:
    msg = make_message(0x11, bytes(8))
    assert msg.arbitration_id == 0x11 and not msg.is_extended_id and not msg.is_fd
    with pytest.raises(FrameError) as e:
        message_payload(msg, 0x12)
    assert e.value.reason is FrameErrorReason.UNKNOWN_ID and "0x011" in str(e.value)
    ext = can.Message(arbitration_id=0x11, data=bytes(8), is_extended_id=True)
    with pytest.raises(FrameError, match="extended"):
        message_payload(ext)
    with pytest.raises(ValueError, match="11-bit"):
        make_message(0x800, bytes(8))
    padded = can.Message(arbitration_id=0x11, data=bytes(8) + bytes(4), is_fd=True, is_extended_id=False)
    assert message_payload(padded) == bytes(8)


def test_frames_keep_their_bytes_through_the_virtual_bus_deep_copy() -> None:
    """python-can's virtual bus deep-copies each frame per receiver; Payload makes that copy cheap
    and must keep it exact: the same bytes, a distinct buffer, still a bytearray."""
    import copy

    from tether.runtime.can.frames import Payload, make_message

    p = Payload(bytes(range(8)))
    c = copy.deepcopy(p)
    assert c == p and c is not p and isinstance(c, bytearray)
    c[0] = 0xFF
    assert p[0] == 0  # the copy does not share the sender's buffer
    channel = f"payload-{id(p)}"
    with can.Bus(interface="virtual", channel=channel) as tx, can.Bus(interface="virtual", channel=channel) as rx:
        sent = make_message(0x01, bytes(range(8)), fd=True)
        assert isinstance(sent.data, Payload)
        tx.send(sent)
        got = rx.recv(1.0)
        assert got is not None and got.data is not sent.data and bytes(got.data) == bytes(range(8))
        assert got.arbitration_id == 0x01 and got.is_fd and got.bitrate_switch
