"""The joint-actuator interface: one motor driven by a position/velocity/torque command.

The actuator runs the law ``tau = kp (p_des - p) + kd (v_des - v) + t_ff``
itself, so one :meth:`JointActuator.command` gives a position servo
(``kp > 0``), a damper (``kp = 0, kd > 0``) or pure torque (``kp = kd = 0``).

Lifecycle::

    construct (no I/O) -> open()      connects; the motor is not powered
                       -> enable()    the motor enters its control mode (blocks
                                      until it confirms; DeviceTimeout if not)
                       -> command(...) / state() / is_stale(...) at the control rate
                       -> disable()   zero command first, then out of the mode
                       -> close()     disables if still enabled, disconnects;
                                      safe to call twice, also on ``with`` exit

``command`` checks every value at the boundary: a non-number, a non-finite
value, a negative gain or a value outside :attr:`JointActuator.limits` is
refused: the backend commands zero torque (when enabled), then
:class:`~reflexd.drivers.errors.CommandRejected` is raised. A command before
``enable()`` is refused too (nothing is sent).

Units: rad, rad/s, kp N m/rad, kd N m s/rad, N m, °C; times are integer
nanoseconds of the backend's clock (CLOCK_MONOTONIC unless one is given).

Threads: call the lifecycle and command methods from one thread;
``state()`` and ``is_stale()`` read a latest-value slot and may be called
from any thread.
"""

from __future__ import annotations

import logging
import math
from abc import abstractmethod
from dataclasses import dataclass, fields
from typing import NamedTuple

from reflexd.drivers.device import Device
from reflexd.drivers.errors import CommandRejected, DeviceError, DeviceTimeout

__all__ = ["ActuatorLimits", "ActuatorState", "JointCommand", "JointActuator", "check_command"]

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ActuatorLimits:
    """What :meth:`JointActuator.command` accepts (inclusive bounds).

    Attributes:
        p_min_rad, p_max_rad: target position, rad.
        v_min_rad_s, v_max_rad_s: target velocity, rad/s.
        t_min_nm, t_max_nm: feed-forward torque, N m.
        kp_max: largest position gain, N m/rad; kp_min (>= 0) the smallest.
        kd_max: largest velocity gain, N m s/rad; kd_min (>= 0) the smallest.

    Raises ValueError naming the field for a non-finite value, a negative
    gain bound or a low end above its high end.
    """

    p_min_rad: float
    p_max_rad: float
    v_min_rad_s: float
    v_max_rad_s: float
    t_min_nm: float
    t_max_nm: float
    kp_max: float
    kd_max: float
    kp_min: float = 0.0
    kd_min: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"ActuatorLimits.{f.name} must be a finite number, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        if self.kp_min < 0 or self.kd_min < 0:
            raise ValueError("ActuatorLimits.kp_min and kd_min must be >= 0")
        for lo, hi in (("p_min_rad", "p_max_rad"), ("v_min_rad_s", "v_max_rad_s"),
                       ("t_min_nm", "t_max_nm"), ("kp_min", "kp_max"), ("kd_min", "kd_max")):
            if getattr(self, lo) > getattr(self, hi):
                raise ValueError(f"ActuatorLimits.{lo} must not be above ActuatorLimits.{hi}")


class JointCommand(NamedTuple):
    """One command: target position rad, target velocity rad/s, gains, feed-forward N m."""

    p_rad: float
    v_rad_s: float
    kp: float
    kd: float
    t_nm: float


@dataclass(frozen=True)
class ActuatorState:
    """The latest state the actuator reported.

    Attributes:
        stamp_ns: host arrival time of the reply carrying it, ns (backend clock).
        p_rad: position, rad. v_rad_s: velocity, rad/s. t_nm: torque, N m.
        temperature_c: temperature, °C, or None when the device does not report it.
        error_code: the device's error code (0 = none), or None when not reported.
    """

    stamp_ns: int
    p_rad: float
    v_rad_s: float
    t_nm: float
    temperature_c: float | None = None
    error_code: int | None = None


def check_command(device: str, command: JointCommand, limits: ActuatorLimits) -> JointCommand:
    """The boundary check of :meth:`JointActuator.command`.

    Returns the command with every value a float; raises CommandRejected
    naming the first field that is not a number, not finite, a negative
    gain or outside ``limits``.
    """
    values = []
    for name, x in zip(JointCommand._fields, command, strict=True):
        try:
            value = float(x)
        except (TypeError, ValueError):
            raise CommandRejected(device, f"{name} is not a number", command) from None
        if not math.isfinite(value):
            raise CommandRejected(device, f"non-finite {name}", command)
        values.append(value)
    cmd = JointCommand(*values)
    if cmd.kp < 0 or cmd.kd < 0:
        raise CommandRejected(device, "negative gain (kp and kd must be >= 0)", cmd)
    bounds = (("p_rad", limits.p_min_rad, limits.p_max_rad, "rad"),
              ("v_rad_s", limits.v_min_rad_s, limits.v_max_rad_s, "rad/s"),
              ("kp", limits.kp_min, limits.kp_max, "N m/rad"),
              ("kd", limits.kd_min, limits.kd_max, "N m s/rad"),
              ("t_nm", limits.t_min_nm, limits.t_max_nm, "N m"))
    for name, lo, hi, unit in bounds:
        value = getattr(cmd, name)
        if value < lo:
            raise CommandRejected(device, f"{name} {value:.6g} below the limit {lo:.6g} {unit}", cmd)
        if value > hi:
            raise CommandRejected(device, f"{name} {value:.6g} above the limit {hi:.6g} {unit}", cmd)
    return cmd


