"""The TDE impedance law in closed loop on the simulated Touch, following the
generalised reference of the paper's scenario."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from reflexd.daemon.loop.closed_loop import run_closed_loop
from reflexd.drivers.arm import Arm, ArmLimits
from reflexd.drivers.errors import CommandRejected
from reflexd.drivers.touch.inertia import TOUCH_LIMITS
from reflexd.drivers.touch.model import TouchModel
from reflexd.drivers.types import ArmState, TimeBase
from reflexd.sim_backend.arm import SimArm
from reflexd.sim_backend.arm_config import SimArmConfig
from reflexd.skills.generalize import generalize, reference_steppers
from reflexd.skills.impedance import ImpedanceGains, TdeImpedanceLaw
from reflexd.skills.joint_reference import JointReference

LIFT = np.array([0.0, 0.0, 0.005])


@pytest.fixture(scope="module")
def reference(learned_skill):
    g = generalize(learned_skill, np.array([0.04, 0.06, 0.0]) + LIFT,
                   np.array([0.18, 0.04, 0.0]) + LIFT, np.array([0.10, 0.05, 0.04]), 0.9)
    return learned_skill, g


def closed_loop(skill, g, tde=True, gains=None, **cfg):
    model = TouchModel()
    base = SimArmConfig(q0_rad=tuple(model.ik(g.x[0])), obstacles_board_m=((0.10, 0.05, 0.04),))
    law = TdeImpedanceLaw(model, gains or ImpedanceGains(tde=tde), TOUCH_LIMITS.tau_max_nm, 0.001)
    pos, stiff = reference_steppers(skill, g)
    with SimArm(dataclasses.replace(base, **cfg)) as arm:
        return run_closed_loop(arm, law, pos, stiff, JointReference(model), g.t_s.shape[0])


def test_tracks_the_generalised_reference(reference):
    skill, g = reference
    log = closed_loop(skill, g)
    err = log.error_m
    assert np.sqrt(np.mean(err**2)) < 2e-4 and err.max() < 1e-3
    assert np.all(np.abs(log.tau_nm) <= TOUCH_LIMITS.tau_max_nm)
    np.testing.assert_allclose(log.p_ref_m, g.x, atol=1e-9)  # the online reference is the batch one
    assert np.linalg.norm(log.p_m[-1] - g.x[-1]) < 1e-3
    np.testing.assert_allclose(log.stiffness, g.stiffness, atol=1e-9)


@pytest.mark.parametrize("plant", [dict(mass_scale=1.3, inertia_scale=1.3),
                                   dict(friction_scale=2.0),
                                   dict(push=((0.0, 1.0, 0.0), 1.2, 0.3))])
def test_tde_beats_computed_torque_under_model_error_and_disturbance(reference, plant):
    skill, g = reference
    # the unbounded estimate: the default bounds what it cancels of an external
    # force (the push) by k_c X, on purpose (tests/daemon/test_impedance_closed_loop.py)
    tde = closed_loop(skill, g, gains=ImpedanceGains(tde_bound_nm=None), **plant).error_m
    ct = closed_loop(skill, g, tde=False, **plant).error_m
    assert np.sqrt(np.mean(tde**2)) < 0.2 * np.sqrt(np.mean(ct**2))
    assert tde.max() < 1e-3


class _RecordingArm(Arm):
    """An arm that records the commands it gets (for the stop-on-error rule)."""

    backend = "recording"
    time_base = TimeBase.SIMULATED

    def __init__(self) -> None:
        super().__init__()
        self.commands: list[np.ndarray] = []
        self._limits = ArmLimits(np.full(3, 0.35), np.full(3, 10.0), np.full(3, -3.0), np.full(3, 3.0))

    limits = property(lambda self: self._limits)
    model = property(lambda self: TouchModel())
    period_s = property(lambda self: 0.001)

    def _open(self) -> None: ...

    def _close(self) -> None: ...

    def _read(self) -> ArmState:
        q = TouchModel().ik(np.array([0.1, 0.05, 0.02]))
        # stamped at its period: a sample per write, 1 ms apart
        return ArmState(len(self.commands) * 1_000_000, q, np.zeros(3), np.zeros(3), 0, TouchModel().fk(q))

    def _write(self, tau_nm: np.ndarray) -> None:
        self.commands.append(np.array(tau_nm))


class _Ref:
    def __init__(self, bad_at: int) -> None:
        self.k, self.bad_at = 0, bad_at
        self.out = np.zeros((3, 3))
        self.out[0] = [0.1, 0.05, 0.02]

    def step(self) -> np.ndarray:
        self.k += 1
        if self.k >= self.bad_at:
            self.out[0, 0] = np.nan
        return self.out


class _Const:
    def step(self) -> np.ndarray:
        return np.ones((3, 1))


def test_an_error_in_the_tick_commands_the_safe_torque_before_it_propagates():
    arm = _RecordingArm()
    model = TouchModel()
    law = TdeImpedanceLaw(model, ImpedanceGains(), TOUCH_LIMITS.tau_max_nm, 0.001)
    with arm, pytest.raises(ValueError):
        run_closed_loop(arm, law, _Ref(bad_at=20), _Const(), JointReference(model), 100)
    assert len(arm.commands) == 20  # 19 ticks, then the supervisor's safe torque (zero at rest)
    np.testing.assert_array_equal(arm.commands[-1], np.zeros(3))
    assert np.abs(arm.commands[-2]).max() > 0  # it was holding against gravity before


def test_a_nan_torque_is_refused_at_the_arm_and_zero_is_commanded():
    arm = _RecordingArm()
    with arm:
        with pytest.raises(CommandRejected, match="non-finite"):
            arm.write(np.array([0.0, np.nan, 0.0]))
        np.testing.assert_array_equal(arm.commands[-1], np.zeros(3))
        with pytest.raises(CommandRejected, match="above the limit"):
            arm.write(np.array([0.0, 0.5, 0.0]))
        np.testing.assert_array_equal(arm.commands[-1], np.zeros(3))
