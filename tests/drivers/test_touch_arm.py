"""The Touch backend (reflexd.drivers.touch.arm) against the compiled libHD stub."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pytest
from standins import hdstub
from standins.hdstub import wait_until

from reflexd.drivers.errors import CommandRejected, DeviceNotFound, DeviceTimeout, NotOpen, PermissionDenied
from reflexd.drivers.touch import arm as touch_arm
from reflexd.drivers.touch import openhaptics as hd
from reflexd.drivers.touch.arm import TouchArm
from reflexd.drivers.touch.config import TouchConfig, probe
from reflexd.drivers.touch.inertia import TOUCH_LIMITS

MS = 1_000_000


@pytest.fixture
def make_arm(stub_path: Path, stub: hdstub.StubHD, tmp_path: Path):
    """TouchArm factory on the stub (a fake, usable tty); every arm is closed at teardown.

    A command lasts 1 s unless a test says otherwise, so a test that writes once
    and then watches the device is not at the mercy of a loaded machine (the
    expiry has its own tests, in test_touch_servo.py, at the default timeout).
    """
    yield from hdstub.touch_arms(stub_path, tmp_path, command_timeout_ms=1000.0)


@pytest.fixture
def lib_strings(stub_path: Path):
    """code -> the stub library's own hdGetErrorString."""
    return hd.load_library(str(stub_path)).error_string


def next_ticks(arm: TouchArm, n: int = 1) -> None:
    """Block until ``n`` further servo ticks have happened."""
    clock = arm.servo_clock()
    for _ in range(n):
        clock.sleep_until_ns(arm.read().stamp_ns + 1)


