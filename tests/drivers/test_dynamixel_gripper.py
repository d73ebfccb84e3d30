"""DynamixelGripper against a simulated servo on a pseudo-terminal (tests/standins/dxl_servo.py).

The contract tests (``contract_gripper``) also run on a real servo, id 1 at
57600 baud, when asked for::

    python -m pytest tests/drivers/test_dynamixel_gripper.py --hil-dynamixel /dev/ttyUSB0

On hardware they switch the servo to current-based position mode, move it
0.2 rad from where it is with at most 0.3 A, and turn the torque off at the
end: keep the jaw free to move that far.
"""

from __future__ import annotations

import errno
import math
import time

import pytest
import serial
from standins.dxl_servo import ADDR, ServoLine, SimServo

from reflexd.drivers.dynamixel import bus as bus_mod
from reflexd.drivers.dynamixel import gripper as grip_mod
from reflexd.drivers.dynamixel.gripper import DynamixelGripper, DynamixelGripperConfig, probe
from reflexd.drivers.errors import (
    CommandRejected,
    DeviceError,
    DeviceNotFound,
    DeviceTimeout,
    NotOpen,
    PermissionDenied,
)
from reflexd.drivers.gripper import Gripper, GripperState

LSB = 0.00269
COUNTS_PER_RAD = 4096 / (2 * math.pi)


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "contract_gripper" in metafunc.fixturenames:
        hil = metafunc.config.getoption("--hil-dynamixel")
        metafunc.parametrize("contract_gripper", ["sim"] + (["hil"] if hil else []), indirect=True)


