"""Byte-for-byte tests of the MYO codec (reflexd.drivers.myo.protocol) against the
armband's documented layouts."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reflexd.drivers.errors import ProtocolError
from reflexd.drivers.myo import protocol as p
from reflexd.drivers.myo.protocol import MyoProtocolError

DECODERS = [p.decode_emg, p.decode_imu, p.decode_firmware_version, p.decode_firmware_info,
            p.decode_classifier_event, p.decode_battery]
ENCODERS_1 = [p.vibrate, p.set_sleep_mode, p.unlock, p.user_action]


def test_uuids_are_full_128_bit_strings() -> None:
    assert p.CONTROL_SERVICE_UUID == "d5060001-a904-deb9-4748-2c7f4a124842"
    assert p.FIRMWARE_VERSION_UUID == "d5060201-a904-deb9-4748-2c7f4a124842"
    assert p.COMMAND_UUID == "d5060401-a904-deb9-4748-2c7f4a124842"
    assert p.IMU_DATA_UUID == "d5060402-a904-deb9-4748-2c7f4a124842"
    assert p.CLASSIFIER_EVENT_UUID == "d5060103-a904-deb9-4748-2c7f4a124842"
    assert p.EMG_DATA_UUIDS == tuple(f"d5060{i}05-a904-deb9-4748-2c7f4a124842" for i in range(1, 5))
    assert p.BATTERY_LEVEL_UUID == "00002a19-0000-1000-8000-00805f9b34fb"


def test_emg_example_from_devices_md() -> None:
    payload = bytes.fromhex("090d01fefefefa0206e9fcfdfcfe0502")
    samples = p.decode_emg(payload)
    assert samples.dtype == np.int8 and samples.shape == (2, 8)
    np.testing.assert_array_equal(samples, [[9, 13, 1, -2, -2, -2, -6, 2], [6, -23, -4, -3, -4, -2, 5, 2]])
    for same in (bytearray(payload), memoryview(payload)):
        np.testing.assert_array_equal(p.decode_emg(same), samples)
    samples[0, 0] = 0  # a new writable array, not a view of the payload
    assert payload[0] == 9


@pytest.mark.parametrize(("encoded", "expected"), [
    (p.set_mode(3, 0, 0), "01 03 03 00 00"),
    (p.set_mode(p.EmgMode.RAW, p.ImuMode.NONE, p.ClassifierMode.DISABLED), "01 03 03 00 00"),
    (p.set_mode(2, 4, 1), "01 03 02 04 01"),
    (p.set_mode(0, 0, 0), "01 03 00 00 00"),
    (p.vibrate(1), "03 01 01"),
    (p.vibrate(p.VibrationType.LONG), "03 01 03"),
    (p.set_sleep_mode(1), "09 01 01"),
    (p.set_sleep_mode(p.SleepMode.NORMAL), "09 01 00"),
    (p.unlock(p.UnlockType.HOLD), "0a 01 02"),
    (p.deep_sleep(), "04 00"),
    (p.user_action(), "0b 01 00"),
])
def test_commands_byte_for_byte(encoded: bytes, expected: str) -> None:
    assert encoded == bytes.fromhex(expected)


def test_imu_scaling_and_little_endian() -> None:
    raw = (16384, -8192, 0, 4096, 2048, -1024, 0, 16, -32, 160)
    imu = p.decode_imu(struct.pack("<10h", *raw))
    assert imu.quaternion == (1.0, -0.5, 0.0, 0.25)
    assert imu.accelerometer_g == (1.0, -0.5, 0.0)
    assert imu.gyroscope_deg_s == (1.0, -2.0, 10.0)
    # Explicit bytes: w = 0x4000 little-endian is "00 40".
    assert p.decode_imu(bytes.fromhex("0040" + "00" * 18)).quaternion[0] == 1.0
    with pytest.raises(AttributeError):
        imu.quaternion = (0.0, 0.0, 0.0, 1.0)  # type: ignore[misc]


def test_firmware_version_and_info() -> None:
    fw = p.decode_firmware_version(bytes.fromhex("0100 0500 b207 0200".replace(" ", "")))
    assert fw == (1, 5, 1970, 2) and fw.hardware_rev == 2
    tail = struct.pack("<H5B7x", 0x1234, 1, 2, 1, 0, 3)
    info = p.decode_firmware_info(bytes.fromhex("010203040506") + tail)
    assert info.serial == "01:02:03:04:05:06" and info.unlock_pose == 0x1234
    assert info.has_custom_classifier is True and info.sku == 3


def test_classifier_event_takes_the_first_three_of_six_bytes() -> None:
    three = p.decode_classifier_event(bytes.fromhex("030201"))
    six = p.decode_classifier_event(bytes.fromhex("030201ffffff"))
    assert three == six == (p.ClassifierEventType.POSE, 0x0102, 2, 1)
    with pytest.raises(MyoProtocolError, match="at least 3 bytes, got 2"):
        p.decode_classifier_event(b"\x03\x02")


def test_battery() -> None:
    assert p.decode_battery(b"\x57") == 87
    assert p.decode_battery(bytearray([100])) == 100
    with pytest.raises(MyoProtocolError, match="0-100 %, got 101"):
        p.decode_battery(b"\x65")
    with pytest.raises(MyoProtocolError, match="must be 1 bytes, got 2"):
        p.decode_battery(b"\x01\x02")


def test_error_type_and_messages() -> None:
    with pytest.raises(MyoProtocolError) as err:
        p.decode_emg(b"\x00" * 15)
    e = err.value
    assert isinstance(e, ProtocolError) and isinstance(e, ValueError)
    assert e.device == "myo" and e.field == "EMG payload"
    assert "EMG payload must be 16 bytes, got 15" in str(e)
    with pytest.raises(MyoProtocolError, match="IMU payload must be bytes-like, got str"):
        p.decode_imu("00" * 20)  # type: ignore[arg-type]
    with pytest.raises(MyoProtocolError, match="firmware version must be 8 bytes, got 20"):
        p.decode_firmware_version(b"\x00" * 20)


@pytest.mark.parametrize(("call", "field"), [
    (lambda: p.set_mode(1, 0, 0), "set_mode emg"),
    (lambda: p.set_mode(3, 5, 0), "set_mode imu"),
    (lambda: p.set_mode(3, 0, 2), "set_mode classifier"),
    (lambda: p.set_mode(3.0, 0, 0), "set_mode emg"),
    (lambda: p.vibrate(4), "vibrate kind"),
    (lambda: p.vibrate(True), "vibrate kind"),
    (lambda: p.set_sleep_mode(2), "sleep mode"),
    (lambda: p.unlock(-1), "unlock kind"),
    (lambda: p.user_action(1), "user_action kind"),
])
def test_encoders_refuse_modes_outside_the_protocol(call, field: str) -> None:
    with pytest.raises(MyoProtocolError, match=field) as err:
        call()
    assert err.value.field == field
    with pytest.raises(ValueError):  # the protocol error is also a ValueError
        call()


_NOT_BYTES = st.one_of(st.none(), st.integers(), st.floats(), st.text(), st.lists(st.integers(0, 255)))


@settings(max_examples=300, deadline=None)
@given(data=st.one_of(st.binary(max_size=64), _NOT_BYTES), which=st.integers(0, len(DECODERS) - 1))
def test_fuzz_decoders_raise_only_the_protocol_error(data: object, which: int) -> None:
    try:
        DECODERS[which](data)  # type: ignore[arg-type]
    except MyoProtocolError:
        pass


@settings(max_examples=200, deadline=None)
@given(payload=st.binary(min_size=16, max_size=16), cut=st.integers(0, 15))
def test_fuzz_truncated_emg_and_roundtrip(payload: bytes, cut: int) -> None:
    samples = p.decode_emg(payload)
    assert samples.tobytes() == payload  # the layout is <8b8b, sample 1 first
    with pytest.raises(MyoProtocolError, match=f"got {cut}"):
        p.decode_emg(payload[:cut])


@settings(max_examples=200, deadline=None)
@given(imu=st.binary(min_size=20, max_size=20), cut=st.integers(0, 19))
def test_fuzz_truncated_imu_and_firmware(imu: bytes, cut: int) -> None:
    p.decode_imu(imu)
    with pytest.raises(MyoProtocolError):
        p.decode_imu(imu[:cut])
    with pytest.raises(MyoProtocolError):
        p.decode_firmware_version(imu[:min(cut, 7)])


@settings(max_examples=300, deadline=None)
@given(args=st.tuples(st.integers(-300, 300), st.integers(-300, 300), st.integers(-300, 300)))
def test_fuzz_set_mode(args: tuple[int, int, int]) -> None:
    emg, imu, classifier = args
    try:
        out = p.set_mode(emg, imu, classifier)
    except MyoProtocolError:
        assert emg not in (0, 2, 3) or imu not in range(5) or classifier not in (0, 1)
    else:
        assert out == bytes([1, 3, emg, imu, classifier])


@settings(max_examples=200, deadline=None)
@given(value=st.one_of(st.integers(-1000, 1000), _NOT_BYTES, st.booleans()),
       which=st.integers(0, len(ENCODERS_1) - 1))
def test_fuzz_one_byte_encoders(value: object, which: int) -> None:
    try:
        out = ENCODERS_1[which](value)  # type: ignore[arg-type]
    except MyoProtocolError:
        return
    assert len(out) == 3 and out[1] == 1 and out[2] == value
