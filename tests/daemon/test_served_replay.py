"""A served log replays: a serving daemon (lockstep clock, the control socket, the
simulated arm and armband) runs two tasks with a ``load`` of another skill between
them; ``reflexd replay --compare`` of its log runs the tasks and the load at their
logged ticks and gives the logged commands bit for bit. The other skill as the
run's own (``--skill``) makes the compare fail; a replay that left the load out
(the loaded skill's EMG filter) differs; a log without the loaded skill's
attachment is refused naming its hash.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from reflexd.daemon.cli.replay import register
from reflexd.daemon.config.root import Config, parse_config
from reflexd.daemon.control.client import request
from reflexd.daemon.control.protocol import DaemonNotRunning
from reflexd.daemon.loop.replay import _rerun, is_served, replay_run, served_script
from reflexd.daemon.loop.runner import (
    TASK_ENDED,
    TASK_STARTED,
    Runner,
    ScriptedLoad,
    ScriptedRequest,
    ScriptedTask,
    TaskScript,
    skill_attachment_name,
)
from reflexd.daemon.runlog.read import ReplayLogError, load_run_log
from reflexd.daemon.safety.types import State
from reflexd.skills.skillfile import load_skill, save_skill, skill_hash

GOALS_M = ((0.18, 0.04, 0.005), (0.06, 0.07, 0.005))


def cli(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="reflexd")
    register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(argv)
    return args.func(args)


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


class _Observed(Runner):
    """A Runner that releases ``ended`` each time a task ends (test synchronisation:
    in lockstep a task can start and end between two status polls)."""

    def __init__(self, *a: Any, **k: Any) -> None:
        super().__init__(*a, **k)
        self.ended = threading.Semaphore(0)

    def _end_task(self, *a: Any, **k: Any) -> None:
        super()._end_task(*a, **k)
        self.ended.release()


def _wait_listening(sock: Path, limit_s: float = 60.0) -> None:
    deadline = time.monotonic() + limit_s
    while True:
        try:
            if "tick" in request(sock, "status"):
                return
        except (DaemonNotRunning, OSError):  # not listening yet
            pass
        assert time.monotonic() < deadline, "the serving daemon never answered"
        time.sleep(0.02)


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory, learned_skill: Any) -> dict[str, Any]:
    """The served log: task 1 with skill A, ``load`` of skill B (a DMP weight and the
    EMG map's x_max changed: another plan, another stiffness), task 2 with B, stop."""
    tmp = tmp_path_factory.mktemp("served")
    a = save_skill(learned_skill, tmp / "skill.json")
    d = json.loads(a.read_text())
    d["ordinary"]["weights"][0][0] += 1.0
    d["emg"]["map"] = dict(d["emg"].get("map") or {}) | {"x_max": 2.0}
    b = tmp / "other.json"
    b.write_text(json.dumps(d))
    sock, log = tmp / "served.sock", tmp / "served.mcap"
    cfg = Config().with_overrides(**{
        "run.skill": str(a), "run.emg": "sim", "run.clock": "lockstep", "run.rate_hz": 250.0,
        "run.socket": str(sock), "run.log": str(log), "run.state_dir": str(tmp / "state"),
        # a low robust floor (Gamma eps) so the EMG stiffness shows in the torque
        "controller.eps_nm": 1e-4,
        "task.start_cm": (4.0, 6.0, 0.5), "task.goal_cm": (18.0, 4.0, 0.5)})
    runner = _Observed(cfg, serve=True)
    out: dict[str, Any] = {}
    th = threading.Thread(target=lambda: out.setdefault("r", runner.run()))
    th.start()
    try:
        _wait_listening(sock)
        request(sock, "task", {"start": [0.0, 0.0, 0.0], "goal": list(GOALS_M[0])})
        assert runner.ended.acquire(timeout=120), "task 1 did not end"
        assert request(sock, "load", {"path": str(b)})["skill_sha256"] == skill_hash(load_skill(b))
        request(sock, "task", {"start": [0.0, 0.0, 0.0], "goal": list(GOALS_M[1])})
        assert runner.ended.acquire(timeout=120), "task 2 did not end"
        assert request(sock, "stop")["ending"] is True
    finally:
        th.join(120)
        if th.is_alive():  # a failed check above: end the daemon so pytest can exit
            runner._stop_flag = True
            th.join(60)
    assert out["r"].state == State.IDLE and out["r"].log_drops == 0
    return {"log": log, "a": a, "b": b}


def test_a_served_log_records_its_tasks(served: dict[str, Any]) -> None:
    log = load_run_log(served["log"])
    assert log.metadata["serve"] == "true" and is_served(log)
    started = [e for e in log.events if e["reason"] == TASK_STARTED]
    ended = [e for e in log.events if e["reason"] == TASK_ENDED]
    sha_a, sha_b = skill_hash(load_skill(served["a"])), skill_hash(load_skill(served["b"]))
    assert [e["detail"]["skill_sha256"] for e in started] == [sha_a, sha_b]
    assert [json.loads(e["detail"]["goal_m"]) for e in started] == [list(g) for g in GOALS_M]
    assert all(e["detail"]["obstacle_m"] == "none" and e["detail"]["strategy"] == "none" for e in started)
    # the start is where the tool was when the task was asked for (held still there),
    # not the request's start; the tick is the count of ticks run, the event's stamp its own
    for e in started:
        k = int(e["detail"]["tick"])
        np.testing.assert_allclose(json.loads(e["detail"]["start_m"]), log.arm.p_board_tool_m[k - 1],
                                   atol=1e-3)
        assert log.arm.stamp_ns[k - 1] == e["stamp_ns"]
    assert [e["detail"]["why"] for e in ended] == ["task done", "task done"]
    assert all(e["detail"]["state"] == "IDLE" for e in ended)
    assert skill_attachment_name(sha_b) in log.attachments


def test_a_served_log_replays_bit_identically(served: dict[str, Any], capsys) -> None:
    log = load_run_log(served["log"])
    r = replay_run(served["log"])
    assert r.skill_matches and r.ticks_match and not r.ran_out and r.facts_match
    assert r.ticks_replayed == log.ticks and r.commands_compared == r.commands_logged == log.ticks
    assert np.array_equal(bits(r.commands_nm), bits(log.command_tau_nm))
    assert any("replayed in serve mode with its 2 tasks and 1 skill loads" in n for n in r.notes)
    assert cli(["replay", str(served["log"]), "--compare"]) == 0
    out = capsys.readouterr().out
    assert "max |tau_new - tau_logged| = 0.0 N m" in out and "bit-identical" in out


def test_the_other_skill_as_the_runs_own_makes_the_compare_fail(served: dict[str, Any], capsys) -> None:
    assert cli(["replay", str(served["log"]), "--compare", "--skill", str(served["b"])]) == 1
    cap = capsys.readouterr()
    assert "DIFFERENT" in cap.out and "skill hash mismatch" in cap.err


def test_the_loaded_skills_emg_filter_takes_effect_in_the_replay(served: dict[str, Any],
                                                                 tmp_path: Path) -> None:
    # the tasks name their skill, so without the load only its EMG filter is missing
    log = load_run_log(served["log"])
    cfg = parse_config(log.config_text)
    own = tmp_path / "skill.json"
    own.write_bytes(log.attachments["skill.json"])
    script, _ = served_script(log, own, tmp_path)
    steps = script.steps()
    assert sum(isinstance(s, ScriptedLoad) for s in steps) == 1
    commands = []
    for kept in (steps, [s for s in steps if not isinstance(s, ScriptedLoad)]):
        arm, ran_out, _ = _rerun(log, cfg, own, tmp_path / str(len(kept)), TaskScript(kept))
        assert not ran_out
        commands.append(arm.commands.copy())
    assert np.array_equal(bits(commands[0]), bits(log.command_tau_nm))
    assert commands[1].shape == commands[0].shape
    k = int([e for e in log.events if e["reason"] == TASK_STARTED][1]["detail"]["tick"])
    assert np.array_equal(bits(commands[1][:k]), bits(log.command_tau_nm[:k]))  # up to task 2
    assert np.max(np.abs(commands[1] - log.command_tau_nm)) > 0.0


def _copy_without(src: Path, dst: Path, attachment: str) -> Path:
    """Copy the run log ``src`` to ``dst`` without the attachment named ``attachment``."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start()
        for m in r.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        for a in r.iter_attachments():
            if a.name != attachment:
                w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        ids: dict[int, int] = {}
        for sch, ch, msg in r.iter_messages(log_time_order=False):
            if ch.id not in ids:
                ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                w.register_schema(sch.name, sch.encoding, sch.data))
            w.add_message(ids[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()
    return dst


def test_a_loaded_skill_the_log_does_not_attach_is_refused_naming_it(served: dict[str, Any],
                                                                     tmp_path: Path) -> None:
    sha_b = skill_hash(load_skill(served["b"]))
    dst = _copy_without(served["log"], tmp_path / "without.mcap", skill_attachment_name(sha_b))
    with pytest.raises(ReplayLogError, match=rf"without\.mcap: the skill load after \d+ ticks used the "
                                             rf"skill with sha256 {sha_b}, which the log does not "
                                             r"attach .*--skill replaces only the run's own skill"):
        replay_run(dst)


# the requests of a served log that show in its supervisor transitions: a stop of a
# running task, an estop, a reset; here a serving daemon gets them from a script
SCRIPTS = {
    "stop_while_running": [("task", 10, GOALS_M[0]), ("stop", 60, None)],
    # the reset once the arm, at zero torque in ESTOP, has fallen to rest (seconds)
    "estop_reset_task": [("task", 10, GOALS_M[0]), ("estop", 40, None), ("reset", 2000, None),
                         ("task", 2020, GOALS_M[1]), ("stop", 2500, None)],
}


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_stops_estops_and_resets_of_a_served_log_replay_at_their_ticks(
        name: str, served: dict[str, Any], tmp_path: Path) -> None:
    skill = load_skill(served["a"])
    start = (0.04, 0.06, 0.005)
    steps: list[Any] = []
    for kind, tick, goal in SCRIPTS[name]:
        steps.append(ScriptedTask(tick, skill, start, goal, None, None) if kind == "task"
                     else ScriptedRequest(tick, kind))
    log = tmp_path / f"{name}.mcap"
    cfg = Config().with_overrides(**{
        "run.skill": str(served["a"]), "run.emg": "sim", "run.clock": "lockstep", "run.rate_hz": 250.0,
        "run.log": str(log), "run.state_dir": str(tmp_path / "state"), "controller.eps_nm": 1e-4,
        "task.start_cm": (4.0, 6.0, 0.5), "task.goal_cm": (18.0, 4.0, 0.5)})
    result = Runner(cfg, serve=True, serve_socket=False, script=TaskScript(steps)).run()
    events = load_run_log(log).events
    transitions = [(e["from_state"], e["to_state"]) for e in events if e["kind"] == "transition"]
    if name == "stop_while_running":
        assert result.state == State.IDLE and ("RUNNING", "STOPPING") in transitions
        assert result.ticks > 60  # the ramp to the hold ran before the daemon ended
    else:
        assert ("IDLE", "ESTOP") not in transitions and ("RUNNING", "ESTOP") in transitions
        assert ("ESTOP", "IDLE") in transitions and result.ticks == 2500
        assert len([e for e in events if e["reason"] == TASK_STARTED]) == 2
    r = replay_run(log)
    assert r.served and r.ticks_match and not r.ran_out and r.identical()
    assert np.array_equal(bits(r.commands_nm), bits(load_run_log(log).command_tau_nm))