def read_fault(arm: TouchArm, timeout_s: float = 2.0) -> Exception:
    """Read until ``read()`` raises; return what it raised."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            arm.read()
        except Exception as e:  # the fault under test
            return e
        time.sleep(0.001)
    raise AssertionError("read() never raised")


# -- configuration -----------------------------------------------------------------

@pytest.mark.parametrize("field, value", [
    ("library", ""), ("device_name", ""), ("rate_hz", 0.0), ("rate_hz", 5000.0), ("rate_hz", float("nan")),
    ("velocity_filter_hz", 600.0), ("velocity_filter_hz", -1.0), ("stall_timeout_s", 0.0),
    ("open_timeout_s", "1"), ("require_calibration", 1), ("tty_glob", None), ("board_placement", None),
    ("command_timeout_ms", 0.0), ("command_timeout_ms", 1.5), ("command_timeout_ms", 1001.0),
    ("command_timeout_ms", float("nan")),
])
def test_config_rejects_bad_values_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"TouchConfig.{field}"):
        TouchConfig(**{field: value})


def test_constructor_does_no_io_and_a_missing_library_is_clear(tmp_path: Path) -> None:
    arm = TouchArm(TouchConfig(library=str(tmp_path / "libHD.so")))
    assert not arm.is_open and arm.backend == "touch"
    assert arm.limits is not None and arm.period_s == pytest.approx(1e-3)
    with pytest.raises(hd.HDLibraryError, match="GTDD_HOME") as e:
        arm.open()
    assert isinstance(e.value.__cause__, OSError)
    assert not arm.is_open
    arm.close()


# -- lifecycle --------------------------------------------------------------------------

def test_open_sets_the_device_up_and_close_undoes_it(make_arm, stub: hdstub.StubHD) -> None:
    arm = make_arm()
    for _ in range(2):
        arm.open()
        arm.open()
        assert stub.initialised and stub.scheduler_running and stub.force_output and stub.clamping
        assert stub.callback_priorities() == [hd.HD_MAX_SCHEDULER_PRIORITY]
        assert arm.read().stamp_ns > 0
        arm.close()
        arm.close()
        assert not stub.initialised and not stub.scheduler_running
        assert stub.callback_priorities() == []
        np.testing.assert_array_equal(stub.applied_torque_mnm(), 0.0)
    with pytest.raises(NotOpen):
        arm.read()


@pytest.mark.parametrize("rate_hz", [1000.0, 500.0])
def test_read_rate_is_the_servo_rate(make_arm, rate_hz: float) -> None:
    with make_arm(rate_hz=rate_hz) as arm:
        assert arm.period_s == pytest.approx(1.0 / rate_hz)
        clock = arm.servo_clock()
        rates = []
        for _ in range(3):  # a starved reader only sees fewer ticks: best of three windows
            first = arm.read().stamp_ns
            stamps = {first}
            while max(stamps) - first < 500 * MS:
                clock.sleep_until_ns(arm.read().stamp_ns + 1)
                stamps.add(arm.read().stamp_ns)
            rates.append((len(stamps) - 1) / ((max(stamps) - first) * 1e-9))
            if rates[-1] == pytest.approx(rate_hz, rel=0.2):
                break
    assert max(rates) == pytest.approx(rate_hz, rel=0.2), rates


def test_servo_clock_waits_for_a_tick_at_or_after_the_deadline(make_arm) -> None:
    with make_arm() as arm:
        clock = arm.servo_clock()
        t0 = clock.now_ns()
        assert isinstance(t0, int) and clock.now_ns() >= t0
        clock.sleep_until_ns(0)  # long past: at once
        deadline = clock.now_ns() + 5 * MS
        clock.sleep_until_ns(deadline)
        assert arm.read().stamp_ns >= deadline
    with pytest.raises(NotOpen):
        clock.sleep_until_ns(clock.now_ns() + MS)


# -- commands -------------------------------------------------------------------------------

def test_torque_reaches_the_device_in_mnm(make_arm, stub: hdstub.StubHD) -> None:
    with make_arm() as arm:
        arm.write(np.array([0.05, -0.1, 0.02]))
        assert wait_until(lambda: np.allclose(stub.applied_torque_mnm(), [50.0, -100.0, 20.0]))
        arm.write(np.array([-0.2, 0.35, -0.2]))  # exactly at the limits
        assert wait_until(lambda: np.allclose(stub.applied_torque_mnm(), [-200.0, 350.0, -200.0]))


@pytest.mark.parametrize("bad", [[np.nan, 0.0, 0.0], [0.0, 0.36, 0.0], [0.0, 0.0, -np.inf], [0.1, 0.1]])
def test_a_refused_command_applies_zero_torque(make_arm, stub: hdstub.StubHD, bad: list[float]) -> None:
    with make_arm() as arm:
        arm.write(np.array([0.05, -0.1, 0.02]))
        assert wait_until(lambda: np.any(stub.applied_torque_mnm() != 0.0))
        with pytest.raises(CommandRejected):
            arm.write(np.array(bad))
        assert wait_until(lambda: np.all(stub.applied_torque_mnm() == 0.0))


def test_limits_come_from_the_device(make_arm, stub: hdstub.StubHD) -> None:
    arm = make_arm()
    np.testing.assert_array_equal(arm.limits.tau_max_nm, TOUCH_LIMITS.tau_max_nm)
    for force_n, scale in [(1.65, 0.5), (5.0, 1.0), (0.0, 1.0)]:
        stub.set_max_force(force_n)
        with arm:
            np.testing.assert_allclose(arm.limits.tau_max_nm, TOUCH_LIMITS.tau_max_nm * scale)
            np.testing.assert_array_equal(arm.limits.q_min_rad, TOUCH_LIMITS.q_min_rad)
    stub.set_max_force(1.65)
    with arm:
        with pytest.raises(CommandRejected):
            arm.write(np.array([0.0, 0.2, 0.0]))  # within TOUCH_LIMITS, above this device's
        arm.write(np.array([0.0, 0.175, 0.0]))
        assert wait_until(lambda: np.allclose(stub.applied_torque_mnm(), [0.0, 175.0, 0.0]))


# -- state ---------------------------------------------------------------------------------

def test_state_passes_the_device_convention_through(make_arm, stub: hdstub.StubHD) -> None:
    stub.free_motion()
    q = np.array([0.1, 0.5, 0.9])  # joint 3 absolute, as HD reports it
    stub.set_state(q)
    stub.set_buttons(2)
    stub.set_gimbal([0.4, -0.5, 0.6])
    with make_arm() as arm:
        next_ticks(arm, 2)
        s = arm.read()
        np.testing.assert_array_equal(s.q_rad, q)
        np.testing.assert_array_equal(s.gimbal_rad, [0.4, -0.5, 0.6])
        assert s.buttons == 2
        np.testing.assert_allclose(s.p_board_tool_m, arm.model.fk(q), atol=1e-12)
        # The model's fk agrees with HD's own position (device frame, mm).
        lib = hd.load_library(arm.config.library)
        pos_mm = np.array(lib.get_doubles(hd.HD_CURRENT_POSITION, 3))
        p_device = arm.model.placement.board_to_device(s.p_board_tool_m)
        np.testing.assert_allclose(p_device * 1e3, pos_mm, atol=1e-9)
        np.testing.assert_array_equal(s.qd_rad_s, 0.0)


@pytest.mark.parametrize("filter_hz", [100.0, None])
def test_joint_velocity_estimate(make_arm, stub: hdstub.StubHD, filter_hz: float | None) -> None:
    stub.free_motion()
    qd = np.array([0.3, -0.2, 0.4])
    stub.set_state([0.0, 0.8, 1.0], qd)
    with make_arm(velocity_filter_hz=filter_hz) as arm:
        next_ticks(arm, 60)
        s = arm.read()
        np.testing.assert_allclose(s.qd_rad_s, qd, rtol=0.02)
        q_true, _ = stub.state()
        assert np.all(np.abs(s.q_rad - q_true) < 0.01)


# -- faults ----------------------------------------------------------------------------------

@pytest.mark.parametrize("code, cls", [(0x0302, hd.HDCommError), (0x0300, hd.HDDeviceFault),
                                       (0x0201, hd.HDForceError)])
def test_an_injected_error_surfaces_once_with_zero_torque(make_arm, stub: hdstub.StubHD, lib_strings,
                                                          code: int, cls: type) -> None:
    with make_arm() as arm:
        arm.write(np.array([0.05, -0.1, 0.02]))
        assert wait_until(lambda: np.any(stub.applied_torque_mnm() != 0.0))
        stub.inject_error(code, 17)
        err = read_fault(arm)
        assert type(err) is cls
        assert (err.code, err.internal_code, err.hd_string) == (code, 17, lib_strings(code))
        assert f"0x{code:04x}" in str(err)
        np.testing.assert_array_equal(stub.applied_torque_mnm(), 0.0)
        arm.read()  # raised once only
        if err.fatal:
            assert wait_until(lambda: stub.callback_priorities() == [])
            with pytest.raises(DeviceTimeout, match="stopped after a fault"):
                arm.servo_clock().sleep_until_ns(arm.servo_clock().now_ns() + 200 * MS)
        else:
            next_ticks(arm, 3)
            np.testing.assert_array_equal(stub.applied_torque_mnm(), 0.0)  # command was zeroed
            arm.write(np.array([0.01, 0.0, 0.0]))
            assert wait_until(lambda: np.allclose(stub.applied_torque_mnm(), [10.0, 0.0, 0.0]))
    assert not stub.initialised


def test_commands_are_zero_until_the_fault_is_read(make_arm, stub: hdstub.StubHD) -> None:
    with make_arm() as arm:
        stub.inject_error(0x0201, 0)
        ticks = stub.ticks()
        assert wait_until(lambda: stub.ticks() >= ticks + 3)  # the fault is recorded by now
        arm.write(np.array([0.05, 0.0, 0.0]))
        ticks = stub.ticks()
        assert wait_until(lambda: stub.ticks() >= ticks + 5)
        np.testing.assert_array_equal(stub.applied_torque_mnm(), 0.0)
        assert isinstance(read_fault(arm), hd.HDForceError)


def test_a_stalled_servo_makes_the_state_stale_and_recovers(make_arm, stub: hdstub.StubHD) -> None:
    with make_arm() as arm:
        clock = arm.servo_clock()
        next_ticks(arm, 3)
        stub.pause_servo(True)
        with pytest.raises(DeviceTimeout, match="no servo tick"):
            clock.sleep_until_ns(clock.now_ns() + 500 * MS)
        s0 = arm.read().stamp_ns
        with pytest.raises(DeviceTimeout):
            clock.sleep_until_ns(clock.now_ns() + MS)
        assert arm.read().stamp_ns == s0
        assert clock.now_ns() - s0 > 50 * MS
        stub.pause_servo(False)
        deadline = clock.now_ns() + 2 * MS
        clock.sleep_until_ns(deadline)
        assert arm.read().stamp_ns >= deadline
        next_ticks(arm, 30)
        assert np.all(np.isfinite(arm.read().qd_rad_s))


def test_close_of_a_stalled_device_still_zeroes_the_torque(make_arm, stub: hdstub.StubHD) -> None:
    arm = make_arm()
    arm.open()
    arm.write(np.array([0.05, 0.0, 0.0]))
    assert wait_until(lambda: np.any(stub.applied_torque_mnm() != 0.0))
    stub.pause_servo(True)
    arm.close()
    np.testing.assert_array_equal(stub.applied_torque_mnm(), 0.0)
    assert not stub.initialised and not stub.scheduler_running and stub.callback_priorities() == []


def test_open_fails_cleanly_when_the_first_tick_reports_an_error(make_arm, stub: hdstub.StubHD) -> None:
    stub.inject_error(0x0300, 1)
    arm = make_arm()
    with pytest.raises(hd.HDDeviceFault):
        arm.open()
    assert not arm.is_open and not stub.initialised and not stub.scheduler_running


# -- init and calibration ------------------------------------------------------------------

def test_init_failure_is_mapped(make_arm, stub: hdstub.StubHD, tmp_path: Path,
                                monkeypatch: pytest.MonkeyPatch) -> None:
    stub.fail_init(0x0300, 4)
    with pytest.raises(hd.HDInitError) as e:
        make_arm().open()
    assert isinstance(e.value, DeviceNotFound) and e.value.code == 0x0300 and e.value.internal_code == 4
    assert "did not initialise" in str(e.value)
    with pytest.raises(DeviceNotFound, match="plugged in"):
        make_arm(tty_glob=str(tmp_path / "nothing*")).open()
    monkeypatch.setattr(hd, "_tty_usable", lambda path: False)
    with pytest.raises(PermissionDenied, match="dialout") as p:
        make_arm().open()
    assert isinstance(p.value.__cause__, hd.HDError)
    stub.fail_init(0)
    with make_arm(device_name="Stub Touch") as arm:
        assert arm.read().stamp_ns > 0


@pytest.mark.parametrize("styles, expected", [
    (hd.HD_CALIBRATION_INKWELL, hd.HD_CALIBRATION_INKWELL),
    (hd.HD_CALIBRATION_INKWELL | hd.HD_CALIBRATION_AUTO, hd.HD_CALIBRATION_AUTO),
    (hd.HD_CALIBRATION_ENCODER_RESET, hd.HD_CALIBRATION_ENCODER_RESET),
])
def test_calibration_is_updated_when_needed(make_arm, stub: hdstub.StubHD, styles: int,
                                            expected: int) -> None:
    stub.set_calibration_styles(styles)
    stub.set_calibration(hd.HD_CALIBRATION_NEEDS_UPDATE)
    with make_arm():
        assert stub.last_calibration_style() == expected


def test_calibration_needing_manual_input(make_arm, stub: hdstub.StubHD,
                                          caplog: pytest.LogCaptureFixture) -> None:
    stub.set_calibration(hd.HD_CALIBRATION_NEEDS_MANUAL_INPUT)
    with pytest.raises(hd.CalibrationRequired, match="inkwell") as e:
        make_arm().open()
    assert e.value.status == hd.HD_CALIBRATION_NEEDS_MANUAL_INPUT
    assert not stub.initialised and not stub.scheduler_running
    arm = make_arm(require_calibration=False)
    with caplog.at_level(logging.WARNING, logger=touch_arm.__name__), arm:
        assert arm.read().stamp_ns > 0
    assert "needs calibration" in caplog.text


# -- probe --------------------------------------------------------------------------------

def test_probe_all_found(stub_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "dev").mkdir()
    (tmp_path / "dev" / "ttyACM0").touch()
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "libPhantomIOLib42.so").touch()
    monkeypatch.setenv("GTDD_HOME", str(tmp_path))
    monkeypatch.setenv("LD_LIBRARY_PATH", str(tmp_path / "lib"))
    monkeypatch.setattr(hd, "_tty_usable", lambda path: True)
    findings = probe(TouchConfig(library=str(stub_path), tty_glob=str(tmp_path / "dev" / "ttyACM*")))
    assert len(findings) == 4 and all(f.ok and f.device == "touch" and not f.hint for f in findings)
    assert "ttyACM0" in findings[0].what and "libPhantomIOLib42.so" in findings[3].what


def test_probe_explains_what_is_missing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "ttyACM0").touch()
    monkeypatch.delenv("GTDD_HOME", raising=False)
    monkeypatch.setenv("LD_LIBRARY_PATH", str(tmp_path))
    monkeypatch.setattr(hd, "_tty_usable", lambda path: False)
    cfg = TouchConfig(library=str(tmp_path / "libHD.so"), tty_glob=str(tmp_path / "ttyACM*"),
                      driver_library="libNoSuchTouchDriver42.so")
    tty, gtdd, lib, driver = probe(cfg)
    assert not tty.ok and "dialout" in tty.hint and "99-reflexd.rules" in tty.hint
    assert not gtdd.ok and "GTDD_HOME" in gtdd.what and gtdd.hint
    assert not lib.ok and "libHD.so" in lib.what and lib.hint
    assert not driver.ok and "libNoSuchTouchDriver42.so" in driver.what and driver.hint
    (tmp_path / "ttyACM0").unlink()
    assert "plug" in probe(cfg)[0].hint


def test_probe_does_not_initialise_the_device(stub_path: Path, stub: hdstub.StubHD) -> None:
    probe(TouchConfig(library=str(stub_path)))
    assert not stub.initialised and not stub.scheduler_running

