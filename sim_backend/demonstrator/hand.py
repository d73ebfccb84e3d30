"""The simulated operator's hand: plays demonstrations on the simulated arm (synthetic).

A :class:`SimHand` is a property of the *plant*: it is given to the simulated
arm in :attr:`SimArmConfig.hand <reflexd.sim_backend.arm_config.SimArmConfig>`
and acts on it as the operator's hand acts on a Touch, so that a recorder sees
it only through :meth:`Arm.read() <reflexd.drivers.arm.Arm.read>`, as it would
with a person at a real device:

* a **finger in the handle**: at every physics step the arm asks the hand for
  the force it puts on the tool tip (:meth:`SimHand.force_board_n`), a stiff
  spring-damper toward the hand's target point and velocity, from the *true*
  tip position and velocity (the hand holds the handle, not the encoders);
* the **stylus buttons**: the arm reports :meth:`SimHand.buttons` in
  ``ArmState.buttons``.

Script. The hand plays ``N`` demonstrations of the simulated demonstrator
(:class:`~reflexd.sim_backend.demonstrator.trials.DemoMotion`, the path the
demonstrator's hand moved, without the sensor noise of the synthetic
recording) one after the other, on one time line that starts at sim time 0::

    lead-in hold | trial 0 | rest | return | transfer | rest | trial 1 | ... | trial N-1 | tail hold

Each trial is played sample for sample, with its own buttons (button 1 held
for the first and the last ``DemoConfig.button_hold_s``: the presses that
start and end it) and its rests. Between trials the hand rests, brings the
tool back along the trial's own path played backwards (collision-free by
construction: it is the demonstrated path, which clears the obstacle), moves
it in a minimum-jerk transfer to the next trial's (jittered) start, and rests
again; no button is pressed outside the trials. The return goes twice as fast
as the demonstration by default (``return_speed``). Every segment starts and
ends at rest, so the script's position is continuous and its velocity (central
differences of the script) is smooth.

Lift. The simulated tip is a 3 mm ball centred on the tool point
(:data:`~reflexd.drivers.touch.inertia.TIP_RADIUS_M`), which the board stops
3 mm above its surface, while the demonstrator's paths start and end *on*
the surface (z = 0). The hand therefore plays every path raised by
``lift_m`` (default :data:`HAND_LIFT_M` = 4 mm: the ball 1 mm above the
board), so the tool follows the demonstrated shape without scraping the
board; the recorded path is the demonstrator's plus ``(0, 0, lift_m)``.

Gains (defaults :data:`HAND_STIFFNESS_N_M`, :data:`HAND_DAMPING_N_S_M`,
:data:`HAND_MAX_FORCE_N`). The force is
``F = clip(K (p_target − p) + D (v_target − v), |F| <= F_max)``, board frame.
On the Touch the effective mass at the tool point, (J M⁻¹ Jᵀ)⁻¹, ranges from
16 g to 62 g over the board task; the demonstrations accelerate the tool by
at most about 2.6 m/s², so the force needed to carry the arm is below about
0.2 N (0.6 N for the unbalanced weight if the arm is commanded zero torque)
and friction adds about 0.02 N. K = 1000 N/m keeps the spring's share of
that under 0.2 mm (0.6 mm at zero torque). The force acts through an explicit
step (computed at the start of the step, as the push of the simulated arm):
with ω = √(K/m) ≤ 250 rad/s, ω·dt ≤ 0.25 at 1 kHz, and D = 8 N s/m gives a
damping ratio of 0.5 (62 g) to 1.0 (16 g) with D·dt/m ≤ 0.5, well inside
the stable range of the semi-implicit step. F_max = 15 N is a firm human
grip; it never binds in a normal demonstration. Measured (PyBullet at 1 kHz,
default friction, ordinary and tall-obstacle conditions): with gravity
compensation the tool point stays within 0.16 mm of the hand's target over
whole scripts (RMS 0.07-0.09 mm) and a recorded trial within 0.21 mm of the
demonstrator's recorded path plus the lift (tests/daemon/test_record.py requires
< 1 mm); at zero torque within 0.72 mm (the spring then carries the arm's
weight). The damper, fed the target's velocity, does much of the tracking:
the error grows slowly as K is lowered.

Timing. The arm calls the hand at the time the step *ends* (the sample time
of the state it produces), so the hand aims at where its script will be
when the new sample is taken.

Nothing here imports PyBullet, reads a clock or draws random numbers: a hand
is a deterministic function of sim time and the tip's state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from reflexd.sim_backend.demonstrator.config import DemoConfig
from reflexd.sim_backend.demonstrator.trials import DemoMotion

__all__ = [
    "HAND_DAMPING_N_S_M",
    "HAND_LIFT_M",
    "HAND_MAX_FORCE_N",
    "HAND_STIFFNESS_N_M",
    "HandTrial",
    "SimHand",
]

#: Default hand stiffness, N/m (module docstring, "Gains").
HAND_STIFFNESS_N_M = 1000.0
#: Default hand damping, N s/m.
HAND_DAMPING_N_S_M = 8.0
#: Largest force the hand exerts, N.
HAND_MAX_FORCE_N = 15.0
#: Default lift of the played paths above the demonstrated ones, m (module docstring, "Lift").
HAND_LIFT_M = 0.004

_DEMO = DemoConfig()


def _three(x: Sequence[float] | np.ndarray) -> list[float]:
    """Three numbers as a list of Python floats (raises ValueError for another shape)."""
    if type(x) is list and len(x) == 3 and type(x[0]) is float and type(x[1]) is float \
            and type(x[2]) is float:
        return x  # read only
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (3,):
        return x.tolist()
    a = np.asarray(x, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"expected 3 numbers, got shape {a.shape}")
    return a.tolist()


class HandTrial:
    """Where one demonstration sits in a hand's script.

    Attributes:
        trial_id: the demonstration's trial id.
        start_s, end_s: sim times of its first and last sample, s.
        first_sample: index of its first sample in the script.
        samples: its number of samples.
    """

    __slots__ = ("trial_id", "start_s", "end_s", "first_sample", "samples")

    def __init__(self, trial_id: str, start_s: float, end_s: float, first_sample: int,
                 samples: int) -> None:
        self.trial_id = trial_id
        self.start_s = start_s
        self.end_s = end_s
        self.first_sample = first_sample
        self.samples = samples

    def __repr__(self) -> str:
        return (f"HandTrial({self.trial_id!r}, start_s={self.start_s:.3f}, end_s={self.end_s:.3f}, "
                f"samples={self.samples})")


def _reversed_at(path: np.ndarray, speed: float) -> np.ndarray:
    """``path`` (T, 3) backwards, ``speed`` times as fast: samples at the same period
    along the reversed path, linearly interpolated between its samples (at speed 1
    exactly ``path[::-1]``, at speed 2 every second sample), ending on ``path[0]``."""
    n = path.shape[0]
    m = max(2, int(round((n - 1) / speed)) + 1) if n > 1 else 1
    if m >= n:
        return path[::-1].copy()
    u = np.linspace(n - 1.0, 0.0, m)
    return np.column_stack([np.interp(u, np.arange(n), path[:, j]) for j in range(path.shape[1])])


def _positive(name: str, v: float, *, zero_ok: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"SimHand.{name} must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v) or (v < 0 if zero_ok else v <= 0):
        raise ValueError(f"SimHand.{name} must be finite and {'>= 0' if zero_ok else '> 0'}, got {v!r}")
    return v


class SimHand:
    """The simulated operator's hand (module docstring).

    Args:
        motions: the demonstrations to play, in order (at least one; all with
            the same sample period, normally the demonstrator's 1 kHz).
        lift_m: height added to every played path, m (>= 0).
        stiffness_n_m, damping_n_s_m: gains K (> 0) and D (>= 0) of the finger.
        max_force_n: bound on the force's magnitude, N (> 0).
        lead_in_s: hold at the first start before the first trial, s.
        rest_s: hold after a trial and again before the next one, s.
        transfer_s: duration of the move between two trials' starts, s.
        tail_s: hold after the last trial, s.
        return_speed: how much faster than it demonstrated the hand goes back along the
            trial's path after it (> 0; default 2: a person brings the stylus back
            without the care of the demonstration, and the return is about a third of
            a simulated session, so it sets how long recording takes). The rest
            before the next trial lets the arm settle at its start either way.
        rest_activation: muscle activation outside the trials (default the
            demonstrator's rest level).

    Raises:
        ValueError: naming the argument.
    """

    def __init__(self, motions: Sequence[DemoMotion], *, lift_m: float = HAND_LIFT_M,
                 stiffness_n_m: float = HAND_STIFFNESS_N_M, damping_n_s_m: float = HAND_DAMPING_N_S_M,
                 max_force_n: float = HAND_MAX_FORCE_N, lead_in_s: float = 0.5,
                 rest_s: float = 0.4, transfer_s: float = 0.4, tail_s: float = 0.5,
                 return_speed: float = 2.0, rest_activation: float = _DEMO.emg_rest_level) -> None:
        motions = list(motions)
        if not motions or not all(isinstance(m, DemoMotion) for m in motions):
            raise ValueError("SimHand.motions must be a non-empty sequence of DemoMotion")
        dts = [float(np.median(np.diff(m.trial.t_s))) for m in motions]
        dt = dts[0]
        if any(abs(d - dt) > 1e-9 * dt for d in dts):
            raise ValueError(f"SimHand.motions must share one sample period, got {sorted(set(dts))}")
        self.lift_m = _positive("lift_m", lift_m, zero_ok=True)
        self.stiffness_n_m = _positive("stiffness_n_m", stiffness_n_m)
        self.damping_n_s_m = _positive("damping_n_s_m", damping_n_s_m, zero_ok=True)
        self.max_force_n = _positive("max_force_n", max_force_n)
        durations = {name: _positive(name, v, zero_ok=True) for name, v in
                     (("lead_in_s", lead_in_s), ("rest_s", rest_s), ("transfer_s", transfer_s),
                      ("tail_s", tail_s))}
        speed = _positive("return_speed", return_speed)
        ra = _positive("rest_activation", rest_activation, zero_ok=True)
        if ra > 1:
            raise ValueError(f"SimHand.rest_activation must be in [0, 1], got {ra!r}")
        self.rest_activation = ra
        self.period_s = dt

        def n_of(seconds: float) -> int:
            return int(round(seconds / dt))

        pos: list[np.ndarray] = []
        btn: list[np.ndarray] = []
        act: list[np.ndarray] = []
        trials: list[HandTrial] = []
        count = 0

        def add(p: np.ndarray, b: np.ndarray | None = None, a: np.ndarray | None = None) -> None:
            nonlocal count
            n = p.shape[0]
            pos.append(p)
            btn.append(np.zeros(n, dtype=np.int64) if b is None else np.asarray(b, dtype=np.int64))
            act.append(np.full(n, ra) if a is None else np.asarray(a, dtype=float))
            count += n

        def hold(x: np.ndarray, seconds: float) -> None:
            n = n_of(seconds)
            if n > 0:
                add(np.repeat(x[None, :], n, axis=0))

        first = np.asarray(motions[0].hand_board_m, dtype=float)
        hold(first[0], durations["lead_in_s"])
        for i, m in enumerate(motions):
            path = np.asarray(m.hand_board_m, dtype=float)
            if path.ndim != 2 or path.shape != (m.trial.t_s.shape[0], 3) or not np.all(np.isfinite(path)):
                raise ValueError(f"SimHand.motions[{i}]: hand_board_m must be finite, shape (T, 3)")
            n = path.shape[0]
            trials.append(HandTrial(m.trial.trial_id, count * dt, (count + n - 1) * dt, count, n))
            add(path, m.trial.buttons, np.clip(m.activation, 0.0, 1.0))
            if i + 1 == len(motions):
                break
            hold(path[-1], durations["rest_s"])
            add(_reversed_at(path, speed))  # back along the demonstrated (collision-free) path
            nxt = np.asarray(motions[i + 1].hand_board_m[0], dtype=float)
            n_tr = n_of(durations["transfer_s"])
            if n_tr > 1:
                u = np.linspace(0.0, 1.0, n_tr)
                s = u * u * u * (u * (6.0 * u - 15.0) + 10.0)
                add(path[0] + s[:, None] * (nxt - path[0]))
            hold(nxt, durations["rest_s"])
        hold(np.asarray(motions[-1].hand_board_m[-1], dtype=float), durations["tail_s"])

        p = np.concatenate(pos)
        p[:, 2] += self.lift_m
        self._p = p
        self._v = np.gradient(p, dt, axis=0) if p.shape[0] > 1 else np.zeros_like(p)
        self._b = np.concatenate(btn)
        self._a = np.concatenate(act)
        for a in (self._p, self._v, self._b, self._a):
            a.setflags(write=False)
        # The script again as Python floats and ints, for the per-step calls (the arm asks
        # for a force and the buttons every physics step): the same numbers, read
        # without making a numpy scalar or array per step.
        self._p_rows: list[list[float]] = self._p.tolist()
        self._v_rows: list[list[float]] = self._v.tolist()
        self._b_list: list[int] = self._b.tolist()
        self._n = p.shape[0]
        self._rate = 1.0 / dt
        self.trials: tuple[HandTrial, ...] = tuple(trials)
        """Where each demonstration sits in the script (for setting up the plant and for tests)."""

    # -- the script --------------------------------------------------------------
    @property
    def duration_s(self) -> float:
        """Sim time of the script's last sample, s (the hand holds still after it)."""
        return (self._n - 1) * self.period_s

    @property
    def start_board_m(self) -> np.ndarray:
        """(3,) the hand's target at sim time 0, m (where it takes the handle)."""
        return self._p[0].copy()

    def _index(self, t_s: float) -> tuple[int, float]:
        x = t_s * self._rate
        if x <= 0.0:
            return 0, 0.0
        if x >= self._n - 1:
            return self._n - 1, 0.0
        i = int(x)
        f = x - i
        if f > 1.0 - 1e-9:  # on the grid up to rounding: that sample exactly
            return i + 1, 0.0
        return i, f

    def target(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The hand's target position (3,), m, and velocity (3,), m/s, board frame, at sim time ``t_s``.

        Linear interpolation between script samples; held at the ends.
        """
        i, f = self._index(float(t_s))
        if f == 0.0:
            return self._p[i].copy(), self._v[i].copy()
        return ((1.0 - f) * self._p[i] + f * self._p[i + 1],
                (1.0 - f) * self._v[i] + f * self._v[i + 1])

    def buttons(self, t_s: float) -> int:
        """Stylus button bitmask at sim time ``t_s`` (the nearest script sample's)."""
        x = float(t_s) * self._rate
        i = min(max(int(math.floor(x + 0.5)), 0), self._n - 1)
        return self._b_list[i]

    def activation_profile(self) -> tuple[np.ndarray, np.ndarray]:
        """(times_s, values) of the operator's muscle activation over the script, on its
        sample grid: the demonstrations' own activation during the trials, the rest
        level elsewhere (for :class:`~reflexd.sim_backend.emg_config.SimEmgConfig`)."""
        return np.arange(self._n) * self.period_s, self._a.copy()

    # -- the finger ----------------------------------------------------------------
    def force_board_n(self, t_s: float, p_board_m: Sequence[float] | np.ndarray,
                      v_board_m_s: Sequence[float] | np.ndarray) -> np.ndarray:
        """(3,) force of the hand on the tool tip, N, board frame, at sim time ``t_s``, for the
        tip's true position ``p_board_m`` (m) and velocity ``v_board_m_s`` (m/s) (arrays or
        sequences of 3 numbers).

        ``F = K (p_t - p) + D (v_t - v)``, bounded to ``F_max`` in magnitude. Worked out
        on Python floats (this is the simulated arm's call on every physics step, where
        (3,) array arithmetic costs several times the arithmetic itself), with the IEEE
        operations of the array expressions :meth:`_force_array` evaluates, element by
        element in their order: the interpolation ``(1 - f) p_i + f p_(i+1)``, then the
        spring and the damper. So the force is that of the array arithmetic bit for
        bit. Only the bound is decided on ``Fx² + Fy² + Fz²``: a force within a
        relative 1e-9 of ``F_max`` or beyond it (a demonstration never comes near) is
        left to :meth:`_force_array`, whose norm and scaling are then the ones used.
        """
        p = _three(p_board_m)
        v = _three(v_board_m_s)
        i, f = self._index(float(t_s))
        p0, v0 = self._p_rows[i], self._v_rows[i]
        if f == 0.0:
            (px, py, pz), (vx, vy, vz) = p0, v0
        else:
            p1, v1 = self._p_rows[i + 1], self._v_rows[i + 1]
            g = 1.0 - f
            px, py, pz = g * p0[0] + f * p1[0], g * p0[1] + f * p1[1], g * p0[2] + f * p1[2]
            vx, vy, vz = g * v0[0] + f * v1[0], g * v0[1] + f * v1[1], g * v0[2] + f * v1[2]
        k, d = self.stiffness_n_m, self.damping_n_s_m
        fx = k * (px - p[0]) + d * (vx - v[0])
        fy = k * (py - p[1]) + d * (vy - v[1])
        fz = k * (pz - p[2]) + d * (vz - v[2])
        bound = self.max_force_n * (1.0 - 1e-9)
        if not fx * fx + fy * fy + fz * fz < bound * bound:  # near or over the bound, or NaN
            return self._force_array(t_s, np.array(p), np.array(v))
        return np.array([fx, fy, fz])

    def _force_array(self, t_s: float, p_board_m: np.ndarray, v_board_m_s: np.ndarray) -> np.ndarray:
        """:meth:`force_board_n` in array arithmetic (its reference, and its bounded case)."""
        p_t, v_t = self.target(t_s)
        f = self.stiffness_n_m * (p_t - p_board_m) + self.damping_n_s_m * (v_t - v_board_m_s)
        norm = float(np.linalg.norm(f))
        if norm > self.max_force_n:
            f *= self.max_force_n / norm
        return f

    def describe(self) -> dict[str, str]:
        """The hand's parameters as strings (for a recording's metadata)."""
        return {"hand": "reflexd.sim_backend.demonstrator.hand.SimHand (simulated operator, synthetic)",
                "hand_lift_m": repr(self.lift_m), "hand_stiffness_n_m": repr(self.stiffness_n_m),
                "hand_damping_n_s_m": repr(self.damping_n_s_m),
                "hand_max_force_n": repr(self.max_force_n)}

    def __repr__(self) -> str:
        return (f"SimHand({len(self.trials)} trials, {self.duration_s:.3f} s, "
                f"K={self.stiffness_n_m:g} N/m, D={self.damping_n_s_m:g} N s/m, lift={self.lift_m:g} m)")
