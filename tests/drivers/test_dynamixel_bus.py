"""DynamixelBus against simulated servos on a pseudo-terminal (tests/standins/dxl_servo.py).

The contract tests (``contract_bus``) also run on a real servo, id 1 at 57600
baud, when asked for::

    python -m pytest tests/drivers/test_dynamixel_bus.py tests/drivers/test_dynamixel_gripper.py \\
        --hil-dynamixel /dev/ttyUSB0

They only ping, read, and write the LED (address 65); nothing moves.
"""

from __future__ import annotations

import errno
import threading

import pytest
import serial
from standins.dxl_servo import ServoLine, SimServo

from reflexd.drivers.dynamixel import bus as bus_mod
from reflexd.drivers.dynamixel import protocol as p
from reflexd.drivers.dynamixel.bus import DynamixelBus, DynamixelError, latency_timer_ms
from reflexd.drivers.errors import DeviceNotFound, DeviceTimeout, NotOpen, PermissionDenied, ProtocolError

LED = 65
GOAL_POSITION = 116
PRESENT_POSITION = 132


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "contract_bus" in metafunc.fixturenames:
        hil = metafunc.config.getoption("--hil-dynamixel")
        metafunc.parametrize("contract_bus", ["sim"] + (["hil"] if hil else []), indirect=True)


@pytest.fixture
def line():
    with ServoLine(SimServo(1), SimServo(2, position_counts=1000)) as ln:
        yield ln


@pytest.fixture
def bus(line):
    with DynamixelBus(line.port, 57600, timeout_s=0.05) as b:
        yield b


@pytest.fixture
def contract_bus(request):
    if request.param == "hil":
        with DynamixelBus(request.config.getoption("--hil-dynamixel"), 57600, timeout_s=0.1) as b:
            yield b
        return
    with ServoLine(SimServo(1)) as ln, DynamixelBus(ln.port, 57600, timeout_s=0.05) as b:
        yield b


# -- contract (sim and, on request, hardware) -----------------------------------------------------

def test_ping(contract_bus):
    model, firmware = contract_bus.ping(1)
    assert 0 < model <= 0xFFFF and 0 <= firmware <= 0xFF


def test_led_round_trip_and_typed_reads(contract_bus):
    contract_bus.write_u8(1, LED, 1)
    assert contract_bus.read_u8(1, LED) == 1
    contract_bus.write(1, LED, b"\x00")
    assert contract_bus.read(1, LED, 1) == b"\x00"
    pos = contract_bus.read(1, PRESENT_POSITION, 4)
    assert contract_bus.read_i32(1, PRESENT_POSITION) == pytest.approx(
        int.from_bytes(pos, "little", signed=True), abs=50)
    assert contract_bus.sync_read(PRESENT_POSITION, 4, [1]).keys() == {1}
    assert contract_bus.hardware_alert(1) is not None


# -- sim only ---------------------------------------------------------------------------------------

def test_typed_round_trips(bus):
    bus.write_i32(1, GOAL_POSITION, -123456)
    assert bus.read_i32(1, GOAL_POSITION) == -123456
    assert bus.read_u32(1, GOAL_POSITION) == (-123456) & 0xFFFFFFFF
    bus.write_u16(1, 84, 0xBEEF)
    assert bus.read_u16(1, 84) == 0xBEEF and bus.read_i16(1, 84) == 0xBEEF - 0x10000
    bus.write_i16(1, 84, -2)
    assert bus.read(1, 84, 2) == b"\xfe\xff"
    bus.write_u32(1, 88, 7)
    assert bus.read_u8(1, 88) == 7
    with pytest.raises(ValueError):
        bus.write_u8(1, LED, 256)
    with pytest.raises(ValueError):
        bus.write_i16(1, 84, 40000)


def test_two_servos_sync_read_and_write(bus, line):
    assert bus.ping(2) == (1020, 48)
    bus.sync_write(GOAL_POSITION, 4, {1: (1500).to_bytes(4, "little"), 2: (2500).to_bytes(4, "little")})
    got = bus.sync_read(GOAL_POSITION, 4, [2, 1])
    assert list(got) == [2, 1]
    assert {i: int.from_bytes(v, "little") for i, v in got.items()} == {1: 1500, 2: 2500}
    pos = bus.sync_read(PRESENT_POSITION, 4, [1, 2])
    assert int.from_bytes(pos[2], "little") == 1000  # torque off: it stays


def test_servo_error_is_raised_with_the_error_decoded(bus):
    bus.write_u8(1, 64, 1)  # torque on: the EEPROM (operating mode 11) is locked
    with pytest.raises(DynamixelError) as ei:
        bus.write_u8(1, 11, 5)
    e = ei.value
    assert (e.dxl_id, e.instruction, e.error_code, e.error_name) == (1, p.WRITE, 7, "access error")
    assert not e.hardware_alert and "id 1 write" in str(e)
    bus.write_u8(1, 64, 0)
    bus.write_u8(1, 11, 5)
    assert bus.read_u8(1, 11) == 5


