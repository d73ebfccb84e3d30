"""The TDE adaptive impedance law on a rigid-body model: eq. (42) holds (and its
reduced-inertia form), V decreases, the clamp holds, the literal switching law
chatters, the stiffness acts at every error, contact yields in proportion to
1/X, the paper's own gains are clamped and stated, no allocation."""

from __future__ import annotations

import dataclasses
import logging
import tracemalloc

import numpy as np
import pytest

from reflexd.skills.impedance import ImpedanceGains, JointPD, TdeImpedanceLaw

L = 0.001
TMAX = np.array([0.2, 0.35, 0.2])


class ArmLike:
    """A 3-DOF yaw-pitch-pitch arm (absolute third angle), C from the Christoffel
    symbols of M by central differences: test-only, slow but exact enough."""

    def __init__(self, scale: float = 1.0) -> None:
        self.m1, self.m2, self.l1, self.c1, self.c2 = 0.05 * scale, 0.04 * scale, 0.134, 0.067, 0.066
        self.I0, self.Ia, self.Ib, self.Ip = 1e-4 * scale, 2e-6 * scale, 6e-5 * scale, 6e-5 * scale

    def mass_matrix(self, q, out=None):
        _, q2, q3 = q
        rc2 = self.l1 * np.cos(q2) + self.c2 * np.sin(q3)
        M = np.zeros((3, 3)) if out is None else out
        M[:] = 0.0
        M[0, 0] = (self.I0 + self.m1 * self.c1**2 * np.cos(q2) ** 2 + self.Ia * np.sin(q2) ** 2
                   + self.Ib * np.cos(q2) ** 2 + self.m2 * rc2**2 + self.Ia * np.cos(q3) ** 2
                   + self.Ib * np.sin(q3) ** 2)
        M[1, 1] = self.m1 * self.c1**2 + self.Ip + self.m2 * self.l1**2
        M[2, 2] = self.m2 * self.c2**2 + self.Ip
        M[1, 2] = M[2, 1] = self.m2 * self.l1 * self.c2 * np.sin(q3 - q2)
        return M

    def _dM(self, q):
        h = 1e-6
        d = np.zeros((3, 3, 3))
        for k in range(3):
            dq = np.zeros(3)
            dq[k] = h
            d[k] = (self.mass_matrix(q + dq) - self.mass_matrix(q - dq)) / (2 * h)
        return d  # d[k] = dM/dq_k

    def coriolis(self, q, qd, out=None):
        d = self._dM(np.asarray(q, float))
        C = np.zeros((3, 3)) if out is None else out
        for i in range(3):
            for j in range(3):
                C[i, j] = 0.5 * sum((d[k][i, j] + d[j][i, k] - d[i][j, k]) * qd[k] for k in range(3))
        return C

    def gravity(self, q, out=None):
        g = 9.81
        G = np.zeros(3) if out is None else out
        G[0] = 0.0
        G[1] = g * (self.m1 * self.c1 + self.m2 * self.l1) * np.cos(q[1])
        G[2] = g * self.m2 * self.c2 * np.sin(q[2])
        return G


def qdd_plant(model, q, qd, tau, tau_e):
    """Forward dynamics of eq. (1): M qdd + C qd + G + tau_e = tau."""
    M = model.mass_matrix(q)
    return np.linalg.solve(M, tau - model.coriolis(q, qd) @ qd - model.gravity(q) - tau_e)


def simulate(law, plant, ref, tau_e_fn, n_ticks, q0, substeps=4, transport_ticks=0, x=1.5):
    """Closed loop: the law at 1 kHz, the plant integrated with RK4, torque held per tick.

    ``transport_ticks``: the plant applies each command that many ticks late
    (a device whose servo loop applies a command at its next tick: 1).
    ``x``: the stiffness factor X^sf, held."""
    q, qd = np.array(q0, float), np.zeros(3)
    pending = [np.zeros(3)] * transport_ticks
    log = []
    for k in range(n_ticks):
        t = k * L
        qdes, qddes, qdddes = ref(t)
        terms = law.step(q, qd, qdes, qddes, qdddes, x)
        tau = terms.tau_nm.copy()
        if transport_ticks:
            pending.append(tau)
            tau = pending.pop(0)
        log.append(dict(t=t, q=q.copy(), qd=qd.copy(), tau=tau, th=terms.tau_e_hat_nm.copy(),
                        r=terms.r_rad_s.copy(), k=terms.k_imp_nm_s_rad.copy(),
                        V=terms.v_lyapunov, e=terms.e_rad.copy(), unc=terms.tau_unclamped_nm.copy(),
                        qdd_d=qdddes.copy(), ed=terms.ed_rad_s.copy()))
        h = L / substeps
        for s in range(substeps):
            ts = t + s * h
            def f(qq, vv, tt, tau=tau):
                return vv, qdd_plant(plant, qq, vv, tau, tau_e_fn(tt))
            k1 = f(q, qd, ts)
            k2 = f(q + h / 2 * k1[0], qd + h / 2 * k1[1], ts + h / 2)
            k3 = f(q + h / 2 * k2[0], qd + h / 2 * k2[1], ts + h / 2)
            k4 = f(q + h * k3[0], qd + h * k3[1], ts + h)
            q = q + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            qd = qd + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return log


