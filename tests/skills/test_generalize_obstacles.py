"""Generalisation around obstacles that stand beside the path, on the board and in
the workspace, and the strategy scale between the demonstrated directions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from reflexd.skills.frames import task_frame
from reflexd.skills.generalize import GeneralizationError, box_clearance, generalize

# the demonstrated task and the paper's generalisation task (Fig. 9)
DEMO_START, DEMO_GOAL = np.array([0.02, 0.03, 0.0]), np.array([0.20, 0.09, 0.0])
START, GOAL, OBST = np.array([0.04, 0.06, 0.0]), np.array([0.18, 0.04, 0.0]), np.array([0.10, 0.05, 0.04])
STRATEGIES = (0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0)
BOARD_LO, BOARD_HI = np.array([0.0, 0.0, -0.005]), np.array([0.21, 0.13, 0.15])


def box(o, size=0.02):
    h = size / 2
    return np.array([o[0] - h, o[1] - h, 0.0]), np.array([o[0] + h, o[1] + h, o[2]])


def beside(start, goal, u, offset_m, height_m):
    """An obstacle at fraction u along start -> goal, offset_m to its left (+) or right (-)."""
    fr = task_frame(start, goal)
    p = fr.to_world(np.array([u * fr.length, offset_m, 0.0]))
    return np.r_[p[:2], height_m]


def path_distance(a, b):
    """Largest distance from a point of path a (every 5th sample) to path b, m:
    the paths compared in space (their timing may differ)."""
    d = np.linalg.norm(a[::5, None, :] - b[None, :, :], axis=2)
    return float(d.min(axis=1).max())


def on_board(x):
    return bool(np.all(x >= BOARD_LO) and np.all(x <= BOARD_HI))


@pytest.mark.parametrize("side", [+1, -1])
def test_obstacles_beside_the_path_are_cleared_on_the_board(learned_skill, side):
    """Both sides, several offsets (the box's near face 0 to 14 mm from the
    straight line) and heights, every strategy, at both demonstrated distances:
    every path keeps 5 mm from the box, stays on the board and reaches the goal;
    where the strategy's side is used the path passes the box on that side."""
    lo, hi = learned_skill.ranges["distance"]
    bad, reacted = [], 0
    for u in (lo, hi):
        for offset in (0.004, 0.010, 0.016, 0.024):
            for height in (0.02, 0.05, 0.08):
                for s in STRATEGIES:
                    o = beside(DEMO_START, DEMO_GOAL, u, side * offset, height)
                    g = generalize(learned_skill, DEMO_START, DEMO_GOAL, o, s)
                    clear = box_clearance(g.x, *box(o)).min()
                    reacted += g.reaction in ("asked_side", "other_side")
                    ok = (clear >= 5e-3 and on_board(g.x)
                          and np.linalg.norm(g.x[-1] - DEMO_GOAL) < 1e-3)
                    if g.reaction == "asked_side" and s in (0.0, 1.0):
                        fr = task_frame(DEMO_START, DEMO_GOAL)
                        xt = fr.to_task(g.x)
                        p_o = u * fr.length
                        near = np.abs(xt[:, 0] - p_o) < 0.01  # alongside the box
                        lat = xt[near, 1] - side * offset
                        ok &= bool(np.all(lat > 0.015) if s == 1.0 else np.all(lat < -0.015))
                    if not ok:
                        bad.append((u, side * offset, height, s, clear, g.reaction, g.notes))
    assert not bad, bad[:4]
    assert reacted >= 0.7 * 2 * 4 * 3 * len(STRATEGIES)


@pytest.mark.parametrize("offset", [-0.05, -0.035, 0.035, 0.05])
@pytest.mark.parametrize("strategy", [0.0, 0.8, 1.0])
def test_an_obstacle_out_of_reach_leaves_the_ordinary_path(learned_skill, offset, strategy):
    lo, hi = learned_skill.ranges["distance"]
    o = beside(DEMO_START, DEMO_GOAL, 0.5 * (lo + hi), offset, 0.08)
    g = generalize(learned_skill, DEMO_START, DEMO_GOAL, o, strategy)
    np.testing.assert_array_equal(g.x, g.x_ordinary)
    assert g.weights.size == 0 and g.reaction_gain == 1.0
    assert g.reaction == "out_of_reach"
    assert g.clearance_m >= learned_skill.provenance["reaction_reach_m"]
    assert g.lateral_offset_m == pytest.approx(offset, abs=1e-9)
    assert any("out of reach" in n for n in g.notes)
    # a longer reach makes the same box worth a reaction
    g2 = generalize(learned_skill, DEMO_START, DEMO_GOAL, o, strategy, reach_m=0.06)
    assert g2.reaction in ("asked_side", "other_side")
    assert np.abs(g2.x[: len(g2.x_ordinary)] - g2.x_ordinary).max() > 5e-3


