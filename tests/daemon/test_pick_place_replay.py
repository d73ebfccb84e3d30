"""Replay of pick-and-place logs: the gripper fed back from ``/gripper/state``, poll by poll."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from standins.dxl_servo import ServoLine, SimServo

from reflexd.daemon.config.root import Config
from reflexd.daemon.loop import gripper_setup
from reflexd.daemon.loop.replay import replay_run
from reflexd.daemon.loop.runner import Runner
from reflexd.daemon.runlog.read import ReplayLogError
from reflexd.daemon.safety.types import State
from reflexd.skills.skillfile import save_skill


@pytest.fixture
def skill_path(tmp_path_factory, learned_skill):
    p = tmp_path_factory.mktemp("pick") / "skill.json"
    save_skill(learned_skill, p)
    return p


def config(skill_path, log, **over):
    base = {"run.skill": str(skill_path), "task.start_cm": (4.0, 6.0, 0.5),
            "task.goal_cm": (18.0, 4.0, 0.5), "task.obstacle_cm": (10.0, 5.0, 4.0),
            "task.strategy": "left-forward", "run.emg": "none", "gripper.backend": "sim",
            "task.pick_place": True, "run.log": str(log)}
    return Config().with_overrides(**(base | over))


def assert_identical(rep):
    assert rep.identical(rep.default_tolerance_nm), (rep.end, rep.notes, rep.max_abs_diff_nm)
    assert rep.ticks_replayed == rep.ticks_logged and rep.commands_compared == rep.commands_logged
    assert any("its gripper replayed from the log's" in n for n in rep.notes)


def rewrite(src, dst, keep):
    """Copy the log at ``src`` to ``dst`` with the messages ``keep(topic, json) -> json | None``
    returns (None drops the message)."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        w = Writer(out)
        w.start(profile="", library="test")
        summary = reader.get_summary()
        ids = {}
        for sid, s in summary.schemas.items():
            ids[sid] = w.register_schema(s.name, s.encoding, s.data)
        chans = {}
        for cid, ch in summary.channels.items():
            chans[cid] = w.register_channel(ch.topic, ch.message_encoding, ids[ch.schema_id], ch.metadata)
        for m in reader.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        for a in reader.iter_attachments():
            w.add_attachment(a.log_time, a.create_time, a.name, a.media_type, a.data)
        for _, ch, m in reader.iter_messages(log_time_order=False):
            d = keep(ch.topic, json.loads(m.data))
            if d is not None:
                w.add_message(chans[ch.id], m.log_time, json.dumps(d).encode(), m.publish_time, m.sequence)
        w.finish()


def test_a_simulated_pick_and_place_with_20_g_replays_bit_identically(skill_path, tmp_path):
    log = tmp_path / "run.mcap"
    result = Runner(config(skill_path, log, **{"gripper.payload_kg": 0.02}), serve_socket=False).run()
    assert result.reason == "task done", result.reason
    rep = replay_run(log)
    assert_identical(rep)
    assert rep.end == "IDLE: task done"


def test_an_obstacle_announced_during_the_carry_replays_bit_identically(skill_path, tmp_path, learned_skill):
    from reflexd.daemon.loop.react import ScriptedObstacle
    from reflexd.daemon.loop.runner import TaskScript
    from reflexd.skills.generalize import generalize

    cube = (0.13, 0.046, 0.04)
    s, g = np.array([0.04, 0.06, 0.005]), np.array([0.18, 0.04, 0.005])
    plain = generalize(learned_skill, s, g, dt_s=1e-3)
    k = int(np.argmax((plain.x - s) @ (g - s) / float(np.sum((g - s) ** 2)) >= 0.2))
    log = tmp_path / "run.mcap"
    cfg = config(skill_path, log, **{"gripper.payload_kg": 0.02, "sim.obstacles_m": [list(cube)]})
    cfg = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, obstacle_m=None))  # none known
    result = Runner(cfg, serve_socket=False,
                    script=TaskScript([ScriptedObstacle(k, cube, None, None, on_reference=True)])).run()
    assert result.reason == "task done", result.reason
    rep = replay_run(log)
    assert_identical(rep)
    assert any("1 obstacles announced" in n for n in rep.notes)


def test_a_failed_grasp_replays_to_the_same_fault(skill_path, tmp_path, monkeypatch):
    sim = gripper_setup.sim_gripper_config
    monkeypatch.setattr(gripper_setup, "sim_gripper_config",
                        lambda cfg: dataclasses.replace(sim(cfg), place_object=False))
    log = tmp_path / "run.mcap"
    result = Runner(config(skill_path, log, **{"run.state_dir": str(tmp_path / "state")}),
                    serve_socket=False).run()
    assert result.state == State.FAULT and result.reason.startswith("grasp failed")
    rep = replay_run(log)
    assert_identical(rep)
    assert rep.end == f"FAULT: {result.reason}"


def test_the_dynamixel_pick_and_place_on_the_simulated_servo_replays(skill_path, tmp_path):
    object_counts = 2048 + round(0.75 * 4096 / (2 * math.pi))
    log = tmp_path / "run.mcap"
    with ServoLine(SimServo(1, position_counts=2048, object_counts=object_counts)) as line:
        cfg = config(skill_path, log, **{"gripper.backend": "dynamixel", "gripper.port": line.port,
                                         "gripper.grip_current_a": 0.3,
                                         # the servo moves in wall time, lockstep runs ahead of it:
                                         # room for a loaded machine (the replay does not wait)
                                         "gripper.grasp_timeout_s": 20.0, "gripper.release_timeout_s": 20.0})
        result = Runner(cfg, serve_socket=False).run()
    assert result.reason == "task done", result.reason
    rep = replay_run(log)  # the servo's line is closed: the replay needs no device
    assert_identical(rep)
    assert rep.end == "IDLE: task done"


