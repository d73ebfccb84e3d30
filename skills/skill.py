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

**Batch and incremental learning compute the same thing.** :func:`learn_skill`
reduces the reactive demonstrations to sums (:class:`LearningStatistics`: per
class the forcing targets on the sigma grid, the fuzzy inputs, durations and
obstacle positions, with counts; the min clearance; the union of the reaction
spans as min/max) and fits from the sums alone; :func:`update_skill` adds new
demonstrations to the stored sums and fits the same way, keeping the stored
enhancement groups. What cannot be composed is refused by the update:
ordinary demonstrations (they define the DMPs every reaction is measured
from) and reactions that would change the reaction window (the basis's
domain). The grid step is the ordinary demonstrations' (median
``1 / (T - 1)``), so new reactive demonstrations cannot change it either.
"""

from __future__ import annotations

import copy
import dataclasses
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
    "update_skill",
    "ClassStatistics",
    "LearningStatistics",
    "reaction_span",
    "reaction_window",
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

    ``onset_frac``: a reactive demonstration's reaction span is where its
    path deviates from the ordinary skill by more than this fraction of its
    own largest deviation (and 1 mm), :func:`reaction_span`. Each
    demonstration's own threshold keeps the span independent of the others
    (composable); 0.1 gives the synthetic Table I set a window as tight as
    5 % of the set's largest deviation did (a 5 % threshold of each
    demonstration's own deviation follows the demonstrator's ordinary
    variability far into the approach and the retreat).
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
    onset_frac: float = 0.1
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
    #: the composable sums an update continues from; None for a skill file
    #: from an earlier reflexd (it loads and runs, but cannot be updated)
    learning: LearningStatistics | None = None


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
# learning statistics: what an update needs to continue a learned skill


@dataclass
class ClassStatistics:
    """Sums over the demonstrations of one reactive class (all composable:
    adding a demonstration adds to each sum).

    Attributes:
        name: the class (condition) name.
        count: demonstrations summed.
        target_sum: (N, 4) sum of the forcing targets Delta f^Tar on the
            skill's sigma grid (x', y', z' in task-frame metres per unit
            normalised time squared, stiffness); the class mean is
            ``target_sum / count``.
        input_sum: (3,) sum of the fuzzy inputs (distance fraction, height m,
            strategy).
        duration_sum_s: sum of the demonstrations' durations, s.
        lateral_sum_m: sum of the obstacles' task-frame y', m.
    """

    name: str
    count: int
    target_sum: np.ndarray
    input_sum: np.ndarray
    duration_sum_s: float
    lateral_sum_m: float


@dataclass
class LearningStatistics:
    """Everything :func:`update_skill` needs to continue a learned skill
    exactly as a batch :func:`learn_skill` on all the demonstrations would.

    Attributes:
        config: the :class:`LearnConfig` of the first learn, reused by every
            update.
        grid_step: step h of the sigma grid (normalised time): the median
            ``1 / (T - 1)`` of the *ordinary* demonstrations, which an update
            cannot change.
        span: (lo, hi) union over the reactive demonstrations of the sigma
            span where each deviates from the ordinary skill by more than its
            own threshold (:func:`reaction_span`): min of the starts, max of
            the ends.
        extent: (lo, hi) min over the demonstrations of their first sigma,
            max of their last: the window never reaches beyond the data.
        classes: per-class sums, in class-name order.
        reaction_reach_m: least clearance any demonstrated reaction kept
            from its box, m (a min: composable).
        obstacle_size_sum_m: sum of the demonstrated obstacles' footprint
            sides, m, over ``reactive_count`` demonstrations.
        reactive_count: reactive demonstrations learned in all.
    """

    config: LearnConfig
    grid_step: float
    span: tuple[float, float]
    extent: tuple[float, float]
    classes: list[ClassStatistics]
    reaction_reach_m: float
    obstacle_size_sum_m: float
    reactive_count: int

    def copy(self) -> LearningStatistics:
        """An independent copy (the arrays copied, the frozen config shared)."""
        return dataclasses.replace(self, classes=[dataclasses.replace(
            c, target_sum=c.target_sum.copy(), input_sum=c.input_sum.copy()) for c in self.classes])

    def window(self) -> tuple[float, float]:
        """(sigma_lo, sigma_hi) of the reactive basis (:func:`reaction_window`)."""
        return reaction_window(self.span, self.extent)

    def sigma(self) -> np.ndarray:
        """(N,) the sigma grid the targets are summed on."""
        s_lo, s_hi = self.window()
        return np.arange(s_lo, s_hi + 0.5 * self.grid_step, self.grid_step)


def reaction_window(span: tuple[float, float], extent: tuple[float, float],
                    gate_frac: float | None = None) -> tuple[float, float]:
    """The reactive basis's window from the union of the reaction spans.

    The span ``(lo, hi)`` is widened so that the basis's gate ramps
    (``gate_frac`` of the window at each end, by default ReactiveBasis's) lie
    outside it, then clamped to ``extent``, the sigma range the demonstrations
    cover. A function of four mins and maxes, so adding demonstrations changes
    the window exactly when it changes one of them where it binds.
    """
    if gate_frac is None:
        gate_frac = ReactiveBasis.__dataclass_fields__["gate_frac"].default
    lo, hi = span
    width = (hi - lo) / (1 - 2 * gate_frac)
    return (max(lo - gate_frac * width, extent[0]), min(hi + gate_frac * width, extent[1]))


@dataclass
class _Sample:
    """One reactive demonstration measured against the ordinary skill."""

    demo: Demo
    sigma: np.ndarray  # (T,) obstacle-relative phase of its samples
    dF: np.ndarray  # (T, 4) forcing target
    tau: float
    span: tuple[float, float] | None  # sigma span of its reaction; None: no deviation
    inputs: tuple[float, float, float]
    lateral: float
    clearance: float


def reaction_span(sigma: np.ndarray, dev: np.ndarray, onset_frac: float) -> tuple[float, float] | None:
    """(first, last) sigma where one demonstration's lateral or vertical
    deviation ``dev`` (T, 2) exceeds ``onset_frac`` of its own largest
    deviation and 1 mm; None when it never does.

    The threshold is the demonstration's own, not the set's: a span then does
    not depend on the other demonstrations, so the union of the spans (min,
    max) is the same whether demonstrations are learned together or added
    later. Measured on positions, not on forcing targets: second derivatives
    of recorded paths carry sensor noise of several percent of the reaction's
    forcing everywhere.
    """
    thr = max(1e-3, onset_frac * float(np.abs(dev).max()))
    sig = np.nonzero(np.any(np.abs(dev) > thr, axis=1))[0]
    if sig.size == 0:
        return None
    return float(sigma[sig[0]]), float(sigma[sig[-1]])


# ---------------------------------------------------------------------------
# learning


def learn_skill(demos: Sequence[Demo], config: LearnConfig = LearnConfig(),
                strategy_map: dict[str, float] | None = None,
                provenance: dict | None = None) -> Skill:
    """Learn a skill from demonstrations (ordinary ones and reactive classes).

    Steps: the ordinary and stiffness DMPs (:func:`_fit_ordinary`), each
    reactive demonstration measured against them (:func:`_measure`), the
    composable statistics of all of them (:func:`_statistics`), and the
    reactive styles and fuzzy rules from the statistics
    (:func:`_skill_from_statistics`, which :func:`update_skill` shares). The
    statistics are kept in ``Skill.learning``.

    Raises ValueError if there is no ordinary demonstration, no reactive one, or
    a demonstration is malformed.
    """
    ordinary = [d for d in demos if d.condition == "ordinary"]
    reactive = [d for d in demos if d.condition != "ordinary"]
    if not ordinary:
        raise ValueError("learning needs at least one ordinary demonstration (no obstacle)")
    if not reactive:
        raise ValueError("learning needs at least one reactive demonstration (with an obstacle)")
    _check_reactive(reactive)
    dmp, stiff = _fit_ordinary(ordinary, config)
    samples = [_measure(d, dmp, stiff, config.onset_frac) for d in reactive]
    spans = [s.span for s in samples if s.span is not None]
    if not spans:
        raise ValueError("the reactive demonstrations do not deviate from the ordinary skill")
    h = float(np.median([1.0 / (d.t_s.shape[0] - 1) for d in ordinary]))
    stats = LearningStatistics(
        config, h, (min(lo for lo, _ in spans), max(hi for _, hi in spans)),
        (min(float(s.sigma[0]) for s in samples), max(float(s.sigma[-1]) for s in samples)),
        [], np.inf, 0.0, 0)
    _accumulate(stats, samples)
    s_lo, s_hi = stats.window()
    basis = ReactiveBasis(float(s_lo), float(s_hi), config.react_kernels, config.normalise)
    return _skill_from_statistics(dmp, stiff, stats, basis, keep_groups=False,
                                  strategy_map=dict(strategy_map or DEFAULT_STRATEGY_MAP),
                                  provenance=dict(provenance or {}))


def _check_reactive(reactive: Sequence[Demo]) -> None:
    for d in reactive:
        if d.obstacle_xyh_m is None or d.strategy is None:
            raise ValueError(f"reactive demonstration {d.trial_id!r} lacks an obstacle or strategy")


def _fit_ordinary(ordinary: Sequence[Demo], config: LearnConfig) -> tuple[DMP, DMP]:
    """Step 1: the ordinary skills (position in the task frame, stiffness
    absolute), nominal duration the mean of the demonstrations'."""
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
    return dmp, stiff


def _measure(d: Demo, dmp: DMP, stiff: DMP, onset_frac: float = LearnConfig.onset_frac) -> _Sample:
    """Step 2 for one demonstration: its reactive target (eq. 23) on the
    obstacle-relative phase.

    The reaction is re-timed onto the ordinary skill's progress along the
    path: its lateral, vertical and stiffness values are taken as functions
    of the along-path coordinate p and read at p_ord(t~), the ordinary
    reference's coordinate at the same normalised time. The reaction's shape
    in space is kept exactly, its timing becomes the ordinary one, and the
    along-path channel carries no reactive forcing. (Comparing the trials in
    their own normalised time instead would turn the demonstrator's slowdown
    into an along-path "deviation" spanning the whole movement, which places
    the blended reaction early.) The slowdown itself survives as the class's
    duration ratio, a uniform time scaling that leaves the path unchanged.
    Delta f = Delta'' + D Delta' + K Delta in normalised time: eq. (23) with
    the sign of D that eq. (3) gives, +D (v^N - v); the paper prints -D.
    """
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
    assert d.obstacle_xyh_m is not None and d.strategy is not None
    p_o, y_o = fr.to_task(np.array([d.obstacle_xyh_m[0], d.obstacle_xyh_m[1], 0.0]))[:2]
    p_o = float(p_o)
    sigma = np.arange(n) * h_d - crossing_time(xo[:, 0], p_o, h_d)
    return _Sample(d, sigma, dF, tau, reaction_span(sigma, dev[:, 1:3], onset_frac),
                   (p_o / fr.length, float(d.obstacle_xyh_m[2]), float(d.strategy)),
                   float(y_o), _box_clearance(d.x_m, d.obstacle_xyh_m, d.obstacle_size_m))


def _accumulate(stats: LearningStatistics, samples: Sequence[_Sample]) -> None:
    """Add the samples to the statistics in place, one after the other in the
    given order (so a batch learn and a learn followed by an update add the
    same numbers in the same order), creating classes as they appear (kept
    in name order). The span and extent are the caller's: they decide the
    grid, which must not change here."""
    sigma = stats.sigma()
    by_name = {c.name: c for c in stats.classes}
    for s in samples:
        name = s.demo.condition
        c = by_name.get(name)
        if c is None:
            c = by_name[name] = ClassStatistics(name, 0, np.zeros((sigma.shape[0], 4)),
                                                np.zeros(3), 0.0, 0.0)
        for a in range(4):
            c.target_sum[:, a] += np.interp(sigma, s.sigma, s.dF[:, a], left=0.0, right=0.0)
        c.input_sum += np.asarray(s.inputs)
        c.duration_sum_s += s.tau
        c.lateral_sum_m += s.lateral
        c.count += 1
        stats.reaction_reach_m = min(stats.reaction_reach_m, s.clearance)
        stats.obstacle_size_sum_m += float(s.demo.obstacle_size_m)
        stats.reactive_count += 1
    stats.classes = [by_name[n] for n in sorted(by_name)]


def _skill_from_statistics(dmp: DMP, stiff: DMP, stats: LearningStatistics, basis: ReactiveBasis,
                           *, keep_groups: bool, strategy_map: dict[str, float],
                           provenance: dict) -> Skill:
    """Steps 2 (the fit) and 3 (the rules) from the statistics alone: the
    class-mean targets, inputs, duration ratios and obstacle positions are
    the sums over the counts. ``keep_groups`` is :func:`fit_reactive`'s."""
    cfg = stats.config
    sigma = stats.sigma()
    names = [c.name for c in stats.classes]
    targets = np.stack([c.target_sum / c.count for c in stats.classes])
    inputs = np.stack([c.input_sum / c.count for c in stats.classes])
    ratio = np.array([c.duration_sum_s / c.count for c in stats.classes]) / dmp.duration_s
    lateral = np.array([c.lateral_sum_m / c.count for c in stats.classes])
    fit = fit_reactive(sigma, targets, basis, dmp.zoh(stats.grid_step), group_size=cfg.group_size,
                       max_groups=cfg.max_groups, tol_m=cfg.tol_m, ridge=cfg.ridge,
                       rank=cfg.rank, energy=cfg.energy, seed=cfg.seed, keep_groups=keep_groups)

    # Step 3: fuzzy rules, one per class (eq. 29), centred on the class inputs,
    # two-sided widths from the gaps between the demonstrated levels of each
    # input (reflexd.skills.fuzzy.level_widths): crossovers at the midpoints,
    # the matching class dominant at its own condition.
    sides = [level_widths(inputs[:, i], cfg.width_factor) for i in range(3)]
    rules = RuleBase(list(INPUT_NAMES), inputs, np.column_stack([b for b, _ in sides]),
                     rule_names=names, input_kinds=("path_fraction", "absolute", "strategy"),
                     widths_above=np.column_stack([a for _, a in sides]))
    ranges = {n: (float(inputs[:, i].min()), float(inputs[:, i].max()))
              for i, n in enumerate(INPUT_NAMES)}
    size = stats.obstacle_size_sum_m / stats.reactive_count
    return Skill(dmp, stiff, fit.basis, names, np.ascontiguousarray(fit.class_weights), ratio,
                 rules, ranges, tuple(cfg.board_size_m), strategy_map,
                 fit.curve, fit.ranks, fit.style_coefficients, size,
                 provenance | {
                     "distance_margin": cfg.distance_margin,
                     # where the demonstrated obstacles stood beside the path (per
                     # class, task frame y', m) and the least clearance a
                     # demonstrated reaction kept from its box (m): generalisation
                     # places reactions relative to the obstacle and leaves the
                     # path alone when it already keeps that much
                     "obstacle_lateral_m": lateral.tolist(),
                     "reaction_reach_m": float(stats.reaction_reach_m),
                 }, learning=stats)


# ---------------------------------------------------------------------------
# incremental update


def update_skill(skill: Skill, demos: Sequence[Demo], *, record: dict | None = None) -> Skill:
    """A learned skill with more reactive demonstrations: new classes, or more
    demonstrations of known ones, without refitting what was learned.

    The result equals :func:`learn_skill` on all the demonstrations (the
    first learn's and these, in that order) with the first learn's
    :class:`LearnConfig`, up to rounding: the new demonstrations are measured
    against the stored ordinary and stiffness DMPs and added to the stored
    sums (``skill.learning``); the styles (SVD per channel) are recomputed
    from the class means; the stored enhancement groups are kept and the
    stopping rule re-walks them on the new targets, continuing or truncating
    where a batch fit would (:func:`fit_reactive` with ``keep_groups``); the
    rules and ranges follow from the class inputs.

    ``skill.curve`` keeps its points and gets this fit's, marked with
    ``update`` = the update's number (1 for the first); each point is the fit
    with ``groups`` groups, evaluated on the class-mean targets of every
    demonstration learned up to that update. ``provenance["updates"]`` gets
    one entry: ``record`` (e.g. recordings and time) with the trials, the
    classes added and extended and the groups before and after.

    Does not change ``skill``; the result shares its ordinary and stiffness
    DMPs (an update never changes them; copying their caches would cost more
    than the rest of a small update).

    Raises ValueError, naming what to do, when ``skill`` has no learning
    statistics (a skill file from an earlier reflexd), ``demos`` is empty,
    holds an ordinary demonstration (it would change the ordinary DMPs every
    reaction is measured from), or a reaction would change the learned
    window (the reactive basis's domain): each of these needs a batch relearn.
    """
    stats = skill.learning
    if stats is None:
        raise ValueError("the skill has no learning statistics (it was written by an earlier "
                         "reflexd): an update needs them; relearn in batch (reflexd learn with all "
                         "the recordings, without --update)")
    if not demos:
        raise ValueError("nothing to update: no demonstrations given")
    ordinary = [d.trial_id or "?" for d in demos if d.condition == "ordinary"]
    if ordinary:
        raise ValueError(
            f"ordinary demonstrations cannot be added by an update ({', '.join(ordinary)}): they "
            "define the ordinary and stiffness DMPs every reaction is measured from, so every "
            "learned reaction would change; relearn in batch with all the recordings")
    _check_reactive(demos)
    samples = [_measure(d, skill.ordinary, skill.stiffness, stats.config.onset_frac) for d in demos]
    _check_window(stats, samples, skill.ordinary.duration_s)
    new = stats.copy()
    _accumulate(new, samples)
    basis = ReactiveBasis.from_dict(skill.basis.to_dict())
    before = {c.name: c.count for c in stats.classes}
    out = _skill_from_statistics(
        skill.ordinary, skill.stiffness, new, basis,
        keep_groups=True, strategy_map=dict(skill.strategy_map),
        provenance=copy.deepcopy(skill.provenance))
    updates = list(out.provenance.get("updates", []))
    n = len(updates) + 1
    out.curve = list(skill.curve) + [dataclasses.replace(p, update=n) for p in out.curve]
    updates.append(dict(record or {}) | {
        "trials": [d.trial_id for d in demos],
        "classes_added": sorted({d.condition for d in demos} - set(before)),
        "classes_extended": sorted({d.condition for d in demos} & set(before)),
        "groups_before": len(skill.basis.groups),
        "groups_after": len(out.basis.groups),
    })
    out.provenance["updates"] = updates
    out.emg = copy.deepcopy(skill.emg)
    return out


def _check_window(stats: LearningStatistics, samples: Sequence[_Sample], tau0_s: float) -> None:
    """Refuse samples that would change the learned reaction window (naming
    each such trial and how far it would move the window's ends, in units of
    tau and in ms at the nominal duration)."""
    old = stats.window()

    def merged(group: Sequence[_Sample]) -> tuple[float, float]:
        spans = [stats.span] + [s.span for s in group if s.span is not None]
        return reaction_window(
            (min(a for a, _ in spans), max(b for _, b in spans)),
            (min([stats.extent[0]] + [float(s.sigma[0]) for s in group]),
             max([stats.extent[1]] + [float(s.sigma[-1]) for s in group])))

    if merged(samples) == old:
        return
    moves = []
    for s in samples:
        lo, hi = merged([s])
        if (lo, hi) != old:
            moves.append(f"{s.demo.trial_id or '?'} would move its start by {lo - old[0]:+.4f} "
                         f"({(lo - old[0]) * tau0_s * 1e3:+.0f} ms) and its end by {hi - old[1]:+.4f} "
                         f"({(hi - old[1]) * tau0_s * 1e3:+.0f} ms)")
    if not moves:
        moves.append("the demonstrations together would move it")
    raise ValueError(
        f"the reaction window [{old[0]:.4f}, {old[1]:.4f}] (phase from the obstacle, units of "
        f"the movement's duration; the domain of the reactive basis) would change: "
        + "; ".join(moves) + ". A different window is a different basis: relearn in batch "
        "with all the recordings")


def _box_clearance(x_m: np.ndarray, xyh_m: np.ndarray, size_m: float) -> float:
    """Least Euclidean distance (m) from the points x_m (T, 3) to the box of
    footprint side ``size_m`` centred at xyh_m[:2], standing on the board up to
    height xyh_m[2]."""
    lo = np.array([xyh_m[0] - size_m / 2, xyh_m[1] - size_m / 2, 0.0])
    hi = np.array([xyh_m[0] + size_m / 2, xyh_m[1] + size_m / 2, xyh_m[2]])
    d = np.maximum(np.maximum(lo - x_m, 0.0), x_m - hi)
    return float(np.sqrt(np.sum(d * d, axis=1)).min())
