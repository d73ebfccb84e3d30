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

Generalisation lives in :mod:`reflexd.skills.generalize`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from reflexd.skills.dmp import DMP
from reflexd.skills.fuzzy import RuleBase, level_widths
from reflexd.skills.reactive import LearningCurvePoint, ReactiveBasis, fit_reactive, forcing_of_deviation

__all__ = [
    "Demo",
    "LearnConfig",
    "Skill",
    "learn_skill",
    "DEFAULT_STRATEGY_MAP",
    "INPUT_NAMES",
]

#: Direction label -> strategy value (the paper's centres 0, 0.8, 1).
DEFAULT_STRATEGY_MAP = {"right": 0.0, "forward": 0.8, "left": 1.0}
INPUT_NAMES = ("distance", "height", "strategy")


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
    """Learning parameters (see :mod:`dmp`, :mod:`reactive`, :mod:`fuzzy`).

    ``width_factor`` is the fuzzy sets' ``w_f`` of
    :func:`reflexd.skills.fuzzy.level_widths`: each side of a set is ``w_f``
    times the gap to the neighbouring demonstrated level on that side.
    """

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
    width_factor: float = 0.45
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


# ---------------------------------------------------------------------------
# geometry


def crossing_time(xp: np.ndarray, p_o: float, h: float) -> float:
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
    # sign of D that eq. (3) gives, +D (v^N - v); the paper prints -D.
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
        dF = forcing_of_deviation(dev, h_d, dmp.K, dmp.D, w)
        dF[:, 0] = 0.0
        p_o, y_o = fr.to_task(np.array([d.obstacle_xyh_m[0], d.obstacle_xyh_m[1], 0.0]))[:2]
        p_o = float(p_o)
        t_obs = crossing_time(xo[:, 0], p_o, h_d)
        per_demo.append(dict(
            demo=d, sigma=np.arange(n) * h_d - t_obs, dF=dF, tau=tau, dev=dev[:, 1:3],
            inputs=(p_o / fr.length, float(d.obstacle_xyh_m[2]), float(d.strategy)),
            lateral=float(y_o), clearance=_box_clearance(d.x_m, d.obstacle_xyh_m, d.obstacle_size_m),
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
    lateral = np.zeros(len(names))
    for k, name in enumerate(names):
        group = [pd for pd in per_demo if pd["demo"].condition == name]
        for pd in group:
            for c in range(4):
                targets[k, :, c] += np.interp(sigma, pd["sigma"], pd["dF"][:, c], left=0.0, right=0.0)
        targets[k] /= len(group)
        inputs[k] = np.mean([pd["inputs"] for pd in group], axis=0)
        ratio[k] = np.mean([pd["tau"] for pd in group]) / tau0
        lateral[k] = np.mean([pd["lateral"] for pd in group])

    basis = ReactiveBasis(float(s_lo), float(s_hi), config.react_kernels, config.normalise)
    fit = fit_reactive(sigma, targets, basis, dmp.zoh(h), group_size=config.group_size,
                       max_groups=config.max_groups, tol_m=config.tol_m, ridge=config.ridge,
                       rank=config.rank, energy=config.energy, seed=config.seed)

    # Step 3: fuzzy rules, one per class (eq. 29), centred on the class inputs,
    # two-sided widths from the gaps between the demonstrated levels of each
    # input (reflexd.skills.fuzzy.level_widths): crossovers at the midpoints,
    # the matching class dominant at its own condition.
    sides = [level_widths(inputs[:, i], config.width_factor) for i in range(3)]
    rules = RuleBase(list(INPUT_NAMES), inputs, np.column_stack([b for b, _ in sides]),
                     rule_names=names, input_kinds=("path_fraction", "absolute", "strategy"),
                     widths_above=np.column_stack([a for _, a in sides]))
    ranges = {n: (float(inputs[:, i].min()), float(inputs[:, i].max()))
              for i, n in enumerate(INPUT_NAMES)}
    size = float(np.mean([d.obstacle_size_m for d in reactive]))
    return Skill(dmp, stiff, fit.basis, names, np.ascontiguousarray(fit.class_weights), ratio,
                 rules, ranges,
                 tuple(config.board_size_m), dict(strategy_map or DEFAULT_STRATEGY_MAP),
                 fit.curve, fit.ranks, fit.style_coefficients, size,
                 dict(provenance or {}) | {
                     "distance_margin": config.distance_margin,
                     # where the demonstrated obstacles stood beside the path (per
                     # class, task frame y', m) and the least clearance a
                     # demonstrated reaction kept from its box (m): generalisation
                     # places reactions relative to the obstacle and leaves the
                     # path alone when it already keeps that much
                     "obstacle_lateral_m": lateral.tolist(),
                     "reaction_reach_m": float(min(pd["clearance"] for pd in per_demo)),
                 })


def _box_clearance(x_m: np.ndarray, xyh_m: np.ndarray, size_m: float) -> float:
    """Least Euclidean distance (m) from the points x_m (T, 3) to the box of
    footprint side ``size_m`` centred at xyh_m[:2], standing on the board up to
    height xyh_m[2]."""
    lo = np.array([xyh_m[0] - size_m / 2, xyh_m[1] - size_m / 2, 0.0])
    hi = np.array([xyh_m[0] + size_m / 2, xyh_m[1] + size_m / 2, xyh_m[2]])
    d = np.maximum(np.maximum(lo - x_m, 0.0), x_m - hi)
    return float(np.sqrt(np.sum(d * d, axis=1)).min())
