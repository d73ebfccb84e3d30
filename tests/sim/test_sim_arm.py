"""Tests of the simulated Touch (PyBullet) behind the Arm interface."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from reflexd.daemon.loop.backends import arm_backend
from reflexd.drivers.errors import CommandRejected, NotOpen
from reflexd.drivers.touch.inertia import TIP_RADIUS_M
from reflexd.drivers.touch.kinematics import BoardPlacement
from reflexd.drivers.touch.model import TouchModel
from reflexd.sim_backend.arm import SimArm
from reflexd.sim_backend.arm_config import DEFAULT_START_BOARD_M, SimArmConfig, SimPush

NOMINAL = TouchModel()
NO_FRICTION = dict(friction_viscous_nm_s_rad=(0.0, 0.0, 0.0), friction_coulomb_nm=(0.0, 0.0, 0.0))
#: A mid-workspace posture away from every limit.
Q_MID = (0.2, 0.7, 1.1)


def gravity_comp(arm: SimArm, q: np.ndarray, model: TouchModel = NOMINAL) -> np.ndarray:
    return np.clip(model.gravity(q), -arm.limits.tau_max_nm, arm.limits.tau_max_nm)


def run_zero_torque(cfg: SimArmConfig, n: int) -> np.ndarray:
    """(n, 6) measured (q, qd) after each of n zero-torque steps."""
    out = np.empty((n, 6))
    with SimArm(cfg) as arm:
        for k in range(n):
            arm.write(np.zeros(3))
            s = arm.read()
            out[k] = np.r_[s.q_rad, s.qd_rad_s]
    return out


# -- lifecycle -------------------------------------------------------------------

def test_registry_returns_the_sim_arm() -> None:
    assert arm_backend("sim") is SimArm
    assert SimArm.backend == "sim"


def test_open_close_twice_and_context_manager() -> None:
    arm = SimArm()
    with pytest.raises(NotOpen):
        arm.read()
    with pytest.raises(NotOpen):
        arm.write(np.zeros(3))
    arm.open()
    arm.open()  # idempotent
    s0 = arm.read()
    arm.write(np.zeros(3))
    arm.close()
    arm.close()  # harmless
    with pytest.raises(NotOpen):
        arm.read()
    with pytest.raises(NotOpen):
        arm.contact_force_n()
    # Reopening starts afresh at q0.
    with arm as a:
        assert a is arm and arm.is_open
        s = arm.read()
        assert s.stamp_ns == 0
        np.testing.assert_array_equal(s.q_rad, s0.q_rad)
    assert not arm.is_open


def test_initial_state_and_stamps() -> None:
    with SimArm() as arm:
        s = arm.read()
        np.testing.assert_allclose(s.p_board_tool_m, DEFAULT_START_BOARD_M, atol=1e-12)
        np.testing.assert_array_equal(s.qd_rad_s, np.zeros(3))
        np.testing.assert_array_equal(s.gimbal_rad, np.zeros(3))
        assert s.buttons == 0 and s.stamp_ns == 0
        assert arm.read() is s  # no step, same sample
        for _ in range(3):
            arm.write(gravity_comp(arm, s.q_rad))
        assert arm.read().stamp_ns == 3_000_000
        assert arm.period_s == pytest.approx(1e-3)


def test_rate_sets_the_period_and_the_stamps() -> None:
    with SimArm(SimArmConfig(rate_hz=500.0)) as arm:
        arm.write(np.zeros(3))
        assert arm.read().stamp_ns == 2_000_000
        assert arm.period_s == pytest.approx(2e-3)


# -- the command boundary ---------------------------------------------------------

@pytest.mark.parametrize("bad", [np.array([np.nan, 0.0, 0.0]), np.array([0.0, 0.5, 0.0])])
def test_a_refused_command_steps_with_zero_torque(bad: np.ndarray) -> None:
    """NaN or above the limit: CommandRejected, and that step is the zero-torque
    response (compared with a second instance commanded zeros)."""
    cfg = SimArmConfig(q0_rad=Q_MID)
    with SimArm(cfg) as arm, SimArm(cfg) as ref:
        hold = gravity_comp(arm, np.array(Q_MID))
        for a in (arm, ref):
            for _ in range(5):
                a.write(hold)
        with pytest.raises(CommandRejected):
            arm.write(bad)
        ref.write(np.zeros(3))
        s, r = arm.read(), ref.read()
        assert s.stamp_ns == r.stamp_ns
        np.testing.assert_array_equal(s.q_rad, r.q_rad)
        np.testing.assert_array_equal(s.qd_rad_s, r.qd_rad_s)
        # ... and it is not what the held command would have done: the arm fell.
        assert s.qd_rad_s[1] < -1e-3


def test_wrong_shape_is_refused() -> None:
    with SimArm() as arm, pytest.raises(CommandRejected, match="shape"):
        arm.write(np.zeros(2))


# -- dynamics -----------------------------------------------------------------------

def test_gravity_compensation_holds_the_arm() -> None:
    for friction in ({}, NO_FRICTION):
        with SimArm(SimArmConfig(q0_rad=Q_MID, **friction)) as arm:
            p0 = arm.read().p_board_tool_m.copy()
            for _ in range(1000):
                arm.write(gravity_comp(arm, arm.read().q_rad))
            drift = np.linalg.norm(arm.read().p_board_tool_m - p0)
            assert drift < 1e-3, friction
    # Without compensation it falls (so the check above is not vacuous).
    with SimArm(SimArmConfig(q0_rad=Q_MID)) as arm:
        p0 = arm.read().p_board_tool_m.copy()
        for _ in range(200):
            arm.write(np.zeros(3))
        assert np.linalg.norm(arm.read().p_board_tool_m - p0) > 5e-3


def _euler(model: TouchModel, q: np.ndarray, qd: np.ndarray, n: int, dt: float,
           tau: np.ndarray | None = None) -> np.ndarray:
    """(n, 6) semi-implicit Euler of the model's forward dynamics (PyBullet's integrator)."""
    out = np.empty((n, 6))
    tau = np.zeros(3) if tau is None else tau
    for k in range(n):
        qd = qd + dt * model.forward_dynamics(q, qd, tau)
        q = q + dt * qd
        out[k] = np.r_[q, qd]
    return out


@pytest.mark.parametrize("gripper", [False, True])
def test_free_fall_follows_the_model_forward_dynamics(gripper: bool) -> None:
    cfg = SimArmConfig(q0_rad=Q_MID, gripper=gripper, **NO_FRICTION)
    sim = run_zero_torque(cfg, 20)
    ref = _euler(TouchModel(gripper=gripper), np.array(Q_MID), np.zeros(3), 20, 1e-3)
    np.testing.assert_allclose(sim, ref, rtol=0, atol=1e-10)
    assert np.abs(sim[-1, 3:]).max() > 0.1  # rad/s: it really moved


def test_friction_opposes_motion() -> None:
    """Spin the base with a constant torque: friction slows it down, by about
    the configured Coulomb + viscous torque."""
    tau = np.array([0.02, 0.0, 0.0])
    speeds = {}
    for name, fr in (("none", NO_FRICTION), ("default", {}), ("x3", dict(friction_scale=3.0))):
        cfg = SimArmConfig(q0_rad=Q_MID, **fr)
        with SimArm(cfg) as arm:
            for _ in range(100):
                arm.write(gravity_comp(arm, arm.read().q_rad) + tau)
            speeds[name] = arm.read().qd_rad_s[0]
    assert speeds["none"] > speeds["default"] > speeds["x3"] > 0
    m11 = NOMINAL.mass_matrix(np.array(Q_MID))[0, 0]
    # Δω ≈ t F_c / M11 once moving (viscous and the transient are small).
    assert speeds["none"] - speeds["default"] == pytest.approx(0.1 * 2e-3 / m11, rel=0.2)


def test_mass_scale_changes_the_plant_but_not_the_model() -> None:
    cfg = SimArmConfig(q0_rad=Q_MID, mass_scale=1.5, inertia_scale=1.2, **NO_FRICTION)
    with SimArm(cfg) as arm:
        q = np.array(Q_MID)
        np.testing.assert_array_equal(arm.model.mass_matrix(q), NOMINAL.mass_matrix(q))
        np.testing.assert_array_equal(arm.model.gravity(q), NOMINAL.gravity(q))
        hold = gravity_comp(arm, q)
        out = np.empty((20, 6))
        for k in range(20):
            arm.write(hold)
            s = arm.read()
            out[k] = np.r_[s.q_rad, s.qd_rad_s]
    # The plant is the scaled model: the nominal hold lets the heavier arm sag.
    ref = _euler(NOMINAL.scaled(1.5, 1.2), q, np.zeros(3), 20, 1e-3, tau=hold)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-10)
    assert out[-1, 4] < -0.05


def test_two_instances_do_not_interfere() -> None:
    cfg = SimArmConfig(q0_rad=Q_MID)
    expected = run_zero_torque(cfg, 60)
    a, b = SimArm(cfg), SimArm(cfg)
    with a:
        b.open()
        for k in range(60):
            a.write(np.zeros(3))
            if k < 30:
                b.write(gravity_comp(b, b.read().q_rad))
            elif k == 30:
                b.close()  # closing one leaves the other running
            s = a.read()
            np.testing.assert_array_equal(np.r_[s.q_rad, s.qd_rad_s], expected[k])
        assert not np.allclose(a.read().q_rad, Q_MID, atol=1e-3)
    assert not b.is_open


# -- environment ---------------------------------------------------------------------

def test_the_tip_stops_at_an_obstacle_face() -> None:
    cube = (0.12, 0.06, 0.04)
    face_x = cube[0] - 0.01
    start, target = np.array([0.08, 0.06, 0.02]), np.array([0.13, 0.06, 0.02])
    kp, kd = 40.0, 2.0  # N/m, N s/m
    results = {}
    for obstacles in ((cube,), ()):
        cfg = SimArmConfig(q0_rad=tuple(NOMINAL.ik(start)), obstacles_board_m=obstacles)
        forces = []
        with SimArm(cfg) as arm:
            for _ in range(800):
                s = arm.read()
                jac = arm.model.jacobian(s.q_rad)
                f = kp * (target - s.p_board_tool_m) - kd * (jac @ s.qd_rad_s)
                tau = np.clip(jac.T @ f + arm.model.gravity(s.q_rad), -arm.limits.tau_max_nm,
                              arm.limits.tau_max_nm)
                arm.write(tau)
                forces.append(arm.contact_force_n())
            results[obstacles != ()] = (arm.read().p_board_tool_m, np.array(forces))
    p_hit, f_hit = results[True]
    # The ball's surface stops at the face: the tool point 3 mm short of it.
    assert p_hit[0] == pytest.approx(face_x - TIP_RADIUS_M, abs=1e-3)
    # Steady contact force balances the spring: kp × (target − tip).
    assert f_hit[-1] == pytest.approx(kp * (target[0] - p_hit[0]), rel=0.1)
    p_free, f_free = results[False]
    assert p_free[0] > face_x + 5e-3 and np.all(f_free == 0.0)


def press_down(arm: SimArm, ticks: int = 400) -> None:
    """Push the tool point down (board -z) with 0.5 N for ``ticks`` periods, with
    1 N s/m of damping and the model's gravity compensated, within the torque limits."""
    for _ in range(ticks):
        s = arm.read()
        jac = arm.model.jacobian(s.q_rad)
        f = np.array([0.0, 0.0, -0.5]) - 1.0 * (jac @ s.qd_rad_s)
        arm.write(np.clip(jac.T @ f + arm.model.gravity(s.q_rad), -arm.limits.tau_max_nm,
                          arm.limits.tau_max_nm))


