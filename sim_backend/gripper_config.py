"""Configuration of the simulated gripper: :class:`SimGripperConfig`.

A frozen dataclass, validated on construction (errors name the field). Nothing
here imports PyBullet. The gripper it configures is
:class:`~reflexd.sim_backend.gripper.SimGripper`, whose module docstring states
the jaw, grasp and slip models these numbers enter.
"""

from __future__ import annotations

from dataclasses import dataclass

from reflexd.checks import bounded, check_fields, flag

__all__ = ["SimGripperConfig"]


@dataclass(frozen=True)
class SimGripperConfig:
    """Configuration of :class:`~reflexd.sim_backend.gripper.SimGripper`.

    Attributes:
        payload_kg: mass of the object to pick, kg (>= 0; below
            :data:`~reflexd.sim_backend.gripper.MIN_BODY_KG` the body gets that
            mass, since PyBullet makes a massless body static).
        object_side_m: side of the cubic object, m (> 0; it must fit the open jaw).
        place_object: put the object on the board under the tool when the
            gripper opens (False: nothing to grasp, for a failing grasp).
        closed_rad: the jaw position at which the fingers touch, rad (the
            gap is 0); positions run from 0 (fully open) to this.
        jaw_m_per_rad: finger gap per rad of shaft travel, m/rad: the gap is
            ``jaw_m_per_rad * (closed_rad - position)``.
        current_max_a: the largest current limit a command may ask for, A.
        speed_rad_s: top jaw speed, rad/s.
        gain_per_s: the position loop's bandwidth, 1/s (first-order approach).
        current_gain_a_per_rad: current per rad of position error (clipped to the limit), A/rad.
        force_n_per_a: jaw force per A of current, N/A.
        friction_mu: Coulomb friction coefficient of each finger on the object.
        capture_m: the object is between the fingers when its centre lies
            within this distance of the tool point, m.
        slip_at_s: fault injection: a held object slips out at this sim time, s
            (None: only the friction model drops it).
    """

    payload_kg: float = bounded(0.02, ge=0)
    object_side_m: float = bounded(0.015, gt=0)
    place_object: bool = True
    closed_rad: float = bounded(1.5, gt=0)
    jaw_m_per_rad: float = bounded(0.02, gt=0)
    current_max_a: float = bounded(1.0, gt=0)
    speed_rad_s: float = bounded(4.0, gt=0)
    gain_per_s: float = bounded(40.0, gt=0)
    current_gain_a_per_rad: float = bounded(4.0, gt=0)
    force_n_per_a: float = bounded(10.0, gt=0)
    friction_mu: float = bounded(0.5, ge=0)
    capture_m: float = bounded(0.01, gt=0)
    slip_at_s: float | None = bounded(None, ge=0)

    def __post_init__(self) -> None:
        check_fields(self)
        object.__setattr__(self, "place_object", flag(self.place_object, "SimGripperConfig.place_object"))
        if self.object_side_m >= self.jaw_m_per_rad * self.closed_rad:
            raise ValueError(f"SimGripperConfig.object_side_m {self.object_side_m:g} m does not fit the open "
                             f"jaw's gap of {self.jaw_m_per_rad * self.closed_rad:g} m "
                             "(jaw_m_per_rad * closed_rad)")

    @property
    def open_gap_m(self) -> float:
        """The finger gap of the fully open jaw (position 0), m."""
        return self.jaw_m_per_rad * self.closed_rad

    def gap_m(self, position_rad: float) -> float:
        """The finger gap at a jaw position, m."""
        return self.jaw_m_per_rad * (self.closed_rad - position_rad)

    @property
    def object_position_rad(self) -> float:
        """The jaw position at which the fingers meet the object's sides, rad."""
        return self.closed_rad - self.object_side_m / self.jaw_m_per_rad
