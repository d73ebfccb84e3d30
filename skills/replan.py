"""Re-planning a running reference for an obstacle that appears during the motion.

A task's reference is the ordinary DMP's forcing plus the blended reactions'
(:func:`~reflexd.skills.generalize.generalize`), run tick by tick by two
:class:`~reflexd.skills.zoh.DMPStepper` (position and stiffness). It is open
loop and deterministic, so the rest of it can be re-planned from the steppers'
state at any tick and swapped in at a later tick k_s without a jump
(:mod:`reflexd.skills.zoh`). :func:`replan` computes that swap:

1. *In reach?* The reference as it stands is rolled out from the steppers'
   state now (tick k_r) to its end. If it keeps the skill's reaction reach
   (:func:`~reflexd.skills.generalize.reaction_reach`, what the demonstrator
   kept when reacting) from the new obstacle's box, nothing changes
   (``"out_of_reach"``): an obstacle beside the path, or behind the tool.
2. *The reaction.* The task is generalised again with the obstacle, the same
   start, goal and duration (so the ordinary forcing is the same table and
   only the reaction's forcing is added), ``react_from_s`` = k_s dt (the
   reaction may not start before the swap; a reaction whose lead does not fit
   is compressed in time, down to half its demonstrated duration, as for an
   obstacle near the start) and ``clamp_distance`` (an obstacle beyond the
   demonstrated distances, e.g. near the goal of a task well under way, is
   blended as the nearest demonstrated level: the rules' behaviour beyond
   their range). A reaction the current reference already carries (the
   task's own obstacle, or one announced before) is kept: the new reaction's
   forcing is added to it, and the result is judged against every box.
3. *The new rows.* From k_s on, the position table is the ordinary forcing
   plus every reaction's forcing, over the longer of the two plans; the
   stiffness table likewise (the *target*: the reference as if it had been
   planned with the new obstacle from the start). The rows before k_s stay, so
   the reaction's part before k_s (at most 1 mm of path deviation, else the
   generaliser refuses with :class:`~reflexd.skills.generalize.ReactionTooLate`)
   is missing from the state at k_s. Two terms make up for it: the rows pass
   from the old to the target's over ``blend_s`` (20 ms, a quintic smoothstep
   in the forcing), so the acceleration does not jump at k_s (a bare swap
   jumps by the forcing's change over tau^2, about 1 m/s^2 for a reaction whose
   lead is cut); and a catch-up forcing over ``catch_up_s`` (100 ms), the
   least-energy input under a sin^2 window (zero at both ends) that brings the
   discretised system's state (x, v) exactly to the target's, so from
   k_s + 100 ms on the reference *is* the target (up to rounding) and keeps
   the clearance the generaliser's guard gave it. The catch-up's own
   acceleration stays within about 1.6 times the reaction's peak (the two
   scenarios of ``benchmarks/replan.py``, two skills).
4. *The check.* The spliced reference is rolled out from the state at k_r
   (:meth:`~reflexd.skills.zoh.DMPStepper.predict`: what the loop will
   produce, up to rounding) and must keep ``clearance_m`` (5 mm) from every
   box from k_r on; a path that comes closer before k_s is too late, one that
   comes closer after k_s cannot clear it. The caller (the daemon) adds its
   own checks on the same prediction (workspace, joint speeds).

Refusals raise :class:`ReplanRefused` with a ``kind``: ``"too_late"``,
``"no_clearance"`` or ``"refused"`` (the generaliser's reason).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from reflexd.skills.generalize import (
    GeneralizationError,
    Generalized,
    ReactionTooLate,
    box_clearance,
    generalize,
    obstacle_box,
    reaction_reach,
)
from reflexd.skills.skill import Skill
from reflexd.skills.zoh import DMPStepper, ForcingSplice, StepperState, ZohFilter

__all__ = ["BLEND_S", "CATCH_UP_S", "CLEARANCE_M", "PlannedTask", "Replan", "ReplanRefused", "replan"]

#: The least distance a re-planned reference keeps from every obstacle's box, m.
CLEARANCE_M = 0.005
#: The forcing passes from the old rows to the new ones by a quintic smoothstep over
#: this long after the swap, s, so that the acceleration does not jump either.
BLEND_S = 0.02
#: The state reaches the generalised reference's this long after the swap, s.
CATCH_UP_S = 0.1


class ReplanRefused(ValueError):
    """No safe re-plan: ``kind`` is ``"too_late"`` (the reaction would have had to
    start before the swap, or the path meets the box before it), ``"no_clearance"``
    (the reaction does not keep the clearance) or ``"refused"`` (the generaliser
    refused the task with this obstacle); the message says why."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True, eq=False)