def smooth_ref(t):
    w = 2 * np.pi * 0.8
    q = np.array([0.2 * np.sin(w * t), 0.6 + 0.15 * np.sin(w * t), 0.5 + 0.1 * np.cos(w * t)])
    qd = np.array([0.2 * w * np.cos(w * t), 0.15 * w * np.cos(w * t), -0.1 * w * np.sin(w * t)])
    qdd = np.array([-0.2 * w**2 * np.sin(w * t), -0.15 * w**2 * np.sin(w * t),
                    -0.1 * w**2 * np.cos(w * t)])
    return q, qd, qdd


def disturbance(t):
    """A known, smooth tau_e (N m): friction-like and a slow contact-like push."""
    return np.array([0.01 * np.sin(3 * t), 0.03 + 0.02 * np.sin(5 * t), -0.02 * np.cos(4 * t)])


BIG = np.array([50.0, 50.0, 50.0])  # no clamp where the algebra is checked


#: the exact estimate of eq. (39): full inertia, no bound, no filter
EXACT = dict(accel_cutoff_hz=None, inertia_gain=1.0, tde_bound_nm=None)


@pytest.mark.parametrize("kw", [EXACT, dict(accel_cutoff_hz=None, inertia_gain=0.25, tde_bound_nm=0.02)])
def test_error_dynamics_eq42_hold_with_a_known_disturbance(kw):
    # Mb r_dot + (C + K_imp) r = tau_e - tau_e_hat + (M - Mb) qdd, Mb = alpha M:
    # eq. (42) for alpha = 1, an identity of the law and the plant for any
    # alpha and whatever the bound did to tau_e_hat
    model = ArmLike()
    law = TdeImpedanceLaw(model, ImpedanceGains(**kw), BIG, L)
    log = simulate(law, model, smooth_ref, disturbance, 400, [0.0, 0.6, 0.6])
    k, alpha = law.gains.k_per_s, law.gains.inertia_gain
    worst = 0.0
    est_err = []
    for entry in log[5:]:
        q, qd, tau = entry["q"], entry["qd"], entry["tau"]
        qdd = qdd_plant(model, q, qd, tau, disturbance(entry["t"]))  # right after tau is applied
        rdot = entry["qdd_d"] - qdd + k * entry["ed"]
        M, C = model.mass_matrix(q), model.coriolis(q, qd)
        lhs = alpha * M @ rdot + C @ entry["r"] + entry["k"] * entry["r"]
        rhs = disturbance(entry["t"]) - entry["th"] + (1.0 - alpha) * M @ qdd
        worst = max(worst, float(np.abs(lhs - rhs).max()))
        est_err.append(np.abs(rhs).max())
    assert worst < 1e-9
    if kw is EXACT:  # and the estimate is good: tau_e - tau_e_hat is a small fraction of tau_e
        assert max(est_err) < 0.05 * np.abs(disturbance(0.0)).max() + 2e-3


def test_tde_cancels_a_disturbance_along_a_moving_reference():
    model = ArmLike()
    good = TdeImpedanceLaw(model, ImpedanceGains(accel_cutoff_hz=None), BIG, L)
    log = simulate(good, model, smooth_ref, disturbance, 300, [0.0, 0.6, 0.6])  # within the bound
    e_good = np.abs(np.array([x["e"] for x in log[100:]])).max()
    no_tde = TdeImpedanceLaw(model, ImpedanceGains(tde=False), BIG, L)
    log2 = simulate(no_tde, model, smooth_ref, disturbance, 300, [0.0, 0.6, 0.6])
    e_none = np.abs(np.array([x["e"] for x in log2[100:]])).max()
    assert e_good < 0.2 * e_none


