"""The Touch-sized arm's parameters: mass properties, URDFs, joint conventions, limits.

Holds what :class:`~reflexd.drivers.touch.model.TouchModel`, the packaged
URDFs and the simulated arm share: :class:`TouchInertia` and
:data:`DEFAULT_INERTIA` (the bodies' mass properties, which the packaged
URDFs carry), :func:`urdf_resource` and :data:`TIP_RADIUS_M` (the URDFs),
the conversions between the device's joint convention (q3 absolute) and the
URDF's serial one (:data:`T_DEVICE_FROM_SERIAL`, :func:`device_from_serial`,
:func:`serial_from_device`, :func:`serial_torque_from_device`), and the
arm's limits (:func:`touch_limits`, :data:`TOUCH_LIMITS`). The arm's
geometry and the derivation of M, C and G are in
:mod:`~reflexd.drivers.touch.model`, which builds on the names here.

Masses (:class:`TouchInertia`). No trustworthy masses of the Touch are
published, so these are plausible values for its size, not
identified ones: turret yaw inertia 1e-4 kg m², upper arm 0.05 kg with its
centre of mass mid-link, lower arm + stylus 0.04 kg with its centre of mass
slightly beyond mid-link (the stylus and gimbal sit at the tip), optional
gripper 0.03 kg at the tip. Every centre of mass lies on its link's axis and
every inertia tensor is diagonal in the link's axes (a = along the link,
b = perpendicular in the arm's vertical plane, p = about the pitch axis).
They give gravity torques of at most 0.086 / 0.029 N m (0.125 / 0.068 N m
with the gripper), well inside the 0.35 / 0.2 N m torque limits.

Serial coordinates. PyBullet needs a tree, so the URDF's third joint is the
*serial* elbow e = q3 − q2: ``q_dev = T q_serial`` with
``T = [[1,0,0],[0,1,0],[0,1,1]]`` (and the same for velocities and
accelerations), ``tau_serial = Tᵀ tau_dev`` (power-consistent:
tau_sᵀ q̇_s = tau_devᵀ q̇_dev) and ``M_serial = Tᵀ M_dev T``. The conversion
lives here (:func:`device_from_serial`, :func:`serial_from_device`,
:func:`serial_torque_from_device`) and nowhere else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from importlib import resources
from importlib.resources.abc import Traversable

import numpy as np

from reflexd.drivers.arm import ArmLimits
from reflexd.drivers.touch.kinematics import DEFAULT_GEOMETRY, TouchGeometry

__all__ = [
    "DEFAULT_INERTIA",
    "T_DEVICE_FROM_SERIAL",
    "TIP_RADIUS_M",
    "TOUCH_LIMITS",
    "TouchInertia",
    "device_from_serial",
    "serial_from_device",
    "serial_torque_from_device",
    "touch_limits",
    "urdf_resource",
]

#: Radius of the stylus tip's collision ball in the URDFs, m. The tool point
#: is its centre: contact starts when the tool point is this close to a surface.
TIP_RADIUS_M = 0.003

#: q_dev = T q_serial (rows: q1, q2, q3_abs = q2 + elbow).
T_DEVICE_FROM_SERIAL = np.array([[1.0, 0.0, 0.0],
                                 [0.0, 1.0, 0.0],
                                 [0.0, 1.0, 1.0]])
T_DEVICE_FROM_SERIAL.setflags(write=False)


def device_from_serial(v_serial: np.ndarray) -> np.ndarray:
    """Serial joint angles, rates or accelerations (..., 3) → device convention (q3 absolute)."""
    v = np.array(v_serial, dtype=float)
    v[..., 2] += v[..., 1]
    return v


def serial_from_device(v_dev: np.ndarray) -> np.ndarray:
    """Device joint angles, rates or accelerations (..., 3) → serial (URDF) convention."""
    v = np.array(v_dev, dtype=float)
    v[..., 2] -= v[..., 1]
    return v


def serial_torque_from_device(tau_dev_nm: np.ndarray) -> np.ndarray:
    """Device joint torques (..., 3), N m → serial joint torques ``Tᵀ tau`` (..., 3), N m."""
    t = np.array(tau_dev_nm, dtype=float)
    t[..., 1] += t[..., 2]
    return t


def urdf_resource(gripper: bool = False) -> Traversable:
    """The packaged URDF of this arm (``touch.urdf`` or ``touch_gripper.urdf``).

    Use with ``importlib.resources.as_file`` to get a filesystem path.
    """
    name = "touch_gripper.urdf" if gripper else "touch.urdf"
    return resources.files("reflexd.drivers.touch").joinpath("data", name)


@dataclass(frozen=True)
class TouchInertia:
    """Masses, centres of mass and inertias of the arm's bodies (module docstring).

    Link inertias are about the body's centre of mass, in link axes:
    ``axial`` about the link's long axis, ``bend`` about the in-plane
    perpendicular, ``pitch`` about the (horizontal) pitch axis. Centres of
    mass are distances from the link's proximal joint along the link.

    Attributes:
        turret_mass_kg: turret mass (centre of mass on the base axis), kg.
        turret_yaw_inertia_kg_m2: turret inertia about the base axis, kg m².
        turret_tilt_inertia_kg_m2: turret inertia about the horizontal axes,
            kg m² (never excited: the turret only yaws; present for the URDF).
        upper_mass_kg, upper_com_m: upper arm mass (kg) and c1 (m).
        upper_inertia_axial_kg_m2, upper_inertia_bend_kg_m2,
        upper_inertia_pitch_kg_m2: I1a, I1b, I1p, kg m².
        lower_mass_kg, lower_com_m: lower arm + stylus mass (kg) and c2 (m).
        lower_inertia_axial_kg_m2, lower_inertia_bend_kg_m2,
        lower_inertia_pitch_kg_m2: I2a, I2b, I2p, kg m².
        gripper_mass_kg: gripper mass at the tool tip (used with ``gripper=True``), kg.
        gripper_inertia_kg_m2: the gripper's own inertia about any axis
            through the tip (a 1.5 cm solid ball), kg m².
    """

    turret_mass_kg: float = 0.10
    turret_yaw_inertia_kg_m2: float = 1.0e-4
    turret_tilt_inertia_kg_m2: float = 5.0e-5
    upper_mass_kg: float = 0.05
    upper_com_m: float = 0.067
    upper_inertia_axial_kg_m2: float = 1.0e-6
    upper_inertia_bend_kg_m2: float = 7.5e-5
    upper_inertia_pitch_kg_m2: float = 7.5e-5
    lower_mass_kg: float = 0.04
    lower_com_m: float = 0.075
    lower_inertia_axial_kg_m2: float = 2.0e-6
    lower_inertia_bend_kg_m2: float = 6.0e-5
    lower_inertia_pitch_kg_m2: float = 6.0e-5
    gripper_mass_kg: float = 0.03
    gripper_inertia_kg_m2: float = 2.7e-6

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"TouchInertia.{f.name} must be a finite number > 0, got {v!r}")
        # A physical rigid body: each principal moment is at most the sum of the other two.
        for link in ("upper", "lower"):
            i = [getattr(self, f"{link}_inertia_{ax}_kg_m2") for ax in ("axial", "bend", "pitch")]
            if 2.0 * max(i) > sum(i) * (1.0 + 1e-12):
                raise ValueError(f"TouchInertia: the {link} arm's inertias {i} violate the "
                                 "triangle inequality of a rigid body")

    def scaled(self, mass_scale: float, inertia_scale: float) -> TouchInertia:
        """Every mass times ``mass_scale`` and every rotational inertia (about the
        centres of mass) times ``inertia_scale``; centres of mass unchanged."""
        for name, s in (("mass_scale", mass_scale), ("inertia_scale", inertia_scale)):
            if not (math.isfinite(s) and s > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {s!r}")
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name.endswith("_mass_kg"):
                kw[f.name] = v * mass_scale
            elif f.name.endswith("_kg_m2"):
                kw[f.name] = v * inertia_scale
        return replace(self, **kw)


DEFAULT_INERTIA = TouchInertia()


def touch_limits(geom: TouchGeometry = DEFAULT_GEOMETRY) -> ArmLimits:
    """The arm's limits in the device convention.

    Torques: the vendor example's {200, 350, 200} mN m. Speed: 10 rad/s per
    joint. Joints 1 and 2: the geometry's limits. Joint 3 is absolute while
    the geometry limits the serial elbow ``q3 − q2``; the per-joint box that
    :class:`ArmLimits` can hold is the hull of the coupled set,
    ``[q2_min + e_min, q2_max + e_max]`` = [−0.81, 3.0] rad by default: every
    reachable configuration is inside it and every q3 outside it violates the
    elbow limit for every q2. The coupled elbow limit is not expressible here;
    check it with :func:`touch_kinematics.within_limits`.
    """
    lim = geom.limits_rad()
    q_min = np.array([lim[0, 0], lim[1, 0], lim[1, 0] + lim[2, 0]])
    q_max = np.array([lim[0, 1], lim[1, 1], lim[1, 1] + lim[2, 1]])
    return ArmLimits(tau_max_nm=np.array([0.2, 0.35, 0.2]),
                     qd_max_rad_s=np.full(3, 10.0),
                     q_min_rad=q_min, q_max_rad=q_max)


#: Limits of the default Touch geometry (:func:`touch_limits`).
TOUCH_LIMITS = touch_limits()