class PlannedTask:
    """What a running reference was planned from: the task (board frame, m), its
    duration and period, the reactions' forcing it carries on top of the ordinary
    forcing (task frame, (T, 3) and (T, 1)) and the obstacles they react to."""

    start: np.ndarray
    goal: np.ndarray
    duration_s: float
    dt_s: float
    strategy: float | None
    extra_forcing: np.ndarray
    extra_forcing_stiffness: np.ndarray
    obstacles: tuple[tuple[float, float, float], ...] = ()

    @classmethod
    def from_generalized(cls, g: Generalized, obstacle_m, strategy: float | None) -> PlannedTask:
        """The plan of a task generalised with ``obstacle_m`` (None: none)."""
        obstacles = () if obstacle_m is None else (tuple(float(v) for v in obstacle_m),)
        return cls(g.start.copy(), g.goal.copy(), float(g.duration_s), float(g.dt_s), strategy,
                   g.extra_forcing, g.extra_forcing_stiffness, obstacles)


@dataclass(frozen=True, eq=False)
class Replan:
    """A re-plan (module docstring).

    Attributes:
        outcome: ``"react"`` (new rows from ``k_swap``) or ``"out_of_reach"`` (no change).
        k_request: the steppers' tick of the state it was planned from.
        k_swap: the tick the new rows start at (``replace_forcing`` there).
        position, stiffness: the splices for the two steppers (None when out of reach).
        x, xd, xdd: (n, 3) the predicted reference from ``k_request`` on (the current
            one when out of reach), board frame.
        stiffness_x: (n,) the predicted stiffness factor.
        clearance_m: the least distance of ``x`` to the new obstacle's box, m.
        clearance_all_m: the least distance to any box the task knows, m.
        n_ticks: the new reference's length, ticks.
        task: the plan the new reference is made from (for the next obstacle).
        generalized: the generaliser's result (None when out of reach).
        notes: what to know (the generaliser's notes, the reach, the dropped lead).
    """

    outcome: str
    k_request: int
    k_swap: int
    position: ForcingSplice | None
    stiffness: ForcingSplice | None
    x: np.ndarray
    xd: np.ndarray
    xdd: np.ndarray
    stiffness_x: np.ndarray
    clearance_m: float
    clearance_all_m: float
    n_ticks: int
    task: PlannedTask
    generalized: Generalized | None = None
    notes: list[str] = field(default_factory=list)