def test_the_reaction_keeps_its_place_relative_to_the_obstacle(learned_skill):
    """A left pass keeps the same distance from the obstacle's centre line
    wherever the box stands beside the path (the demonstrator aims relative to
    the obstacle), instead of the same distance from the path."""
    lo, hi = learned_skill.ranges["distance"]
    u = 0.5 * (lo + hi)
    fr = task_frame(DEMO_START, DEMO_GOAL)
    rel = []
    for offset in (-0.012, 0.0, 0.012):
        o = beside(DEMO_START, DEMO_GOAL, u, offset, 0.02)
        g = generalize(learned_skill, DEMO_START, DEMO_GOAL, o, 1.0)
        assert g.reaction == "asked_side" and g.reaction_gain == 1.0
        xt = fr.to_task(g.x)
        i = int(np.argmin(np.abs(xt[:, 0] - u * fr.length)))
        rel.append(xt[i, 1] - offset)
    assert max(rel) - min(rel) < 2e-3, rel


def test_a_side_off_the_board_bends_to_the_other_side(learned_skill):
    """Along the board's far edge a left pass would leave the board: the
    reaction passes on the obstacle's right instead, and says so."""
    start, goal = np.array([0.02, 0.115, 0.0]), np.array([0.20, 0.115, 0.0])
    o = np.array([0.11, 0.115, 0.02])
    g = generalize(learned_skill, start, goal, o, 1.0)
    assert g.reaction == "other_side"
    assert on_board(g.x) and box_clearance(g.x, *box(o)).min() >= 5e-3
    near = np.abs(g.x[:, 0] - 0.11) < 0.01
    assert np.all(g.x[near, 1] < 0.115 - 0.015)
    assert any("passing left of the obstacle is not free" in n and "y above 130.0 mm" in n
               for n in g.notes)


def test_no_free_side_is_refused_naming_both_sides_and_the_point(learned_skill):
    start, goal = np.array([0.02, 0.065, 0.0]), np.array([0.20, 0.065, 0.0])
    o = np.array([0.11, 0.065, 0.02])
    narrow = ((0.0, 0.045, -0.005), (0.21, 0.085, 0.15))
    with pytest.raises(GeneralizationError) as e:
        generalize(learned_skill, start, goal, o, 1.0, workspace_m=narrow)
    msg = str(e.value)
    assert "no free side" in msg
    assert "passing left of the obstacle: the path leaves the board" in msg and "y above 85.0 mm" in msg
    assert "passing right of the obstacle" in msg and "y below 45.0 mm" in msg
    # over the top of a tall box with a low ceiling
    low = ((0.0, 0.0, -0.005), (0.21, 0.13, 0.06))
    with pytest.raises(GeneralizationError, match=r"over the obstacle: the path leaves the "
                                                  r"workspace .* z above 60\.0 mm"):
        generalize(learned_skill, start, goal, np.array([0.11, 0.065, 0.08]), 0.8, workspace_m=low)
    g = generalize(learned_skill, start, goal, o, 1.0, workspace_m=narrow, extrapolate=True)
    assert g.reaction == "asked_side" and any("no free side" in n for n in g.notes)


def test_an_ordinary_path_off_the_board_is_refused(learned_skill):
    """Along the board's lower edge the ordinary path's bow takes it off the
    board: refused, naming the point (the daemon's workspace check refuses the
    same reference, bounds included)."""
    with pytest.raises(GeneralizationError, match=r"the ordinary path leaves the board at t = .* "
                                                  r"y below 0\.0 mm; move the start or goal inward"):
        generalize(learned_skill, np.array([0.20, 0.0, 0.0]), np.array([0.01, 0.0, 0.0]))
    g = generalize(learned_skill, np.array([0.20, 0.0, 0.0]), np.array([0.01, 0.0, 0.0]),
                   extrapolate=True)
    assert any("the ordinary path leaves the board" in n for n in g.notes)
    with pytest.raises(GeneralizationError, match="workspace_m"):
        generalize(learned_skill, DEMO_START, DEMO_GOAL, workspace_m=((0, 0, 0), (0.1, -0.1, 0.1)))


