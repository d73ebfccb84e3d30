"""The configuration's ``[gripper]`` section: which gripper, and how pick and place uses it.

:class:`GripperSection` holds the backend (``none``, ``sim``, ``dynamixel``), the
simulated payload, the Dynamixel's line, and the pick-and-place settings
(:class:`~reflexd.daemon.loop.pickplace.PickPlaceSettings`, where the phases
they enter are described). Each key is checked on construction, errors naming
``gripper.<key>``; the rules across sections (a sim gripper needs the sim arm,
``task.pick_place`` needs a gripper) are :class:`~reflexd.daemon.config.root.Config`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from reflexd.checks import Bounds
from reflexd.daemon.config.values import (
    NONNEGATIVE,
    ConfigError,
    check_choice,
    check_integer,
    check_number,
    check_text,
    set_field,
    spell,
)

__all__ = ["GRIPPER_CHOICES", "NO_GRIPPER", "REACTIONS", "GripperSection"]

#: ``gripper.backend`` for no gripper
NO_GRIPPER = "none"
#: the valid ``gripper.backend`` values (the daemon's GRIPPER_BACKENDS and "none")
GRIPPER_CHOICES = (NO_GRIPPER, "sim", "dynamixel")
#: what a drop or a gripper error does
REACTIONS = ("warn", "fault")
_FRACTION = Bounds(gt=0, le=1)


@dataclass(frozen=True)
class GripperSection:
    """``[gripper]``: the gripper on the arm's tip and the pick-and-place settings.

    Attributes:
        backend: ``"none"``, ``"sim"`` (on the simulated arm, which then simulates
            its gripper variant) or ``"dynamixel"``.
        payload_kg: the simulated object's mass, kg (>= 0; sim only).
        port: the Dynamixel's serial port (required with ``"dynamixel"``).
        dxl_id: its id, 0..252; baudrate: bits/s.
        current_limit_a: the largest current the Dynamixel is allowed, A (written to
            its current limit; the sim's is its own).
        open_rad, closed_rad: the jaw's open and closed positions, rad (either order).
        grip_current_a: the current limit the jaw grips with, A (<= ``current_limit_a``).
        grasp_min_gap_rad: a grasp needs the jaw stopped at least this short of closed, rad.
        grasp_current_fraction: ... pressing with at least this fraction of the grip current.
        drop_margin_rad: during the carry, closing this far beyond the grasp position is a drop, rad.
        grasp_timeout_s, release_timeout_s: how long the jaw may take to close, to open, s.
        settle_timeout_s: how long the tool may take to settle at the goal, s.
        settle_error_m: the tool within this of the goal has arrived, m.
        on_drop: ``"warn"`` (an ``/events`` warning; the task goes on) or ``"fault"``.
        on_gripper_error: the same for a gripper error (I/O, hardware error bits, a jaw
            that does not open).
        io_error_s: a failed reading or command counts as a gripper error once the
            link has failed for this long without a good reading, s (one lost status
            packet on a serial line is no error: the device holds its last command,
            and the next transaction usually succeeds). Hardware error bits count at once.
        poll_hz: how often the gripper is read and logged, Hz (at most the control rate).
    """

    SECTION: ClassVar[str] = "gripper"
    OPTIONAL_KEYS: ClassVar[frozenset[str]] = frozenset({"port"})
    PATH_KEYS: ClassVar[frozenset[str]] = frozenset()

    backend: str = NO_GRIPPER
    payload_kg: float = 0.02
    port: str | None = None
    dxl_id: int = 1
    baudrate: int = 57600
    current_limit_a: float = 1.0
    open_rad: float = 0.0
    closed_rad: float = 1.5
    grip_current_a: float = 0.3
    grasp_min_gap_rad: float = 0.1
    grasp_current_fraction: float = 0.8
    drop_margin_rad: float = 0.1
    grasp_timeout_s: float = 2.0
    release_timeout_s: float = 2.0
    settle_timeout_s: float = 1.0
    settle_error_m: float = 0.002
    on_drop: str = "warn"
    on_gripper_error: str = "fault"
    poll_hz: float = 100.0
    io_error_s: float = 0.3

    def __post_init__(self) -> None:
        k = "gripper."
        set_field(self, "backend", check_choice(k + "backend", self.backend, GRIPPER_CHOICES))
        set_field(self, "payload_kg", check_number(k + "payload_kg", self.payload_kg, NONNEGATIVE))
        set_field(self, "port", check_text(k + "port", self.port, optional=True))
        set_field(self, "dxl_id", check_integer(k + "dxl_id", self.dxl_id, Bounds(ge=0, le=252)))
        set_field(self, "baudrate", check_integer(k + "baudrate", self.baudrate, Bounds(ge=1)))
        for name in ("current_limit_a", "grip_current_a", "grasp_min_gap_rad", "drop_margin_rad",
                     "grasp_timeout_s", "release_timeout_s", "settle_timeout_s", "settle_error_m", "poll_hz",
                     "io_error_s"):
            set_field(self, name, check_number(k + name, getattr(self, name)))
        for name in ("open_rad", "closed_rad"):
            set_field(self, name, check_number(k + name, getattr(self, name), Bounds()))
        set_field(self, "grasp_current_fraction",
                  check_number(k + "grasp_current_fraction", self.grasp_current_fraction, _FRACTION))
        for name in ("on_drop", "on_gripper_error"):
            set_field(self, name, check_choice(k + name, getattr(self, name), REACTIONS))
        travel = abs(self.closed_rad - self.open_rad)
        if travel == 0:
            raise ConfigError(k + "closed_rad",
                              f"must differ from gripper.open_rad, got {spell(self.closed_rad)}")
        if self.grasp_min_gap_rad >= travel:
            raise ConfigError(k + "grasp_min_gap_rad", f"expected less than the jaw's travel |closed_rad - "
                                                       f"open_rad| = {travel:g} rad, "
                                                       f"got {spell(self.grasp_min_gap_rad)}")
        if self.grip_current_a > self.current_limit_a:
            raise ConfigError(k + "grip_current_a", f"expected at most gripper.current_limit_a = "
                                                    f"{self.current_limit_a:g} A, "
                                                    f"got {spell(self.grip_current_a)}")
        if self.backend == "dynamixel" and self.port is None:
            raise ConfigError(k + "port", 'required with gripper.backend = "dynamixel" (the serial port, '
                                          'e.g. "/dev/ttyUSB0")')

    @property
    def enabled(self) -> bool:
        return self.backend != NO_GRIPPER
