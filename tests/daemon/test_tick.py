"""One control tick behind every entry point: the same scripted arm driven by
``reflexd run`` (the Runner), ``reflexd replay`` (the Runner on the run's log),
the closed-loop benchmark and ``reflexd record`` (the passive tick) receives the
same commands, bit for bit, as the tick stepped by hand.

The scripted arm is a :class:`~reflexd.drivers.replay.ReplayArm` over a track
made here: the generalised reference with a small deterministic wobble, so the
law has errors to act on, and a button pressed twice for the recorder.
"""

from __future__ import annotations

import numpy as np
import pytest

from reflexd.daemon.config.root import Config
from reflexd.daemon.loop.closed_loop import run_closed_loop
from reflexd.daemon.loop.replay import replay_run
from reflexd.daemon.loop.runner import Runner, resolve_strategy
from reflexd.daemon.loop.setup import supervisor_settings
from reflexd.daemon.loop.tick import PassiveLaw, Reference, Tick
from reflexd.daemon.recording.record import PASSIVE_SUPERVISOR, RecordSettings, record
from reflexd.daemon.safety.supervisor import Supervisor
from reflexd.daemon.safety.types import State
from reflexd.drivers.replay import ArmTrack, ReplayArm
from reflexd.drivers.touch.model import TouchModel
from reflexd.drivers.types import TrialLabel
from reflexd.skills.generalize import generalize, reference_steppers
from reflexd.skills.impedance import TdeImpedanceLaw
from reflexd.skills.joint_reference import JointReference
from reflexd.skills.skillfile import save_skill

PERIOD_S = 0.001
START_CM, GOAL_CM, OBSTACLE_CM = (4.0, 6.0, 0.5), (18.0, 4.0, 0.5), (10.0, 5.0, 4.0)
RAMP_TICKS = 300  # the run's stop ramp (200 ms) with room to spare


@pytest.fixture(scope="module")
def setup(tmp_path_factory, learned_skill):
    folder = tmp_path_factory.mktemp("tick")
    skill_path = save_skill(learned_skill, folder / "skill.json")
    cfg = Config().with_overrides(**{
        "run.skill": str(skill_path), "run.emg": "none", "run.log": str(folder / "run.mcap"),
        "task.start_cm": START_CM, "task.goal_cm": GOAL_CM, "task.obstacle_cm": OBSTACLE_CM,
        "task.strategy": "left-forward"})
    g = generalize(learned_skill, np.array(START_CM) / 100, np.array(GOAL_CM) / 100,
                   np.array(OBSTACLE_CM) / 100, resolve_strategy("left-forward", learned_skill.strategy_map),
                   dt_s=PERIOD_S)
    return cfg, learned_skill, g


def scripted_track(g, extra_ticks: int, presses: tuple[tuple[int, int], ...] = ()) -> ArmTrack:
    """The reference's path, wobbling by up to 0.3 mm, then held at the goal."""
    model = TouchModel()
    x = np.concatenate([g.x, np.repeat(g.x[-1:], extra_ticks, axis=0)])
    n = x.shape[0]
    k = np.arange(n)
    wobble = 3e-4 * np.stack([np.sin(k / 37.0), np.cos(k / 53.0), np.sin(k / 71.0)], axis=1)
    q = np.array([model.ik(p) for p in x + wobble])
    qd = np.vstack([np.zeros((1, 3)), np.diff(q, axis=0) / PERIOD_S])
    buttons = np.zeros(n, dtype=np.int64)
    for a, b in presses:
        buttons[a:b] = 1
    return ArmTrack(stamp_ns=k * int(PERIOD_S * 1e9), q_rad=q, qd_rad_s=qd, gimbal_rad=np.zeros((n, 3)),
                    buttons=buttons, p_board_tool_m=np.array([model.fk(qi) for qi in q]))


def scripted_arm(track: ArmTrack) -> ReplayArm:
    model = TouchModel()
    return ReplayArm(track, model=model, limits=model.limits, period_s=PERIOD_S)


def by_hand(arm: ReplayArm, law, supervisor: Supervisor, n: int,
            reference: Reference | None = None) -> np.ndarray:
    """The tick stepped by hand, ``n`` ticks one period apart from 0: their commands."""
    tick = Tick(arm, law, supervisor, joint_reference=JointReference(arm.model), reference=reference)
    period_ns = int(PERIOD_S * 1e9)
    with arm:
        tick.start(0)
        for k in range(n):
            tick.step(k * period_ns, k)
        return arm.commands.copy()


def test_run_replay_and_the_closed_loop_command_what_the_tick_commands(setup):
    cfg, skill, g = setup
    n = g.t_s.shape[0]
    track = scripted_track(g, RAMP_TICKS)
    law = lambda arm: TdeImpedanceLaw(arm.model, cfg.controller.gains(), arm.limits.tau_max_nm,  # noqa: E731
                                      PERIOD_S, delay_ticks=int(arm.command_delay_ticks))

    arm = scripted_arm(track)
    pos, stiff = reference_steppers(skill, g)
    hand = by_hand(arm, law(arm), Supervisor(supervisor_settings(cfg.supervisor), arm.limits), n,
                   Reference(pos, stiff, n))

    run_arm = scripted_arm(track)
    result = Runner(cfg, serve_socket=False, arm=run_arm).run()
    assert result.state == State.IDLE and result.reason == "task done", result.reason
    run = run_arm.commands
    assert run.shape[0] > n  # the task, then the stop ramp
    assert np.abs(run[:n]).max() > 0.01  # the law acted on the wobble
    np.testing.assert_array_equal(run[:n].view(np.int64), hand.view(np.int64))

    replayed = replay_run(result.log_files[0])
    np.testing.assert_array_equal(replayed.commands_nm.view(np.int64), run.view(np.int64))

    loop_arm = scripted_arm(track)
    pos, stiff = reference_steppers(skill, g)
    with loop_arm:
        log = run_closed_loop(loop_arm, law(loop_arm), pos, stiff, JointReference(loop_arm.model), n,
                              supervisor=supervisor_settings(cfg.supervisor))
    np.testing.assert_array_equal(log.tau_nm.view(np.int64), hand.view(np.int64))
    np.testing.assert_array_equal(loop_arm.commands.view(np.int64), hand.view(np.int64))