def test_hardware_alert_does_not_fail_reads(bus, line):
    assert bus.ping(1) and bus.hardware_alert(1) is False
    line.hardware_error(1, 0x20)
    assert bus.read_u8(1, 70) == 0x20
    assert bus.hardware_alert(1) is True and bus.last_status(1).hardware_alert
    assert bus.hardware_alert(2) is None
    bus.reboot(1)
    deadline_pings = 0
    while True:  # bounded: each failed ping waits one timeout
        deadline_pings += 1
        try:
            bus.ping(1)
            break
        except DeviceTimeout:
            assert deadline_pings < 100
    assert bus.hardware_alert(1) is False and bus.read_u8(1, 70) == 0


def test_timeout_names_id_and_instruction_and_the_bus_recovers(bus, line):
    line.silence_next()
    with pytest.raises(DeviceTimeout, match=r"id 1 to read"):
        bus.read(1, PRESENT_POSITION, 4)
    line.silence_next()
    with pytest.raises(DeviceTimeout, match=r"no status from id 1 to sync read"):
        bus.sync_read(PRESENT_POSITION, 4, [1, 2])
    assert bus.ping(1) == (1020, 48)


def test_bad_crc_is_a_protocol_error_and_the_bus_still_works(bus, line):
    line.corrupt_next()
    with pytest.raises(p.DynamixelProtocolError) as ei:
        bus.read(1, LED, 1)
    assert isinstance(ei.value, ProtocolError) and ei.value.reason == "crc"
    assert "read reply" in str(ei.value) and line.port in str(ei.value)
    assert bus.read_u8(1, LED) == 0


def test_garbage_before_a_reply_is_skipped(bus, line):
    line.garbage_before_next(b"\x00\xff\xff\xfd\xfd\x12\xff\xff")
    assert bus.ping(2) == (1020, 48)


def test_broadcast_write_waits_for_nothing(bus, line):
    bus.write(p.BROADCAST_ID, LED, b"\x01")
    assert bus.read_u8(1, LED) == 1 and bus.read_u8(2, LED) == 1


def test_concurrent_requests_are_serialised(bus):
    bus.write_i32(1, GOAL_POSITION, 1111)
    bus.write_i32(2, GOAL_POSITION, 2222)
    errors: list[BaseException] = []

    def worker(dxl_id: int, want: int) -> None:
        try:
            for _ in range(15):
                assert bus.read_i32(dxl_id, GOAL_POSITION) == want
        except BaseException as e:  # collected and re-raised in the test thread
            errors.append(e)

    threads = [threading.Thread(target=worker, args=a) for a in ((1, 1111), (2, 2222))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


def test_lifecycle(line):
    b = DynamixelBus(line.port, timeout_s=0.05)
    with pytest.raises(NotOpen):
        b.ping(1)
    b.open()
    b.open()
    assert b.ping(1)
    b.close()
    b.close()
    with pytest.raises(NotOpen):
        b.read(1, 0, 1)


def test_loop_url_echo_is_not_a_reply():
    with DynamixelBus("loop://", timeout_s=0.02) as b, pytest.raises(DeviceTimeout):
        b.ping(1)


def test_bad_arguments():
    with pytest.raises(ValueError):
        DynamixelBus("")
    with pytest.raises(ValueError):
        DynamixelBus("loop://", timeout_s=0)
    with DynamixelBus("loop://", timeout_s=0.02) as b:
        with pytest.raises(ValueError):
            b.ping(p.BROADCAST_ID)
        with pytest.raises(ValueError):
            b.read(300, 0, 1)


def test_missing_port_is_device_not_found(tmp_path):
    with pytest.raises(DeviceNotFound, match="no serial port"):
        DynamixelBus(str(tmp_path / "ttyUSB9")).open()


@pytest.mark.parametrize("code, exc", [(errno.EACCES, PermissionDenied), (errno.ENOENT, DeviceNotFound)])
def test_open_errors_are_mapped(monkeypatch, code, exc):
    def opener(*args, **kwargs):
        raise serial.SerialException(code, f"could not open port /dev/ttyUSB0: [Errno {code}]")

    monkeypatch.setattr(serial, "serial_for_url", opener)
    b = DynamixelBus("/dev/ttyUSB0")
    with pytest.raises(exc) as ei:
        b.open()
    assert not b.is_open
    if exc is PermissionDenied:
        assert "dialout" in ei.value.hint and "dialout" in str(ei.value)


def test_latency_timer(monkeypatch, tmp_path):
    (tmp_path / "ttyUSB0").mkdir()
    (tmp_path / "ttyUSB0" / "latency_timer").write_text("16\n")
    monkeypatch.setattr(bus_mod, "USB_SERIAL_SYSFS", str(tmp_path))
    assert latency_timer_ms("/dev/ttyUSB0") == 16
    assert latency_timer_ms("/dev/ttyUSB1") is None