class JointActuator(Device):
    """A joint-actuator backend (module docstring).

    Subclasses implement ``_open``, ``_disconnect`` and the ``_enable``,
    ``_disable``, ``_set_zero``, ``_command``, ``_zero_torque``, ``_latest``
    and ``_default_max_age_ns`` hooks; the lifecycle, the enabled flag and the
    command check live here so every backend behaves the same.
    """

    kind = "actuator"

    def __init__(self) -> None:
        super().__init__()
        self._enabled = False

    # -- interface -----------------------------------------------------------
    @property
    @abstractmethod
    def limits(self) -> ActuatorLimits:
        """What :meth:`command` accepts."""

    @property
    def is_enabled(self) -> bool:
        """``enable()`` succeeded and ``disable()``/``close()`` has not run since."""
        return self._enabled

    def enable(self) -> None:
        """Put the motor in its control mode; blocks until it confirms. No-op when enabled.

        Raises NotOpen outside the lifecycle, DeviceTimeout when the motor
        does not confirm.
        """
        self._check_open("enable()")
        if not self._enabled:
            self._enable()
            self._enabled = True

    def disable(self) -> None:
        """Zero command, then out of the control mode; blocks until confirmed. No-op when disabled.

        The actuator counts as disabled afterwards even when this raises
        (DeviceTimeout: the motor did not confirm).
        """
        self._check_open("disable()")
        if self._enabled:
            try:
                self._disable()
            finally:
                self._enabled = False

    def set_zero(self) -> None:
        """Make the current position the motor's zero; blocks until the motor answers.

        Raises NotOpen, DeviceTimeout. The backend documents whether it is
        allowed while enabled.
        """
        self._check_open("set_zero()")
        self._set_zero()

    def command(self, p_rad: float, v_rad_s: float, kp: float, kd: float, t_nm: float) -> None:
        """Send one command (module docstring for the law and units); does not wait for the reply.

        Raises NotOpen outside the lifecycle; CommandRejected before
        ``enable()`` or for a value the boundary check refuses (after
        commanding zero torque).
        """
        self._check_open("command()")
        raw = JointCommand(p_rad, v_rad_s, kp, kd, t_nm)
        if not self._enabled:
            raise CommandRejected(self.name, "not enabled (call enable() first)", raw)
        try:
            cmd = check_command(self.name, raw, self.limits)
        except CommandRejected:
            try:
                self._zero_torque()
            except DeviceError:
                _log.warning("%s: zero-torque command after a rejected command failed", self.name,
                             exc_info=True)
            raise
        self._command(cmd)

    def state(self) -> ActuatorState:
        """The latest reported state (never blocks).

        Raises NotOpen outside the lifecycle, DeviceTimeout when no reply has
        arrived since open.
        """
        self._check_open("state()")
        latest = self._latest()
        if latest is None:
            raise DeviceTimeout(self.name, "no reply from the actuator yet (enable() first)")
        return latest

    def is_stale(self, now_ns: int, max_age_ns: int | None = None) -> bool:
        """True when no reply arrived within ``max_age_ns`` before ``now_ns`` (or none at all).

        ``now_ns`` is on the backend's clock; ``max_age_ns`` None uses the
        backend's configured staleness.
        """
        self._check_open("is_stale()")
        latest = self._latest()
        age_limit = self._default_max_age_ns() if max_age_ns is None else int(max_age_ns)
        return latest is None or int(now_ns) - latest.stamp_ns > age_limit

    # -- lifecycle -------------------------------------------------------------
    def _close(self) -> None:
        try:
            if self._enabled:
                try:
                    self._disable()
                except DeviceError:
                    _log.warning("%s: disable on close failed", self.name, exc_info=True)
        finally:
            self._enabled = False
            self._disconnect()

    # -- backend hooks -------------------------------------------------------
    @abstractmethod
    def _disconnect(self) -> None: ...

    @abstractmethod
    def _enable(self) -> None: ...

    @abstractmethod
    def _disable(self) -> None: ...

    @abstractmethod
    def _set_zero(self) -> None: ...

    @abstractmethod
    def _command(self, command: JointCommand) -> None: ...

    @abstractmethod
    def _zero_torque(self) -> None:
        """Command zero torque when enabled; nothing otherwise."""

    @abstractmethod
    def _latest(self) -> ActuatorState | None: ...

    @abstractmethod
    def _default_max_age_ns(self) -> int: ...
