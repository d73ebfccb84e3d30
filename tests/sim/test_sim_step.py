"""The simulated arm's per-step fast paths give exactly what the checked, array
paths give: the boundary check's float path, the trusted sample constructor,
the sensor model in plain floats, the force's application point; and the
environment keeps every contact the tip needs."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pybullet as p
import pytest

from reflexd.drivers.arm import check_torque
from reflexd.drivers.errors import CommandRejected
from reflexd.drivers.touch.inertia import TOUCH_LIMITS
from reflexd.drivers.touch.kinematics import BoardPlacement
from reflexd.drivers.touch.model import TouchModel
from reflexd.drivers.types import ArmState
from reflexd.sim_backend.arm import SimArm
from reflexd.sim_backend.arm_config import SimArmConfig

NOMINAL = TouchModel()
Q_MID = (0.2, 0.7, 1.1)


def bits(a: object) -> bytes:
    """The exact bytes of a float or float array (tells -0.0 from 0.0)."""
    return np.asarray(a, dtype=np.float64).tobytes()


# -- the boundary check's float path -------------------------------------------------

def _accepted_by_the_array_path(tau: np.ndarray) -> bool:
    """The array expressions of the check: finite and within the limits (1e-12 relative)."""
    return bool(np.all(np.isfinite(tau))
                and not np.any(np.abs(tau) > TOUCH_LIMITS.tau_max_nm * (1.0 + 1e-12)))


def test_the_float_check_accepts_and_refuses_exactly_as_the_array_check() -> None:
    lim = TOUCH_LIMITS.tau_max_nm
    at = lim * (1.0 + 1e-12)
    rng = np.random.default_rng(3)
    cases = [np.zeros(3), -np.zeros(3), lim.copy(), -lim, at, -at, np.nextafter(at, np.inf),
             np.array([np.nan, 0.0, 0.0]), np.array([0.0, np.inf, 0.0]), np.array([0.0, 0.0, -np.inf])]
    for j in range(3):
        over = np.zeros(3)
        over[j] = np.nextafter(at[j], np.inf)
        cases += [over, -over]
        edge = np.zeros(3)
        edge[j] = at[j]
        cases += [edge, -edge]
    cases += list(rng.uniform(-1.5, 1.5, size=(400, 3)) * lim)
    for tau in cases:
        if _accepted_by_the_array_path(tau):
            assert check_torque("arm", tau, TOUCH_LIMITS) is tau
        else:
            with pytest.raises(CommandRejected):
                check_torque("arm", tau, TOUCH_LIMITS)


def test_the_check_still_converts_other_inputs_and_names_what_is_wrong() -> None:
    out = check_torque("arm", [0.01, 0.0, -0.01], TOUCH_LIMITS)
    assert type(out) is np.ndarray and out.dtype == np.float64
    f32 = np.array([0.01, 0.0, 0.0], dtype=np.float32)
    assert check_torque("arm", f32, TOUCH_LIMITS).dtype == np.float64
    with pytest.raises(CommandRejected, match="joint 2 torque"):
        check_torque("arm", np.array([0.0, 1.0, 0.0]), TOUCH_LIMITS)
    with pytest.raises(CommandRejected, match="non-finite"):
        check_torque("arm", np.array([0.0, np.nan, 0.0]), TOUCH_LIMITS)
    with pytest.raises(CommandRejected, match="shape"):
        check_torque("arm", np.zeros(4), TOUCH_LIMITS)


# -- the trusted sample constructor ---------------------------------------------------

def test_trusted_sets_every_field_as_the_checked_constructor() -> None:
    names = [f.name for f in dataclasses.fields(ArmState)]
    values = dict(stamp_ns=7, q_rad=np.array([0.1, 0.2, 0.3]), qd_rad_s=np.array([1.0, 2.0, 3.0]),
                  gimbal_rad=np.array([4.0, 5.0, 6.0]), buttons=2,
                  p_board_tool_m=np.array([0.01, 0.02, 0.03]))
    assert list(values) == names  # the order of trusted's arguments
    checked, trusted = ArmState(**values), ArmState.trusted(*values.values())
    assert type(trusted) is ArmState
    for name in names:
        assert getattr(trusted, name) is getattr(checked, name)
    with pytest.raises(dataclasses.FrozenInstanceError):
        trusted.buttons = 0  # type: ignore[misc]


# -- the sensor model in plain floats ------------------------------------------------

def test_round_half_even_is_numpys_round_bit_for_bit() -> None:
    from reflexd.sim_backend.arm import _round_half_even

    xs = [0.5, 1.5, 2.5, -0.5, -1.5, -2.5, 0.49999999999999994, -0.3, -0.0, 0.0, 0.3,
          2.0**52 + 1, -(2.0**53), 1e300, math.inf, -math.inf]
    xs += np.random.default_rng(5).normal(0.0, 2e3, 500).tolist()
    for x in xs:
        assert bits(_round_half_even(x)) == bits(np.round(np.float64(x))), x
    assert math.isnan(_round_half_even(math.nan))


def _array_measurement(cfg: SimArmConfig, q_true: np.ndarray, rng: np.random.Generator,
                       prev: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
    """The sensor model in array arithmetic (noise, quantisation, differenced and filtered velocity)."""
    q = q_true.copy()
    if cfg.sensor_noise_rad > 0:
        q += cfg.sensor_noise_rad * rng.standard_normal(3)
    if cfg.encoder_resolution_rad > 0:
        q = np.round(q / cfg.encoder_resolution_rad) * cfg.encoder_resolution_rad
    if prev is None:
        return q, np.zeros(3)
    q_prev, qd_prev = prev
    dt = 1.0 / cfg.rate_hz
    qd = (q - q_prev) / dt
    if cfg.velocity_filter_hz is not None:
        alpha = 1.0 - math.exp(-2.0 * math.pi * cfg.velocity_filter_hz / cfg.rate_hz)
        qd = qd_prev + alpha * (qd - qd_prev)
    return q, qd


@pytest.mark.parametrize("sensing", [
    dict(),
    dict(encoder_resolution_rad=4.1e-4),
    dict(sensor_noise_rad=1e-4, velocity_filter_hz=100.0),
    dict(sensor_noise_rad=2e-4, encoder_resolution_rad=4.1e-4, velocity_filter_hz=50.0, seed=9),
])
def test_the_samples_equal_the_array_arithmetic_bit_for_bit(sensing: dict) -> None:
    """Every sample of a moving arm (falling from Q_MID, so it crosses encoder
    counts and zero) is the array sensor model of the true state, its tool
    position the model's, and a well-formed ArmState of its own fresh arrays."""
    cfg = SimArmConfig(q0_rad=Q_MID, **sensing)
    rng = np.random.default_rng(cfg.seed)
    ideal = cfg.sensor_noise_rad == 0 and cfg.encoder_resolution_rad == 0
    prev = None
    seen: list[ArmState] = []
    with SimArm(cfg) as arm:
        for k in range(150):
            if k:
                arm.write(np.zeros(3))
            s = arm.read()
            q_true, qd_true = arm.true_joint_state()
            if ideal:
                q, qd = q_true, qd_true
            else:
                q, qd = _array_measurement(cfg, q_true, rng, prev)
                prev = (q, qd)
            assert bits(s.q_rad) == bits(q) and bits(s.qd_rad_s) == bits(qd), k
            assert bits(s.p_board_tool_m) == bits(NOMINAL.fk(q)), k
            checked = ArmState(s.stamp_ns, s.q_rad, s.qd_rad_s, s.gimbal_rad, s.buttons, s.p_board_tool_m)
            assert checked == s and type(s.stamp_ns) is int and type(s.buttons) is int
            for a in (s.q_rad, s.qd_rad_s, s.gimbal_rad, s.p_board_tool_m):
                assert type(a) is np.ndarray and a.dtype == np.float64 and a.flags.writeable
            seen.append(s)
    arrays = [id(a) for s in seen for a in (s.q_rad, s.qd_rad_s, s.gimbal_rad, s.p_board_tool_m)]
    assert len(set(arrays)) == len(arrays)  # no sample shares an array with another


