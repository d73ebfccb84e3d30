"""The mitcan actuator against simulated motors on python-can's ``virtual`` bus.

Each test uses its own channel name (a fresh bus). Waits are conditions with
generous deadlines, never fixed sleeps.

Hardware: ``pytest tests/drivers/test_mitcan_actuator.py --hil-can socketcan:can0``
also runs the ``test_hil_*`` cases on motor id 1 (zero-torque commands only;
the motor must be free to turn). ``REFLEXD_HIL_CAN_RANGES`` names the range
preset (default ``ak80_9``). Without ``--hil-can`` they are deselected (``@pytest.mark.hil``).
"""

from __future__ import annotations

import math
import os
import threading
import time
import uuid

import pytest
from standins.mit_motor import SimMitMotor, wait_until

from reflexd.drivers.errors import CommandRejected, DeviceNotFound, DeviceTimeout, NotOpen
from reflexd.drivers.mitcan.actuator import MitCanActuator, MitCanConfig, probe
from reflexd.drivers.mitcan.bus import MitCanBus
from reflexd.drivers.mitcan.protocol import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    ZERO_POSITION,
    MotorRanges,
    pack_command,
)

R = MotorRanges(-12.5, 12.5, -65.0, 65.0, 0.0, 500.0, 0.0, 5.0, -18.0, 18.0)
P_STEP = 25 / 65535
# v 0 -> 0x7FF, kp 0, kd 0, t 0 -> 0x7FF: bytes 2..7 of every zero command
ZERO_TAIL = bytes.fromhex("7F F0 00 00 07 FF")


@pytest.fixture
def channel() -> str:
    return f"mitcan-test-{uuid.uuid4().hex}"


@pytest.fixture
def motor(channel):
    with SimMitMotor(channel, 1, R) as m:
        yield m


def make(channel: str, *, bus: MitCanBus | None = None, **kw) -> MitCanActuator:
    kw.setdefault("reply_timeout_s", 2.0)
    kw.setdefault("stale_after_s", 0.2)
    return MitCanActuator(MitCanConfig(ranges=R, interface="virtual", channel=channel, **kw), bus=bus)


@pytest.fixture
def act(channel, motor):
    a = make(channel)
    yield a
    a.close()


def step(act: MitCanActuator, *command: float) -> None:
    """Send one command and wait until its reply has arrived."""
    n = act.counters().replies
    act.command(*command)
    wait_until(lambda: act.counters().replies > n, what="a reply")


def test_enable_command_disable_frames_in_order(act, motor):
    act.open()
    assert not motor.motor_mode and not act.is_enabled
    act.enable()
    assert act.is_enabled and motor.motor_mode
    step(act, 0.3, 0.0, 5.0, 0.5, 0.0)
    last = act.state()
    act.disable()
    assert not act.is_enabled and not motor.motor_mode
    frames = motor.wait_frames(4)
    assert frames[0] == ENTER_MOTOR_MODE
    assert frames[1] == pack_command(0.3, 0.0, 5.0, 0.5, 0.0, R)
    # the zero command: last reported position, v 0, kp 0, kd 0, t 0 — before EXIT
    assert frames[2] == pack_command(last.p_rad, 0.0, 0.0, 0.0, 0.0, R)
    assert frames[2][2:] == ZERO_TAIL
    assert frames[3] == EXIT_MOTOR_MODE
    assert len(frames) == 4
    assert act.counters().replies == 4


def test_command_moves_the_motor_toward_the_position(act, motor):
    act.open()
    act.enable()
    torques = []
    for _ in range(2000):
        step(act, 1.0, 0.0, 10.0, 0.5, 0.0)
        st = act.state()
        torques.append(st.t_nm)
        if abs(st.p_rad - 1.0) < 0.02 and abs(st.v_rad_s) < 0.1:
            break
    st = act.state()
    assert abs(st.p_rad - 1.0) < 0.02, st
    assert abs(motor.position_rad - 1.0) < 0.02
    assert max(torques) > 1.0  # it pushed toward +1 rad
    assert all(math.isfinite(x) for x in torques)


