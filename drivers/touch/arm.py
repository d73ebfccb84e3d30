"""The 3D Systems Touch through OpenHaptics HD: :class:`TouchArm` (backend ``"touch"``).

Lifecycle: ``TouchArm(config)`` does no I/O. :meth:`~Arm.open` loads libHD
(:mod:`~reflexd.drivers.touch.openhaptics`), initialises the device, enables force
output and the device's max-force clamping, reads its nominal limits, sets the
scheduler rate, starts the scheduler, checks the calibration (through
synchronous scheduler calls, so the device is queried from its servo thread),
schedules ONE asynchronous servo callback at ``HD_MAX_SCHEDULER_PRIORITY`` and
waits for its first tick. :meth:`~Arm.close` zeroes the torque first (a zero
command and the servo's stop flag: the callback sends one zero frame and
returns DONE), unschedules the callback if it did not finish, stops the
scheduler, disables force output and the device; it is safe twice and after a
fatal error.

The servo tick is C (:mod:`~reflexd.drivers.touch.servo`, ``servo_shim.c``): it
takes no GIL, so neither a busy control loop nor a stalled interpreter can keep
it from running. Every tick, in one frame, it reads joint angles, gimbal
angles, buttons and the update rate, stamps CLOCK_MONOTONIC, sets the joint
torque and ends the frame, then pops every error of the tick. The torque is
the latest command if it is no older than ``TouchConfig.command_timeout_ms``
(three servo periods by default) and no fault is latched; otherwise zero. An
expired command is a recorded, non-fatal condition (:meth:`TouchArm.servo_counters`):
the loop may simply be late once, and the next fresh command applies again.

Errors (OpenHaptics 3.x, HD/hdDevice.h included by HD/hd.h): ``hdGetError``
returns the most recent error first; the tick pops them all and the worst acts
(fatal over force errors over the rest). Any error latches a fault and brings
zero torque to the motors: an error raised by a read is seen before the torque
is set, so the same frame carries zero; an error raised by ``hdEndFrame`` comes
after the torque was sent, and the library refuses a second frame in the same
tick (HD_ILLEGAL_BEGIN), so the next tick's frame carries zero, and after a
fatal one the servo thread also disables force output at once (the device may
take no further frame) and returns DONE after that zero tick.

Threads. Command and state cross threads through seqlocks in the shim's shared
context (no lock the callback could wait on); ``read``/``write`` are for one
control thread, each a ctypes call that releases the GIL.

Units: SI at the interface, mN m only at the HD boundary
(``HD_CURRENT_JOINT_TORQUE``). Joint angles are HD's own: joint 3 is the
absolute lower-arm angle, which is reflexd's convention, so they pass
unchanged. ``stamp_ns`` is CLOCK_MONOTONIC (``time.monotonic_ns()``'s clock)
taken in the servo tick (the device is the producer of this sample time; the
timeline of a real-time control loop's clock: ``time_base`` is MONOTONIC).
``p_board_tool_m`` is ``TouchModel.fk`` of the read angles.

Joint velocity (computed in the tick, every tick): a backward difference of
the joint angles over the device's own tick interval,
``1 / HD_INSTANTANEOUS_UPDATE_RATE`` (measured by the servo loop; that the
Touch reports it per tick is unverified), falling back to the stamp difference
rounded to whole periods when the device reports no plausible rate; then a
first-order low-pass of cut-off ``velocity_filter_hz`` (None = raw), which
restarts after a gap of more than 20 periods. HD's Cartesian velocity would
need J⁻¹, singular at the workspace boundary, so it is not used.

Limits: torque limits are the Touch's {0.2, 0.35, 0.2} N m
(:data:`~reflexd.drivers.touch.inertia.TOUCH_LIMITS`, the vendor example's
clamps, which go with its 3.3 N nominal force) scaled by
``min(1, HD_NOMINAL_MAX_FORCE / 3.3 N)``: a device reporting less force gets
proportionally less torque, never more than TOUCH_LIMITS. Before ``open`` the
limits are TOUCH_LIMITS. The command check of :meth:`~Arm.write` is the ONLY
limit on joint torques: ``HD_MAX_FORCE_CLAMPING`` clamps Cartesian forces, and
the library forwards joint torques unclamped (5000 mN m, no error) whatever it
says. It is enabled anyway, for any Cartesian force the device might be given.

Faults: :meth:`~Arm.read` raises a latched fault once (an
:class:`~reflexd.drivers.touch.openhaptics.HDError` with the HD code and string, or
:class:`ServoCallbackError` for the shim itself); until then the torque is zero
and every command is stored as zero, and a command written before the fault is
never applied after it. After a fatal one the servo has stopped: the state goes
stale and :meth:`TouchArm.servo_clock` raises DeviceTimeout; close and open
again to recover.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import replace

import numpy as np

from reflexd.checks import config_or_default
from reflexd.drivers.arm import ArmLimits
from reflexd.drivers.errors import DeviceError, DeviceTimeout, NotOpen
from reflexd.drivers.touch import openhaptics as hd
from reflexd.drivers.touch.config import TouchConfig
from reflexd.drivers.touch.model_arm import TouchModelArm
from reflexd.drivers.touch.servo import FAULT_HD, ServoCounters, ServoFault, ServoShim
from reflexd.drivers.types import ArmState, TimeBase

__all__ = ["TouchArm", "TouchServoClock", "ServoCallbackError", "TOUCH_NOMINAL_MAX_FORCE_N",
           "torque_limits_nm"]

_log = logging.getLogger(__name__)

#: The Touch's nominal max force, N, which TOUCH_LIMITS' torques go with.
TOUCH_NOMINAL_MAX_FORCE_N = 3.3
_MNM_PER_NM = 1000.0
_NO_COUNTERS = ServoCounters(0, 0, 0, 0, 0, 0, 0, 0)


class ServoCallbackError(DeviceError):
    """The servo shim itself refused to run a tick (its set-up was incomplete); the servo stopped."""


def torque_limits_nm(base_nm: np.ndarray, nominal_max_force_n: float) -> np.ndarray:
    """Torque limits (3,), N m: ``base_nm * min(1, F / 3.3 N)`` (module docstring).

    A force that is not finite and > 0 (a device that does not report it)
    leaves ``base_nm`` unchanged.
    """
    base = np.asarray(base_nm, dtype=float)
    if not (math.isfinite(nominal_max_force_n) and nominal_max_force_n > 0):
        return base.copy()
    return base * min(1.0, nominal_max_force_n / TOUCH_NOMINAL_MAX_FORCE_N)


class TouchServoClock:
    """The servo callback as a clock: ``now_ns`` is CLOCK_MONOTONIC, ns; ``sleep_until_ns``
    blocks until a servo tick stamped at or after the deadline has happened.

    ``sleep_until_ns`` returns at once if the latest tick already qualifies or
    a fault is waiting for :meth:`~Arm.read` to raise it; raises DeviceTimeout
    when no tick has come for ``stall_timeout_s`` (counted from the last tick,
    or from the call if it came later) and NotOpen when the arm is not open.
    It waits in C (a futex the servo tick wakes), the GIL released.
    Call from the control thread.
    """

    def __init__(self, arm: TouchArm) -> None:
        self._arm = arm

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        arm = self._arm
        limit_ns = arm._stall_ns
        start_ns = time.monotonic_ns()
        while True:
            shim = arm._shim
            if not arm.is_open or shim is None or not arm._running:
                raise NotOpen(arm.name, "servo clock used before open() or after close()")
            seq = shim.tick_seq()  # before the state: a tick after this wakes the wait below
            raw = shim.read_state()
            last_ns = 0 if raw is None else raw.stamp_ns
            if last_ns >= deadline_ns or shim.fault_pending():
                return  # a pending fault: the caller's next read() raises it
            # Silence counts from the last tick, or from this call if it came later.
            since_ns = time.monotonic_ns() - max(last_ns, start_ns)
            if since_ns > limit_ns:
                why = " (the servo stopped after a fault)" if shim.done() else ""
                raise DeviceTimeout(arm.name, f"no servo tick for {since_ns / 1e6:.1f} ms, limit "
                                              f"{limit_ns / 1e6:.1f} ms{why}")
            shim.wait(seq, limit_ns - since_ns + 100_000)


class TouchArm(TouchModelArm):
    """The Touch behind the Arm interface (module docstring).

    Args:
        config: default :class:`TouchConfig()`.

    Raises from ``open``: HDLibraryError (library missing), DeviceNotFound /
    HDInitError, PermissionDenied (tty), CalibrationRequired, HDError,
    DeviceTimeout (no first tick within ``open_timeout_s``), ImportError (the
    servo extension was not built: install the package with pip).
    """

    backend = "touch"
    #: the servo thread samples and stamps on CLOCK_MONOTONIC at every tick
    time_base = TimeBase.MONOTONIC
    #: a command written between two servo ticks is applied at the next one,
    #: whose frame has already latched the state: its effect shows one tick later
    command_delay_ticks = 1

    def __init__(self, config: TouchConfig | None = None) -> None:
        cfg = config_or_default(config, TouchConfig, "TouchArm")
        super().__init__(cfg.board_placement, cfg.gripper, cfg.rate_hz)
        self.config = cfg
        self._limits = self._model.limits
        self._stall_ns = int(cfg.stall_timeout_s * 1e9)
        self._write_lock = threading.Lock()
        # One servo context for the arm's life: it is reset at each open and freed
        # only when no callback can run on it any more.
        self._shim: ServoShim | None = None
        self._shim_in_use = False
        self._reset_runtime()

    def _reset_runtime(self) -> None:
        self._lib: hd.HDLibrary | None = None
        self._handle: int | None = None
        self._scheduler_started = False
        self._servo_handle: int | None = None
        self._callback: object | None = None  # the CFUNCTYPE object, referenced while scheduled
        self._running = False
        self._cached: tuple[int, ArmState | None] = (0, None)

    def __del__(self) -> None:
        shim = getattr(self, "_shim", None)
        if shim is not None and not self._shim_in_use:
            shim.free()

    # -- Arm properties --------------------------------------------------------------
    @property
    def limits(self) -> ArmLimits:
        """The limits (TOUCH_LIMITS before open, then as read from the device)."""
        return self._limits

    def servo_clock(self) -> TouchServoClock:
        """A clock paced by this arm's servo ticks (:class:`TouchServoClock`, a
        :class:`~reflexd.drivers.arm.ServoClock`)."""
        return TouchServoClock(self)

    def servo_counters(self) -> ServoCounters:
        """What the servo tick has counted since the last open (expired ticks among
        them, :class:`~reflexd.drivers.touch.servo.ServoCounters`); zeros before
        the first open, the last run's after close. No I/O; any thread."""
        return _NO_COUNTERS if self._shim is None else self._shim.counters()

    # -- lifecycle -----------------------------------------------------------------
    def _open(self) -> None:
        cfg = self.config
        self._reset_runtime()
        self._period_s = 1.0 / cfg.rate_hz
        lib = hd.load_library(cfg.library, self.name)
        if self._shim is None:
            self._shim = ServoShim()
        name = cfg.device_name.encode() if cfg.device_name is not None else None
        handle = lib.hdInitDevice(name)
        errors = lib.pop_errors()
        if handle == hd.HD_INVALID_HANDLE or errors:
            info = hd.worst_error(errors) if errors else hd.HDErrorInfo(hd.HD_DEVICE_FAULT, 0, 0)
            err = hd.hd_error(self.name, info, lib.error_string(info.errorCode), "hdInitDevice")
            if handle != hd.HD_INVALID_HANDLE:
                lib.hdDisableDevice(handle)
            raise hd.init_failure(self.name, err, cfg.tty_glob) from err
        self._lib, self._handle = lib, handle
        try:
            self._start(lib, handle)
        except BaseException:
            self._shutdown()
            raise

    def _start(self, lib: hd.HDLibrary, handle: int) -> None:
        cfg = self.config
        lib.hdMakeCurrentDevice(handle)
        model, serial = lib.get_string(hd.HD_DEVICE_MODEL_TYPE), lib.get_string(hd.HD_DEVICE_SERIAL_NUMBER)
        (force_n,) = lib.get_doubles(hd.HD_NOMINAL_MAX_FORCE, 1)
        (cont_n,) = lib.get_doubles(hd.HD_NOMINAL_MAX_CONTINUOUS_FORCE, 1)
        lib.raise_pending("reading the device's parameters")
        tau = torque_limits_nm(self._model.limits.tau_max_nm, force_n)
        if not (math.isfinite(force_n) and force_n > 0):
            _log.warning("%s: device reports nominal max force %r N; keeping %s N m",
                         self.name, force_n, tau.tolist())
        self._limits = replace(self._model.limits, tau_max_nm=tau)
        _log.info("%s: %s serial %s, nominal max force %.3g N (continuous %.3g N), torque limits %s N m",
                  self.name, model, serial, force_n, cont_n, np.round(tau, 4).tolist())
        lib.hdEnable(hd.HD_FORCE_OUTPUT)
        # Clamps Cartesian forces only; joint torques are limited by write()'s check alone.
        lib.hdEnable(hd.HD_MAX_FORCE_CLAMPING)
        lib.raise_pending("enabling force output")
        lib.hdSetSchedulerRate(int(round(cfg.rate_hz)))
        lib.raise_pending(f"hdSetSchedulerRate({cfg.rate_hz:g})")
        rate = lib.get_int(hd.HD_UPDATE_RATE)
        if rate > 0 and rate != int(round(cfg.rate_hz)):
            _log.warning("%s: asked for %g Hz, the device runs at %d Hz", self.name, cfg.rate_hz, rate)
            self._period_s = 1.0 / rate
        lib.hdStartScheduler()
        self._scheduler_started = True
        lib.raise_pending("hdStartScheduler")
        self._calibrate(lib, handle)
        self._schedule(lib, handle)

    def _schedule(self, lib: hd.HDLibrary, handle: int) -> None:
        """Set the shim up, schedule its callback and wait for the first tick."""
        cfg, shim = self.config, self._shim
        assert shim is not None
        shim.setup(lib, handle, cfg.command_timeout_ns, self._period_s, cfg.velocity_filter_hz)
        self._callback = hd.HDCallback(shim.callback_address)
        self._shim_in_use = True
        sh = lib.hdScheduleAsynchronous(self._callback, shim.context, hd.HD_MAX_SCHEDULER_PRIORITY)
        lib.raise_pending("hdScheduleAsynchronous")
        if sh == hd.HD_INVALID_HANDLE:
            raise DeviceError(self.name, "hdScheduleAsynchronous returned an invalid handle")
        self._servo_handle = sh
        self._running = True
        deadline = time.monotonic_ns() + int(cfg.open_timeout_s * 1e9)
        while shim.read_state() is None and not shim.fault_pending():
            seq = shim.tick_seq()
            left = deadline - time.monotonic_ns()
            if left <= 0:
                raise DeviceTimeout(self.name, f"no servo tick within {cfg.open_timeout_s:g} s of starting")
            if shim.read_state() is None and not shim.fault_pending():
                shim.wait(seq, left)
        fault = shim.take_fault()
        if fault is not None:
            raise self._fault_error(fault)

    def _calibrate(self, lib: hd.HDLibrary, handle: int) -> None:
        def check() -> int:
            lib.hdBeginFrame(handle)
            status = lib.hdCheckCalibration()
            lib.hdEndFrame(handle)
            return int(status)

        status = lib.run_synchronous(check)
        if status == hd.HD_CALIBRATION_NEEDS_UPDATE:
            styles = lib.get_int(hd.HD_CALIBRATION_STYLE)
            style = next((s for s in (hd.HD_CALIBRATION_AUTO, hd.HD_CALIBRATION_INKWELL,
                                      hd.HD_CALIBRATION_ENCODER_RESET) if styles & s), 0)
            if style:
                _log.info("%s: updating the calibration (style 0x%x)", self.name, style)
                lib.run_synchronous(lambda: lib.hdUpdateCalibration(style))
                status = lib.run_synchronous(check)
        lib.raise_pending("checking the calibration")
        if status == hd.HD_CALIBRATION_OK:
            return
        styles = lib.get_int(hd.HD_CALIBRATION_STYLE)
        if styles & hd.HD_CALIBRATION_INKWELL:
            how = "put the stylus in the inkwell, then open again"
        elif styles & hd.HD_CALIBRATION_ENCODER_RESET:
            how = "hold the arm in its reset position, then open again"
        else:
            how = "calibrate it with the vendor's Touch setup tool"
        msg = f"the device needs calibration (status 0x{status:04x}): {how}"
        if self.config.require_calibration:
            raise hd.CalibrationRequired(self.name, msg, status)
        _log.warning("%s: %s; going on uncalibrated (touch.require_calibration = false)", self.name, msg)

    def _close(self) -> None:
        shim = self._shim
        fault = shim.take_fault() if shim is not None and self._running else None
        if fault is not None:
            _log.warning("%s: closing with an unreported fault: %s", self.name, self._fault_error(fault))
        self._shutdown()

    def _shutdown(self) -> None:
        """Zero torque and stop the callback, unschedule it if it did not finish, stop
        the scheduler, disable; each step runs even if one fails."""
        lib, handle, shim = self._lib, self._handle, self._shim
        if lib is None:
            return
        if shim is not None and self._running:
            with self._write_lock:
                shim.command(0.0, 0.0, 0.0)
            shim.stop()
        steps = []
        if self._servo_handle is not None and not self._wait_done(self.config.stall_timeout_s * 2):
            steps.append(("hdUnschedule", lambda: lib.hdUnschedule(self._servo_handle)))
        if self._scheduler_started:
            steps.append(("hdStopScheduler", lib.hdStopScheduler))
        if handle is not None:
            steps += [("hdDisable(HD_FORCE_OUTPUT)", lambda: lib.hdDisable(hd.HD_FORCE_OUTPUT)),
                      ("hdDisableDevice", lambda: lib.hdDisableDevice(handle))]
        stopped = True
        for what, step in steps:
            try:
                step()
            except Exception:  # a failing step must not keep the others from running
                _log.exception("%s: %s failed while closing", self.name, what)
                stopped = stopped and what != "hdStopScheduler"
        for info in lib.pop_errors():
            _log.debug("%s: HD error 0x%04x while closing: %s", self.name, info.errorCode,
                       lib.error_string(info.errorCode))
        if shim is not None and self._running:
            c = shim.counters()
            if c.expired_ticks or c.torn_commands or c.dropped_faults:
                _log.info("%s: servo counters: %d ticks, %d with an expired command (%d expiries), "
                          "%d torn command reads, %d further faults", self.name, c.ticks, c.expired_ticks,
                          c.expiries, c.torn_commands, c.dropped_faults)
            shim.wake()
        # The callback can run no more once the scheduler has stopped (or was never started).
        self._shim_in_use = self._shim_in_use and not (stopped or not self._scheduler_started)
        self._lib = self._handle = self._servo_handle = self._callback = None
        self._scheduler_started = False
        self._running = False

    def _wait_done(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the callback to return DONE; whether it did."""
        shim = self._shim
        if shim is None:
            return True
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        while not shim.done():
            seq = shim.tick_seq()
            left = deadline - time.monotonic_ns()
            if left <= 0:
                return False
            if not shim.done():
                shim.wait(seq, left)
        return True

    def _fault_error(self, fault: ServoFault) -> DeviceError:
        """The exception for a fault the shim latched."""
        if fault.kind == FAULT_HD:
            lib = self._lib
            hd_string = lib.error_string(fault.code) if lib is not None else ""
            info = hd.HDErrorInfo(fault.code, fault.internal_code, self._handle or 0)
            return hd.hd_error(self.name, info, hd_string, "the servo tick")
        return ServoCallbackError(self.name, f"the servo shim stopped (internal code {fault.code}: "
                                             "its set-up was incomplete)")

    # -- read / write (control thread) ---------------------------------------------------
    def _read(self) -> ArmState:
        shim = self._shim
        assert shim is not None
        fault = shim.take_fault()
        if fault is not None:
            raise self._fault_error(fault)
        raw = shim.read_state()
        assert raw is not None  # open() waited for the first tick
        tick, cached = self._cached
        if raw.tick == tick and cached is not None:
            return cached
        q = np.array(raw.q)
        state = ArmState(stamp_ns=int(raw.stamp_ns), q_rad=q, qd_rad_s=np.array(raw.qd),
                         gimbal_rad=np.array(raw.gimbal), buttons=int(raw.buttons),
                         p_board_tool_m=self._model.fk(q))
        self._cached = (int(raw.tick), state)
        return state

    def _write(self, tau_nm: np.ndarray) -> None:
        t1, t2, t3 = tau_nm.tolist()
        shim = self._shim
        assert shim is not None
        with self._write_lock:
            # While a fault waits to be read, the shim stores zero.
            shim.command(t1 * _MNM_PER_NM, t2 * _MNM_PER_NM, t3 * _MNM_PER_NM)
