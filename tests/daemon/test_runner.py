"""The daemon's run end to end on the simulated arm and EMG: lockstep to the
end of the task with a log, a fault that ends the run non-zero, and the
control socket during a realtime run."""

from __future__ import annotations

import json
import threading
import time
from collections import Counter

import numpy as np
import pytest
from mcap.reader import make_reader

from reflexd.daemon.cli.commands import main
from reflexd.daemon.config.root import Config
from reflexd.daemon.control.client import request
from reflexd.daemon.loop.runner import Runner
from reflexd.daemon.safety.types import State
from reflexd.skills.skillfile import save_skill


@pytest.fixture(scope="module")
def skill_path(tmp_path_factory, learned_skill):
    p = tmp_path_factory.mktemp("run") / "skill.json"
    save_skill(learned_skill, p)
    return p


def config(skill_path, **over):
    base = {"run.skill": str(skill_path), "task.start_cm": (4.0, 6.0, 0.5),
            "task.goal_cm": (18.0, 4.0, 0.5), "task.obstacle_cm": (10.0, 5.0, 4.0),
            "task.strategy": "left-forward"}
    return Config().with_overrides(**(base | over))


def read_log(path):
    topics: Counter[str] = Counter()
    events, arm, ref = [], [], []
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages():
            topics[ch.topic] += 1
            d = json.loads(m.data)
            if ch.topic == "/events":
                events.append(d)
            elif ch.topic == "/arm/state":
                arm.append(d["p_board_tool_m"])
            elif ch.topic == "/reference":
                ref.append(d["p_board_m"])
    return topics, events, np.array(arm), np.array(ref)


def test_lockstep_run_to_the_end_of_the_task(skill_path, tmp_path):
    log = tmp_path / "run.mcap"
    result = Runner(config(skill_path, **{"run.log": str(log)}), serve_socket=False).run()
    assert result.state == State.IDLE and result.reason == "task done" and not result.failed
    assert result.missed == 0 and result.log_drops == 0
    topics, events, arm, ref = read_log(log)
    for t in ("/arm/state", "/arm/command", "/reference", "/emg/stiffness", "/loop/timing",
              "/emg/raw", "/events"):
        assert topics[t] > 0, t
    assert topics["/arm/state"] == result.ticks
    assert [(e["from_state"], e["to_state"]) for e in events] == [
        ("IDLE", "ARMED"), ("ARMED", "RUNNING"), ("RUNNING", "STOPPING"), ("STOPPING", "IDLE")]
    # tracking while RUNNING (after the stop the ramp hands the arm to gravity)
    stop_k = round((events[2]["stamp"]["sec"] * 1e9 + events[2]["stamp"]["nsec"]) / 1e6)
    err = np.linalg.norm(arm[:stop_k] - ref[:stop_k], axis=1)
    assert stop_k > 3000
    assert np.sqrt(np.mean(err**2)) < 1e-3 and err.max() < 2e-3


def test_a_fault_ends_the_run_non_zero_with_the_reason(skill_path, tmp_path, capsys, monkeypatch):
    # a workspace the task leaves: the supervisor trips, ramps, and the run ends in FAULT
    cfg = config(skill_path, **{"supervisor.max_consecutive_overruns": 10})
    from reflexd.daemon.loop import runner as run_module
    from reflexd.daemon.loop import setup as run_setup

    orig = run_setup.SupervisorConfig

    def tight(**kw):
        return orig(**kw, workspace_max_board_m=(0.21, 0.13, 0.02), workspace_margin_m=0.0)

    monkeypatch.setattr(run_setup, "SupervisorConfig", tight)
    # the planning would refuse this task up front: without that check the supervisor trips
    monkeypatch.setattr(run_module, "check_reference_inside", lambda *a: None)
    runner = Runner(cfg, serve_socket=False)
    result = runner.run()
    assert result.state == State.FAULT and result.failed
    assert "workspace" in result.reason


def test_cli_run_exits_zero_and_reports(skill_path, tmp_path, capsys):
    rc = main(["run", "--skill", str(skill_path), "--start", "4,6,0.5", "--goal", "18,4,0.5",
               "--unit", "cm", "--no-socket", "--duration-s", "0.5"])
    assert rc == 0
    # 500 ticks of motion, then the 200 ms stop ramp
    assert "run ended in IDLE: duration reached (700 ticks" in capsys.readouterr().out


def test_cli_run_refuses_a_bad_configuration(skill_path, capsys):
    assert main(["run", "--skill", str(skill_path), "--rate-hz", "-5", "--no-socket"]) == 2
    assert "run.rate_hz" in capsys.readouterr().err
    assert main(["run", "--no-socket"]) == 2
    assert "run.skill" in capsys.readouterr().err


