"""The controller tick's float kernels against their numpy formulations.

The TDE law, the joint reference, the DMP stepper, the supervisor's checks and
``check_torque`` run on Python floats. Each is compared here with a numpy
reference implementation of the same formulas, kept in this file (array
arithmetic, BLAS products, ``np.linalg``), on thousands of random states and
on a closed-loop run of the simulated arm:

* bit-identical: the supervisor (commands, states, events), ``check_torque``
  (results and messages), the law's elementwise terms (e, e_dot, r, K_imp,
  saturated), the joint reference's q, and the Touch model's ``*_rows``
  methods against its ``out=`` methods;
* within 1e-12 relative (the order of floating-point operations differs: the
  unrolled 3x3 products against BLAS, Cramer's rule against LU): the law's
  torques and V, the joint reference's qd and qdd, the DMP stepper's rows.

"Relative" is normwise: the largest difference over an array, divided by the
largest magnitude in it. In the closed loop the last-bit differences of the
reference reach the plant, and V = r^T M r, quadratic in the tracking error
(a difference of nearly equal angles), is checked within 1e-11.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import numpy as np
import pytest

from reflexd.daemon.loop.closed_loop import run_closed_loop
from reflexd.daemon.safety.supervisor import Supervisor
from reflexd.daemon.safety.types import Check, State, SupervisorConfig
from reflexd.drivers.arm import check_torque
from reflexd.drivers.errors import CommandRejected
from reflexd.drivers.touch.inertia import TOUCH_LIMITS
from reflexd.drivers.touch.model import TouchModel
from reflexd.drivers.types import ArmState
from reflexd.sim_backend.arm import SimArm
from reflexd.sim_backend.arm_config import SimArmConfig
from reflexd.skills.generalize import generalize, reference_steppers
from reflexd.skills.impedance import ImpedanceGains, TdeImpedanceLaw
from reflexd.skills.joint_reference import JointReference
from reflexd.skills.zoh import DMPStepper

REL = 1e-12
TMAX = TOUCH_LIMITS.tau_max_nm
L = 0.001
LAW_ARRAYS = ("tau_nm", "tau_unclamped_nm", "tau_e_hat_nm", "k_imp_nm_s_rad", "r_rad_s", "e_rad",
              "ed_rad_s", "saturated")
LAW_EXACT = ("k_imp_nm_s_rad", "r_rad_s", "e_rad", "ed_rad_s", "saturated")


def rel_diff(new, ref) -> float:
    """max |new - ref| / max |ref| (0 when both are zero)."""
    new, ref = np.asarray(new, dtype=float), np.asarray(ref, dtype=float)
    d = float(np.max(np.abs(new - ref)))
    scale = float(np.max(np.abs(ref)))
    return d / scale if scale > 0 else d


# -- numpy reference implementations ---------------------------------------------
class _Trip(NamedTuple):
    """A failed check as the supervisor takes it (check, reason, detail)."""

    check: Check
    reason: str
    detail: dict[str, Any]


class NumpyLaw:
    """The TDE law of :mod:`reflexd.skills.impedance` in numpy arithmetic (array
    operations into buffers, np.dot for the products), the same gains and state."""

    def __init__(self, model, gains: ImpedanceGains, tau_max_nm, period_s: float, delay_ticks: int = 0):
        self.model, self.gains, self.period_s, self.delay_ticks = model, gains, float(period_s), delay_ticks
        self._tau_ring = np.zeros((delay_ticks + 1, 3))
        self._tau_i = 0
        self._ticks = 0
        tmax = np.asarray(tau_max_nm, dtype=float)
        self._tmax, self._ntmax = tmax.copy(), -tmax
        self._ks = np.broadcast_to(np.asarray(gains.ks_nm_s_rad, dtype=float), (3,)).copy()
        self._ge = float(gains.gamma * gains.eps_nm)
        self._alpha_m = float(gains.inertia_gain) if gains.tde else 1.0
        self._kc = (None if gains.tde_bound_nm is None else
                    np.broadcast_to(np.asarray(gains.tde_bound_nm, dtype=float), (3,)).copy())
        self._bound = np.zeros(3)
        self._kt = np.broadcast_to(np.asarray(gains.tde_track_bound_nm, dtype=float), (3,)).copy()
        self._e_on, self._e_off = (float(v) for v in gains.tde_block_error_rad)
        self._beta_b = 1.0 - math.exp(-2.0 * math.pi * gains.tde_bound_cutoff_hz * period_s)
        self._ext_slow = np.zeros(3)
        self._qdd_des_prev = np.zeros(3)
        self._k = float(gains.k_per_s)
        c = gains.accel_cutoff_hz
        self._alpha = 1.0 if c is None else 1.0 - math.exp(-2.0 * math.pi * c * period_s)
        self.terms = TdeImpedanceLaw(model, gains, tau_max_nm, period_s, delay_ticks).terms
        self._M, self._Mp = np.zeros((3, 3)), np.zeros((3, 3))
        self._C, self._Cp = np.zeros((3, 3)), np.zeros((3, 3))
        self._G, self._Gp = np.zeros(3), np.zeros(3)
        self._qd_prev = np.zeros(3)
        self._qdd_f = np.zeros(3)
        self._v1, self._v2 = np.zeros(3), np.zeros(3)
        self._have_prev = False

    def reset(self):
        self._have_prev = False
        self._qdd_f[:] = 0.0
        self._ext_slow[:] = 0.0
        self._tau_ring[:] = 0.0
        self._tau_i = 0
        self._ticks = 0

    def _limit_external(self, th, stiffness, e):
        c, slow, b, v = self._v1, self._ext_slow, self._bound, self._v2
        en = math.sqrt(float(e[0]) ** 2 + float(e[1]) ** 2 + float(e[2]) ** 2)
        if en <= self._e_on:
            w = 1.0
        elif en >= self._e_off:
            w = 0.0
        else:
            u = (en - self._e_on) / (self._e_off - self._e_on)
            w = 1.0 - u * u * u * (u * (6.0 * u - 15.0) + 10.0)
        np.dot(self._Mp, self._qdd_des_prev, out=c)
        c *= 1.0 - self._alpha_m
        np.subtract(th, c, out=v)
        v -= slow
        v *= self._beta_b
        slow += v
        np.multiply(self._kt, w, out=b)
        b += self._kc
        b *= stiffness
        np.minimum(slow, b, out=v)
        b *= -1.0
        np.maximum(v, b, out=v)
        np.subtract(slow, v, out=v)
        th -= v

    def step(self, q, qd, q_des, qd_des, qdd_des, stiffness):
        t = self.terms
        if not (math.isfinite(stiffness) and stiffness > 0):
            raise ValueError(f"stiffness must be finite and > 0, got {stiffness!r}")
        for name, a in (("q", q), ("qd", qd), ("q_des", q_des), ("qd_des", qd_des), ("qdd_des", qdd_des)):
            if not (math.isfinite(a[0]) and math.isfinite(a[1]) and math.isfinite(a[2])):
                raise ValueError(f"{name} is not finite: {a!r}")
        m = self.model
        M, C, G = self._M, self._C, self._G
        m.mass_matrix(q, out=M)
        m.coriolis(q, qd, out=C)
        m.gravity(q, out=G)
        e, ed, r, v1, v2 = t.e_rad, t.ed_rad_s, t.r_rad_s, self._v1, self._v2
        k = self._k
        np.subtract(q_des, q, out=e)
        np.subtract(qd_des, qd, out=ed)
        np.multiply(e, k, out=r)
        r += ed
        np.multiply(ed, k, out=v1)
        v1 += qdd_des
        tau = t.tau_unclamped_nm
        np.dot(M, v1, out=tau)
        am = self._alpha_m
        if am != 1.0:
            tau *= am
        np.multiply(e, k, out=v1)
        v1 += qd_des
        np.dot(C, v1, out=v2)
        tau += v2
        tau += G
        th = t.tau_e_hat_nm
        if self.gains.tde and self._have_prev and self._ticks > self.delay_ticks:
            np.subtract(qd, self._qd_prev, out=v1)
            v1 *= 1.0 / self.period_s
            qf = self._qdd_f
            v1 -= qf
            v1 *= self._alpha
            qf += v1
            np.dot(self._Mp, qf, out=th)
            if am != 1.0:
                th *= am
            np.dot(self._Cp, self._qd_prev, out=v2)
            th += v2
            th += self._Gp
            np.subtract(self._tau_ring[self._tau_i], th, out=th)
            if self._kc is not None:
                self._limit_external(th, stiffness, e)
            tau += th
        else:
            th[:] = 0.0
        kimp = t.k_imp_nm_s_rad
        ge = self._ge
        phi = self.gains.phi_rad_s
        boundary = self.gains.law == "boundary"
        for i in range(3):
            ri = float(r[i])
            ai = abs(ri)
            kx = float(self._ks[i]) * stiffness
            if boundary:
                floor = ge if ai >= phi else ge * ai / phi
                mag = max(kx * ai, floor)
            else:
                mag = max(kx * ai, ge)
            s = (ri > 0) - (ri < 0)
            ti = s * mag
            tau[i] += ti
            if ri != 0.0:
                kimp[i] = ti / ri
            else:
                kimp[i] = max(kx, ge / phi) if boundary else kx
        np.dot(M, r, out=v2)
        t.v_lyapunov = float(np.dot(r, v2))
        out = t.tau_nm
        np.clip(tau, self._ntmax, self._tmax, out=out)
        np.not_equal(out, tau, out=t.saturated)
        if not (math.isfinite(out[0]) and math.isfinite(out[1]) and math.isfinite(out[2])):
            raise ValueError(f"the law produced a non-finite torque {tau!r}")
        self._Mp, self._M = self._M, self._Mp
        self._Cp, self._C = self._C, self._Cp
        self._Gp, self._G = self._G, self._Gp
        self._qd_prev[:] = qd
        self._qdd_des_prev[:] = qdd_des
        self._tau_ring[self._tau_i] = out
        self._tau_i = (self._tau_i + 1) % self._tau_ring.shape[0]
        self._ticks += 1
        self._have_prev = True
        return t


class NumpyJointReference(JointReference):
    """The joint reference with np.linalg.det and np.linalg.solve."""

    def step(self, p_m, v_m_s, a_m_s2):
        m = self.model
        self.q[:] = m.ik(p_m)
        J = m.jacobian(self.q)
        det = float(np.linalg.det(J))
        if not abs(det) >= self.min_abs_det:
            raise ValueError(f"the reference passes a kinematic singularity (|det J| = {abs(det):.3g})")
        self.qd[:] = np.linalg.solve(J, v_m_s)
        self.qdd[:] = np.linalg.solve(J, a_m_s2 - m.jacobian_dot(self.q, self.qd) @ self.qd)
        return self.q, self.qd, self.qdd


class NumpyStepper(DMPStepper):
    """The DMP stepper's matrix products (np.dot into buffers) for every d."""

    def reset(self):
        self._S[0:2] = 0.0
        self.k = 0

    def step(self):
        k = self.k if self.k < self.n_steps else self.n_steps
        np.copyto(self._Su, self._u[k])
        np.dot(self._P, self._S, out=self._tmp)
        np.dot(self._tmp, self._RT, out=self._out)
        self._out_pos += self._origin
        np.dot(self._PG, self._S, out=self._z)
        np.copyto(self._Sx_v, self._z)
        self.k += 1
        return self._out


