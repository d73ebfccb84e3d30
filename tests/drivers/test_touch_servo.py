"""The Touch's servo tick in C (drivers/touch/servo_shim.c) against the libHD stub.

What reached the motors is read from the stub's applied-torque history, stamped
in C on CLOCK_MONOTONIC at each frame's begin and end, so every timing check
here is made in C time, never by Python sleeps: a command stamped at ``t`` with
timeout ``T`` must be zero from the first frame whose tick came after ``t + T``
(the frame before it began at or before the deadline, the zero frame ended
after it). On a servo that runs on time that frame is at most one period
later; the check does not rely on it, since the machine may be loaded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from standins import hdstub
from standins.hdstub import TorqueChange, wait_until

from reflexd.drivers.errors import CommandRejected
from reflexd.drivers.touch import openhaptics as hd
from reflexd.drivers.touch.servo import FAULT_INTERNAL, INTERNAL_NOT_SET_UP, ServoShim


@pytest.fixture
def make_arm(stub_path: Path, stub: hdstub.StubHD, tmp_path: Path):
    """TouchArm factory on the stub (default command timeout); closed at teardown."""
    yield from hdstub.touch_arms(stub_path, tmp_path)


def changes_to(stub: hdstub.StubHD, tau_mnm: list[float], after: int = 0) -> list[TorqueChange]:
    """The changes of the applied torque to ``tau_mnm``, after the first ``after`` changes."""
    return [c for c in stub.torque_history()[after:] if np.allclose(c.tau_mnm, tau_mnm)]


def first_zero_after(stub: hdstub.StubHD, change: TorqueChange) -> TorqueChange | None:
    later = [c for c in stub.torque_history() if c.frame > change.frame or
             (c.frame == change.frame and c.end_ns > change.end_ns)]
    zero = [c for c in later if np.all(np.asarray(c.tau_mnm) == 0.0)]
    return zero[0] if zero else None


def assert_zero_at_the_first_frame_after(zero: TorqueChange | None, deadline_ns: int) -> None:
    assert zero is not None, "the torque never went back to zero"
    assert zero.prev_begin_ns <= deadline_ns < zero.end_ns, (zero, deadline_ns)


# -- the command expires ----------------------------------------------------------------

def test_a_stalled_interpreter_cannot_hold_the_torque(make_arm, stub: hdstub.StubHD) -> None:
    with make_arm() as arm:
        timeout_ns = arm.config.command_timeout_ns
        assert timeout_ns == 3_000_000  # three servo periods at 1 kHz
        arm.write(np.array([0.2, 0.0, 0.0]))
        busy_start, busy_end = stub.busy_wait_ms(100)  # holds the GIL: no Python runs for 100 ms
        stamp = arm.servo_counters().command_stamp_ns
        on = changes_to(stub, [200.0, 0.0, 0.0])
        assert on and on[-1].end_ns < busy_end, "the command was not applied during the stall"
        zero = first_zero_after(stub, on[-1])
        assert_zero_at_the_first_frame_after(zero, stamp + timeout_ns)
        assert zero is not None and zero.end_ns < busy_end  # while the interpreter was still stalled
        assert stamp <= busy_start
        # a recorded condition, not a fault: the arm reads on
        counters = arm.servo_counters()
        assert counters.expired_ticks >= 1 and counters.expiries >= 1
        arm.read()


def test_a_loop_that_stops_writing_loses_its_torque_until_it_writes_again(make_arm,
                                                                          stub: hdstub.StubHD) -> None:
    with make_arm() as arm:
        arm.write(np.array([0.0, 0.1, 0.0]))
        stamp = arm.servo_counters().command_stamp_ns
        assert wait_until(lambda: changes_to(stub, [0.0, 100.0, 0.0]))
        assert wait_until(lambda: first_zero_after(stub, changes_to(stub, [0.0, 100.0, 0.0])[-1]), 1.0)
        zero = first_zero_after(stub, changes_to(stub, [0.0, 100.0, 0.0])[-1])
        assert_zero_at_the_first_frame_after(zero, stamp + arm.config.command_timeout_ns)
        assert wait_until(lambda: arm.servo_counters().expiries == 1)
        arm.read()  # not a fault
        seen = len(stub.torque_history())
        arm.write(np.array([0.0, 0.1, 0.0]))  # a fresh command applies again
        assert wait_until(lambda: changes_to(stub, [0.0, 100.0, 0.0], after=seen))
        arm.read()


def test_a_configured_timeout_is_the_one_in_force(make_arm, stub: hdstub.StubHD) -> None:
    with make_arm(command_timeout_ms=20.0) as arm:
        arm.write(np.array([0.0, 0.0, 0.05]))
        stamp = arm.servo_counters().command_stamp_ns
        assert arm.servo_counters().command_timeout_ns == 20_000_000
        assert wait_until(lambda: changes_to(stub, [0.0, 0.0, 50.0]))
        assert wait_until(lambda: first_zero_after(stub, changes_to(stub, [0.0, 0.0, 50.0])[-1]), 1.0)
        zero = first_zero_after(stub, changes_to(stub, [0.0, 0.0, 50.0])[-1])
        assert_zero_at_the_first_frame_after(zero, stamp + 20_000_000)


# -- errors -------------------------------------------------------------------------------

@pytest.mark.parametrize("where", ["end", "read"])
def test_a_fatal_error_zeroes_the_torque_before_the_fault_is_seen(make_arm, stub: hdstub.StubHD,
                                                                  where: str) -> None:
    with make_arm(command_timeout_ms=1000.0) as arm:
        arm.write(np.array([0.05, -0.1, 0.02]))
        assert wait_until(lambda: changes_to(stub, [50.0, -100.0, 20.0]))
        if where == "end":
            stub.inject_error(hd.HD_COMM_ERROR, 3)   # raised by hdEndFrame: the torque was sent
        else:
            stub.inject_read_error(hd.HD_DEVICE_FAULT, 3)  # raised by a read: before the torque is set
        assert wait_until(lambda: stub.callback_priorities() == [])  # the servo returned DONE
        assert arm.is_open  # nothing closed it: the servo tick zeroed the torque itself
        frame = stub.injected_frame()
        zero = first_zero_after(stub, changes_to(stub, [50.0, -100.0, 20.0])[-1])
        assert zero is not None
        # a read error: zero in that very frame; an hdEndFrame error: that tick or the next
        assert zero.frame <= frame + (1 if where == "end" else 0), (zero, frame)
        np.testing.assert_array_equal(stub.applied_torque_mnm(), 0.0)
        with pytest.raises(hd.HDError) as e:
            arm.read()
        assert e.value.fatal and e.value.internal_code == 3


def test_two_errors_in_one_tick_the_fatal_one_acts(make_arm, stub: hdstub.StubHD) -> None:
    with make_arm(command_timeout_ms=1000.0) as arm:
        arm.write(np.array([0.05, 0.0, 0.0]))
        assert wait_until(lambda: changes_to(stub, [50.0, 0.0, 0.0]))
        stub.inject_error(hd.HD_COMM_ERROR, 1)            # pushed first ...
        stub.inject_error(hd.HD_EXCEEDED_MAX_VELOCITY, 2)  # ... so popped after this one
        assert wait_until(lambda: stub.callback_priorities() == [])
        with pytest.raises(hd.HDCommError) as e:
            arm.read()
        assert e.value.code == hd.HD_COMM_ERROR and e.value.internal_code == 1
        np.testing.assert_array_equal(stub.applied_torque_mnm(), 0.0)
        assert arm.servo_counters().errors >= 2


def test_a_non_fatal_read_error_zeroes_its_own_frame_and_the_servo_goes_on(make_arm,
                                                                           stub: hdstub.StubHD) -> None:
    with make_arm(command_timeout_ms=1000.0) as arm:
        arm.write(np.array([0.05, 0.0, 0.0]))
        assert wait_until(lambda: changes_to(stub, [50.0, 0.0, 0.0]))
        stub.inject_read_error(hd.HD_WARM_MOTORS, 0)
        assert wait_until(lambda: stub.injected_frame() > 0)
        zero = first_zero_after(stub, changes_to(stub, [50.0, 0.0, 0.0])[-1])
        assert zero is not None and zero.frame == stub.injected_frame()
        with pytest.raises(hd.HDForceError):
            arm.read()
        arm.read()  # once only
        assert stub.callback_priorities() == [hd.HD_MAX_SCHEDULER_PRIORITY]
        ticks = stub.ticks()
        assert wait_until(lambda: stub.ticks() >= ticks + 3)
        np.testing.assert_array_equal(stub.applied_torque_mnm(), 0.0)  # the old command stays dropped
        arm.write(np.array([0.01, 0.0, 0.0]))
        assert wait_until(lambda: np.allclose(stub.applied_torque_mnm(), [10.0, 0.0, 0.0]))


# -- limits ---------------------------------------------------------------------------------

@pytest.mark.parametrize("clamping", [True, False])
def test_a_5_nm_command_is_refused_by_the_binding_whatever_the_clamping(make_arm, stub: hdstub.StubHD,
                                                                        clamping: bool) -> None:
    with make_arm(command_timeout_ms=1000.0) as arm:
        if not clamping:
            hd.load_library(arm.config.library).hdDisable(hd.HD_MAX_FORCE_CLAMPING)
        assert stub.clamping is clamping
        arm.write(np.array([0.0, 0.1, 0.0]))
        assert wait_until(lambda: changes_to(stub, [0.0, 100.0, 0.0]))
        with pytest.raises(CommandRejected, match="joint 2"):
            arm.write(np.array([0.0, 5.0, 0.0]))
        ticks = stub.ticks()
        assert wait_until(lambda: stub.ticks() >= ticks + 3)
        applied = np.array([c.tau_mnm for c in stub.torque_history()])
        assert np.all(np.abs(applied) <= arm.limits.tau_max_nm * 1000.0 + 1e-9)
        np.testing.assert_array_equal(stub.applied_torque_mnm(), 0.0)


# -- the shim alone ----------------------------------------------------------------------------

def test_the_shim_refuses_to_tick_without_its_set_up() -> None:
    shim = ServoShim()
    try:
        assert shim.tick_now() == hd.HD_CALLBACK_DONE
        assert shim.done()
        fault = shim.take_fault()
        assert fault is not None and fault.kind == FAULT_INTERNAL and fault.code == INTERNAL_NOT_SET_UP
        assert fault.fatal and shim.take_fault() is None
        assert shim.read_state() is None
    finally:
        shim.free()


def test_the_shim_refuses_a_bad_set_up(stub_path: Path, stub: hdstub.StubHD) -> None:
    shim = ServoShim()
    try:
        with pytest.raises(ValueError, match="refused"):
            shim.setup(hd.load_library(str(stub_path)), 1, 0, 1e-3, None)
    finally:
        shim.free()
