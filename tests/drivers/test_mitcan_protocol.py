"""The MIT-mode CAN codec, byte for byte, with hand-derived frames.

Ranges used throughout (written out here so a preset edit cannot change the
expectations): p ±12.5 rad, v ±65 rad/s, kp 0..500, kd 0..5, t ±18 N m.
Encoding is u = int((x - lo) * (2**bits - 1) / (hi - lo)) after clamping.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reflexd.drivers.errors import ProtocolError
from reflexd.drivers.mitcan.protocol import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    PRESETS,
    ZERO_POSITION,
    MitCommand,
    MitProtocolError,
    MitReply,
    MotorRanges,
    float_to_uint,
    motor_ranges,
    pack_command,
    pack_reply,
    special_frame_name,
    uint_to_float,
    unpack_command,
    unpack_reply,
)

R = MotorRanges(-12.5, 12.5, -65.0, 65.0, 0.0, 500.0, 0.0, 5.0, -18.0, 18.0)


# -- scaling -----------------------------------------------------------------
def test_float_to_uint_follows_the_formula():
    # centre of ±12.5 on 16 bits: 12.5 * 65535 / 25 = 32767.5 -> 32767 (truncation)
    assert float_to_uint(0.0, -12.5, 12.5, 16) == 32767
    assert float_to_uint(-12.5, -12.5, 12.5, 16) == 0
    assert float_to_uint(12.5, -12.5, 12.5, 16) == 0xFFFF
    # 1.0 in 0..5 on 12 bits: 4095 / 5 = 819
    assert float_to_uint(1.0, 0.0, 5.0, 12) == 819
    # clamped silently
    assert float_to_uint(99.0, -12.5, 12.5, 16) == 0xFFFF
    assert float_to_uint(-99.0, 0.0, 5.0, 12) == 0


def test_uint_to_float_follows_the_formula():
    assert uint_to_float(0, -12.5, 12.5, 16) == -12.5
    assert uint_to_float(0xFFFF, -12.5, 12.5, 16) == 12.5
    assert uint_to_float(819, 0.0, 5.0, 12) == pytest.approx(819 * 5.0 / 4095)
    assert uint_to_float(2047, -18.0, 18.0, 12) == pytest.approx(2047 * 36.0 / 4095 - 18.0)


@pytest.mark.parametrize("x", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_refused(x):
    with pytest.raises(ValueError):
        float_to_uint(x, -1.0, 1.0, 12)
    with pytest.raises(ValueError, match="kd"):
        pack_command(0.0, 0.0, 0.0, x, 0.0, R)


def test_bad_field_arguments_are_value_errors():
    with pytest.raises(ValueError):
        float_to_uint(0.0, 1.0, 1.0, 12)
    with pytest.raises(ValueError):
        float_to_uint(0.0, -1.0, 1.0, 0)
    with pytest.raises(ValueError):
        uint_to_float(4096, -1.0, 1.0, 12)
    with pytest.raises(ValueError):
        uint_to_float(-1, -1.0, 1.0, 12)


# -- commands ----------------------------------------------------------------
def test_centred_command():
    # p 0 -> 0x7FFF (32767.5 truncated); v 0 -> 65 * 4095 / 130 = 2047.5 -> 0x7FF;
    # kp 0 -> 0x000; kd 0 -> 0x000; t 0 -> 18 * 4095 / 36 = 2047.5 -> 0x7FF.
    # bytes: 7F FF | v[11:4]=7F | v[3:0]=F, kp[11:8]=0 -> F0 | kp[7:0]=00 | kd[11:4]=00 |
    #        kd[3:0]=0, t[11:8]=7 -> 07 | t[7:0]=FF
    assert pack_command(0.0, 0.0, 0.0, 0.0, 0.0, R) == bytes.fromhex("7FFF 7F F0 00 00 07 FF")


def test_extreme_commands():
    # every field at its top: all ones
    assert pack_command(12.5, 65.0, 500.0, 5.0, 18.0, R) == bytes.fromhex("FFFF FFFFFF FFFFFF")
    # every field at its bottom: all zeros
    assert pack_command(-12.5, -65.0, 0.0, 0.0, -18.0, R) == bytes.fromhex("0000 000000 000000")


def test_out_of_range_command_is_clamped():
    # p 100 -> 0xFFFF; v -1000 -> 0x000; kp 1e6 -> 0xFFF; kd -3 -> 0x000; t 1e9 -> 0xFFF
    # bytes: FF FF | 00 | v 0, kp F -> 0F | FF | kd 00 | kd 0, t F -> 0F | FF
    assert pack_command(100.0, -1000.0, 1e6, -3.0, 1e9, R) == bytes.fromhex("FFFF 00 0F FF 00 0F FF")


def test_mixed_command():
    # p 1.0:   13.5 * 65535 / 25 = 35388.9  -> 35388 = 0x8A3C
    # v -2.0:  63 * 4095 / 130   = 1984.5   -> 1984  = 0x7C0
    # kp 50:   50 * 4095 / 500   = 409.5    -> 409   = 0x199
    # kd 1.0:  1 * 4095 / 5      = 819      -> 819   = 0x333
    # t 3.0:   21 * 4095 / 36    = 2388.75  -> 2388  = 0x954
    # bytes: 8A 3C | 7C | v 0, kp 1 -> 01 | 99 | 33 | kd 3, t 9 -> 39 | 54
    frame = pack_command(1.0, -2.0, 50.0, 1.0, 3.0, R)
    assert frame == bytes.fromhex("8A3C 7C 01 99 33 39 54")
    cmd = unpack_command(frame, R)
    assert isinstance(cmd, MitCommand)
    assert cmd.p_rad == pytest.approx(35388 * 25 / 65535 - 12.5)
    assert cmd.kp == pytest.approx(409 * 500 / 4095)
    assert cmd.t_nm == pytest.approx(2388 * 36 / 4095 - 18)


def test_special_frames():
    assert ENTER_MOTOR_MODE == bytes.fromhex("FFFFFFFFFFFFFFFC")
    assert EXIT_MOTOR_MODE == bytes.fromhex("FFFFFFFFFFFFFFFD")
    assert ZERO_POSITION == bytes.fromhex("FFFFFFFFFFFFFFFE")
    assert [special_frame_name(f) for f in (ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, ZERO_POSITION)] == \
        ["enter", "exit", "zero"]
    assert special_frame_name(bytes(8)) is None
    with pytest.raises(MitProtocolError, match="special"):
        unpack_command(EXIT_MOTOR_MODE, R)


# -- replies -----------------------------------------------------------------
def test_centred_reply():
    # id 01 | p 7FFF | v[11:4]=7F | v[3:0]=F, t[11:8]=7 -> F7 | t[7:0]=FF
    reply = unpack_reply(bytes.fromhex("01 7FFF 7F F7 FF"), R)
    assert reply == MitReply(1, 32767 * 25 / 65535 - 12.5, 2047 * 130 / 4095 - 65.0,
                             2047 * 36 / 4095 - 18.0, None, None)
    assert abs(reply.p_rad) < 25 / 65535


def test_mixed_reply():
    # id 02 | p 8A3C (35388) | v 7C0 (1984): 7C, then v[3:0]=0 with t[11:8]=9 -> 09 | t[7:0] 54 (t 0x954)
    data = bytes.fromhex("02 8A3C 7C 09 54")
    reply = unpack_reply(data, R)
    assert reply.motor_id == 2
    assert reply.p_rad == pytest.approx(35388 * 25 / 65535 - 12.5)
    assert reply.v_rad_s == pytest.approx(1984 * 130 / 4095 - 65)
    assert reply.t_nm == pytest.approx(2388 * 36 / 4095 - 18)
    assert reply.temperature_c is None and reply.error_code is None
    assert pack_reply(2, reply.p_rad, reply.v_rad_s, reply.t_nm, R) == data


def test_eight_byte_reply_has_temperature_and_error_code():
    # id 01 | p FFFF | v FFF, t FFF -> FF FF FF | temperature 0x55 = 85 - 40 = 45 °C | error 0x07
    reply = unpack_reply(bytes.fromhex("01 FFFF FFFFFF 55 07"), R)
    assert reply == MitReply(1, 12.5, 65.0, 18.0, 45.0, 7)
    assert pack_reply(1, 12.5, 65.0, 18.0, R, temperature_c=45.0, error_code=7) == \
        bytes.fromhex("01FFFFFFFFFF5507")
    assert unpack_reply(bytes.fromhex("01FFFFFFFFFF5507"), R, temperature_offset_c=0).temperature_c == 85.0


@pytest.mark.parametrize("length", [0, 1, 5, 7, 9, 12])
def test_wrong_reply_length_says_which(length):
    with pytest.raises(MitProtocolError, match=f"{length} bytes"):
        unpack_reply(bytes(length), R)


@pytest.mark.parametrize("data", [None, 5, "017fff7ff7ff", [1, 2, 3, 4, 5, 6], 1.5])
def test_wrong_reply_type_says_which(data):
    with pytest.raises(MitProtocolError, match="expected bytes"):
        unpack_reply(data, R)


def test_protocol_error_is_in_the_tree():
    err = MitProtocolError("reply: 3 bytes")
    assert isinstance(err, ProtocolError)
    assert err.device == "mitcan" and "3 bytes" in str(err)


def test_wrong_command_length():
    with pytest.raises(MitProtocolError, match="7 bytes"):
        unpack_command(bytes(7), R)


# -- ranges ------------------------------------------------------------------
def test_ranges_validate_and_presets_resolve():
    with pytest.raises(ValueError, match="p_min_rad"):
        MotorRanges(1.0, 1.0, -1, 1, 0, 1, 0, 1, -1, 1)
    with pytest.raises(ValueError, match="t_max_nm"):
        MotorRanges(-1, 1, -1, 1, 0, 1, 0, 1, -1, math.inf)
    assert motor_ranges("mini_cheetah") is PRESETS["mini_cheetah"]
    assert motor_ranges(R) is R
    with pytest.raises(ValueError, match="valid: .*ak80_9"):
        motor_ranges("nope")
    for ranges in PRESETS.values():
        assert ranges.kp_min == 0.0 and ranges.p_min_rad == -ranges.p_max_rad


# -- properties --------------------------------------------------------------
def _step(lo, hi, bits):
    return (hi - lo) / ((1 << bits) - 1)


finite = dict(allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(p=st.floats(-12.5, 12.5, **finite), v=st.floats(-65, 65, **finite), kp=st.floats(0, 500, **finite),
       kd=st.floats(0, 5, **finite), t=st.floats(-18, 18, **finite))
def test_command_round_trip_within_one_step(p, v, kp, kd, t):
    cmd = unpack_command(pack_command(p, v, kp, kd, t, R), R)
    eps = 1e-9
    assert abs(cmd.p_rad - p) <= _step(-12.5, 12.5, 16) + eps
    assert abs(cmd.v_rad_s - v) <= _step(-65, 65, 12) + eps
    assert abs(cmd.kp - kp) <= _step(0, 500, 12) + eps
    assert abs(cmd.kd - kd) <= _step(0, 5, 12) + eps
    assert abs(cmd.t_nm - t) <= _step(-18, 18, 12) + eps


@settings(max_examples=300, deadline=None)
@given(motor_id=st.integers(0, 255), p=st.floats(-12.5, 12.5, **finite), v=st.floats(-65, 65, **finite),
       t=st.floats(-18, 18, **finite),
       extra=st.none() | st.tuples(st.integers(-40, 215), st.integers(0, 255)))
def test_reply_round_trip_within_one_step(motor_id, p, v, t, extra):
    temperature, error = extra if extra else (None, None)
    reply = unpack_reply(pack_reply(motor_id, p, v, t, R, temperature, error), R)
    assert reply.motor_id == motor_id
    assert abs(reply.p_rad - p) <= _step(-12.5, 12.5, 16) + 1e-9
    assert abs(reply.v_rad_s - v) <= _step(-65, 65, 12) + 1e-9
    assert abs(reply.t_nm - t) <= _step(-18, 18, 12) + 1e-9
    assert (reply.temperature_c, reply.error_code) == ((temperature, error) if extra else (None, None))


@settings(max_examples=500, deadline=None)
@given(data=st.binary(max_size=16))
def test_fuzz_unpack_reply_only_raises_protocol_errors(data):
    try:
        reply = unpack_reply(data, R)
    except MitProtocolError:
        assert len(data) not in (6, 8)
        return
    assert len(data) in (6, 8)
    assert reply.motor_id == data[0]
    assert -12.5 <= reply.p_rad <= 12.5 and -65 <= reply.v_rad_s <= 65 and -18 <= reply.t_nm <= 18


@settings(max_examples=200, deadline=None)
@given(frame=st.binary(min_size=6, max_size=8), cut=st.integers(0, 8))
def test_fuzz_truncated_replies(frame, cut):
    for data in (frame[:cut], bytearray(frame[:cut]), memoryview(frame)[:cut]):
        if len(data) in (6, 8):
            assert unpack_reply(data, R).motor_id == frame[0]
        else:
            with pytest.raises(MitProtocolError):
                unpack_reply(data, R)