def test_state_decoding_with_temperature_and_error_code(channel):
    with SimMitMotor(channel, 1, R, extended_reply=True, temperature_c=52.0, error_code=3,
                     theta0_rad=0.75):
        stamps = iter(range(1000, 10**6, 1000))
        a = MitCanActuator(MitCanConfig(ranges=R, interface="virtual", channel=channel, reply_timeout_s=2.0),
                           clock_ns=lambda: next(stamps))
        with a:
            with pytest.raises(DeviceTimeout, match="no reply"):
                a.state()
            a.enable()
            st = a.state()
            assert st.stamp_ns == 1000  # the injected clock stamped the arrival
            assert abs(st.p_rad - 0.75) <= P_STEP
            assert abs(st.v_rad_s) <= 130 / 4095 and abs(st.t_nm) <= 36 / 4095
            assert st.temperature_c == 52.0 and st.error_code == 3


def test_six_byte_replies_leave_temperature_unknown(act):
    act.open()
    act.enable()
    st = act.state()
    assert st.temperature_c is None and st.error_code is None
    assert abs(st.p_rad) <= P_STEP


def test_two_motors_on_one_bus_are_demultiplexed(channel):
    with SimMitMotor(channel, 1, R, theta0_rad=0.5) as m1, SimMitMotor(channel, 2, R, theta0_rad=-0.5) as m2:
        bus = MitCanBus("virtual", channel)
        a1, a2 = make(channel, bus=bus, motor_id=1), make(channel, bus=bus, motor_id=2)
        try:
            with a1, a2:
                a1.enable()
                a2.enable()
                assert abs(a1.state().p_rad - 0.5) <= P_STEP
                assert abs(a2.state().p_rad + 0.5) <= P_STEP
                for _ in range(20):
                    step(a1, 0.5, 0.0, 0.0, 0.0, 0.0)
                assert a1.counters().replies == 21 and a2.counters().replies == 1
                assert m2.frames() == [ENTER_MOTOR_MODE]
                assert len(m1.frames()) == 21
                with pytest.raises(ValueError, match="already registered"):
                    make(channel, bus=bus, motor_id=1).open()
            assert bus.is_open  # the bus belongs to its creator
            counters = bus.counters()
            assert counters.replies == 21 + 1 + 2 + 2  # commands, enables, two disables
            assert counters.unexpected_frames == 0 and counters.decode_errors == 0
        finally:
            bus.close()
            bus.close()
    assert not bus.is_open


def test_shared_bus_must_match_the_config(channel):
    bus = MitCanBus("virtual", "another-channel")
    with pytest.raises(ValueError, match="not the configured"):
        make(channel, bus=bus)


def test_stale_when_the_motor_falls_silent(act, motor):
    act.open()
    assert act.is_stale(time.monotonic_ns())  # nothing received yet
    act.enable()
    step(act, 0.0, 0.0, 0.0, 0.1, 0.0)
    assert not act.is_stale(time.monotonic_ns(), max_age_ns=10**10)
    motor.set_silent(True)
    last = act.state()
    sent = len(motor.frames())
    for _ in range(3):
        act.command(0.0, 0.0, 0.0, 0.1, 0.0)
    motor.wait_frames(sent + 3)
    assert act.state() == last  # no new reply
    max_age_ns = 50_000_000
    assert not act.is_stale(last.stamp_ns + max_age_ns, max_age_ns)
    assert act.is_stale(last.stamp_ns + max_age_ns + 1, max_age_ns)
    wait_until(lambda: act.is_stale(time.monotonic_ns()), what="stale after stale_after_s")
    motor.set_silent(False)
    step(act, 0.0, 0.0, 0.0, 0.1, 0.0)
    assert act.state().stamp_ns > last.stamp_ns
    assert not act.is_stale(time.monotonic_ns(), max_age_ns=10**10)


