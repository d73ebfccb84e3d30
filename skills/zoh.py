"""The DMP transformation system discretised exactly (zero-order hold), and the
online stepper that runs it one control tick at a time.

Re-planning a running stepper. The stepper's reference is open loop: its state
at any later tick follows from its state now and its forcing table alone. So a
planner on another thread can take :meth:`DMPStepper.state` now, build a new
table for the rows from a later tick k_s (:meth:`DMPStepper.splice`, which
allocates), roll the result out from that state (:meth:`DMPStepper.predict`,
equal to what the stepper will produce up to rounding: the batch recursion
sums in another order) and check it; the loop then swaps the rows in at
exactly k_s (:meth:`DMPStepper.replace_forcing`: attribute assignments, no
allocation). The state (x, v) is never touched, so position and velocity are
continuous across k_s by construction; the acceleration changes by the
forcing's change at k_s over tau^2.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm
from scipy.signal import lfilter

from reflexd.skills import kernels
from reflexd.skills.frames import TaskFrame

__all__ = ["ZohFilter", "DMPStepper", "StepperState", "ForcingSplice"]


class ZohFilter:
    """Exact zero-order-hold discretisation of x'' = -K x - D x' + u at step h.

    State z = (x, v); z[k+1] = Phi z[k] + Gam u[k]. Used by the batch rollout
    (via lfilter) and the online stepper, and by :mod:`reactive` to turn a
    forcing into the path deviation it causes.
    """

    def __init__(self, K: float, D: float, h: float) -> None:
        if not (K > 0 and D >= 0 and h > 0):
            raise ValueError(f"need K > 0, D >= 0, h > 0; got K={K}, D={D}, h={h}")
        A = np.array([[0.0, 1.0], [-K, -D]])
        M = np.zeros((3, 3))
        M[:2, :2] = A * h
        M[1, 2] = h
        E = expm(M)
        self.Phi = E[:2, :2]
        self.Gam = E[:2, 2]
        self.K, self.D, self.h = float(K), float(D), float(h)
        p11, p12, p21, p22 = self.Phi.ravel()
        g1, g2 = self.Gam
        self.a = np.array([1.0, -(p11 + p22), p11 * p22 - p12 * p21])
        self.bx = np.array([0.0, g1, p12 * g2 - p22 * g1])
        self.bv = np.array([0.0, g2, p21 * g1 - p11 * g2])

    def run(self, u: np.ndarray, x0: np.ndarray, v0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States x[k], v[k] for k = 0..T-1 given u (T, d) and the initial state (d,)."""
        T = u.shape[0]
        p11, p12, p21, p22 = self.Phi.ravel()
        x1 = p11 * x0 + p12 * v0 + self.Gam[0] * u[0]
        v1 = p21 * x0 + p22 * v0 + self.Gam[1] * u[0]
        # x[k] = -a1 x[k-1] - a2 x[k-2] + bx1 u[k-1] + bx2 u[k-2] for k >= 2;
        # the first two samples enter as an initial impulse.
        wx = np.zeros_like(u)
        wv = np.zeros_like(u)
        if T > 2:
            wx[2:] = self.bx[1] * u[1:-1] + self.bx[2] * u[:-2]
            wv[2:] = self.bv[1] * u[1:-1] + self.bv[2] * u[:-2]
        a1 = self.a[1]
        wx[0] = x0
        wv[0] = v0
        if T > 1:
            wx[1] = x1 + a1 * x0
            wv[1] = v1 + a1 * v0
        x = lfilter([1.0], self.a, wx, axis=0)
        v = lfilter([1.0], self.a, wv, axis=0)
        return x, v


@dataclass(frozen=True)
class StepperState:
    """A :class:`DMPStepper`'s state before its tick ``k``: task-frame position ``x``
    and normalised velocity ``v``, (d,) each (copies)."""

    k: int
    x: np.ndarray
    v: np.ndarray