class NumpySupervisor(Supervisor):
    """The supervisor with its checks in numpy (np.abs, np.greater, np.isfinite)."""

    def __init__(self, config, limits):
        super().__init__(config, limits)
        self._f3 = np.zeros(3)
        self._b3 = np.zeros(3, dtype=bool)

    def _finite(self, a):
        if math.isfinite(a[0] + a[1] + a[2]):
            return True
        np.isfinite(a, out=self._b3)
        return bool(self._b3.all())

    def _any3(self):
        b = self._b3
        return bool(b[0] or b[1] or b[2])

    def _find_trip(self, now_ns, state, tau_cmd_nm, emg_last_ns, late):
        cfg = self._cfg
        for name in ("q_rad", "qd_rad_s", "gimbal_rad", "p_board_tool_m"):
            a = getattr(state, name)
            if not self._finite(a):
                j = int(np.argmin(np.isfinite(a)))
                where = f"axis {'xyz'[j]}" if name == "p_board_tool_m" else f"joint {j + 1}"
                word = "NaN" if math.isnan(a[j]) else "infinity"
                return _Trip(Check.NAN_STATE, f"{word} in arm state {name} {where}",
                             {"check": Check.NAN_STATE.value, "field": name, "index": j})
        tau = np.asarray(tau_cmd_nm)
        if tau.ndim != 1 or tau.size != 3:
            return _Trip(Check.COMMAND_SHAPE, f"command has shape {tau.shape}, expected (3,)",
                         {"check": Check.COMMAND_SHAPE.value, "shape": list(tau.shape)})
        if not self._finite(tau):
            j = int(np.argmin(np.isfinite(tau)))
            word = "NaN" if math.isnan(tau[j]) else "infinity"
            return _Trip(Check.NAN_COMMAND, f"{word} in command joint {j + 1}",
                         {"check": Check.NAN_COMMAND.value, "joint": j + 1})
        age_ns = now_ns - self._sample_ns
        if age_ns > self._arm_stale_ns:
            return _Trip(Check.ARM_STALE, f"arm state stale for {age_ns / 1e6:.3g} ms "
                         f"(limit {self._arm_stale_ns / 1e6:.3g} ms)",
                         {"check": Check.ARM_STALE.value, "age_ns": int(age_ns),
                          "limit_ns": self._arm_stale_ns})
        trip = self._numpy_over(tau, self._tau_trip, self._tau_max, Check.TORQUE, "torque", "N m")
        if trip is not None:
            return trip
        trip = self._numpy_over(state.qd_rad_s, self._qd_max, self._qd_max, Check.SPEED, "speed", "rad/s")
        if trip is not None:
            return trip
        p = state.p_board_tool_m
        np.less(p, self._ws_min, out=self._b3)
        outside = self._any3()
        if self._state is State.STOPPING:
            outside = False
        elif not outside:
            np.greater(p, self._ws_max, out=self._b3)
            outside = self._any3()
        if outside:
            j = int(np.argmax((p < self._ws_min) | (p > self._ws_max)))
            lo, hi = float(self._ws_min[j]), float(self._ws_max[j])
            return _Trip(Check.WORKSPACE, f"tool {'xyz'[j]} = {float(p[j]):.4g} m outside the workspace "
                         f"[{lo:.4g}, {hi:.4g}] m (margin included)",
                         {"check": Check.WORKSPACE.value, "axis": "xyz"[j], "value_m": float(p[j]),
                          "min_m": lo, "max_m": hi})
        trip = self._check_emg(now_ns, emg_last_ns)
        if trip is not None:
            return trip
        if self._consecutive > cfg.max_consecutive_overruns:
            return _Trip(Check.OVERRUNS, f"{self._consecutive} deadlines missed in a row "
                         f"(limit {cfg.max_consecutive_overruns})",
                         {"check": Check.OVERRUNS.value, "consecutive": self._consecutive,
                          "limit": cfg.max_consecutive_overruns})
        window = len(self._window)
        if self._window_sum > cfg.max_overrun_fraction * window:
            return _Trip(Check.OVERRUNS, f"{self._window_sum} deadlines missed over the last {window} ticks "
                         f"({100 * self._window_sum / window:.3g} %, limit "
                         f"{100 * cfg.max_overrun_fraction:.3g} %)",
                         {"check": Check.OVERRUNS.value, "missed": self._window_sum, "window_ticks": window,
                          "limit_fraction": cfg.max_overrun_fraction})
        return None

    def _numpy_over(self, a, trip_at, limit, check, what, unit):
        np.abs(a, out=self._f3)
        np.greater(self._f3, trip_at, out=self._b3)
        if not self._any3():
            return None
        j = int(np.argmax(self._b3))
        v, lim = float(a[j]), float(limit[j])
        return _Trip(check, f"joint {j + 1} {what} {abs(v):.3g} {unit} above {lim:.3g} {unit}",
                     {"check": check.value, "joint": j + 1, "value": v, "limit": lim})


