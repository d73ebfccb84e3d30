"""Generalisation of a learned skill to a new task (paper eqs. 29-36).

Generalisation (:func:`generalize`): roll out the ordinary DMP for the new task;
find t_obs where that reference reaches the obstacle along the path; fire the
rules at (distance, height, strategy); blend the class *weights*
theta_F = sum_j w_j theta_j (one rollout, no trajectory blending); place the
blended reaction at t_obs (see :mod:`reactive`); add it to the ordinary
forcing; blend the stiffness reactions with the same firing strengths.

**Clearance guard.** A convex blend of reactions that each clear a box need not
clear it (half a detour left plus half a lift can graze a corner). Since the
path deviation is linear in the reactive forcing, the guard scales the blended
reaction by the smallest gain kappa in [1, ``max_gain``] that keeps
``clearance_m`` plus ``guard_margin_m`` from the obstacle's box, and reports
kappa. If none does, the task is refused (or, with ``extrapolate=True``,
returned with a note). Inputs outside the demonstrated range are refused
unless ``extrapolate=True``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reflexd.checks import vec3
from reflexd.skills.skill import INPUT_NAMES, Skill, crossing_time
from reflexd.skills.zoh import DMPStepper

__all__ = ["Generalized", "GeneralizationError", "generalize", "reference_steppers",
           "box_clearance", "strategy_value"]


class GeneralizationError(ValueError):
    """A task the skill cannot generalise to (outside the demonstrated range,
    off the board, or no clearance); the message says which input and why."""


@dataclass
class Generalized:
    """A generalised reference.

    Attributes:
        t_s: (T,) times, s, one per ``dt_s``.
        x: (T, 3) position, board frame, m; ``xd`` (T, 3) m/s; ``xdd`` (T, 3) m/s^2.
        stiffness: (T,) stiffness factor X^sf.
        x_ordinary: (T, 3) the ordinary skill for the same task.
        stiffness_ordinary: (T,) the ordinary stiffness.
        weights: (K,) normalised firing strengths of the rules (empty without obstacle).
        fallback: None, or how a vanishing rule base was handled ("nearest_rule").
        reaction_gain: kappa applied by the clearance guard (1 = none).
        clearance_m: smallest distance from the path to the obstacle's box
            (inf without obstacle).
        goal_error_m: |x[-1] - goal|.
        notes: human-readable remarks (fallbacks, guard, extrapolation).
        extra_forcing: (T, 3) reactive forcing in the task frame, for the stepper.
        extra_forcing_stiffness: (T, 1).
    """

    t_s: np.ndarray
    x: np.ndarray
    xd: np.ndarray
    xdd: np.ndarray
    stiffness: np.ndarray
    x_ordinary: np.ndarray
    stiffness_ordinary: np.ndarray
    weights: np.ndarray
    fallback: str | None
    reaction_gain: float
    clearance_m: float
    goal_error_m: float
    start: np.ndarray
    goal: np.ndarray
    duration_s: float
    dt_s: float
    notes: list[str]
    extra_forcing: np.ndarray
    extra_forcing_stiffness: np.ndarray
    inputs: dict[str, float]


def box_clearance(p: np.ndarray, box_min: np.ndarray, box_max: np.ndarray) -> np.ndarray:
    """Euclidean distance from points p (..., 3) to an axis-aligned box (0 inside)."""
    d = np.maximum(np.maximum(box_min - p, 0.0), p - box_max)
    return np.sqrt(np.sum(d * d, axis=-1))


def _obstacle_box(xyh: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    h = size / 2
    return (np.array([xyh[0] - h, xyh[1] - h, 0.0]), np.array([xyh[0] + h, xyh[1] + h, xyh[2]]))


def generalize(
    skill: Skill,
    start: np.ndarray,
    goal: np.ndarray,
    obstacle_xyh_m: np.ndarray | None = None,
    strategy: float | None = None,
    *,
    duration_s: float | None = None,
    dt_s: float = 0.001,
    extrapolate: bool = False,
    clearance_m: float = 0.005,
    guard_margin_m: float = 0.002,
    max_gain: float = 3.0,
    guard: bool = True,
    settle_s: float | None = None,
    settle_tol_m: float = 2e-4,
) -> Generalized:
    """Generalise the skill to a new task (module docstring).

    Args:
        start, goal: (3,) board frame, m.
        obstacle_xyh_m: (3,) obstacle footprint centre x, y and height (m), or None.
        strategy: direction value (DEFAULT_STRATEGY_MAP scale); required with an obstacle.
        duration_s: movement duration; default the demonstrated mean speed
            (see :func:`_speed_preserving_duration`) times the blended duration
            ratio of the reactive classes.
        dt_s: sample period of the reference.
        extrapolate: allow inputs outside the demonstrated range.
        clearance_m, guard_margin_m, max_gain, guard: clearance guard (module docstring).
        settle_s, settle_tol_m: the reference runs on after the movement (and
            after a reaction that outlasts it) for at most ``settle_s`` (default
            0.6 tau: the DMP spring's error then decays below 0.5 %) until it
            is within ``settle_tol_m`` of the goal and slower than
            ``settle_tol_m`` per tau; the still tail after that is cut.
    Raises GeneralizationError (a ValueError) naming the input that is out of range.
    """
    start = _vec3(start, "start")
    goal = _vec3(goal, "goal")
    notes: list[str] = []
    bx, by = skill.board_size_m
    for name, p in (("start", start), ("goal", goal)):
        if not (0 <= p[0] <= bx and 0 <= p[1] <= by) and not extrapolate:
            raise GeneralizationError(
                f"{name} ({p[0]:.3f}, {p[1]:.3f}) m is off the {bx:.2f} m x {by:.2f} m board")
    if np.linalg.norm(goal - start) < 1e-3:
        raise GeneralizationError("start and goal are less than 1 mm apart")
    dmp, stiff = skill.ordinary, skill.stiffness
    k0, k1 = stiff.start, stiff.goal

    if obstacle_xyh_m is None:
        tau = _speed_preserving_duration(skill, start, goal) if duration_s is None else float(duration_s)
        ro = dmp.rollout(start, goal, tau, dt_s)
        rk = stiff.rollout(k0, k1, tau, dt_s)
        T = ro.t_s.shape[0]
        return Generalized(ro.t_s, ro.x, ro.xd, ro.xdd, rk.x[:, 0], ro.x, rk.x[:, 0],
                           np.zeros(0), None, 1.0, float("inf"),
                           float(np.linalg.norm(ro.x[-1] - goal)), start, goal, tau, dt_s,
                           notes, np.zeros((T, 3)), np.zeros((T, 1)), {})

    obs = np.asarray(obstacle_xyh_m, dtype=float)
    if obs.shape != (3,) or not np.all(np.isfinite(obs)):
        raise GeneralizationError(f"obstacle must be 3 finite numbers (x, y, height), got {obstacle_xyh_m!r}")
    if strategy is None or not np.isfinite(strategy):
        raise GeneralizationError("a task with an obstacle needs a finite strategy")
    half = skill.obstacle_size_m / 2
    if not (half <= obs[0] <= bx - half and half <= obs[1] <= by - half) and not extrapolate:
        raise GeneralizationError(
            f"obstacle at ({obs[0]:.3f}, {obs[1]:.3f}) m is off the {bx:.2f} m x {by:.2f} m board")
    fr = dmp.frame(start, goal)
    p_o = float(fr.to_task(np.array([obs[0], obs[1], 0.0]))[0])
    x_in = np.array([p_o / fr.length, obs[2], float(strategy)])
    margin = skill.provenance.get("distance_margin", 0.25)
    for i, name in enumerate(INPUT_NAMES):
        lo, hi = skill.ranges[name]
        pad = margin * (hi - lo) if name == "distance" else 1e-9 * max(1.0, abs(hi))
        if not (lo - pad <= x_in[i] <= hi + pad):
            msg = (f"{name} {x_in[i]:.4g} is outside the demonstrated range "
                   f"[{lo - pad:.4g}, {hi + pad:.4g}]"
                   + (" (fraction of the path length)" if name == "distance" else "")
                   + (" m" if name == "height" else ""))
            if not extrapolate:
                raise GeneralizationError(msg + "; pass extrapolate=True to generalise anyway")
            notes.append("extrapolating: " + msg)

    info = skill.rules.blend_weights(x_in)
    w = info.weights
    if info.fallback:
        notes.append(f"rule base fallback: {info.fallback} (max firing strength {info.max_strength:.3g})")
    theta = np.tensordot(w, skill.class_weights, axes=1)  # (n_columns, 4)
    tau = (_speed_preserving_duration(skill, start, goal) * float(w @ skill.duration_ratio)
           if duration_s is None else float(duration_s))

    ro = dmp.rollout(start, goal, tau, dt_s)
    h = dt_s / tau
    t_obs = crossing_time(fr.to_task(ro.x)[:, 0], p_o, h)
    dF_full, dev_full, t_full = _reaction_on_task(skill, theta, fr.length, t_obs, h)
    # Its front cannot start before the movement does: the path deviation the
    # reaction would have made before t = 0 must stay below 1 mm.
    before = np.abs(dev_full[t_full < 0.0, 1:3])
    if before.size and before.max() > 1e-3:
        msg = (f"the obstacle is too close to the start for the learned reaction "
               f"({before.max() * 1e3:.1f} mm of it would fall before the movement starts)")
        if not extrapolate:
            raise GeneralizationError(msg + "; move the obstacle or pass extrapolate=True")
        notes.append(msg)
    # The reaction may run on past the ordinary duration (an obstacle near the
    # goal): the reference is extended until it has ended, then settles.
    T = max(ro.t_s.shape[0], int(np.ceil(t_full[-1] / h)) + 1)
    n_settle = int(round((0.6 * tau if settle_s is None else settle_s) / dt_s))
    T += n_settle
    ro = dmp.rollout(start, goal, tau, dt_s, n_steps=T)
    t_mid = (np.arange(T) + 0.5) * h
    dF = np.column_stack([np.interp(t_mid, t_full, dF_full[:, c], left=0.0, right=0.0)
                          for c in range(4)])  # (T, 4): task frame + stiffness
    zf = dmp.zoh(h)
    dx, _ = zf.run(dF[:, :3], np.zeros(3), np.zeros(3))
    x_ord_t = fr.to_task(ro.x)
    lo_b, hi_b = _obstacle_box(obs, skill.obstacle_size_m)

    gain = 1.0
    need = clearance_m + guard_margin_m
    clear1 = float(box_clearance(fr.to_world(x_ord_t + dx), lo_b, hi_b).min())
    if guard and clear1 < need:
        gains = np.arange(1.05, max_gain + 1e-9, 0.05)
        paths = fr.to_world(x_ord_t[None] + gains[:, None, None] * dx[None])
        clears = box_clearance(paths, lo_b, hi_b).min(axis=1)
        ok = np.nonzero(clears >= need)[0]
        if ok.size:
            gain = float(gains[ok[0]])
            notes.append(f"clearance guard: reaction scaled by {gain:.2f} "
                         f"({clear1 * 1e3:.1f} mm -> {clears[ok[0]] * 1e3:.1f} mm)")
        elif not extrapolate:
            raise GeneralizationError(
                f"no reaction gain up to {max_gain} keeps {need * 1e3:.1f} mm from the obstacle "
                f"(best {clears.max() * 1e3:.1f} mm)")
        else:
            notes.append("clearance guard failed; reaction unscaled")
    extra = gain * dF[:, :3]
    r = dmp.rollout(start, goal, tau, dt_s, extra_forcing=extra, n_steps=T)
    # cut the settling tail once the reference is still at the goal
    moving = (np.linalg.norm(r.x - goal, axis=1) > settle_tol_m) | \
             (np.linalg.norm(r.xd, axis=1) > settle_tol_m / tau)
    last = int(np.nonzero(moving)[0][-1]) + 2 if moving.any() else 1
    n = min(T, max(last, ro.t_s.shape[0] - n_settle))
    rk_ord = stiff.rollout(k0, k1, tau, dt_s, n_steps=n)
    rk = stiff.rollout(k0, k1, tau, dt_s, extra_forcing=dF[:n, 3:4], n_steps=n)
    clear = float(box_clearance(r.x[:n], lo_b, hi_b).min())
    return Generalized(r.t_s[:n], r.x[:n], r.xd[:n], r.xdd[:n], rk.x[:, 0], ro.x[:n],
                       rk_ord.x[:, 0], w, info.fallback, gain, clear,
                       float(np.linalg.norm(r.x[n - 1] - goal)), start, goal, tau, dt_s, notes,
                       extra[:n].copy(), dF[:n, 3:4].copy(),
                       dict(zip(INPUT_NAMES, map(float, x_in), strict=True)))


def _reaction_on_task(skill: Skill, theta: np.ndarray, length_m: float, t_obs: float,
                      h: float) -> tuple[np.ndarray, np.ndarray]:
    """The blended reactive forcing for a task of path length ``length_m``.

    The learned reaction lives on sigma in units of the demonstrated ordinary
    duration. On a task of another length the ordinary reference covers the
    same fraction of its path per unit of normalised time, so for the reaction
    to keep its size in space its normalised duration scales by
    c = L_demo / L. A forcing does not simply stretch with time (K and D are
    fixed in normalised time), so the learned forcing F is first turned into
    the deviation it causes, d with d' and d'' = F - D d' - K d (exact
    discretisation), and the task's forcing is rebuilt from the stretched
    deviation: F_task = d'' / c^2 + D d' / c + K d. For c = 1 it is F itself.

    Returns (forcing (N, 4), the deviation it causes (N, 4), their normalised
    task times (N,)).
    """
    dmp, stiff = skill.ordinary, skill.stiffness
    assert dmp.start is not None and dmp.goal is not None
    L0 = float(np.linalg.norm(dmp.goal - dmp.start))
    c = L0 / length_m if length_m > 1e-9 else 1.0
    b = skill.basis
    h_l = min(h / max(c, 1.0), 5e-4)
    sig = np.arange(b.sigma_lo, b.sigma_hi + h_l, h_l)
    F = b.design(sig) @ theta
    out = np.empty_like(F)
    dev = np.empty_like(F)
    vel = np.empty_like(F)
    for cols, m in ((slice(0, 3), dmp), (slice(3, 4), stiff)):
        zf = m.zoh(h_l)
        Fc = F[:, cols]
        dev[:, cols], vel[:, cols] = zf.run(Fc, np.zeros(Fc.shape[1]), np.zeros(Fc.shape[1]))
    # On a path shorter than the demonstrations an obstacle at the same
    # fraction of the path is closer to the start in metres; if the reaction's
    # lead (where its path deviation exceeds 0.5 mm) does not fit before it,
    # the reaction is compressed in time (a quicker reaction, as a person makes
    # when the obstacle is nearer), down to half its demonstrated duration.
    # The clearance guard then judges the result.
    big = np.nonzero(np.abs(dev[:, 1:3]).max(axis=1) > 5e-4)[0]
    on = sig[big[0]] if big.size else 0.0
    if on < 0 and t_obs + c * on < 0:
        c = max(min(c, t_obs / -on), 0.5)
    for cols, m in ((slice(0, 3), dmp), (slice(3, 4), stiff)):
        d, v = dev[:, cols], vel[:, cols]
        a = F[:, cols] - m.D * v - m.K * d
        out[:, cols] = a / c**2 + m.D * v / c + m.K * d
    return out, dev, t_obs + c * sig


def _speed_preserving_duration(skill: Skill, start: np.ndarray, goal: np.ndarray) -> float:
    """Default duration of a new task: the demonstrated mean speed along the path.

    With tau proportional to the path length, the along-path coordinate of the
    ordinary reference scales with the task while its speed profile does not,
    so a reaction placed in time around the obstacle keeps its size in space
    (a 2 cm box needs the same detour on a 10 cm path as on a 19 cm one).
    """
    dmp = skill.ordinary
    assert dmp.start is not None and dmp.goal is not None
    L0 = float(np.linalg.norm(dmp.goal - dmp.start))
    L = float(np.linalg.norm(goal - start))
    return dmp.duration_s * (L / L0 if L0 > 1e-9 else 1.0)


def reference_steppers(skill: Skill, g: Generalized) -> tuple[DMPStepper, DMPStepper]:
    """Online steppers (position, stiffness) reproducing a generalised reference
    tick by tick (for the control loop)."""
    n = g.t_s.shape[0]
    pos = skill.ordinary.stepper(g.start, g.goal, g.duration_s, g.dt_s,
                                 extra_forcing=g.extra_forcing, n_steps=n)
    k = skill.stiffness.stepper(skill.stiffness.start, skill.stiffness.goal, g.duration_s, g.dt_s,
                                extra_forcing=g.extra_forcing_stiffness, n_steps=n)
    return pos, k


def _vec3(v, name: str) -> np.ndarray:
    try:
        return np.array(vec3(v, name, what="(x, y, z) in metres"))
    except ValueError as e:
        raise GeneralizationError(str(e)) from None


def strategy_value(value: str | float, strategy_map: dict[str, float]) -> float:
    """A strategy as a number, a direction name, or two names joined by '-'
    (their midpoint: 'left-forward' = (left + forward) / 2). Raises ValueError."""
    if isinstance(value, (int, float)):
        if not np.isfinite(value):
            raise ValueError(f"strategy must be finite, got {value!r}")
        return float(value)
    t = str(value).strip().lower()
    try:
        v = float(t)
    except ValueError:
        names = t.split("-")
        if 1 <= len(names) <= 2 and all(n in strategy_map for n in names):
            return float(np.mean([strategy_map[n] for n in names]))
        raise ValueError(f"{value!r} is neither a number nor one of {sorted(strategy_map)} "
                         "(or two of them joined by '-', e.g. left-forward)") from None
    if not np.isfinite(v):
        raise ValueError(f"strategy must be finite, got {value!r}")
    return v
