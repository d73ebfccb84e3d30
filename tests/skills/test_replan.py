"""Re-planning a running reference for an obstacle that appears during the motion:
the stepper's rows swapped at a later tick (continuous position and velocity, the
prediction equal to the steps), the re-plan's outcomes (a reaction that clears the
box at 30 % and 60 % of the path, out of reach, too late, refused), and
generalize's ``react_from_s``."""

from __future__ import annotations

import numpy as np
import pytest

from reflexd.skills.generalize import (
    ReactionTooLate,
    box_clearance,
    generalize,
    obstacle_box,
    reference_steppers,
    strategy_value,
)
from reflexd.skills.replan import CLEARANCE_M, PlannedTask, ReplanRefused, replan

# the paper's generalisation task (Fig. 9) and a longer one across the board
PAPER = (np.array([0.04, 0.06, 0.0]), np.array([0.18, 0.04, 0.0]))
LONG = (np.array([0.02, 0.03, 0.0]), np.array([0.19, 0.10, 0.0]))
MARGIN = 100  # ticks at 1 kHz (the daemon's margin)


def along(task, u, height):
    """An obstacle of ``height`` at fraction u of the straight start -> goal line."""
    start, goal = task
    p = start + u * (goal - start)
    return np.array([p[0], p[1], height])


def started(skill, task, frac):
    """The task's ordinary reference, its steppers stepped to where the path passes
    ``frac`` of its length: (plan, position stepper, stiffness stepper, ticks stepped, rows)."""
    start, goal = task
    g = generalize(skill, start, goal)
    pos, k = reference_steppers(skill, g)
    progress = (g.x - start) @ (goal - start) / float(np.sum((goal - start) ** 2))
    n = int(np.argmax(progress >= frac))
    rows = [pos.step().copy() for _ in range(n)]
    for _ in range(n):
        k.step()
    return PlannedTask.from_generalized(g, None, None), pos, k, n, rows


def at(pos, k):
    return (pos.state(), k.state())


def run_through(pos, k, rp):
    """Step both to the swap, swap, step to the end: the rows from the request on."""
    out = []
    while pos.k < rp.k_swap:
        out.append(pos.step().copy())
        k.step()
    pos.replace_forcing(rp.position)
    k.replace_forcing(rp.stiffness)
    while pos.k < rp.n_ticks + 1:
        out.append(pos.step().copy())
        k.step()
    return np.array(out)


def test_a_swapped_stepper_matches_its_prediction_and_is_continuous(learned_skill):
    plan, pos, k, n, before = started(learned_skill, PAPER, 0.3)
    old = pos.predict(pos.state())
    rp = replan(learned_skill, plan, pos, k, at(pos, k), n + MARGIN, along(PAPER, 0.65, 0.04),
                strategy_value("left-forward", learned_skill.strategy_map))
    assert rp.outcome == "react" and rp.k_request == n and rp.k_swap == n + MARGIN
    out = run_through(pos, k, rp)
    m = min(len(out), len(rp.x))
    assert np.abs(out[:m, 0] - rp.x[:m]).max() < 1e-12
    assert np.abs(out[:m, 1] - rp.xd[:m]).max() < 1e-12
    rows = np.concatenate([np.array(before), out])
    j = rp.k_swap
    # no jump at the swap: the step is the velocity times the period, and the velocity
    # at k_s is the one the old reference had there
    step = np.linalg.norm(rows[j, 0] - rows[j - 1, 0])
    assert step <= np.linalg.norm(rows[j - 1, 1]) * 1e-3 * 1.01
    assert np.abs(rows[j, 1] - old[1][j - n]).max() < 1e-9
    # the acceleration is blended in too (a bare swap jumps by about 1 m/s^2 here)
    assert np.linalg.norm(rows[j, 2] - rows[j - 1, 2]) < 0.1
    # and 100 ms after the swap the reference is the one planned with the obstacle
    # from the start, which keeps the generaliser's clearance
    target = rp.generalized
    after = slice(j + 100, min(len(rows), target.x.shape[0]))
    assert np.abs(rows[after, 0] - target.x[after]).max() < 1e-12
    # the rows before the swap are the old reference's
    g = generalize(learned_skill, *PAPER)
    assert np.abs(rows[:j, 0] - g.x[:j]).max() < 1e-12


def test_replace_forcing_only_at_its_tick(learned_skill):
    plan, pos, k, n, _ = started(learned_skill, PAPER, 0.3)
    rp = replan(learned_skill, plan, pos, k, at(pos, k), n + MARGIN, along(PAPER, 0.65, 0.04), 0.9)
    with pytest.raises(ValueError, match="the stepper is at tick"):
        pos.replace_forcing(rp.position)
    with pytest.raises(ValueError, match="finite rows"):
        pos.splice(n, np.full((3, 3), np.nan))


