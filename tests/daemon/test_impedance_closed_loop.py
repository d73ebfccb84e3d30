"""The TDE impedance law closed around the simulated Touch: with the Touch's
encoder quantisation the reduced inertia gain tracks better than the exact
estimate; against an obstacle the default law yields in proportion to 1/X
where the unbounded estimate pushes to the clamp, while a push is rejected as
the unbounded estimate rejects it; the paper's own gains,
configured in ``[controller]``, run clamped and say what they do."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from reflexd.daemon.config.root import parse_config
from reflexd.daemon.loop.closed_loop import run_closed_loop
from reflexd.drivers.touch.inertia import TOUCH_LIMITS
from reflexd.drivers.touch.model import TouchModel
from reflexd.sim_backend.arm import SimArm
from reflexd.sim_backend.arm_config import SimArmConfig
from reflexd.skills.generalize import generalize, reference_steppers
from reflexd.skills.impedance import ImpedanceGains, TdeImpedanceLaw
from reflexd.skills.joint_reference import JointReference

LIFT = np.array([0.0, 0.0, 0.005])
OBSTACLE = (0.10, 0.05, 0.04)


@pytest.fixture(scope="module")
def reference(learned_skill):
    g = generalize(learned_skill, np.array([0.04, 0.06, 0.0]) + LIFT,
                   np.array([0.18, 0.04, 0.0]) + LIFT, np.array(OBSTACLE), 0.9)
    return learned_skill, g


class _Held:
    """The stiffness stepper's (3, 1) layout, X^sf held."""

    def __init__(self, x: float) -> None:
        self._row = np.array([[x], [0.0], [0.0]])

    def step(self) -> np.ndarray:
        return self._row


def closed_loop(skill, g, gains, x=None, n=None, **cfg):
    model = TouchModel()
    base = SimArmConfig(q0_rad=tuple(model.ik(g.x[0])), obstacles_board_m=(OBSTACLE,))
    law = TdeImpedanceLaw(model, gains, TOUCH_LIMITS.tau_max_nm, 0.001)
    pos, stiff = reference_steppers(skill, g)
    with SimArm(dataclasses.replace(base, **cfg)) as arm:
        return run_closed_loop(arm, law, pos, stiff if x is None else _Held(x), JointReference(model),
                               g.t_s.shape[0] if n is None else n)


def rmse(log) -> float:
    return float(np.sqrt(np.mean(log.error_m**2)))


def test_with_quantised_encoders_the_reduced_inertia_gain_tracks_better(reference):
    skill, g = reference
    quantised = dict(encoder_resolution_rad=4.1e-4)
    exact = closed_loop(skill, g, ImpedanceGains(inertia_gain=1.0, tde_bound_nm=None), **quantised)
    default = closed_loop(skill, g, ImpedanceGains(), **quantised)
    assert rmse(default) < 0.8 * rmse(exact)
    assert default.saturated.mean() < 0.01


def test_against_an_obstacle_the_law_yields_in_proportion_to_one_over_x(reference):
    # a 2 cm cube on the path near the goal, which the reference runs through
    skill, g = reference
    k = int(0.85 * len(g.x))
    cube = dict(obstacles_board_m=(OBSTACLE, (float(g.x[k, 0]), float(g.x[k, 1]), 0.02)))
    model = TouchModel()

    def contact_torque(log):
        # |tau - G| over the last 0.3 s of the run: the arm rests against the cube
        G = np.zeros(3)
        out = []
        for i in range(len(log.t_s) - 300, len(log.t_s)):
            model.gravity(log.q_rad[i], out=G)
            out.append(np.linalg.norm(log.tau_nm[i] - G))
        return float(np.mean(out))

    soft = closed_loop(skill, g, ImpedanceGains(), x=1.0, **cube)
    stiff = closed_loop(skill, g, ImpedanceGains(), x=3.0, **cube)
    rigid = closed_loop(skill, g, ImpedanceGains(tde_bound_nm=None), x=1.0, **cube)
    assert contact_torque(soft) < 0.5 * contact_torque(stiff)
    assert soft.saturated.mean() < 0.05
    assert rigid.saturated.mean() > 0.2  # the unbounded estimate winds up into the cube


def test_a_push_is_rejected_as_by_the_unbounded_estimate_and_yielded_to_without_the_allowance(reference):
    # 1 N across the path for 0.3 s mid-movement, X = 1: within the tracking
    # allowance the default law moves as the unbounded estimate does; with the
    # allowance off (k_c X alone) the same push moves the arm by centimetres
    skill, g = reference
    n = g.t_s.shape[0]
    push = dict(push=((0.0, 1.0, 0.0), 0.5 * g.t_s[-1], 0.3))
    nominal = closed_loop(skill, g, ImpedanceGains(), x=1.0)

    def moved(gains):
        log = closed_loop(skill, g, gains, x=1.0, **push)
        return float(np.linalg.norm(log.p_m[:n] - nominal.p_m[:n], axis=1).max())

    default = moved(ImpedanceGains())
    unbounded = moved(ImpedanceGains(tde_bound_nm=None))
    without = moved(ImpedanceGains(tde_track_bound_nm=0.0))
    assert default < 1e-3 and default == pytest.approx(unbounded, rel=0.05, abs=2e-5)
    assert without > 10 * default


def test_the_papers_gains_from_the_configuration_run_clamped_and_warn(reference, caplog):
    skill, g = reference
    cfg = parse_config("[controller]\nks_nm_s_rad = 10\ngamma = 100\neps_nm = 1\n")
    gains = cfg.controller.gains()
    assert (gains.ks_nm_s_rad, gains.gamma, gains.eps_nm) == (10.0, 100.0, 1.0)
    with caplog.at_level(logging.WARNING, logger="reflexd.skills.impedance"):
        log = closed_loop(skill, g, gains, n=400)
    assert any("Gamma eps = 100 N m" in r.getMessage() for r in caplog.records)
    assert np.all(np.isfinite(log.tau_nm))
    assert np.all(np.abs(log.tau_nm) <= TOUCH_LIMITS.tau_max_nm)
    assert log.saturated.mean() > 0.9  # bang-bang at the clamp: not what the paper's arm did
