"""The gripper of a run, read off the ``[gripper]`` section: the backend, its link, the
pick-and-place machine.

:func:`build_pick_place` builds (no I/O) the :class:`~reflexd.daemon.loop.pickplace.PickPlace`
of a run, or None without a gripper. How the simulated gripper gets its world:
it is constructed with the run's simulated arm (``SimGripper(config, arm=arm)``)
and opened after the arm, in the arm's PyBullet client; the runner opens the
gripper after the arm and closes it after the arm (the arm's torque first). A
Dynamixel gripper is built from the section's port, id, baud rate and current
limit, and driven by the link's worker thread.
"""

from __future__ import annotations

import time
from typing import Any

from reflexd.daemon.config.root import Config
from reflexd.daemon.config.values import ConfigError
from reflexd.daemon.loop.backends import gripper_backend
from reflexd.daemon.loop.gripper_link import GripperLink
from reflexd.daemon.loop.pickplace import PickPlace, PickPlaceSettings
from reflexd.daemon.loop.tick import Tick
from reflexd.daemon.safety.supervisor import Supervisor
from reflexd.drivers.arm import Arm
from reflexd.drivers.gripper import Gripper

__all__ = ["build_gripper", "build_pick_place", "sim_gripper_config"]


def sim_gripper_config(cfg: Config) -> Any:
    """The simulated gripper's :class:`~reflexd.sim_backend.gripper_config.SimGripperConfig`:
    the section's payload and current limit (the jaw's travel is the sim's own,
    0 .. ``closed_rad`` = 1.5 rad)."""
    from reflexd.sim_backend.gripper_config import SimGripperConfig

    g = cfg.gripper
    try:
        return SimGripperConfig(payload_kg=g.payload_kg, current_max_a=g.current_limit_a)
    except ValueError as e:
        raise ConfigError("gripper", str(e)) from None


def _dynamixel_config(cfg: Config) -> Any:
    from reflexd.drivers.dynamixel.gripper import DynamixelGripperConfig

    g = cfg.gripper
    try:
        return DynamixelGripperConfig(port=str(g.port), baudrate=g.baudrate, dxl_id=g.dxl_id,
                                      current_limit_a=g.current_limit_a)
    except ValueError as e:
        raise ConfigError("gripper", str(e)) from None


def build_gripper(cfg: Config, arm: Arm) -> Gripper | None:
    """The gripper ``gripper.backend`` names, constructed (not opened), or None.

    Raises:
        ConfigError: a value the backend refuses; BackendUnavailable: its library is missing.
    """
    g = cfg.gripper
    if not g.enabled:
        return None
    cls = gripper_backend(g.backend)
    if g.backend == "sim":
        return cls(sim_gripper_config(cfg), arm=arm)  # type: ignore[call-arg]
    if g.backend == "dynamixel":
        return cls(_dynamixel_config(cfg), clock_ns=time.monotonic_ns)  # type: ignore[call-arg]
    return cls()


def build_pick_place(cfg: Config, arm: Arm, supervisor: Supervisor, tick: Tick,
                     link: GripperLink | None = None) -> PickPlace | None:
    """The run's pick-and-place machine on its gripper's link, or None without a gripper.
    ``link``: a link to use instead of the configured gripper's (a replay's, which
    feeds back the logged readings: :mod:`reflexd.daemon.loop.gripper_replay`)."""
    if link is not None:
        settings = PickPlaceSettings.from_section(cfg.gripper, cfg.run.rate_hz)
        return PickPlace(link, settings, supervisor, tick, object_pose=_object_pose(link.gripper))
    gripper = build_gripper(cfg, arm)
    if gripper is None:
        return None
    lo, hi = gripper.limits.position_min_rad, gripper.limits.position_max_rad
    for key in ("open_rad", "closed_rad"):
        v = getattr(cfg.gripper, key)
        if not lo <= v <= hi:
            raise ConfigError(f"gripper.{key}", f"{v:g} rad is outside the {gripper.name} jaw's range "
                                                f"{lo:g} .. {hi:g} rad")
    settings = PickPlaceSettings.from_section(cfg.gripper, cfg.run.rate_hz)
    link = GripperLink(gripper, period_s=1.0 / cfg.gripper.poll_hz)
    return PickPlace(link, settings, supervisor, tick, object_pose=_object_pose(gripper))


def _object_pose(gripper: Gripper) -> Any:
    """The simulated object's ``() -> (p_board_m, quat, held) | None`` for ``/sim/object``
    (a gripper with no such diagnostic: None)."""
    pose = getattr(gripper, "object_pose", None)
    if pose is None:
        return None

    def read() -> Any:
        if not gripper.is_open:
            return None
        got = pose()
        return None if got is None else (got[0], got[1], bool(gripper.holding))  # type: ignore[attr-defined]

    return read