def test_v_decreases_without_disturbance():
    model = ArmLike()
    law = TdeImpedanceLaw(model, ImpedanceGains(**EXACT), BIG, L)  # eqs. (41)-(44)
    hold = lambda t: (np.array([0.1, 0.7, 0.5]), np.zeros(3), np.zeros(3))  # noqa: E731
    log = simulate(law, model, hold, lambda t: np.zeros(3), 300, [0.0, 0.6, 0.6])
    V = np.array([x["V"] for x in log])
    assert V[0] > 1e-6
    active = V[1:] > 1e-10
    assert np.all(np.diff(V)[active] <= 1e-12)
    assert V[-1] < 1e-3 * V[0]


def test_torque_never_exceeds_the_limits(rng):
    model = ArmLike()
    for law in (TdeImpedanceLaw(model, ImpedanceGains(), TMAX, L),
                TdeImpedanceLaw(model, ImpedanceGains(law="literal", gamma=100, eps_nm=1.0), TMAX, L),
                JointPD(model, 2.0, 0.05, TMAX)):
        for _ in range(300):
            q = rng.uniform(-1, 1.5, 3)
            qd = rng.normal(0, 20, 3)
            t = law.step(q, qd, rng.uniform(-3, 3, 3), rng.normal(0, 50, 3), rng.normal(0, 500, 3),
                         float(rng.uniform(0.5, 3)))
            assert np.all(np.abs(t.tau_nm) <= TMAX)
            assert np.array_equal(t.saturated, np.abs(t.tau_unclamped_nm) > TMAX)
        assert t.saturated.any()


def test_literal_law_switches_and_boundary_layer_is_continuous():
    model = ArmLike()
    q = np.array([0.0, 0.6, 0.5])
    out = {}
    for law_name in ("literal", "boundary"):
        law = TdeImpedanceLaw(model, ImpedanceGains(law=law_name, tde=False, k_per_s=0.0), BIG, L)
        taus = []
        for dv in (-1e-6, 1e-6):
            law.reset()
            t = law.step(q, np.zeros(3), q, np.array([0.0, dv, 0.0]), np.zeros(3), 1.0)
            taus.append(t.tau_nm[1] - model.gravity(q)[1])
        out[law_name] = taus[1] - taus[0]
    ge = ImpedanceGains().gamma * ImpedanceGains().eps_nm
    assert out["literal"] == pytest.approx(2 * ge, rel=1e-3)  # a jump of 2 Gamma eps across r = 0
    assert abs(out["boundary"]) < 1e-6


def test_tde_removes_a_constant_disturbance_the_others_keep():
    model = ArmLike()
    hold = lambda t: (np.array([0.0, 0.7, 0.5]), np.zeros(3), np.zeros(3))  # noqa: E731
    # e.g. an unmodelled payload, within the default bound k_c X (0.045 N m at X = 1.5)
    dist = lambda t: np.array([0.0, 0.04, 0.03])  # noqa: E731
    errs = {}
    for name, law in (("tde", TdeImpedanceLaw(model, ImpedanceGains(), TMAX, L)),
                      ("ct", TdeImpedanceLaw(model, ImpedanceGains(tde=False), TMAX, L)),
                      ("pd", JointPD(model, 2.0, 0.05, TMAX))):
        log = simulate(law, model, hold, dist, 800, [0.0, 0.7, 0.5])
        errs[name] = np.abs(log[-1]["e"]).max()
    assert errs["tde"] < 1e-4
    assert errs["ct"] > 10 * errs["tde"] and errs["pd"] > 10 * errs["tde"]


def test_nan_input_raises_and_changes_nothing():
    model = ArmLike()
    law = TdeImpedanceLaw(model, ImpedanceGains(), TMAX, L)
    q = np.array([0.0, 0.6, 0.5])
    law.step(q, np.zeros(3), q, np.zeros(3), np.zeros(3), 1.0)
    before = law.terms.tau_nm.copy()
    with pytest.raises(ValueError, match="q_des"):
        law.step(q, np.zeros(3), np.array([np.nan, 0, 0]), np.zeros(3), np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="stiffness"):
        law.step(q, np.zeros(3), q, np.zeros(3), np.zeros(3), float("nan"))
    np.testing.assert_array_equal(law.terms.tau_nm, before)