def numpy_check_torque(device, tau_nm, limits):
    """check_torque with np.isfinite, np.abs and np.argmax."""
    tau = np.asarray(tau_nm, dtype=float)
    if tau.shape != (3,):
        raise CommandRejected(device, f"shape {tau.shape}, expected (3,)", tau.copy())
    if not np.all(np.isfinite(tau)):
        raise CommandRejected(device, "non-finite torque", tau.copy())
    over = np.abs(tau) > limits.tau_max_nm * (1.0 + 1e-12)
    if np.any(over):
        j = int(np.argmax(over))
        raise CommandRejected(device, f"joint {j + 1} torque {tau[j]:.4g} N m above the limit "
                              f"{limits.tau_max_nm[j]:.4g} N m", tau.copy())
    return tau


# -- models --------------------------------------------------------------------
class DenseModel:
    """A made-up arm with dense M (symmetric positive definite), dense C and G,
    smooth in q and qd; ``out=`` methods only (no ``dynamics_rows``)."""

    def __init__(self, seed: int = 3) -> None:
        rng = np.random.default_rng(seed)
        self.A = rng.normal(0, 1e-3, (3, 3))
        self.B = rng.normal(0, 1e-3, (3, 3, 3))
        self.g = rng.normal(0, 0.05, 3)

    def mass_matrix(self, q, out=None):
        s = np.sin(np.asarray(q, dtype=float))
        A = self.A * (1.0 + 0.3 * s[:, None])
        out[:] = A @ A.T + 2e-4 * np.eye(3)
        return out

    def coriolis(self, q, qd, out=None):
        out[:] = np.tensordot(self.B, np.cos(np.asarray(q, dtype=float)) * np.asarray(qd, dtype=float), 1)
        return out

    def gravity(self, q, out=None):
        out[:] = self.g * np.cos(np.asarray(q, dtype=float))
        return out


