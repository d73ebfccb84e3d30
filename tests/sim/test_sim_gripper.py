"""The simulated gripper: the jaw's servo model, the grasp, the payload acting on the arm, the slip."""

from __future__ import annotations

import numpy as np
import pytest

from reflexd.drivers.errors import CommandRejected, DeviceError
from reflexd.drivers.touch.model import TouchModel
from reflexd.sim_backend.arm import SimArm
from reflexd.sim_backend.arm_config import SimArmConfig
from reflexd.sim_backend.gripper import SimGripper
from reflexd.sim_backend.gripper_config import SimGripperConfig

START_M = np.array([0.04, 0.06, 0.005])
KP = np.array([2.0, 4.0, 2.0])
KD = np.array([0.02, 0.04, 0.02])


def make(payload_kg: float = 0.02, **cfg):
    q0 = TouchModel(gripper=True).ik(START_M)
    arm = SimArm(SimArmConfig(gripper=True, q0_rad=tuple(q0)))
    arm.open()
    g = SimGripper(SimGripperConfig(payload_kg=payload_kg, **cfg), arm=arm)
    g.open()
    return arm, g, q0


def hold(arm, q0, ticks: int, *, pd: bool = True, every=None, gripper=None) -> None:
    """Gravity compensation of the nominal model (with PD on q0); ``every(k)`` each tick,
    and the gripper read every 10 ticks, as the daemon polls it."""
    if gripper is not None:
        every = (lambda k: gripper.state() if k % 10 == 0 else None)
    for k in range(ticks):
        s = arm.read()
        tau = arm.model.gravity(s.q_rad)
        if pd:
            tau = tau + KP * (q0 - s.q_rad) - KD * s.qd_rad_s
        arm.write(np.clip(tau, -arm.limits.tau_max_nm, arm.limits.tau_max_nm))
        if every is not None:
            every(k)


def test_the_object_stands_on_the_board_under_the_tool():
    arm, g, _ = make()
    try:
        p, quat = g.object_pose()
        assert p == pytest.approx([0.04, 0.06, 0.0075], abs=1e-6)
        assert abs(quat[3]) == pytest.approx(1.0, abs=1e-6)  # square to the board
        assert not g.holding
    finally:
        g.close()
        arm.close()


def test_the_jaw_closes_on_the_object_and_presses_with_the_limit():
    arm, g, q0 = make()
    try:
        g.command(1.5, 0.4)
        hold(arm, q0, 500)
        st = g.state()
        assert st.position_rad == pytest.approx(g.config.object_position_rad)  # 0.75 rad: the object's width
        assert st.current_a == pytest.approx(0.4) and not st.moving
        assert g.holding
        g.command(0.0, 0.4)
        hold(arm, q0, 500)
        st = g.state()
        assert st.position_rad == pytest.approx(0.0, abs=1e-3) and abs(st.current_a) < 0.01
        assert not g.holding and g.last_release == "released"
    finally:
        g.close()
        arm.close()


def test_without_an_object_the_jaw_closes_fully_with_no_current():
    arm, g, q0 = make(place_object=False)
    try:
        assert g.object_pose() is None
        g.command(1.5, 0.4)
        hold(arm, q0, 800)
        st = g.state()
        assert st.position_rad == pytest.approx(1.5, abs=1e-3) and abs(st.current_a) < 0.01
        assert not g.holding
    finally:
        g.close()
        arm.close()


def test_the_held_payload_acts_on_the_joints_through_the_physics():
    """Under the nominal model's gravity compensation alone, a held 50 g object pulls the
    tip down; without the grasp the arm stays where it is."""
    drops = {}
    for grasp in (False, True):
        arm, g, q0 = make(payload_kg=0.05)
        try:
            if grasp:
                g.command(1.5, 0.5)
                hold(arm, q0, 400)
                assert g.holding
            z0 = arm.read().p_board_tool_m[2]
            hold(arm, q0, 100, pd=False)
            drops[grasp] = z0 - arm.read().p_board_tool_m[2]
        finally:
            g.close()
            arm.close()
    assert abs(drops[False]) < 1e-4
    # 0.49 N at the tip of a ~30 g lower body: metres per second squared, millimetres in 0.1 s
    assert drops[True] > 2e-3


def test_released_the_object_falls_onto_the_board():
    arm, g, q0 = make(payload_kg=0.05)
    try:
        g.command(1.5, 0.5)
        hold(arm, q0, 400, gripper=g)
        z_held = g.object_pose()[0][2]
        g.command(0.0, 0.5)
        hold(arm, q0, 1000, gripper=g)
        p, _ = g.object_pose()
        assert not g.holding
        assert p[2] == pytest.approx(0.0075, abs=5e-4)  # resting on the board, not floating where it was
        assert z_held < 0.0075 - 1e-3  # it had been carried lower (the arm sagged under it)
    finally:
        g.close()
        arm.close()


def test_a_grip_too_weak_for_the_weight_slips_and_the_jaw_closes_through():
    """50 g need 0.49 N; 2 mu F = 2 * 0.5 * 10 N/A * 0.04 A = 0.4 N cannot carry it."""
    arm, g, q0 = make(payload_kg=0.05)
    try:
        g.command(1.5, 0.04)
        hold(arm, q0, 800, gripper=g)
        st = g.state()
        assert not g.holding and g.last_release == "slipped"
        assert st.position_rad > 1.4  # nothing between the fingers any more
    finally:
        g.close()
        arm.close()


def test_a_grip_strong_enough_holds():
    arm, g, q0 = make(payload_kg=0.05)
    try:
        g.command(1.5, 0.1)  # 2 mu F = 1 N: twice the weight, room for the sag's jerk at the grasp
        hold(arm, q0, 800, gripper=g)
        assert g.holding
    finally:
        g.close()
        arm.close()


def test_an_injected_slip_drops_the_object_at_its_time():
    arm, g, q0 = make(slip_at_s=0.6)
    try:
        g.command(1.5, 0.5)
        hold(arm, q0, 550, gripper=g)
        assert g.holding
        hold(arm, q0, 100, gripper=g)
        assert not g.holding and g.last_release == "slipped"
    finally:
        g.close()
        arm.close()


def test_commands_outside_the_limits_are_refused_and_the_previous_one_kept():
    arm, g, q0 = make()
    try:
        g.command(1.5, 0.4)
        with pytest.raises(CommandRejected, match="position 2 rad outside"):
            g.command(2.0, 0.4)
        with pytest.raises(CommandRejected, match="current limit 5 A outside"):
            g.command(1.0, 5.0)
        hold(arm, q0, 500)
        assert g.holding
    finally:
        g.close()
        arm.close()


def test_it_needs_an_open_sim_arm():
    arm = SimArm(SimArmConfig(gripper=True))
    with pytest.raises(DeviceError, match="open the arm first"):
        SimGripper(arm=arm).open()
    with pytest.raises(ValueError, match="must be a SimArm"):
        SimGripper(arm=object())  # type: ignore[arg-type]


@pytest.mark.parametrize("kw, field", [
    ({"payload_kg": -0.01}, "payload_kg"), ({"object_side_m": 0.05}, "object_side_m"),
    ({"friction_mu": float("nan")}, "friction_mu"), ({"place_object": 1}, "place_object"),
])
def test_bad_settings_are_named(kw, field):
    with pytest.raises(ValueError, match=f"SimGripperConfig.{field}"):
        SimGripperConfig(**kw)
