"""MYO armband GATT protocol: UUIDs, command encoders and payload decoders (pure, no I/O).

The byte layouts of the vendor's public BLE header, corrected where real
armbands differ from it. Every multi-byte field is little-endian (whatever the
header's comments say).
Commands are ``[command u8][payload size u8][payload]`` and go to the command
characteristic as a write *with response*. Characteristics are addressed by
their full 128-bit UUID strings, never by ATT handle.

Errors. Every decoder raises :class:`MyoProtocolError` for input that does not
decode (not bytes-like, wrong length, a field out of range); the message names
the field and gives what was expected and what was got. The encoders raise the
same :class:`MyoProtocolError` for an argument outside the protocol (a mode
that does not exist, a non-integer); :class:`MyoProtocolError` is also a
``ValueError``, so callers that treat bad arguments as ``ValueError`` catch it
too. Nothing else is ever raised.

Threads: every function is pure and may be called from any thread.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import numpy as np

from reflexd.drivers.errors import ProtocolError

__all__ = [
    "MyoProtocolError",
    "CONTROL_SERVICE_UUID", "FIRMWARE_INFO_UUID", "FIRMWARE_VERSION_UUID", "COMMAND_UUID",
    "IMU_SERVICE_UUID", "IMU_DATA_UUID", "MOTION_EVENT_UUID",
    "CLASSIFIER_SERVICE_UUID", "CLASSIFIER_EVENT_UUID",
    "EMG_SERVICE_UUID", "EMG_DATA_UUIDS",
    "BATTERY_SERVICE_UUID", "BATTERY_LEVEL_UUID",
    "Command", "EmgMode", "ImuMode", "ClassifierMode", "VibrationType", "SleepMode", "UnlockType",
    "ClassifierEventType",
    "EMG_PAYLOAD_BYTES", "EMG_SAMPLES_PER_PAYLOAD", "IMU_PAYLOAD_BYTES",
    "FirmwareVersion", "FirmwareInfo", "ImuSample", "ClassifierEvent",
    "set_mode", "vibrate", "deep_sleep", "set_sleep_mode", "unlock", "user_action",
    "decode_emg", "decode_imu", "decode_firmware_version", "decode_firmware_info",
    "decode_classifier_event", "decode_battery",
]


class MyoProtocolError(ProtocolError, ValueError):
    """Bytes from or for the armband that do not fit the protocol.

    Attributes:
        device: always ``"myo"``.
        field: the payload or field at fault (``"EMG payload"``, ``"set_mode emg"``).
    """

    def __init__(self, message: str, *, field: str = "") -> None:
        self.field = field
        super().__init__("myo", message)


def _uuid(short: str) -> str:
    return f"d506{short}-a904-deb9-4748-2c7f4a124842"


#: Control service (advertised by the armband; discovery filters on it).
CONTROL_SERVICE_UUID = _uuid("0001")
#: Firmware info (read, 20 bytes).
FIRMWARE_INFO_UUID = _uuid("0101")
#: Firmware version (read, 8 bytes ``<4H``).
FIRMWARE_VERSION_UUID = _uuid("0201")
#: Command characteristic (write with response).
COMMAND_UUID = _uuid("0401")
IMU_SERVICE_UUID = _uuid("0002")
#: IMU data (notify, 20 bytes ``<10h``, 50 Hz).
IMU_DATA_UUID = _uuid("0402")
#: Motion events (indicate).
MOTION_EVENT_UUID = _uuid("0502")
CLASSIFIER_SERVICE_UUID = _uuid("0003")
#: Classifier events (indicate).
CLASSIFIER_EVENT_UUID = _uuid("0103")
EMG_SERVICE_UUID = _uuid("0005")
#: The four raw EMG characteristics (notify, 16 bytes each); together they carry the 200 Hz stream.
EMG_DATA_UUIDS = (_uuid("0105"), _uuid("0205"), _uuid("0305"), _uuid("0405"))
#: Bluetooth SIG battery service / level (often hidden by BlueZ: optional).
BATTERY_SERVICE_UUID = "0000180f-0000-1000-8000-00805f9b34fb"
BATTERY_LEVEL_UUID = "00002a19-0000-1000-8000-00805f9b34fb"

#: Bytes of one EMG notification: two samples of 8 int8 channels.
EMG_PAYLOAD_BYTES = 16
EMG_SAMPLES_PER_PAYLOAD = 2
#: Bytes of one IMU notification (``<10h``).
IMU_PAYLOAD_BYTES = 20
_FIRMWARE_VERSION_BYTES = 8
_FIRMWARE_INFO_BYTES = 20
_CLASSIFIER_EVENT_MIN_BYTES = 3

# Scale factors of the IMU fields: unitless quaternion, g, deg/s.
_QUATERNION_SCALE = 16384.0
_ACCEL_SCALE_PER_G = 2048.0
_GYRO_SCALE_PER_DEG_S = 16.0


class Command(IntEnum):
    """The first byte of a write to the command characteristic."""

    SET_MODE = 0x01
    VIBRATE = 0x03
    DEEP_SLEEP = 0x04
    SET_SLEEP_MODE = 0x09
    UNLOCK = 0x0A
    USER_ACTION = 0x0B


class EmgMode(IntEnum):
    """The EMG byte of SET_MODE: no stream, the filtered stream, or raw int8 counts."""

    NONE = 0
    FILTERED = 2
    RAW = 3


class ImuMode(IntEnum):
    """The IMU byte of SET_MODE: nothing, motion data, motion events (taps, syncs),
    both, or raw motion data."""

    NONE = 0
    DATA = 1
    EVENTS = 2
    ALL = 3
    RAW = 4


class ClassifierMode(IntEnum):
    """The classifier byte of SET_MODE: whether the armband reports poses and arm syncs."""

    DISABLED = 0
    ENABLED = 1


class VibrationType(IntEnum):
    """The argument of VIBRATE: no vibration, or a short, medium or long one."""

    NONE = 0
    SHORT = 1
    MEDIUM = 2
    LONG = 3


class SleepMode(IntEnum):
    """The argument of SET_SLEEP_MODE: NORMAL sleeps after a while without use, NEVER
    keeps the link up (what a recording needs)."""

    NORMAL = 0
    NEVER = 1


class UnlockType(IntEnum):
    """The argument of UNLOCK: lock now, unlock for a while (TIMED), or until told
    otherwise (HOLD)."""

    LOCK = 0
    TIMED = 1
    HOLD = 2


class ClassifierEventType(IntEnum):
    """Classifier event kinds (public header; kinds outside these are passed through as ints)."""

    ARM_SYNCED = 1
    ARM_UNSYNCED = 2
    POSE = 3
    UNLOCKED = 4
    LOCKED = 5
    SYNC_FAILED = 6


class FirmwareVersion(NamedTuple):
    major: int
    minor: int
    patch: int
    hardware_rev: int

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.patch} (hardware rev {self.hardware_rev})"


class FirmwareInfo(NamedTuple):
    """Firmware info (0101); layout as the public header gives it (unverified beyond the serial)."""

    serial: str
    unlock_pose: int
    active_classifier_type: int
    active_classifier_index: int
    has_custom_classifier: bool
    stream_indicating: int
    sku: int


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU notification.

    Attributes:
        quaternion: orientation (w, x, y, z), unitless (raw / 16384).
        accelerometer_g: (x, y, z) acceleration, g (raw / 2048).
        gyroscope_deg_s: (x, y, z) angular rate, deg/s (raw / 16).
    """

    quaternion: tuple[float, float, float, float]
    accelerometer_g: tuple[float, float, float]
    gyroscope_deg_s: tuple[float, float, float]


