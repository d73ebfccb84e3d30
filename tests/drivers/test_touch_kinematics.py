"""Tests of the Touch's closed-form kinematics and the board placement."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from reflexd.drivers.touch import kinematics as tk

GEOM = tk.DEFAULT_GEOMETRY


def _random_configurations(rng: np.random.Generator, n: int) -> np.ndarray:
    """(m, 3) joint angles uniformly inside the limits, away from the base-axis singularity."""
    lim = GEOM.limits_rad()
    v = rng.uniform(lim[:, 0], lim[:, 1], size=(n, 3))
    q = np.stack([v[:, 0], v[:, 1], v[:, 1] + v[:, 2]], axis=1)
    r = GEOM.l1_m * np.cos(q[:, 1]) + GEOM.l2_m * np.sin(q[:, 2])
    return q[r > 0.02]


def test_fk_at_home_is_the_origin_and_matches_the_formula() -> None:
    np.testing.assert_allclose(tk.fk(np.zeros(3)), np.zeros(3), atol=1e-15)
    # Upper arm straight up, lower arm horizontal toward the user.
    p = tk.fk(np.array([0.0, np.pi / 2, np.pi / 2]))
    np.testing.assert_allclose(p, [0.0, GEOM.l1_m + GEOM.l2_m, GEOM.l2_m - GEOM.l1_m], atol=1e-15)
    # A positive base angle swings the arm to device -x.
    assert tk.fk(np.array([0.5, 0.3, 0.4]))[0] < 0


def test_fk_ik_round_trip_on_random_configurations() -> None:
    q = _random_configurations(np.random.default_rng(1), 2000)
    assert q.shape[0] > 1500
    p = tk.fk(q)
    q_back = tk.ik(p)
    np.testing.assert_allclose(q_back, q, atol=1e-9, rtol=0)
    np.testing.assert_allclose(tk.fk(q_back), p, atol=1e-12, rtol=0)
    # Single vectors keep their shape.
    assert tk.ik(p[0]).shape == (3,)
    np.testing.assert_allclose(tk.ik(p[0]), q[0], atol=1e-9)


def test_ik_returns_the_elbow_up_branch() -> None:
    q = _random_configurations(np.random.default_rng(2), 500)
    q_back = tk.ik(tk.fk(q), check_limits=False)
    elbow = tk.serial_elbow_rad(q_back)
    assert np.all(np.abs(elbow) < np.pi / 2)
    # The other planar branch reaches the same point but is not returned.
    delta = elbow - np.pi / 2
    assert np.all((delta > -np.pi) & (delta < 0))


def test_jacobian_matches_central_differences() -> None:
    q = _random_configurations(np.random.default_rng(3), 200)
    jac = tk.jacobian(q)
    assert jac.shape == (q.shape[0], 3, 3)
    h = 1e-6
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = h
        fd = (tk.fk(q + dq) - tk.fk(q - dq)) / (2 * h)
        np.testing.assert_allclose(jac[:, :, j], fd, atol=1e-6, rtol=0)
    np.testing.assert_allclose(tk.jacobian(q[0]), jac[0], atol=0)


def test_board_axes_map_as_documented() -> None:
    place = tk.DEFAULT_PLACEMENT
    rot = place.R_device_board
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-15)
    assert np.isclose(np.linalg.det(rot), 1.0)
    origin = place.board_to_device(np.zeros(3))
    # Board z (up) is device +y; board x is device +x; board y is device -z.
    np.testing.assert_allclose(place.board_to_device(np.array([0, 0, 0.01])) - origin,
                               [0, 0.01, 0], atol=1e-15)
    np.testing.assert_allclose(place.board_to_device(np.array([0.01, 0, 0])) - origin,
                               [0.01, 0, 0], atol=1e-15)
    np.testing.assert_allclose(place.board_to_device(np.array([0, 0.01, 0])) - origin,
                               [0, 0, -0.01], atol=1e-15)


def test_board_device_round_trip_vectorised() -> None:
    p = np.random.default_rng(4).uniform(-0.2, 0.2, size=(100, 3))
    d = tk.board_to_device(p)
    assert d.shape == (100, 3)
    np.testing.assert_allclose(tk.device_to_board(d), p, atol=1e-15)
    np.testing.assert_allclose(tk.board_to_device(p[3]), d[3], atol=1e-15)


def test_whole_board_volume_is_reachable_within_joint_limits() -> None:
    xs = np.linspace(0.0, 0.21, 43)
    ys = np.linspace(0.0, 0.13, 27)
    zs = np.linspace(0.0, 0.12, 25)
    grid = np.array(list(itertools.product(xs, ys, zs)))
    q = tk.ik(tk.board_to_device(grid))  # raises if any point is out of reach or limits
    margin = tk.limit_margin_rad(q)
    assert margin.min() > 0.01
    assert np.all(tk.within_limits(q))
    np.testing.assert_allclose(tk.device_to_board(tk.fk(q)), grid, atol=1e-12)


def test_unreachable_point_raises_naming_it() -> None:
    with pytest.raises(ValueError, match=r"0\.5.*out of the arm's reach"):
        tk.ik(np.array([0.5, 0.0, 0.0]))
    # Inside the reach sphere but needing the shoulder below its lower limit.
    low = tk.fk(np.array([0.0, -0.3, 0.0]))
    with pytest.raises(ValueError, match="outside the joint limits"):
        tk.ik(low)
    assert tk.ik(low, check_limits=False)[1] == pytest.approx(-0.3, abs=1e-12)
    # The base axis, where q1 is undefined.
    with pytest.raises(ValueError, match="base axis"):
        tk.ik(np.array([0.0, 0.05, -GEOM.l1_m]))
    # One bad point in a batch names that point.
    batch = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.9, 0.0]])
    with pytest.raises(ValueError, match=r"\[0\.0, 0\.9, 0\.0\]"):
        tk.ik(batch)


def test_within_limits_uses_the_serial_elbow() -> None:
    # q3 absolute = 1.6 would violate an absolute elbow limit of 1.25, but the
    # serial elbow q3 - q2 = 0.6 is inside.
    q = np.array([0.0, 1.0, 1.6])
    assert tk.within_limits(q)
    assert not tk.within_limits(np.array([0.0, 0.2, 1.6]))  # serial elbow 1.4 > 1.25
    assert not tk.within_limits(np.array([1.0, 0.2, 0.2]))  # base beyond 0.98


def test_geometry_validates() -> None:
    with pytest.raises(ValueError, match="l1_m"):
        tk.TouchGeometry(l1_m=0.0)
    with pytest.raises(ValueError, match="elbow_limits_rad"):
        tk.TouchGeometry(elbow_limits_rad=(1.0, -1.0))
    with pytest.raises(ValueError, match="p_device_board_m"):
        tk.BoardPlacement(p_device_board_m=(0.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match="shape"):
        tk.fk(np.zeros(4))
