"""The 3D Systems Touch through OpenHaptics HD: :class:`TouchArm` (backend ``"touch"``).

Lifecycle: ``TouchArm(config)`` does no I/O. :meth:`~Arm.open` loads libHD
(:mod:`~reflexd.drivers.touch.openhaptics`), initialises the device, enables force
output and the device's max-force clamping, reads its nominal limits, sets the
scheduler rate, starts the scheduler, checks the calibration (through
synchronous scheduler calls, so the device is queried from its servo thread),
schedules ONE asynchronous servo callback at ``HD_MAX_SCHEDULER_PRIORITY`` and
waits for its first tick. :meth:`~Arm.close` commands zero torque (a last
zero-torque frame), unschedules, stops the scheduler, disables force output
and the device; it is safe twice and after a fatal error.

Threads. The servo callback runs in the HD scheduler thread at ``rate_hz``:
begin frame, read joint angles, gimbal angles and buttons, set the joint
torque of the latest command, end frame, check ``hdGetError``. It catches
everything (nothing may propagate into C), zeroes the torque on any error,
records the fault and returns an explicit code: CONTINUE, or DONE after a
fatal error (communication, device fault) or an exception in our own code.
State and command cross threads through latest-value slots: immutable
tuples replaced whole under one lock held for a few assignments (the callback
reads the command with one reference load); ``read``/``write`` are for one
control thread.

Units: SI at the interface, mN m only at the HD boundary
(``HD_CURRENT_JOINT_TORQUE``). Joint angles are HD's own: joint 3 is the
absolute lower-arm angle, which is reflexd's convention, so they pass
unchanged. ``stamp_ns`` is ``time.monotonic_ns()`` taken in the servo tick
(the device is the producer of this sample time; the timeline of a
real-time control loop's clock: ``time_base`` is MONOTONIC). ``p_board_tool_m`` is ``TouchModel.fk`` of the
read angles.

Joint velocity: a backward difference of the joint angles over the device's
own tick interval, ``1 / HD_INSTANTANEOUS_UPDATE_RATE`` (measured by the servo
loop, so independent of when the callback got the GIL; that the Touch reports
it per tick is unverified), falling back to the stamp difference rounded to
whole periods when the device reports no plausible rate; then a first-order
low-pass of cut-off ``velocity_filter_hz`` (None = raw), which restarts after a
gap of more than 20 periods. HD's Cartesian velocity would need J⁻¹, singular
at the workspace boundary, so it is not used.

Limits: torque limits are the Touch's {0.2, 0.35, 0.2} N m
(:data:`~reflexd.drivers.touch.inertia.TOUCH_LIMITS`, the vendor example's
clamps, which go with its 3.3 N nominal force) scaled by
``min(1, HD_NOMINAL_MAX_FORCE / 3.3 N)``: a device reporting less force gets
proportionally less torque, never more than TOUCH_LIMITS. Before ``open`` the
limits are TOUCH_LIMITS. The device clamp (``HD_MAX_FORCE_CLAMPING``) stays
on as a second line behind the command check, as an amplifier saturates.

Faults: :meth:`~Arm.read` raises a recorded fault once (an
:class:`~reflexd.drivers.touch.openhaptics.HDError` with the HD code and string, or
:class:`ServoCallbackError`); until then every command is replaced by zero.
After a fatal one the servo has stopped: the state goes stale and
:meth:`TouchArm.servo_clock` raises DeviceTimeout; close and open again to
recover.
"""

from __future__ import annotations

import ctypes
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
from reflexd.drivers.types import ArmState, TimeBase

__all__ = ["TouchArm", "TouchServoClock", "ServoCallbackError", "TOUCH_NOMINAL_MAX_FORCE_N",
           "torque_limits_nm"]

_log = logging.getLogger(__name__)