def test_the_board_carries_the_tip() -> None:
    """Pressed down onto the board, the tool point stays one tip radius above it."""
    with SimArm() as arm:
        press_down(arm)
        assert arm.read().p_board_tool_m[2] == pytest.approx(TIP_RADIUS_M, abs=5e-4)
        assert arm.contact_force_n() == pytest.approx(0.5, rel=0.1)


def test_the_board_follows_its_placement() -> None:
    """Move the board 1 cm up in the device frame: the tip lands 1 cm higher (device y)."""
    def landed_y(placement: BoardPlacement) -> float:
        cfg = SimArmConfig(board_placement=placement)
        with SimArm(cfg) as arm:
            press_down(arm)
            q, _ = arm.true_joint_state()
        return float(placement.board_to_device(arm.model.fk(q))[1])

    base = BoardPlacement()
    up = BoardPlacement((base.p_device_board_m[0], base.p_device_board_m[1] + 0.01,
                         base.p_device_board_m[2]))
    assert landed_y(up) - landed_y(base) == pytest.approx(0.01, abs=5e-4)


def test_a_push_moves_the_tip_along_the_force() -> None:
    push = ((0.0, 0.2, 0.0), 0.05, 0.05)  # 0.2 N along board y from 50 ms to 100 ms
    trajs = {}
    for name, cfg in (("push", SimArmConfig(q0_rad=Q_MID, push=push)),
                      ("none", SimArmConfig(q0_rad=Q_MID))):
        with SimArm(cfg) as arm:
            traj = []
            for _ in range(120):
                arm.write(gravity_comp(arm, arm.read().q_rad))
                traj.append(arm.read().p_board_tool_m)
            trajs[name] = np.array(traj)
    d = trajs["push"] - trajs["none"]
    np.testing.assert_array_equal(d[:50], 0.0)  # before the window (step 50) nothing differs
    assert np.abs(d[50]).max() > 0.0
    assert d[-1, 1] > 5e-3  # m, along the force
    # Mostly along it (the arm's mobility is anisotropic, so not exactly).
    assert d[-1, 1] > 0.7 * np.linalg.norm(d[-1])