def test_a_served_pick_and_place_then_a_plain_task_replays(skill_path, tmp_path, learned_skill):
    from reflexd.daemon.loop.runner import ScriptedRequest, ScriptedTask, TaskScript

    log = tmp_path / "serve.mcap"
    start, goal = (0.04, 0.06, 0.005), (0.18, 0.04, 0.005)
    script = TaskScript([ScriptedTask(10, learned_skill, start, goal, None, None, pick_place=True),
                         ScriptedTask(20, learned_skill, goal, start, None, None),
                         ScriptedRequest(12000, "stop")])
    cfg = config(skill_path, log, **{"task.pick_place": False, "supervisor.stop_ramp_s": 0.205})
    result = Runner(cfg, serve=True, serve_socket=False, script=script).run()
    assert result.reason == "stop requested", result.reason
    rep = replay_run(log)
    assert rep.served
    assert_identical(rep)


@pytest.fixture(scope="module")
def pick_place_log(tmp_path_factory, learned_skill):
    d = tmp_path_factory.mktemp("ppl")
    skill = d / "skill.json"
    save_skill(learned_skill, skill)
    log = d / "run.mcap"
    result = Runner(config(skill, log), serve_socket=False).run()
    assert result.reason == "task done"
    return log


_NEW = ("tick", "applied", "command_rad", "command_a", "link_error")


def test_an_old_format_pick_and_place_log_is_refused_with_the_reason(pick_place_log, tmp_path):
    old = tmp_path / "old.mcap"
    rewrite(pick_place_log, old, lambda topic, d: {k: v for k, v in d.items() if k not in _NEW}
            if topic == "/gripper/state" else d)
    with pytest.raises(ReplayLogError, match="has no tick and command sequence .recorded by an older "
                                             "reflexd.*cannot be replayed"):
        replay_run(old)


def _readings(log):
    with open(log, "rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/gripper/state"])]


def test_a_log_with_gripper_readings_removed_ends_the_replay_with_a_note(pick_place_log, tmp_path):
    grasp = next(r["tick"] for r in _readings(pick_place_log) if r["phase"] == "carry")
    cut = tmp_path / "cut.mcap"
    rewrite(pick_place_log, cut, lambda topic, d: None
            if topic == "/gripper/state" and grasp - 50 <= d["tick"] < grasp else d)
    rep = replay_run(cut)
    assert not rep.identical(rep.default_tolerance_nm)
    assert rep.end.startswith(f"the gripper's replay ended after {grasp - 50} ticks: no /gripper/state "
                              f"reading logged at tick {grasp - 50}"), rep.end
    assert "removed or dropped" in rep.end
    assert rep.ticks_replayed == grasp - 50 == rep.commands_compared
    assert rep.max_diff_nm == 0.0  # what was replayed up to the gap is the run's


def test_a_log_whose_readings_run_out_ends_the_replay_with_a_note(pick_place_log, tmp_path):
    last = _readings(pick_place_log)[-1]["tick"]
    cut = tmp_path / "cut.mcap"
    rewrite(pick_place_log, cut, lambda topic, d: None
            if topic == "/gripper/state" and d["tick"] > last - 300 else d)
    rep = replay_run(cut)
    assert "the log's gripper readings end at tick" in rep.end and not rep.identical()


def test_a_command_the_log_never_shows_ends_the_replay_with_a_note(pick_place_log, tmp_path):
    bad = tmp_path / "bad.mcap"
    rewrite(pick_place_log, bad, lambda topic, d: d | {"command_rad": 1.25}
            if topic == "/gripper/state" and d["applied"] == 1 else d)
    rep = replay_run(bad)
    assert "gripper command #1 was logged as (1.25" in rep.end and "the replayed machine asked for" in rep.end
    assert rep.ticks_replayed < rep.ticks_logged and not rep.identical()


def test_a_reading_that_does_not_read_is_named(pick_place_log, tmp_path):
    bad = tmp_path / "bad.mcap"
    rewrite(pick_place_log, bad, lambda topic, d: d | {"moving": "yes"} if topic == "/gripper/state" else d)
    with pytest.raises(ReplayLogError, match=r"/gripper/state message at log time \d+ ns does not read: "
                                             "ValueError: moving"):
        replay_run(bad)


@pytest.mark.parametrize("change, note", [
    (lambda d: d | {"applied": 2, "command_rad": 0.0, "command_a": 0.3} if d["phase"] == "grasp" else d,
     "the gripper reading at tick 10 follows command #2, which the replayed machine has not sent "
     "(it sent 1)"),
    (lambda d: d | {"tick": d["tick"] - 5} if d["tick"] >= 300 else d,
     "the log has a gripper reading at tick 295, where the replay did not poll (it polled after 300 ticks)"),
])
def test_readings_that_disagree_with_the_replayed_machine_end_the_replay_with_a_note(pick_place_log, tmp_path,
                                                                                      change, note):
    bad = tmp_path / "bad.mcap"
    rewrite(pick_place_log, bad, lambda topic, d: change(d) if topic == "/gripper/state" else d)
    rep = replay_run(bad)
    assert note in rep.end, rep.end
    assert any(n.startswith("the gripper's replay ended early: ") for n in rep.notes)
    assert not rep.identical()
