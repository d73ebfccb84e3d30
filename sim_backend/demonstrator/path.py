"""Noise-free path of a demonstration: task frame, reaction bump, path model and clock.

The model is described in the module docstring of
:mod:`reflexd.sim_backend.demonstrator.trials` ("Task frame", "Ordinary
motion", "Reactive motion", "Timing"). Everything here is deterministic; the
random draws of a trial and the noise added to its path are in the demonstrator.

* :func:`task_frame` -- the frame x′ along start→goal, y′ left, z′ up.
* :func:`reaction_bump` -- the plateau bump β(p) of the reaction.
* :func:`min_jerk` -- the minimum-jerk progress of the movement.
* :class:`PathModel` -- lateral and vertical deviation of one trial along its path,
  and the rate dτ/dt of its minimum-jerk clock (arc-length timing).
* :class:`PathClock` -- real time t(τ) of that clock, and its inverse, the phase.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "PathClock",
    "PathModel",
    "min_jerk",
    "reaction_bump",
    "task_frame",
]


def task_frame(start_board_m: np.ndarray, goal_board_m: np.ndarray
               ) -> tuple[np.ndarray, float]:
    """Task frame of a start → goal movement on the board.

    Args:
        start_board_m, goal_board_m: (3,) points with equal z, m.

    Returns:
        ``(R, L)``: R (3, 3) with rows x′ (along start→goal), y′ = z′ × x′
        (left), z′ (up) expressed in the board frame, so that
        ``(p_board - start) @ R.T`` gives task coordinates; L the path
        length, m.
    """
    d = np.asarray(goal_board_m, dtype=float) - np.asarray(start_board_m, dtype=float)
    d[2] = 0.0
    length = float(np.linalg.norm(d))
    if length <= 0:
        raise ValueError("start and goal coincide")
    ex = d / length
    ez = np.array([0.0, 0.0, 1.0])
    ey = np.cross(ez, ex)
    return np.stack([ex, ey, ez]), length


def _smoothstep(v: np.ndarray) -> np.ndarray:
    """C² quintic smoothstep 6v⁵ − 15v⁴ + 10v³ on v clipped to [0, 1]."""
    v = np.clip(v, 0.0, 1.0)
    return v * v * v * (v * (6.0 * v - 15.0) + 10.0)


def reaction_bump(p_m: np.ndarray, p_obstacle_m: float, plateau_half_m: float,
                  lead_m: float, fall_m: float) -> np.ndarray:
    """Plateau bump β(p) ∈ [0, 1] of the reaction (C² in p).

    Rises with the quintic smoothstep over [p_o − plateau − lead, p_o − plateau],
    is 1 on [p_o − plateau, p_o + plateau] and falls over
    [p_o + plateau, p_o + plateau + fall]. All arguments in metres along the path.
    """
    p = np.asarray(p_m, dtype=float)
    rise = _smoothstep((p - (p_obstacle_m - plateau_half_m - lead_m)) / lead_m)
    fall = _smoothstep(((p_obstacle_m + plateau_half_m + fall_m) - p) / fall_m)
    return np.minimum(rise, fall)


def min_jerk(u: np.ndarray) -> np.ndarray:
    """Minimum-jerk progress 10u³ − 15u⁴ + 6u⁵ on u clipped to [0, 1].

    (The same quintic as :func:`_smoothstep`; kept apart because it plays a
    different role.)
    """
    return _smoothstep(u)


def _hermite(x_grid: np.ndarray, y_grid: np.ndarray, dydx_grid: np.ndarray,
             x: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation of y(x) given values and slopes on an increasing grid."""
    i = np.clip(np.searchsorted(x_grid, x, side="right") - 1, 0, x_grid.size - 2)
    h = x_grid[i + 1] - x_grid[i]
    s = (x - x_grid[i]) / h
    s2, s3 = s * s, s * s * s
    return ((2 * s3 - 3 * s2 + 1) * y_grid[i] + (s3 - 2 * s2 + s) * h * dydx_grid[i]
            + (-2 * s3 + 3 * s2) * y_grid[i + 1] + (s3 - s2) * h * dydx_grid[i + 1])


