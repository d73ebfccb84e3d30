"""Two answers of a serving daemon that must be true: a ``stop`` in ESTOP ends the
daemon and says so (accepted, ``ending: true``; the stop stays latched), and a
queued task whose arm or start the supervisor refuses is not followed (a warning
event says the client was told ``queued``; the daemon stays IDLE, holding).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from reflexd.daemon.config.root import Config
from reflexd.daemon.control.client import request
from reflexd.daemon.control.protocol import DaemonNotRunning
from reflexd.daemon.loop import runner as runner_module
from reflexd.daemon.loop.runner import (
    TASK_NOT_STARTED,
    TASK_STARTED,
    Runner,
    ScriptedRequest,
    ScriptedTask,
    TaskScript,
)
from reflexd.daemon.runlog.schemas import stamp_from_json
from reflexd.daemon.safety.latch import StopLatch
from reflexd.daemon.safety.types import State, Verdict
from reflexd.skills.skillfile import save_skill

START_M, GOAL_M = (0.04, 0.06, 0.005), (0.18, 0.04, 0.005)


@pytest.fixture(scope="module")
def skill_path(tmp_path_factory: pytest.TempPathFactory, learned_skill: Any) -> Path:
    return save_skill(learned_skill, tmp_path_factory.mktemp("fixes") / "skill.json")


def _config(skill_path: Path, tmp_path: Path, **over: Any) -> Config:
    return Config().with_overrides(**({
        "run.skill": str(skill_path), "run.emg": "none", "run.state_dir": str(tmp_path / "state"),
        "task.start_cm": tuple(v * 100 for v in START_M), "task.goal_cm": tuple(v * 100 for v in GOAL_M),
        "run.rate_hz": 250.0} | over))


def _events(log: Path) -> list[dict[str, Any]]:
    with open(log, "rb") as f:
        return [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/events"]


def test_a_stop_in_estop_is_accepted_ends_the_daemon_and_the_latch_stays(skill_path: Path,
                                                                        tmp_path: Path) -> None:
    sock = tmp_path / "s.sock"
    cfg = _config(skill_path, tmp_path, **{"run.clock": "realtime", "run.socket": str(sock),
                                           "run.rate_hz": 1000.0, "run.realtime_fifo_priority": None,
                                           "run.lock_memory": False})
    runner = Runner(cfg, serve=True)
    out: dict[str, Any] = {}
    th = threading.Thread(target=lambda: out.setdefault("r", runner.run()))
    th.start()
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if "tick" in request(sock, "status"):
                    break
            except (DaemonNotRunning, OSError):  # not listening yet
                pass
            assert time.monotonic() < deadline, "the serving daemon never answered"
            time.sleep(0.02)
        assert request(sock, "estop")["state"] == "ESTOP"
        # the reply tells the truth: the daemon ends (before, this was "refused" and it ended)
        assert request(sock, "stop") == {"state": "ESTOP", "ending": True}
        th.join(30)
        assert not th.is_alive(), "a stop in ESTOP did not end the serving daemon"
    finally:
        if th.is_alive():
            runner._stop_flag = True
            th.join(30)
    assert out["r"].state == State.ESTOP
    held = StopLatch(tmp_path / "state").read()
    assert held is not None and held.state == "ESTOP"  # a restart still refuses until a reset


def _refusing(which: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Make the supervisor refuse ``arm`` or ``start`` (neither can in IDLE: the guard
    is for a supervisor that has a reason to)."""
    cls = runner_module.Supervisor

    def refuse(self: Any, now_ns: int) -> Verdict:
        return Verdict(False, self.state, f"cannot {which}: refused for the test")

    monkeypatch.setattr(cls, which, refuse)


@pytest.mark.parametrize("which", ["arm", "start"])
def test_a_queued_task_the_supervisor_refuses_to_start_is_not_followed(
        which: str, skill_path: Path, tmp_path: Path, learned_skill: Any,
        monkeypatch: pytest.MonkeyPatch) -> None:
    _refusing(which, monkeypatch)
    log = tmp_path / "refused.mcap"
    cfg = _config(skill_path, tmp_path, **{"run.clock": "lockstep", "run.log": str(log)})
    script = TaskScript([ScriptedTask(10, learned_skill, START_M, GOAL_M, None, None),
                         ScriptedRequest(60, "stop")])
    runner = Runner(cfg, serve=True, serve_socket=False, script=script)
    result = runner.run()
    assert result.state == State.IDLE and result.ticks == 60 and result.reason == "stop requested"
    # not followed: the reference stays where the tool is (the hold), every tick
    with open(log, "rb") as f:
        msgs = [(ch.topic, json.loads(m.data)) for _, ch, m in make_reader(f).iter_messages()]
    tool = np.array([d["p_board_tool_m"] for t, d in msgs if t == "/arm/state"])
    ref = np.array([d["p_board_m"] for t, d in msgs if t == "/reference"])
    assert len(tool) == len(ref) == 60 and np.array_equal(ref, tool)
    events = _events(log)
    refused = [e for e in events if e["reason"] == TASK_NOT_STARTED]
    assert len(refused) == 1 and refused[0]["kind"] == "warning"
    d = refused[0]["detail"]
    assert d["queued"] == "true" and "refused for the test" in d["why"] and d["tick"] == "10"
    assert "told the task was queued" in d["note"]
    assert not [e for e in events if e["reason"] == TASK_STARTED]
    # nothing ran: no RUNNING, and a start refused after the arm is disarmed again
    states = [(e["from_state"], e["to_state"]) for e in events if e["kind"] == "transition"]
    assert ("ARMED", "RUNNING") not in states
    assert states == ([] if which == "arm" else [("IDLE", "ARMED"), ("ARMED", "IDLE")])
    # ... at once, in the task's tick: not left ARMED, where no further task is taken
    assert len({stamp_from_json(e["stamp"]) for e in events
                if e["kind"] == "transition"}) == (0 if which == "arm" else 1)