def test_enable_times_out_when_the_motor_is_silent(channel, motor):
    motor.set_silent(True)
    with make(channel, reply_timeout_s=0.2) as a:
        with pytest.raises(DeviceTimeout, match="enter motor mode"):
            a.enable()
        assert not a.is_enabled
        # a best-effort EXIT follows, in case only the reply was lost
        assert motor.wait_frames(2) == [ENTER_MOTOR_MODE, EXIT_MOTOR_MODE]
        with pytest.raises(CommandRejected, match="not enabled"):
            a.command(0.0, 0.0, 0.0, 0.0, 0.0)


def test_enable_times_out_without_any_motor(channel):
    with make(channel, reply_timeout_s=0.2) as a, pytest.raises(DeviceTimeout):
        a.enable()


def test_malformed_replies_are_counted_and_the_listener_survives(act, motor, caplog):
    act.open()
    act.enable()
    bus = act.bus
    assert bus is not None
    with caplog.at_level("WARNING", logger="reflexd.drivers.mitcan"):
        motor.send_raw(bytes([1, 2, 3]))                  # too short, motor 1 in byte 0
        motor.send_raw(bytes([1, 0, 0, 0, 0, 0, 0]))      # 7 bytes
        motor.send_raw(b"")                                # empty
        wait_until(lambda: bus.counters().decode_errors == 3, what="three decode errors")
        motor.send_raw(bytes([9, 0x7F, 0xFF, 0x7F, 0xF7, 0xFF]))  # a reply for motor 9 (not ours)
        motor.send_raw(bytes(8), arbitration_id=0x123)             # not addressed to the host
        wait_until(lambda: bus.counters().unexpected_frames == 2, what="two unexpected frames")
    assert act.counters().decode_errors == 2  # the empty frame names no motor
    assert any("expected 6 or 8" in r.getMessage() for r in caplog.records)
    before = act.counters().replies
    step(act, 0.2, 0.0, 5.0, 0.2, 0.0)
    assert act.counters().replies == before + 1
    assert bus.counters().decode_errors == 3


def test_rejected_commands_command_zero_torque_first(act, motor):
    act.open()
    with pytest.raises(CommandRejected, match="not enabled"):
        act.command(0.0, 0.0, 0.0, 0.0, 0.0)
    assert motor.frames() == []
    act.enable()
    bad = [((math.nan, 0, 0, 0, 0), "non-finite p_rad"), ((0, 0, -1.0, 0, 0), "negative gain"),
           ((13.0, 0, 0, 0, 0), "p_rad 13 above the limit"), ((0, 0, 0, 0, -19.0), "t_nm -19 below"),
           ((0, 0, 0, 6.0, 0), "kd 6 above"), ((0, "x", 0, 0, 0), "v_rad_s is not a number")]
    for i, (command, reason) in enumerate(bad):
        with pytest.raises(CommandRejected, match=reason) as info:
            act.command(*command)
        assert info.value.device == act.name
        frames = motor.wait_frames(2 + i)
        assert frames[-1][2:] == ZERO_TAIL  # zero torque was commanded
    assert act.is_enabled


def test_set_zero(channel):
    with SimMitMotor(channel, 1, R, theta0_rad=0.75) as motor, make(channel) as a:
        a.set_zero()
        assert motor.frames() == [ZERO_POSITION]
        a.enable()
        assert abs(a.state().p_rad) <= P_STEP  # the ENTER reply already shows the new zero
        step(a, 0.5, 0.0, 0.0, 0.0, 0.0)
        a.set_zero()  # enabled: zero command first
        frames = motor.wait_frames(5)
        assert frames[3][2:] == ZERO_TAIL and frames[4] == ZERO_POSITION


