"""Time-delay-estimation adaptive impedance control (eqs. (1), (37)-(44) of
the method), with its sign conventions made consistent, a boundary layer on
the switching floor only, a reduced inertia gain and a stiffness-scaled bound
on the estimate, in SI units (``docs/method.md`` sets each against the paper).

Plant (eq. 1, device joint convention)::

    M(q) qdd + C(q, qd) qd + G(q) + tau_e = tau,    tau_e = f(qd) - J^T F_e

The lumped unknown tau_e (friction, contact, model error) is estimated from the
previous tick, with the sign consistent with eq. (1) and an inertia gain
Mb = alpha M (0 < alpha <= 1)::

    tau_e_raw = tau(t-L) - Mb qdd(t-L) - C qd(t-L) - G(q(t-L))

its slow external part bounded by the stiffness (per joint; k_c = None: no bound)::

    c     = (1 - alpha) M qdd_d(t-L)                 free-space value of tau_e_raw
    s     = lowpass(tau_e_raw - c)                   (tde_bound_cutoff_hz)
    b     = (k_c + k_t w(|e|)) X^sf                  w = 1 below e_on, 0 beyond e_off
    tau_e_hat = tau_e_raw - (s - sat(s, b))

and the law is, with e = q_d - q, r = e_dot + k e::

    tau = Mb (qdd_d + k e_dot) + C (qd_d + k e) + G + tau_e_hat + K_imp r
    K_imp r = sign(r) max(k_s X^sf |r|, Gamma eps min(1, |r| / phi))

Substituting the plant gives, for any alpha and whatever the bound did,
Mb r_dot + (C + K_imp) r = tau_e - tau_e_hat + (M - Mb) qdd; with alpha = 1
that is exactly eq. (42): M r_dot + (C + K_imp) r = tau_e - tau_e_hat.

Decisions:

* **The delayed signals.** tau(t-L) is the torque *applied* on the previous tick
  (after the clamp: that is what acted on the plant). qdd(t-L) is the velocity
  difference over the last tick, (qd(t) - qd(t-L)) / L: for a torque held
  over the tick it is the mean acceleration that torque produced, so it pairs
  with tau(t-L) and with M, C, G evaluated at the previous state (kept from the
  previous tick, not recomputed). It is low-passed (first order,
  ``accel_cutoff_hz``, default 100 Hz at 1 kHz) because differentiating an
  encoder amplifies its noise by 1/L. ``accel_cutoff_hz=None`` removes the
  filter and its lag. The first tick has no history: tau_e_hat = 0.
* **K_imp (eq. 40 and its boundary layer).** The printed eq. (40),
  K_imp = max(k_s X^sf, Gamma eps / |r|) per joint, makes
  K_imp r = sign(r) max(k_s X^sf |r|, Gamma eps): a jump of Gamma eps at
  r = 0 (chatter) and a division by zero. ``law="literal"`` keeps it (with
  sign(0) = 0). The default ``law="boundary"`` smooths only the robust floor,
  Gamma eps -> Gamma eps min(1, |r| / phi) over a layer of width
  ``phi_rad_s``: the term is continuous at r = 0 and its effective gain
  K_imp r / r = max(k_s X^sf, Gamma eps min(1/phi, 1/|r|)) is never below
  eq. (37)'s k_s X^sf, so the stiffness factor acts at every error, fine
  tracking included (a saturation of the whole term, sat(r/phi) max(...),
  would cap the gain at Gamma eps / phi inside the layer whatever X is).
* **Reduced inertia gain** ``inertia_gain`` alpha (default 0.25). The estimate
  contains Mb qdd(t-L): with quantised encoders qdd is the noisiest signal of
  the loop (one count of 4.1e-4 rad, differentiated twice over 1 ms, is
  410 rad/s^2). The standard time-delay-control choice Mb = alpha M, in the
  feedforward and in the estimate alike, scales that noise by alpha. Without
  the bound the estimate is tau_e(t-L) + (M - Mb) qdd(t-L), so the right side
  of the error dynamics above is tau_e - tau_e(t-L) + (M - Mb)(qdd - qdd(t-L)):
  eq. (42)'s one-tick estimation error plus the change of acceleration over
  one tick. For a rigid arm the acceleration then obeys
  qdd = alpha u + (1 - alpha) qdd(t-L) (u the acceleration the law asks for),
  a first-order low-pass with its pole at 1 - alpha, stable for 0 < alpha < 2;
  a plant heavier than the model moves the effective alpha toward 0, still
  stable. The control benchmark's tuning picks 0.25 with quantised encoders
  and with ideal sensors alike; ``inertia_gain=1`` is the exact form.
* **Compliance: the estimate's slow external part is bounded by k_c X^sf**
  (``tde_bound_nm``, default 0.03 N m, scalar or per joint). Unbounded, the
  estimate cancels any external force within a tick, contact included; it is
  also an integrator (at a stall, qdd = 0 and tau_e_hat(t) = tau(t-L) - C qd - G
  = tau_e_hat(t-L) + K_imp r + ...), so against a rigid obstacle it winds up
  to the actuator limit whatever the operator's stiffness. Bounded: the
  deviation of the estimate from its free-space value c (the inertia the
  reduced gain leaves in it; 0 for alpha = 1), low-passed, is the external
  torque the estimate is cancelling; what exceeds k_c X^sf of it is taken out.
  A force below the bound (friction, model and gravity error of the nominal
  model) is cancelled as before; beyond it the residual meets the impedance
  alone, so a persistent external torque tau_ext settles at
  K_imp r = tau_ext - k_c X^sf, a deflection (tau_ext - k_c X^sf) / (k k_s X^sf)
  in e: the cancelled part and the stiffness both scale with X^sf, so the arm
  yields in proportion to 1/X^sf (relaxed: soft; tense: stiff). The bound acts
  on the low-passed part so that zero-mean sensor noise neither hits it nor is
  clipped into a bias; the fast part of a force (an impact) is still met by
  the estimate. The bound holds no state beyond its low-pass (the estimate is
  recomputed every tick from the applied torque and the measured motion), so
  it cannot wind up. Relation to eqs. (38)-(44): while the bound is inactive
  the law is eqs. (38)-(40) and, with alpha = 1, eq. (42) holds and eq. (44)'s
  argument applies. While it is active the estimation error
  tau_e - tau_e_hat is the bounded excess of tau_e over k_c X^sf, no longer
  the small one-tick difference eq. (43) assumes; with V = r^T M r (eq. 41),
  V_dot = 2 r^T (tau_e - tau_e_hat) - 2 r^T K_imp r < 0 outside
  |r| <= |tau_e - tau_e_hat| / (k_s X^sf), so r stays uniformly ultimately
  bounded: the arm comes to rest against a rigid obstacle with a bounded
  force instead of at the torque limit. The price is disturbance rejection:
  an external force above k_c X^sf (a 1 N push on the Touch is about 0.1 N m
  at the elbow) moves the arm by the impedance's compliance.
  That price is kept for the blocked arm only: see the tracking allowance.
* **Tracking allowance: a push is rejected, a blocked arm yields.** While the
  arm tracks (|e| <= e_on, ``tde_block_error_rad``, default 0.01 rad of joint
  error norm) the bound is (k_c + k_t) X^sf (``tde_track_bound_nm`` k_t,
  default 0.12 N m: 0.15 N m at X = 1, above the 0.1 N m of a 1 N push on the
  Touch), so a push, friction or a heavier payload is cancelled within ticks as
  by the unbounded estimate, and the error stays far below e_on (a 1 N push
  deflects the simulated Touch by 0.004 rad at X = 1). An arm held off its
  reference beyond e_off (default 0.03 rad) is blocked: the reference runs
  into something, and cancelling more would only press harder into it; there
  the bound is k_c X^sf and the arm yields in proportion to 1/X^sf (the contact
  run of the benchmarks holds 0.067 rad). w is a quintic smoothstep between the
  two, so the bound is continuous in e. A force above (k_c + k_t) X^sf breaks
  the arm away: the error passes e_off and the arm settles at the compliant
  deflection (tau_ext - k_c X^sf) / (k k_s X^sf), like a torque-limiting
  clutch: with the defaults the fade, k_t X^sf / (e_off - e_on), is steeper
  than the impedance's static stiffness k k_s X^sf, so under a constant force
  an equilibrium between e_on and e_off is unstable, and the arm is either
  rigid (below e_on) or yielding (beyond e_off). The allowance scales with
  X^sf as the bound does, so the stiffness still orders the response to every
  force. ``tde_track_bound_nm=0`` gives the bound k_c X^sf at every error.
  ``tde_bound_nm=None`` is the unbounded estimate of eq. (39).
* **Units.** The paper's k_s = 10, eps = 1, Gamma = 100 have no units; read as
  N m s/rad and N m, Gamma eps = 100 N m is 300 to 500 times the Touch's
  limits (0.2 / 0.35 / 0.2 N m): every joint is at its clamp on every tick
  with r != 0 (the clamp keeps the command within the limits; the motion is
  bang-bang, so not what the paper's arm did). Defaults are SI for the
  simulated Touch: k = 25 1/s, k_s = 0.03 N m s/rad, Gamma eps = 0.004 N m,
  phi = 0.2 rad/s (so Gamma eps / phi = 0.02 N m s/rad stays below k_s X
  at every X >= 1: the stiffness, not the floor, sets fine tracking), the
  bound k_c = 0.03 N m with the allowance k_t = 0.12 N m over
  e_on, e_off = 0.01, 0.03 rad, alpha = 0.25. ``benchmarks/stiffness.py``
  chose k_s, k_c and the allowance: at X = 1 the contact with an obstacle stays
  below half of that at X = 3 and off the clamp, and a 1 N push moves the arm
  as little as the unbounded estimate lets it; ``benchmarks/control.py`` chose
  alpha and the filter. The paper's numbers are reachable by configuration
  (``ImpedanceGains(ks_nm_s_rad=10, gamma=100, eps_nm=1)``), and
  :meth:`ImpedanceGains.warnings` states what they do against given limits.
* **Clamp.** The output is clamped to the actuator limits; both the unclamped
  and the clamped torque are reported (``LawTerms``), with which joints saturated.
* ``tde=False`` drops tau_e_hat (and with it the reduced inertia gain: the
  feedforward uses M): the same law as plain computed torque with an
  impedance term (the comparison controller of the benchmarks).

No allocation per tick: every intermediate lives in buffers made in
``__init__``; :meth:`TdeImpedanceLaw.step` writes into them and returns the same
:class:`LawTerms` object every call.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = ["DynamicsModel", "ImpedanceGains", "LawTerms", "TdeImpedanceLaw", "JointPD"]

_LAWS = ("boundary", "literal")

_log = logging.getLogger(__name__)


class DynamicsModel(Protocol):
    """What the law needs of the arm: M, C, G writing into ``out`` (3,) / (3, 3)."""

    def mass_matrix(self, q_rad: np.ndarray, out: np.ndarray | None = None) -> np.ndarray: ...

    def coriolis(self, q_rad: np.ndarray, qd_rad_s: np.ndarray,
                 out: np.ndarray | None = None) -> np.ndarray: ...

    def gravity(self, q_rad: np.ndarray, out: np.ndarray | None = None) -> np.ndarray: ...


@dataclass(frozen=True)
class ImpedanceGains:
    """Gains of the TDE adaptive impedance law (module docstring for units).

    Attributes:
        k_per_s: k of r = e_dot + k e, 1/s.
        ks_nm_s_rad: k_s of eq. (37), K_imp = k_s X^sf, N m s/rad (scalar or 3 values).
        gamma: Gamma of eq. (40), dimensionless.
        eps_nm: eps of eq. (40), N m (Gamma eps is the robust torque floor).
        phi_rad_s: boundary-layer width on r, rad/s (law="boundary").
        law: "boundary" (default: the floor smoothed over phi) or "literal"
            (eq. 40 as printed).
        accel_cutoff_hz: low-pass on the differentiated velocity, Hz, or None.
        tde: include the time-delay estimate (False: computed torque + impedance).
        inertia_gain: alpha of Mb = alpha M in the feedforward and the
            estimate, in (0, 1]; 1 is the exact form of eq. (42). With
            tde=False it is not used (computed torque keeps M).
        tde_bound_nm: k_c, N m (scalar or 3 values, > 0): the slow part of the
            estimate's external torque is bounded per joint to k_c X^sf; None: unbounded.
        tde_bound_cutoff_hz: cutoff of the low-pass that separates that slow
            part, Hz (> 0).
        tde_track_bound_nm: k_t, N m (scalar or 3 values, >= 0): while the arm
            tracks its reference the bound is (k_c + k_t) X^sf, so a brief push
            is cancelled as by the unbounded estimate; 0: the bound is k_c X^sf
            at every error.
        tde_block_error_rad: (e_on, e_off), rad, 0 <= e_on < e_off: the norm of
            the joint error over which k_t fades out (all of it below e_on, none
            above e_off: the arm is held off its reference, i.e. blocked).

    Raises ValueError naming the field when a value is out of its range.
    """

    k_per_s: float = 25.0
    ks_nm_s_rad: float | tuple[float, float, float] = 0.03
    gamma: float = 1.0
    eps_nm: float = 0.004
    phi_rad_s: float = 0.2
    law: str = "boundary"
    accel_cutoff_hz: float | None = 100.0
    tde: bool = True
    inertia_gain: float = 0.25
    tde_bound_nm: float | tuple[float, float, float] | None = 0.03
    tde_bound_cutoff_hz: float = 20.0
    tde_track_bound_nm: float | tuple[float, float, float] = 0.12
    tde_block_error_rad: tuple[float, float] = (0.01, 0.03)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.k_per_s) and self.k_per_s >= 0):
            raise ValueError(f"ImpedanceGains.k_per_s must be >= 0, got {self.k_per_s!r}")
        ks = np.broadcast_to(np.asarray(self.ks_nm_s_rad, dtype=float), (3,))
        if not (np.all(np.isfinite(ks)) and np.all(ks > 0)):
            raise ValueError(f"ImpedanceGains.ks_nm_s_rad must be > 0, got {self.ks_nm_s_rad!r}")
        for name in ("gamma", "eps_nm", "phi_rad_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"ImpedanceGains.{name} must be >= 0, got {v!r}")
        if self.law not in _LAWS:
            raise ValueError(f"ImpedanceGains.law must be one of {_LAWS}, got {self.law!r}")
        if self.law == "boundary" and self.phi_rad_s <= 0:
            raise ValueError("ImpedanceGains.phi_rad_s must be > 0 with law='boundary'")
        c = self.accel_cutoff_hz
        if c is not None and not (math.isfinite(c) and c > 0):
            raise ValueError(f"ImpedanceGains.accel_cutoff_hz must be > 0 or None, got {c!r}")
        a = self.inertia_gain
        if not (math.isfinite(a) and 0 < a <= 1):
            raise ValueError(f"ImpedanceGains.inertia_gain must be in (0, 1], got {a!r}")
        fb = self.tde_bound_cutoff_hz
        if not (math.isfinite(fb) and fb > 0):
            raise ValueError(f"ImpedanceGains.tde_bound_cutoff_hz must be > 0, got {fb!r}")
        if self.tde_bound_nm is not None:
            kc = np.broadcast_to(np.asarray(self.tde_bound_nm, dtype=float), (3,))
            if not (np.all(np.isfinite(kc)) and np.all(kc > 0)):
                raise ValueError("ImpedanceGains.tde_bound_nm must be > 0 (scalar or 3 values) "
                                 f"or None, got {self.tde_bound_nm!r}")
        kt = np.broadcast_to(np.asarray(self.tde_track_bound_nm, dtype=float), (3,))
        if not (np.all(np.isfinite(kt)) and np.all(kt >= 0)):
            raise ValueError("ImpedanceGains.tde_track_bound_nm must be >= 0 (scalar or 3 values), "
                             f"got {self.tde_track_bound_nm!r}")
        try:
            eb = tuple(float(v) for v in self.tde_block_error_rad)
        except (TypeError, ValueError):
            eb = ()
        if not (len(eb) == 2 and all(math.isfinite(v) for v in eb) and 0 <= eb[0] < eb[1]):
            raise ValueError("ImpedanceGains.tde_block_error_rad must be (e_on, e_off) with "
                             f"0 <= e_on < e_off, rad, got {self.tde_block_error_rad!r}")

    def warnings(self, tau_max_nm: np.ndarray, x_range: tuple[float, float] = (1.0, 3.0)) -> list[str]:
        """What these gains do against actuator limits ``tau_max_nm`` (3,), N m,
        for stiffness factors in ``x_range``: one sentence per problem, empty if none.

        Flags a robust floor Gamma eps at or above a joint's limit (every tick
        with r != 0 is then at the clamp: the paper's Gamma eps = 100 on a
        Touch-sized arm) and an estimate bound k_c X^sf at or above a limit
        (the bound no longer limits the contact force below the clamp).
        The law runs with such gains (its output is clamped, so the command
        stays within the limits); the caller decides whether to warn or refuse.
        """
        tmax = np.asarray(tau_max_nm, dtype=float)
        out = []
        ge = self.gamma * self.eps_nm
        if ge >= float(tmax.min()):
            out.append(f"Gamma eps = {ge:g} N m is at or above the actuator limit "
                       f"{float(tmax.min()):g} N m: the robust floor alone saturates every joint on every "
                       "tick with r != 0 (bang-bang at the clamp); the paper's Gamma = 100, eps = 1 are "
                       "not N m on this arm, lower controller.gamma or controller.eps_nm")
        if self.tde and self.tde_bound_nm is not None:
            kc = np.broadcast_to(np.asarray(self.tde_bound_nm, dtype=float), (3,)) * float(x_range[1])
            if np.any(kc >= tmax):
                out.append(f"the estimate's bound k_c X^sf reaches {np.round(kc, 4).tolist()} N m at "
                           f"X^sf = {x_range[1]:g}, at or above the limits {tmax.tolist()} N m: contact "
                           "is not limited below the clamp, lower controller.tde_bound_nm")
        return out


class LawTerms:
    """The terms of one tick (arrays (3,), overwritten every tick: copy to keep).

    Attributes:
        tau_nm: clamped torque to apply, N m.
        tau_unclamped_nm: the law's output before the clamp, N m.
        tau_e_hat_nm: the time-delay estimate, N m.
        k_imp_nm_s_rad: K_imp per joint (effective, K_imp r / r where r != 0).
        r_rad_s: r = e_dot + k e.
        e_rad, ed_rad_s: joint error and its rate.
        saturated: bool (3,), joints at the clamp.
        v_lyapunov: V = r^T M r of eq. (41).
    """

    __slots__ = ("tau_nm", "tau_unclamped_nm", "tau_e_hat_nm", "k_imp_nm_s_rad", "r_rad_s",
                 "e_rad", "ed_rad_s", "saturated", "v_lyapunov")

    def __init__(self) -> None:
        self.tau_nm = np.zeros(3)
        self.tau_unclamped_nm = np.zeros(3)
        self.tau_e_hat_nm = np.zeros(3)
        self.k_imp_nm_s_rad = np.zeros(3)
        self.r_rad_s = np.zeros(3)
        self.e_rad = np.zeros(3)
        self.ed_rad_s = np.zeros(3)
        self.saturated = np.zeros(3, dtype=bool)
        self.v_lyapunov = 0.0


class TdeImpedanceLaw:
    """The law of the module docstring, one call per control tick.

    Args:
        model: M, C, G of the arm the law runs on (nominal; it never sees the plant).
        gains: :class:`ImpedanceGains`.
        tau_max_nm: (3,) actuator limits for the clamp, N m.
        period_s: control period L, s.
        delay_ticks: whole ticks between writing a command and the start of its
            effect on the measured velocity, beyond the one tick the estimate
            always assumes (int >= 0). 0 for an arm that steps when written
            (the simulation); 1 for a device whose servo loop applies a
            command at its next servo tick and latches the state before it
            (the Touch through OpenHaptics). The estimate then pairs the last
            tick's velocity change with the torque written ``1 + delay_ticks``
            ticks ago, the torque that produced it. A mismatch here is not a
            small error: with one tick of unmodelled delay the estimate's own
            recursion has its poles on the unit circle (tau_k = tau_{k-1} -
            tau_{k-2} + ..., an oscillation at a sixth of the rate), and the
            joints chatter between their limits.

    Lifecycle: construct, then :meth:`step` every tick; :meth:`reset` forgets
    the history (first tick again: tau_e_hat = 0).

    Attributes:
        warnings: :meth:`ImpedanceGains.warnings` for ``tau_max_nm`` (list of
            str, empty for sane gains); each is logged (``logging``, level
            WARNING) when the law is constructed. Such gains still run: the
            output is clamped.
    """

    def __init__(self, model: DynamicsModel, gains: ImpedanceGains, tau_max_nm: np.ndarray,
                 period_s: float, delay_ticks: int = 0) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        if isinstance(delay_ticks, bool) or not isinstance(delay_ticks, int) or delay_ticks < 0:
            raise ValueError(f"delay_ticks must be an int >= 0, got {delay_ticks!r}")
        self.delay_ticks = delay_ticks
        # the torques written over the last 1 + delay_ticks ticks, oldest at _tau_i
        self._tau_ring = np.zeros((delay_ticks + 1, 3))
        self._tau_i = 0
        self._ticks = 0
        tmax = np.asarray(tau_max_nm, dtype=float)
        if tmax.shape != (3,) or not np.all(tmax > 0):
            raise ValueError(f"tau_max_nm must be 3 values > 0, got {tau_max_nm!r}")
        self.model = model
        self.gains = gains
        self.period_s = float(period_s)
        self._tmax = tmax.copy()
        self._ntmax = -tmax
        self._ks = np.broadcast_to(np.asarray(gains.ks_nm_s_rad, dtype=float), (3,)).copy()
        self._ge = float(gains.gamma * gains.eps_nm)
        # the reduced inertia gain belongs to the time-delay estimate; computed
        # torque (tde=False) keeps the model's M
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
        #: what these gains do against these limits (ImpedanceGains.warnings),
        #: each also logged as a warning at construction
        self.warnings: list[str] = gains.warnings(tmax)
        for w in self.warnings:
            _log.warning("impedance gains: %s", w)
        self.terms = LawTerms()
        # model terms now and at the previous tick (swapped, not copied)
        self._M, self._Mp = np.zeros((3, 3)), np.zeros((3, 3))
        self._C, self._Cp = np.zeros((3, 3)), np.zeros((3, 3))
        self._G, self._Gp = np.zeros(3), np.zeros(3)
        self._qd_prev = np.zeros(3)
        self._tau_prev = np.zeros(3)
        self._qdd_f = np.zeros(3)
        self._v1 = np.zeros(3)
        self._v2 = np.zeros(3)
        self._have_prev = False

    def _limit_external(self, th: np.ndarray, stiffness: float, e: np.ndarray) -> None:
        """Bound the slow external part of the estimate ``th`` (in place) to
        (k_c + k_t w(|e|)) X, ``e`` the joint error.

        The free-space value of the estimate is c = (1 - alpha) M qdd_d(t-L)
        (the inertia the reduced gain leaves in it); its deviation from c is
        the external torque, low-passed at ``tde_bound_cutoff_hz``, and what
        that slow part exceeds the bound by is taken out of the estimate.
        w is 1 for |e| <= e_on, 0 for |e| >= e_off, a quintic smoothstep between.
        """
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
        # excess = slow - clip(slow, -b, b), subtracted from the estimate
        np.multiply(self._kt, w, out=b)
        b += self._kc
        b *= stiffness
        np.minimum(slow, b, out=v)
        b *= -1.0
        np.maximum(v, b, out=v)
        np.subtract(slow, v, out=v)
        th -= v

    def reset(self) -> None:
        """Forget the previous tick."""
        self._have_prev = False
        self._qdd_f[:] = 0.0
        self._ext_slow[:] = 0.0
        self._tau_ring[:] = 0.0
        self._tau_i = 0
        self._ticks = 0

    def step(self, q: np.ndarray, qd: np.ndarray, q_des: np.ndarray, qd_des: np.ndarray,
             qdd_des: np.ndarray, stiffness: float) -> LawTerms:
        """Torque for this tick.

        Args:
            q, qd: measured joint angles (rad) and velocities (rad/s), (3,).
            q_des, qd_des, qdd_des: joint reference, (3,).
            stiffness: the stiffness factor X^sf (dimensionless, > 0).
        Returns the :class:`LawTerms` (the same object every call).
        Raises ValueError when an input is not finite (nothing is updated then;
        the caller must drive its safe stop).
        """
        t = self.terms
        if not (math.isfinite(stiffness) and stiffness > 0):
            raise ValueError(f"stiffness must be finite and > 0, got {stiffness!r}")
        for name, a in (("q", q), ("qd", qd), ("q_des", q_des), ("qd_des", qd_des),
                        ("qdd_des", qdd_des)):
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
        # tau = M (qdd_d + k ed) + C (qd_d + k e) + G + tau_e_hat + K_imp r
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
        # time-delay estimate from the previous tick
        th = t.tau_e_hat_nm
        if self.gains.tde and self._have_prev and self._ticks > self.delay_ticks:
            np.subtract(qd, self._qd_prev, out=v1)
            v1 *= 1.0 / self.period_s
            qf = self._qdd_f
            # first-order low-pass: qf += alpha (raw - qf)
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
        # impedance term: sign(r) max(ks X |r|, Gamma eps [min(1, |r|/phi)])
        kimp = t.k_imp_nm_s_rad
        ge = self._ge
        phi = self.gains.phi_rad_s
        boundary = self.gains.law == "boundary"
        for i in range(3):
            ri = float(r[i])
            ai = abs(ri)
            kx = float(self._ks[i]) * stiffness
            if boundary:
                # the floor fades inside the layer; the stiffness part never does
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
        # V = r^T M r (eq. 41)
        np.dot(M, r, out=v2)
        t.v_lyapunov = float(np.dot(r, v2))
        # clamp
        out = t.tau_nm
        np.clip(tau, self._ntmax, self._tmax, out=out)
        np.not_equal(out, tau, out=t.saturated)
        if not (math.isfinite(out[0]) and math.isfinite(out[1]) and math.isfinite(out[2])):
            raise ValueError(f"the law produced a non-finite torque {tau!r}")
        # keep this tick for the next estimate (swap buffers, no copies of M, C, G)
        self._Mp, self._M = self._M, self._Mp
        self._Cp, self._C = self._C, self._Cp
        self._Gp, self._G = self._G, self._Gp
        self._qd_prev[:] = qd
        self._qdd_des_prev[:] = qdd_des
        self._tau_prev[:] = out
        # the ring's oldest slot takes this tick's torque: it is the one the
        # estimate pairs with the velocity change 1 + delay_ticks ticks from now
        self._tau_ring[self._tau_i] = out
        self._tau_i = (self._tau_i + 1) % self._tau_ring.shape[0]
        self._ticks += 1
        self._have_prev = True
        return t


class JointPD:
    """A joint PD with gravity compensation, tau = Kp e + Kd e_dot + G(q), clamped.

    The baseline a user would write first (the benchmark's ``pd``).

    Args:
        model: provides G(q).
        kp_nm_rad, kd_nm_s_rad: gains per joint (3,) or scalars.
        tau_max_nm: (3,) limits.
    """

    def __init__(self, model: DynamicsModel, kp_nm_rad, kd_nm_s_rad, tau_max_nm) -> None:
        self.model = model
        self.kp = np.broadcast_to(np.asarray(kp_nm_rad, dtype=float), (3,)).copy()
        self.kd = np.broadcast_to(np.asarray(kd_nm_s_rad, dtype=float), (3,)).copy()
        self._tmax = np.asarray(tau_max_nm, dtype=float).copy()
        self.terms = LawTerms()
        self._G = np.zeros(3)
        self._v = np.zeros(3)

    def reset(self) -> None:
        """Stateless; for interface symmetry."""

    def step(self, q, qd, q_des, qd_des, qdd_des, stiffness) -> LawTerms:
        """Torque for this tick (stiffness and qdd_des unused). Same return as the TDE law."""
        t = self.terms
        self.model.gravity(q, out=self._G)
        np.subtract(q_des, q, out=t.e_rad)
        np.subtract(qd_des, qd, out=t.ed_rad_s)
        tau = t.tau_unclamped_nm
        np.multiply(self.kp, t.e_rad, out=tau)
        np.multiply(self.kd, t.ed_rad_s, out=self._v)
        tau += self._v
        tau += self._G
        np.clip(tau, -self._tmax, self._tmax, out=t.tau_nm)
        np.not_equal(t.tau_nm, tau, out=t.saturated)
        if not np.all(np.isfinite(t.tau_nm)):
            raise ValueError(f"the PD produced a non-finite torque {tau!r}")
        return t
