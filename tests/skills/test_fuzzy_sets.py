"""Two-sided Gaussian sets and the sets built from demonstrated levels
(reflexd.skills.fuzzy.level_widths): eq. (30) on each side, crossovers at the
midpoints, the demonstrated class dominant at its condition, the nearest level
outside the range."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from reflexd.skills.fuzzy import RuleBase, level_widths

DIRECTIONS = [0.0, 0.8, 1.0]  # the paper's right, forward, left


def two_sided_mu(x: float, c: float, below: float, above: float) -> float:
    """Eq. (30) with the width of the side x is on."""
    w = above if x > c else below
    return math.exp(-(((x - c) / w) ** 2))


def naive_two_sided(rb: RuleBase, x) -> np.ndarray:
    s = np.array([math.prod(two_sided_mu(x[i], rb.centres[j, i], rb.widths[j, i],
                                         rb.widths_above[j, i]) for i in range(rb.n_inputs))
                  for j in range(rb.n_rules)])
    return s / s.sum()


def random_two_sided(rng: np.random.Generator, n_rules: int, n_in: int) -> RuleBase:
    return RuleBase([f"x{i}" for i in range(n_in)], rng.uniform(-1, 1, (n_rules, n_in)),
                    rng.uniform(0.2, 1.5, (n_rules, n_in)),
                    widths_above=rng.uniform(0.2, 1.5, (n_rules, n_in)))


def grid_base(width_factor: float = 0.45) -> RuleBase:
    """The paper's 12 classes: 2 distance fractions x 2 heights (m) x 3 directions,
    sets from the levels."""
    centres = np.array(list(itertools.product([0.33, 0.61], [0.02, 0.08], DIRECTIONS)))
    sides = [level_widths(centres[:, i], width_factor) for i in range(3)]
    return RuleBase(["distance", "height", "strategy"], centres,
                    np.column_stack([b for b, _ in sides]),
                    widths_above=np.column_stack([a for _, a in sides]))


def test_level_widths_of_the_paper_directions() -> None:
    below, above = level_widths(DIRECTIONS, 0.5)
    # each side: half the gap to the neighbour there; outward sides: half the largest gap
    np.testing.assert_allclose(below, [0.4, 0.4, 0.1])
    np.testing.assert_allclose(above, [0.4, 0.1, 0.4])
    # trial scatter within 10 % of the range is one level; one level: width 1
    b, a = level_widths([0.0, 0.01, 0.8, 0.79, 1.0], 0.5)
    np.testing.assert_allclose(b, [0.395, 0.395, 0.395, 0.395, 0.1025], atol=1e-12)
    np.testing.assert_array_equal(level_widths([0.3, 0.3], 0.45), ([1.0, 1.0], [1.0, 1.0]))
    for bad in ([], [np.nan, 1.0]):
        with pytest.raises(ValueError, match="values"):
            level_widths(bad)
    with pytest.raises(ValueError, match="width_factor"):
        level_widths(DIRECTIONS, 0.0)


@pytest.mark.parametrize("n_rules,n_in", [(1, 1), (3, 2), (12, 3), (40, 3), (200, 4)])
def test_two_sided_weights_are_eq30_per_side_in_both_kernels(n_rules: int, n_in: int) -> None:
    rng = np.random.default_rng(20 + n_rules + n_in)
    for _ in range(10):
        rb = random_two_sided(rng, n_rules, n_in)
        out = np.empty(n_rules)
        for x in [rng.uniform(-1.5, 1.5, n_in) for _ in range(5)]:
            info = rb.blend_weights(x)
            np.testing.assert_allclose(info.weights, naive_two_sided(rb, x), rtol=1e-12)
            assert rb.blend_into(x, out) == info.max_strength
            np.testing.assert_array_equal(out, info.weights)
            np.testing.assert_allclose(
                rb.firing(x),
                [math.prod(two_sided_mu(x[i], rb.centres[j, i], rb.widths[j, i],
                                        rb.widths_above[j, i]) for i in range(n_in))
                 for j in range(n_rules)], rtol=1e-12)


def test_two_sided_far_away_picks_the_nearest_in_normalised_distance() -> None:
    rb = RuleBase(["a"], [[0.0], [1.0]], [[10.0], [0.1]], widths_above=[[0.1], [10.0]])
    # 1e200 above both: d = (1e200/0.1)^2 for rule 0 and ((1e200-1)/10)^2 for rule 1
    assert rb.blend_weights([1e200]).nearest == 1
    assert rb.blend_weights([-1e200]).nearest == 0
    assert rb.blend_weights([-1e200]).fallback == "nearest_rule"


def test_crossovers_sit_at_the_midpoints_and_the_blend_is_logistic() -> None:
    wf = 0.45
    b, a = level_widths(DIRECTIONS, wf)
    rb = RuleBase(["strategy"], np.array(DIRECTIONS)[:, None], b[:, None], widths_above=a[:, None])
    for j, k in ((0, 1), (1, 2)):
        mid = 0.5 * (DIRECTIONS[j] + DIRECTIONS[k])
        f = rb.firing([mid])
        assert f[j] == pytest.approx(f[k], rel=1e-12)
        # between two adjacent levels the pair's share is the logistic of the gap fraction
        for u in np.linspace(0.0, 1.0, 11):
            x = DIRECTIONS[j] + u * (DIRECTIONS[k] - DIRECTIONS[j])
            f = rb.firing([x])
            assert f[k] / (f[j] + f[k]) == pytest.approx(1.0 / (1.0 + math.exp((1 - 2 * u) / wf**2)),
                                                         rel=1e-12)
    # monotone from right to left, every step distinct
    xs = np.linspace(0.0, 1.0, 51)
    left = np.array([rb.blend_weights([x]).weights[2] for x in xs])
    right = np.array([rb.blend_weights([x]).weights[0] for x in xs])
    assert np.all(np.diff(left) > 0) and np.all(np.diff(right) < 0)


def test_gap_to_the_nearest_level_only_does_not_interpolate() -> None:
    """The construction this replaces: one width per set, from the gap to the
    nearest other level. 'right' gets four times the others' width, 0.4 (the
    right/forward midpoint) is still pure right and far beyond 'left' the widest
    set wins."""
    gaps = np.array([0.8, 0.2, 0.2])
    old = RuleBase(["strategy"], np.array(DIRECTIONS)[:, None], 0.6 * gaps[:, None])
    assert old.blend_weights([0.4]).weights[0] > 0.99
    assert old.blend_weights([3.0]).nearest == 0
    new = grid_base()
    x = [0.33, 0.02, 0.4]
    w = new.blend_weights(x).weights
    right, forward = w[0], w[1]
    assert right == pytest.approx(forward, rel=1e-9)


def test_the_demonstrated_class_dominates_its_condition() -> None:
    rb = grid_base()
    for j in range(rb.n_rules):
        assert rb.blend_weights(rb.centres[j]).weights[j] >= 0.95


@pytest.mark.parametrize("x, level", [(-0.5, 0.0), (-40.0, 0.0), (1.3, 1.0), (40.0, 1.0),
                                      (1e6, 1.0)])
def test_outside_the_range_the_nearest_level_wins(x: float, level: float) -> None:
    rb = grid_base()
    info = rb.blend_weights([0.33, 0.02, x])
    assert rb.centres[info.nearest, 2] == level
    assert rb.centres[info.nearest, 0] == 0.33 and rb.centres[info.nearest, 1] == 0.02


def test_two_sided_round_trip_and_symmetric_files_unchanged() -> None:
    rb = grid_base()
    d = json.loads(json.dumps(rb.to_dict()))
    back = RuleBase.from_dict(d)
    assert back.two_sided
    np.testing.assert_array_equal(back.widths_above, rb.widths_above)
    x = [0.5, 0.05, 0.9]
    np.testing.assert_array_equal(back.blend_weights(x).weights, rb.blend_weights(x).weights)
    sym = RuleBase(["a"], [[0.0], [1.0]], [[0.5], [0.5]])
    assert "widths_above" not in sym.to_dict() and not sym.two_sided
    np.testing.assert_array_equal(sym.widths_above, sym.widths)
    scaled = rb.rescaled({"distance": 2.0})
    np.testing.assert_allclose(scaled.blend_weights([1.0, 0.05, 0.9]).weights,
                               rb.blend_weights([0.5, 0.05, 0.9]).weights, rtol=1e-12)
    bad = rb.to_dict() | {"widths_above": rb.to_dict()["widths_above"][:-1]}
    with pytest.raises(ValueError, match="widths_above"):
        RuleBase.from_dict(bad)
    with pytest.raises(ValueError, match="width above the centre of rule 0"):
        RuleBase(["a"], [[0.0]], [[1.0]], widths_above=[[0.0]])