def test_step_does_not_allocate():
    model = ArmLike()

    class Fast:  # a model with preallocated outputs, as the real one
        def __init__(self):
            self.M, self.C, self.G = model.mass_matrix(np.zeros(3)), np.zeros((3, 3)), np.zeros(3)

        def mass_matrix(self, q, out=None):
            out[:] = self.M
            return out

        def coriolis(self, q, qd, out=None):
            out[:] = 0.0
            return out

        def gravity(self, q, out=None):
            out[:] = 0.01
            return out

    law = TdeImpedanceLaw(Fast(), ImpedanceGains(), TMAX, L)
    q, z = np.array([0.0, 0.6, 0.5]), np.zeros(3)
    first = law.step(q, z, q, z, z, 1.0)
    assert law.step(q, z, q, z, z, 1.0) is first
    tracemalloc.start()
    # the state kept between ticks (floats, replaced every tick) is traced from
    # the first traced tick on: growth is measured after it
    for _ in range(20):
        law.step(q, z, q, z, z, 1.0)
    s0 = tracemalloc.take_snapshot()
    for _ in range(500):
        law.step(q, z, q, z, z, 1.0)
    s1 = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in s1.compare_to(s0, "filename") if "impedance" in str(s.traceback))
    assert grown < 256


@pytest.mark.parametrize("kw, field", [
    (dict(k_per_s=-1.0), "k_per_s"), (dict(ks_nm_s_rad=0.0), "ks_nm_s_rad"),
    (dict(law="switch"), "law"), (dict(phi_rad_s=0.0), "phi_rad_s"),
    (dict(accel_cutoff_hz=-5.0), "accel_cutoff_hz"),
])
def test_bad_gains_name_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        ImpedanceGains(**kw)


def test_a_device_that_applies_commands_a_tick_late_needs_delay_ticks():
    # The Touch applies a command at its next servo tick: one tick of transport
    # delay. Unmodelled, the estimate's recursion oscillates at a sixth of the
    # rate and the joints chatter between their limits; with delay_ticks=1 the
    # law pairs each velocity change with the torque that caused it. (The
    # delay leaves less room for the acceleration filter's lag: 150 Hz here;
    # at the default 50 Hz a quarter of the ticks still saturate.)
    model = ArmLike()
    results = {}
    for delay in (0, 1):
        # the exact estimate: the bound would clip the oscillation of a wrong delay
        law = TdeImpedanceLaw(model, ImpedanceGains(**{**EXACT, "accel_cutoff_hz": 150.0}), TMAX, L,
                              delay_ticks=delay)
        log = simulate(law, model, smooth_ref, disturbance, 1500, [0.0, 0.6, 0.5], substeps=2,
                       transport_ticks=1)
        err = np.array([np.abs(e["e"]).max() for e in log[500:]])
        sat = np.mean([np.any(np.abs(e["unc"]) > TMAX) for e in log[500:]])
        results[delay] = (float(err.max()), float(sat))
    assert results[1][0] < 1e-3 and results[1][1] < 0.01, results
    assert results[0][1] > 0.3 and results[0][0] > 10 * results[1][0], results


def test_delay_ticks_is_checked():
    with pytest.raises(ValueError, match="delay_ticks"):
        TdeImpedanceLaw(ArmLike(), ImpedanceGains(), TMAX, L, delay_ticks=-1)


# -- K_imp: the boundary layer smooths the floor only ---------------------------

def impedance_torque(gains, r, x):
    """K_imp r of joint 2 alone: k = 0 and no estimate, so tau - G = K_imp r (C = 0 at rest)."""
    model = ArmLike()
    law = TdeImpedanceLaw(model, dataclasses.replace(gains, tde=False, k_per_s=0.0), BIG, L)
    q = np.array([0.0, 0.6, 0.5])
    t = law.step(q, np.zeros(3), q, np.array([0.0, r, 0.0]), np.zeros(3), x)
    return float(t.tau_nm[1] - model.gravity(q)[1]), float(t.k_imp_nm_s_rad[1])


def test_the_stiffness_acts_in_fine_tracking():
    # inside the layer (|r| < phi) the torque follows k_s X: three times at X = 3
    # (a saturation of the whole term gives Gamma eps r / phi at any X)
    gains = ImpedanceGains(ks_nm_s_rad=0.05, gamma=1.0, eps_nm=0.004, phi_rad_s=0.1)
    for r in (1e-4, 0.01, 0.05):
        t1, _ = impedance_torque(gains, r, 1.0)
        t3, _ = impedance_torque(gains, r, 3.0)
        assert t1 == pytest.approx(0.05 * r, rel=1e-9)
        assert t3 == pytest.approx(3.0 * t1, rel=1e-9)


