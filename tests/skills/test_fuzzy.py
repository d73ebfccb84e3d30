"""Tests of reflexd.skills.fuzzy: eqs. (11), (30), (34) and inputs far outside every set."""

from __future__ import annotations

import itertools
import json
import math
from decimal import Context, Decimal

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reflexd.skills import fuzzy
from reflexd.skills.fuzzy import BlendInfo, RuleBase, rescale_metric

NAMES3 = ["distance", "height", "direction"]


def naive_weights(rb: RuleBase, x: np.ndarray) -> np.ndarray:
    """Eq. (11) literally: products of eq. (30) memberships over their sum."""
    strengths = []
    for j in range(rb.n_rules):
        p = 1.0
        for i in range(rb.n_inputs):
            p *= math.exp(-(((x[i] - rb.centres[j, i]) / rb.widths[j, i]) ** 2))
        strengths.append(p)
    s = np.array(strengths)
    return s / s.sum()


def exact_nearest(rb: RuleBase, x) -> int:
    """Nearest rule in width-normalised distance, with unbounded decimal exponents."""
    ctx = Context(prec=60, Emax=10**6, Emin=-(10**6))
    best, best_j = None, -1
    for j in range(rb.n_rules):
        d = Decimal(0)
        for i in range(rb.n_inputs):
            z = ctx.divide(ctx.subtract(Decimal(float(x[i])), Decimal(float(rb.centres[j, i]))),
                           Decimal(float(rb.widths[j, i])))
            d = ctx.add(d, ctx.multiply(z, z))
        if best is None or d < best:
            best, best_j = d, j
    return best_j


def paper_base() -> RuleBase:
    """12 rules: 2 distance fractions x 2 heights (m) x 3 directions."""
    centres = np.array(list(itertools.product([0.33, 0.58], [0.02, 0.08], [0.0, 0.8, 1.0])))
    widths = np.tile([0.15, 0.03, 0.3], (12, 1))
    return RuleBase(NAMES3, centres, widths,
                    input_kinds=["path_fraction", "absolute", "strategy"])


def random_base(rng: np.random.Generator, n_rules: int, n_in: int) -> RuleBase:
    return RuleBase([f"x{i}" for i in range(n_in)],
                    rng.uniform(-1.0, 1.0, (n_rules, n_in)),
                    rng.uniform(0.2, 1.5, (n_rules, n_in)))


# Python kernel (R * n <= 80) and numpy kernel (R * n > 80).
SIZES = [(1, 1), (3, 2), (12, 3), (5, 7), (40, 3), (200, 4)]


@pytest.mark.parametrize("n_rules,n_in", SIZES)
def test_weights_equal_centre_average_formula(n_rules: int, n_in: int) -> None:
    rng = np.random.default_rng(100 + n_rules * 10 + n_in)
    for _ in range(20):
        rb = random_base(rng, n_rules, n_in)
        x = rng.uniform(-1.5, 1.5, n_in)
        info = rb.blend_weights(x)
        ref = naive_weights(rb, x)
        np.testing.assert_allclose(info.weights, ref, rtol=1e-12, atol=0.0)
        assert math.isclose(info.weights.sum(), 1.0, rel_tol=1e-14)
        assert math.isclose(info.max_strength, float(rb.firing(x).max()), rel_tol=1e-12)
        assert (info.fallback is None) == (info.max_strength >= rb.fallback_floor)
        assert info.nearest == int(np.argmax(ref))


def test_python_and_numpy_kernels_are_both_exercised() -> None:
    small = random_base(np.random.default_rng(0), 12, 3)
    large = random_base(np.random.default_rng(0), 40, 3)
    assert small._use_py and not large._use_py


def test_firing_is_product_of_eq30_memberships() -> None:
    rng = np.random.default_rng(1)
    rb = random_base(rng, 6, 3)
    x = rng.uniform(-1, 1, 3)
    ref = [math.prod(math.exp(-(((x[i] - rb.centres[j, i]) / rb.widths[j, i]) ** 2))
                     for i in range(3)) for j in range(6)]
    np.testing.assert_allclose(rb.firing(x), ref, rtol=1e-13)
    # eq. (30) is exp(-(d/w)^2), not exp(-d^2 / (2 w^2)): one width away gives e^-1.
    one = RuleBase(["a"], [[0.0]], [[0.5]])
    assert math.isclose(float(one.firing([0.5])[0]), math.exp(-1.0), rel_tol=1e-15)