def test_cli_run_refuses_a_task_that_leaves_the_workspace_before_anything_opens(skill_path, tmp_path,
                                                                                 capsys, monkeypatch):
    from reflexd.daemon.loop import runner as run_module

    def no_arm(*a, **k):
        raise AssertionError("an arm was built for a refused task")

    monkeypatch.setattr(run_module, "build_arm", no_arm)
    log = tmp_path / "logs" / "up.mcap"
    # a goal 50 cm above the board
    rc = main(["run", "--skill", str(skill_path), "--start", "4,6,0.5", "--goal", "18,4,50", "--unit", "cm",
               "--no-socket", "--log", str(log)])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("reflexd: error: the task's reference leaves the workspace at tick ")
    assert "z = " in err and "upper limit 150.0 mm" in err
    assert not log.exists() and not log.parent.exists()
    # the same refusal from a configured [task], through the Runner
    with pytest.raises(ValueError, match="leaves the workspace"):
        Runner(Config().with_overrides(**{"run.skill": str(skill_path), "task.start_cm": (4.0, 6.0, 0.5),
                                          "task.goal_cm": (18.0, 4.0, 50.0)}), serve_socket=False).run()


def test_cli_run_refuses_a_rate_out_of_range_at_once(skill_path, capsys):
    t0 = time.monotonic()
    assert main(["run", "--skill", str(skill_path), "--rate-hz", "1e9", "--no-socket"]) == 2
    assert time.monotonic() - t0 < 5.0
    assert "run.rate_hz: expected a number in [1, 10000], got 1000000000.0" in capsys.readouterr().err


def test_control_socket_during_a_realtime_run(skill_path, tmp_path):
    sock = tmp_path / "reflexd.sock"
    cfg = config(skill_path, **{"run.clock": "realtime", "run.socket": str(sock),
                                "run.duration_s": 20.0, "run.realtime_fifo_priority": None,
                                "run.lock_memory": False})
    runner = Runner(cfg)
    out = {}
    th = threading.Thread(target=lambda: out.setdefault("r", runner.run()))
    th.start()
    try:
        deadline = time.monotonic() + 10
        while not sock.exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        status = None
        while time.monotonic() < deadline:
            status = request(sock, "status")
            if status.get("state") == "RUNNING":
                break
            time.sleep(0.01)
        assert status is not None and status["state"] == "RUNNING"
        assert request(sock, "stop")["state"] == "STOPPING"
        # a second stop during the 0.2 s ramp is what is happening: answered, not refused
        again = request(sock, "stop")
        assert again == {"state": "STOPPING", "ending": True}
    finally:
        th.join(30)
    r = out["r"]
    assert r.state == State.IDLE and r.reason == "stop requested"
    assert not sock.exists()