#: The Touch's nominal max force, N, which TOUCH_LIMITS' torques go with.
TOUCH_NOMINAL_MAX_FORCE_N = 3.3
_MNM_PER_NM = 1000.0
_ZERO_MNM = (0.0, 0.0, 0.0)
#: A gap longer than this many periods restarts the velocity filter.
_VELOCITY_RESET_TICKS = 20


class ServoCallbackError(DeviceError):
    """Our own code failed inside the servo callback (chained to the exception); the servo stopped."""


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
        with arm._cond:
            while True:
                if not arm.is_open or arm._latest is None:
                    raise NotOpen(arm.name, "servo clock used before open() or after close()")
                last_ns = arm._latest[0]
                if last_ns >= deadline_ns or arm._fault is not None:
                    return  # a pending fault: the caller's next read() raises it
                # Silence counts from the last tick, or from this call if it came later.
                since_ns = time.monotonic_ns() - max(last_ns, start_ns)
                if since_ns > limit_ns:
                    why = " (the servo stopped after a fault)" if arm._servo_done.is_set() else ""
                    raise DeviceTimeout(arm.name, f"no servo tick for {since_ns / 1e6:.1f} ms, limit "
                                                  f"{limit_ns / 1e6:.1f} ms{why}")
                arm._cond.wait((limit_ns - since_ns) / 1e9 + 1e-4)


