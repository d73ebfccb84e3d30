"""Cartesian reference -> joint reference through the arm's kinematics.

For a tool reference p_d(t), v_d, a_d (board frame)::

    q_d = IK(p_d),   qd_d = J(q_d)^-1 v_d,   qdd_d = J(q_d)^-1 (a_d - Jdot(q_d, qd_d) qd_d)

which is what differentiating p_d = FK(q_d) twice gives, so the three are
consistent. The IK is the arm's closed form (the Touch's elbow-up branch);
a point it cannot reach raises ValueError from the model, and a Jacobian
closer to singular than ``min_abs_det`` raises ValueError here: the caller
(the control loop) must stop safely rather than command a huge joint rate.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

__all__ = ["KinematicModel", "JointReference"]


class KinematicModel(Protocol):
    def ik(self, p_board_m: np.ndarray) -> np.ndarray: ...

    def jacobian(self, q_rad: np.ndarray) -> np.ndarray: ...

    def jacobian_dot(self, q_rad: np.ndarray, qd_rad_s: np.ndarray) -> np.ndarray: ...


class JointReference:
    """Joint reference from a Cartesian one, one call per tick.

    Args:
        model: the arm's kinematics (ik, jacobian, jacobian_dot) in the board frame.
        min_abs_det: refuse Jacobians with |det J| below this (m^3/rad^3).

    :meth:`step` returns (q_d, qd_d, qdd_d), arrays owned by this object and
    overwritten by the next call.
    """

    def __init__(self, model: KinematicModel, min_abs_det: float = 1e-9) -> None:
        self.model = model
        self.min_abs_det = float(min_abs_det)
        self.q = np.zeros(3)
        self.qd = np.zeros(3)
        self.qdd = np.zeros(3)

    def step(self, p_m: np.ndarray, v_m_s: np.ndarray,
             a_m_s2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint reference for a tool position, velocity and acceleration (3,) each."""
        m = self.model
        self.q[:] = m.ik(p_m)
        J = m.jacobian(self.q)
        det = float(np.linalg.det(J))
        if not abs(det) >= self.min_abs_det:
            raise ValueError(f"the reference passes a kinematic singularity (|det J| = {abs(det):.3g})")
        self.qd[:] = np.linalg.solve(J, v_m_s)
        self.qdd[:] = np.linalg.solve(J, a_m_s2 - m.jacobian_dot(self.q, self.qd) @ self.qd)
        return self.q, self.qd, self.qdd