def test_blend_is_eq11_output() -> None:
    rng = np.random.default_rng(2)
    rb = paper_base()
    y = rng.normal(size=12)
    theta = rng.normal(size=(12, 4, 5))
    for _ in range(10):
        x = np.array([rng.uniform(0, 1), rng.uniform(0, 0.1), rng.uniform(0, 1)])
        w = naive_weights(rb, x)
        assert math.isclose(float(rb.blend(x, y)), float(w @ y), rel_tol=1e-12, abs_tol=1e-14)
        np.testing.assert_allclose(rb.blend(x, theta), np.tensordot(w, theta, 1),
                                   rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match="values"):
        rb.blend([0.3, 0.02, 0.0], np.zeros(11))


def test_rule_centre_with_narrow_sets_dominates() -> None:
    rng = np.random.default_rng(3)
    centres = rng.uniform(0, 1, (12, 3))
    rb = RuleBase(NAMES3, centres, np.full((12, 3), 0.01))
    for j in range(12):
        info = rb.blend_weights(centres[j])
        assert info.nearest == j
        assert info.weights[j] > 1.0 - 1e-12
        assert info.max_strength == 1.0
        assert info.fallback is None


EXTREME_POINTS = [
    [1e6, 0.0, 0.0],
    [-1e6, 1e6, -1e6],
    [-1e300, 0.0, 0.5],
    [1e300, -1e300, 1e300],
    [1.7e308, -1.7e308, 0.0],
    [0.5, 5e307, 0.5],
]


@pytest.mark.parametrize("n_rules", [12, 1000])
@pytest.mark.parametrize("x", EXTREME_POINTS)
def test_extreme_inputs_fall_back_to_nearest_rule(n_rules: int, x: list[float]) -> None:
    rng = np.random.default_rng(4)
    rb = RuleBase(NAMES3, rng.uniform(-1, 1, (n_rules, 3)), rng.uniform(0.05, 2.0, (n_rules, 3)))
    info = rb.blend_weights(x)
    assert np.all(np.isfinite(info.weights))
    assert math.isclose(info.weights.sum(), 1.0, rel_tol=1e-14)
    assert info.fallback == "nearest_rule"
    assert 0.0 <= info.max_strength < rb.fallback_floor
    assert info.nearest == exact_nearest(rb, x)
    assert info.weights[info.nearest] == pytest.approx(1.0, abs=1e-12)


def test_huge_width_ratios() -> None:
    rng = np.random.default_rng(5)
    widths = 10.0 ** rng.uniform(-150, 150, (30, 3))
    rb = RuleBase(NAMES3, rng.uniform(-1, 1, (30, 3)), widths)
    for x in ([0.1, 0.2, 0.3], [1e6, -1e6, 3.0], [-1e300, 1e200, 1e-300]):
        info = rb.blend_weights(x)
        assert np.all(np.isfinite(info.weights))
        assert math.isclose(info.weights.sum(), 1.0, rel_tol=1e-14)
        assert info.nearest == exact_nearest(rb, x)


def test_fallback_floor_is_configurable_and_weights_stay_eq11() -> None:
    rb = RuleBase(["a"], [[0.0], [1.0]], [[1.0], [1.0]], fallback_floor=1e-3)
    # d = 3^2 = 9 and 2^2 = 4 -> strength e^-4 = 0.018 (> 1e-3): no fallback.
    assert rb.blend_weights([3.0]).fallback is None
    info = rb.blend_weights([4.0])  # e^-9 = 1.2e-4 < 1e-3
    assert info.fallback == "nearest_rule"
    assert info.nearest == 1
    # Below the floor the weights are not forced to one-hot: still eq. (11).
    np.testing.assert_allclose(info.weights, naive_weights(rb, np.array([4.0])), rtol=1e-12)


def test_exact_tie_far_away_is_shared() -> None:
    rb = RuleBase(["a"], [[-1.0], [1.0]], [[1.0], [1.0]])
    np.testing.assert_array_equal(rb.blend_weights([0.0]).weights, [0.5, 0.5])
    np.testing.assert_array_equal(rb.blend_weights([1e6]).weights, [0.0, 1.0])
    sym = RuleBase(["a", "b"], [[1.0, 0.0], [0.0, 1.0]], [[1.0, 1.0], [1.0, 1.0]])
    np.testing.assert_array_equal(sym.blend_weights([1e300, 1e300]).weights, [0.5, 0.5])


@pytest.mark.parametrize("n_rules,n_in", SIZES)
def test_blend_into_equals_blend_weights(n_rules: int, n_in: int) -> None:
    rng = np.random.default_rng(6)
    rb = random_base(rng, n_rules, n_in)
    out = np.empty(n_rules)
    points = [rng.uniform(-2, 2, n_in) for _ in range(10)]
    points += [np.full(n_in, 1e300), np.full(n_in, -1e7)]
    for x in points:
        strength = rb.blend_into(x, out)
        info = rb.blend_weights(x)
        np.testing.assert_array_equal(out, info.weights)
        assert strength == info.max_strength