class ThreeMethods:
    """A Touch model seen through mass_matrix / coriolis / gravity only."""

    def __init__(self, model: TouchModel) -> None:
        self.mass_matrix, self.coriolis, self.gravity = model.mass_matrix, model.coriolis, model.gravity


GAINS = {
    "default": ImpedanceGains(),
    "unbounded": ImpedanceGains(tde_bound_nm=None),
    "computed torque": ImpedanceGains(tde=False),
    "literal, exact inertia": ImpedanceGains(law="literal", inertia_gain=1.0, accel_cutoff_hz=None),
    "per joint": ImpedanceGains(ks_nm_s_rad=(0.02, 0.05, 0.03), tde_bound_nm=(0.02, 0.04, 0.03),
                                tde_track_bound_nm=(0.1, 0.0, 0.2)),
}


def random_law_inputs(rng, n: int, spread: float):
    """n ticks of (q, qd, q_des, qd_des, qdd_des, X): a smooth walk with noise;
    ``spread`` scales the tracking error (large: the clamp and the bound act)."""
    q = np.array([0.0, 0.6, 0.5])
    for _ in range(n):
        q = q + rng.normal(0, 2e-3, 3)
        qd = rng.normal(0, 0.5, 3)
        yield (q.copy(), qd, q + rng.normal(0, spread, 3), qd + rng.normal(0, 10 * spread, 3),
               rng.normal(0, 5.0, 3), float(rng.uniform(0.5, 3.0)))


# -- the law ---------------------------------------------------------------------
@pytest.mark.parametrize("name", list(GAINS))
@pytest.mark.parametrize("model_kind", ["touch", "dense"])
@pytest.mark.parametrize("delay", [0, 1])
def test_law_matches_the_numpy_formulation(name, model_kind, delay):
    model = TouchModel() if model_kind == "touch" else DenseModel()
    law = TdeImpedanceLaw(model, GAINS[name], TMAX, L, delay_ticks=delay)
    ref = NumpyLaw(model, GAINS[name], TMAX, L, delay_ticks=delay)
    rng = np.random.default_rng(7)
    worst = dict.fromkeys(LAW_ARRAYS + ("v_lyapunov",), 0.0)
    saturated = 0
    spread = 0.05 if name == "per joint" else 0.003
    for i, (q, qd, qs, vs, acc, x) in enumerate(random_law_inputs(rng, 1500, spread)):
        if i == 700:
            law.reset()
            ref.reset()
        a = law.step(q, qd, qs, vs, acc, x)
        b = ref.step(q, qd, qs, vs, acc, x)
        for f in LAW_EXACT:
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
        for f in LAW_ARRAYS:
            worst[f] = max(worst[f], rel_diff(getattr(a, f), getattr(b, f)))
        worst["v_lyapunov"] = max(worst["v_lyapunov"], rel_diff(a.v_lyapunov, b.v_lyapunov))
        saturated += int(a.saturated.any())
    assert max(worst.values()) <= REL, worst
    if name == "per joint":
        assert saturated > 100  # the clamp was exercised