@dataclass(frozen=True, eq=False)
class ForcingSplice:
    """A stepper's forcing table with the rows from ``from_tick`` on replaced
    (:meth:`DMPStepper.splice`): ``table`` (n_steps + 1, d) with the hold row last,
    and the same rows as lists of floats for the unrolled step. ``retired`` receives
    the table and rows that :meth:`DMPStepper.replace_forcing` replaces."""

    from_tick: int
    n_steps: int
    table: np.ndarray
    rows: list
    retired: list = field(default_factory=lambda: [None, None])


class DMPStepper:
    """One DMP step per control tick, no allocation per step.

    Built by :meth:`reflexd.skills.dmp.DMP.stepper` from the discretised system
    ``zf`` (step dt/tau) and the forcing table ``u`` (T, d) in the task frame.
    ``step()`` returns a (3, d) view whose rows are
    position, velocity (units/s) and acceleration (units/s^2) in the world frame
    at the current tick, then advances one tick. Past the end of the forcing
    table the forcing is zero (s ~ 0) and the system settles on the goal. The
    returned array is overwritten by the next call: copy it to keep it.
    ``reset()`` returns to the start (with the table it has then).

    :meth:`state`, :meth:`splice`, :meth:`predict` and :meth:`replace_forcing`
    re-plan the rest of a running reference (module docstring).

    For d = 1 and d = 3 (the stiffness and the tool path) the step is unrolled
    on Python floats (numpy's per-call cost is most of a step on so few
    numbers), or runs the same expressions compiled when the kernels are built
    (:mod:`reflexd.skills.kernels`; the same bits, and x', v then live in one
    float array); other d take the matrix products. The unrolled sums run in row
    order, so the last bit may differ from a BLAS product's.
    """

    def __init__(self, zf: ZohFilter, u: np.ndarray, u_hold: np.ndarray, fr: TaskFrame,
                 tau: float, dt: float) -> None:
        d = u.shape[1]
        self.d = d
        self.dt_s = dt
        self.tau_s = tau
        self.n_steps = u.shape[0]
        # after the table the forcing is zero (s ~ 0): hold u = K g'
        self._u = np.vstack([u, u_hold[None, :]])
        # S = [x'; v; u] (3, d): task-frame state and the input of this tick
        self._S = np.zeros((3, d))
        self._Sx_v = self._S[0:2]
        self._Su = self._S[2]
        self._zf = zf
        self.frame = fr
        self._PG = np.column_stack([zf.Phi, zf.Gam])  # (2, 3): z+ = [Phi | Gam] [z; u]
        self._P = np.array([
            [1.0, 0.0, 0.0],
            [0.0, 1.0 / tau, 0.0],
            [-zf.K / tau**2, -zf.D / tau**2, 1.0 / tau**2],
        ])
        self._RT = np.ascontiguousarray(fr.R.T)
        self._origin = fr.origin.copy()
        self._z = np.zeros((2, d))
        self._tmp = np.zeros((3, d))
        self._out = np.zeros((3, d))
        self._out_pos = self._out[0]
        self.k = 0
        # the unrolled path (d = 1, 3): the same numbers as Python floats, the
        # state x', v as a list of d floats each
        self._unrolled = d in (1, 3)
        if self._unrolled:
            self._u_rows = self._u.tolist()
            self._pg = self._PG.tolist()
            self._p2 = self._P[2].tolist()
            self._p11 = float(self._P[1, 1])
            self._rt = self._RT.tolist()
            self._org = self._origin.tolist()
            self._x = [0.0] * d
            self._v = [0.0] * d
        ck = kernels.compiled() if self._unrolled else None
        self._ck_step = ck.dmp_step if ck is not None else None
        if ck is not None:
            # the layout of skills/ckernels.c: d, p11, P's last row, [Phi | Gam], R^T, origin, x', v
            ctx = np.zeros(ck.DMP_SIZE)
            ctx[0], ctx[1], ctx[2:5] = d, self._p11, self._p2
            ctx[5:11] = self._PG.ravel()
            rt = np.zeros((3, 3))
            rt[:d, :d] = self._RT
            ctx[11:20] = rt.ravel()
            ctx[20:20 + d] = self._origin
            self._ctx = ctx
            self._ctx_x, self._ctx_v = ctx[23:23 + d], ctx[26:26 + d]

    @property
    def kernel(self) -> str:
        """``"c"`` when the step runs compiled, ``"python"`` otherwise."""
        return "c" if self._ck_step is not None else "python"

    def reset(self) -> None:
        """Back to the start, at rest."""
        self._S[0:2] = 0.0
        if self._unrolled:
            self._x = [0.0] * self.d
            self._v = [0.0] * self.d
        if self._ck_step is not None:
            self._ctx[23:29] = 0.0
        self.k = 0

    def step(self) -> np.ndarray:
        """Reference at the current tick (3, d) and advance one tick."""
        k = self.k if self.k < self.n_steps else self.n_steps
        ck = self._ck_step
        if ck is not None:
            ck(self._ctx, self._u, k, self._out)
            self.k += 1
            return self._out
        if self._unrolled:
            if self.d == 3:
                self._step3(self._u_rows[k])
            else:
                self._step1(self._u_rows[k][0])
            self.k += 1
            return self._out
        np.copyto(self._Su, self._u[k])
        np.dot(self._P, self._S, out=self._tmp)
        np.dot(self._tmp, self._RT, out=self._out)
        self._out_pos += self._origin
        np.dot(self._PG, self._S, out=self._z)
        np.copyto(self._Sx_v, self._z)
        self.k += 1
        return self._out

    def _step3(self, u: list[float]) -> None:
        """d = 3: out = P S R^T (+ origin on the position row), S's x', v <- [Phi | Gam] S.

        P = [[1, 0, 0], [0, 1/tau, 0], p2]: its first two rows give x' and
        (1/tau) v (the zero terms of their sums add nothing), so only its last
        row is multiplied out."""
        x0, x1, x2 = self._x
        v0, v1, v2 = self._v
        u0, u1, u2 = u
        a, b, c = self._p2
        p11 = self._p11
        # task frame: position, velocity, acceleration per axis
        w0, w1, w2 = v0 * p11, v1 * p11, v2 * p11
        y0 = a * x0 + b * v0 + c * u0
        y1 = a * x1 + b * v1 + c * u1
        y2 = a * x2 + b * v2 + c * u2
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._rt
        o0, o1, o2 = self._org
        o = self._out
        o[0, 0] = (x0 * r00 + x1 * r10 + x2 * r20) + o0
        o[0, 1] = (x0 * r01 + x1 * r11 + x2 * r21) + o1
        o[0, 2] = (x0 * r02 + x1 * r12 + x2 * r22) + o2
        o[1, 0] = w0 * r00 + w1 * r10 + w2 * r20
        o[1, 1] = w0 * r01 + w1 * r11 + w2 * r21
        o[1, 2] = w0 * r02 + w1 * r12 + w2 * r22
        o[2, 0] = y0 * r00 + y1 * r10 + y2 * r20
        o[2, 1] = y0 * r01 + y1 * r11 + y2 * r21
        o[2, 2] = y0 * r02 + y1 * r12 + y2 * r22
        (f00, f01, f02), (f10, f11, f12) = self._pg
        self._x = [f00 * x0 + f01 * v0 + f02 * u0, f00 * x1 + f01 * v1 + f02 * u1,
                   f00 * x2 + f01 * v2 + f02 * u2]
        self._v = [f10 * x0 + f11 * v0 + f12 * u0, f10 * x1 + f11 * v1 + f12 * u1,
                   f10 * x2 + f11 * v2 + f12 * u2]

    def _step1(self, u: float) -> None:
        """d = 1: the same with a 1 x 1 frame."""
        x = self._x[0]
        v = self._v[0]
        a, b, c = self._p2
        r = self._rt[0][0]
        o = self._out
        o[0, 0] = x * r + self._org[0]
        o[1, 0] = (v * self._p11) * r
        o[2, 0] = (a * x + b * v + c * u) * r
        (f00, f01, f02), (f10, f11, f12) = self._pg
        self._x[0] = f00 * x + f01 * v + f02 * u
        self._v[0] = f10 * x + f11 * v + f12 * u

    # -- re-planning (module docstring) ----------------------------------------
    def state(self) -> StepperState:
        """The state before the next tick (copies)."""
        if self._ck_step is not None:
            return StepperState(self.k, self._ctx_x.copy(), self._ctx_v.copy())
        if self._unrolled:
            return StepperState(self.k, np.array(self._x), np.array(self._v))
        return StepperState(self.k, self._S[0].copy(), self._S[1].copy())

    @property
    def forcing(self) -> np.ndarray:
        """The forcing table (n_steps + 1, d), task frame, the hold row last (read only)."""
        view = self._u.view()
        view.flags.writeable = False
        return view

    def splice(self, from_tick: int, rows: np.ndarray) -> ForcingSplice:
        """This table with its rows from ``from_tick`` on replaced by ``rows`` (n, d):
        the new table has ``from_tick + n`` steps, then the hold row. Rows before
        ``from_tick`` are this table's (past its end, its hold row). Nothing changes
        until :meth:`replace_forcing`. Allocates: call it off the control loop."""
        rows = np.asarray(rows, dtype=float)
        k = int(from_tick)
        if k < 0 or rows.ndim != 2 or rows.shape[1] != self.d or not np.all(np.isfinite(rows)):
            raise ValueError(f"splice: need from_tick >= 0 and finite rows (n, {self.d}), got "
                             f"from_tick {from_tick!r}, rows of shape {rows.shape}")
        head = self._u[np.minimum(np.arange(k), self.n_steps)]
        table = np.vstack([head, rows, self._u[self.n_steps][None, :]])
        return ForcingSplice(k, k + rows.shape[0], table, table.tolist())

    def replace_forcing(self, splice: ForcingSplice) -> None:
        """Use ``splice``'s table from now on. Only at its ``from_tick``: the rows
        already used stay what they were. No allocation, and no deallocation: the
        replaced table and rows go to ``splice.retired`` (freeing thousands of row
        lists takes 0.1-0.3 ms, which belongs where the caller drops the splice, off
        the control loop).

        Raises:
            ValueError: the stepper is not at ``splice.from_tick``, or the table's width differs.
        """
        if self.k != splice.from_tick or splice.table.shape[1] != self.d:
            raise ValueError(f"replace_forcing: the splice starts at tick {splice.from_tick} with width "
                             f"{splice.table.shape[1]}; the stepper is at tick {self.k} with width {self.d}")
        retired = splice.retired
        retired[0] = self._u
        retired[1] = getattr(self, "_u_rows", None)
        self._u = splice.table if self._ck_step is None else np.ascontiguousarray(splice.table, dtype=float)
        self._u_rows = splice.rows
        self.n_steps = splice.n_steps

    def predict(self, state: StepperState, splice: ForcingSplice | None = None,
                extra_ticks: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What this stepper returns from ``state`` on, with its table or ``splice``'s:
        position, velocity and acceleration (n, d) each, world frame, for the ticks
        ``state.k`` to the table's end plus ``extra_ticks`` on the hold row (by the
        batch recursion: equal to the steps up to rounding)."""
        table = self._u if splice is None else splice.table
        n_steps = self.n_steps if splice is None else splice.n_steps
        k0 = int(state.k)
        idx = np.minimum(np.arange(k0, max(n_steps, k0) + 1 + int(extra_ticks)), n_steps)
        u = table[idx]
        zf, tau = self._zf, self.tau_s
        x, v = zf.run(u, state.x, state.v)
        acc = u - zf.K * x - zf.D * v
        R, o = self._RT, self._origin
        return x @ R + o, (v @ R) / tau, (acc @ R) / tau**2

    @property
    def done(self) -> bool:
        """True once the forcing table is exhausted (t >= duration)."""
        return self.k >= self.n_steps
