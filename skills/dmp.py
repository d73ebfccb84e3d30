"""Discrete dynamic movement primitive in a task frame — paper eqs. (3)-(5), (20)-(21), (33).

Model (normalised time t~ = t / tau, ' = d/dt~)::

    s' = -gamma s                                   canonical system, eq. (5), s(0) = 1
    x' = v,  v' = K (g - x) - D v + A f(s) + u_r    transformation system, eq. (3)
    f(s) = theta^T Psi(s),  psi_i = phi_i(s) s / sum_k phi_k(s),  phi_i = exp(-h_i (s - c_i)^2)

``u_r`` is an optional extra forcing (the reactive skill of :mod:`reactive`); it
enters the same linear system, which is why a reaction can be added, blended or
scaled in forcing space and the path follows linearly.

Decisions (``docs/method.md`` sets them against the paper):

* **Task frame.** With ``scaling="task"`` (the default for d = 2
  or 3) the DMP is learned and generalised in a frame attached to the task:
  x' along start -> goal, z' up (board z), y' = z' x x' (to the left). The
  along-path axis has amplitude A = path length (it scales with the task); the
  lateral and vertical axes have A = 1 m (absolute: a 4 cm obstacle needs 4 cm
  of clearance at any path length). This keeps vertical motion when start and
  goal share a height (eq. (3)'s A = g - x0 would be 0 there) and keeps a left
  detour on the left when the heading changes sign (elementwise scaling mirrors
  it). ``scaling="elementwise"`` is the paper-literal A = g - x0 per axis, kept
  to show its defect; ``scaling="absolute"`` uses A = 1 on every axis (the 1-D
  stiffness DMP uses it). A start->goal direction within 1e-9 of vertical takes
  y' from the board's y axis; a zero-length task uses the identity frame.
* **Basis.** Centres evenly spaced in *time* (c_i = exp(-gamma t_i)), widths
  from the spacing so neighbours cross at ``overlap`` of their peak. Evenly
  in time gives every part of the movement the same resolution; evenly in s
  would crowd the kernels into the slow end of the phase.
* **Fitting** (``objective="path"``, the default). The weights minimise the
  squared distance between the demonstrated path and the DMP's own rollout of
  it, sample by sample in the task frame (each axis divided by its amplitude
  A), plus a ridge (``ridge``, relative to the mean diagonal of the Gram
  matrix). The rollout is linear in the weights: x[k] = x_free[k] + M[k] A w,
  where x_free is the response to the goal alone and column i of M the
  response of the discretised transformation system below to kernel i's
  forcing, so this is one linear least-squares problem of the same size as
  eq. (20)'s, and no derivative of the data is taken. Eq. (20) fits the
  forcing to the target of eq. (21) (``objective="forcing"``, kept as the
  paper's form), which needs the demonstration's second derivative: a
  Savitzky-Golay window (``sg_window_s``, 50 ms) wide enough to keep 0.02 mm
  of sensor noise out of it also flattens the acceleration of fast strokes,
  and the forcing residual is weighted alike at every frequency although the
  second-order system passes a forcing error at frequency w to the path
  divided by about w^2. Measured with 50 kernels on 2 s demonstrations
  with 0.02 mm noise (relative path RMSE, forcing objective -> path
  objective): eleven cursive loops 0.84 % -> 0.30 %, a cursive word
  0.38 % -> 0.14 %, a plain 19 cm reach 0.028 % -> 0.017 %. Several
  demonstrations are each time-normalised to t~ in [0, 1] and fitted together
  (their rows stacked), no k-means.
* **Integration.** The transformation system is linear and time-invariant in
  (x, v); it is discretised exactly for a forcing held over each step
  (zero-order hold, matrix exponential), the held value being the forcing at
  the step's midpoint (second order in dt; the reported acceleration at tick k
  uses that same held forcing, an O(dt) offset of the jerk times dt/2). The batch rollout runs the resulting
  second-order recursion with :func:`scipy.signal.lfilter`; the online
  :class:`DMPStepper` runs the same recursion one tick at a time without
  allocating. Both are stable at any dt and agree to rounding.
* **Sign of D v in eqs. (21)-(23).** Eq. (3) solved for the forcing gives
  A f = tau v_dot - K (g - x) + D v. The paper's eqs. (21) and (22) print
  - D v; eq. (23), the difference of (22) and (21), follows from them as
  printed and so carries - D (v^N - v). The slip is in (21)-(22) against
  eq. (3); :meth:`DMP.forcing_targets` and the reactive targets use + D v,
  hence + D (v^N - v) in eq. (23).
* The paper's eq. (33) typo ``T X' = V'`` is read as ``T X' = V``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from reflexd.skills.frames import TaskFrame, task_frame
from reflexd.skills.smoothing import smooth_derivatives
from reflexd.skills.zoh import DMPStepper, ZohFilter

__all__ = ["DMP", "Rollout"]


@dataclass(frozen=True)
class Rollout:
    """A rolled-out trajectory: ``t_s`` (T,), ``x`` (T, d) position, ``xd`` (T, d)
    velocity (units/s), ``xdd`` (T, d) acceleration (units/s^2)."""

    t_s: np.ndarray
    x: np.ndarray
    xd: np.ndarray
    xdd: np.ndarray


_SCALINGS = ("task", "elementwise", "absolute")
_OBJECTIVES = ("path", "forcing")


class DMP:
    """Discrete DMP with a task frame (module docstring).

    Args:
        n_basis: number of Gaussian kernels.
        K: spring constant of eq. (3) in normalised time; D defaults to 2 sqrt(K)
            (critically damped).
        gamma: canonical decay; s at the end of the demonstration is exp(-gamma).
        scaling: "task" (default for d in {2, 3}), "elementwise" (paper eq. 3),
            "absolute"; None picks "task" for d in {2, 3} else "absolute".
        overlap: value of a kernel at its neighbour's centre.
        ridge: ridge of the weight fit, relative to the mean diagonal of the Gram matrix.
        sg_window_s: Savitzky-Golay window for the derivatives of a demonstration, s
            (the eq. (21) targets of :meth:`forcing_targets`, so the fit with
            ``objective="forcing"``, and the reactive targets built on this DMP).
        objective: what the weight fit minimises: "path" (default), the
            squared error of the DMP's rollout against the demonstrated path;
            "forcing", eq. (20)'s squared error of the forcing against the
            eq. (21) target. Only fitting reads it: a rollout depends on the
            weights alone.
        tail: a rollout longer than the duration fades the forcing out over
            this fraction of tau after t = tau (then only the spring acts).

    Lifecycle: construct, :meth:`fit` (or :meth:`fit_many`), then :meth:`rollout`
    or :meth:`stepper`. Attributes set by fitting: ``weights`` (n_basis, d),
    ``duration_s``, ``dt_s``, ``start``, ``goal`` (d,) of the (first) demonstration.
    """

    def __init__(
        self,
        n_basis: int = 50,
        *,
        K: float = 156.25,
        D: float | None = None,
        gamma: float = 4.0,
        scaling: str | None = None,
        overlap: float = 0.5,
        ridge: float = 1e-9,
        sg_window_s: float = 0.05,
        tail: float = 0.05,
        objective: str = "path",
    ) -> None:
        if n_basis < 2:
            raise ValueError(f"n_basis must be >= 2, got {n_basis}")
        if scaling is not None and scaling not in _SCALINGS:
            raise ValueError(f"scaling must be one of {_SCALINGS} or None, got {scaling!r}")
        if objective not in _OBJECTIVES:
            raise ValueError(f"objective must be one of {_OBJECTIVES}, got {objective!r}")
        if not (0 < overlap < 1):
            raise ValueError(f"overlap must be in (0, 1), got {overlap}")
        self.n_basis = int(n_basis)
        self.K = float(K)
        self.D = float(2.0 * np.sqrt(K) if D is None else D)
        self.gamma = float(gamma)
        self.scaling = scaling
        self.overlap = float(overlap)
        self.ridge = float(ridge)
        self.sg_window_s = float(sg_window_s)
        self.tail = float(tail)
        self.objective = objective
        t_c = np.linspace(0.0, 1.0, self.n_basis)
        self.centres = np.exp(-self.gamma * t_c)
        spacing = np.abs(np.diff(self.centres))
        spacing = np.append(spacing, spacing[-1])
        self.widths = -np.log(self.overlap) / spacing**2
        self._neg_widths = -self.widths
        self.weights: np.ndarray | None = None
        self.duration_s = 0.0
        self.dt_s = 0.0
        self.start: np.ndarray | None = None
        self.goal: np.ndarray | None = None
        self._basis_cache: dict[tuple[int, float], np.ndarray] = {}

    # -- basis ----------------------------------------------------------------
    def phase(self, t_norm: np.ndarray) -> np.ndarray:
        """Canonical phase s at normalised times t~ (eq. 5 solved)."""
        return np.exp(-self.gamma * np.asarray(t_norm, dtype=float))

    def basis(self, s: np.ndarray) -> np.ndarray:
        """Psi(s): (T, n_basis) normalised kernels times s, eq. (4).

        The kernels are evaluated at s clipped to [c_min, c_max]: between
        neighbouring centres the nearest kernel is >= overlap**(1/4) of its peak,
        so the normaliser never underflows, and beyond the last centre the
        normalised basis is flat anyway (the factor s still goes to 0).
        Kernels are floored at exp(-37) (1e-16 of the nearest one) so subnormal
        numbers (100x slower arithmetic) stay out of exp and of the Gram matrix.
        """
        s = np.asarray(s, dtype=float)
        sc = np.clip(s, self.centres[-1], self.centres[0])[:, None]
        phi = sc - self.centres
        np.square(phi, out=phi)
        phi *= self._neg_widths
        np.maximum(phi, -37.0, out=phi)
        np.exp(phi, out=phi)
        norm = phi.sum(axis=1)
        np.divide(s, norm, out=norm)
        phi *= norm[:, None]
        return phi

    def _basis_grid(self, T: int, h: float, offset: float = 0.0) -> np.ndarray:
        key = (T, h, offset)
        B = self._basis_cache.get(key)
        if B is None:
            B = self.basis(self.phase((np.arange(T) + offset) * h))
            if len(self._basis_cache) > 16:
                self._basis_cache.clear()
            self._basis_cache[key] = B
        return B

    # -- scaling --------------------------------------------------------------
    def _policy(self, d: int) -> str:
        if self.scaling is not None:
            if self.scaling == "task" and d not in (2, 3):
                raise ValueError(f"scaling='task' needs d = 2 or 3, got d = {d}")
            return self.scaling
        return "task" if d in (2, 3) else "absolute"

    def frame(self, start: np.ndarray, goal: np.ndarray) -> TaskFrame:
        """The frame in which this DMP integrates a task start -> goal."""
        d = np.shape(start)[0]
        if self._policy(d) == "task":
            return task_frame(start, goal)
        return TaskFrame(np.asarray(start, dtype=float).copy(), np.eye(d),
                         float(np.linalg.norm(np.asarray(goal) - start)))

    def amplitude(self, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """A of eq. (3) for a task, (d,), in the integration frame."""
        start = np.asarray(start, dtype=float)
        goal = np.asarray(goal, dtype=float)
        d = start.shape[0]
        pol = self._policy(d)
        if pol == "elementwise":
            return goal - start
        A = np.ones(d)
        if pol == "task":
            L = float(np.linalg.norm(goal - start))
            A[0] = L if L > 1e-12 else 1.0
        return A

    # -- fitting --------------------------------------------------------------
    def forcing_targets(self, t_s: np.ndarray, x: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, float, TaskFrame]:
        """Eq. (21): A f_target on the demonstration's samples, in the task frame.

        The damping enters with +D v, as eq. (3) solved for f gives (the paper's
        eqs. (21) and (22) print -D v; module docstring). The fit uses these
        targets with ``objective="forcing"``; the path objective does not.

        Returns (t_norm (T,), Af_target (T, d), tau_s, frame). Af is the forcing
        *times* the amplitude; divide by ``amplitude()`` for f.
        """
        t_s, x = _check_demo(t_s, x)
        tau = float(t_s[-1] - t_s[0])
        dt = tau / (t_s.shape[0] - 1)
        fr = self.frame(x[0], x[-1])
        xt = fr.to_task(x)
        w = max(5, int(round(self.sg_window_s / dt)) | 1)
        xs, xd, xdd = smooth_derivatives(xt, dt, w)
        g = fr.to_task(x[-1])
        # eq. (3) solved for A f in normalised time: v = tau x_dot, tau v_dot = tau^2 x_ddot
        Af = tau**2 * xdd - self.K * (g - xs) + self.D * tau * xd
        t_norm = (t_s - t_s[0]) / tau
        return t_norm, Af, tau, fr

    def fit(self, t_s: np.ndarray, x: np.ndarray) -> DMP:
        """Fit to one demonstration: ``t_s`` (T,) strictly increasing, ``x`` (T, d).

        Returns self. Raises ValueError for bad shapes, non-finite or
        non-increasing times.
        """
        return self.fit_many([(t_s, x)])

    def fit_many(self, demos: Sequence[tuple[np.ndarray, np.ndarray]]) -> DMP:
        """Fit several demonstrations of one skill together (each normalised to
        its own duration; the DMP's nominal duration and start/goal are the
        first demonstration's). Each demonstration is ``(t_s (T,), x (T, d))``
        as for :meth:`fit`. Returns self; raises ValueError for an empty list,
        a bad demonstration or demonstrations of different d."""
        if not demos:
            raise ValueError("fit_many needs at least one demonstration")
        rows_B, rows_Y = [], []
        d = None
        for t_s, x in demos:
            t_s, x = _check_demo(t_s, x)
            if d is None:
                d = x.shape[1]
                self.duration_s = float(t_s[-1] - t_s[0])
                self.dt_s = self.duration_s / (t_s.shape[0] - 1)
                self.start = x[0].copy()
                self.goal = x[-1].copy()
            elif x.shape[1] != d:
                raise ValueError(f"all demonstrations must have the same d; got {x.shape[1]} and {d}")
            A = self.amplitude(x[0], x[-1])
            if np.any(np.abs(A) < 1e-12):
                # paper-literal scaling with g = x0 on an axis: the forcing cannot act there
                A = np.where(np.abs(A) < 1e-12, np.inf, A)
            if self.objective == "path":
                B, Y = self._path_rows(t_s, x)
            else:
                B, Y = self._forcing_rows(t_s, x)
            rows_B.append(B)
            rows_Y.append(Y / A)
        B = np.vstack(rows_B) if len(rows_B) > 1 else rows_B[0]
        Y = np.vstack(rows_Y) if len(rows_Y) > 1 else rows_Y[0]
        G = B.T @ B
        G[np.diag_indices_from(G)] += self.ridge * float(np.trace(G)) / G.shape[0]
        # G is symmetric positive definite (ridge > 0); numpy's solve has a
        # fraction of scipy's call overhead at this size. C order, as a loaded
        # skill file has it: the same array layout gives the same BLAS summation
        # order, so a saved and reloaded skill replays bit for bit.
        self.weights = np.ascontiguousarray(np.linalg.solve(G, B.T @ Y))
        return self

    def _path_rows(self, t_s: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Design matrix M (T, n_basis) and target (T, d) of the path objective.

        The default rollout of the demonstration's own task, on its own grid
        h = dt / tau, is x'[k] = r[k] g' + M[k] (A w) in the task frame: from
        rest at x' = 0 the discretisation of :meth:`forcing_table` is the linear
        filter ``zoh(h).bx / zoh(h).a`` from the input u to x', r is its
        response to the constant input K and column i of M its response to
        kernel i's held forcing. h is
        computed as :meth:`forcing_table` computes it, so the cached basis grid
        is the one the first rollout reuses. The target is (x' - r g') before
        division by A.
        """
        T = x.shape[0]
        tau = float(t_s[-1] - t_s[0])
        h = (tau / (T - 1)) / tau
        fr = self.frame(x[0], x[-1])
        zf = self.zoh(h)
        M = lfilter(zf.bx, zf.a, self._basis_grid(T, h, 0.5), axis=0)
        r = lfilter(zf.bx, zf.a, np.full(T, self.K))
        xt = fr.to_task(x)
        xt -= r[:, None] * fr.to_task(x[-1])
        return M, xt

    def _forcing_rows(self, t_s: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Design matrix Psi (T, n_basis) and target A f (T, d) of eq. (20)."""
        t_norm, Af, _tau, _fr = self.forcing_targets(t_s, x)
        h = float(t_norm[1])
        B = self._basis_grid(len(t_norm), h) if _uniform(t_norm) else self.basis(self.phase(t_norm))
        return B, Af

    # -- rollout --------------------------------------------------------------
    def _require_fit(self) -> None:
        if self.weights is None:
            raise RuntimeError("DMP is not fitted: call fit() first")

    def forcing(self, t_norm: np.ndarray) -> np.ndarray:
        """f(s(t~)) (T, d), unscaled by A."""
        self._require_fit()
        return self.basis(self.phase(t_norm)) @ self.weights

    def _plan(self, start, goal, duration_s, dt_s):
        self._require_fit()
        assert self.start is not None and self.goal is not None
        start = self.start if start is None else np.asarray(start, dtype=float)
        goal = self.goal if goal is None else np.asarray(goal, dtype=float)
        d = self.weights.shape[1]
        if start.shape != (d,) or goal.shape != (d,):
            raise ValueError(f"start and goal must have shape ({d},), got {start.shape}, {goal.shape}")
        if not (np.all(np.isfinite(start)) and np.all(np.isfinite(goal))):
            raise ValueError("start and goal must be finite")
        tau = self.duration_s if duration_s is None else float(duration_s)
        dt = self.dt_s if dt_s is None else float(dt_s)
        if not (tau > 0 and np.isfinite(tau)):
            raise ValueError(f"duration_s must be > 0, got {duration_s}")
        if not (dt > 0 and np.isfinite(dt)):
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        return start, goal, tau, dt

    def forcing_table(self, start=None, goal=None, duration_s=None, dt_s=None,
                      n_steps: int | None = None) -> tuple[np.ndarray, TaskFrame, float, float]:
        """Input u[k] = K g' + A f(s(t~_k + h/2)) of the discretised system, in the task frame.

        Returns (u (T, d), frame, tau_s, dt_s); T = round(tau/dt) + 1 unless given.
        """
        start, goal, tau, dt = self._plan(start, goal, duration_s, dt_s)
        fr = self.frame(start, goal)
        g_t = fr.to_task(goal)
        A = self.amplitude(start, goal)
        T = int(round(tau / dt)) + 1 if n_steps is None else int(n_steps)
        h = dt / tau
        # forcing held over step k is f at the step's midpoint: second-order
        # accurate (reproduction RMSE 0.0002 mm instead of 0.07 mm at 1 kHz)
        u = self._basis_grid(T, h, 0.5) @ self.weights
        n_main = int(np.floor(1.0 / h - 0.5)) + 1
        if T > n_main:
            # Past the demonstrated duration the forcing fades out over
            # ``tail`` of tau (C2): the weights of the last kernels encode how
            # the demonstration ended, and extrapolating them (f ~ s w) would
            # push the reference off the goal while it settles.
            t_tail = (np.arange(n_main, T) + 0.5) * h
            v = np.clip((1.0 + self.tail - t_tail) / self.tail, 0.0, 1.0)
            u[n_main:] *= (v * v * v * (v * (6.0 * v - 15.0) + 10.0))[:, None]
        u *= A
        u += self.K * g_t
        return u, fr, tau, dt

    def rollout(self, start=None, goal=None, duration_s=None, dt_s=None,
                extra_forcing: np.ndarray | None = None, n_steps: int | None = None) -> Rollout:
        """Integrate the DMP for a (new) start, goal and duration, eq. (33).

        Args:
            start, goal: (d,) in the world frame; default: the demonstration's.
            duration_s: tau; default the demonstration's duration.
            dt_s: sample period; default the demonstration's.
            extra_forcing: optional (T, d) additional forcing in the task frame
                (normalised-time units), e.g. a reactive skill.
            n_steps: number of samples T; default round(duration/dt) + 1. More
                samples run on past the duration (s -> 0) while the system settles.
        Returns a :class:`Rollout` with T samples from t = 0 (by default to
        t = duration), starting at rest at ``start``.
        """
        u, fr, tau, dt = self.forcing_table(start, goal, duration_s, dt_s, n_steps)
        if extra_forcing is not None:
            if extra_forcing.shape != u.shape:
                raise ValueError(f"extra_forcing must have shape {u.shape}, got {extra_forcing.shape}")
            u = u + extra_forcing
        return self._integrate(u, fr, tau, dt)

    def _integrate(self, u: np.ndarray, fr: TaskFrame, tau: float, dt: float) -> Rollout:
        zf = self.zoh(dt / tau)
        d = u.shape[1]
        x, v = zf.run(u, np.zeros(d), np.zeros(d))
        acc = u - self.K * x - self.D * v
        t = np.arange(u.shape[0]) * dt
        R = fr.R
        return Rollout(t, x @ R.T + fr.origin, (v @ R.T) / tau, (acc @ R.T) / tau**2)

    def zoh(self, h: float) -> ZohFilter:
        """Cached exact discretisation of the transformation system at step h."""
        cache = self.__dict__.setdefault("_zoh_cache", {})
        zf = cache.get(h)
        if zf is None:
            zf = ZohFilter(self.K, self.D, h)
            cache[h] = zf
        return zf

    def stepper(self, start=None, goal=None, duration_s=None, dt_s=None,
                extra_forcing: np.ndarray | None = None,
                n_steps: int | None = None) -> DMPStepper:
        """An online integrator of the same rollout (see :class:`DMPStepper`)."""
        u, fr, tau, dt = self.forcing_table(start, goal, duration_s, dt_s, n_steps)
        if extra_forcing is not None:
            if extra_forcing.shape != u.shape:
                raise ValueError(f"extra_forcing must have shape {u.shape}, got {extra_forcing.shape}")
            u = u + extra_forcing
        goal_t = fr.to_task(self.goal if goal is None else np.asarray(goal, dtype=float))
        return DMPStepper(self.zoh(dt / tau), u, self.K * goal_t, fr, tau, dt)


def _uniform(t_norm: np.ndarray) -> bool:
    d = np.diff(t_norm)
    return bool(np.all(np.abs(d - d[0]) <= 1e-9 * max(abs(d[0]), 1e-300)))


def _check_demo(t_s, x) -> tuple[np.ndarray, np.ndarray]:
    t_s = np.asarray(t_s, dtype=float)
    x = np.asarray(x, dtype=float)
    if t_s.ndim != 1:
        raise ValueError(f"t_s must have shape (T,), got {t_s.shape}")
    if x.ndim != 2 or x.shape[0] != t_s.shape[0]:
        raise ValueError(f"x must have shape (T, d) with T = {t_s.shape[0]}, got {x.shape}")
    if t_s.shape[0] < 5:
        raise ValueError(f"a demonstration needs at least 5 samples, got {t_s.shape[0]}")
    if not (np.isfinite(t_s).all() and np.isfinite(x).all()):
        raise ValueError("demonstration contains NaN or inf")
    dt = np.diff(t_s)
    lo, hi = dt.min(), dt.max()
    if lo <= 0:
        raise ValueError("t_s must be strictly increasing")
    if hi - lo > 1e-6 * hi:
        raise ValueError("t_s must be evenly sampled (resample the demonstration first)")
    return t_s, x