@pytest.mark.parametrize("task", ["demonstrated", "paper"])
def test_the_strategy_scale_interpolates_from_right_to_left(learned_skill, task):
    """The lateral position alongside the obstacle grows monotonically from the
    right pass (0) to the left pass (1), and every step of 0.1 gives another
    path (with sets sized from the gap to the nearest level only, 0 to 0.4 all
    gave the pure right pass)."""
    if task == "paper":
        start, goal, o = START, GOAL, OBST
    else:
        lo, hi = learned_skill.ranges["distance"]
        start, goal = DEMO_START, DEMO_GOAL
        o = beside(start, goal, hi, 0.0, 0.02)
    fr = task_frame(start, goal)
    p_o = fr.to_task(np.r_[o[:2], 0.0])[0]
    lats, paths = [], []
    for s in np.linspace(0.0, 1.0, 11):
        g = generalize(learned_skill, start, goal, o, s)
        xt = fr.to_task(g.x)
        lats.append(xt[int(np.argmin(np.abs(xt[:, 0] - p_o))), 1])
        paths.append(g.x)
    assert np.all(np.diff(lats) > -5e-4), np.round(np.array(lats) * 1e3, 1)
    assert lats[0] < -0.025 and lats[-1] > 0.025
    for a, b in zip(paths, paths[1:], strict=False):
        n = min(len(a), len(b))
        assert np.abs(a[:n] - b[:n]).max() > 5e-4


def test_demonstrated_conditions_dominate_and_are_reproduced(learned_skill, monkeypatch):
    """At each demonstrated condition the matching class takes at least 95 % of
    the weight and the blended path is the class's own in space within 1 mm or
    2 % of the reaction's size (the 10 cm climb over a tall box), its clearance
    within 2 mm (with sets from the gap to the nearest level only, the matching
    class kept 83 % and the paths differed by 3 mm)."""
    rules = learned_skill.rules
    real = rules.blend_weights
    for k, name in enumerate(learned_skill.class_names):
        d, h, s = rules.centres[k]
        o = beside(DEMO_START, DEMO_GOAL, d, 0.0, h)
        g = generalize(learned_skill, DEMO_START, DEMO_GOAL, o, s, guard=False)
        assert g.weights[k] >= 0.95, (name, g.weights[k])

        def one_hot(x, out=None, k=k):
            info = real(x, out)
            return dataclasses.replace(info, weights=np.eye(rules.n_rules)[k])

        monkeypatch.setattr(rules, "blend_weights", one_hot)
        alone = generalize(learned_skill, DEMO_START, DEMO_GOAL, o, s, guard=False)
        monkeypatch.setattr(rules, "blend_weights", real)
        peak = np.abs(alone.x[: len(alone.x_ordinary)] - alone.x_ordinary).max()
        assert path_distance(g.x, alone.x) < max(1e-3, 0.02 * peak), name
        assert abs(g.clearance_m - alone.clearance_m) < 2e-3, name


@pytest.mark.parametrize("strategy, direction", [(-1.0, "right"), (-20.0, "right"), (1.6, "left"),
                                                  (20.0, "left")])
def test_outside_the_strategy_range_the_nearest_direction_wins(learned_skill, strategy, direction):
    g = generalize(learned_skill, START, GOAL, OBST, strategy, extrapolate=True)
    assert learned_skill.class_names[int(np.argmax(g.weights))].endswith("/" + direction)


def test_a_skill_without_the_records_generalises_as_it_was_learned(learned_skill):
    """A skill file from an earlier reflexd records neither the demonstrated
    clearance nor the obstacles' lateral offsets: it reacts to every obstacle,
    placed relative to the path (so the run logs made with it replay unchanged)."""
    old = dataclasses.replace(learned_skill, provenance={
        k: v for k, v in learned_skill.provenance.items()
        if k not in ("reaction_reach_m", "obstacle_lateral_m")})
    lo, hi = learned_skill.ranges["distance"]
    far = beside(DEMO_START, DEMO_GOAL, 0.5 * (lo + hi), 0.035, 0.02)
    g = generalize(old, DEMO_START, DEMO_GOAL, far, 1.0)
    assert g.reaction == "asked_side"
    assert np.abs(g.x[: len(g.x_ordinary)] - g.x_ordinary).max() > 0.02
    # the same reaction as for a box on the path, not shifted beside the box
    on = beside(DEMO_START, DEMO_GOAL, 0.5 * (lo + hi), 0.0, 0.02)
    g0 = generalize(old, DEMO_START, DEMO_GOAL, on, 1.0, guard=False)
    g1 = generalize(old, DEMO_START, DEMO_GOAL, far, 1.0, guard=False)
    np.testing.assert_allclose(g1.x, g0.x, atol=1e-12)


@pytest.mark.parametrize("key, value", [("reaction_reach_m", -1.0), ("reaction_reach_m", "far"),
                                        ("obstacle_lateral_m", [0.0, 1.0]),
                                        ("obstacle_lateral_m", "left")])
def test_malformed_records_are_named(learned_skill, key, value):
    bad = dataclasses.replace(learned_skill, provenance=learned_skill.provenance | {key: value})
    with pytest.raises(GeneralizationError, match=f"provenance '{key}'"):
        generalize(bad, START, GOAL, OBST, 0.9)
    with pytest.raises(GeneralizationError, match="reach_m"):
        generalize(learned_skill, START, GOAL, OBST, 0.9, reach_m=float("nan"))
