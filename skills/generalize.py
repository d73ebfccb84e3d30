"""Generalisation of a learned skill to a new task (paper eqs. 29-36).

Generalisation (:func:`generalize`): roll out the ordinary DMP for the new task
(eq. 33); decide whether the obstacle is in the way; if it is, find t_obs where
that reference reaches the obstacle along the path; fire the rules at
(distance, height, strategy) (eqs. 29-30, 34); blend the class *weights*
theta_F = sum_j w_j theta_j (eqs. 31/35: one rollout, no trajectory blending);
place the blended reaction at t_obs beside the obstacle (see :mod:`reactive`);
add it to the ordinary forcing (eq. 36); blend the stiffness reactions with the
same firing strengths.

**Where the obstacle stands.** The obstacle's footprint centre in the task
frame has an along-path coordinate p_o (the rules' distance input, as a
fraction of the path length) and a lateral offset y_o (+ to the left of
start -> goal). Two decisions use y_o:

* *In the way or not.* If the ordinary reference already keeps ``reach_m``
  from the obstacle's box (Euclidean, whole path), there is nothing to react
  to: the result is the ordinary skill, with a note, and the rules are not
  fired (nor are the distance, height and strategy checked against the
  demonstrated range). By default ``reach_m`` is the smallest clearance the
  demonstrated reactions kept from their own boxes (stored at learning as
  provenance ``reaction_reach_m``): a path that keeps what the demonstrator
  kept when reacting is one they would not have changed. The decision is a
  switch: a partial reaction toward the far side of a box beside the path could
  cut through it.
* *Beside the obstacle, not beside the path.* The demonstrator aims relative to
  the obstacle (a left pass keeps the same distance from the obstacle's centre
  line wherever the box stands), so the learned reaction is placed relative to
  the obstacle: on top of it the path is shifted laterally by
  y_o - y_demo (y_demo the blended lateral offset of the demonstrated
  obstacles, provenance ``obstacle_lateral_m``), with a C2 profile beta(sigma)
  in [0, 1] that rises where the blended reaction rises (from 5 % to 90 % of
  its peak deviation) and falls where it falls. The shift is added to the
  reaction's deviation before its forcing is rebuilt
  (:func:`_reaction_on_task`), so the path still ends at the goal.

A skill learned without these two records (a skill file from an earlier
reflexd) cannot know where its demonstrated obstacles stood or how far its
demonstrator kept from them: it reacts to every obstacle and places the
reaction relative to the path, as it did when it was learned, so the run logs
made with it replay unchanged. Learn it again to make it obstacle-aware.

**Sides.** The strategy picks the side relative to the obstacle (left of it,
over it, right of it, or a blend). That side is used if it is *free*: the
guarded path clears the box and stays inside the workspace (``workspace_m``,
by default the board's footprint from z = -5 mm to 150 mm, the supervisor's
default box). Otherwise the reaction is mirrored (the lateral part of the
learned reaction changes sign: passing on the obstacle's other side) and used
with a note if that side is free. If neither is, the task is refused with a
:class:`GeneralizationError` that names each side and why (the first point
outside the workspace, or the best clearance); with ``extrapolate=True`` the
asked side is returned with the reasons as notes.

**Clearance guard.** A convex blend of reactions that each clear a box need not
clear it (half a detour left plus half a lift can graze a corner). Since the
path deviation is linear in the reactive forcing, the guard scales the learned
part of the reaction (not the lateral shift) by the smallest gain kappa in
[1, ``max_gain``] that keeps ``clearance_m`` plus ``guard_margin_m`` from the
obstacle's box, and reports kappa. The learned part is measured from the
obstacle's centre line, so scaling it always moves the path away from the
obstacle. Inputs outside the demonstrated range are refused unless
``extrapolate=True``.

**Obstacles announced during the motion.** A task under way that learns of an
obstacle is generalised again with the same start, goal and duration (so the
ordinary forcing is the same) and ``react_from_s``, the time from which its
reference can still change (:mod:`reflexd.skills.replan`). The reaction is then
placed as for any task, and two rules change: the lead that would fall before
``react_from_s`` must stay below 1 mm, as before the movement's start (a
reaction whose lead does not fit is compressed in time, down to half its
demonstrated duration; beyond that :class:`ReactionTooLate`), and with
``clamp_distance`` an obstacle beyond the demonstrated distances (one that
appears near the goal of a task well under way) is blended as the nearest
demonstrated distance level, which is what the rules do beyond their range
anyway, with a note; the height and the strategy are still checked.

**Board and workspace.** A reacting path, whose shape generalisation chooses,
must stay inside ``workspace_m``. The ordinary path (no obstacle, or one out of
reach) has no alternative: it is refused if it leaves the board's footprint
(the skill's ``board_size_m``), and its height is left to the caller's
workspace check (the daemon checks every reference against its configured
workspace before it accepts a task, and names the first point out).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reflexd.checks import vec3
from reflexd.skills.reactive import smoothstep
from reflexd.skills.skill import INPUT_NAMES, Skill, crossing_time
from reflexd.skills.zoh import DMPStepper

__all__ = ["Generalized", "GeneralizationError", "ReactionTooLate", "generalize", "reference_steppers",
           "box_clearance", "obstacle_box", "reaction_reach", "strategy_value", "DEFAULT_WORKSPACE_Z_M",
           "EDGE_TOLERANCE_M"]
#: Vertical extent of the default workspace (board frame, m): the supervisor's
#: default box, 5 mm below the board surface to 150 mm above it.
DEFAULT_WORKSPACE_Z_M = (-0.005, 0.15)

_AXES = ("x", "y", "z")


class GeneralizationError(ValueError):
    """A task the skill cannot generalise to (outside the demonstrated range,
    off the board, outside the workspace, or no clearance on either side of the
    obstacle); the message says which input or which point, and why.

    The remedy is data as well as words, so that each front end names it in its
    own terms: ``reason`` is what is wrong, ``advice`` what the user can change
    (``"move the obstacle"``, or None) and ``override`` the keyword of
    :func:`generalize` that accepts the task anyway (``"extrapolate"``, or None
    when nothing does). ``str(e)`` is the Python API's wording (``pass
    extrapolate=True``); :meth:`describe` puts another name in, as the command
    line does (``describe("--extrapolate")``) or none (a run, which never
    extrapolates).
    """

    def __init__(self, reason: str, *, advice: str | None = None, override: str | None = None) -> None:
        self.reason, self.advice, self.override = reason, advice, override
        super().__init__(self.describe(f"{override}=True" if override else None))

    def describe(self, override_as: str | None = None, *, why_not: str = "") -> str:
        """The message with the override named ``override_as`` (e.g. ``"--extrapolate"``;
        None leaves it out, adding ``why_not`` instead, e.g. ``"a run does not
        extrapolate"``)."""
        verb = "generalise anyway" if self.advice is None else None
        if self.override is not None and override_as is not None:
            tail = f"pass {override_as} to {verb}" if verb else f"{self.advice} or pass {override_as}"
        else:
            tail = "; ".join(t for t in (self.advice, why_not) if t)
        return f"{self.reason}; {tail}" if tail else self.reason

    def __reduce__(self):  # picklable with its fields (a planner thread's error crosses as data)
        return (_rebuild_error, (type(self), self.reason, self.advice, self.override))


def _rebuild_error(cls: type, reason: str, advice: str | None, override: str | None) -> GeneralizationError:
    return cls(reason, advice=advice, override=override)


class ReactionTooLate(GeneralizationError):
    """The learned reaction would have had to start before the movement (or before
    ``react_from_s``): the obstacle is too close to react to in time."""


@dataclass
class Generalized:
    """A generalised reference.

    Attributes:
        t_s: (T,) times, s, one per ``dt_s``.
        x: (T, 3) position, board frame, m; ``xd`` (T, 3) m/s; ``xdd`` (T, 3) m/s^2.
        stiffness: (T,) stiffness factor X^sf.
        x_ordinary: (T, 3) the ordinary skill for the same task.
        stiffness_ordinary: (T,) the ordinary stiffness.
        weights: (K,) normalised firing strengths of the rules (empty without a
            reaction: no obstacle, or one out of reach).
        fallback: None, or how a vanishing rule base was handled ("nearest_rule").
        reaction_gain: kappa applied by the clearance guard (1 = none).
        clearance_m: smallest distance from the path to the obstacle's box
            (inf without obstacle).
        goal_error_m: |x[-1] - goal|.
        notes: human-readable remarks (fallbacks, guard, side, reach, extrapolation).
        extra_forcing: (T, 3) reactive forcing in the task frame, for the stepper.
        extra_forcing_stiffness: (T, 1).
        inputs: the rules' inputs (distance fraction, height m, strategy); empty
            without obstacle.
        lateral_offset_m: the obstacle's footprint centre beside the straight
            start -> goal line, task frame y' (+ left), m (0 without obstacle).
        reaction: "none" (no obstacle), "out_of_reach" (the ordinary path keeps
            ``reach_m`` from the box), "asked_side" (the strategy's side) or
            "other_side" (mirrored: the asked side was not free).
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
    lateral_offset_m: float = 0.0
    reaction: str = "none"


def box_clearance(p: np.ndarray, box_min: np.ndarray, box_max: np.ndarray) -> np.ndarray:
    """Euclidean distance from points p (..., 3) to an axis-aligned box (0 inside)."""
    d = np.maximum(np.maximum(box_min - p, 0.0), p - box_max)
    return np.sqrt(np.sum(d * d, axis=-1))


def _obstacle_box(xyh: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    h = size / 2
    return (np.array([xyh[0] - h, xyh[1] - h, 0.0]), np.array([xyh[0] + h, xyh[1] + h, xyh[2]]))


def obstacle_box(skill: Skill, obstacle_xyh_m) -> tuple[np.ndarray, np.ndarray]:
    """The (lo, hi) corners of an obstacle's box, board frame, m: the skill's square
    footprint (``obstacle_size_m``) centred at (x, y), from the board up to the height."""
    return _obstacle_box(np.asarray(obstacle_xyh_m, dtype=float), skill.obstacle_size_m)


def reaction_reach(skill: Skill) -> float:
    """How far from an obstacle's box a path needs no reaction, m: the skill's
    ``reaction_reach_m`` (inf for a skill learned without it: every obstacle is in reach).

    Raises:
        GeneralizationError: the skill's record is not a finite number >= 0.
    """
    return _provenance_reach(skill)


def _workspace(skill: Skill, workspace_m) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) corners of the workspace box, board frame, m."""
    if workspace_m is None:
        bx, by = skill.board_size_m
        return (np.array([0.0, 0.0, DEFAULT_WORKSPACE_Z_M[0]]),
                np.array([bx, by, DEFAULT_WORKSPACE_Z_M[1]]))
    try:
        lo, hi = workspace_m
        lo = np.array(vec3(lo, "workspace_m[0]", what="(x, y, z) in metres"))
        hi = np.array(vec3(hi, "workspace_m[1]", what="(x, y, z) in metres"))
    except (TypeError, ValueError) as e:
        raise GeneralizationError(f"workspace_m must be two corners (lo, hi): {e}") from None
    if not np.all(hi > lo):
        raise GeneralizationError(f"workspace_m: the upper corner {hi.tolist()} must be above "
                                  f"the lower corner {lo.tolist()} on every axis")
    return lo, hi


#: A point this close outside an edge counts as on it: a start or goal placed on
#: the board's edge comes back from the task frame a few 1e-17 m off it.
EDGE_TOLERANCE_M = 1e-9


def _outside(t_s: np.ndarray, x: np.ndarray, ws: tuple[np.ndarray, np.ndarray]) -> str | None:
    """None if every point of x (T, 3) is inside the workspace, else where it leaves."""
    lo, hi = ws
    out = ~((x >= lo - EDGE_TOLERANCE_M) & (x <= hi + EDGE_TOLERANCE_M))
    rows = np.flatnonzero(out.any(axis=1))
    if rows.size == 0:
        return None
    k = int(rows[0])
    j = int(np.argmax(out[k]))
    p = x[k] * 1e3
    above = bool(x[k, j] > hi[j])
    limit = (hi[j] if above else lo[j]) * 1e3
    where = "the board" if j < 2 else "the workspace"
    return (f"leaves {where} at t = {t_s[k]:.3f} s, point ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm: "
            f"{_AXES[j]} {'above' if above else 'below'} {limit:.1f} mm")


def _ordinary_result(skill: Skill, start, goal, tau: float, dt_s: float, notes: list[str],
                     inputs: dict[str, float], lateral: float, reaction: str, clearance: float,
                     extrapolate: bool) -> Generalized:
    dmp, stiff = skill.ordinary, skill.stiffness
    ro = dmp.rollout(start, goal, tau, dt_s)
    rk = stiff.rollout(stiff.start, stiff.goal, tau, dt_s)
    bx, by = skill.board_size_m
    where = _outside(ro.t_s, ro.x, (np.array([0.0, 0.0, -np.inf]), np.array([bx, by, np.inf])))
    if where is not None:
        msg = f"the ordinary path {where}"
        if not extrapolate:
            raise GeneralizationError(msg, advice="move the start or goal inward on the board")
        notes.append("extrapolating: " + msg)
    T = ro.t_s.shape[0]
    return Generalized(ro.t_s, ro.x, ro.xd, ro.xdd, rk.x[:, 0], ro.x, rk.x[:, 0],
                       np.zeros(0), None, 1.0, clearance,
                       float(np.linalg.norm(ro.x[-1] - goal)), start, goal, tau, dt_s,
                       notes, np.zeros((T, 3)), np.zeros((T, 1)), inputs, lateral, reaction)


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
    reach_m: float | None = None,
    workspace_m: tuple | None = None,
    react_from_s: float = 0.0,
    clamp_distance: bool = False,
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
        extrapolate: allow inputs outside the demonstrated range, and return
            a path that is not free (or leaves the workspace) with notes
            instead of refusing it.
        clearance_m, guard_margin_m, max_gain, guard: clearance guard (module docstring).
        settle_s, settle_tol_m: the reference runs on after the movement (and
            after a reaction that outlasts it) for at most ``settle_s`` (default
            0.6 tau: the DMP spring's error then decays below 0.5 %) until it
            is within ``settle_tol_m`` of the goal and slower than
            ``settle_tol_m`` per tau; the still tail after that is cut.
        reach_m: the ordinary path keeping at least this from the obstacle's
            box needs no reaction (module docstring); default the skill's
            ``reaction_reach_m`` (inf, every obstacle, for a skill without it).
        workspace_m: ((x, y, z), (x, y, z)) lower and upper corners a reacting
            path must stay within, board frame, m; default the board's
            footprint with :data:`DEFAULT_WORKSPACE_Z_M`.
        react_from_s: the earliest time (s from the movement's start) the
            reaction may deviate from the path: 0 for a task planned before it
            starts; for an obstacle announced during the motion, the time from
            which the reference can still change (*Obstacles announced during
            the motion* in the module docstring).
        clamp_distance: a distance input outside the demonstrated range is
            blended as the nearest demonstrated level (the rules' behaviour
            beyond their range) with a note, instead of refused.
    Raises GeneralizationError (a ValueError) naming the input that is out of
    range, or the point where a path leaves the board (any path) or the
    workspace (a reacting path; module docstring).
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
    ws = _workspace(skill, workspace_m)
    dmp, stiff = skill.ordinary, skill.stiffness
    k0, k1 = stiff.start, stiff.goal
    tau_ord = _speed_preserving_duration(skill, start, goal) if duration_s is None else float(duration_s)

    if obstacle_xyh_m is None:
        return _ordinary_result(skill, start, goal, tau_ord, dt_s, notes, {}, 0.0, "none",
                                float("inf"), extrapolate)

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
    o_task = fr.to_task(np.array([obs[0], obs[1], 0.0]))
    p_o, y_o = float(o_task[0]), float(o_task[1])
    x_in = np.array([p_o / fr.length, obs[2], float(strategy)])
    inputs = dict(zip(INPUT_NAMES, map(float, x_in), strict=True))
    lo_b, hi_b = _obstacle_box(obs, skill.obstacle_size_m)

    # In the way? The ordinary path's geometry does not depend on tau.
    reach = _provenance_reach(skill) if reach_m is None else float(reach_m)
    if not reach >= 0.0:  # NaN too
        raise GeneralizationError(f"reach_m must be >= 0 m, got {reach_m!r}")
    c_ord = float(box_clearance(dmp.rollout(start, goal, tau_ord, dt_s).x, lo_b, hi_b).min())
    if c_ord >= reach:
        notes.append(f"obstacle out of reach: the ordinary path keeps {c_ord * 1e3:.1f} mm from "
                     f"its box (>= {reach * 1e3:.1f} mm), no reaction")
        return _ordinary_result(skill, start, goal, tau_ord, dt_s, notes, inputs, y_o,
                                "out_of_reach", c_ord, extrapolate)

    margin = skill.provenance.get("distance_margin", 0.25)
    for i, name in enumerate(INPUT_NAMES):
        lo, hi = skill.ranges[name]
        pad = margin * (hi - lo) if name == "distance" else 1e-9 * max(1.0, abs(hi))
        if not (lo - pad <= x_in[i] <= hi + pad):
            if name == "distance" and clamp_distance:
                notes.append(f"distance {x_in[i]:.4g} is outside the demonstrated range "
                             f"[{lo - pad:.4g}, {hi + pad:.4g}]: the nearest demonstrated level is used")
                continue
            msg = (f"{name} {x_in[i]:.4g} is outside the demonstrated range "
                   f"[{lo - pad:.4g}, {hi + pad:.4g}]"
                   + (" (fraction of the path length)" if name == "distance" else "")
                   + (" m" if name == "height" else ""))
            if not extrapolate:
                raise GeneralizationError(msg, override="extrapolate")
            notes.append("extrapolating: " + msg)

    info = skill.rules.blend_weights(x_in)
    w = info.weights
    if info.fallback:
        notes.append(f"rule base fallback: {info.fallback} (max firing strength {info.max_strength:.3g})")
    theta = np.tensordot(w, skill.class_weights, axes=1)  # (n_columns, 4)
    tau = (_speed_preserving_duration(skill, start, goal) * float(w @ skill.duration_ratio)
           if duration_s is None else float(duration_s))
    demo_lat = _provenance_lateral(skill)
    shift_m = 0.0 if demo_lat is None else y_o - float(w @ demo_lat)

    ro = dmp.rollout(start, goal, tau, dt_s)
    h = dt_s / tau
    t_obs = crossing_time(fr.to_task(ro.x)[:, 0], p_o, h)
    t_from = float(react_from_s) / tau
    if not np.isfinite(t_from) or t_from < 0.0:
        raise GeneralizationError(f"react_from_s must be a finite time >= 0 s, got {react_from_s!r}")
    dF_full, dev_full, sF_full, t_full = _reaction_on_task(skill, theta, fr.length, t_obs, h, shift_m,
                                                           t_from)
    # Its front cannot start before the movement does (or before react_from_s):
    # the path deviation the reaction would have made before then must stay below 1 mm.
    before = np.abs(dev_full[t_full < t_from, 1:3])
    if before.size and before.max() > 1e-3:
        if t_from > 0.0:
            msg = (f"the obstacle is too close to react to from t = {react_from_s:.3f} s "
                   f"({before.max() * 1e3:.1f} mm of the learned reaction would fall before then)")
        else:
            msg = (f"the obstacle is too close to the start for the learned reaction "
                   f"({before.max() * 1e3:.1f} mm of it would fall before the movement starts)")
        if not extrapolate:
            raise ReactionTooLate(msg, advice="move the obstacle", override="extrapolate")
        notes.append(msg)
    # The reaction may run on past the ordinary duration (an obstacle near the
    # goal): the reference is extended until it has ended, then settles.
    T = max(ro.t_s.shape[0], int(np.ceil(t_full[-1] / h)) + 1)
    n_settle = int(round((0.6 * tau if settle_s is None else settle_s) / dt_s))
    T += n_settle
    ro = dmp.rollout(start, goal, tau, dt_s, n_steps=T)
    t_mid = (np.arange(T) + 0.5) * h

    def on_grid(F: np.ndarray) -> np.ndarray:
        return np.column_stack([np.interp(t_mid, t_full, F[:, c], left=0.0, right=0.0)
                                for c in range(F.shape[1])])

    dF = on_grid(dF_full)  # (T, 4): task frame + stiffness, the learned reaction
    sF = on_grid(sF_full)  # (T, 3): the lateral shift beside the obstacle
    zf = dmp.zoh(h)
    dx, _ = zf.run(dF[:, :3], np.zeros(3), np.zeros(3))
    sx, _ = zf.run(sF, np.zeros(3), np.zeros(3))
    base_t = fr.to_task(ro.x) + sx
    need = clearance_m + guard_margin_m
    mirror = np.array([1.0, -1.0, 1.0])
    tried = []
    chosen = None
    sides = [("asked_side", np.ones(3))]
    if np.abs(dx[:, 1]).max() > 1e-3:  # a reaction with a side to mirror
        sides.append(("other_side", mirror))
    for label, sign in sides:
        gain, clear, why = _guarded_gain(fr, base_t, dx * sign, lo_b, hi_b, need,
                                         max_gain if guard else 1.0, guard)
        side = _side_name(dx * sign)
        if why is None:
            where = _outside(ro.t_s, fr.to_world(base_t + gain * dx * sign), ws)
            why = None if where is None else f"the path {where}"
        tried.append((label, side, gain, clear, why, sign))
        if why is None:
            chosen = tried[-1]
            break
    if chosen is None:
        reasons = "; ".join(f"passing {side}: {why}" for _, side, _, _, why, _ in tried)
        if not extrapolate:
            raise GeneralizationError(f"no free side for the reaction ({reasons})")
        notes.append(f"extrapolating: no free side ({reasons}); the asked side is kept")
        chosen = tried[0]
    label, side, gain, clear, _, sign = chosen
    if label == "other_side":
        notes.append(f"passing {tried[0][1]} is not free ({tried[0][4]}); "
                     f"passing {side} instead")
    if gain > 1.0:
        clear1 = float(box_clearance(fr.to_world(base_t + dx * sign), lo_b, hi_b).min())
        notes.append(f"clearance guard: reaction scaled by {gain:.2f} "
                     f"({clear1 * 1e3:.1f} mm -> {clear * 1e3:.1f} mm)")
    extra = sF + gain * dF[:, :3] * sign
    r = dmp.rollout(start, goal, tau, dt_s, extra_forcing=extra, n_steps=T)
    # cut the settling tail once the reference is still at the goal
    moving = (np.linalg.norm(r.x - goal, axis=1) > settle_tol_m) | \
             (np.linalg.norm(r.xd, axis=1) > settle_tol_m / tau)
    last = int(np.nonzero(moving)[0][-1]) + 2 if moving.any() else 1
    n = min(T, max(last, ro.t_s.shape[0] - n_settle))
    where = _outside(r.t_s[:n], r.x[:n], ws)
    if where is not None and not extrapolate:  # superposition above is exact; this is a backstop
        raise GeneralizationError(f"the reacting path {where}")
    rk_ord = stiff.rollout(k0, k1, tau, dt_s, n_steps=n)
    rk = stiff.rollout(k0, k1, tau, dt_s, extra_forcing=dF[:n, 3:4], n_steps=n)
    clear = float(box_clearance(r.x[:n], lo_b, hi_b).min())
    return Generalized(r.t_s[:n], r.x[:n], r.xd[:n], r.xdd[:n], rk.x[:, 0], ro.x[:n],
                       rk_ord.x[:, 0], w, info.fallback, gain, clear,
                       float(np.linalg.norm(r.x[n - 1] - goal)), start, goal, tau, dt_s, notes,
                       extra[:n].copy(), dF[:n, 3:4].copy(), inputs, y_o, label)


def _provenance_reach(skill: Skill) -> float:
    """The skill's ``reaction_reach_m`` (m), inf for a skill without it."""
    v = skill.provenance.get("reaction_reach_m")
    if v is None:
        return float("inf")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0 or not np.isfinite(v):
        raise GeneralizationError(f"the skill's provenance 'reaction_reach_m' must be a finite "
                                  f"number >= 0 (m), got {v!r}; learn the skill again")
    return float(v)


def _provenance_lateral(skill: Skill) -> np.ndarray | None:
    """The skill's ``obstacle_lateral_m`` (K,) m, None for a skill without it."""
    v = skill.provenance.get("obstacle_lateral_m")
    if v is None:
        return None
    K = len(skill.class_names)
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != (K,) or not np.all(np.isfinite(a)):
        raise GeneralizationError(f"the skill's provenance 'obstacle_lateral_m' must be {K} finite "
                                  f"numbers (m, one per class), got {v!r}; learn the skill again")
    return a


def _guarded_gain(fr, base_t: np.ndarray, dx: np.ndarray, lo_b: np.ndarray, hi_b: np.ndarray,
                  need: float, max_gain: float, guard: bool) -> tuple[float, float, str | None]:
    """Smallest gain in [1, max_gain] (steps of 0.05) for which base + gain dx
    keeps ``need`` from the box: (gain, clearance, None), or (1, best
    clearance, why) if none does. Without the guard: gain 1, no requirement."""
    clear1 = float(box_clearance(fr.to_world(base_t + dx), lo_b, hi_b).min())
    if not guard or clear1 >= need:
        return 1.0, clear1, None
    gains = np.arange(1.05, max_gain + 1e-9, 0.05)
    paths = fr.to_world(base_t[None] + gains[:, None, None] * dx[None])
    clears = box_clearance(paths, lo_b, hi_b).min(axis=1)
    ok = np.nonzero(clears >= need)[0]
    if ok.size:
        return float(gains[ok[0]]), float(clears[ok[0]]), None
    best = float(max(clears.max(), clear1)) if clears.size else clear1
    return 1.0, clear1, (f"no reaction gain up to {max_gain:g} keeps {need * 1e3:.1f} mm from "
                         f"its box (best {best * 1e3:.1f} mm)")


def _side_name(dx: np.ndarray) -> str:
    """Where the learned reaction (T, 3) passes the obstacle: the larger of its
    peak lateral and vertical deviations decides."""
    i = int(np.argmax(np.abs(dx[:, 1])))
    if np.abs(dx[:, 2]).max() > abs(dx[i, 1]):
        return "over the obstacle"
    return f"{'left' if dx[i, 1] > 0 else 'right'} of the obstacle"


def _reaction_on_task(skill: Skill, theta: np.ndarray, length_m: float, t_obs: float,
                      h: float, shift_m: float = 0.0, t_from: float = 0.0
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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

    The lateral shift beside the obstacle (module docstring) is the deviation
    s = shift_m beta(sigma) with beta from the learned deviation's magnitude
    (:func:`_shift_profile`); its forcing is rebuilt the same way from the
    exact derivatives of beta.

    Returns (learned forcing (N, 4), the deviation of learned reaction and
    shift together (N, 4), the shift's forcing (N, 3), their normalised task
    times (N,)).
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
    if on < 0 and t_obs + c * on < t_from:
        c = max(min(c, (t_obs - t_from) / -on), 0.5)
    for cols, m in ((slice(0, 3), dmp), (slice(3, 4), stiff)):
        d, v = dev[:, cols], vel[:, cols]
        a = F[:, cols] - m.D * v - m.K * d
        out[:, cols] = a / c**2 + m.D * v / c + m.K * d
    shift_F = np.zeros((sig.shape[0], 3))
    total = dev.copy()
    if shift_m != 0.0:
        beta, beta1, beta2 = _shift_profile(sig, dev[:, 1:3])
        shift_F[:, 1] = shift_m * (beta2 / c**2 + dmp.D * beta1 / c + dmp.K * beta)
        total[:, 1] += shift_m * beta
    return out, total, shift_F, t_obs + c * sig


def _shift_profile(sig: np.ndarray, dev_yz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """beta(sigma) in [0, 1] and its first two derivatives in sigma, each (N,).

    With m = |(lateral, vertical)| of the learned reaction's deviation, beta
    rises by a quintic smoothstep from the first sigma where m reaches 5 % of
    its peak to the first where it reaches 90 %, is 1 between, and falls
    symmetrically over the last such points: C2, zero wherever the reaction is
    negligible, one wherever it is near its plateau (alongside the obstacle).
    All zero for a reaction without deviation.
    """
    m = np.hypot(dev_yz[:, 0], dev_yz[:, 1])
    zero = np.zeros_like(sig)
    peak = float(m.max()) if m.size else 0.0
    if peak <= 0.0:
        return zero, zero, zero
    i5 = np.nonzero(m >= 0.05 * peak)[0]
    i90 = np.nonzero(m >= 0.9 * peak)[0]
    step = float(sig[1] - sig[0]) if sig.size > 1 else 1.0
    a, b_ = float(sig[i5[0]]), float(sig[i90[0]])
    f, e = float(sig[i90[-1]]), float(sig[i5[-1]])
    rise, fall = max(b_ - a, step), max(e - f, step)

    def s012(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        inside = (v > 0.0) & (v < 1.0)
        vc = np.clip(v, 0.0, 1.0)
        d1 = np.where(inside, 30.0 * vc**2 * (vc - 1.0) ** 2, 0.0)
        d2 = np.where(inside, 60.0 * vc * (vc - 1.0) * (2.0 * vc - 1.0), 0.0)
        return smoothstep(vc), d1, d2

    u, u1, u2 = s012((sig - a) / rise)
    w, w1, w2 = s012((e - sig) / fall)
    beta = u * w
    beta1 = u1 / rise * w - u * w1 / fall
    beta2 = u2 / rise**2 * w - 2.0 * u1 * w1 / (rise * fall) + u * w2 / fall**2
    return beta, beta1, beta2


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