def wait_for(fn, what: str, timeout_s: float = 3.0):
    """Poll ``fn`` until it returns a truthy value (returned) or the deadline passes."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = fn()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def contract_gripper(request):
    if request.param == "hil":
        cfg = DynamixelGripperConfig(port=request.config.getoption("--hil-dynamixel"), current_limit_a=0.3,
                                     position_min_rad=-1e6, position_max_rad=1e6)
        with DynamixelGripper(cfg) as g:
            yield g
        return
    with ServoLine(SimServo(1)) as line:
        cfg = DynamixelGripperConfig(port=line.port, current_limit_a=0.3, timeout_s=0.05)
        with DynamixelGripper(cfg) as g:
            yield g


@pytest.fixture
def line():
    with ServoLine(SimServo(1, position_counts=2048, object_counts=2600)) as ln:
        yield ln


@pytest.fixture
def config(line):
    return DynamixelGripperConfig(port=line.port, current_limit_a=1.0, timeout_s=0.05,
                                  reboot_timeout_s=2.0)


@pytest.fixture
def gripper(config):
    with DynamixelGripper(config) as g:
        yield g


def servo(line, name, size=1, signed=False):
    return line.with_servo(1, lambda s: s.get(name, size, signed))


# -- contract ---------------------------------------------------------------------------------------

def test_contract_move_and_close(contract_gripper):
    g = contract_gripper
    assert isinstance(g, Gripper) and g.kind == "gripper" and g.backend == "dynamixel"
    s0 = g.state()
    assert isinstance(s0, GripperState) and s0.hardware_error == 0
    goal = s0.position_rad + 0.2
    g.command(goal, 0.3)
    s = wait_for(lambda: (st := g.state()) and not st.moving and abs(st.position_rad - goal) < 0.05 and st,
                 "the jaw to reach the goal")
    assert abs(s.current_a) <= 0.3 * 1.2 + 0.02  # measured current: some slack for hardware
    g.close()
    g.close()
    with pytest.raises(NotOpen):
        g.state()


# -- sim only ---------------------------------------------------------------------------------------

def test_open_configures_the_servo(gripper, line):
    assert servo(line, "mode") == 5
    assert servo(line, "current_limit", 2) == round(1.0 / LSB)
    assert servo(line, "torque") == 1
    assert servo(line, "goal_position", 4, True) == 2048
    s = gripper.state()
    assert s.position_rad == pytest.approx(0.0) and not s.moving and s.hardware_error == 0


def test_command_writes_goal_current_and_position(gripper, line):
    gripper.command(-1.0, 0.25)
    assert servo(line, "goal_current", 2, True) == round(0.25 / LSB)
    assert servo(line, "goal_position", 4, True) == round(2048 - COUNTS_PER_RAD)
    s = wait_for(lambda: (st := gripper.state()) and not st.moving and abs(st.position_rad + 1.0) < 1e-3
                 and st, "the jaw to reach -1 rad")
    assert s.position_rad == pytest.approx(-1.0, abs=1e-3)


def test_zero_offset_is_configurable(line):
    cfg = DynamixelGripperConfig(port=line.port, timeout_s=0.05, zero_offset_counts=1024)
    with DynamixelGripper(cfg) as g:
        assert g.state().position_rad == pytest.approx(1024 / COUNTS_PER_RAD)
        g.command(0.0, 0.5)
        assert servo(line, "goal_position", 4, True) == 1024


@pytest.mark.parametrize("position, current, reason", [
    (math.nan, 0.5, "non-finite"), (0.0, math.inf, "non-finite"), (4.0, 0.5, "position"),
    (-3.2, 0.5, "position"), (0.0, 1.5, "current limit"), (0.0, -0.1, "current limit"),
    ("x", 0.5, "not a number"),
])
def test_commands_outside_the_limits_are_rejected(gripper, line, position, current, reason):
    gripper.command(0.5, 0.5)
    with pytest.raises(CommandRejected, match=reason) as ei:
        gripper.command(position, current)
    assert ei.value.device == gripper.name
    # the previous command stays in force
    assert servo(line, "goal_position", 4, True) == round(2048 + 0.5 * COUNTS_PER_RAD)
    assert servo(line, "goal_current", 2, True) == round(0.5 / LSB)


def test_grip_stops_at_the_object_with_the_current_at_the_limit(gripper, line):
    gripper.command(2.0, 0.5)  # the object at 2600 counts is in the way

    def pressing():
        st = gripper.state()
        return st if not st.moving and abs(st.current_a - 0.5) < 2 * LSB else None

    s = wait_for(pressing, "the jaw to press on the object")
    assert s.position_rad == pytest.approx((2600 - 2048) / COUNTS_PER_RAD, abs=1.5 / COUNTS_PER_RAD)
    gripper.command(2.0, 0.2)  # a softer grip: less current, same place
    s = wait_for(lambda: (st := gripper.state()) and abs(st.current_a - 0.2) < 2 * LSB and st,
                 "a softer grip")
    assert s.position_rad == pytest.approx((2600 - 2048) / COUNTS_PER_RAD, abs=1.5 / COUNTS_PER_RAD)


def test_hardware_error_and_recover_by_reboot(gripper, line):
    line.hardware_error(1, 0x20)  # overload: torque drops
    s = gripper.state()
    assert s.hardware_error == 0x20 and servo(line, "torque") == 0
    gripper.command(-0.5, 0.5)  # accepted, but nothing moves without torque
    assert gripper.state().position_rad == pytest.approx(0.0)
    gripper.recover()
    assert gripper.last_hardware_error == 0x20
    assert line.with_servo(1, lambda sv: sv.reboots) == 1
    assert servo(line, "torque") == 1 and servo(line, "mode") == 5 and servo(line, "hw_error") == 0
    assert gripper.state().hardware_error == 0
    gripper.command(-0.5, 0.5)
    wait_for(lambda: abs(gripper.state().position_rad + 0.5) < 1e-3, "the jaw to move after recovery")


def test_open_with_a_persisting_error_then_recover():
    sim = SimServo(1, reject_torque_on_alert=True)
    sim.hardware_error(0x04)
    with ServoLine(sim) as line:
        cfg = DynamixelGripperConfig(port=line.port, timeout_s=0.05)
        with DynamixelGripper(cfg) as g:
            assert g.state().hardware_error == 0x04 and servo(line, "torque") == 0
            g.recover()
            assert g.state().hardware_error == 0 and servo(line, "torque") == 1


def test_recover_gives_up_when_the_servo_stays_silent():
    with ServoLine(SimServo(1, boot_s=60.0)) as line:
        cfg = DynamixelGripperConfig(port=line.port, timeout_s=0.02, reboot_timeout_s=0.2)
        with DynamixelGripper(cfg) as g, pytest.raises(DeviceTimeout, match="after the reboot"):
            g.recover()


def test_close_turns_the_torque_off_and_is_safe_twice(config, line):
    g = DynamixelGripper(config)
    with pytest.raises(NotOpen):
        g.command(0.0, 0.1)
    g.open()
    assert servo(line, "torque") == 1
    g.close()
    assert servo(line, "torque") == 0 and not g.bus.is_open
    g.close()


def test_close_when_the_servo_is_silent_still_closes_the_port(config, line):
    g = DynamixelGripper(config)
    g.open()
    line.silence_next()
    g.close()
    assert not g.bus.is_open


def test_state_is_stamped_by_the_given_clock(config):
    ticks = iter(range(1000, 10**6, 1000))
    with DynamixelGripper(config, clock_ns=lambda: next(ticks)) as g:
        assert [g.state().stamp_ns for _ in range(2)] == [1000, 2000]


def test_model_check(config):
    with pytest.raises(DeviceError, match="model 1020, configured 1060"):
        DynamixelGripper(DynamixelGripperConfig(port=config.port, model_number=1060)).open()
    with DynamixelGripper(DynamixelGripperConfig(port=config.port, model_number=1020)) as g:
        assert g.is_open


def test_missing_port_and_permission(tmp_path, monkeypatch):
    with pytest.raises(DeviceNotFound):
        DynamixelGripper(DynamixelGripperConfig(port=str(tmp_path / "ttyUSB7"))).open()

    def opener(*args, **kwargs):
        raise serial.SerialException(errno.EACCES, "could not open port: [Errno 13] Permission denied")

    monkeypatch.setattr(serial, "serial_for_url", opener)
    g = DynamixelGripper(DynamixelGripperConfig(port="/dev/ttyUSB0"))
    with pytest.raises(PermissionDenied, match="dialout"):
        g.open()
    assert not g.is_open
    g.close()


@pytest.mark.parametrize("field, value", [
    ("port", ""), ("baudrate", 0), ("dxl_id", 253), ("dxl_id", 1.0), ("current_limit_a", 0.0),
    ("current_limit_a", math.nan), ("current_limit_a", 100.0), ("position_min_rad", 4.0),
    ("current_a_per_lsb", -1.0), ("timeout_s", 0.0), ("reboot_timeout_s", math.inf),
    ("addr_goal_position", 70000), ("addr_moving", "122"), ("counts_per_turn", 0), ("model_number", -1),
])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"DynamixelGripperConfig\.{field}"):
        DynamixelGripperConfig(**{"port": "/dev/ttyUSB0", field: value})


def test_config_is_frozen():
    cfg = DynamixelGripperConfig(port="/dev/ttyUSB0")
    assert (cfg.baudrate, cfg.dxl_id, cfg.addr_present_position) == (57600, 1, 132)
    with pytest.raises(AttributeError):
        cfg.baudrate = 1  # type: ignore[misc]


def test_sim_table_addresses_match_the_config_defaults():
    cfg = DynamixelGripperConfig(port="/dev/ttyUSB0")
    for name in ("current_limit", "goal_current", "goal_position", "moving", "present_current",
                 "present_position"):
        assert getattr(cfg, f"addr_{name}") == ADDR[name]
    assert (cfg.addr_operating_mode, cfg.addr_torque_enable, cfg.addr_hardware_error) == (11, 64, 70)


# -- probe ------------------------------------------------------------------------------------------

def test_probe_pings_the_configured_port(line):
    found = probe(line.port, timeout_s=0.05)
    assert all(f.ok for f in found) and any("model 1020" in f.what for f in found)
    line.silence_next()
    found = probe(line.port, dxl_id=1, timeout_s=0.05)
    assert not found[-1].ok and "no servo answering id 1" in found[-1].what and found[-1].hint


def test_probe_missing_and_unreadable_ports(tmp_path, monkeypatch):
    missing = probe(str(tmp_path / "ttyUSB3"))
    assert len(missing) == 1 and not missing[0].ok and "does not exist" in missing[0].what
    monkeypatch.setattr(grip_mod, "SERIAL_PORT_PATTERNS", (str(tmp_path / "ttyUSB*"),))
    assert [f.ok for f in probe()] == [False] and "no serial adapter" in probe()[0].what
    (tmp_path / "ttyUSB0").write_text("")
    (tmp_path / "sys" / "ttyUSB0").mkdir(parents=True)
    (tmp_path / "sys" / "ttyUSB0" / "latency_timer").write_text("16\n")
    monkeypatch.setattr(bus_mod, "USB_SERIAL_SYSFS", str(tmp_path / "sys"))
    found = probe()
    assert [f.ok for f in found] == [True, False]  # accessible; latency timer too high; not pinged
    assert "16 ms" in found[1].what and "latency_timer" in found[1].hint
    monkeypatch.setattr(grip_mod.os, "access", lambda path, mode: False)
    found = probe()
    assert [f.ok for f in found] == [False] and "dialout" in found[0].hint
