"""Closed-form rigid-body model of a Touch-sized 3-DOF arm (kinematics + M, C, G).

The arm (device frame of :mod:`~reflexd.drivers.touch.kinematics`: +x right,
+y up, +z toward the user): a turret yawing about the vertical axis through
the shoulder (joint 1), an upper arm of length l1 pitching about a horizontal
axis (joint 2, angle from the horizontal, positive up) and a lower arm of
length l2 whose **absolute** angle is joint 3 (0 = hanging straight down), as
the Touch's parallelogram drive reports it. The lower arm carries the stylus
and, with ``gripper=True``, a small gripper mass at the tip.

Masses (:class:`~reflexd.drivers.touch.inertia.TouchInertia`, whose module
has the values): every centre of mass lies on its link's axis and every
inertia tensor is diagonal in the link's axes (a = along the link,
b = perpendicular in the arm's vertical plane, p = about the pitch axis).

Derivation (Lagrange, q = (q1, q2, q3) with q3 absolute). Unit vectors of
the arm plane, turret frame: radial u (horizontal, away from the base axis),
vertical y, pitch axis x. The upper arm points along a1 = cos q2 u + sin q2 y
(b1 = −sin q2 u + cos q2 y), the lower arm along a2 = sin q3 u − cos q3 y
(b2 = cos q3 u + sin q3 y). The turret spins at q̇1 about y; the links also
pitch at q̇2 and q̇3 about x, so their angular velocities, in link axes (a, b, p), are
(±q̇1 sin q2, ±q̇1 cos q2, q̇2) and (∓q̇1 cos q3, ±q̇1 sin q3, q̇3). The shoulder
lies on the base axis; centre of mass 1 is at c1 a1, centre of mass 2 at
l1 a1 + c2 a2, whose horizontal distance from the base axis is
r_c2 = l1 cos q2 + c2 sin q3. Their velocities split into an out-of-plane
part (q̇1 × horizontal distance) and an in-plane part, orthogonal to it:
|v1|² = c1² (q̇2² + cos² q2 q̇1²),
|v2|² = l1² q̇2² + c2² q̇3² + 2 l1 c2 sin(q3 − q2) q̇2 q̇3 + r_c2² q̇1².
T = ½ q̇ᵀ M q̇ then reads off::

    M11 = I_t + m1 c1² cos² q2 + I1a sin² q2 + I1b cos² q2
          + m2 r_c2² + I2a cos² q3 + I2b sin² q3
    M22 = m1 c1² + I1p + m2 l1²
    M33 = m2 c2² + I2p
    M23 = M32 = m2 l1 c2 sin(q3 − q2)
    M12 = M13 = 0

(the yaw couples to neither pitch: the out-of-plane velocity is orthogonal to
the in-plane ones and the inertias are diagonal in link axes). The potential
V = g (m1 c1 + m2 l1) sin q2 − g m2 c2 cos q3 (+ const) gives
G = ∂V/∂q = (0, g (m1 c1 + m2 l1) cos q2, g m2 c2 sin q3). C follows from the
Christoffel symbols C_ij = Σ_k ½ (∂M_ij/∂q_k + ∂M_ik/∂q_j − ∂M_jk/∂q_i) q̇_k;
with h2 = ½ ∂M11/∂q2 = −(m1 c1² + I1b − I1a) sin q2 cos q2 − m2 l1 r_c2 sin q2,
h3 = ½ ∂M11/∂q3 = (I2b − I2a) sin q3 cos q3 + m2 c2 r_c2 cos q3 and
d = m2 l1 c2 cos(q3 − q2)::

    C = [[h2 q̇2 + h3 q̇3,  h2 q̇1,   h3 q̇1],
         [−h2 q̇1,         0,        d q̇3 ],
         [−h3 q̇1,         −d q̇2,    0    ]]

so that Ṁ − 2C is skew-symmetric. The gripper is folded into the lower arm
as one composite body (mass m2 + mg, centre of mass shifted toward the tip,
I2b and I2p by the parallel-axis theorem, I2a plus the gripper's own), so
the formulas are unchanged. The tests check them against PyBullet's mass
matrix and inverse dynamics of the same URDF, against finite differences of M
and V, and the skew symmetry.

Serial coordinates. PyBullet needs a tree, so the URDF's third joint is the
*serial* elbow e = q3 − q2; the conversions to and from the device
convention live in :mod:`~reflexd.drivers.touch.inertia` and nowhere else.

Kinematics in the board frame: :meth:`TouchModel.fk` / ``ik`` / ``jacobian``
compose :mod:`touch_kinematics` with a :class:`BoardPlacement` (scalar fast
paths, checked against it in the tests). Every dynamics method accepts an
``out`` array so the 1 kHz control law allocates nothing; they take plain
floats internally and cost a few microseconds each. The per-tick callers use
the ``*_rows`` forms (:meth:`TouchModel.dynamics_rows`,
:meth:`TouchModel.jacobian_rows`, :meth:`TouchModel.jacobian_dot_rows`): the
same expressions returning Python floats, which skips writing an array only
to read it back. Inputs are not checked
for finiteness (NaN in gives NaN out); the arm's ``write`` refuses it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from reflexd import compiled
from reflexd.drivers.touch import kinematics as tk
from reflexd.drivers.touch.inertia import DEFAULT_INERTIA, TouchInertia, touch_limits
from reflexd.drivers.touch.kinematics import (
    DEFAULT_GEOMETRY,
    DEFAULT_PLACEMENT,
    BoardPlacement,
    TouchGeometry,
)

__all__ = ["GRAVITY_M_S2", "TouchModel"]

#: Standard gravity, m/s² (the device frame's −y).
GRAVITY_M_S2 = 9.81

#: the compiled sample arrays (``drivers/touch/cmodel.c``), or None (then Python)
_CMODEL = compiled.load("reflexd.drivers.touch._cmodel")


def _floats3(a: np.ndarray, name: str) -> list[float]:
    """A (3,) vector as three Python floats (fast for float ndarrays)."""
    if type(a) is np.ndarray and a.shape == (3,):
        return a.tolist()
    arr = np.asarray(a, dtype=float)
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
    return arr.tolist()


def _out33(out: np.ndarray | None) -> np.ndarray:
    if out is None:
        return np.empty((3, 3))
    if out.shape != (3, 3):
        raise ValueError(f"out must have shape (3, 3), got {out.shape}")
    return out


def _write33(rows: list[list[float]], out: np.ndarray | None) -> np.ndarray:
    """Rows of floats into ``out`` (3, 3), or a new array."""
    o = _out33(out)
    (o[0, 0], o[0, 1], o[0, 2]), (o[1, 0], o[1, 1], o[1, 2]), (o[2, 0], o[2, 1], o[2, 2]) = rows
    return o


def _out3(out: np.ndarray | None) -> np.ndarray:
    if out is None:
        return np.empty(3)
    if out.shape != (3,):
        raise ValueError(f"out must have shape (3,), got {out.shape}")
    return out


class TouchModel:
    """Kinematics (board frame) and dynamics (device joints) of the simulated Touch.

    Implements :class:`~reflexd.drivers.arm.ArmModel`. Immutable after
    construction; safe to share between threads.

    Args:
        inertia: the bodies' mass properties (default :data:`DEFAULT_INERTIA`,
            which the packaged URDFs carry).
        geometry: link lengths and joint limits.
        placement: where the board sits in the device frame.
        gripper: include the gripper mass at the tip (``touch_gripper.urdf``).
        gravity_m_s2: magnitude of gravity along the device frame's −y, m/s².

    Every method takes (3,) arrays in SI (rad, rad/s, rad/s², m) with q3 the
    absolute lower-arm angle; those with ``out`` write into a preallocated
    array of the right shape and return it.
    """

    def __init__(self, inertia: TouchInertia = DEFAULT_INERTIA,
                 geometry: TouchGeometry = DEFAULT_GEOMETRY,
                 placement: BoardPlacement = DEFAULT_PLACEMENT, *,
                 gripper: bool = False, gravity_m_s2: float = GRAVITY_M_S2) -> None:
        if not (math.isfinite(gravity_m_s2) and gravity_m_s2 >= 0):
            raise ValueError(f"gravity_m_s2 must be finite and >= 0, got {gravity_m_s2!r}")
        self.inertia = inertia
        self.geometry = geometry
        self.placement = placement
        self.gripper = bool(gripper)
        self.gravity_m_s2 = float(gravity_m_s2)
        self.limits = touch_limits(geometry)
        b = inertia
        l1, l2 = geometry.l1_m, geometry.l2_m
        m1, c1 = b.upper_mass_kg, b.upper_com_m
        m2, c2 = b.lower_mass_kg, b.lower_com_m
        i2a, i2b, i2p = (b.lower_inertia_axial_kg_m2, b.lower_inertia_bend_kg_m2,
                         b.lower_inertia_pitch_kg_m2)
        if self.gripper:
            # Fold the gripper (a small ball at the tip, on the link axis) into
            # one composite lower body: parallel-axis shifts along the link axis.
            mg, ig = b.gripper_mass_kg, b.gripper_inertia_kg_m2
            m = m2 + mg
            c = (m2 * c2 + mg * l2) / m
            shift = m2 * (c2 - c) ** 2 + mg * (l2 - c) ** 2
            i2a, i2b, i2p = i2a + ig, i2b + ig + shift, i2p + ig + shift
            m2, c2 = m, c
        self._l1, self._l2 = l1, l2
        self._m2, self._c2 = m2, c2
        g = self.gravity_m_s2
        # Constant pieces of M, C and G (module docstring), so the per-tick
        # methods are a handful of float operations.
        self._k11 = b.turret_yaw_inertia_kg_m2 + b.upper_inertia_axial_kg_m2 + i2a
        self._a2 = m1 * c1 * c1 + b.upper_inertia_bend_kg_m2 - b.upper_inertia_axial_kg_m2
        self._b3 = i2b - i2a
        self._m22 = m1 * c1 * c1 + b.upper_inertia_pitch_kg_m2 + m2 * l1 * l1
        self._m33 = m2 * c2 * c2 + i2p
        self._k23 = m2 * l1 * c2
        self._g2 = g * (m1 * c1 + m2 * l1)
        self._g3 = g * m2 * c2
        R = placement.R_device_board
        self._R = tuple(tuple(float(x) for x in row) for row in R)
        # R's columns, for R^T @ j (board rows from device rows)
        self._RT = tuple(tuple(row[i] for row in self._R) for i in range(3))
        self._t = tuple(float(x) for x in placement.p_device_board_m)
        # the IK's joint ranges with its tolerance, as floats
        tol = 1e-12
        self._ik_limits = tuple(float(v) for v in (
            geometry.base_limits_rad[0] - tol, geometry.base_limits_rad[1] + tol,
            geometry.shoulder_limits_rad[0] - tol, geometry.shoulder_limits_rad[1] + tol,
            geometry.elbow_limits_rad[0] - tol, geometry.elbow_limits_rad[1] + tol))
        # R row-major, t, l1, l2: what the compiled sample_arrays computes fk with
        self._sample_ctx = np.array([*(x for row in self._R for x in row), *self._t, l1, l2])

    # -- construction ----------------------------------------------------------
    def scaled(self, mass_scale: float, inertia_scale: float) -> TouchModel:
        """A copy with every mass × ``mass_scale`` and every rotational inertia
        (about the centres of mass) × ``inertia_scale`` (the sim's plant error)."""
        return TouchModel(self.inertia.scaled(mass_scale, inertia_scale), self.geometry,
                          self.placement, gripper=self.gripper, gravity_m_s2=self.gravity_m_s2)

    @property
    def lower_mass_kg(self) -> float:
        """Mass of the lower body as the dynamics see it (with the gripper if any), kg."""
        return self._m2

    @property
    def lower_com_m(self) -> float:
        """Centre of mass of the lower body from the elbow (with the gripper if any), m."""
        return self._c2

    # -- kinematics (board frame) ------------------------------------------------
    def sample_constants(self) -> np.ndarray:
        """The 14 constants fk computes with in the compiled kernels (R_device_board
        row-major, the device-frame offset t, l1, l2), a new float64 array."""
        return self._sample_ctx.copy()

    def sample_arrays(self, q_rad: Sequence[float], qd_rad_s: Sequence[float]
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A simulated sample's arrays from floats: ``(q, qd, gimbal, p)``, four new (3,)
        float64 arrays, q and qd of the given values, gimbal zero, ``p = fk(q)``. In
        the compiled kernel when it is built (``drivers/touch/cmodel.c``: one call for
        the four arrays and fk's expressions, the same bits), else four arrays and
        :meth:`fk`."""
        ck = _CMODEL
        if ck is not None:
            return ck.state_arrays(self._sample_ctx, q_rad[0], q_rad[1], q_rad[2],
                                   qd_rad_s[0], qd_rad_s[1], qd_rad_s[2])
        q = np.array(q_rad, dtype=float)
        return q, np.array(qd_rad_s, dtype=float), np.zeros(3), self.fk(q)

    def fk(self, q_rad: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Tool position in the board frame (3,), m, of joint angles (3,), rad."""
        q1, q2, q3 = _floats3(q_rad, "q_rad")
        l1, l2 = self._l1, self._l2
        r = l1 * math.cos(q2) + l2 * math.sin(q3)
        tx, ty, tz = self._t
        dx = -r * math.sin(q1) - tx
        dy = l1 * math.sin(q2) - l2 * math.cos(q3) + l2 - ty
        dz = r * math.cos(q1) - l1 - tz
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._R
        o = _out3(out)
        # p_board = R^T (p_device − t)
        o[0] = r00 * dx + r10 * dy + r20 * dz
        o[1] = r01 * dx + r11 * dy + r21 * dz
        o[2] = r02 * dx + r12 * dy + r22 * dz
        return o

    def ik(self, p_board_m: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Joint angles (3,), rad, placing the tool at a board-frame point (3,), m.

        The Touch's branch (base facing the point, elbow up), as
        :func:`touch_kinematics.ik`. Raises ValueError (with that function's
        message) if the point is out of reach, on the base axis or only
        reachable outside the joint limits.
        """
        q1, q2, q3 = self._ik_floats(_floats3(p_board_m, "p_board_m"))
        o = _out3(out)
        o[0], o[1], o[2] = q1, q2, q3
        return o

    def _ik_floats(self, b: list[float]) -> tuple[float, float, float]:
        """:meth:`ik` of a board-frame point given as three floats, as floats (raises as ik)."""
        bx, by, bz = b
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._R
        tx, ty, tz = self._t
        px = r00 * bx + r01 * by + r02 * bz + tx
        py = r10 * bx + r11 * by + r12 * bz + ty
        pz = r20 * bx + r21 * by + r22 * bz + tz
        l1, l2 = self._l1, self._l2
        hx, hz = -px, pz + l1
        # sqrt of the sum of squares, not math.hypot: Python's hypot is its own
        # algorithm (not libm's), which compiled code could not reproduce to the
        # bit; at the arm's scale (|h| ~ 0.1 m) the two agree within an ulp or two
        r = math.sqrt(hx * hx + hz * hz)
        yv = py - l2
        c = (r * r + yv * yv - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
        ok = r >= 1e-9 and abs(c) <= 1.0 + 1e-12 and math.isfinite(c)
        if ok:
            q1 = math.atan2(hx, hz)
            delta = -math.acos(min(1.0, max(-1.0, c)))
            q2 = math.atan2(yv, r) - math.atan2(l2 * math.sin(delta), l1 + l2 * math.cos(delta))
            q3 = q2 + delta + 0.5 * math.pi
            e = q3 - q2
            b0, b1, s0, s1, e0, e1 = self._ik_limits
            ok = b0 <= q1 <= b1 and s0 <= q2 <= s1 and e0 <= e <= e1
        if not ok:
            # The slow reference path raises with the detailed message.
            tk.ik(np.array([px, py, pz]), self.geometry)
            raise ValueError(f"point {[bx, by, bz]} m (board frame) is not reachable")
        return q1, q2, q3

    def ik_jacobian_rows(self, p_board_m: np.ndarray) -> tuple[tuple[float, float, float], list[list[float]],
                                                               tuple[float, ...]]:
        """The joint reference's per-tick kinematics in one call: ``q = ik(p_board_m)``
        as three floats, :meth:`jacobian_rows` of that q, and the sines of q for
        :meth:`jacobian_dot_trig_rows` (an opaque tuple). The same expressions as
        those methods, so the same bits; q is neither written to an array nor read
        back, and its sines are taken once for both Jacobians. Raises as :meth:`ik`."""
        q = self._ik_floats(_floats3(p_board_m, "p_board_m"))
        q1, q2, q3 = q
        c2, s3 = math.cos(q2), math.sin(q3)
        trig = (math.sin(q1), math.cos(q1), math.sin(q2), c2, s3, math.cos(q3), self._l1 * c2 + self._l2 * s3)
        return q, self._jacobian_trig_rows(trig), trig

    def kernel_constants(self) -> dict[str, tuple[float, ...]]:
        """The constants the compiled tick kernels (:mod:`reflexd.skills.kernels`)
        compute this model with, as floats: ``kinematics`` (R_device_board row-major,
        the device-frame offset t, l1, l2 and the IK's six joint-range bounds with
        their tolerance: what :meth:`ik_jacobian_rows` and
        :meth:`jacobian_dot_trig_rows` use) and ``dynamics`` (l1 and the lower body's
        centre of mass and mass, then the constant pieces of M, C and G of
        :meth:`dynamics_rows`: k11, a2, b3, m22, m33, k23, g2, g3)."""
        R = tuple(x for row in self._R for x in row)
        return {"kinematics": (*R, *self._t, self._l1, self._l2, *self._ik_limits),
                "dynamics": (self._l1, self._c2, self._m2, self._k11, self._a2, self._b3, self._m22,
                             self._m33, self._k23, self._g2, self._g3)}

    def jacobian(self, q_rad: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """(3, 3) d p_board / d q: row i board axis i (m), column j joint j (per rad).
        A new array (``out`` None) comes from the compiled kernel when it is built
        (``drivers/touch/cmodel.c``, the same expressions, so the same bits)."""
        ck = _CMODEL
        if ck is not None and out is None:
            q1, q2, q3 = _floats3(q_rad, "q_rad")
            return ck.jacobian(self._sample_ctx, q1, q2, q3)
        return _write33(self.jacobian_rows(q_rad), out)

    def jacobian_rows(self, q_rad: np.ndarray) -> list[list[float]]:
        """:meth:`jacobian` as rows of Python floats (the same bits; no array written)."""
        return self._jacobian_trig_rows(self._trig(q_rad))

    def _jacobian_trig_rows(self, trig: tuple[float, ...]) -> list[list[float]]:
        """:meth:`jacobian_rows` from :meth:`_trig`'s tuple."""
        l1, l2 = self._l1, self._l2
        s1, c1, s2, c2, s3, c3, r = trig
        # Device-frame Jacobian (touch_kinematics.jacobian), rows x, y, z.
        j = ((-r * c1, l1 * s2 * s1, -l2 * c3 * s1),
             (0.0, l1 * c2, l2 * s3),
             (-r * s1, -l1 * s2 * c1, l2 * c3 * c1))
        return self._rotate_rows(j)

    def jacobian_dot(self, q_rad: np.ndarray, qd_rad_s: np.ndarray,
                     out: np.ndarray | None = None) -> np.ndarray:
        """(3, 3) time derivative of :meth:`jacobian` along ``qd_rad_s`` (3,), m/(rad s).

        For the joint reference ``qdd = J⁻¹ (a − J̇ q̇)``.
        """
        return _write33(self.jacobian_dot_rows(q_rad, qd_rad_s), out)

    def jacobian_dot_rows(self, q_rad: np.ndarray, qd_rad_s: np.ndarray) -> list[list[float]]:
        """:meth:`jacobian_dot` as rows of Python floats (the same bits; no array written)."""
        trig = self._trig(q_rad)
        w1, w2, w3 = _floats3(qd_rad_s, "qd_rad_s")
        return self.jacobian_dot_trig_rows(trig, w1, w2, w3)

    def jacobian_dot_trig_rows(self, trig: tuple[float, ...], w1: float, w2: float,
                               w3: float) -> list[list[float]]:
        """:meth:`jacobian_dot_rows` of the q whose sines ``trig`` holds (from
        :meth:`ik_jacobian_rows`) and of qd = (w1, w2, w3) floats: the same bits."""
        s1, c1, s2, c2, s3, c3, r = trig
        l1, l2 = self._l1, self._l2
        rd = -l1 * s2 * w2 + l2 * c3 * w3
        j = ((-rd * c1 + r * s1 * w1, l1 * (c2 * s1 * w2 + s2 * c1 * w1),
              l2 * (s3 * s1 * w3 - c3 * c1 * w1)),
             (0.0, -l1 * s2 * w2, l2 * c3 * w3),
             (-rd * s1 - r * c1 * w1, -l1 * (c2 * c1 * w2 - s2 * s1 * w1),
              -l2 * (s3 * c1 * w3 + c3 * s1 * w1)))
        return self._rotate_rows(j)

    def _trig(self, q_rad: np.ndarray) -> tuple[float, float, float, float, float, float, float]:
        """(sin q1, cos q1, sin q2, cos q2, sin q3, cos q3, r) of ``q_rad`` (3,), where
        ``r = l1 cos q2 + l2 sin q3`` (m) is the tip's distance from the yaw axis."""
        q1, q2, q3 = _floats3(q_rad, "q_rad")
        c2, s3 = math.cos(q2), math.sin(q3)
        return (math.sin(q1), math.cos(q1), math.sin(q2), c2, s3, math.cos(q3), self._l1 * c2 + self._l2 * s3)

    def _rotate_rows(self, j: tuple[tuple[float, float, float], ...]) -> list[list[float]]:
        """R^T @ j for a device-frame (3, 3) j given as nested tuples, as rows."""
        (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = j
        (a, b, c), (d, e, f), (g, h, i) = self._RT
        return [[a * j00 + b * j10 + c * j20, a * j01 + b * j11 + c * j21, a * j02 + b * j12 + c * j22],
                [d * j00 + e * j10 + f * j20, d * j01 + e * j11 + f * j21, d * j02 + e * j12 + f * j22],
                [g * j00 + h * j10 + i * j20, g * j01 + h * j11 + i * j21, g * j02 + h * j12 + i * j22]]

    # -- dynamics (device joints) ------------------------------------------------
    def mass_matrix(self, q_rad: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """M(q) (3, 3), kg m², symmetric positive definite."""
        _, q2, q3 = _floats3(q_rad, "q_rad")
        c2, s3 = math.cos(q2), math.sin(q3)
        r = self._l1 * c2 + self._c2 * s3
        m11 = self._k11 + self._a2 * c2 * c2 + self._b3 * s3 * s3 + self._m2 * r * r
        m23 = self._k23 * math.sin(q3 - q2)
        o = _out33(out)
        o[0, 0], o[0, 1], o[0, 2] = m11, 0.0, 0.0
        o[1, 0], o[1, 1], o[1, 2] = 0.0, self._m22, m23
        o[2, 0], o[2, 1], o[2, 2] = 0.0, m23, self._m33
        return o

    def _h(self, q2: float, q3: float) -> tuple[float, float, float]:
        """(h2, h3, d) of the module docstring."""
        s2, c2 = math.sin(q2), math.cos(q2)
        s3, c3 = math.sin(q3), math.cos(q3)
        r = self._l1 * c2 + self._c2 * s3
        h2 = -self._a2 * s2 * c2 - self._m2 * self._l1 * r * s2
        h3 = self._b3 * s3 * c3 + self._m2 * self._c2 * r * c3
        return h2, h3, self._k23 * math.cos(q3 - q2)

    def coriolis(self, q_rad: np.ndarray, qd_rad_s: np.ndarray,
                 out: np.ndarray | None = None) -> np.ndarray:
        """C(q, q̇) (3, 3), kg m²/s, from the Christoffel symbols (Ṁ − 2C skew)."""
        _, q2, q3 = _floats3(q_rad, "q_rad")
        w1, w2, w3 = _floats3(qd_rad_s, "qd_rad_s")
        h2, h3, d = self._h(q2, q3)
        o = _out33(out)
        o[0, 0], o[0, 1], o[0, 2] = h2 * w2 + h3 * w3, h2 * w1, h3 * w1
        o[1, 0], o[1, 1], o[1, 2] = -h2 * w1, 0.0, d * w3
        o[2, 0], o[2, 1], o[2, 2] = -h3 * w1, -d * w2, 0.0
        return o

    def dynamics_rows(self, q_rad: np.ndarray, qd_rad_s: np.ndarray
                      ) -> tuple[list[list[float]], list[list[float]], list[float]]:
        """(M(q), C(q, q̇), G(q)) as rows of Python floats: the numbers
        :meth:`mass_matrix`, :meth:`coriolis` and :meth:`gravity` write (the same
        expressions, so the same bits), from one reading of the inputs and one
        set of sines. The control law's per-tick call (a law finds it by name,
        see :class:`~reflexd.skills.impedance.DynamicsModel`): no array is written."""
        _, q2, q3 = _floats3(q_rad, "q_rad")
        w1, w2, w3 = _floats3(qd_rad_s, "qd_rad_s")
        s2, c2 = math.sin(q2), math.cos(q2)
        s3, c3 = math.sin(q3), math.cos(q3)
        r = self._l1 * c2 + self._c2 * s3
        m11 = self._k11 + self._a2 * c2 * c2 + self._b3 * s3 * s3 + self._m2 * r * r
        m23 = self._k23 * math.sin(q3 - q2)
        h2 = -self._a2 * s2 * c2 - self._m2 * self._l1 * r * s2
        h3 = self._b3 * s3 * c3 + self._m2 * self._c2 * r * c3
        d = self._k23 * math.cos(q3 - q2)
        return ([[m11, 0.0, 0.0], [0.0, self._m22, m23], [0.0, m23, self._m33]],
                [[h2 * w2 + h3 * w3, h2 * w1, h3 * w1], [-h2 * w1, 0.0, d * w3], [-h3 * w1, -d * w2, 0.0]],
                [0.0, self._g2 * c2, self._g3 * s3])

    def gravity(self, q_rad: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """G(q) (3,), N m: the torques that hold the arm against gravity."""
        _, q2, q3 = _floats3(q_rad, "q_rad")
        o = _out3(out)
        o[0], o[1], o[2] = 0.0, self._g2 * math.cos(q2), self._g3 * math.sin(q3)
        return o

    def potential_energy_j(self, q_rad: np.ndarray) -> float:
        """Gravitational potential energy, J, up to a constant (G = ∂V/∂q)."""
        _, q2, q3 = _floats3(q_rad, "q_rad")
        return self._g2 * math.sin(q2) - self._g3 * math.cos(q3)

    def inverse_dynamics(self, q_rad: np.ndarray, qd_rad_s: np.ndarray, qdd_rad_s2: np.ndarray,
                         out: np.ndarray | None = None) -> np.ndarray:
        """tau = M q̈ + C q̇ + G (3,), N m."""
        _, q2, q3 = _floats3(q_rad, "q_rad")
        w1, w2, w3 = _floats3(qd_rad_s, "qd_rad_s")
        a1, a2, a3 = _floats3(qdd_rad_s2, "qdd_rad_s2")
        c2, s3 = math.cos(q2), math.sin(q3)
        r = self._l1 * c2 + self._c2 * s3
        m11 = self._k11 + self._a2 * c2 * c2 + self._b3 * s3 * s3 + self._m2 * r * r
        m23 = self._k23 * math.sin(q3 - q2)
        h2, h3, d = self._h(q2, q3)
        o = _out3(out)
        o[0] = m11 * a1 + 2.0 * w1 * (h2 * w2 + h3 * w3)
        o[1] = self._m22 * a2 + m23 * a3 - h2 * w1 * w1 + d * w3 * w3 + self._g2 * c2
        o[2] = m23 * a2 + self._m33 * a3 - h3 * w1 * w1 - d * w2 * w2 + self._g3 * s3
        return o

    def forward_dynamics(self, q_rad: np.ndarray, qd_rad_s: np.ndarray,
                         tau_nm: np.ndarray) -> np.ndarray:
        """q̈ = M⁻¹ (tau − C q̇ − G) (3,), rad/s²."""
        bias = self.inverse_dynamics(q_rad, qd_rad_s, np.zeros(3))
        return np.linalg.solve(self.mass_matrix(q_rad), np.asarray(tau_nm, dtype=float) - bias)

    def __repr__(self) -> str:
        return (f"TouchModel(gripper={self.gripper}, lower body {self._m2:.4g} kg "
                f"at {self._c2:.4g} m, placement={self.placement.p_device_board_m})")
