"""The service's mode: a serving daemon starts IDLE, holding the arm against
gravity, and never runs its configured task by itself; it moves only once a
``task`` arrives over the control socket."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from reflexd.daemon.config.root import Config
from reflexd.daemon.control.client import request
from reflexd.daemon.loop.runner import Runner
from reflexd.daemon.safety.types import State
from reflexd.skills.skillfile import save_skill

START_CM, GOAL_CM = (4.0, 6.0, 0.5), (18.0, 4.0, 0.5)


@pytest.fixture(scope="module")
def skill_path(tmp_path_factory, learned_skill) -> Path:
    return save_skill(learned_skill, tmp_path_factory.mktemp("serve") / "skill.json")


def status_until(sock: Path, done, limit_s: float = 40.0) -> dict:
    """Poll the status on ``sock`` until ``done(status)``; returns that status (or
    fails the test when the time is up)."""
    deadline, last = time.monotonic() + limit_s, {}
    while time.monotonic() < deadline:
        try:
            last = request(sock, "status")
            if done(last):
                return last
        except Exception:  # not listening yet
            pass
        time.sleep(0.02)
    pytest.fail(f"the daemon's status never got there: {last}")


def read_run_log(path: Path) -> tuple[list[dict], np.ndarray, np.ndarray, np.ndarray]:
    """The log's /events, and per tick the log time (ns), the tool's position and the
    reference's (m, (n, 3))."""
    events, stamps, tool, ref = [], [], [], []
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=True):
            if ch.topic == "/events":
                events.append(json.loads(m.data) | {"log_time": m.log_time})
            elif ch.topic == "/arm/state":
                stamps.append(m.log_time)
                tool.append(json.loads(m.data)["p_board_tool_m"])
            elif ch.topic == "/reference":
                ref.append(json.loads(m.data)["p_board_m"])
    n = min(len(tool), len(ref))
    return events, np.array(stamps[:n]), np.array(tool[:n]), np.array(ref[:n])


def test_a_serving_daemon_does_not_move_until_a_task_arrives(skill_path, tmp_path):
    sock, log = tmp_path / "serve.sock", tmp_path / "serve.mcap"
    # a complete configured task: a run would follow it at once, the service must not
    cfg = Config().with_overrides(**{
        "run.skill": str(skill_path), "run.emg": "none", "run.clock": "realtime",
        "run.socket": str(sock), "run.log": str(log), "run.realtime_fifo_priority": None,
        "run.lock_memory": False, "task.start_cm": START_CM, "task.goal_cm": GOAL_CM,
        "task.obstacle_cm": (10.0, 5.0, 4.0), "task.strategy": "left-forward",
        # the machine is shared: missed deadlines are not what this test is about
        "supervisor.max_consecutive_overruns": 1000, "supervisor.max_overrun_fraction": 0.9})
    runner = Runner(cfg, serve=True)
    out: dict = {}
    th = threading.Thread(target=lambda: out.setdefault("r", runner.run()))
    th.start()
    try:
        first = status_until(sock, lambda s: "tick" in s)
        assert first["state"] == "IDLE"
        # half a second of ticks later: still IDLE, ticking, and the reference is the tool
        later = status_until(sock, lambda s: s["tick"] >= first["tick"] + 500)
        assert later["state"] == "IDLE" and later["tracking_error_mm"] == 0.0
        request(sock, "task", {"start": [v / 100 for v in START_CM], "goal": [v / 100 for v in GOAL_CM]})
        running = status_until(sock, lambda s: s["state"] == "RUNNING")
        status_until(sock, lambda s: s["tick"] >= running["tick"] + 500)
        request(sock, "stop")
    finally:
        th.join(60)
        if th.is_alive():  # a failed check above: end the daemon so pytest can exit
            request(sock, "stop")
            th.join(60)
    assert out["r"].state == State.IDLE and not out["r"].failed

    events, stamps, tool, ref = read_run_log(log)
    transitions = [e for e in events if e["kind"] == "transition"]
    assert [(e["from_state"], e["to_state"]) for e in transitions[:2]] == [("IDLE", "ARMED"),
                                                                          ("ARMED", "RUNNING")]
    idle = stamps < transitions[0]["log_time"]  # every tick before the task was asked for
    assert idle.sum() >= 500
    # no reference of its own: the passive tick's reference is where the tool is ...
    assert np.array_equal(ref[idle], tool[idle])
    # ... and the gravity hold keeps the tool where it started (it would sag by cm unheld)
    drift = np.linalg.norm(tool[idle] - tool[0], axis=1)
    assert drift.max() < 1e-3, drift.max()
    np.testing.assert_allclose(tool[0], np.array(START_CM) / 100, atol=2e-3)
    # the task then moves it
    assert np.linalg.norm(tool[-1] - tool[0]) > 2e-3


def test_exit_statuses_of_reflexd_run(skill_path, tmp_path, monkeypatch, capsys):
    # 1: a device error once the loop runs (the arm gets the safe torque, the FAULT is
    # latched, Restart=on-failure may start it again); 2: refused at start, which the
    # unit does not restart (RestartPreventExitStatus=2); 0: a clean stop
    from reflexd.daemon.cli.commands import EXIT_CLEAN, EXIT_FAILED, EXIT_REFUSED, main
    from reflexd.daemon.loop import runner as runner_module
    from reflexd.drivers.replay import ArmTrack, ReplayArm
    from reflexd.drivers.touch.model import TouchModel

    model = TouchModel()
    q = np.tile(model.ik(np.array(START_CM) / 100), (50, 1))
    track = ArmTrack(np.arange(50) * 1_000_000, q, np.zeros((50, 3)), np.zeros((50, 3)),
                     np.zeros(50, dtype=np.int64), np.array([model.fk(x) for x in q]))
    # an arm whose samples end after 50 ticks: read() raises a DeviceError in the loop
    monkeypatch.setattr(runner_module, "build_arm", lambda *a, **k: ReplayArm(
        track, model=model, limits=model.limits, period_s=0.001))
    state = tmp_path / "state"
    argv = ["run", "--skill", str(skill_path), "--emg", "none", "--state-dir", str(state),
            "--no-socket", "--start", "4,6,0.5", "--goal", "18,4,0.5", "--unit", "cm"]
    assert main(argv) == EXIT_FAILED == 1
    err = capsys.readouterr().err
    assert "ended on an error in its loop: ReplayExhausted" in err
    assert main(argv) == EXIT_REFUSED == 2  # the FAULT is latched
    assert "a stop is latched: FAULT" in capsys.readouterr().err
    assert main(["reset", "--socket", str(tmp_path / "nobody.sock"), "--state-dir", str(state)]) == 0
    monkeypatch.undo()
    assert main(argv + ["--duration-s", "0.05"]) == EXIT_CLEAN == 0
    with pytest.raises(SystemExit) as e:  # a usage error: argparse's own status 2
        main(argv + ["--rate-hz", "fast"])
    assert e.value.code == 2