# -- the force's application point ---------------------------------------------------

@pytest.mark.parametrize("placement", [BoardPlacement(), BoardPlacement((-0.1, 0.07, 0.1))])
def test_the_tip_point_in_floats_is_board_to_device_bit_for_bit(placement: BoardPlacement) -> None:
    arm = SimArm(SimArmConfig(board_placement=placement, q0_rad=Q_MID))
    pts = np.random.default_rng(1).uniform(-0.2, 0.3, size=(300, 3))
    pts[:10] = [[0.0, 0.0, 0.0], [-0.0, 0.0, -0.0], [0.105, -0.097, 0.08], [-0.0, -0.0, -0.0],
                [1e-300, -1e-300, 0.0], *pts[5:10]]
    for pt in pts:
        assert bits(arm._tip_device(pt.tolist())) == bits(placement.board_to_device(pt))


# -- the environment's contacts --------------------------------------------------------

def test_only_the_tip_collides_and_it_meets_the_board_and_every_cube() -> None:
    """The tip is the arm's only collision shape (so there is no arm pair to filter),
    and a tip pressed on the board or into a cube is in contact with that body."""
    cubes = ((0.06, 0.03, 0.02), (0.15, 0.08, 0.04))
    cfg = SimArmConfig(obstacles_board_m=cubes)
    with SimArm(cfg) as arm:
        cid, body = arm._cid, arm._body
        colliding = [j for j in range(-1, p.getNumJoints(body, physicsClientId=cid))
                     if p.getCollisionShapeData(body, j, physicsClientId=cid)]
        assert colliding == [arm._tip]
        env = [b for b in range(p.getNumBodies(physicsClientId=cid)) if b != body]
        assert len(env) == 1 + len(cubes)

        def touching(point_board: np.ndarray) -> set[int]:
            q = NOMINAL.ik(point_board)
            serial = [q[0], q[1], q[2] - q[1]]
            for j, v in zip(arm._joints, serial, strict=True):
                p.resetJointState(body, j, v, 0.0, physicsClientId=cid)
            p.performCollisionDetection(physicsClientId=cid)
            pts = p.getContactPoints(bodyA=body, linkIndexA=arm._tip, physicsClientId=cid)
            return {pt[2] for pt in pts if pt[8] < 0.0}  # bodies penetrated

        assert touching(np.array([0.10, 0.06, 0.002])) == {env[0]}  # 1 mm into the board
        for i, (x, y, h) in enumerate(cubes):
            assert touching(np.array([x, y, h + 0.002])) == {env[1 + i]}  # 1 mm into its top
