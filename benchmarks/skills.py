"""Skills benchmark: reflexd.skills against peer libraries, side by side in one run.

Run it as::

    OPENBLAS_NUM_THREADS=1 python benchmarks/skills.py [--quick] [--json PATH]

It prints one Markdown table ``metric | reflexd | peer | peer_value | ratio``
(times in microseconds, errors in mm; ``ratio = peer_value / reflexd``, so a
ratio above 1 means reflexd is faster or more accurate), a few footnotes and
one line describing the machine and settings.

What is measured:

* **DMP** on one 3-D demonstration: 1000 samples over 2 s of a minimum-jerk
  reach (0.02, 0.03, 0) -> (0.20, 0.09, 0) m with a 2 cm lateral bow and a
  3 cm vertical lift, plus 0.02 mm of seeded Gaussian noise; 50 kernels.
  reflexd's :class:`reflexd.skills.dmp.DMP` against movement_primitives'
  ``DMP`` (execution_time 2 s, dt 2 ms): fitting (a fresh object each time, as
  a user would), a whole rollout, one online step, and the RMSE of each
  library's default rollout against the demonstration.
* **DMP on handwriting-like shapes** (``handwriting.py`` beside this file: the
  reach above, eleven cursive loops, a Lissajous figure, a sum of sinusoids, a
  cursive word and the word written twice, each 1000 samples over 2 s from
  rest to rest with the same noise): both libraries fitted with 50 kernels,
  the RMSE of each default rollout over the shape's bounding-box diagonal, in
  percent.
* **Fuzzy** blending of the paper's 12 rules against simpful, **incremental
  broad learning** against a batch re-solve and the **EMG** filter against
  scipy's ``sosfilt``: the functions of ``bench_fuzzy_emg.py`` and
  ``bench_bls.py`` beside this file.
* **Incremental learning** (``reflexd learn --update``) at Table I's scale: the
  65 trials of ``synthesize(trials_per_condition=5, seed=0)``; a skill learned
  from the 60 trials without the class long/tall/left (and read back from its
  file) gets that class's 5 trials by :func:`update_from_trials`, against a
  batch :func:`learn_from_trials` on all 65 with the skill's EMG calibration
  (the same calibration for every trial, so the two compute the same thing).
  Timed: the update (stiffness of the 5 new trials, their reactive targets,
  the refit from the stored statistics; the skill already loaded) and the
  batch learn (every trial's stiffness, both DMPs, every target, the fit; the
  trials already read). Compared: the largest class-weight difference over
  the largest batch weight, and the largest distance between the two skills'
  generalised paths (mm) on the paper scenario, a low obstacle with a right
  pass and an obstacle at the new class's demonstrated condition.
* **Generalisation**: one call of :func:`reflexd.skills.generalize.generalize` on
  the paper scenario, for a skill learned once from the synthetic
  demonstrator; and a second table of what generalisation produces
  (:func:`generalization_quality`, no timing): obstacles beside the
  demonstrated path at both demonstrated distances, lateral offsets of the
  box's centre from -50 to +50 mm, heights 2, 5 and 8 cm and strategies 0 to 1
  (least clearance, paths off the board, reactions to a box the ordinary path
  already clears by the reach, mirrored sides, refusals, the largest guard
  gain); the strategy scale on the paper scenario in steps of 0.1 (distinct
  neighbouring paths, monotone lateral position alongside the obstacle); the
  matching class's weight at each demonstrated condition.

Timing: ``time.perf_counter_ns`` around loops of many calls, after a warm-up;
the median over at least 7 repeats of the time per call. BLAS runs on one
thread (set below, before numpy is imported). ``--quick`` runs fewer calls;
``--json PATH`` also writes the raw numbers.
"""

from __future__ import annotations

import os

