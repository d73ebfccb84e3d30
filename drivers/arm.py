"""The arm interface: one small class every arm backend implements.

Lifecycle: construct (no I/O) -> :meth:`Arm.open` -> :meth:`Arm.read` /
:meth:`Arm.write` at the control rate -> :meth:`Arm.close` (safe to call twice;
also on ``with`` exit). ``write`` checks every command at the boundary: a
non-finite torque, a wrong shape or a torque above the limits makes the backend
command zero torque and raises :class:`~reflexd.drivers.errors.CommandRejected`.

Units are SI at this interface (rad, rad/s, N m); device units (the Touch's
mN m) stay inside the backends. Joint angles follow the device's convention:
joint 3 is the *absolute* lower-arm angle (elbow = q3 - q2).

A simulated backend advances its physics by one period on every ``write`` (the
command holds for one tick, as on the device), so it steps only when the
control loop ticks it.

Capabilities every backend states, so that a caller never needs its name:
:attr:`Arm.time_base` (what a sample's stamp means, a
:class:`~reflexd.drivers.types.TimeBase`), :meth:`Arm.servo_clock` (a clock
paced by the arm's own servo loop, or None) and
:attr:`Arm.command_delay_ticks` (when a written command shows in the states
read).
"""

from __future__ import annotations

import math
from abc import abstractmethod
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from reflexd.drivers.device import Device
from reflexd.drivers.errors import CommandRejected
from reflexd.drivers.types import ArmState, TimeBase

__all__ = ["TAU_TOLERANCE", "Arm", "ArmLimits", "ArmModel", "ServoClock", "check_torque"]