def test_the_effective_gain_is_never_below_ks_x(rng):
    for _ in range(300):
        gains = ImpedanceGains(ks_nm_s_rad=float(rng.uniform(0.005, 0.5)), gamma=float(rng.uniform(0, 5)),
                               eps_nm=float(rng.uniform(0, 0.02)), phi_rad_s=float(rng.uniform(0.01, 1.0)),
                               law=str(rng.choice(["boundary", "literal"])))
        x = float(rng.uniform(0.3, 4.0))
        r = float(rng.choice([-1, 1]) * 10 ** rng.uniform(-7, 1))
        torque, k_imp = impedance_torque(gains, r, x)
        kx = gains.ks_nm_s_rad * x
        assert torque / r >= kx * (1 - 1e-9), (gains, x, r)
        assert k_imp >= kx * (1 - 1e-9) and k_imp == pytest.approx(torque / r, rel=1e-6)
        if gains.law == "boundary":  # and the floor is Gamma eps outside the layer
            ge = gains.gamma * gains.eps_nm
            assert abs(torque) >= min(1.0, abs(r) / gains.phi_rad_s) * ge * (1 - 1e-9)


# -- compliance: the estimate's slow external part is bounded by k_c X ----------

def held_against(tau_ext, x, bound, track=0.0):
    """Hold a pose against a constant external torque; the error at the end.
    ``track``: the tracking allowance k_t (0: the bound is k_c X at every error)."""
    model = ArmLike()
    gains = ImpedanceGains(accel_cutoff_hz=None, tde_bound_nm=bound, tde_track_bound_nm=track)
    law = TdeImpedanceLaw(model, gains, BIG, L)
    hold = lambda t: (np.array([0.0, 0.7, 0.5]), np.zeros(3), np.zeros(3))  # noqa: E731
    log = simulate(law, model, hold, lambda t: tau_ext, 1200, [0.0, 0.7, 0.5], substeps=1, x=x)
    return log[-1]["e"], law.gains


def test_a_persistent_external_torque_meets_the_impedance_in_proportion_to_x():
    # tau_e (eq. 1) pushes the joints toward -tau_e; above k_c X the impedance
    # alone resists: at rest k k_s X e = tau_e - k_c X sign(tau_e), per joint
    tau_e = np.array([0.02, 0.12, -0.08])
    bound = 0.02
    defl = {}
    for x in (1.0, 3.0):
        e, g = held_against(tau_e, x, bound)
        want = np.sign(tau_e) * np.maximum(np.abs(tau_e) - bound * x, 0.0) / (g.k_per_s * g.ks_nm_s_rad * x)
        np.testing.assert_allclose(e, want, atol=2e-4)
        defl[x] = np.abs(e).max()
    assert defl[3.0] < defl[1.0] / 3.0  # the cancelled part also scales with X
    # unbounded, the estimate cancels the torque: rigid at any X
    e, _ = held_against(tau_e, 1.0, None)
    assert np.abs(e).max() < 1e-4


def test_the_tracking_allowance_rejects_a_push_and_breaks_away_beyond_it():
    # while the arm tracks (|e| <= e_on) the bound is (k_c + k_t) X: a torque
    # below it is cancelled as by the unbounded estimate
    g = ImpedanceGains()
    kc, kt = g.tde_bound_nm, g.tde_track_bound_nm
    small = np.array([0.0, 0.9, -0.6]) * (kc + kt)
    for x in (1.0, 3.0):
        e, _ = held_against(small * x, x, kc, track=kt)
        assert np.abs(e).max() < 1e-4, x
    # beyond it the arm gives way, the error passes e_off and the bound falls
    # to k_c X: the deflection of the k_c law, in proportion to 1/X
    large = np.array([0.0, 0.3, 0.0])
    e, _ = held_against(large, 1.0, kc, track=kt)
    want = (0.3 - kc) / (g.k_per_s * g.ks_nm_s_rad)
    assert np.linalg.norm(e) > g.tde_block_error_rad[1]
    assert e[1] == pytest.approx(want, rel=2e-3)


