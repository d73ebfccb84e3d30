"""A lockstep closed loop for benchmarks and tests: the daemon's
:class:`~reflexd.daemon.loop.tick.Tick` stepped ``n`` times on an open arm with
any :class:`~reflexd.daemon.loop.tick.Law`, every tick kept in arrays.

The tick is the daemon's own (reference, joint reference, law, supervisor,
write), with its safety behaviour: the supervisor checks every command and
an exception inside a tick commands the supervisor's safe torque before it
propagates. What it leaves out is the daemon's housekeeping: pacing by a wall
clock, the MCAP log and the control socket.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reflexd.daemon.loop.clock import LockstepClock, Pacer
from reflexd.daemon.loop.tick import Law, Reference, Stepper, Tick
from reflexd.daemon.safety.supervisor import Supervisor
from reflexd.daemon.safety.types import SupervisorConfig
from reflexd.drivers.arm import Arm
from reflexd.skills.joint_reference import JointReference

__all__ = ["ClosedLoopLog", "run_closed_loop"]


@dataclass
class ClosedLoopLog:
    """What every tick saw and did (arrays with one row per tick).

    Attributes:
        t_s: (n,) arm sample times, s.
        p_m, p_ref_m: (n, 3) measured and reference tool positions, board frame, m.
        q_rad, q_ref_rad, qd_rad_s, qd_ref_rad_s: (n, 3) joint states and references.
        tau_nm, tau_unclamped_nm, tau_e_hat_nm: (n, 3) the torque written and the
            law's unclamped output and time-delay estimate, N m.
        saturated: (n,) any joint at the clamp.
        stiffness: (n,) the stiffness factor used.
        v_lyapunov: (n,) V = r^T M r from the law (0 for laws without it).
        tick_us: (n,) cost of the tick up to the write (read, reference, law,
            supervisor), us; write_us: (n,) cost of the write, us.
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

    @classmethod
    def zeros(cls, n: int) -> ClosedLoopLog:
        vectors = {name: np.zeros((n, 3)) for name in ("p_m", "p_ref_m", "q_rad", "q_ref_rad", "qd_rad_s",
                                                       "qd_ref_rad_s", "tau_nm", "tau_unclamped_nm",
                                                       "tau_e_hat_nm")}
        scalars = {name: np.zeros(n) for name in ("t_s", "stiffness", "v_lyapunov", "tick_us", "write_us")}
        return cls(saturated=np.zeros(n, dtype=bool), **vectors, **scalars)

    @property
    def error_m(self) -> np.ndarray:
        """(n,) tool tracking error |p - p_ref|, m."""
        return np.linalg.norm(self.p_m - self.p_ref_m, axis=1)


def run_closed_loop(arm: Arm, law: Law, position: Stepper, stiffness: Stepper,
                    joint_reference: JointReference, n_ticks: int, *,
                    supervisor: SupervisorConfig | None = None) -> ClosedLoopLog:
    """Run ``n_ticks`` ticks on an open arm, in lockstep at the arm's period, and
    return the log.

    ``position.step()`` returns (3, 3) rows position, velocity, acceleration of
    the tool reference; ``stiffness.step()`` a (3, 1) array whose [0, 0] is
    X^sf. ``supervisor`` sets the supervisor's limits (default: its defaults).
    A supervisor that leaves RUNNING (a fault) keeps commanding its ramp; the
    run still lasts ``n_ticks``.

    Raises:
        whatever a tick raises, after the supervisor's safe torque was commanded.
    """
    n = int(n_ticks)
    log = ClosedLoopLog.zeros(n)
    sup = Supervisor(supervisor or SupervisorConfig(), arm.limits)
    tick = Tick(arm, law, sup, joint_reference=joint_reference, reference=Reference(position, stiffness, n))
    clock = LockstepClock(0)
    pacer = Pacer(clock, int(round(arm.period_s * 1e9)))
    pacer.start()
    t0 = clock.now_ns()
    tick.start(t0)
    for i in range(n):
        timing = pacer.wait()
        rec = tick.step(timing.now_ns, timing.k, timing.lateness_ns, pacer.missed_ticks)
        s, terms = rec.state, rec.terms
        log.t_s[i] = s.stamp_ns * 1e-9
        log.p_m[i] = s.p_board_tool_m
        log.p_ref_m[i] = rec.reference[0]
        log.q_rad[i] = s.q_rad
        log.q_ref_rad[i] = rec.q_ref_rad
        log.qd_rad_s[i] = s.qd_rad_s
        log.qd_ref_rad_s[i] = rec.qd_ref_rad_s
        log.tau_nm[i] = rec.tau_nm
        log.tau_unclamped_nm[i] = terms.tau_unclamped_nm
        log.tau_e_hat_nm[i] = terms.tau_e_hat_nm
        log.saturated[i] = bool(terms.saturated.any())
        log.stiffness[i] = rec.stiffness
        log.v_lyapunov[i] = terms.v_lyapunov
        log.tick_us[i] = (rec.cost_ns - rec.write_ns) / 1e3
        log.write_us[i] = rec.write_ns / 1e3
    return log
