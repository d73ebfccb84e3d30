"""Generalisation of a skill learned from the simulated demonstrator: across the
demonstrated range, the paper's scenario, refusals, inputs far outside every
fuzzy set, the blending trap."""

from __future__ import annotations

import numpy as np
import pytest

from reflexd.skills.frames import task_frame
from reflexd.skills.generalize import GeneralizationError, box_clearance, generalize, reference_steppers

START = np.array([0.04, 0.06, 0.0])
GOAL = np.array([0.18, 0.04, 0.0])
OBST = np.array([0.10, 0.05, 0.04])
LEFT_FORWARD = 0.9


def box(o, size=0.02):
    h = size / 2
    return np.array([o[0] - h, o[1] - h, 0.0]), np.array([o[0] + h, o[1] + h, o[2]])


def random_tasks(skill, n, seed, margin=0.15, lengths=(0.10, 0.22)):
    """Start/goal pairs of other lengths and headings on the board, an obstacle on
    the path between (and a little beyond) the demonstrated distances, any height
    in the demonstrated range, any strategy."""
    rng = np.random.default_rng(seed)
    lo, hi = skill.ranges["distance"]
    m = margin * (hi - lo)
    out = []
    while len(out) < n:
        L = rng.uniform(*lengths)
        ang = rng.uniform(-np.pi, np.pi)
        c = np.array([rng.uniform(0.03, 0.18), rng.uniform(0.03, 0.10)])
        d = np.array([np.cos(ang), np.sin(ang)]) * L / 2
        s, g = c - d, c + d
        if not (0.005 < s[0] < 0.205 and 0.005 < g[0] < 0.205
                and 0.005 < s[1] < 0.125 and 0.005 < g[1] < 0.125):
            continue
        u = rng.uniform(lo - m, hi + m)
        p = s + (g - s) * u
        if not (0.01 <= p[0] <= 0.20 and 0.01 <= p[1] <= 0.12):
            continue
        out.append((np.r_[s, 0.0], np.r_[g, 0.0], np.r_[p, rng.uniform(0.02, 0.08)],
                    rng.uniform(0.0, 1.0)))
    return out


def test_generalisation_holds_across_the_demonstrated_range(learned_skill):
    bad = []
    for start, goal, obst, strategy in random_tasks(learned_skill, 120, seed=3):
        g = generalize(learned_skill, start, goal, obst, strategy)
        lo, hi = box(obst)
        clear = box_clearance(g.x, lo, hi).min()
        err = np.linalg.norm(g.x[-1] - goal)
        if not (np.all(np.isfinite(g.x)) and err < 1e-3 and clear >= 5e-3):
            bad.append((start, goal, obst, strategy, err, clear))
    assert not bad, bad[:5]


@pytest.mark.parametrize("height", [0.02, 0.08])
@pytest.mark.parametrize("strategy", [0.0, 0.4, 0.8, 0.9, 1.0])
@pytest.mark.parametrize("u_edge", ["near", "far"])
def test_generalisation_at_the_corners_of_the_range(learned_skill, height, strategy, u_edge):
    lo, hi = learned_skill.ranges["distance"]
    u = lo - 0.15 * (hi - lo) if u_edge == "near" else hi + 0.15 * (hi - lo)
    start, goal = np.array([0.02, 0.03, 0.0]), np.array([0.20, 0.09, 0.0])
    p = start[:2] + (goal[:2] - start[:2]) * u
    obst = np.r_[p, height]
    g = generalize(learned_skill, start, goal, obst, strategy)
    assert np.linalg.norm(g.x[-1] - goal) < 1e-3
    assert box_clearance(g.x, *box(obst)).min() >= 5e-3


def test_paper_scenario(learned_skill):
    g = generalize(learned_skill, START, GOAL, OBST, LEFT_FORWARD)
    np.testing.assert_allclose(g.x[0], START, atol=1e-9)
    assert np.linalg.norm(g.x[-1] - GOAL) < 1e-3
    assert box_clearance(g.x, *box(OBST)).min() > 0.0
    low = generalize(learned_skill, START, GOAL, np.r_[OBST[:2], 0.02], LEFT_FORWARD)
    tall = generalize(learned_skill, START, GOAL, np.r_[OBST[:2], 0.08], LEFT_FORWARD)
    assert low.stiffness.max() < g.stiffness.max() < tall.stiffness.max()
    # left-forward: to the left of the ordinary path and above the board
    fr = task_frame(START, GOAL)
    dev = fr.to_task(g.x[: len(g.x_ordinary)]) - fr.to_task(g.x_ordinary)
    assert dev[:, 1].max() > 0.01
    assert dev[:, 1].min() > -0.003


def test_strategy_picks_the_side(learned_skill):
    fr = task_frame(START, GOAL)
    for strategy, sign in ((1.0, +1), (0.0, -1)):
        g = generalize(learned_skill, START, GOAL, OBST, strategy)
        lat = fr.to_task(g.x)[:, 1] - fr.to_task(g.x_ordinary)[:, 1]
        assert sign * lat[np.argmax(np.abs(lat))] > 0.02
    over = generalize(learned_skill, START, GOAL, OBST, 0.8)
    assert over.x[:, 2].max() > OBST[2]


