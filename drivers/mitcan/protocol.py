"""The MIT-mode CAN frame codec: pure functions from numbers to bytes and back.

No I/O and no state: everything here is safe from any thread.

**Command** (host -> motor, 11-bit id = motor id, 8 bytes), fields MSB first:
position 16 bit, velocity 12, kp 12, kd 12, feed-forward torque 12::

    byte 0  p[15:8]          byte 4  kp[7:0]
    byte 1  p[7:0]           byte 5  kd[11:4]
    byte 2  v[11:4]          byte 6  kd[3:0] << 4 | t[11:8]
    byte 3  v[3:0] << 4 | kp[11:8]   byte 7  t[7:0]

**Reply** (motor -> host id, motor id in byte 0), 6 bytes: id, p 16 bit,
v 12, torque 12 (``id, p[15:8], p[7:0], v[11:4], v[3:0] << 4 | t[11:8],
t[7:0]``); newer firmware sends 8 bytes, adding a temperature byte and an
error-code byte.

**Scaling** (:func:`float_to_uint`, :func:`uint_to_float`): a field of
``bits`` bits maps ``[lo, hi]`` linearly onto ``0 .. 2**bits - 1``;
encoding truncates, so a decoded value lies within one quantisation step
``(hi - lo) / (2**bits - 1)`` below the encoded one. The ranges differ per
motor model and are configuration (:class:`MotorRanges`, :data:`PRESETS`).

**Out-of-range and non-finite values.** Encoding clamps finite values into
``[lo, hi]`` *silently*; the actuator layer
(:class:`reflexd.drivers.actuator.JointActuator`) refuses out-of-range
commands before they reach the codec, so a command sent through it is never
clamped. A non-finite value (NaN, ±inf) cannot be encoded and raises
``ValueError`` (a bad argument, not bad bytes). Bytes that do not decode
(wrong type, wrong length) raise :class:`MitProtocolError`.

Units: positions rad, velocities rad/s, kp N m/rad, kd N m s/rad, torques
N m, temperature °C.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from types import MappingProxyType
from typing import NamedTuple

from reflexd.drivers.errors import ProtocolError

__all__ = [
    "P_BITS", "V_BITS", "KP_BITS", "KD_BITS", "T_BITS",
    "COMMAND_LENGTH", "REPLY_LENGTHS", "TEMPERATURE_OFFSET_C",
    "ENTER_MOTOR_MODE", "EXIT_MOTOR_MODE", "ZERO_POSITION",
    "MitProtocolError", "MotorRanges", "PRESETS", "motor_ranges",
    "MitCommand", "MitReply",
    "float_to_uint", "uint_to_float",
    "pack_command", "unpack_command", "pack_reply", "unpack_reply", "special_frame_name",
]

P_BITS = 16
V_BITS = 12
KP_BITS = 12
KD_BITS = 12
T_BITS = 12

COMMAND_LENGTH = 8
#: a reply is 6 bytes, or 8 with temperature and error code
REPLY_LENGTHS = (6, 8)
#: the temperature byte of an 8-byte reply is ``°C + 40`` (unverified: keep it an argument)
TEMPERATURE_OFFSET_C = 40

ENTER_MOTOR_MODE = bytes([0xFF] * 7 + [0xFC])
EXIT_MOTOR_MODE = bytes([0xFF] * 7 + [0xFD])
ZERO_POSITION = bytes([0xFF] * 7 + [0xFE])

_SPECIAL = {ENTER_MOTOR_MODE: "enter", EXIT_MOTOR_MODE: "exit", ZERO_POSITION: "zero"}
_DEVICE = "mitcan"


class MitProtocolError(ProtocolError):
    """Bytes that are not a valid MIT-mode frame; the message says what is wrong."""

    def __init__(self, message: str, device: str = _DEVICE) -> None:
        super().__init__(device, message)


@dataclass(frozen=True)
class MotorRanges:
    """The encoding ranges of one motor model (the firmware's constants).

    Attributes:
        p_min_rad, p_max_rad: position range, rad.
        v_min_rad_s, v_max_rad_s: velocity range, rad/s.
        kp_min, kp_max: position gain range, N m/rad.
        kd_min, kd_max: velocity gain range, N m s/rad.
        t_min_nm, t_max_nm: torque range (feed-forward and reply), N m.

    Raises ValueError naming the field when a value is not finite or a low
    end is not below its high end.
    """

    p_min_rad: float
    p_max_rad: float
    v_min_rad_s: float
    v_max_rad_s: float
    kp_min: float
    kp_max: float
    kd_min: float
    kd_max: float
    t_min_nm: float
    t_max_nm: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"MotorRanges.{f.name} must be a finite number, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        for lo, hi in (("p_min_rad", "p_max_rad"), ("v_min_rad_s", "v_max_rad_s"),
                       ("kp_min", "kp_max"), ("kd_min", "kd_max"), ("t_min_nm", "t_max_nm")):
            if not getattr(self, lo) < getattr(self, hi):
                raise ValueError(f"MotorRanges.{lo} ({getattr(self, lo)}) must be below "
                                 f"MotorRanges.{hi} ({getattr(self, hi)})")

    @classmethod
    def symmetric(cls, p_max_rad: float, v_max_rad_s: float, t_max_nm: float,
                  kp_max: float = 500.0, kd_max: float = 5.0) -> MotorRanges:
        """Ranges ``±p, ±v, ±t`` with gains from 0 (the usual firmware layout)."""
        return cls(-p_max_rad, p_max_rad, -v_max_rad_s, v_max_rad_s,
                   0.0, kp_max, 0.0, kd_max, -t_max_nm, t_max_nm)


#: Named ranges of common motors. Every entry is (unverified): values as
#: commonly published for the firmware; check them against your motor's
#: manual and firmware before use, or give explicit numbers.
#:
#: * ``mini_cheetah`` — Mini-Cheetah-style firmware: ±12.5 rad, ±65 rad/s, ±18 N m (unverified)
#: * ``ak10_9`` — ±12.5 rad, ±50 rad/s, ±65 N m (unverified)
#: * ``ak60_6`` — ±12.5 rad, ±45 rad/s, ±15 N m (unverified)
#: * ``ak70_10`` — ±12.5 rad, ±50 rad/s, ±25 N m (unverified)
#: * ``ak80_6`` — ±12.5 rad, ±76 rad/s, ±12 N m (unverified)
#: * ``ak80_9`` — ±12.5 rad, ±50 rad/s, ±18 N m (unverified)
#:
#: All with kp 0..500 N m/rad and kd 0..5 N m s/rad (unverified).
PRESETS: Mapping[str, MotorRanges] = MappingProxyType({
    "mini_cheetah": MotorRanges.symmetric(12.5, 65.0, 18.0),
    "ak10_9": MotorRanges.symmetric(12.5, 50.0, 65.0),
    "ak60_6": MotorRanges.symmetric(12.5, 45.0, 15.0),
    "ak70_10": MotorRanges.symmetric(12.5, 50.0, 25.0),
    "ak80_6": MotorRanges.symmetric(12.5, 76.0, 12.0),
    "ak80_9": MotorRanges.symmetric(12.5, 50.0, 18.0),
})


def motor_ranges(spec: str | MotorRanges) -> MotorRanges:
    """The ranges a configuration names: a :data:`PRESETS` key or explicit ranges.

    Raises ValueError for an unknown name (listing the valid ones) or another type.
    """
    if isinstance(spec, MotorRanges):
        return spec
    if isinstance(spec, str):
        try:
            return PRESETS[spec]
        except KeyError:
            raise ValueError(f"unknown motor ranges preset {spec!r}; valid: {', '.join(sorted(PRESETS))}"
                             ) from None
    raise ValueError(f"motor ranges must be a preset name or MotorRanges, got {type(spec).__name__}")


class MitCommand(NamedTuple):
    """A decoded command frame (rad, rad/s, N m/rad, N m s/rad, N m)."""

    p_rad: float
    v_rad_s: float
    kp: float
    kd: float
    t_nm: float


class MitReply(NamedTuple):
    """A decoded reply: state of motor ``motor_id`` *before* the frame it answers.

    ``temperature_c`` (°C) and ``error_code`` are None for a 6-byte reply.
    """

    motor_id: int
    p_rad: float
    v_rad_s: float
    t_nm: float
    temperature_c: float | None = None
    error_code: int | None = None


def _check_field(lo: float, hi: float, bits: int) -> int:
    if isinstance(bits, bool) or not isinstance(bits, int) or not 1 <= bits <= 32:
        raise ValueError(f"bits must be an int in 1..32, got {bits!r}")
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"range [{lo}, {hi}] must be finite with lo < hi")
    return (1 << bits) - 1


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """``int((x - lo) * (2**bits - 1) / (hi - lo))`` after clamping ``x`` into ``[lo, hi]``.

    Clamping is silent. Raises ValueError when ``x`` is not finite or the
    range/bit count is invalid.
    """
    top = _check_field(lo, hi, bits)
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"cannot encode non-finite value {x!r}")
    x = min(max(x, lo), hi)
    return min(int((x - lo) * top / (hi - lo)), top)


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    """``u * (hi - lo) / (2**bits - 1) + lo``. Raises ValueError when ``u`` is outside 0..2**bits-1."""
    top = _check_field(lo, hi, bits)
    if isinstance(u, bool) or not isinstance(u, int) or not 0 <= u <= top:
        raise ValueError(f"{u!r} is not a {bits}-bit unsigned value")
    return u * (hi - lo) / top + lo


def _encode(name: str, x: float, lo: float, hi: float, bits: int) -> int:
    try:
        value = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {x!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{name} is {value!r}: cannot encode a non-finite value")
    return float_to_uint(value, lo, hi, bits)


def pack_command(p_rad: float, v_rad_s: float, kp: float, kd: float, t_nm: float,
                 ranges: MotorRanges) -> bytes:
    """The 8-byte command frame. Values are clamped into ``ranges`` silently.

    Raises ValueError naming the field when a value is not a finite number.
    """
    p = _encode("p_rad", p_rad, ranges.p_min_rad, ranges.p_max_rad, P_BITS)
    v = _encode("v_rad_s", v_rad_s, ranges.v_min_rad_s, ranges.v_max_rad_s, V_BITS)
    kp_u = _encode("kp", kp, ranges.kp_min, ranges.kp_max, KP_BITS)
    kd_u = _encode("kd", kd, ranges.kd_min, ranges.kd_max, KD_BITS)
    t = _encode("t_nm", t_nm, ranges.t_min_nm, ranges.t_max_nm, T_BITS)
    return bytes((
        p >> 8, p & 0xFF,
        v >> 4, (v & 0xF) << 4 | kp_u >> 8, kp_u & 0xFF,
        kd_u >> 4, (kd_u & 0xF) << 4 | t >> 8, t & 0xFF,
    ))


def _as_bytes(data: object, what: str) -> bytes:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MitProtocolError(f"{what}: expected bytes, got {type(data).__name__}")
    return bytes(data)


def unpack_command(data: bytes, ranges: MotorRanges) -> MitCommand:
    """Decode an 8-byte command frame.

    Raises MitProtocolError for a wrong type, a wrong length or a special
    frame (enter/exit/zero are not commands).
    """
    raw = _as_bytes(data, "command")
    if len(raw) != COMMAND_LENGTH:
        raise MitProtocolError(f"command: {len(raw)} bytes, expected {COMMAND_LENGTH}")
    if raw in _SPECIAL:
        raise MitProtocolError(f"command: {raw.hex()} is the special frame {_SPECIAL[raw]!r}")
    p = raw[0] << 8 | raw[1]
    v = raw[2] << 4 | raw[3] >> 4
    kp = (raw[3] & 0xF) << 8 | raw[4]
    kd = raw[5] << 4 | raw[6] >> 4
    t = (raw[6] & 0xF) << 8 | raw[7]
    r = ranges
    return MitCommand(
        uint_to_float(p, r.p_min_rad, r.p_max_rad, P_BITS),
        uint_to_float(v, r.v_min_rad_s, r.v_max_rad_s, V_BITS),
        uint_to_float(kp, r.kp_min, r.kp_max, KP_BITS),
        uint_to_float(kd, r.kd_min, r.kd_max, KD_BITS),
        uint_to_float(t, r.t_min_nm, r.t_max_nm, T_BITS),
    )


def pack_reply(motor_id: int, p_rad: float, v_rad_s: float, t_nm: float, ranges: MotorRanges,
               temperature_c: float | None = None, error_code: int | None = None,
               temperature_offset_c: int = TEMPERATURE_OFFSET_C) -> bytes:
    """A reply frame as a motor sends it: 6 bytes, or 8 when ``temperature_c``
    and ``error_code`` are both given.

    Values are clamped into ``ranges`` silently; the temperature is rounded
    and clamped to the byte. Raises ValueError for a motor id outside
    0..255, an error code outside 0..255 or a non-finite value.
    """
    if isinstance(motor_id, bool) or not isinstance(motor_id, int) or not 0 <= motor_id <= 0xFF:
        raise ValueError(f"motor_id must be an int in 0..255, got {motor_id!r}")
    p = _encode("p_rad", p_rad, ranges.p_min_rad, ranges.p_max_rad, P_BITS)
    v = _encode("v_rad_s", v_rad_s, ranges.v_min_rad_s, ranges.v_max_rad_s, V_BITS)
    t = _encode("t_nm", t_nm, ranges.t_min_nm, ranges.t_max_nm, T_BITS)
    out = bytes((motor_id, p >> 8, p & 0xFF, v >> 4, (v & 0xF) << 4 | t >> 8, t & 0xFF))
    if temperature_c is None and error_code is None:
        return out
    if temperature_c is None or error_code is None:
        raise ValueError("an 8-byte reply needs both temperature_c and error_code")
    if not math.isfinite(float(temperature_c)):
        raise ValueError(f"temperature_c is {temperature_c!r}: cannot encode a non-finite value")
    if isinstance(error_code, bool) or not isinstance(error_code, int) or not 0 <= error_code <= 0xFF:
        raise ValueError(f"error_code must be an int in 0..255, got {error_code!r}")
    temp = min(max(round(float(temperature_c)) + temperature_offset_c, 0), 0xFF)
    return out + bytes((temp, error_code))


def unpack_reply(data: bytes, ranges: MotorRanges,
                 temperature_offset_c: int = TEMPERATURE_OFFSET_C) -> MitReply:
    """Decode a reply frame (6 or 8 bytes).

    An 8-byte reply gives ``temperature_c = byte 6 - temperature_offset_c``
    (°C) and ``error_code = byte 7``; a 6-byte one leaves both None.
    Raises MitProtocolError for a wrong type or length, and nothing else
    for any bytes.
    """
    raw = _as_bytes(data, "reply")
    if len(raw) not in REPLY_LENGTHS:
        raise MitProtocolError(f"reply: {len(raw)} bytes, expected 6 or 8")
    p = raw[1] << 8 | raw[2]
    v = raw[3] << 4 | raw[4] >> 4
    t = (raw[4] & 0xF) << 8 | raw[5]
    r = ranges
    temperature_c: float | None = None
    error_code: int | None = None
    if len(raw) == 8:
        temperature_c = float(raw[6] - temperature_offset_c)
        error_code = raw[7]
    return MitReply(
        raw[0],
        uint_to_float(p, r.p_min_rad, r.p_max_rad, P_BITS),
        uint_to_float(v, r.v_min_rad_s, r.v_max_rad_s, V_BITS),
        uint_to_float(t, r.t_min_nm, r.t_max_nm, T_BITS),
        temperature_c,
        error_code,
    )


def special_frame_name(data: bytes) -> str | None:
    """``"enter"``, ``"exit"`` or ``"zero"`` for a special frame, else None (any input)."""
    if not isinstance(data, bytes | bytearray | memoryview):
        return None
    return _SPECIAL.get(bytes(data))