def test_blend_weights_writes_into_out() -> None:
    rb = paper_base()
    out = np.zeros(12)
    info = rb.blend_weights([0.4, 0.05, 0.7], out=out)
    assert info.weights is out
    assert out.sum() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="out"):
        rb.blend_weights([0.4, 0.05, 0.7], out=np.zeros(11))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_is_named(bad: float) -> None:
    rb = paper_base()
    out = np.empty(12)
    with pytest.raises(ValueError, match="'height'"):
        rb.blend_weights([0.3, bad, 0.0])
    with pytest.raises(ValueError, match="'height'"):
        rb.blend_into(np.array([0.3, bad, 0.0]), out)
    with pytest.raises(ValueError, match="'height'"):
        rb.firing([0.3, bad, 0.0])


def test_wrong_shapes_rejected() -> None:
    rb = paper_base()
    with pytest.raises(ValueError, match="shape"):
        rb.blend_weights([0.3, 0.0])
    with pytest.raises(ValueError, match="out_weights"):
        rb.blend_into(np.zeros(3), np.empty(13))
    with pytest.raises(ValueError, match="out_weights"):
        rb.blend_into(np.zeros(3), np.empty(12, dtype=np.float32))


@pytest.mark.parametrize("bad_width", [0.0, -0.1, math.inf, math.nan, 1e-320])
def test_bad_width_names_rule_and_input(bad_width: float) -> None:
    widths = np.ones((4, 3))
    widths[2, 1] = bad_width
    with pytest.raises(ValueError, match=r"rule 2, input 'height'"):
        RuleBase(NAMES3, np.zeros((4, 3)), widths)