class TouchArm(TouchModelArm):
    """The Touch behind the Arm interface (module docstring).

    Args:
        config: default :class:`TouchConfig()`.

    Raises from ``open``: HDLibraryError (library missing), DeviceNotFound /
    HDInitError, PermissionDenied (tty), CalibrationRequired, HDError,
    DeviceTimeout (no first tick within ``open_timeout_s``).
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
        self._cond = threading.Condition(threading.Lock())
        self._servo_done = threading.Event()
        # Buffers of the servo callback, allocated once.
        self._q_buf = (ctypes.c_double * 3)()
        self._g_buf = (ctypes.c_double * 3)()
        self._tau_buf = (ctypes.c_double * 3)()
        self._b_buf = ctypes.c_int(0)
        self._rate_buf = (ctypes.c_double * 1)()
        self._reset_runtime()

    def _reset_runtime(self) -> None:
        self._lib: hd.HDLibrary | None = None
        self._handle: int | None = None
        self._scheduler_started = False
        self._servo_handle: int | None = None
        self._callback: object | None = None  # the CFUNCTYPE object, referenced while scheduled
        self._latest: tuple | None = None      # (stamp_ns, q, qd, gimbal, buttons)
        self._cmd_mnm = _ZERO_MNM
        self._fault: DeviceError | None = None
        self._stopping = False
        self._prev: tuple[int, float, float, float] | None = None
        self._qd = (0.0, 0.0, 0.0)
        self._cached: tuple[tuple | None, ArmState | None] = (None, None)
        self._servo_done.clear()

    # -- Arm properties --------------------------------------------------------------
    @property
    def limits(self) -> ArmLimits:
        """The limits (TOUCH_LIMITS before open, then as read from the device)."""
        return self._limits

    def servo_clock(self) -> TouchServoClock:
        """A clock paced by this arm's servo ticks (:class:`TouchServoClock`, a
        :class:`~reflexd.drivers.arm.ServoClock`)."""
        return TouchServoClock(self)

    # -- lifecycle -----------------------------------------------------------------
    def _open(self) -> None:
        cfg = self.config
        self._reset_runtime()
        self._period_s = 1.0 / cfg.rate_hz
        lib = hd.load_library(cfg.library, self.name)
        name = cfg.device_name.encode() if cfg.device_name is not None else None
        handle = lib.hdInitDevice(name)
        errors = lib.pop_errors()
        if handle == hd.HD_INVALID_HANDLE or errors:
            info = errors[0] if errors else hd.HDErrorInfo(hd.HD_DEVICE_FAULT, 0, 0)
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
        self._callback = hd.HDCallback(self._servo)
        sh = lib.hdScheduleAsynchronous(self._callback, None, hd.HD_MAX_SCHEDULER_PRIORITY)
        lib.raise_pending("hdScheduleAsynchronous")
        if sh == hd.HD_INVALID_HANDLE:
            raise DeviceError(self.name, "hdScheduleAsynchronous returned an invalid handle")
        self._servo_handle = sh
        with self._cond:
            if not self._cond.wait_for(lambda: self._latest is not None or self._fault is not None,
                                       cfg.open_timeout_s):
                raise DeviceTimeout(self.name, f"no servo tick within {cfg.open_timeout_s:g} s of starting")
            fault, self._fault = self._fault, None
        if fault is not None:
            raise fault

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
        _log.warning("%s: %s; going on uncalibrated (require_calibration=False)", self.name, msg)

    def _close(self) -> None:
        with self._cond:
            fault = self._fault
        if fault is not None:
            _log.warning("%s: closing with an unreported fault: %s", self.name, fault)
        self._shutdown()

    def _shutdown(self) -> None:
        """Zero torque, unschedule, stop the scheduler, disable; each step runs even if one fails."""
        lib, handle = self._lib, self._handle
        if lib is None:
            return
        with self._cond:
            self._cmd_mnm = _ZERO_MNM
            self._stopping = True
        steps = []
        if self._servo_handle is not None and not self._servo_done.wait(self.config.stall_timeout_s * 2):
            steps.append(("hdUnschedule", lambda: lib.hdUnschedule(self._servo_handle)))
        if self._scheduler_started:
            steps.append(("hdStopScheduler", lib.hdStopScheduler))
        if handle is not None:
            steps += [("hdDisable(HD_FORCE_OUTPUT)", lambda: lib.hdDisable(hd.HD_FORCE_OUTPUT)),
                      ("hdDisableDevice", lambda: lib.hdDisableDevice(handle))]
        for what, step in steps:
            try:
                step()
            except Exception:  # a failing step must not keep the others from running
                _log.exception("%s: %s failed while closing", self.name, what)
        for info in lib.pop_errors():
            _log.debug("%s: HD error 0x%04x while closing: %s", self.name, info.errorCode,
                       lib.error_string(info.errorCode))
        with self._cond:
            self._lib = self._handle = self._servo_handle = self._callback = None
            self._scheduler_started = False
            self._cond.notify_all()

    # -- read / write (control thread) ---------------------------------------------------
    def _read(self) -> ArmState:
        with self._cond:
            fault, self._fault = self._fault, None
            raw = self._latest
        if fault is not None:
            raise fault
        cached_raw, cached = self._cached
        if raw is cached_raw and cached is not None:
            return cached
        assert raw is not None
        stamp, q, qd, g, buttons = raw
        qa = np.array(q)
        state = ArmState(stamp_ns=stamp, q_rad=qa, qd_rad_s=np.array(qd), gimbal_rad=np.array(g),
                         buttons=buttons, p_board_tool_m=self._model.fk(qa))
        self._cached = (raw, state)
        return state

    def _write(self, tau_nm: np.ndarray) -> None:
        t1, t2, t3 = tau_nm.tolist()
        cmd = (t1 * _MNM_PER_NM, t2 * _MNM_PER_NM, t3 * _MNM_PER_NM)
        with self._cond:
            # Until the loop has seen a fault, the device gets zero torque.
            self._cmd_mnm = cmd if self._fault is None else _ZERO_MNM

    # -- the servo callback (scheduler thread) ---------------------------------------------
    def _servo(self, _user: object) -> int:
        """The servo callback: never raises, returns CONTINUE or DONE."""
        try:
            return self._tick()
        except BaseException as e:  # noqa: BLE001 - nothing may propagate into C
            try:
                self._zero_frame()
            except BaseException:  # noqa: BLE001 - close() disables force output anyway
                pass
            try:
                err = ServoCallbackError(self.name, f"servo callback failed: {type(e).__name__}: {e}")
                err.__cause__ = e
                self._record(err, fatal=True)
            except BaseException:  # noqa: BLE001 - still nothing into C
                self._servo_done.set()
            return hd.HD_CALLBACK_DONE

    def _tick(self) -> int:
        lib, h = self._lib, self._handle
        if lib is None or self._stopping:
            self._zero_frame()
            self._servo_done.set()
            return hd.HD_CALLBACK_DONE
        q, g, b, tau, r = self._q_buf, self._g_buf, self._b_buf, self._tau_buf, self._rate_buf
        lib.hdBeginFrame(h)
        lib.hdGetDoublev(hd.HD_CURRENT_JOINT_ANGLES, q)
        lib.hdGetDoublev(hd.HD_CURRENT_GIMBAL_ANGLES, g)
        lib.hdGetIntegerv(hd.HD_CURRENT_BUTTONS, b)
        lib.hdGetDoublev(hd.HD_INSTANTANEOUS_UPDATE_RATE, r)
        stamp = time.monotonic_ns()
        tau[0], tau[1], tau[2] = self._cmd_mnm
        lib.hdSetDoublev(hd.HD_CURRENT_JOINT_TORQUE, tau)
        lib.hdEndFrame(h)
        info = lib.hdGetError()
        self._publish(stamp, q[0], q[1], q[2], (g[0], g[1], g[2]), b.value, r[0])
        if info.errorCode == hd.HD_SUCCESS:
            return hd.HD_CALLBACK_CONTINUE
        # Any error: a zero-torque frame now, then the fault (so whoever sees
        # the fault also sees zero torque applied) with the command zeroed.
        err = hd.hd_error(self.name, info, lib.error_string(info.errorCode), "the servo tick")
        self._zero_frame()
        lib.pop_errors()
        self._record(err, fatal=err.fatal)
        return hd.HD_CALLBACK_DONE if err.fatal else hd.HD_CALLBACK_CONTINUE

    def _publish(self, stamp: int, q1: float, q2: float, q3: float, g: tuple, buttons: int,
                 rate_hz: float) -> None:
        prev = self._prev
        if prev is None:
            qd = (0.0, 0.0, 0.0)
        else:
            period = self._period_s
            dt = 1.0 / rate_hz if rate_hz > 0.0 else 0.0  # NaN and 0 fail the test
            if not (0.25 * period <= dt < math.inf):
                dt = max(1, round((stamp - prev[0]) * 1e-9 / period)) * period
            raw = ((q1 - prev[1]) / dt, (q2 - prev[2]) / dt, (q3 - prev[3]) / dt)
            f = self.config.velocity_filter_hz
            a = (1.0 if f is None or dt > _VELOCITY_RESET_TICKS * period
                 else 1.0 - math.exp(-2.0 * math.pi * f * dt))
            w = self._qd
            qd = (w[0] + a * (raw[0] - w[0]), w[1] + a * (raw[1] - w[1]), w[2] + a * (raw[2] - w[2]))
        self._prev = (stamp, q1, q2, q3)
        self._qd = qd
        with self._cond:
            self._latest = (stamp, (q1, q2, q3), qd, g, buttons)
            self._cond.notify_all()

    def _record(self, err: DeviceError, fatal: bool) -> None:
        with self._cond:
            self._cmd_mnm = _ZERO_MNM
            if self._fault is None:
                self._fault = err
            else:
                _log.warning("%s: a further fault before the first was read: %s", self.name, err)
            self._cond.notify_all()
        if fatal:
            self._servo_done.set()

    def _zero_frame(self) -> None:
        """One frame with zero torque (from the scheduler thread)."""
        lib, h = self._lib, self._handle
        if lib is None or h is None:
            return
        self._tau_buf[0] = self._tau_buf[1] = self._tau_buf[2] = 0.0
        lib.hdBeginFrame(h)
        lib.hdSetDoublev(hd.HD_CURRENT_JOINT_TORQUE, self._tau_buf)
        lib.hdEndFrame(h)