def test_record_commands_what_the_passive_tick_commands(setup, tmp_path):
    _, _, g = setup
    # press 60 ms, move, press 60 ms again; then the EMG grace before the trial is written
    track = scripted_track(g, 400, presses=((100, 160), (g.t_s.shape[0] - 200, g.t_s.shape[0] - 140)))
    rec_arm = scripted_arm(track)
    result = record(rec_arm, None, RecordSettings(label=TrialLabel(), out_dir=tmp_path, trials=1,
                                                 clock="lockstep"))
    assert result.reason == "trials recorded" and len(result.paths) == 1
    recorded = rec_arm.commands
    n = recorded.shape[0]

    arm = scripted_arm(track)
    hand = by_hand(arm, PassiveLaw(arm.model, arm.limits.tau_max_nm),
                   Supervisor(PASSIVE_SUPERVISOR, arm.limits), n)
    np.testing.assert_array_equal(recorded.view(np.int64), hand.view(np.int64))
    # and it is gravity compensation, computed here independently
    model, tau_max = arm.model, arm.limits.tau_max_nm
    expected = np.array([np.clip(model.gravity(q), -tau_max, tau_max) for q in track.q_rad[:n]])
    np.testing.assert_array_equal(recorded, expected)
    assert np.abs(recorded).max() > 0.01


def test_an_exception_in_the_tick_is_the_same_safe_stop_everywhere(setup):
    """The same NaN in the arm's input stops the run and the closed loop alike: the
    law refuses it, the supervisor faults and its safe torque (the stop ramp's
    damping of the latest checked state) is the last command before the
    exception propagates."""
    cfg, skill, g = setup
    n = g.t_s.shape[0]
    track = scripted_track(g, RAMP_TICKS)
    qd = np.array(track.qd_rad_s)
    qd[500, 1] = np.nan
    bad = ArmTrack(stamp_ns=track.stamp_ns, q_rad=track.q_rad, qd_rad_s=qd, gimbal_rad=track.gimbal_rad,
                   buttons=track.buttons, p_board_tool_m=track.p_board_tool_m)
    run_arm = scripted_arm(bad)
    with pytest.raises(ValueError, match="qd is not finite"):
        Runner(cfg.with_overrides(**{"run.log": None}), serve_socket=False, arm=run_arm).run()
    loop_arm = scripted_arm(bad)
    pos, stiff = reference_steppers(skill, g)
    with loop_arm, pytest.raises(ValueError, match="qd is not finite"):
        run_closed_loop(loop_arm, TdeImpedanceLaw(loop_arm.model, cfg.controller.gains(),
                                                  loop_arm.limits.tau_max_nm, PERIOD_S),
                        pos, stiff, JointReference(loop_arm.model), n,
                        supervisor=supervisor_settings(cfg.supervisor))
    run, loop = run_arm.commands, loop_arm.commands
    assert run.shape[0] == loop.shape[0] == 501  # 500 ticks, then the safe torque for the bad sample
    np.testing.assert_array_equal(run.view(np.int64), loop.view(np.int64))
    damping = supervisor_settings(cfg.supervisor).damping_nm_s_rad
    np.testing.assert_allclose(run[500], -damping * track.qd_rad_s[499], rtol=1e-12)


def test_an_exception_around_the_tick_commands_the_safe_torque_first(setup, monkeypatch):
    """A failure outside the tick (here the housekeeping after tick 300: the log, the
    socket's requests) still drives the supervisor to FAULT and commands its safe
    torque before the exception leaves the run; then the arm is closed."""
    cfg, _, g = setup
    track = scripted_track(g, RAMP_TICKS)
    arm = scripted_arm(track)
    runner = Runner(cfg.with_overrides(**{"run.log": None}), serve_socket=False, arm=arm)
    calls = {"n": 0}
    housekeeping = Runner._housekeeping

    def failing(self, r, rec):
        calls["n"] += 1
        if calls["n"] == 300:
            raise RuntimeError("the log hand-off broke")
        housekeeping(self, r, rec)

    monkeypatch.setattr(Runner, "_housekeeping", failing)
    with pytest.raises(RuntimeError, match="the log hand-off broke"):
        runner.run()
    commands = arm.commands
    assert commands.shape[0] == 301 and not arm.is_open  # 300 ticks, the safe torque, then closed
    damping = supervisor_settings(cfg.supervisor).damping_nm_s_rad
    np.testing.assert_allclose(commands[300], -damping * track.qd_rad_s[299], rtol=1e-12)
    assert np.abs(commands[299] - commands[300]).max() > 1e-3  # not the law's command repeated