os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["OMP_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import argparse
import contextlib
import ctypes
import json
import platform
import statistics
import sys
import time
import types
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_bls  # from the benchmarks folder, put on sys.path above
import bench_fuzzy_emg
import handwriting

from reflexd.daemon.cli.progress import progress
from reflexd.daemon.recording.learn import learn_from_trials
from reflexd.daemon.recording.update import update_from_trials
from reflexd.sim_backend.demonstrator.trials import synthesize
from reflexd.skills.dmp import DMP
from reflexd.skills.emg_calibration import EmgCalibration
from reflexd.skills.frames import task_frame
from reflexd.skills.generalize import GeneralizationError, box_clearance, generalize
from reflexd.skills.skillfile import dumps_skill, loads_skill

DURATION_S = handwriting.DURATION_S
N_BASIS = 50
PEER_DT_S = 0.002
NOISE_M = handwriting.NOISE_M
MIN_REPEATS = 7


@dataclass(frozen=True)
class Settings:
    """Calls per timed loop and repeats; ``quick`` shrinks the loops."""

    quick: bool
    repeats: int
    fit_calls: int
    peer_fit_calls: int
    rollout_calls: int
    peer_rollout_calls: int
    steps: int
    peer_steps: int
    generalize_calls: int
    bls_repeats: int

    @classmethod
    def make(cls, quick: bool) -> Settings:
        if quick:
            return cls(True, MIN_REPEATS, 10, 4, 40, 1, 2000, 1000, 2, MIN_REPEATS)
        return cls(False, 15, 30, 10, 100, 3, 5000, 1000, 4, 15)


@dataclass(frozen=True)
class Row:
    """One table row; ``None`` prints as ``-``."""

    metric: str
    reflexd: float
    peer: str
    peer_value: float | None
    ratio: float | None
    fmt: str = "time"


# -- timing -------------------------------------------------------------------
def median_us_per_call(loop: Callable[[int], None], calls: int, repeats: int) -> float:
    """Median over ``repeats`` of the time per call of ``loop(calls)``, us.

    ``loop(n)`` makes ``n`` calls; one warm-up loop of ``calls`` runs first.
    """
    loop(calls)
    per_call = []
    for _ in range(max(repeats, MIN_REPEATS)):
        t0 = time.perf_counter_ns()
        loop(calls)
        per_call.append((time.perf_counter_ns() - t0) / calls)
    return statistics.median(per_call) / 1e3


def ratio(peer: float | None, ours: float) -> float | None:
    return None if peer is None or ours == 0 else peer / ours


# -- DMP ----------------------------------------------------------------------
def demonstration(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The 3-D demonstration: times (T,) and positions (T, 3), m (the "reach" shape)."""
    return handwriting.shape("reach", NOISE_M, seed)


def peer_dmp_class() -> tuple[type, str | None]:
    """movement_primitives' ``DMP`` and a note if it needed the fallback import.

    ``movement_primitives.dmp/__init__`` also imports the Cartesian DMPs, which
    need pytransform3d; without it the plain ``DMP`` is loaded from
    ``movement_primitives.dmp._dmp`` directly (the same class).
    """
    try:
        from movement_primitives.dmp import DMP as PeerDMP
        return PeerDMP, None
    except ModuleNotFoundError as exc:
        if exc.name != "pytransform3d":
            raise
    import movement_primitives

    pkg = types.ModuleType("movement_primitives.dmp")
    pkg.__path__ = [str(Path(movement_primitives.__file__).parent / "dmp")]
    sys.modules["movement_primitives.dmp"] = pkg
    from movement_primitives.dmp._dmp import DMP as PeerDMP
    return PeerDMP, ("pytransform3d is not installed, so `movement_primitives.dmp` does not "
                     "import; its `DMP` was loaded from `movement_primitives.dmp._dmp` (same class)")


def rmse_mm(a: np.ndarray, b: np.ndarray) -> float:
    """sqrt(mean_k |a_k - b_k|^2) over samples of 3-D points, in mm."""
    return 1e3 * float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def bench_dmp(cfg: Settings) -> dict:
    """Fit, rollout, online step and reproduction RMSE of both DMPs."""
    PeerDMP, import_note = peer_dmp_class()
    from movement_primitives.dmp._dmp import DEFAULT_DMP_STEP_FUNCTION

    t_s, x = demonstration()

    def peer_new():
        return PeerDMP(n_dims=3, execution_time=DURATION_S, dt=PEER_DT_S,
                       n_weights_per_dim=N_BASIS)

    def fit_ours(n: int) -> None:
        for _ in range(n):
            DMP(n_basis=N_BASIS).fit(t_s, x)

    def fit_peer(n: int) -> None:
        for _ in range(n):
            peer_new().imitate(t_s, x)

    def new_peer(n: int) -> None:
        for _ in range(n):
            peer_new()

    ours = DMP(n_basis=N_BASIS).fit(t_s, x)
    peer = peer_new()
    peer.imitate(t_s, x)
    peer.configure(start_y=x[0].copy(), goal_y=x[-1].copy())

    def rollout_ours(n: int) -> None:
        for _ in range(n):
            ours.rollout()

    def rollout_cold(n: int) -> None:  # first rollout of a just-fitted DMP (basis not cached)
        for _ in range(n):
            DMP(n_basis=N_BASIS).fit(t_s, x).rollout()

    def rollout_peer(n: int) -> None:
        for _ in range(n):
            peer.open_loop()

    stepper = ours.stepper()
    peer_episode = int(round(DURATION_S / PEER_DT_S))

    def step_ours(n: int) -> None:
        step = stepper.step
        left = n
        while left:
            stepper.reset()
            m = min(left, stepper.n_steps)
            for _ in range(m):
                step()
            left -= m

    def step_peer(n: int) -> None:
        step = peer.step
        left = n
        while left:
            peer.reset()
            y, yd = peer.current_y.copy(), peer.current_yd.copy()
            m = min(left, peer_episode)
            for _ in range(m):
                y, yd = step(y, yd)
            left -= m

    r = cfg.repeats
    fit_us = median_us_per_call(fit_ours, cfg.fit_calls, r)
    peer_fit_us = median_us_per_call(fit_peer, cfg.peer_fit_calls, r)
    peer_ctor_us = median_us_per_call(new_peer, cfg.fit_calls, r)
    rollout_us = median_us_per_call(rollout_ours, cfg.rollout_calls, r)
    fit_and_rollout_us = median_us_per_call(rollout_cold, cfg.fit_calls, r)
    peer_rollout_us = median_us_per_call(rollout_peer, cfg.peer_rollout_calls, r)
    step_us = median_us_per_call(step_ours, cfg.steps, r)
    peer_step_us = median_us_per_call(step_peer, cfg.peer_steps, r)

    ro = ours.rollout()
    if ro.x.shape != x.shape or not np.allclose(ro.t_s, t_s, rtol=0, atol=1e-9):
        raise AssertionError("reflexd's default rollout is not on the demonstration's times")
    T_peer, Y_peer = peer.open_loop()
    Y_on_demo = np.column_stack([np.interp(t_s, T_peer, Y_peer[:, k]) for k in range(3)])
    return {
        "fit_us": fit_us,
        "peer_fit_us": peer_fit_us,
        "peer_constructor_us": peer_ctor_us,
        "rollout_us": rollout_us,
        "fit_then_first_rollout_us": fit_and_rollout_us,
        "peer_rollout_us": peer_rollout_us,
        "rollout_samples": int(ro.x.shape[0]),
        "peer_rollout_samples": int(Y_peer.shape[0]),
        "step_us": step_us,
        "peer_step_us": peer_step_us,
        "rmse_mm": rmse_mm(ro.x, x),
        "peer_rmse_mm": rmse_mm(Y_on_demo, x),
        "peer_step_function": DEFAULT_DMP_STEP_FUNCTION,
        "peer_import_note": import_note,
        "shapes": bench_dmp_shapes(),
    }


def peer_reproduction(PeerDMP: type, t_s: np.ndarray, x: np.ndarray) -> np.ndarray:
    """movement_primitives' default rollout of ``x`` (T, 3) on the times ``t_s``."""
    peer = PeerDMP(n_dims=3, execution_time=float(t_s[-1] - t_s[0]), dt=PEER_DT_S,
                   n_weights_per_dim=N_BASIS)
    peer.imitate(t_s, x)
    peer.configure(start_y=x[0].copy(), goal_y=x[-1].copy())
    T_peer, Y_peer = peer.open_loop()
    return np.column_stack([np.interp(t_s, T_peer, Y_peer[:, k]) for k in range(3)])


def bench_dmp_shapes() -> list[dict]:
    """Relative reproduction RMSE of both DMPs on each handwriting-like shape."""
    PeerDMP, _ = peer_dmp_class()
    out = []
    for name in handwriting.SHAPES:
        t_s, x = handwriting.shape(name)
        ours = DMP(n_basis=N_BASIS).fit(t_s, x).rollout().x
        out.append({"shape": name,
                    "rel_rmse_pct": 100.0 * handwriting.relative_rmse(ours, x),
                    "peer_rel_rmse_pct": 100.0 * handwriting.relative_rmse(
                        peer_reproduction(PeerDMP, t_s, x), x)})
    return out


# -- generalisation -----------------------------------------------------------
def bench_generalize(cfg: Settings) -> dict:
    """Median time of one ``generalize`` on the paper scenario (learning not timed)."""
    skill = learn_from_trials(synthesize(trials_per_condition=3, seed=0))
    task = ([0.04, 0.06, 0.0], [0.18, 0.04, 0.0], [0.10, 0.05, 0.04], 0.9)

    def loop(n: int) -> None:
        for _ in range(n):
            generalize(skill, *task)

    return {"generalize_us": median_us_per_call(loop, cfg.generalize_calls, cfg.repeats)}


UPDATE_CLASS = "long/tall/left"


def bench_update(cfg: Settings) -> dict:
    """Update vs batch relearn at Table I's scale (module docstring)."""
    trials = synthesize(trials_per_condition=5, seed=0)
    first = [t for t in trials if t.label.key != UPDATE_CLASS]
    new = [t for t in trials if t.label.key == UPDATE_CLASS]
    skill = loads_skill(dumps_skill(learn_from_trials(first)))
    cal = EmgCalibration.from_dict(skill.emg["calibration"])

    def update(n: int) -> None:
        for _ in range(n):
            update_from_trials(skill, new)

    def batch(n: int) -> None:
        for _ in range(n):
            learn_from_trials(trials, calibration=cal)

    updated = update_from_trials(skill, new)
    relearned = learn_from_trials(trials, calibration=cal)
    weight_diff = float(np.abs(updated.class_weights - relearned.class_weights).max()
                        / np.abs(relearned.class_weights).max())
    k = relearned.class_names.index(UPDATE_CLASS)
    dist, height, strategy = relearned.rules.centres[k]
    start, goal = np.array([0.04, 0.06, 0.0]), np.array([0.18, 0.04, 0.0])
    fr = task_frame(start, goal)
    p = fr.to_world(np.array([dist * fr.length, 0.0, 0.0]))
    tasks = [(np.array([0.10, 0.05, 0.04]), 0.9), (np.array([0.11, 0.05, 0.02]), 0.1),
             (np.array([p[0], p[1], height]), float(strategy))]
    path_mm = 0.0
    for obstacle, s in tasks:
        a, b = generalize(updated, start, goal, obstacle, s), generalize(relearned, start, goal, obstacle, s)
        if a.x.shape != b.x.shape:
            raise AssertionError("the updated and the relearned skill generalise to different lengths")
        path_mm = max(path_mm, 1e3 * float(np.abs(a.x - b.x).max()))
    return {
        "update_us": median_us_per_call(update, 2 if cfg.quick else 5, cfg.repeats),
        "batch_us": median_us_per_call(batch, 1, MIN_REPEATS),
        "max_rel_weight_diff": weight_diff,
        "max_path_diff_mm": path_mm,
        "trials": len(trials), "new_trials": len(new),
        "groups_before": len(skill.basis.groups), "groups_after": len(updated.basis.groups),
    }


def _box(o: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    h = size / 2
    return np.array([o[0] - h, o[1] - h, 0.0]), np.array([o[0] + h, o[1] + h, o[2]])


def generalization_quality(quick: bool = False) -> dict:
    """What generalisation produces around obstacles (module docstring); no timing."""
    skill = learn_from_trials(synthesize(trials_per_condition=3, seed=7))
    start, goal = np.array([0.02, 0.03, 0.0]), np.array([0.20, 0.09, 0.0])
    fr = task_frame(start, goal)
    board = (np.array([0.0, 0.0, -0.005]), np.array([*skill.board_size_m, 0.15]))
    lo, hi = skill.ranges["distance"]
    reach = float(skill.provenance.get("reaction_reach_m", 0.015))
    offsets = (-0.05, -0.025, -0.012, 0.0, 0.012, 0.025, 0.05) if quick else \
        (-0.05, -0.035, -0.025, -0.018, -0.012, -0.006, 0.0, 0.006, 0.012, 0.018, 0.025, 0.035, 0.05)
    out = dict(tasks=0, refused=0, min_clearance_mm=np.inf, off_board=0, needless=0,
               mirrored=0, max_gain=1.0)
    for u in (lo, hi):
        for off in offsets:
            for height in (0.02, 0.05, 0.08):
                for strategy in (0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0):
                    p = fr.to_world(np.array([u * fr.length, off, 0.0]))
                    o = np.r_[p[:2], height]
                    out["tasks"] += 1
                    try:
                        g = generalize(skill, start, goal, o, strategy)
                    except GeneralizationError:
                        out["refused"] += 1
                        continue
                    box = _box(o, skill.obstacle_size_m)
                    out["min_clearance_mm"] = min(out["min_clearance_mm"],
                                                  float(box_clearance(g.x, *box).min()) * 1e3)
                    out["off_board"] += int(not (np.all(g.x >= board[0]) and np.all(g.x <= board[1])))
                    n = len(g.x_ordinary)
                    changed = float(np.abs(g.x[:n] - g.x_ordinary).max()) > 1e-3
                    c_ord = float(box_clearance(g.x_ordinary, *box).min())
                    out["needless"] += int(changed and c_ord >= reach)
                    out["mirrored"] += int(getattr(g, "reaction", "") == "other_side")
                    out["max_gain"] = max(out["max_gain"], g.reaction_gain)
    # the strategy scale on the paper scenario
    ps, pg, po = np.array([0.04, 0.06, 0.0]), np.array([0.18, 0.04, 0.0]), np.array([0.10, 0.05, 0.04])
    fp = task_frame(ps, pg)
    p_o = fp.to_task(np.r_[po[:2], 0.0])[0]
    lats, paths = [], []
    for strategy in np.linspace(0.0, 1.0, 11):
        g = generalize(skill, ps, pg, po, float(strategy))
        xt = fp.to_task(g.x)
        lats.append(float(xt[int(np.argmin(np.abs(xt[:, 0] - p_o))), 1]))
        paths.append(g.x)
    distinct = sum(int(len(a) != len(b) or float(np.abs(a - b).max()) > 1e-4)
                   for a, b in zip(paths, paths[1:], strict=False))
    out["strategy_steps"] = len(paths) - 1
    out["strategy_distinct"] = distinct
    out["strategy_monotone"] = bool(np.all(np.diff(lats) > -5e-4))
    out["lateral_mm"] = [round(v * 1e3, 1) for v in lats]
    out["class_weight_min"] = float(min(skill.rules.blend_weights(c).weights[k]
                                        for k, c in enumerate(skill.rules.centres)))
    return out


def generalization_rows(q: dict) -> list[tuple[str, str]]:
    return [
        ("obstacles beside the path: tasks (refused)", f"{q['tasks']} ({q['refused']})"),
        ("least clearance from the box (mm)", f"{q['min_clearance_mm']:.1f}"),
        ("paths leaving the board", f"{q['off_board']}"),
        ("reactions to a box the ordinary path clears by the reach", f"{q['needless']}"),
        ("reactions mirrored to the free side", f"{q['mirrored']}"),
        ("largest clearance-guard gain", f"{q['max_gain']:.2f}"),
        ("strategy 0..1 by 0.1: distinct neighbouring paths",
         f"{q['strategy_distinct']} of {q['strategy_steps']}"),
        ("strategy scale monotone right -> left", "yes" if q["strategy_monotone"] else "no"),
        ("matching class's weight at a demonstrated condition (min)", f"{q['class_weight_min']:.3f}"),
    ]


# -- table --------------------------------------------------------------------
def dmp_rows(d: dict) -> list[Row]:
    return [
        Row("dmp fit (us)", d["fit_us"], "movement_primitives", d["peer_fit_us"],
            ratio(d["peer_fit_us"], d["fit_us"])),
        Row("dmp rollout 1000 steps (us)", d["rollout_us"], "movement_primitives",
            d["peer_rollout_us"], ratio(d["peer_rollout_us"], d["rollout_us"])),
        Row("dmp online step (us)", d["step_us"], "movement_primitives", d["peer_step_us"],
            ratio(d["peer_step_us"], d["step_us"])),
        Row("dmp reproduction rmse (mm)", d["rmse_mm"], "movement_primitives",
            d["peer_rmse_mm"], ratio(d["peer_rmse_mm"], d["rmse_mm"]), "mm"),
    ] + [
        Row(f"dmp {c['shape']} rel. rmse (%)", c["rel_rmse_pct"], "movement_primitives",
            c["peer_rel_rmse_pct"], ratio(c["peer_rel_rmse_pct"], c["rel_rmse_pct"]), "pct")
        for c in d["shapes"]
    ]


def other_rows(fuzzy: dict, bls: list[dict], emg: dict, gen: dict) -> list[Row]:
    rows = [
        Row("fuzzy blend 12 rules (us)", fuzzy["reflexd_us"], "simpful", fuzzy["simpful_us"],
            ratio(fuzzy["simpful_us"], fuzzy["reflexd_us"])),
        Row("fuzzy max abs diff", fuzzy["max_abs_diff"], "simpful", None, None, "diff"),
    ]
    for case in bls:
        name = case["case"]
        rows.append(Row(f"add 1 group, {name} (us)", case["incremental_us"], "batch re-solve",
                        case["batch_us"], ratio(case["batch_us"], case["incremental_us"])))
        rows.append(Row(f"add 1 group, {name} max rel diff", case["max_rel_diff"],
                        "batch re-solve", None, None, "diff"))
    rows.append(Row("emg online per sample (us)", emg["reflexd_us_per_sample"],
                    "scipy sosfilt (zi)", emg["peer_us_per_sample"],
                    ratio(emg["peer_us_per_sample"], emg["reflexd_us_per_sample"])))
    rows.append(Row("generalize paper scenario (us)", gen["generalize_us"], "-", None, None))
    return rows


def update_rows(u: dict) -> list[Row]:
    peer = "batch relearn"
    return [
        Row(f"update vs batch relearn, {u['new_trials']} of {u['trials']} trials (us)", u["update_us"],
            peer, u["batch_us"], ratio(u["batch_us"], u["update_us"])),
        Row("update vs batch relearn max weight diff (rel.)", u["max_rel_weight_diff"], peer, None,
            None, "diff"),
        Row("update vs batch relearn max generalised-path diff (mm)", u["max_path_diff_mm"], peer,
            None, None, "diff"),
    ]


def fmt_value(v: float | None, kind: str) -> str:
    if v is None:
        return "-"
    if kind == "diff":
        return f"{v:.2e}"
    if kind == "mm":
        return f"{v:.4f}"
    if kind == "pct":
        return f"{v:.3f}"
    return f"{v:.2f}" if v < 100 else f"{v:.0f}"


def markdown_table(rows: list[Row]) -> str:
    lines = ["| metric | reflexd | peer | peer_value | ratio |",
             "| --- | ---: | --- | ---: | ---: |"]
    for r in rows:
        rat = "-" if r.ratio is None else f"{r.ratio:.2f}"
        lines.append(f"| {r.metric} | {fmt_value(r.reflexd, r.fmt)} | {r.peer} | "
                     f"{fmt_value(r.peer_value, r.fmt)} | {rat} |")
    return "\n".join(lines)


def footnotes(d: dict) -> list[str]:
    notes = [
        f"movement_primitives DMP: a fresh object per fit, as for reflexd (its constructor "
        f"costs {d['peer_constructor_us']:.0f} us of the fit time, so it is not hoisted); "
        f"integration `{d['peer_step_function']}` at dt = {PEER_DT_S * 1e3:g} ms "
        f"({d['peer_rollout_samples']} samples, interpolated onto the demonstration's "
        f"{d['rollout_samples']} times for the RMSE). Both `step` loops reset once per 2 s "
        f"episode of about 1000 steps.",
        f"reflexd DMP: rollout and step on a fitted DMP (forcing basis cached); fit + first "
        f"rollout of a fresh DMP takes {d['fit_then_first_rollout_us']:.0f} us. RMSE is the "
        f"3-D Euclidean error over all samples against the noisy demonstration (noise floor "
        f"{NOISE_M * 1e3 * 3 ** 0.5:.3f} mm).",
        "DMP shapes: `benchmarks/handwriting.py`; rel. rmse is the 3-D RMSE over the "
        "bounding-box diagonal of the noisy shape, both libraries with 50 kernels and "
        "their default settings.",
    ]
    if d["peer_import_note"]:
        notes.append(d["peer_import_note"] + ".")
    return notes


# -- machine ------------------------------------------------------------------
def _openblas() -> tuple[int | None, str | None]:
    """(threads, core name) reported by the OpenBLAS that numpy loaded, if any.

    scipy may load its own OpenBLAS too; numpy's (under ``numpy.libs``) is preferred.
    """
    paths: list[str] = []
    with contextlib.suppress(OSError), open("/proc/self/maps") as maps:
        for line in maps:
            path = line.split()[-1]
            if "openblas" in path.lower() and ".so" in path and path not in paths:
                paths.append(path)
    if not paths:
        return None, None
    paths.sort(key=lambda p: "numpy" not in p)
    lib = ctypes.CDLL(paths[0])

    def call(names: tuple[str, ...], restype):
        for name in names:
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.restype = restype
                return fn()
        return None

    threads = call(("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads",
                    "openblas_get_num_threads64_", "openblas_get_num_threads"), ctypes.c_int)
    core = call(("scipy_openblas_get_corename64_", "scipy_openblas_get_corename",
                 "openblas_get_corename64_", "openblas_get_corename"), ctypes.c_char_p)
    return threads, core.decode() if core else None


def _cpu_model() -> str:
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def machine_info(cfg: Settings) -> dict:
    threads, core = _openblas()
    blas = "unknown"
    with contextlib.suppress(Exception):
        dep = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        blas = f"{dep['name']} {dep['version']}"
    return {
        "numpy": np.__version__,
        "python": platform.python_version(),
        "blas": blas,
        "blas_threads": threads,
        "blas_core": core,
        "cpu": _cpu_model(),
        "logical_cpus": os.cpu_count(),
        "mode": "quick" if cfg.quick else "full",
        "repeats": cfg.repeats,
        "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE"),
    }


def machine_line(m: dict) -> str:
    threads = m["blas_threads"] if m["blas_threads"] is not None else os.environ["OPENBLAS_NUM_THREADS"]
    core = f", core {m['blas_core']}" if m["blas_core"] else ""
    return (f"numpy {m['numpy']} ({m['blas']}{core}), BLAS threads {threads}, "
            f"CPU {m['cpu']} x{m['logical_cpus']}, Python {m['python']}, "
            f"{m['mode']} run, median of {m['repeats']} repeats")


# -- main ---------------------------------------------------------------------
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer calls per timed loop")
    ap.add_argument("--json", metavar="PATH", type=Path, help="also write the raw numbers here")
    args = ap.parse_args(argv)
    cfg = Settings.make(args.quick)

    bar = progress(total=7, desc="DMP", unit="bench")
    dmp = bench_dmp(cfg)
    with contextlib.redirect_stdout(sys.stderr):  # keep stdout to the table
        results = [dmp]
        for name, bench in (("fuzzy", bench_fuzzy_emg.bench_fuzzy), ("EMG", bench_fuzzy_emg.bench_emg),
                            ("BLS", lambda: bench_bls.bench_bls(repeats=cfg.bls_repeats)),
                            ("generalize", lambda: bench_generalize(cfg)),
                            ("update", lambda: bench_update(cfg)),
                            ("quality", lambda: generalization_quality(cfg.quick))):
            bar.update(1)
            bar.set_description(name)
            results.append(bench())
    bar.close()
    dmp, fuzzy, emg, bls, gen, upd, quality = results
    rows = dmp_rows(dmp) + other_rows(fuzzy, bls, emg, gen) + update_rows(upd)
    machine = machine_info(cfg)

    print(markdown_table(rows))
    print()
    print("| generalisation (no timing) | value |")
    print("| --- | ---: |")
    for name, value in generalization_rows(quality):
        print(f"| {name} | {value} |")
    print(f"\nlateral position alongside the obstacle, strategy 0..1 by 0.1 (mm): "
          f"{quality['lateral_mm']}")
    print()
    for note in footnotes(dmp):
        print(note)
    print(machine_line(machine))
    if machine["openblas_coretype"] is not None:
        print(f"WARNING: OPENBLAS_CORETYPE={machine['openblas_coretype']} is set in the "
              "environment; it can select a slower BLAS kernel (left as is).")

    if args.json is not None:
        raw = {"machine": machine, "dmp": dmp, "fuzzy": fuzzy, "bls": bls, "emg": emg,
               "generalize": gen, "update": upd, "generalization": quality, "rows": [asdict(r) for r in rows]}
        args.json.write_text(json.dumps(raw, indent=2) + "\n")


if __name__ == "__main__":
    main()
