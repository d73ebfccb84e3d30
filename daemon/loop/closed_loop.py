"""A lockstep closed loop: arm, reference, joint reference and control law,
one tick after another as fast as the arm steps, with everything logged.

This is the tick of the control daemon without its clock, supervisor and
logger: arm.read() -> reference step (position and stiffness) -> joint
reference -> law -> arm.write(). Any exception inside a tick first commands
zero torque (when the arm is still open), then propagates. Used by the control
benchmark and the closed-loop tests; the daemon's loop adds pacing, safety
checks and MCAP logging around the same tick.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from reflexd.drivers.arm import Arm
from reflexd.skills.impedance import LawTerms
from reflexd.skills.joint_reference import JointReference

__all__ = ["Law", "ClosedLoopLog", "run_closed_loop"]


class Law(Protocol):
    def step(self, q: np.ndarray, qd: np.ndarray, q_des: np.ndarray, qd_des: np.ndarray,
             qdd_des: np.ndarray, stiffness: float) -> LawTerms: ...


class _Stepper(Protocol):
    def step(self) -> np.ndarray: ...


@dataclass
class ClosedLoopLog:
    """What every tick saw and did (arrays with one row per tick).

    Attributes:
        t_s: (n,) arm sample times, s.
        p_m, p_ref_m: (n, 3) measured and reference tool positions, board frame, m.
        q_rad, q_ref_rad, qd_rad_s, qd_ref_rad_s: (n, 3) joint states and references.
        tau_nm, tau_unclamped_nm, tau_e_hat_nm: (n, 3) law outputs, N m.
        saturated: (n,) any joint at the clamp.
        stiffness: (n,) the stiffness factor used.
        v_lyapunov: (n,) V = r^T M r from the law (0 for laws without it).
        tick_us: (n,) cost of read + reference + law, us; write_us: (n,) cost of write, us.
    """

    t_s: np.ndarray
    p_m: np.ndarray
    p_ref_m: np.ndarray
    q_rad: np.ndarray
    q_ref_rad: np.ndarray
    qd_rad_s: np.ndarray
    qd_ref_rad_s: np.ndarray
    tau_nm: np.ndarray
    tau_unclamped_nm: np.ndarray
    tau_e_hat_nm: np.ndarray
    saturated: np.ndarray
    stiffness: np.ndarray
    v_lyapunov: np.ndarray
    tick_us: np.ndarray
    write_us: np.ndarray

    @property
    def error_m(self) -> np.ndarray:
        """(n,) tool tracking error |p - p_ref|, m."""
        return np.linalg.norm(self.p_m - self.p_ref_m, axis=1)


def run_closed_loop(arm: Arm, law: Law, position: _Stepper, stiffness: _Stepper,
                    joint_reference: JointReference, n_ticks: int) -> ClosedLoopLog:
    """Run ``n_ticks`` ticks on an open arm and return the log.

    ``position.step()`` returns (3, 3) rows position, velocity, acceleration of
    the tool reference; ``stiffness.step()`` a (3, 1) array whose [0, 0] is X^sf.
    """
    n = int(n_ticks)
    z3 = lambda: np.zeros((n, 3))  # noqa: E731
    log = ClosedLoopLog(np.zeros(n), z3(), z3(), z3(), z3(), z3(), z3(), z3(), z3(), z3(),
                        np.zeros(n, dtype=bool), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n))
    clock = time.perf_counter_ns
    try:
        for i in range(n):
            t0 = clock()
            s = arm.read()
            ref = position.step()
            x_sf = float(stiffness.step()[0, 0])
            q_des, qd_des, qdd_des = joint_reference.step(ref[0], ref[1], ref[2])
            terms = law.step(s.q_rad, s.qd_rad_s, q_des, qd_des, qdd_des, x_sf)
            t1 = clock()
            arm.write(terms.tau_nm)
            t2 = clock()
            log.t_s[i] = s.stamp_ns * 1e-9
            log.p_m[i] = s.p_board_tool_m
            log.p_ref_m[i] = ref[0]
            log.q_rad[i] = s.q_rad
            log.q_ref_rad[i] = q_des
            log.qd_rad_s[i] = s.qd_rad_s
            log.qd_ref_rad_s[i] = qd_des
            log.tau_nm[i] = terms.tau_nm
            log.tau_unclamped_nm[i] = terms.tau_unclamped_nm
            log.tau_e_hat_nm[i] = terms.tau_e_hat_nm
            log.saturated[i] = bool(terms.saturated.any())
            log.stiffness[i] = x_sf
            log.v_lyapunov[i] = terms.v_lyapunov
            log.tick_us[i] = (t1 - t0) / 1e3
            log.write_us[i] = (t2 - t1) / 1e3
    except BaseException:
        # libfranka's rule: stop the motion, then re-raise
        if arm.is_open:
            arm.write(np.zeros(3))
        raise
    return log
