"""The gripper interface: one jaw driven to a position with a bounded current.

Lifecycle: construct (no I/O) -> :meth:`Gripper.open` (connect, configure,
power the motor) -> :meth:`Gripper.command` / :meth:`Gripper.state` ->
:meth:`Gripper.close` (unpowers the motor, then disconnects; safe to call
twice; also on ``with`` exit).

A command is a goal position and a current limit: the jaw moves toward the
position and, when it meets an object, stops there pressing with at most the
limit, so the limit sets the grip force. :meth:`Gripper.command` checks both
at the boundary (finite, within :attr:`Gripper.limits`); a refused command
raises :class:`~reflexd.drivers.errors.CommandRejected` and leaves the
previous command in force (the jaw holds where it was going rather than
letting go of what it holds).

A hardware error (overload, overheating, ...) unpowers the motor on the
device; :attr:`GripperState.hardware_error` then shows it, and
:meth:`Gripper.recover` clears it and powers the motor again.

Units: rad for the jaw position (the motor shaft angle), A for currents.

Where the calls may run: :attr:`Gripper.io_blocks` says whether a call waits on
a device (serial round trips of milliseconds: the caller keeps it off a control
loop, on a worker thread) or only computes (a simulated gripper, part of the
simulation's physics, may be called on the loop thread).
"""

from __future__ import annotations

import math
from abc import abstractmethod
from dataclasses import dataclass

from reflexd.drivers.device import Device
from reflexd.drivers.errors import CommandRejected

__all__ = ["Gripper", "GripperLimits", "GripperState", "check_gripper_command"]


@dataclass(frozen=True)
class GripperState:
    """One reading of the gripper.

    Attributes:
        stamp_ns: when the reading arrived, ns, on the backend's clock.
        position_rad: jaw (shaft) position, rad.
        current_a: motor current, A (signed: positive pushes toward larger positions).
        moving: the jaw is moving.
        hardware_error: the device's hardware error bits (0 = none).
    """

    stamp_ns: int
    position_rad: float
    current_a: float
    moving: bool
    hardware_error: int


@dataclass(frozen=True)
class GripperLimits:
    """What :meth:`Gripper.command` accepts.

    Attributes:
        position_min_rad, position_max_rad: jaw range, rad.
        current_max_a: largest current limit, A.
    """

    position_min_rad: float
    position_max_rad: float
    current_max_a: float

    def __post_init__(self) -> None:
        for name in ("position_min_rad", "position_max_rad", "current_max_a"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"GripperLimits.{name} must be finite, got {getattr(self, name)!r}")
        if self.position_min_rad >= self.position_max_rad:
            raise ValueError("GripperLimits: position_min_rad must be below position_max_rad")
        if self.current_max_a <= 0:
            raise ValueError(f"GripperLimits.current_max_a must be > 0, got {self.current_max_a!r}")


def check_gripper_command(device: str, position_rad: float, current_limit_a: float,
                          limits: GripperLimits) -> tuple[float, float]:
    """The boundary check of :meth:`Gripper.command`; returns the command as
    floats or raises CommandRejected naming what is wrong."""
    command = (position_rad, current_limit_a)
    try:
        q, i = float(position_rad), float(current_limit_a)
    except (TypeError, ValueError):
        raise CommandRejected(device, "not a number", command) from None
    if not (math.isfinite(q) and math.isfinite(i)):
        raise CommandRejected(device, "non-finite", command)
    if not limits.position_min_rad <= q <= limits.position_max_rad:
        raise CommandRejected(device, f"position {q:.4g} rad outside {limits.position_min_rad:.4g}.."
                                      f"{limits.position_max_rad:.4g} rad", command)
    if not 0.0 <= i <= limits.current_max_a:
        raise CommandRejected(device, f"current limit {i:.4g} A outside 0..{limits.current_max_a:.4g} A",
                              command)
    return q, i


class Gripper(Device):
    """A gripper backend (module docstring). Subclasses implement ``_open``,
    ``_close``, ``_command``, ``_state`` and ``_recover``; the lifecycle guard
    and the command check live here."""

    kind = "gripper"
    #: a call waits on device I/O (module docstring); False: it only computes
    io_blocks: bool = True

    @property
    @abstractmethod
    def limits(self) -> GripperLimits:
        """The commands this gripper accepts."""

    def command(self, position_rad: float, current_limit_a: float) -> None:
        """Drive toward ``position_rad`` (rad) pressing with at most
        ``current_limit_a`` (A). Blocks for the device round trips. Raises
        NotOpen outside the lifecycle, CommandRejected for a command outside
        :attr:`limits`, DeviceError subclasses on communication errors."""
        self._check_open("command()")
        q, i = check_gripper_command(self.name, position_rad, current_limit_a, self.limits)
        self._command(q, i)

    def state(self) -> GripperState:
        """Read the gripper now. Blocks for the device round trip."""
        self._check_open("state()")
        return self._state()

    def recover(self) -> None:
        """Clear a hardware error and power the motor again (blocks until the
        device answers again; DeviceTimeout if it does not)."""
        self._check_open("recover()")
        self._recover()

    @abstractmethod
    def _command(self, position_rad: float, current_limit_a: float) -> None: ...

    @abstractmethod
    def _state(self) -> GripperState: ...

    @abstractmethod
    def _recover(self) -> None: ...