@dataclass(frozen=True)
class ArmLimits:
    """Limits of an arm, per joint (3,), device convention.

    Attributes:
        tau_max_nm: largest torque magnitude the actuators accept, N m.
        qd_max_rad_s: largest safe joint speed, rad/s.
        q_min_rad, q_max_rad: joint range, rad.
    """

    tau_max_nm: np.ndarray
    qd_max_rad_s: np.ndarray
    q_min_rad: np.ndarray
    q_max_rad: np.ndarray

    def __post_init__(self) -> None:
        for name in ("tau_max_nm", "qd_max_rad_s", "q_min_rad", "q_max_rad"):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ValueError(f"ArmLimits.{name} must be 3 finite numbers, got {a!r}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        if np.any(self.tau_max_nm <= 0) or np.any(self.qd_max_rad_s <= 0):
            raise ValueError("ArmLimits: torque and speed limits must be > 0")
        if np.any(self.q_min_rad >= self.q_max_rad):
            raise ValueError("ArmLimits: q_min_rad must be below q_max_rad")


class ArmModel(Protocol):
    """Kinematics and rigid-body dynamics of an arm, device joint convention.

    Every method takes (3,) arrays (SI) and returns new arrays unless an
    ``out`` is given.
    """

    def fk(self, q_rad: np.ndarray) -> np.ndarray:
        """Tool position in the board frame, m."""
        ...

    def ik(self, p_board_m: np.ndarray) -> np.ndarray:
        """Joint angles reaching a board-frame point; ValueError if unreachable."""
        ...

    def jacobian(self, q_rad: np.ndarray) -> np.ndarray:
        """(3, 3) d p_board / d q."""
        ...

    def mass_matrix(self, q_rad: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """M(q) (3, 3), kg m^2."""
        ...

    def coriolis(self, q_rad: np.ndarray, qd_rad_s: np.ndarray,
                 out: np.ndarray | None = None) -> np.ndarray:
        """C(q, qd) (3, 3) with M_dot - 2 C skew-symmetric."""
        ...

    def gravity(self, q_rad: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """G(q) (3,), N m."""
        ...


class ServoClock(Protocol):
    """A clock paced by an arm's own servo loop (:meth:`Arm.servo_clock`), the clock
    a control loop runs on when the device sets the pace.

    ``now_ns()``: CLOCK_MONOTONIC (``time.monotonic_ns()``), ns, never decreasing;
    the timeline of the arm's :attr:`~reflexd.drivers.types.TimeBase.MONOTONIC`
    stamps.

    ``sleep_until_ns(deadline_ns)``: blocks the calling (control) thread until a
    servo tick stamped at or after ``deadline_ns`` has happened, so that the next
    ``read`` returns a sample taken at or after the deadline; returns at once if
    the latest tick already qualifies, or when a device fault is pending (the
    next ``read`` raises it). Raises
    :class:`~reflexd.drivers.errors.DeviceTimeout` when the servo loop has
    stalled (no tick for the backend's stall limit) and
    :class:`~reflexd.drivers.errors.NotOpen` when the arm is not open.
    """

    def now_ns(self) -> int: ...

    def sleep_until_ns(self, deadline_ns: int) -> None: ...


_FLOAT64 = np.dtype(np.float64)
#: Relative tolerance of the torque-limit check: a command clamped to the limit passes
#: whatever its last bit.
TAU_TOLERANCE = 1.0 + 1e-12


def check_torque(device: str, tau_nm: np.ndarray, limits: ArmLimits) -> np.ndarray:
    """The boundary check of :meth:`Arm.write`: shape (3,), finite, within limits.

    Returns the command as a float64 array (the argument itself when it is
    one); raises CommandRejected naming what is wrong. The per-joint tests run
    on Python floats: numpy's per-call cost is most of a check on three numbers.
    """
    # Fast path for the tick's own command, a (3,) float64 array: the same
    # acceptance in plain floats (the same IEEE comparisons as the array path
    # below), a few microseconds cheaper per tick. Anything it does not accept
    # goes through the array path, which builds the error.
    if type(tau_nm) is np.ndarray and tau_nm.dtype is _FLOAT64 and tau_nm.shape == (3,):
        t1, t2, t3 = tau_nm.tolist()
        m1, m2, m3 = limits.tau_max_nm.tolist()
        # NaN and infinities fail these comparisons, as they fail the array check.
        if (abs(t1) <= m1 * TAU_TOLERANCE and abs(t2) <= m2 * TAU_TOLERANCE
                and abs(t3) <= m3 * TAU_TOLERANCE):
            return tau_nm
    tau = np.asarray(tau_nm, dtype=float)
    if tau.shape != (3,):
        raise CommandRejected(device, f"shape {tau.shape}, expected (3,)", tau.copy())
    t0, t1, t2 = tau.tolist()
    # the sum is the fast test (inf - inf is NaN); a non-finite sum looks closer
    if not math.isfinite(t0 + t1 + t2) and not (
            math.isfinite(t0) and math.isfinite(t1) and math.isfinite(t2)):
        raise CommandRejected(device, "non-finite torque", tau.copy())
    m0, m1, m2 = limits.tau_max_nm.tolist()
    slack = TAU_TOLERANCE
    if abs(t0) > m0 * slack or abs(t1) > m1 * slack or abs(t2) > m2 * slack:
        j = 0 if abs(t0) > m0 * slack else (1 if abs(t1) > m1 * slack else 2)
        raise CommandRejected(
            device, f"joint {j + 1} torque {tau[j]:.4g} N m above the limit "
            f"{limits.tau_max_nm[j]:.4g} N m", tau.copy())
    return tau


class Arm(Device):
    """An arm backend (module docstring). Subclasses implement the ``_open``,
    ``_close``, ``_read`` and ``_write`` hooks; the lifecycle and the command
    check live here so every backend behaves the same."""

    kind = "arm"
    #: Whole ticks between :meth:`write` and the start of the command's effect
    #: on the next states read, beyond one tick: 0 for an arm that steps when
    #: written (the simulation), 1 for a device whose own servo loop applies a
    #: command at its next servo tick (controllers that estimate from past
    #: torques, such as TDE, pair each torque with the motion it caused). An int
    #: >= 0; every backend states its own.
    command_delay_ticks: int = 0

    # -- interface -----------------------------------------------------------
    @property
    @abstractmethod
    def time_base(self) -> TimeBase:
        """The timeline of this arm's sample stamps (the members of
        :class:`~reflexd.drivers.types.TimeBase` state what a stamp means).

        Fixed for the backend: every backend states it as a class attribute
        (``time_base = TimeBase.SIMULATED``), so it can be read off the class,
        before construction, as well as off an instance."""

    def servo_clock(self) -> ServoClock | None:
        """A clock paced by this arm's own servo loop (:class:`ServoClock`), or None
        for an arm without a servo loop of its own (the default). An arm that has one
        returns a clock usable while it is open; the call itself does no I/O."""
        return None

    @property
    @abstractmethod
    def limits(self) -> ArmLimits:
        """The arm's limits."""

    @property
    @abstractmethod
    def model(self) -> ArmModel:
        """The arm's kinematics and dynamics."""

    @property
    @abstractmethod
    def period_s(self) -> float:
        """The servo period this arm runs at, s."""

    def close(self) -> None:
        """Command zero torque and disconnect; safe to call twice."""
        super().close()

    def read(self) -> ArmState:
        """The latest state. Raises NotOpen outside the lifecycle."""
        self._check_open("read()")
        return self._read()

    def write(self, tau_nm: np.ndarray) -> None:
        """Command joint torques (3,), N m, for the next period.

        A non-finite or out-of-limit command is refused: the backend commands
        zero torque, then CommandRejected is raised.
        """
        self._check_open("write()")
        try:
            tau = check_torque(self.name, tau_nm, self.limits)
        except CommandRejected:
            self._write(np.zeros(3))
            raise
        self._write(tau)

    # -- backend hooks -------------------------------------------------------
    @abstractmethod
    def _read(self) -> ArmState: ...

    @abstractmethod
    def _write(self, tau_nm: np.ndarray) -> None: ...
