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
