"""The whole skill: ordinary DMP, stiffness DMP, reactive styles and the fuzzy
rules that blend them — learning (paper Steps 1-3) and generalisation (eqs.
29-36) to a new start, goal, obstacle and strategy.

Inputs of the fuzzy system (the paper's t1, t2, t3):

* ``distance``: the obstacle's along-path coordinate as a *fraction of the path
  length* (eq. 34's rescaling: 8 cm is far on a 10 cm path and near on a 1 m
  one);
* ``height``: the obstacle's height in metres (absolute; Remark 4);
* ``strategy``: the demonstrator's direction, dimensionless (absolute), by
  default right = 0, forward = 0.8, left = 1 (the paper's centres).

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

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .dmp import DMP, DMPStepper, smooth_derivatives
from .fuzzy import RuleBase
from .reactive import LearningCurvePoint, ReactiveBasis, fit_reactive

__all__ = [
    "Demo",
    "LearnConfig",
    "Skill",
    "Generalized",
    "GeneralizationError",
    "learn_skill",
    "generalize",
    "box_clearance",
    "DEFAULT_STRATEGY_MAP",
]

#: Direction label -> strategy value (the paper's centres 0, 0.8, 1).
DEFAULT_STRATEGY_MAP = {"right": 0.0, "forward": 0.8, "left": 1.0}
INPUT_NAMES = ("distance", "height", "strategy")


class GeneralizationError(ValueError):
    """A task the skill cannot generalise to (outside the demonstrated range,
    off the board, or no clearance); the message says which input and why."""


@dataclass(frozen=True)
class Demo:
    """One demonstration as the learner needs it (cut to the movement).

    Attributes:
        t_s: (T,) evenly spaced times, s.
        x_m: (T, 3) tool position in the board frame, m.
        stiffness: (T,) stiffness factor X^sf from the EMG (dimensionless).
        condition: "ordinary" or the class name (e.g. "long/tall/left").
        obstacle_xyh_m: (3,) obstacle footprint centre x, y and height, m; None
            for ordinary demonstrations.
        obstacle_size_m: side of the obstacle's square footprint, m.
        strategy: the direction as a number (see DEFAULT_STRATEGY_MAP).
        trial_id: name of the source trial.
    """

    t_s: np.ndarray
    x_m: np.ndarray
    stiffness: np.ndarray
    condition: str
    obstacle_xyh_m: np.ndarray | None = None
    obstacle_size_m: float = 0.02
    strategy: float | None = None
    trial_id: str = ""


@dataclass(frozen=True)
class LearnConfig:
    """Learning parameters (see :mod:`dmp`, :mod:`reactive`)."""

    n_basis: int = 50
    react_kernels: int = 12
    normalise: str = "rbf"
    group_size: int = 10
    max_groups: int = 20
    tol_m: float = 3e-4
    ridge: float = 1e-8
    rank: int | None = None
    energy: float = 0.999
    seed: int = 0
    width_factor: float = 0.6
    onset_frac: float = 0.05
    board_size_m: tuple[float, float] = (0.21, 0.13)
    distance_margin: float = 0.25


@dataclass
class Skill:
    """A learned skill (see :mod:`reflexd.skills.skillfile` for its file)."""

    ordinary: DMP
    stiffness: DMP
    basis: ReactiveBasis
    class_names: list[str]
    class_weights: np.ndarray  # (K, n_columns, 4): x', y', z', stiffness
    duration_ratio: np.ndarray  # (K,)
    rules: RuleBase
    ranges: dict[str, tuple[float, float]]
    board_size_m: tuple[float, float]
    strategy_map: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_STRATEGY_MAP))
    curve: list[LearningCurvePoint] = field(default_factory=list)
    ranks: list[int] = field(default_factory=list)
    style_coefficients: list[np.ndarray] = field(default_factory=list)
    obstacle_size_m: float = 0.02
    provenance: dict = field(default_factory=dict)
    emg: dict = field(default_factory=dict)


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


# ---------------------------------------------------------------------------
# geometry


def box_clearance(p: np.ndarray, box_min: np.ndarray, box_max: np.ndarray) -> np.ndarray:
    """Euclidean distance from points p (..., 3) to an axis-aligned box (0 inside)."""
    d = np.maximum(np.maximum(box_min - p, 0.0), p - box_max)
    return np.sqrt(np.sum(d * d, axis=-1))


def _obstacle_box(xyh: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    h = size / 2
    return (np.array([xyh[0] - h, xyh[1] - h, 0.0]), np.array([xyh[0] + h, xyh[1] + h, xyh[2]]))


def _crossing_time(xp: np.ndarray, p_o: float, h: float) -> float:
    """Normalised time at which the along-path coordinate xp (T,) first reaches p_o."""
    idx = int(np.searchsorted(np.maximum.accumulate(xp), p_o))
    if idx <= 0:
        return 0.0
    if idx >= xp.shape[0]:
        return (xp.shape[0] - 1) * h
    a, b = xp[idx - 1], xp[idx]
    frac = 0.0 if b == a else (p_o - a) / (b - a)
    return (idx - 1 + frac) * h


# ---------------------------------------------------------------------------
# learning


def learn_skill(demos: Sequence[Demo], config: LearnConfig = LearnConfig(),
                strategy_map: dict[str, float] | None = None,
                provenance: dict | None = None) -> Skill:
    """Learn a skill from demonstrations (ordinary ones and reactive classes).

    Raises ValueError if there is no ordinary demonstration, no reactive one, or
    a demonstration is malformed.
    """
    ordinary = [d for d in demos if d.condition == "ordinary"]
    reactive = [d for d in demos if d.condition != "ordinary"]
    if not ordinary:
        raise ValueError("learning needs at least one ordinary demonstration (no obstacle)")
    if not reactive:
        raise ValueError("learning needs at least one reactive demonstration (with an obstacle)")
    for d in reactive:
        if d.obstacle_xyh_m is None or d.strategy is None:
            raise ValueError(f"reactive demonstration {d.trial_id!r} lacks an obstacle or strategy")

    # Step 1: ordinary skills (position in the task frame, stiffness absolute)
    dmp = DMP(config.n_basis).fit_many([(d.t_s, d.x_m) for d in ordinary])
    stiff = DMP(config.n_basis, scaling="absolute").fit_many(
        [(d.t_s, d.stiffness[:, None]) for d in ordinary])
    durations = np.array([d.t_s[-1] - d.t_s[0] for d in ordinary])
    tau0 = float(durations.mean())
    for m in (dmp, stiff):
        m.duration_s = tau0
    dmp.start = np.mean([d.x_m[0] for d in ordinary], axis=0)
    dmp.goal = np.mean([d.x_m[-1] for d in ordinary], axis=0)
    stiff.start = np.array([np.mean([d.stiffness[0] for d in ordinary])])
    stiff.goal = np.array([np.mean([d.stiffness[-1] for d in ordinary])])

    # Step 2: reactive targets (eq. 23) on the obstacle-relative phase.
    # Each reaction is re-timed onto the ordinary skill's progress along the
    # path: its lateral, vertical and stiffness values are taken as functions
    # of the along-path coordinate p and read at p_ord(t~), the ordinary
    # reference's coordinate at the same normalised time. The reaction's shape
    # in space is kept exactly, its timing becomes the ordinary one, and the
    # along-path channel carries no reactive forcing. (Comparing the trials in
    # their own normalised time instead would turn the demonstrator's slowdown
    # into an along-path "deviation" spanning the whole movement, which places
    # the blended reaction early.) The slowdown itself survives as the class's
    # duration ratio, a uniform time scaling that leaves the path unchanged.
    # Delta f = Delta'' + D Delta' + K Delta in normalised time: eq. (23) with the
    # sign of D corrected (subtracting (21) from (22) gives +D (v^N - v)).
    per_demo = []
    for d in reactive:
        fr = dmp.frame(d.x_m[0], d.x_m[-1])
        tau = float(d.t_s[-1] - d.t_s[0])
        n = d.t_s.shape[0]
        h_d = 1.0 / (n - 1)
        ro = dmp.rollout(d.x_m[0], d.x_m[-1], duration_s=1.0, dt_s=h_d)
        rk = stiff.rollout(stiff.start, stiff.goal, duration_s=1.0, dt_s=h_d)
        xo = fr.to_task(ro.x)
        xt = fr.to_task(d.x_m)
        p_n = np.maximum.accumulate(xt[:, 0])
        p_n = p_n + np.arange(n) * 1e-12  # strictly increasing for interpolation
        p_ord = np.clip(xo[:, 0], p_n[0], p_n[-1])
        lat = np.interp(p_ord, p_n, xt[:, 1]) - xo[:, 1]
        ver = np.interp(p_ord, p_n, xt[:, 2]) - xo[:, 2]
        stf = np.interp(p_ord, p_n, d.stiffness) - rk.x[:, 0]
        dev = np.column_stack([np.zeros(n), lat, ver, stf])
        w = max(5, int(round(dmp.sg_window_s / tau / h_d)) | 1)
        y, yd, ydd = smooth_derivatives(dev, h_d, w)
        dF = ydd + dmp.D * yd + dmp.K * y
        dF[:, 0] = 0.0
        p_o = float(fr.to_task(np.array([d.obstacle_xyh_m[0], d.obstacle_xyh_m[1], 0.0]))[0])
        t_obs = _crossing_time(xo[:, 0], p_o, h_d)
        per_demo.append(dict(
            demo=d, sigma=np.arange(n) * h_d - t_obs, dF=dF, tau=tau, dev=dev[:, 1:3],
            inputs=(p_o / fr.length, float(d.obstacle_xyh_m[2]), float(d.strategy)),
        ))

    # Reaction window: where the lateral or vertical path deviation of any
    # demonstration from the ordinary skill exceeds onset_frac of the largest
    # deviation (at least 1 mm). Measured on positions, not on forcing targets:
    # second derivatives of recorded paths carry sensor noise of several
    # percent of the reaction's forcing everywhere. The gate ramps are added
    # outside this span.
    peak_dev = max(float(np.abs(pd["dev"]).max()) for pd in per_demo)
    thr = max(1e-3, config.onset_frac * peak_dev)
    lo, hi = np.inf, -np.inf
    for pd in per_demo:
        sig = np.nonzero(np.any(np.abs(pd["dev"]) > thr, axis=1))[0]
        if sig.size == 0:
            continue
        lo = min(lo, pd["sigma"][sig[0]])
        hi = max(hi, pd["sigma"][sig[-1]])
    if not np.isfinite(lo):
        raise ValueError("the reactive demonstrations do not deviate from the ordinary skill")
    gate_frac = ReactiveBasis.__dataclass_fields__["gate_frac"].default
    width = (hi - lo) / (1 - 2 * gate_frac)
    s_lo = max(lo - gate_frac * width, min(pd["sigma"][0] for pd in per_demo))
    s_hi = min(hi + gate_frac * width, max(pd["sigma"][-1] for pd in per_demo))
    h = float(np.median([1.0 / (len(pd["sigma"]) - 1) for pd in per_demo]))
    sigma = np.arange(s_lo, s_hi + 0.5 * h, h)

    names = sorted({pd["demo"].condition for pd in per_demo})
    targets = np.zeros((len(names), sigma.shape[0], 4))
    inputs = np.zeros((len(names), 3))
    ratio = np.zeros(len(names))
    for k, name in enumerate(names):
        group = [pd for pd in per_demo if pd["demo"].condition == name]
        for pd in group:
            for c in range(4):
                targets[k, :, c] += np.interp(sigma, pd["sigma"], pd["dF"][:, c], left=0.0, right=0.0)
        targets[k] /= len(group)
        inputs[k] = np.mean([pd["inputs"] for pd in group], axis=0)
        ratio[k] = np.mean([pd["tau"] for pd in group]) / tau0

    basis = ReactiveBasis(float(s_lo), float(s_hi), config.react_kernels, config.normalise)
    fit = fit_reactive(sigma, targets, basis, dmp.zoh(h), group_size=config.group_size,
                       max_groups=config.max_groups, tol_m=config.tol_m, ridge=config.ridge,
                       rank=config.rank, energy=config.energy, seed=config.seed)

    # Step 3: fuzzy rules, one per class (eq. 29), sets from the class inputs
    widths = np.column_stack([config.width_factor * _level_gaps(inputs[:, i]) for i in range(3)])
    rules = RuleBase(list(INPUT_NAMES), inputs, widths, rule_names=names,
                     input_kinds=("path_fraction", "absolute", "strategy"))
    ranges = {n: (float(inputs[:, i].min()), float(inputs[:, i].max()))
              for i, n in enumerate(INPUT_NAMES)}
    size = float(np.mean([d.obstacle_size_m for d in reactive]))
    return Skill(dmp, stiff, fit.basis, names, np.ascontiguousarray(fit.class_weights), ratio,
                 rules, ranges,
                 tuple(config.board_size_m), dict(strategy_map or DEFAULT_STRATEGY_MAP),
                 fit.curve, fit.ranks, fit.style_coefficients, size,
                 dict(provenance or {}) | {"distance_margin": config.distance_margin})


def _level_gaps(values: np.ndarray) -> np.ndarray:
    """Width basis of each rule's set on one input: the gap from its level to the
    nearest other level. Values closer than 10 % of the range are one level
    (trial-to-trial scatter of a demonstrated condition); a single level gets
    1.0 (the input does not discriminate). Per-set widths matter for unevenly
    spaced centres such as the paper's directions 0, 0.8, 1: one common width
    would let 'forward' take a third of the weight at 'left'."""
    v = np.asarray(values, dtype=float)
    order = np.sort(v)
    rng = order[-1] - order[0]
    if rng <= 0:
        return np.ones_like(v)
    splits = np.nonzero(np.diff(order) > 0.1 * rng)[0]
    groups = np.split(order, splits + 1)
    levels = np.array([g.mean() for g in groups])
    if levels.size == 1:
        return np.ones_like(v)
    out = np.empty_like(v)
    for k, x in enumerate(v):
        li = int(np.argmin(np.abs(levels - x)))
        others = np.delete(levels, li)
        out[k] = float(np.min(np.abs(others - levels[li])))
    return out


# ---------------------------------------------------------------------------
# generalisation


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
    t_obs = _crossing_time(fr.to_task(ro.x)[:, 0], p_o, h)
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
                       extra[:n].copy(), dF[:n, 3:4].copy(), dict(zip(INPUT_NAMES, map(float, x_in))))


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
    # lead (where its path deviation exceeds 0.5 mm) no longer fits before it,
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
    a = np.asarray(v, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise GeneralizationError(f"{name} must be 3 finite numbers (x, y, z) in metres, got {v!r}")
    return a