# -- measurement -------------------------------------------------------------------

def test_noise_and_quantisation_are_in_the_measurement_only() -> None:
    res = 4.1e-4
    noisy = SimArmConfig(q0_rad=Q_MID, sensor_noise_rad=2e-4, encoder_resolution_rad=res, seed=3)
    clean = SimArmConfig(q0_rad=Q_MID)
    with SimArm(noisy) as a, SimArm(clean) as b:
        errs = []
        for _ in range(100):
            a.write(np.zeros(3))
            b.write(np.zeros(3))
            q_true_a, qd_true_a = a.true_joint_state()
            s_b = b.read()
            # Same commands, same true motion: the sensor does not touch the physics.
            np.testing.assert_array_equal(q_true_a, s_b.q_rad)
            np.testing.assert_array_equal(qd_true_a, s_b.qd_rad_s)
            s_a = a.read()
            steps = s_a.q_rad / res
            np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
            errs.append(s_a.q_rad - q_true_a)
            np.testing.assert_allclose(s_a.p_board_tool_m, a.model.fk(s_a.q_rad), atol=1e-15)
        errs = np.array(errs)
        # Noise (2e-4) and quantisation (uniform, res/√12 = 1.2e-4) combined.
        assert 1.5e-4 < errs.std() < 3.5e-4
        # The velocity comes from the same path: the difference of the measurements.
        s_prev = a.read().q_rad.copy()
        a.write(np.zeros(3))
        np.testing.assert_allclose(a.read().qd_rad_s, (a.read().q_rad - s_prev) / 1e-3, atol=1e-9)