class ClassifierEvent(NamedTuple):
    """The first 3 bytes of a classifier event: its kind and the two bytes that follow.

    ``value`` is bytes 1-2 as ``<H`` (the pose for POSE events); ``arm`` and
    ``x_direction`` are bytes 1 and 2 (meaningful for ARM_SYNCED).
    """

    kind: int
    value: int
    arm: int
    x_direction: int


# ------------------------------------------------------------------ encoders
def _choice(value: object, enum: type[IntEnum], field: str) -> int:
    """``value`` as an int member of ``enum``, else MyoProtocolError naming ``field``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise MyoProtocolError(f"{field} must be an integer, got {type(value).__name__}", field=field)
    valid = sorted(int(m) for m in enum)
    if int(value) not in valid:
        raise MyoProtocolError(f"{field} must be one of {valid}, got {int(value)}", field=field)
    return int(value)


def _command(cmd: Command, *payload: int) -> bytes:
    return bytes((int(cmd), len(payload), *payload))


def set_mode(emg: int, imu: int, classifier: int) -> bytes:
    """set_mode command: ``01 03 emg imu classifier`` (raw EMG only: ``01 03 03 00 00``).

    Raises:
        MyoProtocolError: a mode that does not exist (emg 0/2/3, imu 0-4, classifier 0/1).
    """
    return _command(Command.SET_MODE, _choice(emg, EmgMode, "set_mode emg"),
                    _choice(imu, ImuMode, "set_mode imu"),
                    _choice(classifier, ClassifierMode, "set_mode classifier"))


def vibrate(kind: int = VibrationType.SHORT) -> bytes:
    """vibrate command ``03 01 kind`` (short: ``03 01 01``). Raises MyoProtocolError for kind not 0-3."""
    return _command(Command.VIBRATE, _choice(kind, VibrationType, "vibrate kind"))


def deep_sleep() -> bytes:
    """deep_sleep command ``04 00``: powers the armband off until USB power. Never send it in tests."""
    return _command(Command.DEEP_SLEEP)


def set_sleep_mode(mode: int) -> bytes:
    """set_sleep_mode command ``09 01 mode`` (never sleep: ``09 01 01``). Raises MyoProtocolError."""
    return _command(Command.SET_SLEEP_MODE, _choice(mode, SleepMode, "sleep mode"))


def unlock(kind: int) -> bytes:
    """unlock command ``0a 01 kind`` (0 lock, 1 timed, 2 hold). Raises MyoProtocolError."""
    return _command(Command.UNLOCK, _choice(kind, UnlockType, "unlock kind"))


def user_action(kind: int = 0) -> bytes:
    """user_action command ``0b 01 kind`` (0 single). Raises MyoProtocolError for kind not 0."""
    if isinstance(kind, bool) or not isinstance(kind, (int, np.integer)) or int(kind) != 0:
        raise MyoProtocolError(f"user_action kind must be 0, got {kind!r}", field="user_action kind")
    return _command(Command.USER_ACTION, 0)


# ------------------------------------------------------------------ decoders
def _buffer(payload: object, what: str, n: int | None = None, at_least: int | None = None) -> bytes:
    """``payload`` as bytes of the expected length, else MyoProtocolError naming ``what``."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise MyoProtocolError(f"{what} must be bytes-like, got {type(payload).__name__}", field=what)
    data = bytes(payload)
    if n is not None and len(data) != n:
        raise MyoProtocolError(f"{what} must be {n} bytes, got {len(data)}", field=what)
    if at_least is not None and len(data) < at_least:
        raise MyoProtocolError(f"{what} must be at least {at_least} bytes, got {len(data)}", field=what)
    return data