def test_law_gives_the_same_bits_with_or_without_dynamics_rows():
    model = TouchModel()
    fused = TdeImpedanceLaw(model, ImpedanceGains(), TMAX, L)
    three = TdeImpedanceLaw(ThreeMethods(model), ImpedanceGains(), TMAX, L)
    for q, qd, qs, vs, acc, x in random_law_inputs(np.random.default_rng(2), 500, 0.01):
        a, b = fused.step(q, qd, qs, vs, acc, x), three.step(q, qd, qs, vs, acc, x)
        for f in LAW_ARRAYS:
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
        assert a.v_lyapunov == b.v_lyapunov


def test_law_refuses_the_same_inputs_with_the_same_messages():
    model = TouchModel()
    law, ref = TdeImpedanceLaw(model, ImpedanceGains(), TMAX, L), NumpyLaw(model, ImpedanceGains(), TMAX, L)
    q, z = np.array([0.0, 0.6, 0.5]), np.zeros(3)
    law.step(q, z, q, z, z, 1.0)
    before = {f: getattr(law.terms, f).copy() for f in LAW_ARRAYS}
    big = np.array([1e308, 1e308, 0.0])  # finite, but their sum overflows
    for args in [(q, z, q, z, z, float("nan")), (q, z, q, z, z, -1.0),
                 (np.array([0.0, np.nan, 0.5]), z, q, z, z, 1.0), (q, np.array([np.inf, 0, 0]), q, z, z, 1.0),
                 (q, z, q, z, np.array([0, 0, -np.inf]), 1.0),
                 (q, z, np.array([np.inf, -np.inf, 0]), z, z, 1.0)]:
        with pytest.raises(ValueError) as got:
            law.step(*args)
        with pytest.raises(ValueError) as want:
            ref.step(*args)
        assert str(got.value) == str(want.value)
    for f in LAW_ARRAYS:  # nothing was updated
        np.testing.assert_array_equal(getattr(law.terms, f), before[f])
    # finite inputs whose sum overflows are not refused as non-finite: the law runs
    # (and here refuses its own overflowing torque, as the numpy law does)
    with pytest.raises(ValueError) as got:
        law.step(q, z, q, big, z, 1.0)
    with pytest.raises(ValueError) as want:
        ref.step(q, z, q, big, z, 1.0)
    assert str(got.value) == str(want.value) and "the law produced" in str(got.value)


# -- the joint reference -----------------------------------------------------------
def reachable_points(rng, model: TouchModel, n: int):
    lo = np.array([-0.8, 0.1, -0.3])
    hi = np.array([0.8, 1.6, 0.9])
    for _ in range(n):
        q = rng.uniform(lo, hi)
        q[2] = q[1] + rng.uniform(-0.2, 1.2)
        try:
            p = model.fk(q)
            model.ik(p)
        except ValueError:
            continue
        yield p, rng.normal(0, 0.2, 3), rng.normal(0, 3.0, 3)


def test_joint_reference_matches_lu_solves():
    model = TouchModel()
    new, ref = JointReference(model), NumpyJointReference(model)
    worst = {"qd": 0.0, "qdd": 0.0}
    n = 0
    for p, v, a in reachable_points(np.random.default_rng(5), model, 5000):
        try:
            qn, qdn, qddn = (x.copy() for x in new.step(p, v, a))
        except ValueError as e:
            with pytest.raises(ValueError, match="singularity"):
                ref.step(p, v, a)
            assert "singularity" in str(e)
            continue
        qr, qdr, qddr = ref.step(p, v, a)
        np.testing.assert_array_equal(qn, qr)
        worst["qd"] = max(worst["qd"], rel_diff(qdn, qdr))
        worst["qdd"] = max(worst["qdd"], rel_diff(qddn, qddr))
        n += 1
    assert n > 2000
    assert max(worst.values()) <= REL, worst


def test_joint_reference_rows_and_arrays_give_the_same_bits():
    model = TouchModel()

    class Arrays:  # the same kinematics without the *_rows methods
        ik, jacobian, jacobian_dot = model.ik, model.jacobian, model.jacobian_dot

    class Rows(Arrays):  # the *_rows methods without the fused ik_jacobian_rows
        jacobian_rows, jacobian_dot_rows = model.jacobian_rows, model.jacobian_dot_rows

    fused, arrays, rows = JointReference(model), JointReference(Arrays()), JointReference(Rows())
    for p, v, a in reachable_points(np.random.default_rng(6), model, 500):
        for x, y, z in zip(fused.step(p, v, a), arrays.step(p, v, a), rows.step(p, v, a), strict=True):
            np.testing.assert_array_equal(x, y)
            np.testing.assert_array_equal(x, z)