def test_close_twice_and_use_after_close(channel, motor):
    a = make(channel)
    with a:
        a.enable()
    assert not a.is_open and not motor.motor_mode
    assert motor.wait_frames(3)[1:] == [pack_command(0.0, 0.0, 0.0, 0.0, 0.0, R)[:2] + ZERO_TAIL,
                                        EXIT_MOTOR_MODE]
    a.close()
    a.close()
    with pytest.raises(NotOpen):
        a.command(0.0, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(NotOpen):
        a.state()
    assert not any(channel in t.name for t in threading.enumerate())
    a.open()  # reopen works
    a.enable()
    a.close()


def test_config_validation_names_the_field():
    base = dict(ranges=R, interface="virtual", channel="x")
    for bad, field in [(dict(motor_id=300), "motor_id"), (dict(motor_id=0, host_id=0), "host_id"),
                       (dict(reply_timeout_s=0), "reply_timeout_s"),
                       (dict(stale_after_s=math.nan), "stale_after_s"),
                       (dict(ranges="nope"), "ranges"), (dict(channel=""), "channel"),
                       (dict(bitrate=0), "bitrate"), (dict(host_id=0x800), "host_id")]:
        with pytest.raises(ValueError, match=field):
            MitCanConfig(**{**base, **bad})
    assert MitCanConfig(ranges="ak80_9").motor_ranges.t_max_nm == 18.0


def test_open_of_a_missing_socketcan_interface():
    a = MitCanActuator(MitCanConfig(ranges=R, interface="socketcan", channel="nosuchcan0"))
    with pytest.raises(DeviceNotFound) as info:
        a.open()
    assert "nosuchcan0" in str(info.value) or "SocketCAN" in str(info.value)
    assert not a.is_open
    a.close()


def test_probe_of_a_missing_interface():
    findings = probe("socketcan", "nosuchcan0")
    assert findings and not findings[-1].ok
    assert all(f.device == "can" for f in findings)
    assert "nosuchcan0" in findings[-1].what or "SocketCAN" in findings[-1].what
    assert "ip link set nosuchcan0 up" in findings[-1].hint or "modprobe" in findings[-1].hint


def test_probe_on_the_virtual_bus(channel):
    assert [f.ok for f in probe("virtual", channel, timeout_s=0.2)] == [False]
    with SimMitMotor(channel, 1, R, extended_reply=True, temperature_c=40.0, error_code=0) as motor:
        (finding,) = probe("virtual", channel, timeout_s=2.0)
        assert finding.ok and "motor 1 answered" in finding.what and "40 °C" in finding.what
        assert motor.frames() == [EXIT_MOTOR_MODE]


# -- hardware ----------------------------------------------------------------
@pytest.fixture
def hil_can(request) -> tuple[str, str]:
    spec = request.config.getoption("--hil-can")
    interface, sep, hil_channel = spec.partition(":")
    if not sep or not interface or not hil_channel:
        pytest.fail(f"--hil-can wants INTERFACE:CHANNEL, got {spec!r}")
    return interface, hil_channel


def _hil_actuator(interface: str, hil_channel: str) -> MitCanActuator:
    ranges = os.environ.get("REFLEXD_HIL_CAN_RANGES", "ak80_9")
    return MitCanActuator(MitCanConfig(ranges=ranges, interface=interface, channel=hil_channel, motor_id=1,
                                       reply_timeout_s=0.5, stale_after_s=0.5))


@pytest.mark.hil("--hil-can")
def test_hil_probe_finds_the_motor(hil_can):
    findings = probe(*hil_can, timeout_s=0.5)
    assert findings and all(f.ok for f in findings), findings


@pytest.mark.hil("--hil-can")
def test_hil_enable_zero_torque_disable(hil_can):
    with _hil_actuator(*hil_can) as a:
        a.enable()
        for _ in range(100):
            step(a, a.state().p_rad, 0.0, 0.0, 0.0, 0.0)
            st = a.state()
            assert math.isfinite(st.p_rad) and math.isfinite(st.v_rad_s) and math.isfinite(st.t_nm)
        assert not a.is_stale(time.monotonic_ns(), max_age_ns=10**9)
        a.disable()
        assert not a.is_enabled