def _smoothstep_rate(v: np.ndarray) -> np.ndarray:
    """d/dv of :func:`_smoothstep` (zero outside [0, 1])."""
    v = np.clip(v, 0.0, 1.0)
    return 30.0 * v * v * (1.0 - v) ** 2


def _smoothstep_accel(v: np.ndarray) -> np.ndarray:
    """d²/dv² of :func:`_smoothstep` (zero outside [0, 1])."""
    v = np.clip(v, 0.0, 1.0)
    return 60.0 * v * (1.0 - v) * (1.0 - 2.0 * v)


@dataclass(frozen=True)
class PathModel:
    """Noise-free geometry and timing of one trial in its task frame (all m)."""

    length_m: float
    bow_m: float
    lift_m: float
    reactive: bool = False
    p_obstacle_m: float = 0.0
    plateau_half_m: float = 1.0
    lead_m: float = 1.0
    fall_m: float = 1.0
    target_y_m: float = 0.0
    target_z_m: float = 0.0
    slowdown: float = 0.0
    arc_length_timing: bool = True
    corner_radius_m: float = 0.0
    corner_smoothing_m: float = 0.005
    _p_grid_m: np.ndarray = field(init=False, repr=False, compare=False)
    _corner_factor: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # The corner slowdown uses the curvature smoothed along the path: the raw
        # curvature of the smoothstep rises within a millimetre, and a speed that
        # followed it would jerk (no hand does that).
        p = np.linspace(0.0, self.length_m, int(np.ceil(self.length_m / 1e-4)) + 1)
        factor = np.ones_like(p)
        if self.arc_length_timing and self.corner_radius_m > 0:
            _, _, dy, dz, ddy, ddz = self.deviation(p)
            # |γ' × γ''| / |γ'|³ with γ' = (1, y', z'), γ'' = (0, y'', z'').
            cross = np.sqrt((dy * ddz - dz * ddy) ** 2 + ddz ** 2 + ddy ** 2)
            kappa = cross / (1.0 + dy * dy + dz * dz) ** 1.5
            if self.corner_smoothing_m > 0:
                dp = p[1] - p[0]
                half = int(np.ceil(4.0 * self.corner_smoothing_m / dp))
                kern = np.exp(-0.5 * (np.arange(-half, half + 1) * dp
                                      / self.corner_smoothing_m) ** 2)
                kappa = np.convolve(np.pad(kappa, half, mode="edge"), kern / kern.sum(),
                                    mode="valid")
            factor = (1.0 + self.corner_radius_m * kappa) ** (-1.0 / 3.0)
        object.__setattr__(self, "_p_grid_m", p)
        object.__setattr__(self, "_corner_factor", factor)

    def bump(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """β(p), dβ/dp (1/m) and d²β/dp² (1/m²); all zero for an ordinary trial."""
        if not self.reactive:
            z = np.zeros_like(p)
            return z, z, z
        a = self.p_obstacle_m - self.plateau_half_m - self.lead_m
        c = self.p_obstacle_m + self.plateau_half_m + self.fall_m
        v_rise, v_fall = (p - a) / self.lead_m, (c - p) / self.fall_m
        rise, fall = _smoothstep(v_rise), _smoothstep(v_fall)
        on_rise = rise <= fall
        slope = np.where(on_rise, _smoothstep_rate(v_rise) / self.lead_m,
                         -_smoothstep_rate(v_fall) / self.fall_m)
        curv = np.where(on_rise, _smoothstep_accel(v_rise) / self.lead_m ** 2,
                        _smoothstep_accel(v_fall) / self.fall_m ** 2)
        return np.minimum(rise, fall), slope, curv

    def deviation(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                 np.ndarray, np.ndarray, np.ndarray]:
        """Lateral y′, vertical z′ and their first and second derivatives in p.

        Returns ``(y, z, dy, dz, ddy, ddz)`` (m, 1, 1/m).
        """
        k = np.pi / self.length_m
        sin_p, cos_p = np.sin(k * p), np.cos(k * p)
        y_o = self.bow_m * sin_p
        dy_o = self.bow_m * k * cos_p
        ddy_o = -self.bow_m * k * k * sin_p
        z_o = self.lift_m * sin_p ** 2
        dz_o = self.lift_m * k * np.sin(2.0 * k * p)
        ddz_o = 2.0 * self.lift_m * k * k * np.cos(2.0 * k * p)
        beta, dbeta, ddbeta = self.bump(p)
        ty, tz = self.target_y_m - y_o, self.target_z_m - z_o
        y = y_o + beta * ty
        z = z_o + beta * tz
        dy = dy_o * (1.0 - beta) + dbeta * ty
        dz = dz_o * (1.0 - beta) + dbeta * tz
        ddy = ddy_o * (1.0 - beta) - 2.0 * dbeta * dy_o + ddbeta * ty
        ddz = ddz_o * (1.0 - beta) - 2.0 * dbeta * dz_o + ddbeta * tz
        return y, z, dy, dz, ddy, ddz

    def clock_rate(self, p: np.ndarray) -> np.ndarray:
        """dτ/dt at along-path p: the rate of the minimum-jerk clock in real time.

        With arc-length timing the tool's *path speed* is the minimum-jerk bell
        (in τ) times the reaction slowdown (1 − slowdown·β) times a corner
        factor (1 + r_c κ)^(−1/3), κ the path's curvature smoothed over
        ``corner_smoothing_m`` of path and r_c ``corner_radius_m`` (a
        saturating form of the two-thirds power law of hand movements)::

            dτ/dt = (1 − slowdown·β) (1 + r_c κ)^(−1/3) / |dγ/dp|

        Without it only the along-path rate is scaled, dτ/dt = 1 − slowdown·β
        (the simpler model: fast and abrupt for tall obstacles).
        """
        beta, _, _ = self.bump(p)
        rate = 1.0 - self.slowdown * beta
        if not self.arc_length_timing:
            return rate
        _, _, dy, dz, _, _ = self.deviation(p)
        corner = np.interp(p, self._p_grid_m, self._corner_factor)
        return rate * corner / np.sqrt(1.0 + dy * dy + dz * dz)


@dataclass(frozen=True)
class PathClock:
    """Real time t(τ) of the minimum-jerk clock τ ∈ [0, T], tabulated on a 0.1 ms grid."""

    duration_s: float
    tau_s: np.ndarray
    t_s: np.ndarray
    rate: np.ndarray

    @classmethod
    def build(cls, duration_s: float, model: PathModel) -> PathClock:
        """Integrate dt/dτ = 1 / ``model.clock_rate(p(τ))`` (trapezoid)."""
        n = int(np.ceil(duration_s / 1e-4)) + 1
        tau = np.linspace(0.0, duration_s, n)
        rate = model.clock_rate(model.length_m * min_jerk(tau / duration_s))
        inv = 1.0 / rate
        t = np.concatenate([[0.0], np.cumsum(0.5 * (inv[1:] + inv[:-1]) * np.diff(tau))])
        return cls(duration_s, tau, t, rate)

    @property
    def total_s(self) -> float:
        """Duration of the (slowed) movement, s."""
        return float(self.t_s[-1])

    def phase(self, t_move_s: np.ndarray) -> np.ndarray:
        """Phase u = τ/T ∈ [0, 1] at movement times (clamped before and after).

        Inverts t(τ) by cubic Hermite interpolation with the exact slopes
        dτ/dt, which keeps the phase smooth at 1 kHz; the rate is > 0
        everywhere, so t(τ) is invertible.
        """
        tq = np.clip(t_move_s, 0.0, self.total_s)
        tau = _hermite(self.t_s, self.tau_s, self.rate, tq)
        return np.clip(tau / self.duration_s, 0.0, 1.0)