def test_touch_model_fused_kinematics_are_the_separate_methods_bits():
    model = TouchModel(gripper=True)
    rng = np.random.default_rng(9)
    for p, _v, _ in reachable_points(rng, model, 1000):
        (q0, q1, q2), J, trig = model.ik_jacobian_rows(p)
        q = model.ik(p)
        assert [q0, q1, q2] == q.tolist()
        assert J == model.jacobian_rows(q)
        qd = rng.normal(0, 2.0, 3)
        w0, w1, w2 = qd.tolist()
        assert model.jacobian_dot_trig_rows(trig, w0, w1, w2) == model.jacobian_dot_rows(q, qd)
    far = np.array([5.0, 5.0, 5.0])
    with pytest.raises(ValueError) as fused:
        model.ik_jacobian_rows(far)
    with pytest.raises(ValueError) as separate:
        model.ik(far)
    assert str(fused.value) == str(separate.value)


@pytest.mark.parametrize("J, det", [
    (np.diag([1e-4, 2e-3, 3e-3]), "6e-10"),  # below the default 1e-9
    (np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 0.0]]) * 1e-2, None),  # exactly singular
    (np.array([[np.nan, 0, 0], [0, 1, 0], [0, 0, 1]]), "nan"),
])
def test_joint_reference_refuses_a_singular_jacobian_as_the_lu_solve_does(J, det):
    class Singular:
        def ik(self, p):
            return np.zeros(3)

        def jacobian(self, q):
            return J

        def jacobian_dot(self, q, qd):
            return np.zeros((3, 3))

    new, ref = JointReference(Singular()), NumpyJointReference(Singular())
    with pytest.raises(ValueError) as got:
        new.step(np.zeros(3), np.ones(3), np.zeros(3))
    with pytest.raises(ValueError) as want:
        ref.step(np.zeros(3), np.ones(3), np.zeros(3))
    prefix = "the reference passes a kinematic singularity (|det J| = "
    assert str(got.value).startswith(prefix) and str(want.value).startswith(prefix)
    if det is not None:  # an exactly singular J gives a rounding residue, LU's or Cramer's
        assert str(got.value) == str(want.value) == prefix + det + ")"
    np.testing.assert_array_equal(new.qd, np.zeros(3))  # nothing written past the check


def test_touch_model_rows_are_the_out_methods_bits():
    model = TouchModel(gripper=True)
    rng = np.random.default_rng(8)
    M, C, J, Jd, G = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3)
    for _ in range(2000):
        q, qd = rng.uniform(-1.5, 1.5, 3), rng.normal(0, 2.0, 3)
        Mr, Cr, Gr = model.dynamics_rows(q, qd)
        assert Mr == model.mass_matrix(q, out=M).tolist()
        assert Cr == model.coriolis(q, qd, out=C).tolist()
        assert Gr == model.gravity(q, out=G).tolist()
        assert model.jacobian_rows(q) == model.jacobian(q, out=J).tolist()
        assert model.jacobian_dot_rows(q, qd) == model.jacobian_dot(q, qd, out=Jd).tolist()


# -- the DMP stepper ---------------------------------------------------------------
def numpy_twin(st: DMPStepper) -> NumpyStepper:
    twin = NumpyStepper.__new__(NumpyStepper)
    twin.__dict__.update({k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in st.__dict__.items()})
    twin._Sx_v, twin._Su, twin._out_pos = twin._S[0:2], twin._S[2], twin._out[0]
    return twin


def test_steppers_match_the_matrix_products(learned_skill):
    g = generalize(learned_skill, np.array([0.04, 0.06, 0.005]), np.array([0.18, 0.04, 0.005]),
                   np.array([0.10, 0.05, 0.04]), 0.9)
    for st in reference_steppers(learned_skill, g):
        twin = numpy_twin(st)
        assert st.d in (1, 3)
        worst = 0.0
        for _ in range(st.n_steps + 500):
            worst = max(worst, rel_diff(st.step(), twin.step()))
        assert st.done
        st.reset()
        twin.reset()
        for _ in range(1000):
            worst = max(worst, rel_diff(st.step(), twin.step()))
        assert not st.done and worst <= REL, (st.d, worst)


@pytest.mark.parametrize("d", [1, 2, 3])
def test_steppers_in_a_general_frame_match_the_matrix_products(d):
    from reflexd.skills.frames import TaskFrame
    from reflexd.skills.zoh import ZohFilter

    rng = np.random.default_rng(d)
    R, _ = np.linalg.qr(rng.normal(size=(d, d)))  # no zero entry
    if d == 1:
        R = -np.abs(R)  # the one frame of d = 1 that is not the identity: a flip
    frame = TaskFrame(rng.normal(size=d), R, 1.0)
    u = rng.normal(0, 50.0, (800, d))
    st = DMPStepper(ZohFilter(100.0, 20.0, 0.002), u, rng.normal(size=d), frame, 1.7, 0.001)
    twin = numpy_twin(st)
    worst = 0.0
    for _ in range(1000):
        worst = max(worst, rel_diff(st.step(), twin.step()))
    assert worst <= REL, worst