def _fifo_permitted() -> bool:
    import os
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (OSError, AttributeError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


@pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO refused here (needs root or CAP_SYS_NICE)")
def test_in_a_fifo_run_the_control_socket_thread_runs_just_below_the_loop(skill_path, tmp_path):
    import os

    from reflexd.daemon.loop import gil_ceiling

    sock = tmp_path / "reflexd.sock"
    cfg = config(skill_path, **{"run.clock": "realtime", "run.socket": str(sock), "run.duration_s": 20.0,
                                "run.realtime_fifo_priority": 60, "run.lock_memory": False})
    runner = Runner(cfg)
    out = {}
    th = threading.Thread(target=lambda: out.setdefault("r", runner.run()))
    th.start()
    try:
        deadline = time.monotonic() + 10
        status = None
        while time.monotonic() < deadline:
            if sock.exists():
                status = request(sock, "status")
                if status.get("state") == "RUNNING":
                    break
            time.sleep(0.01)
        assert status is not None and status["state"] == "RUNNING"
        server = [t for t in threading.enumerate() if t.name == "reflexd-control-socket"]
        assert len(server) == 1
        reset = getattr(os, "SCHED_RESET_ON_FORK", 0)
        assert os.sched_getscheduler(server[0].native_id) & ~reset == os.SCHED_FIFO
        assert os.sched_getparam(server[0].native_id).sched_priority == 60 - gil_ceiling.BELOW_LOOP
        request(sock, "stop")
    finally:
        th.join(30)
    assert out["r"].reason == "stop requested" and gil_ceiling.ceiling() is None


def test_sigterm_ends_the_run_cleanly_and_finishes_the_log(skill_path, tmp_path):
    import signal
    import subprocess
    import sys

    log = tmp_path / "term.mcap"
    cmd = [sys.executable, "-m", "reflexd.daemon.cli.commands", "run", "--skill", str(skill_path),
           "--start", "4,6,0.5", "--goal", "18,4,0.5", "--unit", "cm", "--clock", "realtime",
           "--duration-s", "60", "--log", str(log), "--no-socket"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not (log.exists() and log.stat().st_size > 50_000) and time.monotonic() < deadline:
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "signal SIGTERM" in out
    with open(log, "rb") as f:
        summary = make_reader(f).get_summary()  # footer and summary written: a finished file
    assert summary is not None and summary.statistics.message_count > 0
    _, events, _, _ = read_log(log)
    assert events[-1]["to_state"] == "IDLE" and "SIGTERM" in events[-2]["reason"]


def test_a_serving_daemon_takes_the_next_task_over_the_socket(skill_path, tmp_path):
    sock = tmp_path / "serve.sock"
    cfg = Config().with_overrides(**{
        "run.skill": str(skill_path), "task.start_cm": (4.0, 6.0, 0.5), "task.goal_cm": (18.0, 4.0, 0.5),
        "run.clock": "realtime", "run.socket": str(sock), "run.realtime_fifo_priority": None,
        "run.lock_memory": False})
    runner = Runner(cfg, serve=True)
    out = {}
    th = threading.Thread(target=lambda: out.setdefault("r", runner.run()), daemon=True)
    th.start()

    last = {}

    def wait_state(want, limit_s=40.0):
        deadline = time.monotonic() + limit_s
        while time.monotonic() < deadline:
            if sock.exists():
                try:
                    last.update(request(sock, "status"))
                    if last.get("state") == want:
                        return True
                except Exception:  # not listening yet
                    pass
            time.sleep(0.02)
        return False

    try:
        assert wait_state("IDLE"), last  # a serving daemon starts IDLE: the first task is asked for
        queued = request(sock, "task", {"start": [0.04, 0.06, 0.005], "goal": [0.18, 0.04, 0.005]})
        assert queued["queued"] is True
        assert wait_state("RUNNING"), last
        assert wait_state("IDLE"), last  # the first task is done, the daemon stays up
        from reflexd.daemon.control.protocol import RequestFailed

        # the stop ramp ended in the gravity hold: the tool stays at the goal
        # (it would sag by centimetres in the 0.2 s ramp to zero torque)
        tick = last["tick"]
        while request(sock, "status")["tick"] < tick + 500:
            time.sleep(0.02)
        assert request(sock, "status")["tracking_error_mm"] < 3.0
        # the armband's link is part of the status
        emg = request(sock, "status")["emg"]
        assert emg["connected"] is True and emg["received_samples"] > 100 and emg["lost_samples"] >= 0
        # between tasks: a skill loads, a bad one or a bad task is refused and changes nothing
        assert request(sock, "load", {"path": str(skill_path)})["skill_sha256"]
        with pytest.raises(RequestFailed):
            request(sock, "load", {"path": str(tmp_path / "missing.json")})
        # the armband drives the stiffness: a skill without an EMG calibration is refused
        no_emg = json.loads(skill_path.read_text())
        no_emg["emg"] = {}
        (tmp_path / "no_emg.json").write_text(json.dumps(no_emg))
        with pytest.raises(RequestFailed, match="emg.calibration"):
            request(sock, "load", {"path": str(tmp_path / "no_emg.json")})
        with pytest.raises(RequestFailed, match="strategy"):
            request(sock, "task", {"start": [0.05, 0.05, 0.006], "goal": [0.15, 0.08, 0.006],
                                   "obstacle": [0.10, 0.06, 0.04], "strategy": "sideways"})
        assert request(sock, "status")["state"] == "IDLE"
        # a goal 50 cm above the board: refused with the first point out, before it is queued;
        # the daemon stays IDLE and keeps ticking
        with pytest.raises(RequestFailed,
                           match=r"leaves the workspace at tick \d+ .*z = .*upper limit 150.0 mm"):
            request(sock, "task", {"start": [0.05, 0.05, 0.006], "goal": [0.15, 0.08, 0.5]})
        tick = request(sock, "status")["tick"]
        while request(sock, "status")["tick"] < tick + 100:
            time.sleep(0.02)
        assert request(sock, "status")["state"] == "IDLE"
        request(sock, "stop")
    finally:
        if th.is_alive() and out.get("r") is None:  # a failed step above: stop the daemon anyway
            runner._stop_flag = True
        th.join(30)
    assert out["r"].state == State.IDLE and not out["r"].failed