def test_velocity_filter_smooths_the_differentiated_encoders() -> None:
    res = 4.1e-4
    raw_cfg = SimArmConfig(q0_rad=Q_MID, encoder_resolution_rad=res, sensor_noise_rad=1e-4, seed=1)
    filt_cfg = dataclasses.replace(raw_cfg, velocity_filter_hz=100.0)
    with SimArm(raw_cfg) as a, SimArm(filt_cfg) as b:
        err_a, err_b = [], []
        for _ in range(300):
            for arm, errs in ((a, err_a), (b, err_b)):
                arm.write(np.clip(arm.model.gravity(arm.read().q_rad), -0.19, 0.19))
                errs.append(arm.read().qd_rad_s - arm.true_joint_state()[1])
        assert np.std(err_b[50:]) < 0.5 * np.std(err_a[50:])
    with pytest.raises(ValueError, match="velocity_filter_hz"):
        SimArmConfig(velocity_filter_hz=-1.0)


def test_noise_is_reproducible_from_the_seed() -> None:
    cfg = SimArmConfig(q0_rad=Q_MID, sensor_noise_rad=1e-4, seed=11)
    a = run_zero_torque(cfg, 10)
    np.testing.assert_array_equal(a, run_zero_torque(cfg, 10))
    assert not np.array_equal(a, run_zero_torque(dataclasses.replace(cfg, seed=12), 10))