def test_bad_constructor_arguments() -> None:
    with pytest.raises(ValueError, match=r"rule 1, input 'direction'"):
        RuleBase(NAMES3, [[0, 0, 0], [0, 0, math.nan]], np.ones((2, 3)))
    with pytest.raises(ValueError, match="centres"):
        RuleBase(NAMES3, np.zeros((2, 2)), np.ones((2, 2)))
    with pytest.raises(ValueError, match="widths"):
        RuleBase(NAMES3, np.zeros((2, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="unique"):
        RuleBase(["a", "a"], np.zeros((1, 2)), np.ones((1, 2)))
    with pytest.raises(ValueError, match="rule_names"):
        RuleBase(["a"], np.zeros((2, 1)), np.ones((2, 1)), rule_names=["r"])
    with pytest.raises(ValueError, match="input_kinds"):
        RuleBase(["a"], np.zeros((1, 1)), np.ones((1, 1)), input_kinds=["metres"])
    with pytest.raises(ValueError, match="fallback_floor"):
        RuleBase(["a"], np.zeros((1, 1)), np.ones((1, 1)), fallback_floor=0.0)


def test_to_dict_round_trip_is_exact_through_json() -> None:
    rng = np.random.default_rng(7)
    rb = RuleBase(NAMES3, rng.normal(size=(12, 3)), rng.uniform(1e-3, 3, (12, 3)),
                  rule_names=[f"R{j}" for j in range(12)],
                  input_kinds=["path_fraction", "absolute", "strategy"], fallback_floor=1e-7)
    back = RuleBase.from_dict(json.loads(json.dumps(rb.to_dict())))
    np.testing.assert_array_equal(back.centres, rb.centres)
    np.testing.assert_array_equal(back.widths, rb.widths)
    assert back.input_names == rb.input_names
    assert back.rule_names == rb.rule_names
    assert back.input_kinds == rb.input_kinds
    assert back.fallback_floor == rb.fallback_floor
    assert back.to_dict() == rb.to_dict()
    x = [0.1, -0.2, 0.3]
    np.testing.assert_array_equal(back.blend_weights(x).weights, rb.blend_weights(x).weights)


@pytest.mark.parametrize(
    "mutate,key",
    [
        (lambda d: d.pop("centres"), "centres"),
        (lambda d: d.pop("input_names"), "input_names"),
        (lambda d: d.update(extra=1), "extra"),
        (lambda d: d.update(centres="0.3"), "centres"),
        (lambda d: d["centres"][1].__setitem__(0, "0.3"), "centres"),
        (lambda d: d["widths"][0].__setitem__(2, True), "widths"),
        (lambda d: d["widths"][0].pop(), "widths"),
        (lambda d: d["widths"].pop(), "widths"),
        (lambda d: d.update(input_names=[1, 2, 3]), "input_names"),
        (lambda d: d.update(rule_names="abc"), "rule_names"),
        (lambda d: d.update(input_kinds=["absolute"] * 2), "input_kinds"),
        (lambda d: d.update(fallback_floor="1e-9"), "fallback_floor"),
    ],
)
def test_from_dict_rejects_bad_data_naming_key(mutate, key: str) -> None:
    d = paper_base().to_dict()
    mutate(d)
    with pytest.raises(ValueError, match=key):
        RuleBase.from_dict(d)


def test_from_dict_rejects_bad_width_naming_rule() -> None:
    d = paper_base().to_dict()
    d["widths"][5][0] = -1.0
    with pytest.raises(ValueError, match=r"rule 5, input 'distance'"):
        RuleBase.from_dict(d)
    with pytest.raises(ValueError, match="mapping"):
        RuleBase.from_dict([1, 2])  # type: ignore[arg-type]


def test_rescale_metric_and_literal_eq34_agree() -> None:
    rb = paper_base()
    demo_len, new_len = 0.19, 0.143
    # Literal (34): scale the distance sets to the new path length.
    literal = rb.rescaled({"distance": new_len})
    rng = np.random.default_rng(8)
    for _ in range(10):
        dist_m = rng.uniform(0.0, new_len)
        height_m = rng.uniform(0.0, 0.1)
        direction = rng.uniform(0.0, 1.0)
        frac = rescale_metric(dist_m, new_len)
        w_frac = rb.blend_weights([frac, height_m, direction]).weights
        w_lit = literal.blend_weights([dist_m, height_m, direction]).weights
        np.testing.assert_allclose(w_frac, w_lit, rtol=1e-9, atol=1e-15)
        x = rb.task_inputs({"distance": dist_m, "height": height_m, "direction": direction},
                           new_len)
        np.testing.assert_array_equal(x, [frac, height_m, direction])
    # Height (absolute) and direction (strategy) keep their sets.
    np.testing.assert_array_equal(literal.centres[:, 1:], rb.centres[:, 1:])
    np.testing.assert_array_equal(literal.widths[:, 1:], rb.widths[:, 1:])
    assert rescale_metric(0.1, demo_len) == pytest.approx(0.1 / demo_len)
    with pytest.raises(ValueError, match="path_length_m"):
        rescale_metric(0.1, 0.0)
    with pytest.raises(ValueError, match="distance_m"):
        rescale_metric(math.nan, 1.0)
    with pytest.raises(ValueError, match="unknown input"):
        rb.rescaled({"speed": 2.0})
    with pytest.raises(ValueError, match="'height'"):
        rb.rescaled({"height": -1.0})
    with pytest.raises(ValueError, match="missing"):
        rb.task_inputs({"distance": 0.1}, new_len)


def test_blend_info_is_frozen() -> None:
    info = paper_base().blend_weights([0.4, 0.05, 0.5])
    assert isinstance(info, BlendInfo)
    with pytest.raises(AttributeError):
        info.fallback = "x"  # type: ignore[misc]


def test_kernel_generator_rejects_bad_n() -> None:
    with pytest.raises(ValueError):
        fuzzy.make_py_kernel(0)


@st.composite
def base_and_point(draw):
    n_in = draw(st.integers(1, 4))
    n_rules = draw(st.integers(1, 30))
    seed = draw(st.integers(0, 2**32 - 1))
    log_scale = draw(st.floats(-3, 3))
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n_rules, n_in)) * 10.0 ** log_scale
    widths = 10.0 ** rng.uniform(-2, 2, (n_rules, n_in)) * 10.0 ** log_scale
    x = draw(st.lists(st.floats(-1e308, 1e308, allow_nan=False, allow_infinity=False),
                      min_size=n_in, max_size=n_in))
    return RuleBase([f"x{i}" for i in range(n_in)], centres, widths), np.array(x)


@settings(max_examples=300, deadline=None)
@given(base_and_point())
def test_property_weights_are_finite_normalised_and_match_eq11(case) -> None:
    rb, x = case
    info = rb.blend_weights(x)
    assert np.all(np.isfinite(info.weights))
    assert np.all(info.weights >= 0.0)
    assert math.isclose(info.weights.sum(), 1.0, rel_tol=1e-13)
    assert (info.fallback is None) == (info.max_strength >= rb.fallback_floor)
    with np.errstate(over="ignore", under="ignore"):
        raw = rb.firing(x)
    total = raw.sum()
    if total > 1e-250:
        # Compare where eq. (11) is representable with full relative precision
        # (normal floats); below, the naive form itself has lost its digits.
        normal = raw > 1e-300
        np.testing.assert_allclose(info.weights[normal], raw[normal] / total, rtol=1e-11)
        assert np.all(info.weights[~normal] <= 2e-300 / total)
    out = np.empty(rb.n_rules)
    assert rb.blend_into(x, out) == info.max_strength
    np.testing.assert_array_equal(out, info.weights)