def test_stepper_keeps_the_matrix_path_for_other_dimensions():
    from reflexd.skills.dmp import DMP

    t = np.linspace(0, 1, 200)
    x = np.column_stack([np.sin(t), t**2])
    st = DMP(20).fit(t, x).stepper(goal=np.array([0.9, 1.1]), duration_s=1.0)
    twin = numpy_twin(st)
    for _ in range(st.n_steps + 50):
        np.testing.assert_array_equal(st.step(), twin.step())


# -- supervisor and check_torque -------------------------------------------------
def random_state(rng, t_ns: int, cfg: SupervisorConfig) -> ArmState:
    """A state inside the workspace at a moderate speed, with now and then a
    non-finite value, a fast joint or the tool outside the box."""
    lo, hi = np.asarray(cfg.workspace_min_board_m), np.asarray(cfg.workspace_max_board_m)
    q, qd, gim = rng.normal(0, 1, 3), rng.normal(0, 1.0, 3), rng.normal(0, 1, 3)
    p = rng.uniform(lo, hi)
    if rng.random() < 0.01:
        qd[rng.integers(3)] *= 30.0
    if rng.random() < 0.02:
        p[rng.integers(3)] += rng.choice([-1, 1]) * 0.05
    if rng.random() < 0.01:
        (q, qd, gim, p)[rng.integers(4)][rng.integers(3)] = rng.choice([np.nan, np.inf, -np.inf])
    return ArmState(t_ns, q, qd, gim, 0, p)


def started(t: int, cfg: SupervisorConfig) -> tuple[Supervisor, NumpySupervisor]:
    pair = Supervisor(cfg, TOUCH_LIMITS), NumpySupervisor(cfg, TOUCH_LIMITS)
    for sup in pair:
        sup.arm(t)
        sup.start(t)
        sup.drain_events()
    return pair


@pytest.mark.parametrize("seed", range(3))
def test_supervisor_matches_the_numpy_checks(seed):
    rng = np.random.default_rng(seed)
    cfg = SupervisorConfig()
    t = 1_000_000_000
    new, ref = started(t, cfg)
    trips = set()
    overruns = 0
    for _ in range(6000):
        t += 1_000_000
        if new.state not in (State.RUNNING, State.STOPPING) and rng.random() < 0.1:
            new, ref = started(t, cfg)  # the ramp of a fault is checked too, for a while
        elif new.state is State.RUNNING and rng.random() < 0.005:
            new.stop(t)
            ref.stop(t)
        state = random_state(rng, t - int(rng.choice([0] * 200 + [60_000_000])), cfg)
        tau = rng.normal(0, 0.05, 3)
        if rng.random() < 0.01:
            tau[rng.integers(3)] = rng.choice([np.nan, np.inf, 1.0])
        shaped = tau if rng.random() > 0.005 else tau[:2]
        emg = t - int(rng.choice([0] * 100 + [200_000_000]))
        overruns += int(rng.random() < 0.002) * int(rng.integers(1, 30))
        a = new.check(t, state, shaped, emg, overruns).copy()
        b = ref.check(t, state, shaped, emg, overruns).copy()
        np.testing.assert_array_equal(a, b)
        assert new.state is ref.state
        ea, eb = new.drain_events(), ref.drain_events()
        assert [(e.kind, e.from_state, e.to_state, e.reason, e.detail) for e in ea] == \
               [(e.kind, e.from_state, e.to_state, e.reason, e.detail) for e in eb]
        trips.update(e.detail.get("check") for e in ea)
    # several joints over at once: the first is named
    for tau, qd in ((TMAX * [0.5, 1.5, 2.0], (0, 0, 0)), (TMAX * [-2.0, 0, 1.5], (0, 0, 0)),
                    (np.zeros(3), (0.0, 40.0, -40.0)), (np.zeros(3), (-40.0, 0.0, 40.0))):
        new, ref = started(t, cfg)
        t += 1_000_000
        state = ArmState(t, np.zeros(3), np.array(qd, dtype=float), np.zeros(3), 0,
                         0.5 * (np.asarray(cfg.workspace_min_board_m) + cfg.workspace_max_board_m))
        np.testing.assert_array_equal(new.check(t, state, tau, t, overruns),
                                      ref.check(t, state, tau, t, overruns))
        assert new.fault_reason == ref.fault_reason and new.fault_reason is not None
    # every per-tick check tripped at least once
    assert {c.value for c in (Check.NAN_STATE, Check.NAN_COMMAND, Check.COMMAND_SHAPE, Check.ARM_STALE,
                              Check.TORQUE, Check.SPEED, Check.WORKSPACE)} <= trips, trips