# -- configuration ---------------------------------------------------------------

@pytest.mark.parametrize("field, value", [
    ("rate_hz", 0.0),
    ("rate_hz", float("nan")),
    ("friction_viscous_nm_s_rad", (1e-4, -1e-4, 0.0)),
    ("friction_coulomb_nm", (1e-3, 1e-3)),
    ("friction_tanh_width_rad_s", 0.0),
    ("sensor_noise_rad", -1e-3),
    ("encoder_resolution_rad", float("inf")),
    ("mass_scale", 0.0),
    ("inertia_scale", -1.0),
    ("friction_scale", -1.0),
    ("obstacles_board_m", ((0.1, 0.05),)),
    ("obstacles_board_m", ((0.1, 0.05, 0.0),)),
    ("q0_rad", (0.0, -0.5, 0.0)),
    ("q0_rad", (0.0, 0.5)),
    ("seed", -1),
    ("gripper", "yes"),
    ("board_placement", (0.0, 0.0, 0.0)),
    ("q0_rad", None),  # with a board placement that puts the default start out of reach
])
def test_config_validation_names_the_field(field: str, value: object) -> None:
    kw: dict[str, object] = {field: value}
    if field == "q0_rad" and value is None:
        kw["board_placement"] = BoardPlacement((0.0, 0.5, 0.0))
    with pytest.raises(ValueError, match=field):
        SimArmConfig(**kw)


def test_push_validation_and_conversion() -> None:
    cfg = SimArmConfig(push=([1.0, 0.0, 0.0], np.float64(0.1), 0.2))
    assert cfg.push == SimPush((1.0, 0.0, 0.0), 0.1, 0.2)
    assert cfg.push.window_steps(1000.0) == (100, 300)
    assert SimPush((0.0, 0.0, 1.0), 0.05, 0.0105).window_steps(1000.0) == (50, 61)
    with pytest.raises(ValueError, match="push.duration_s"):
        SimArmConfig(push=((1.0, 0.0, 0.0), 0.1, 0.0))
    with pytest.raises(ValueError, match="push"):
        SimArmConfig(push=(1.0, 0.0))
    with pytest.raises(ValueError, match="config"):
        SimArm(config="sim")  # type: ignore[arg-type]


def test_construction_does_no_io() -> None:
    """Nothing connects before open(): a bad config or a missing open fails cleanly."""
    arm = SimArm(SimArmConfig(obstacles_board_m=((0.1, 0.05, 0.04),)))
    assert not arm.is_open and arm._cid is None


# -- imports ------------------------------------------------------------------------

def test_importing_the_package_does_not_import_pybullet() -> None:
    code = ("import sys, reflexd, reflexd.drivers, reflexd.daemon.loop.backends, "
            "reflexd.drivers.touch.model, reflexd.sim_backend\n"
            "assert 'pybullet' not in sys.modules, 'pybullet imported'\n"
            "from reflexd.daemon.loop.backends import arm_backend\n"
            "arm_backend('sim')\n"
            "assert 'pybullet' in sys.modules\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
