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

Kernels. On the Touch's model (one with ``kernel_constants``) the per-tick
arithmetic, M, C and G included, runs in the compiled kernel when it is built
(:mod:`reflexd.skills.kernels`; its state, the previous tick and the torque
ring, then lives in one float array), else, and for any other model, in the
Python float code of :meth:`TdeImpedanceLaw.step`: the same expressions in the
same order, so the same bits. A law picks one at construction and keeps it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from reflexd.skills import kernels

__all__ = ["DynamicsModel", "ImpedanceGains", "LawTerms", "TdeImpedanceLaw", "JointPD"]

_LAWS = ("boundary", "literal")

_log = logging.getLogger(__name__)


class DynamicsModel(Protocol):
    """What the law needs of the arm: M, C, G writing into ``out`` (3,) / (3, 3).

    A model may also offer ``dynamics_rows(q, qd) -> (M, C, G)``, the same
    numbers as rows of Python floats (nested lists, M and C 3 x 3, G 3); the law
    then calls it instead of the three methods (one call, no array written
    and read back), and must get the same bits either way.
    """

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
                 "e_rad", "ed_rad_s", "saturated", "v_lyapunov", "buffer")

    def __init__(self) -> None:
        #: (7, 3): the float terms' rows in one buffer (the compiled law writes it
        #: whole): e, ed, r, tau_e_hat, k_imp, tau_unclamped, tau
        self.buffer = b = np.zeros((7, 3))
        self.e_rad, self.ed_rad_s, self.r_rad_s = b[0], b[1], b[2]
        self.tau_e_hat_nm, self.k_imp_nm_s_rad = b[3], b[4]
        self.tau_unclamped_nm, self.tau_nm = b[5], b[6]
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
        self._model = model
        # the torques written over the last 1 + delay_ticks ticks, oldest at _tau_i
        self._tau_ring = [(0.0, 0.0, 0.0)] * (delay_ticks + 1)
        self._tau_i = 0
        self._ticks = 0
        tmax = np.asarray(tau_max_nm, dtype=float)
        if tmax.shape != (3,) or not np.all(tmax > 0):
            raise ValueError(f"tau_max_nm must be 3 values > 0, got {tau_max_nm!r}")
        self.gains = gains
        self.period_s = float(period_s)
        # the per-tick arithmetic is on Python floats (module docstring: no
        # allocation, and numpy's per-call cost dwarfs a 3-vector's arithmetic)
        self._tmax = tuple(tmax.tolist())
        self._ks = tuple(np.broadcast_to(np.asarray(gains.ks_nm_s_rad, dtype=float), (3,)).tolist())
        self._ge = float(gains.gamma * gains.eps_nm)
        self._phi = float(gains.phi_rad_s)
        self._boundary = gains.law == "boundary"
        self._tde = bool(gains.tde)
        # the reduced inertia gain belongs to the time-delay estimate; computed
        # torque (tde=False) keeps the model's M
        self._alpha_m = float(gains.inertia_gain) if gains.tde else 1.0
        self._kc = (None if gains.tde_bound_nm is None else
                    tuple(np.broadcast_to(np.asarray(gains.tde_bound_nm, dtype=float), (3,)).tolist()))
        self._kt = tuple(np.broadcast_to(np.asarray(gains.tde_track_bound_nm, dtype=float), (3,)).tolist())
        self._e_on, self._e_off = (float(v) for v in gains.tde_block_error_rad)
        self._beta_b = 1.0 - math.exp(-2.0 * math.pi * gains.tde_bound_cutoff_hz * period_s)
        self._ext_slow = (0.0, 0.0, 0.0)
        self._qdd_des_prev = (0.0, 0.0, 0.0)
        self._k = float(gains.k_per_s)
        c = gains.accel_cutoff_hz
        self._alpha = 1.0 if c is None else 1.0 - math.exp(-2.0 * math.pi * c * period_s)
        #: what these gains do against these limits (ImpedanceGains.warnings),
        #: each also logged as a warning at construction
        self.warnings: list[str] = gains.warnings(tmax)
        for w in self.warnings:
            _log.warning("impedance gains: %s", w)
        self.terms = LawTerms()
        # the model writes M, C, G into these; the previous tick's are kept as
        # rows of floats (M.tolist(), ...), which is all the estimate reads
        self._M, self._C, self._G = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3)
        zero33 = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
        self._Mp, self._Cp, self._Gp = zero33, zero33, [0.0, 0.0, 0.0]
        self._qd_prev = (0.0, 0.0, 0.0)
        self._qdd_f = (0.0, 0.0, 0.0)
        self._have_prev = False
        constants = getattr(model, "kernel_constants", None)
        self._ck = kernels.compiled() if constants is not None else None
        if self._ck is not None:
            self._ctx = self._kernel_context(constants()["dynamics"])
            self._ck_law = self._ck.law

    @property
    def model(self) -> DynamicsModel:
        """The nominal model (fixed at construction: the compiled kernel holds its constants)."""
        return self._model

    @property
    def kernel(self) -> str:
        """``"c"`` when this law runs the compiled kernel, else ``"python"``."""
        return "c" if self._ck is not None else "python"

    def _kernel_context(self, dynamics: tuple[float, ...]) -> np.ndarray:
        """The compiled kernel's float array: the gains, the model's constants, then the
        state (previous M, C, G, qd, the filtered acceleration, the bound's low-pass, the
        previous qdd_d, the ring's index, the tick count, whether a previous tick is
        kept, the torque ring), in the layout of ``skills/ckernels.c``."""
        kc = self._kc if self._kc is not None else (0.0, 0.0, 0.0)
        params = (self._k, self._alpha_m, *self._ks, self._ge, self._phi, float(self._boundary),
                  float(self._tde), *self._tmax, float(self._kc is not None), *kc, *self._kt, self._e_on,
                  self._e_off, self._beta_b, self._alpha, self.period_s, float(self.delay_ticks))
        if len(params) != 25 or len(dynamics) != 11:
            raise ValueError("the compiled law's context has 25 gains and 11 model constants")
        ctx = np.zeros(self._ck.LAW_STATE + 3 * (self.delay_ticks + 1))
        ctx[:36] = (*params, *dynamics)
        return ctx

    def _limit_external(self, th: tuple[float, float, float], stiffness: float,
                        e: tuple[float, float, float]) -> tuple[float, float, float]:
        """The estimate ``th`` with its slow external part bounded to
        (k_c + k_t w(|e|)) X, ``e`` the joint error (floats, (3,) each).

        The free-space value of the estimate is c = (1 - alpha) M qdd_d(t-L)
        (the inertia the reduced gain leaves in it); its deviation from c is
        the external torque, low-passed at ``tde_bound_cutoff_hz``, and what
        that slow part exceeds the bound by is taken out of the estimate.
        w is 1 for |e| <= e_on, 0 for |e| >= e_off, a quintic smoothstep between.
        Updates the low-pass state.
        """
        t0, t1, t2 = th
        e0, e1, e2 = e
        en = math.sqrt(e0 ** 2 + e1 ** 2 + e2 ** 2)
        if en <= self._e_on:
            w = 1.0
        elif en >= self._e_off:
            w = 0.0
        else:
            u = (en - self._e_on) / (self._e_off - self._e_on)
            w = 1.0 - u * u * u * (u * (6.0 * u - 15.0) + 10.0)
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = self._Mp
        a0, a1, a2 = self._qdd_des_prev
        ca = 1.0 - self._alpha_m
        c0 = (m00 * a0 + m01 * a1 + m02 * a2) * ca
        c1 = (m10 * a0 + m11 * a1 + m12 * a2) * ca
        c2 = (m20 * a0 + m21 * a1 + m22 * a2) * ca
        beta = self._beta_b
        s0, s1, s2 = self._ext_slow
        s0 += ((t0 - c0) - s0) * beta
        s1 += ((t1 - c1) - s1) * beta
        s2 += ((t2 - c2) - s2) * beta
        self._ext_slow = (s0, s1, s2)
        kt0, kt1, kt2 = self._kt
        kc0, kc1, kc2 = self._kc
        # excess = slow - clip(slow, -b, b), subtracted from the estimate
        b = (kt0 * w + kc0) * stiffness
        v = s0 if s0 < b else b
        t0 -= s0 - (v if v > -b else -b)
        b = (kt1 * w + kc1) * stiffness
        v = s1 if s1 < b else b
        t1 -= s1 - (v if v > -b else -b)
        b = (kt2 * w + kc2) * stiffness
        v = s2 if s2 < b else b
        t2 -= s2 - (v if v > -b else -b)
        return t0, t1, t2

    def reset(self) -> None:
        """Forget the previous tick."""
        if self._ck is not None:
            # the filtered acceleration, the bound's low-pass, ring index, tick count,
            # the previous tick's flag and the ring (the rest is overwritten before use)
            c = self._ctx
            c[60:66] = 0.0
            c[69:] = 0.0
        self._have_prev = False
        self._qdd_f = (0.0, 0.0, 0.0)
        self._ext_slow = (0.0, 0.0, 0.0)
        self._tau_ring = [(0.0, 0.0, 0.0)] * len(self._tau_ring)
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

        Each input is read once into floats and each term array written once;
        the matrix-vector products are unrolled for a general 3x3 M and C (the
        sums in row order, so the last bit may differ from a BLAS product).
        """
        t = self.terms
        if not (math.isfinite(stiffness) and stiffness > 0):
            raise ValueError(f"stiffness must be finite and > 0, got {stiffness!r}")
        if self._ck is not None:
            return self._step_compiled(q, qd, q_des, qd_des, qdd_des, stiffness)
        nd = np.ndarray
        if (type(q) is nd and type(qd) is nd and type(q_des) is nd and type(qd_des) is nd
                and type(qdd_des) is nd):
            q0, q1, q2 = q.tolist()
            w0, w1, w2 = qd.tolist()
            d0, d1, d2 = q_des.tolist()
            v0, v1, v2 = qd_des.tolist()
            a0, a1, a2 = qdd_des.tolist()
        else:
            q0, q1, q2 = _floats3(q)
            w0, w1, w2 = _floats3(qd)
            d0, d1, d2 = _floats3(q_des)
            v0, v1, v2 = _floats3(qd_des)
            a0, a1, a2 = _floats3(qdd_des)
        # one test for all fifteen (a non-finite value makes the sum non-finite;
        # only then, or on an overflow of the sum, is each input looked at)
        if not math.isfinite(q0 + q1 + q2 + w0 + w1 + w2 + d0 + d1 + d2 + v0 + v1 + v2 + a0 + a1 + a2):
            _check_finite((("q", q), ("qd", qd), ("q_des", q_des), ("qd_des", qd_des), ("qdd_des", qdd_des)))
        m = self.model
        rows = getattr(m, "dynamics_rows", None)
        if rows is not None:
            Mr, Cr, Gr = rows(q, qd)
        else:
            m.mass_matrix(q, out=self._M)
            m.coriolis(q, qd, out=self._C)
            m.gravity(q, out=self._G)
            Mr = self._M.tolist()
            Cr = self._C.tolist()
            Gr = self._G.tolist()
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = Mr
        (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = Cr
        k = self._k
        e0, e1, e2 = d0 - q0, d1 - q1, d2 - q2
        ed0, ed1, ed2 = v0 - w0, v1 - w1, v2 - w2
        r0, r1, r2 = e0 * k + ed0, e1 * k + ed1, e2 * k + ed2
        # tau = Mb (qdd_d + k ed) + C (qd_d + k e) + G + tau_e_hat + K_imp r
        am = self._alpha_m
        x0, x1, x2 = ed0 * k + a0, ed1 * k + a1, ed2 * k + a2
        y0, y1, y2 = e0 * k + v0, e1 * k + v1, e2 * k + v2
        g0, g1, g2 = Gr
        u0 = (m00 * x0 + m01 * x1 + m02 * x2) * am + (c00 * y0 + c01 * y1 + c02 * y2) + g0
        u1 = (m10 * x0 + m11 * x1 + m12 * x2) * am + (c10 * y0 + c11 * y1 + c12 * y2) + g1
        u2 = (m20 * x0 + m21 * x1 + m22 * x2) * am + (c20 * y0 + c21 * y1 + c22 * y2) + g2
        # time-delay estimate from the previous tick
        if self._tde and self._have_prev and self._ticks > self.delay_ticks:
            p0, p1, p2 = self._qd_prev
            inv = 1.0 / self.period_s
            al = self._alpha
            f0, f1, f2 = self._qdd_f
            # first-order low-pass: qf += alpha (raw - qf)
            f0 += ((w0 - p0) * inv - f0) * al
            f1 += ((w1 - p1) * inv - f1) * al
            f2 += ((w2 - p2) * inv - f2) * al
            self._qdd_f = (f0, f1, f2)
            (n00, n01, n02), (n10, n11, n12), (n20, n21, n22) = self._Mp
            (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = self._Cp
            h0, h1, h2 = self._Gp
            o0, o1, o2 = self._tau_ring[self._tau_i]
            th = (o0 - ((n00 * f0 + n01 * f1 + n02 * f2) * am + (b00 * p0 + b01 * p1 + b02 * p2) + h0),
                  o1 - ((n10 * f0 + n11 * f1 + n12 * f2) * am + (b10 * p0 + b11 * p1 + b12 * p2) + h1),
                  o2 - ((n20 * f0 + n21 * f1 + n22 * f2) * am + (b20 * p0 + b21 * p1 + b22 * p2) + h2))
            if self._kc is not None:
                th = self._limit_external(th, stiffness, (e0, e1, e2))
            th0, th1, th2 = th
            u0 += th0
            u1 += th1
            u2 += th2
        else:
            th0 = th1 = th2 = 0.0
        # impedance term: sign(r) max(ks X |r|, Gamma eps [min(1, |r|/phi)])
        ks0, ks1, ks2 = self._ks
        ge, phi, boundary = self._ge, self._phi, self._boundary
        i0, k0 = _impedance(r0, ks0 * stiffness, ge, phi, boundary)
        i1, k1 = _impedance(r1, ks1 * stiffness, ge, phi, boundary)
        i2, k2 = _impedance(r2, ks2 * stiffness, ge, phi, boundary)
        u0 += i0
        u1 += i1
        u2 += i2
        # V = r^T M r (eq. 41)
        t.v_lyapunov = (r0 * (m00 * r0 + m01 * r1 + m02 * r2) + r1 * (m10 * r0 + m11 * r1 + m12 * r2)
                        + r2 * (m20 * r0 + m21 * r1 + m22 * r2))
        # clamp (as np.clip: a NaN stays NaN, an infinity goes to the limit)
        l0, l1, l2 = self._tmax
        s0 = -l0 if u0 < -l0 else (l0 if u0 > l0 else u0)
        s1 = -l1 if u1 < -l1 else (l1 if u1 > l1 else u1)
        s2 = -l2 if u2 < -l2 else (l2 if u2 > l2 else u2)
        a = t.e_rad
        a[0], a[1], a[2] = e0, e1, e2
        a = t.ed_rad_s
        a[0], a[1], a[2] = ed0, ed1, ed2
        a = t.r_rad_s
        a[0], a[1], a[2] = r0, r1, r2
        a = t.tau_e_hat_nm
        a[0], a[1], a[2] = th0, th1, th2
        a = t.k_imp_nm_s_rad
        a[0], a[1], a[2] = k0, k1, k2
        a = t.tau_unclamped_nm
        a[0], a[1], a[2] = u0, u1, u2
        a = t.tau_nm
        a[0], a[1], a[2] = s0, s1, s2
        a = t.saturated
        a[0], a[1], a[2] = s0 != u0, s1 != u1, s2 != u2
        if not (math.isfinite(s0) and math.isfinite(s1) and math.isfinite(s2)):
            raise ValueError(f"the law produced a non-finite torque {t.tau_unclamped_nm!r}")
        # keep this tick for the next estimate
        self._Mp, self._Cp, self._Gp = Mr, Cr, Gr
        self._qd_prev = (w0, w1, w2)
        self._qdd_des_prev = (a0, a1, a2)
        # the ring's oldest slot takes this tick's torque: it is the one the
        # estimate pairs with the velocity change 1 + delay_ticks ticks from now
        self._tau_ring[self._tau_i] = (s0, s1, s2)
        self._tau_i = (self._tau_i + 1) % len(self._tau_ring)
        self._ticks += 1
        self._have_prev = True
        return t


    def _step_compiled(self, q: np.ndarray, qd: np.ndarray, q_des: np.ndarray, qd_des: np.ndarray,
                       qdd_des: np.ndarray, stiffness: float) -> LawTerms:
        """:meth:`step` in the compiled kernel (the same bits, the same errors)."""
        t = self.terms
        inputs = (q, qd, q_des, qd_des, qdd_des)
        x = float(stiffness)
        try:
            v = self._ck_law(self._ctx, q, qd, q_des, qd_des, qdd_des, x, t.buffer, t.saturated)
        except (TypeError, ValueError):  # an input that is not a contiguous float64 (3,): as one
            inputs = tuple(np.ascontiguousarray(a, dtype=float) for a in inputs)
            if any(a.shape != (3,) for a in inputs):
                shapes = [a.shape for a in inputs]
                raise ValueError(f"the law's inputs must be (3,) each, got {shapes}") from None
            v = self._ck_law(self._ctx, *inputs, x, t.buffer, t.saturated)
        if type(v) is float:
            t.v_lyapunov = v
            return t
        if v == 1:
            _check_finite(tuple(zip(("q", "qd", "q_des", "qd_des", "qdd_des"), inputs, strict=True)))
        t.v_lyapunov = v[1]
        raise ValueError(f"the law produced a non-finite torque {t.tau_unclamped_nm!r}")


def _floats3(a: np.ndarray) -> list[float]:
    """The three values of a (3,) input as Python numbers (``tolist`` for an ndarray)."""
    if type(a) is np.ndarray:
        return a.tolist()
    return [float(a[0]), float(a[1]), float(a[2])]


def _check_finite(inputs: tuple[tuple[str, np.ndarray], ...]) -> None:
    """Raise ValueError naming the first input with a non-finite value."""
    for name, a in inputs:
        if not (math.isfinite(a[0]) and math.isfinite(a[1]) and math.isfinite(a[2])):
            raise ValueError(f"{name} is not finite: {a!r}")


def _impedance(ri: float, kx: float, ge: float, phi: float, boundary: bool) -> tuple[float, float]:
    """One joint's impedance term sign(r) max(k_s X |r|, Gamma eps [min(1, |r|/phi)])
    and its effective gain K_imp (the term over r; at r = 0 its limit), for
    ``kx`` = k_s X and ``ge`` = Gamma eps."""
    ai = abs(ri)
    if boundary:
        # the floor fades inside the layer; the stiffness part never does
        floor = ge if ai >= phi else ge * ai / phi
        mag = max(kx * ai, floor)
    else:
        mag = max(kx * ai, ge)
    ti = ((ri > 0) - (ri < 0)) * mag
    if ri != 0.0:
        return ti, ti / ri
    return ti, (max(kx, ge / phi) if boundary else kx)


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