@pytest.mark.parametrize("case", ["paper at 30 %", "long at 60 %"])
def test_an_obstacle_ahead_is_cleared_by_5_mm(learned_skill, case):
    task, frac, u, strategy = {"paper at 30 %": (PAPER, 0.3, 0.65, "left-forward"),
                               "long at 60 %": (LONG, 0.6, 0.85, "right")}[case]
    obs = along(task, u, 0.04)
    lo, hi = obstacle_box(learned_skill, obs)
    plan, pos, k, n, before = started(learned_skill, task, frac)
    # in the way: the ordinary path runs through the box
    assert box_clearance(pos.predict(pos.state())[0], lo, hi).min() == 0.0
    rp = replan(learned_skill, plan, pos, k, at(pos, k), n + MARGIN, obs,
                strategy_value(strategy, learned_skill.strategy_map))
    assert rp.outcome == "react" and rp.clearance_m >= CLEARANCE_M
    out = run_through(pos, k, rp)
    path = np.concatenate([np.array(before)[:, 0], out[:, 0]])
    assert box_clearance(path, lo, hi).min() >= CLEARANCE_M
    assert np.linalg.norm(path[-1] - task[1]) < 1e-3  # and it still ends at the goal
    assert rp.task.obstacles == (tuple(obs),)


def test_an_obstacle_beside_the_path_changes_nothing(learned_skill):
    plan, pos, k, n, _ = started(learned_skill, PAPER, 0.3)
    obs = np.array([0.10, 0.11, 0.04])  # 5 cm to the left of the path
    rp = replan(learned_skill, plan, pos, k, at(pos, k), n + MARGIN, obs, 0.9)
    assert rp.outcome == "out_of_reach" and rp.position is None
    assert "no change" in rp.notes[0]
    # behind the tool is out of reach too
    rp = replan(learned_skill, plan, pos, k, at(pos, k), n + MARGIN, along(PAPER, 0.05, 0.02),
                0.9)
    assert rp.outcome == "out_of_reach"


def test_an_obstacle_right_in_front_is_too_late(learned_skill):
    plan, pos, k, n, _ = started(learned_skill, PAPER, 0.3)
    with pytest.raises(ReplanRefused) as e:
        replan(learned_skill, plan, pos, k, at(pos, k), n + MARGIN, along(PAPER, 0.42, 0.04), 0.9)
    assert e.value.kind == "too_late"


def test_an_obstacle_the_generaliser_refuses_is_refused(learned_skill):
    plan, pos, k, n, _ = started(learned_skill, PAPER, 0.3)
    with pytest.raises(ReplanRefused) as e:  # 12 cm: taller than any demonstrated obstacle
        replan(learned_skill, plan, pos, k, at(pos, k), n + MARGIN, along(PAPER, 0.65, 0.12), 0.9)
    assert e.value.kind == "refused" and "height" in str(e.value)


def test_react_from_keeps_the_reaction_after_it(learned_skill):
    start, goal = PAPER
    obs = along(PAPER, 0.65, 0.04)
    g0 = generalize(learned_skill, start, goal)
    g = generalize(learned_skill, start, goal, obs, 0.9, duration_s=g0.duration_s, react_from_s=0.55)
    n = int(0.55 / g.dt_s)
    assert np.abs(g.x[:n] - g0.x[:n])[:, 1:].max() < 1e-3 < np.abs(g.x - g.x_ordinary).max()
    with pytest.raises(ReactionTooLate, match="too close to react to from t = 0.800 s"):
        generalize(learned_skill, start, goal, obs, 0.9, duration_s=g0.duration_s, react_from_s=0.8)


def test_a_second_obstacle_adds_its_reaction_to_the_task_s_own(learned_skill):
    """The task reacts to its own obstacle; one announced later adds its reaction, and
    the swapped reference clears both boxes."""
    start, goal = LONG
    own = along(LONG, 0.35, 0.02)
    g = generalize(learned_skill, start, goal, own, 0.9)
    assert g.reaction == "asked_side"
    pos, k = reference_steppers(learned_skill, g)
    progress = (g.x - start) @ (goal - start) / float(np.sum((goal - start) ** 2))
    n = int(np.argmax(progress >= 0.5))
    before = [pos.step().copy() for _ in range(n)]
    for _ in range(n):
        k.step()
    second = along(LONG, 0.8, 0.04)
    rp = replan(learned_skill, PlannedTask.from_generalized(g, own, 0.9), pos, k, at(pos, k), n + MARGIN,
                second, strategy_value("right", learned_skill.strategy_map))
    assert rp.outcome == "react" and rp.task.obstacles == (tuple(own), tuple(second))
    path = np.concatenate([np.array(before)[:, 0], run_through(pos, k, rp)[:, 0]])
    for o in (own, second):
        assert box_clearance(path, *obstacle_box(learned_skill, o)).min() >= CLEARANCE_M
    # both were in the way of the ordinary path
    ordinary = generalize(learned_skill, start, goal).x
    assert max(box_clearance(ordinary, *obstacle_box(learned_skill, o)).min() for o in (own, second)) == 0