def _pad(a: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((n, a.shape[1]))
    m = min(n, a.shape[0])
    out[:m] = a[:m]
    return out


def _ramp(n: int, n_blend: float) -> np.ndarray:
    """(n, 1) weights rising from near 0 to 1 over ``n_blend`` ticks (quintic smoothstep)."""
    v = np.clip((np.arange(n) + 1.0) / max(n_blend, 1.0), 0.0, 1.0)
    return (v * v * v * (v * (6.0 * v - 15.0) + 10.0))[:, None]


def _rows(stepper: DMPStepper, zf: ZohFilter, at: StepperState, k_swap: int, u: np.ndarray,
          ramp: np.ndarray, m: int) -> np.ndarray:
    """The new rows from ``k_swap`` on (module docstring, step 3): the stepper's own
    rows moved to ``u``'s by ``ramp``, plus the catch-up forcing over ``m`` ticks that
    brings the state at ``k_swap + m`` to the one ``u`` reaches from the start, so the
    reference from there on is ``u``'s exactly (up to rounding)."""
    table = stepper.forcing
    idx = np.minimum(np.arange(at.k, u.shape[0]), stepper.n_steps)
    old = table[idx]
    j = k_swap - at.k
    rows = old[j:] + ramp * (u[k_swap:] - old[j:])
    x_now, v_now = zf.run(old[: j + 1], at.x, at.v)
    x_to, v_to = zf.run(u[: k_swap + 1], np.zeros(u.shape[1]), np.zeros(u.shape[1]))
    e0 = np.vstack([x_now[j] - x_to[k_swap], v_now[j] - v_to[k_swap]])  # (2, d)
    if m < 2:
        return rows
    # e[k+1] = Phi e[k] + Gam (d[k] + c[k]), d = rows - u: choose the c of least
    # weighted energy (a sin^2 bump, so c starts and ends at 0) with e[m] = 0
    cols = np.empty((m, 2))
    g = zf.Gam.copy()
    for i in range(m - 1, -1, -1):
        cols[i] = g
        g = zf.Phi @ g
    phi_m = np.linalg.matrix_power(zf.Phi, m)
    need = -(phi_m @ e0) - cols.T @ (rows[:m] - u[k_swap:k_swap + m])
    w = np.sin(np.pi * (np.arange(m) + 0.5) / m) ** 2
    wc = cols * w[:, None]
    rows[:m] += wc @ np.linalg.solve(cols.T @ wc, need)
    return rows


def _least(x: np.ndarray, boxes: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Per sample, the least distance to any of the boxes (inf without boxes)."""
    c = np.full(x.shape[0], np.inf)
    for lo, hi in boxes:
        np.minimum(c, box_clearance(x, lo, hi), out=c)
    return c


def replan(skill: Skill, task: PlannedTask, position: DMPStepper, stiffness: DMPStepper,
           at: tuple[StepperState, StepperState], k_swap: int, obstacle_m, strategy: float, *,
           workspace_m: tuple | None = None, clearance_m: float = CLEARANCE_M,
           blend_s: float = BLEND_S, catch_up_s: float = CATCH_UP_S) -> Replan:
    """Re-plan the rest of a running reference for a new obstacle (module docstring).

    Args:
        skill: the skill the task was generalised from.
        task: what the running reference was planned from.
        position, stiffness: its steppers (only read: their tables and frames).
        at: their states at the same tick k_r (:meth:`DMPStepper.state`).
        k_swap: the tick the new rows start at, >= k_r.
        obstacle_m: (x, y, height) of the new obstacle, board frame, m.
        strategy: the direction to pass it (the skill's scale).
        workspace_m: the workspace a reacting path must stay in (generalize's).
        clearance_m: the least distance to every box, m.
        blend_s: the forcing passes from the old rows to the new over this long (s).
        catch_up_s: the state reaches the generalised reference's this long after k_s (s).

    Raises:
        ReplanRefused: too late, no clearance, or the generaliser refused.
        ValueError: inconsistent arguments (k_swap before k_r, states of two ticks).
    """
    sp, ss = at
    if sp.k != ss.k or k_swap < sp.k:
        raise ValueError(f"replan: states at ticks {sp.k} and {ss.k}, swap at {k_swap}: need one "
                         "tick and a swap no earlier")
    obs = np.asarray(obstacle_m, dtype=float)
    box = obstacle_box(skill, obs)
    boxes = [obstacle_box(skill, o) for o in task.obstacles] + [box]
    x, xd, xdd = position.predict(sp)
    c_now = float(box_clearance(x, *box).min())
    reach = reaction_reach(skill)
    if c_now >= reach:
        kx = stiffness.predict(ss)[0][:, 0]
        return Replan("out_of_reach", sp.k, k_swap, None, None, x, xd, xdd, kx, c_now,
                      float(_least(x, boxes).min()), position.n_steps, task, None,
                      [f"the reference keeps {c_now * 1e3:.1f} mm from the obstacle's box "
                       f"(>= {reach * 1e3:.1f} mm, the reaction's reach): no change"])
    try:
        g = generalize(skill, task.start, task.goal, obs, strategy, duration_s=task.duration_s,
                       dt_s=task.dt_s, react_from_s=k_swap * task.dt_s, clamp_distance=True,
                       workspace_m=workspace_m)
    except ReactionTooLate as e:  # a re-plan has no extrapolate: the remedy without it
        raise ReplanRefused("too_late", e.describe()) from None
    except GeneralizationError as e:
        raise ReplanRefused("refused", e.describe()) from None
    n = max(position.n_steps, task.extra_forcing.shape[0], g.t_s.shape[0], k_swap + 1)
    extra = _pad(task.extra_forcing, n) + _pad(g.extra_forcing, n)
    extra_k = _pad(task.extra_forcing_stiffness, n) + _pad(g.extra_forcing_stiffness, n)
    dmp, st = skill.ordinary, skill.stiffness
    u = dmp.forcing_table(task.start, task.goal, task.duration_s, task.dt_s, n_steps=n)[0] + extra
    uk = st.forcing_table(st.start, st.goal, task.duration_s, task.dt_s, n_steps=n)[0] + extra_k
    ramp = _ramp(n - k_swap, blend_s / task.dt_s)
    m = min(n - k_swap, max(int(round(catch_up_s / task.dt_s)), int(round(blend_s / task.dt_s)) + 1))
    h = task.dt_s / task.duration_s
    sp_pos = position.splice(k_swap, _rows(position, dmp.zoh(h), sp, k_swap, u, ramp, m))
    sp_k = stiffness.splice(k_swap, _rows(stiffness, st.zoh(h), ss, k_swap, uk, ramp, m))
    x, xd, xdd = position.predict(sp, sp_pos)
    kx = stiffness.predict(ss, sp_k)[0][:, 0]
    c_all = _least(x, boxes)
    i = int(np.argmin(c_all))
    if c_all[i] < clearance_m:
        kind = "too_late" if sp.k + i < k_swap else "no_clearance"
        when = "before the swap" if kind == "too_late" else "after the swap"
        raise ReplanRefused(kind, f"the re-planned reference comes {c_all[i] * 1e3:.1f} mm from an "
                                  f"obstacle's box at tick {sp.k + i} ({when} at tick {k_swap}; "
                                  f"it must keep {clearance_m * 1e3:.1f} mm)")
    nxt = PlannedTask(task.start, task.goal, task.duration_s, task.dt_s, task.strategy, extra, extra_k,
                      (*task.obstacles, tuple(float(v) for v in obs)))
    return Replan("react", sp.k, k_swap, sp_pos, sp_k, x, xd, xdd, kx,
                  float(box_clearance(x, *box).min()), float(c_all[i]), n, nxt, g, list(g.notes))