def decode_emg(payload: bytes) -> np.ndarray:
    """One EMG notification -> (2, 8) int8 ADC counts, sample 1 first (5 ms before sample 2).

    Example: ``090d01fefefefa0206e9fcfdfcfe0502`` -> [[9, 13, 1, -2, -2, -2, -6, 2],
    [6, -23, -4, -3, -4, -2, 5, 2]]. Returns a new writable array.

    Raises:
        MyoProtocolError: not bytes-like or not 16 bytes.
    """
    data = _buffer(payload, "EMG payload", EMG_PAYLOAD_BYTES)
    return np.frombuffer(data, dtype=np.int8).reshape(EMG_SAMPLES_PER_PAYLOAD, 8).copy()


def decode_imu(payload: bytes) -> ImuSample:
    """One IMU notification (``<10h``: quaternion w x y z, accelerometer xyz, gyroscope xyz).

    Raises:
        MyoProtocolError: not bytes-like or not 20 bytes.
    """
    raw = struct.unpack("<10h", _buffer(payload, "IMU payload", IMU_PAYLOAD_BYTES))
    q = tuple(v / _QUATERNION_SCALE for v in raw[0:4])
    a = tuple(v / _ACCEL_SCALE_PER_G for v in raw[4:7])
    g = tuple(v / _GYRO_SCALE_PER_DEG_S for v in raw[7:10])
    return ImuSample(q, a, g)  # type: ignore[arg-type]


def decode_firmware_version(payload: bytes) -> FirmwareVersion:
    """Firmware version (0201, ``<4H``: major, minor, patch, hardware revision).

    Raises:
        MyoProtocolError: not bytes-like or not 8 bytes.
    """
    return FirmwareVersion(*struct.unpack("<4H", _buffer(payload, "firmware version",
                                                          _FIRMWARE_VERSION_BYTES)))


def decode_firmware_info(payload: bytes) -> FirmwareInfo:
    """Firmware info (0101, 20 bytes): serial (6 bytes, shown as hex), unlock pose ``<H``, five u8.

    Raises:
        MyoProtocolError: not bytes-like or not 20 bytes.
    """
    data = _buffer(payload, "firmware info", _FIRMWARE_INFO_BYTES)
    unlock_pose, cls_type, cls_index, has_custom, stream_ind, sku = struct.unpack_from("<H5B", data, 6)
    return FirmwareInfo(":".join(f"{b:02x}" for b in data[:6]), unlock_pose, cls_type, cls_index,
                        bool(has_custom), stream_ind, sku)


def decode_classifier_event(payload: bytes) -> ClassifierEvent:
    """A classifier event; real armbands send 6 bytes although the header says 3: parse the first 3.

    Raises:
        MyoProtocolError: not bytes-like or shorter than 3 bytes.
    """
    data = _buffer(payload, "classifier event", at_least=_CLASSIFIER_EVENT_MIN_BYTES)
    kind, value = struct.unpack_from("<BH", data, 0)
    return ClassifierEvent(kind, value, data[1], data[2])


def decode_battery(payload: bytes) -> int:
    """Battery level (2A19), percent 0-100.

    Raises:
        MyoProtocolError: not bytes-like, not 1 byte, or above 100.
    """
    level = _buffer(payload, "battery level", 1)[0]
    if level > 100:
        raise MyoProtocolError(f"battery level must be 0-100 %, got {level}", field="battery level")
    return level