def test_supervisor_fast_path_passes_only_ticks_without_a_trip_or_an_event():
    """Supervisor._passes (the healthy tick's fast path) against _find_trip: True only
    where _find_trip finds nothing and records nothing; True on most healthy ticks (so
    the fast path is the one taken); False at each limit's first value over."""
    rng = np.random.default_rng(21)
    cfg = SupervisorConfig()
    t = 1_000_000_000
    sup, _ = started(t, cfg)
    passed = 0
    for _ in range(3000):
        t += 1_000_000
        state = random_state(rng, t - int(rng.choice([0] * 200 + [60_000_000])), cfg)
        tau = rng.normal(0, 0.05, 3)
        emg = t - int(rng.choice([0] * 100 + [200_000_000]))
        sup._sample_ns = state.stamp_ns
        fast = sup._passes(t, state, tau, emg)
        events_before = len(sup._events)
        stale_before = sup._emg_stale
        trip = sup._find_trip(t, state, tau, emg, 0)
        if fast:
            passed += 1
            assert trip is None and len(sup._events) == events_before and sup._emg_stale == stale_before
    assert passed > 2000
    centre = 0.5 * (np.asarray(cfg.workspace_min_board_m) + cfg.workspace_max_board_m)
    hi = np.asarray(cfg.workspace_max_board_m) + cfg.workspace_margin_m
    sup, _ = started(t, cfg)
    t += 1_000_000
    sup._sample_ns = t

    def passes(tau=None, qd=None, p=centre, emg=None):
        qd = np.zeros(3) if qd is None else np.asarray(qd, dtype=float)
        state = ArmState(t, np.zeros(3), qd, np.zeros(3), 0, np.asarray(p, dtype=float))
        return sup._passes(t, state, np.zeros(3) if tau is None else tau, emg)

    assert passes(tau=TMAX) and passes(tau=-TMAX)  # a command clamped to the limit passes
    assert not passes(tau=TMAX * np.array([1.0, 1.0, 1.0 + 2e-12]))
    qd_max = np.asarray(TOUCH_LIMITS.qd_max_rad_s, dtype=float)
    assert passes(qd=qd_max) and not passes(qd=qd_max * np.array([1.0, 1.0 + 1e-15, 1.0]))
    assert passes(p=np.array([centre[0], hi[1], centre[2]]))
    assert not passes(p=np.array([centre[0], np.nextafter(hi[1], 1.0), centre[2]]))
    assert not passes(tau=np.array([0.0, np.nan, 0.0]))
    assert not passes(tau=np.zeros(2)) and not passes(tau=[0.0, 0.0, 0.0])
    assert passes(emg=t) and not passes(emg=t - cfg.emg_stale_ns - 1)  # a change to warn of


def test_check_torque_matches_the_numpy_check():
    rng = np.random.default_rng(11)
    cases = [rng.normal(0, 0.25, 3) for _ in range(3000)]
    cases += [TMAX.copy(), -TMAX, TMAX * (1 + 2e-12), TMAX * (1 + 0.5e-12), -TMAX * (1 + 0.5e-12),
              TMAX * np.array([0.5, 1.1, 1.2]), -TMAX * np.array([1.1, 0.0, 1.3]),
              np.array([np.nan, 0, 0]), np.array([0, np.inf, -np.inf]),
              np.array([1e308, 1e308, 0.0]), np.zeros(2), np.zeros((3, 1)), [0.1, 0.0, -0.1], (1, 0, 0)]
    for tau in cases:
        try:
            want = numpy_check_torque("arm", tau, TOUCH_LIMITS)
        except CommandRejected as e:
            with pytest.raises(CommandRejected) as got:
                check_torque("arm", tau, TOUCH_LIMITS)
            assert str(got.value) == str(e)
            continue
        out = check_torque("arm", tau, TOUCH_LIMITS)
        np.testing.assert_array_equal(out, want)
        assert out.dtype == np.float64
        if isinstance(tau, np.ndarray):
            assert out is tau  # the float64 argument itself, as np.asarray gives it


# -- closed loop on the simulated arm ------------------------------------------------
@pytest.mark.parametrize("plant", [{}, dict(encoder_resolution_rad=4.1e-4, push=((0.0, 1.0, 0.0), 1.2, 0.3))])
def test_closed_loop_on_the_simulated_arm_matches_the_numpy_tick(learned_skill, plant):
    g = generalize(learned_skill, np.array([0.04, 0.06, 0.005]), np.array([0.18, 0.04, 0.005]),
                   np.array([0.10, 0.05, 0.04]), 0.9)
    model = TouchModel()
    cfg = dataclasses.replace(SimArmConfig(q0_rad=tuple(model.ik(g.x[0])),
                                           obstacles_board_m=((0.10, 0.05, 0.04),)), **plant)
    n = g.t_s.shape[0] + 300
    logs = []
    for kernels in (True, False):
        pos, stiff = reference_steppers(learned_skill, g)
        if kernels:
            law, jr = TdeImpedanceLaw(model, ImpedanceGains(), TMAX, L), JointReference(model)
        else:
            law, jr = NumpyLaw(model, ImpedanceGains(), TMAX, L), NumpyJointReference(model)
            pos, stiff = numpy_twin(pos), numpy_twin(stiff)
        with SimArm(cfg) as arm:
            logs.append(run_closed_loop(arm, law, pos, stiff, jr, n))
    new, ref = logs
    for f in ("tau_nm", "tau_unclamped_nm", "tau_e_hat_nm", "q_rad", "qd_rad_s", "p_m", "p_ref_m",
              "q_ref_rad", "qd_ref_rad_s", "stiffness", "v_lyapunov"):
        d = rel_diff(getattr(new, f), getattr(ref, f))
        # V = r^T M r is quadratic in the tracking error, a difference of nearly
        # equal angles: the last-bit differences of the reference show in it
        # magnified by |q| / |e| (it is logged; nothing acts on it)
        assert d <= (1e-11 if f == "v_lyapunov" else REL), (f, d)
    np.testing.assert_array_equal(new.saturated, ref.saturated)