def test_a_stalled_joint_does_not_wind_up_to_the_clamp():
    # a rigid stop: the reference runs on, the joint cannot follow. The unbounded
    # estimate integrates K_imp r into the stop up to the clamp; the bounded one
    # settles at k_c X + K_imp r
    model = ArmLike()

    def run(bound, off=0.05):
        law = TdeImpedanceLaw(model, ImpedanceGains(tde_bound_nm=bound), TMAX, L)
        q = np.array([0.0, 0.7, 0.5])
        q_des = q + np.array([0.0, off, 0.0])
        G = model.gravity(q)
        out = []
        for _ in range(1500):
            t = law.step(q, np.zeros(3), q_des, np.zeros(3), np.zeros(3), 1.0)
            out.append(t.tau_nm[1] - G[1])
        return np.array(out)

    free = run(None)
    bounded = run(0.03)
    assert free[-1] == pytest.approx(TMAX[1] - model.gravity(np.array([0.0, 0.7, 0.5]))[1], rel=1e-6)
    g = ImpedanceGains()
    # held off by 0.05 rad (beyond e_off): the bound is k_c X
    assert bounded[-1] == pytest.approx(0.03 + g.ks_nm_s_rad * g.k_per_s * 0.05, rel=1e-3)
    # held off by 0.005 rad (below e_on, a joint that still counts as tracking):
    # the allowance is there, (k_c + k_t) X, and still no wind-up
    near = run(0.03, off=0.005)
    assert near[-1] == pytest.approx(0.03 + g.tde_track_bound_nm + g.ks_nm_s_rad * g.k_per_s * 0.005,
                                     rel=1e-3)


# -- the paper's own gains (k_s = 10, eps = 1, Gamma = 100) ---------------------

def test_the_papers_gains_are_clamped_and_stated(caplog):
    model = ArmLike()
    paper = ImpedanceGains(k_per_s=25.0, ks_nm_s_rad=10.0, gamma=100.0, eps_nm=1.0)
    with caplog.at_level(logging.WARNING, logger="reflexd.skills.impedance"):
        law = TdeImpedanceLaw(model, paper, TMAX, L)
    assert law.warnings and "Gamma eps = 100 N m" in law.warnings[0]
    assert any("Gamma eps = 100 N m" in r.getMessage() for r in caplog.records)
    assert ImpedanceGains().warnings(TMAX) == []  # the defaults raise none
    log = simulate(law, model, smooth_ref, disturbance, 300, [0.0, 0.6, 0.6])
    taus = np.array([x["tau"] for x in log])
    unc = np.array([x["unc"] for x in log])
    r = np.array([x["r"] for x in log])
    assert np.all(np.isfinite(taus)) and np.all(np.abs(taus) <= TMAX)
    # a joint whose |r| is beyond a few per cent of the layer is at its clamp
    # (Gamma eps |r| / phi > 100 x the limit): bang-bang, all but every tick
    outside = np.abs(r) > 0.01 * paper.phi_rad_s * 2
    assert outside.mean() > 0.9
    assert np.all((np.abs(unc) > TMAX)[outside])
    np.testing.assert_array_equal(np.abs(taus)[outside], np.broadcast_to(TMAX, taus.shape)[outside])
    # the literal eq. (40): at the clamp on every tick with r != 0
    literal = TdeImpedanceLaw(model, dataclasses.replace(paper, law="literal"), TMAX, L)
    log = simulate(literal, model, smooth_ref, disturbance, 100, [0.0, 0.6, 0.6])
    for x in log:
        moving = x["r"] != 0
        np.testing.assert_array_equal(np.abs(x["tau"])[moving], TMAX[moving])


@pytest.mark.parametrize("kw, field", [
    (dict(inertia_gain=0.0), "inertia_gain"), (dict(inertia_gain=1.5), "inertia_gain"),
    (dict(tde_bound_nm=0.0), "tde_bound_nm"), (dict(tde_bound_nm=(0.1, -1.0, 0.1)), "tde_bound_nm"),
    (dict(tde_bound_cutoff_hz=0.0), "tde_bound_cutoff_hz"),
    (dict(tde_track_bound_nm=-0.1), "tde_track_bound_nm"),
    (dict(tde_block_error_rad=(0.03, 0.01)), "tde_block_error_rad"),
    (dict(tde_block_error_rad=(-0.01, 0.01)), "tde_block_error_rad"),
])
def test_bad_new_gains_name_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        ImpedanceGains(**kw)