def test_one_reaction_not_two_half_reactions(learned_skill):
    """Midway between the demonstrated distances the detour is one bump whose
    peak sits at the obstacle (blending forcing terms on the canonical phase
    gives two half-detours at the two demonstrated places)."""
    lo, hi = learned_skill.ranges["distance"]
    start, goal = np.array([0.02, 0.03, 0.0]), np.array([0.20, 0.09, 0.0])
    fr = task_frame(start, goal)
    u = 0.5 * (lo + hi)
    obst = np.r_[start[:2] + (goal[:2] - start[:2]) * u, 0.02]
    g = generalize(learned_skill, start, goal, obst, 1.0)
    xt = fr.to_task(g.x)
    lat = xt[:, 1]
    i = int(np.argmax(lat))
    # the detour is centred on the obstacle (its upper half's centroid along the path)
    top = lat > 0.5 * lat.max()
    centre = float(np.sum(xt[top, 0] * lat[top]) / np.sum(lat[top]))
    assert abs(centre - u * fr.length) < 0.01
    # unimodal: the lateral deviation rises to its peak and falls, no second hump;
    # a flat top may ripple (0.2 mm on a 35 mm detour with the path-fitted DMP),
    # two half-detours would dip by about half the peak between them
    smooth = np.convolve(lat, np.ones(25) / 25, mode="same")
    peak = float(smooth.max())
    big = np.flatnonzero(smooth > 0.1 * peak)  # the detour, not the ordinary path's own bow
    up, down = smooth[big[0]:i + 1], smooth[i:big[-1] + 1]
    dip_before = np.maximum.accumulate(up) - up
    rise_after = down - np.minimum.accumulate(down)
    assert dip_before.max() <= 0.02 * peak and rise_after.max() <= 0.02 * peak


def test_reproduces_a_demonstrated_condition(learned_skill, synthetic_trials):
    from reflexd.daemon.recording.learn import movement_span

    trials = [t for t in synthetic_trials if t.label.key == "long/low/left"]
    peaks = []
    for t in trials:
        i0, i1 = movement_span(t.t_s, t.p_board_tool_m)
        x = t.p_board_tool_m[i0:i1 + 1]
        fr = task_frame(x[0], x[-1])
        peaks.append(fr.to_task(x)[:, 1].max())
    t = trials[0]
    o = t.obstacle
    g = generalize(learned_skill, t.start_board_m, t.goal_board_m,
                   np.r_[o.p_board_m, o.height_m], 1.0)
    fr = task_frame(t.start_board_m, t.goal_board_m)
    assert abs(fr.to_task(g.x)[:, 1].max() - np.mean(peaks)) < 0.25 * np.mean(peaks)


def test_online_steppers_reproduce_the_reference(learned_skill):
    g = generalize(learned_skill, START, GOAL, OBST, LEFT_FORWARD)
    pos, k = reference_steppers(learned_skill, g)
    n = g.t_s.shape[0]
    X = np.empty((n, 3))
    S = np.empty(n)
    for i in range(n):
        X[i] = pos.step()[0]
        S[i] = k.step()[0, 0]
    np.testing.assert_allclose(X, g.x, atol=1e-9)
    np.testing.assert_allclose(S, g.stiffness, atol=1e-9)


@pytest.mark.parametrize("obst, strategy, what", [
    (np.r_[OBST[:2], 0.12], LEFT_FORWARD, "height"),
    (np.array([0.30, 0.05, 0.04]), LEFT_FORWARD, "off the"),
    (np.array([0.10, -0.02, 0.04]), LEFT_FORWARD, "off the"),
    (OBST, 1.7, "strategy"),
    (np.array([0.175, 0.0425, 0.04]), LEFT_FORWARD, "distance"),
])
def test_out_of_range_inputs_are_refused(learned_skill, obst, strategy, what):
    with pytest.raises(GeneralizationError, match=what):
        generalize(learned_skill, START, GOAL, obst, strategy)


def test_extrapolation_on_request_never_gives_nan(learned_skill):
    g = generalize(learned_skill, START, GOAL, np.r_[OBST[:2], 0.12], LEFT_FORWARD,
                   extrapolate=True)
    assert np.all(np.isfinite(g.x)) and any("extrapolating" in n for n in g.notes)


def test_far_outside_every_set_falls_back_to_the_nearest_rule(learned_skill):
    g = generalize(learned_skill, START, GOAL, np.r_[OBST[:2], 5.0], 40.0, extrapolate=True,
                   guard=False)
    assert g.fallback == "nearest_rule"
    assert np.all(np.isfinite(g.x)) and np.all(np.isfinite(g.stiffness))
    assert g.weights.sum() == pytest.approx(1.0) and np.all(g.weights >= 0)
    assert any("fallback" in n for n in g.notes)


def test_no_obstacle_gives_the_ordinary_skill(learned_skill):
    g = generalize(learned_skill, START, GOAL)
    np.testing.assert_array_equal(g.x, g.x_ordinary)
    assert np.linalg.norm(g.x[-1] - GOAL) < 1e-3
    assert g.clearance_m == np.inf


@pytest.mark.parametrize("kw, what", [
    (dict(start=[np.nan, 0, 0]), "start"),
    (dict(goal=[0.1, 0.2]), "goal"),
    (dict(start=[0.5, 0.05, 0.0]), "off the"),
    (dict(start=GOAL), "1 mm"),
])
def test_bad_tasks_are_refused(learned_skill, kw, what):
    args = dict(start=START, goal=GOAL) | kw
    with pytest.raises(GeneralizationError, match=what):
        generalize(learned_skill, args["start"], args["goal"])
