"""Configuration of the simulated Touch arm: :class:`SimArmConfig` and :class:`SimPush`.

Both are frozen dataclasses, validated on construction (errors name the
field), with their validation helper and :data:`DEFAULT_START_BOARD_M`, the
default initial tool position. Nothing here imports PyBullet. The arm they
configure is :class:`~reflexd.sim_backend.arm.SimArm`, whose module
docstring explains what the settings do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from reflexd.checks import bounded, check_fields, vec3
from reflexd.drivers.touch import kinematics as tk
from reflexd.drivers.touch.kinematics import DEFAULT_PLACEMENT, BoardPlacement
from reflexd.sim_backend.demonstrator.hand import SimHand

__all__ = ["SimArmConfig", "SimPush", "DEFAULT_START_BOARD_M"]

#: The default initial tool position: 1 cm above the paper's start (2, 3, 0) cm.
DEFAULT_START_BOARD_M = (0.02, 0.03, 0.01)


@dataclass(frozen=True)
class SimPush:
    """A constant force on the tool tip during a time window.

    Attributes:
        force_board_n: (3,) force in the board frame, N.
        start_s: sim time at which it starts, s (>= 0).
        duration_s: how long it lasts, s (> 0).
    """

    force_board_n: tuple[float, float, float]
    start_s: float
    duration_s: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "force_board_n", _vec3(self.force_board_n, "push.force_board_n"))
        for name, lo_ok in (("start_s", lambda v: v >= 0), ("duration_s", lambda v: v > 0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v)
                    and lo_ok(v)):
                raise ValueError(f"SimArmConfig.push.{name} must be a finite number "
                                 f"{'>= 0' if name == 'start_s' else '> 0'}, got {v!r}")
            object.__setattr__(self, name, float(v))

    def window_steps(self, rate_hz: float) -> tuple[int, int]:
        """The steps ``[first, stop)`` whose start time lies in ``[start_s, start_s + duration_s)``.

        Step k runs from ``k / rate_hz``; the bounds are rounded to whole steps
        (with a 1e-9 step tolerance, so 0.05 s at 1 kHz is step 50, not 51).
        """
        first = math.ceil(self.start_s * rate_hz - 1e-9)
        stop = math.ceil((self.start_s + self.duration_s) * rate_hz - 1e-9)
        return first, stop


def _vec3(v: object, name: str, *, nonneg: bool = False) -> tuple[float, float, float]:
    return vec3(v, f"SimArmConfig.{name}", nonneg=nonneg)


@dataclass(frozen=True)
class SimArmConfig:
    """Configuration of :class:`SimArm` (validated on construction; errors name the field).

    Attributes:
        rate_hz: servo rate = 1 / physics time step, Hz.
        gripper: simulate ``touch_gripper.urdf`` (and report the gripper model).
        board_placement: where the board sits in the device frame.
        obstacles_board_m: obstacles as ``(x, y, height_m)``: a 2 cm × 2 cm box
            centred at board (x, y), standing on the board, m.
        friction_viscous_nm_s_rad: (3,) viscous joint friction b, N m s/rad.
        friction_coulomb_nm: (3,) Coulomb joint friction F_c, N m.
        friction_tanh_width_rad_s: smoothing width w of the Coulomb term,
            rad/s (see the :mod:`~reflexd.sim_backend.arm` docstring for its lower bound).
        sensor_noise_rad: standard deviation of white Gaussian noise added to
            each measured joint angle, rad (0 = off).
        encoder_resolution_rad: quantisation step of the measured angles, rad
            (0 = off). A realistic value is about 4.1e-4 rad = 2π / (4096 · 3.7):
            a 1024-line encoder read in quadrature through a capstan of about
            3.7 : 1, which matches the vendor's nominal 0.055 mm (> 450 dpi)
            resolution at the 0.13 m links (unverified).
        velocity_filter_hz: cut-off of a first-order low-pass on the
            differentiated encoder angles, Hz (None = raw backward difference).
            Devices report a filtered velocity estimate (OpenHaptics' velocity
            is smoothed internally; its filter is not published), so a
            device-like sensing setup uses a filter of the order of 100 Hz.
        mass_scale, inertia_scale: plant error: every link mass, and every
            rotational inertia about the centres of mass, of the simulated
            URDF times these (the reported model stays nominal).
        friction_scale: multiplies both friction terms.
        push: an optional :class:`SimPush` (a ``(force_board_n, start_s,
            duration_s)`` tuple is accepted and converted).
        q0_rad: initial joint angles (3,), rad, device convention; ``None``
            = the IK of the hand's start when a ``hand`` is given, else of
            :data:`DEFAULT_START_BOARD_M` (see :meth:`initial_q_rad`).
        seed: seed of the measurement-noise generator.
        hand: an optional :class:`~reflexd.sim_backend.demonstrator.hand.SimHand`, the
            simulated operator holding the handle: the arm applies its force
            on the tool tip at every step and reports its stylus buttons in
            ``ArmState.buttons`` (None: no hand, buttons 0).

    When ``sensor_noise_rad`` or ``encoder_resolution_rad`` is set, the
    measured velocity is the backward difference of successive measured
    angles (as a driver that differentiates the encoders); otherwise it is
    the exact joint velocity.
    """

    rate_hz: float = bounded(1000.0, gt=0)
    gripper: bool = False
    board_placement: BoardPlacement = DEFAULT_PLACEMENT
    obstacles_board_m: tuple[tuple[float, float, float], ...] = ()
    friction_viscous_nm_s_rad: tuple[float, float, float] = (2e-4, 2e-4, 2e-4)
    friction_coulomb_nm: tuple[float, float, float] = (2e-3, 2e-3, 2e-3)
    friction_tanh_width_rad_s: float = bounded(0.05, gt=0)
    sensor_noise_rad: float = bounded(0.0, ge=0)
    encoder_resolution_rad: float = bounded(0.0, ge=0)
    velocity_filter_hz: float | None = bounded(None, gt=0)
    mass_scale: float = bounded(1.0, gt=0)
    inertia_scale: float = bounded(1.0, gt=0)
    friction_scale: float = bounded(1.0, ge=0)
    push: SimPush | None = None
    q0_rad: tuple[float, float, float] | None = None
    seed: int = bounded(0, ge=0)
    hand: SimHand | None = None

    def __post_init__(self) -> None:
        check_fields(self)
        if not isinstance(self.gripper, (bool, np.bool_)):
            raise ValueError(f"SimArmConfig.gripper must be a bool, got {self.gripper!r}")
        object.__setattr__(self, "gripper", bool(self.gripper))
        if not isinstance(self.board_placement, BoardPlacement):
            raise ValueError("SimArmConfig.board_placement must be a BoardPlacement, "
                             f"got {self.board_placement!r}")
        for name in ("friction_viscous_nm_s_rad", "friction_coulomb_nm"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name, nonneg=True))
        obstacles = []
        try:
            items = tuple(self.obstacles_board_m)
        except TypeError as e:
            raise ValueError("SimArmConfig.obstacles_board_m must be a sequence of "
                             f"(x, y, height_m), got {self.obstacles_board_m!r}") from e
        for i, ob in enumerate(items):
            x, y, h = _vec3(ob, f"obstacles_board_m[{i}]")
            if h <= 0:
                raise ValueError(f"SimArmConfig.obstacles_board_m[{i}] height must be > 0, got {h!r}")
            obstacles.append((x, y, h))
        object.__setattr__(self, "obstacles_board_m", tuple(obstacles))
        if self.push is not None and not isinstance(self.push, SimPush):
            try:
                force, start, duration = self.push  # type: ignore[misc]
            except (TypeError, ValueError) as e:
                raise ValueError("SimArmConfig.push must be a SimPush or (force_board_n, start_s, "
                                 f"duration_s), got {self.push!r}") from e
            object.__setattr__(self, "push", SimPush(force, start, duration))
        if self.hand is not None and not isinstance(self.hand, SimHand):
            raise ValueError(f"SimArmConfig.hand must be a SimHand or None, got {type(self.hand).__name__}")
        if self.q0_rad is not None:
            q0 = _vec3(self.q0_rad, "q0_rad")
            if not tk.within_limits(np.array(q0), tol_rad=1e-9):
                raise ValueError(f"SimArmConfig.q0_rad {q0} is outside the joint limits "
                                 f"{tk.DEFAULT_GEOMETRY.limits_rad().tolist()} (q1, q2, q3 - q2)")
            object.__setattr__(self, "q0_rad", q0)
        else:
            try:
                self.initial_q_rad()
            except ValueError as e:
                start = (DEFAULT_START_BOARD_M if self.hand is None
                         else tuple(self.hand.start_board_m.tolist()))
                what = "default" if self.hand is None else "hand's"
                raise ValueError(f"SimArmConfig.q0_rad: the {what} start "
                                 f"{start} m is unreachable with this "
                                 f"board_placement; give q0_rad ({e})") from e

    def initial_q_rad(self) -> np.ndarray:
        """(3,) initial joint angles, rad: ``q0_rad``, else the IK of the hand's start
        (the hand takes the handle where its script begins), else of the default start."""
        if self.q0_rad is not None:
            return np.array(self.q0_rad)
        start = np.array(DEFAULT_START_BOARD_M) if self.hand is None else self.hand.start_board_m
        return tk.ik(self.board_placement.board_to_device(start))
