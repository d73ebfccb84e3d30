"""The per-step float paths of the simulated plant and the passive law are the array
arithmetic they replace, bit for bit: the hand's force, the arm's board-to-device map
of it, and the passive law's clip."""

from __future__ import annotations

import numpy as np
import pytest

from reflexd.daemon.loop.tick import PassiveLaw
from reflexd.drivers.touch.model import TouchModel
from reflexd.drivers.types import TrialLabel
from reflexd.sim_backend.arm import SimArm, _signed_permutation
from reflexd.sim_backend.demonstrator.hand import SimHand
from reflexd.sim_backend.demonstrator.trials import synthesize_condition


def array_force(hand: SimHand, t_s: float, p: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The hand's force as (3,) array arithmetic (the expression the float path must equal)."""
    p_t, v_t = hand.target(t_s)
    f = hand.stiffness_n_m * (p_t - p) + hand.damping_n_s_m * (v_t - v)
    norm = float(np.linalg.norm(f))
    if norm > hand.max_force_n:
        f *= hand.max_force_n / norm
    return f


@pytest.fixture(scope="module")
def hand() -> SimHand:
    return SimHand(synthesize_condition(TrialLabel(), 2, 0), lead_in_s=0.05, tail_s=0.05)


def test_the_hands_force_is_the_array_arithmetic_bit_for_bit(hand: SimHand) -> None:
    rng = np.random.default_rng(7)
    n = 4000
    # on the script's grid (as the arm asks), between samples, and beyond both ends
    times = np.concatenate([np.arange(n // 2) * hand.period_s * 3,
                            rng.uniform(-0.1, hand.duration_s + 0.1, n // 2)])
    bounded = 0
    for t in times.tolist():
        p_t, v_t = hand.target(t)
        # tracking errors of micrometres (as in a demonstration) up to centimetres (the bound binds)
        scale = 10.0 ** rng.uniform(-6, -1)
        p = p_t + rng.normal(0.0, scale, 3)
        v = v_t + rng.normal(0.0, 10 * scale, 3)
        expected = array_force(hand, t, p, v)
        got = hand.force_board_n(t, p, v)
        assert got.dtype == np.float64 and got.shape == (3,)
        np.testing.assert_array_equal(got.view(np.int64), expected.view(np.int64), err_msg=f"t = {t!r}")
        # sequences give the same force as arrays
        np.testing.assert_array_equal(hand.force_board_n(t, p.tolist(), v.tolist()), got)
        bounded += bool(np.linalg.norm(expected) >= hand.max_force_n * (1 - 1e-12))
    assert 100 < bounded < n - 100  # both branches ran


def test_the_hands_force_passes_a_nan_through_and_refuses_a_wrong_shape(hand: SimHand) -> None:
    f = hand.force_board_n(0.3, [np.nan, 0.0, 0.0], [0.0, 0.0, 0.0])
    # as the array arithmetic: x is NaN, the norm is NaN, so nothing is bounded
    assert np.isnan(f[0]) and np.isfinite(f[1:]).all()
    np.testing.assert_array_equal(f, array_force(hand, 0.3, np.array([np.nan, 0.0, 0.0]), np.zeros(3)))
    with pytest.raises(ValueError, match="3 numbers"):
        hand.force_board_n(0.3, [0.0, 0.0], [0.0, 0.0, 0.0])


def test_the_arms_board_to_device_map_is_the_matrix_product() -> None:
    arm = SimArm()
    assert arm._R_perm is not None  # the board's fixed axis map
    rng = np.random.default_rng(3)
    R = arm._R_device_board
    for _ in range(200):
        v = rng.normal(0.0, 10.0 ** rng.uniform(-4, 2), 3)
        np.testing.assert_array_equal(arm._board_to_device_vector(v.tolist()), R @ v)
    # a rotation that is not an axis map takes numpy's product
    c, s = np.cos(0.3), np.sin(0.3)
    assert _signed_permutation([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) is None
    assert _signed_permutation([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]) == \
        ((1, -1.0), (2, 1.0), (0, 1.0))
    arm._R_perm = None
    arm._R_device_board = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    v = rng.normal(0.0, 1.0, 3)
    np.testing.assert_array_equal(arm._board_to_device_vector(v.tolist()), arm._R_device_board @ v)


def test_the_passive_law_is_np_clip_bit_for_bit() -> None:
    model = TouchModel()
    rng = np.random.default_rng(5)
    tau_max = np.array([0.2, 0.05, 0.02])  # low limits: the clip binds on some joints
    law = PassiveLaw(model, tau_max)
    seen_sat = np.zeros(3, dtype=bool)
    seen_free = np.zeros(3, dtype=bool)
    for k in range(3000):
        q = rng.uniform(-1.5, 1.5, 3)
        if k % 500 == 0:
            q[1] = np.nan  # NaN in, NaN out, counted as saturated (np.not_equal)
        g = model.gravity(q)
        terms = law.step(q, np.zeros(3), q, np.zeros(3), np.zeros(3), 1.0)
        clipped = np.clip(g, -tau_max, tau_max)
        np.testing.assert_array_equal(terms.tau_unclamped_nm.view(np.int64), g.view(np.int64))
        np.testing.assert_array_equal(terms.tau_nm.view(np.int64), clipped.view(np.int64))
        np.testing.assert_array_equal(terms.saturated, np.not_equal(clipped, g))
        seen_sat |= terms.saturated
        seen_free |= ~terms.saturated
    assert seen_sat[1:].all() and seen_free.all()
    # zero torque: the terms stay zero
    zero = PassiveLaw(model, tau_max, gravity_compensation=False)
    t = zero.step(np.array([0.1, 0.7, 1.1]), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 1.0)
    assert not t.tau_nm.any() and not t.saturated.any()


def test_the_return_goes_back_along_the_path_faster_and_the_trials_are_played_the_same():
    from reflexd.sim_backend.demonstrator import hand as hand_module
    from reflexd.sim_backend.demonstrator.config import DemoConfig, condition_labels

    motions = synthesize_condition(list(condition_labels())[3], 3, 0, DemoConfig(), None)
    slow, fast = SimHand(motions, return_speed=1.0), SimHand(motions)
    path = np.asarray(motions[0].hand_board_m)
    back = hand_module._reversed_at(path, 2.0)
    assert abs(back.shape[0] - (path.shape[0] + 1) / 2) <= 1  # half the samples
    np.testing.assert_array_equal(back[0], path[-1])
    np.testing.assert_array_equal(back[-1], path[0])
    odd = path[: path.shape[0] - (path.shape[0] - 1) % 2]  # an odd count: exactly every second sample
    np.testing.assert_array_equal(hand_module._reversed_at(odd, 2.0), odd[::-1][::2])
    np.testing.assert_array_equal(hand_module._reversed_at(path, 1.0), path[::-1])
    # the trials are played from their own starts as before; only the returns are shorter
    saved = sum(np.asarray(m.hand_board_m).shape[0] for m in motions[:-1]) // 2
    assert abs((slow._p.shape[0] - fast._p.shape[0]) - saved) <= len(motions)
    for a, b in zip(slow.trials, fast.trials, strict=True):
        np.testing.assert_array_equal(slow._p[a.first_sample:a.first_sample + a.samples],
                                      fast._p[b.first_sample:b.first_sample + b.samples])
        np.testing.assert_array_equal(slow._b[a.first_sample:a.first_sample + a.samples],
                                      fast._b[b.first_sample:b.first_sample + b.samples])
    with pytest.raises(ValueError, match="return_speed"):
        SimHand(motions, return_speed=0.0)
