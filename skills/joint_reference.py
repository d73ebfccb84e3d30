"""Cartesian reference -> joint reference through the arm's kinematics.

For a tool reference p_d(t), v_d, a_d (board frame)::

    q_d = IK(p_d),   qd_d = J(q_d)^-1 v_d,   qdd_d = J(q_d)^-1 (a_d - Jdot(q_d, qd_d) qd_d)

which is what differentiating p_d = FK(q_d) twice gives, so the three are
consistent. The IK is the arm's closed form (the Touch's elbow-up branch);
a point it cannot reach raises ValueError from the model, and a Jacobian
closer to singular than ``min_abs_det`` raises ValueError here: the caller
(the control loop) must stop safely rather than command a huge joint rate.

Kernels. For the Touch's model (one with ``kernel_constants``) the per-tick
arithmetic runs in the compiled kernel when it is built (:mod:`reflexd.skills.kernels`),
else, and for any other model, in the Python float code of :meth:`JointReference.step`:
the same expressions, so the same bits. On a point the compiled kernel refuses
the Python code runs, and raises with its message.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from reflexd.skills import kernels

__all__ = ["KinematicModel", "JointReference"]


class KinematicModel(Protocol):
    """The arm's kinematics in the board frame. A model may also offer
    ``jacobian_rows(q)`` and ``jacobian_dot_rows(q, qd)``, the same numbers as
    rows of Python floats (nested lists); :class:`JointReference` then calls
    them instead (no array written and read back), and must get the same bits.

    A model may offer, beyond those, ``ik_jacobian_rows(p)`` -> (q as three floats,
    J(q) rows, an opaque tuple of q's sines) and ``jacobian_dot_trig_rows(that tuple,
    qd0, qd1, qd2)`` -> Jdot rows, the same numbers again from one reading of the
    point and one set of sines (both or neither); :class:`JointReference` then uses
    those."""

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
        self._model = model
        self.min_abs_det = float(min_abs_det)
        # q, qd, qdd are the rows of one buffer, which the compiled kernel writes
        self._out = np.zeros((3, 3))
        self.q, self.qd, self.qdd = self._out[0], self._out[1], self._out[2]
        self._rows = np.zeros((3, 3))
        constants = getattr(model, "kernel_constants", None)
        self._ck = kernels.compiled() if constants is not None else None
        if self._ck is not None:
            self._ctx = np.array([*constants()["kinematics"], self.min_abs_det], dtype=float)
        self._ck_step = self._ck.joint_reference if self._ck is not None else None

    @property
    def model(self) -> KinematicModel:
        """The arm's kinematics (fixed at construction: the compiled kernel holds its constants)."""
        return self._model

    @property
    def kernel(self) -> str:
        """``"c"`` when this reference runs the compiled kernel, else ``"python"``."""
        return "c" if self._ck is not None else "python"

    def step_rows(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`step` of a (3, 3) reference whose rows are position, velocity and
        acceleration (the tick's reference stepper's output): the same result, with
        the rows passed to the compiled kernel as they are."""
        ck = self._ck_step
        if ck is not None and type(rows) is np.ndarray:
            try:
                code = ck(self._ctx, rows, self._out)
            except (TypeError, ValueError):  # not a C-contiguous float64 (3, 3): the general path
                code = -1
            if code == 0:
                return self.q, self.qd, self.qdd
        return self.step(rows[0], rows[1], rows[2])

    def step(self, p_m: np.ndarray, v_m_s: np.ndarray,
             a_m_s2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint reference for a tool position, velocity and acceleration (3,) each.

        Raises ValueError from the model's IK for a point it cannot reach, and
        for a Jacobian with |det J| below ``min_abs_det`` (nothing is written
        to qd and qdd then).

        The two solves are the adjugate of J over its determinant (Cramer's
        rule, on floats): for the 3x3 J of a reference that passed the
        determinant check this agrees with an LU solve to a few ulps times
        J's condition number, and costs a fraction of numpy's per-call time.
        """
        ck = self._ck_step
        if ck is not None:
            rows = self._rows
            rows[0], rows[1], rows[2] = p_m, v_m_s, a_m_s2
            if ck(self._ctx, rows, self._out) == 0:
                return self.q, self.qd, self.qdd
            # refused (out of reach, singular, not finite): the Python code raises with the reason
        m = self._model
        q = self.q
        fused = getattr(m, "ik_jacobian_rows", None)
        if fused is not None:
            (q0, q1, q2), J, trig = fused(p_m)
            q[0], q[1], q[2] = q0, q1, q2
        else:
            trig = None
            q[:] = m.ik(p_m)
            rows = getattr(m, "jacobian_rows", None)
            J = rows(q) if rows is not None else _rows33(m.jacobian(q))
        (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = J
        # cofactors of the first row, then det J along it
        k00 = j11 * j22 - j12 * j21
        k01 = j12 * j20 - j10 * j22
        k02 = j10 * j21 - j11 * j20
        det = j00 * k00 + j01 * k01 + j02 * k02
        if not abs(det) >= self.min_abs_det:
            raise ValueError(f"the reference passes a kinematic singularity (|det J| = {abs(det):.3g})")
        # J^-1 = adj(J) / det, adj(J) the transposed cofactor matrix
        k10 = j02 * j21 - j01 * j22
        k11 = j00 * j22 - j02 * j20
        k12 = j01 * j20 - j00 * j21
        k20 = j01 * j12 - j02 * j11
        k21 = j02 * j10 - j00 * j12
        k22 = j00 * j11 - j01 * j10
        b0, b1, b2 = _floats3(v_m_s)
        x0 = (k00 * b0 + k10 * b1 + k20 * b2) / det
        x1 = (k01 * b0 + k11 * b1 + k21 * b2) / det
        x2 = (k02 * b0 + k12 * b1 + k22 * b2) / det
        qd = self.qd
        qd[0], qd[1], qd[2] = x0, x1, x2
        if trig is not None:
            Jd = m.jacobian_dot_trig_rows(trig, x0, x1, x2)
        else:
            rows = getattr(m, "jacobian_dot_rows", None)
            Jd = rows(q, qd) if rows is not None else _rows33(m.jacobian_dot(q, qd))
        (d00, d01, d02), (d10, d11, d12), (d20, d21, d22) = Jd
        a0, a1, a2 = _floats3(a_m_s2)
        b0 = a0 - (d00 * x0 + d01 * x1 + d02 * x2)
        b1 = a1 - (d10 * x0 + d11 * x1 + d12 * x2)
        b2 = a2 - (d20 * x0 + d21 * x1 + d22 * x2)
        qdd = self.qdd
        qdd[0] = (k00 * b0 + k10 * b1 + k20 * b2) / det
        qdd[1] = (k01 * b0 + k11 * b1 + k21 * b2) / det
        qdd[2] = (k02 * b0 + k12 * b1 + k22 * b2) / det
        return q, qd, qdd


def _floats3(a: np.ndarray) -> list[float]:
    """A (3,) input as three Python numbers (``tolist`` for an ndarray)."""
    if type(a) is np.ndarray:
        return a.tolist()
    return [float(a[0]), float(a[1]), float(a[2])]


def _rows33(a: np.ndarray) -> list[list[float]]:
    """A (3, 3) matrix as rows of Python numbers."""
    if type(a) is not np.ndarray:
        a = np.asarray(a, dtype=float)
    return a.tolist()
