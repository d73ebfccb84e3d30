"""An obstacle announced during a task, end to end on the simulated arm (lockstep clock,
1 kHz, the obstacle's cube on the simulated board from the start): at 30 % of the
paper's path and at 60 % of a longer one it is cleared by at least 5 mm, on the
reference and on the arm's tip path from the log, and the reference stays
continuous across the swap tick; an obstacle announced too late stops the task on
the stop ramp (the serving daemon holding the arm) and stays stopped until reset;
one beside the path changes nothing; a served task reacts too; bad requests are
refused and the daemon runs on; ``replay`` reproduces every one of these runs bit
for bit."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from reflexd.daemon.cli.commands import main
from reflexd.daemon.config.root import Config
from reflexd.daemon.control.client import request
from reflexd.daemon.control.protocol import DaemonNotRunning, RequestFailed, validate_args
from reflexd.daemon.loop.react import (
    OBSTACLE_ANNOUNCED,
    OBSTACLE_OUT_OF_REACH,
    OBSTACLE_REACTION,
    OBSTACLE_STOP,
    OBSTACLE_STOP_PREFIX,
    ScriptedObstacle,
)
from reflexd.daemon.loop.replay import replay_run
from reflexd.daemon.loop.runner import TASK_DONE, Runner, ScriptedRequest, ScriptedTask, TaskScript
from reflexd.daemon.safety.types import State
from reflexd.skills.generalize import box_clearance, generalize, obstacle_box
from reflexd.skills.skillfile import save_skill

PAPER_CM = ((4.0, 6.0, 0.5), (18.0, 4.0, 0.5))
LONG_CM = ((2.0, 3.0, 0.5), (19.0, 10.0, 0.5))
MARGIN = 100  # REPLAN_MARGIN_S at 1 kHz
DT = 1e-3


@pytest.fixture(scope="module")
def skill_path(tmp_path_factory: pytest.TempPathFactory, learned_skill: Any) -> Path:
    return save_skill(learned_skill, tmp_path_factory.mktemp("obstacle") / "skill.json")


def along(task_cm, u: float, height_m: float) -> tuple[float, float, float]:
    """An obstacle at fraction u of the straight start -> goal line."""
    s, g = np.array(task_cm[0]) / 100, np.array(task_cm[1]) / 100
    p = s + u * (g - s)
    return float(p[0]), float(p[1]), height_m


def metres(task_cm) -> tuple[tuple[float, ...], tuple[float, ...]]:
    return tuple(v / 100 for v in task_cm[0]), tuple(v / 100 for v in task_cm[1])


def tick_at(skill: Any, task_cm, frac: float) -> int:
    """The tick where the task's ordinary reference passes ``frac`` of its path."""
    s, g = np.array(task_cm[0]) / 100, np.array(task_cm[1]) / 100
    ref = generalize(skill, s, g, dt_s=DT)
    return int(np.argmax((ref.x - s) @ (g - s) / float(np.sum((g - s) ** 2)) >= frac))


def config(skill_path: Path, tmp: Path, task_cm, cube, **extra: Any) -> Config:
    return Config().with_overrides(**{
        "run.skill": str(skill_path), "run.emg": "none", "run.clock": "lockstep", "run.rate_hz": 1000.0,
        "run.log": str(tmp / "run.mcap"), "run.state_dir": str(tmp / "state"),
        "task.start_cm": task_cm[0], "task.goal_cm": task_cm[1],
        "sim.obstacles_m": [list(cube)], **extra})


def read_log(path: Path) -> dict[str, Any]:
    """The log's /events, and per tick the tool's position, the reference's position
    and velocity and the torque written."""
    events, tool, ref, vel, tau = [], [], [], [], []
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=True):
            d = json.loads(m.data)
            if ch.topic == "/events":
                events.append(d)
            elif ch.topic == "/arm/state":
                tool.append(d["p_board_tool_m"])
            elif ch.topic == "/reference":
                ref.append(d["p_board_m"])
                vel.append(d["v_board_m_s"])
            elif ch.topic == "/arm/command":
                tau.append(d["tau_nm"])
    return {"events": events, "tool": np.array(tool), "ref": np.array(ref), "vel": np.array(vel),
            "tau": np.array(tau)}


def event(log: dict[str, Any], reason: str) -> dict[str, Any]:
    found = [e for e in log["events"] if e["reason"] == reason]
    assert len(found) == 1, [e["reason"] for e in log["events"]]
    return found[0]


def check_cleared(skill: Any, log: dict[str, Any], obstacle, k_swap: int, task_m, ref_from: int = 0
                  ) -> dict[str, float]:
    """At least 5 mm from the box on the reference and the tip path, the reference the
    ordinary one before k_swap, continuous across it and reacting after it
    (``ref_from``: the log row of the task's first tick; ``task_m``: its start and goal)."""
    lo, hi = obstacle_box(skill, obstacle)
    ref, vel, tool = log["ref"][ref_from:], log["vel"][ref_from:], log["tool"][ref_from:]
    clear_ref = float(box_clearance(ref, lo, hi).min())
    clear_tip = float(box_clearance(tool, lo, hi).min())
    assert clear_ref >= 5e-3 and clear_tip >= 5e-3, (clear_ref, clear_tip)
    # no position jump larger than the tick's velocity times the period (the larger of
    # the velocities at its two ends: the reference accelerates over the tick)
    steps = np.linalg.norm(np.diff(ref, axis=0), axis=1)
    speed = np.maximum(np.linalg.norm(vel[:-1], axis=1), np.linalg.norm(vel[1:], axis=1))
    assert np.all(steps <= speed * DT * 1.001 + 1e-12)
    ordinary = generalize(skill, np.array(task_m[0]), np.array(task_m[1]), dt_s=DT)
    assert box_clearance(ordinary.x, lo, hi).min() == 0.0  # in the way of the ordinary path
    j = k_swap
    assert np.abs(ref[:j] - ordinary.x[:j]).max() < 1e-12
    assert np.abs(vel[j] - ordinary.xd[j]).max() < 1e-9  # the velocity is continuous across k_s
    assert np.abs(ref[j + 200] - ordinary.x[j + 200]).max() > 5e-3  # and then it reacts
    return {"reference": clear_ref, "tip": clear_tip}


def check_replay(path: Path) -> None:
    r = replay_run(path)
    assert r.identical(r.default_tolerance_nm), (r.max_diff_nm, r.notes, r.end)
    assert any("obstacles announced" in n for n in r.notes)


def test_an_obstacle_at_30_percent_of_the_path_is_cleared_and_replays(skill_path, learned_skill, tmp_path):
    obstacle = along(PAPER_CM, 0.65, 0.04)
    n = tick_at(learned_skill, PAPER_CM, 0.3)
    script = TaskScript([ScriptedObstacle(n, obstacle, 0.9, n + MARGIN)])
    result = Runner(config(skill_path, tmp_path, PAPER_CM, obstacle), serve_socket=False, script=script).run()
    assert result.state == State.IDLE and result.reason == TASK_DONE
    log = read_log(tmp_path / "run.mcap")
    ann = event(log, OBSTACLE_ANNOUNCED)["detail"]
    assert json.loads(ann["obstacle_m"]) == list(obstacle)  # bit for bit
    assert (int(ann["k_request"]), int(ann["k_swap"])) == (n, n + MARGIN)
    assert int(event(log, OBSTACLE_REACTION)["detail"]["k_swap"]) == n + MARGIN
    check_cleared(learned_skill, log, obstacle, n + MARGIN, metres(PAPER_CM))
    check_replay(tmp_path / "run.mcap")


class _Paused(Runner):
    """A Runner whose loop waits in the housekeeping after ``pause_at`` ticks of its
    task until the test has sent a request (lockstep: the request's tick is exact)."""

    def __init__(self, *a: Any, pause_at: tuple[int, ...] = (), **k: Any) -> None:
        super().__init__(*a, **k)
        self.pause_at, self.paused, self.resume = set(pause_at), threading.Event(), threading.Event()

    def _housekeeping(self, r: Any, rec: Any) -> None:
        if r.supervisor.state == State.RUNNING and r.ticks - r.ticks_at_start in self.pause_at:
            self.paused.set()
            assert self.resume.wait(30)
            self.resume.clear()
        super()._housekeeping(r, rec)


def announce(runner: _Paused, sock: Path, args: dict[str, Any], wait: bool = True) -> Any:
    """Wait for the pause, send ``obstacle``, let the loop go on, return the reply
    (or the RequestFailed); without ``wait``, the sending thread and its result."""
    assert runner.paused.wait(60), "the loop never paused"
    runner.paused.clear()
    out: dict[str, Any] = {}

    def send() -> None:
        try:
            out["reply"] = request(sock, "obstacle", args)
        except RequestFailed as e:
            out["reply"] = e

    th = threading.Thread(target=send)
    th.start()
    deadline = time.monotonic() + 10
    while not runner._react.busy and th.is_alive():  # the handler has queued it
        assert time.monotonic() < deadline
        time.sleep(0.002)
    runner.resume.set()
    if not wait:
        return th, out
    th.join(20)
    return out["reply"]


def run_in_thread(runner: Runner) -> tuple[threading.Thread, dict[str, Any]]:
    out: dict[str, Any] = {}
    th = threading.Thread(target=lambda: out.setdefault("r", runner.run()))
    th.start()
    return th, out


def test_an_obstacle_at_60_percent_over_the_socket_is_cleared(skill_path, learned_skill, tmp_path):
    obstacle = along(LONG_CM, 0.85, 0.04)
    n = tick_at(learned_skill, LONG_CM, 0.6)
    sock = tmp_path / "run.sock"
    runner = _Paused(config(skill_path, tmp_path, LONG_CM, obstacle, **{"run.socket": str(sock)}),
                     pause_at=(n, n + MARGIN // 2, n + MARGIN + 50))
    th, out = run_in_thread(runner)
    try:
        sender, got = announce(runner, sock, {"obstacle": [v * 100 for v in obstacle], "unit": "cm",
                                              "strategy": "right"}, wait=False)
        statuses = []
        for _ in range(2):  # halfway to k_s, and after it (the snapshot of 20 ticks before)
            assert runner.paused.wait(60)
            runner.paused.clear()
            statuses.append(request(sock, "status"))
            runner.resume.set()
        sender.join(20)
        reply = got["reply"]
    finally:
        runner.resume.set()
        th.join(60)
    pending, swapped = statuses
    assert pending["replan_pending"] is True and pending["obstacle_m"] is None
    assert swapped["replan_pending"] is False
    assert np.allclose(swapped["obstacle_m"], obstacle, rtol=0, atol=1e-15)
    assert reply["outcome"] == "react" and reply["k_swap"] == n + MARGIN, reply
    assert reply["clearance_mm"] >= 5.0
    assert out["r"].state == State.IDLE and out["r"].reason == TASK_DONE
    log = read_log(tmp_path / "run.mcap")
    assert event(log, "control obstacle accepted")["detail"]["command"] == "obstacle"
    check_cleared(learned_skill, log, obstacle, n + MARGIN, metres(LONG_CM))
    check_replay(tmp_path / "run.mcap")


def test_an_obstacle_too_late_stops_a_served_task_until_reset(skill_path, learned_skill, tmp_path):
    """Served: the task over the socket; an obstacle off the board is refused and the
    task goes on; one right in front of the tool stops it on the ramp, the arm held;
    ``task`` is refused until ``reset``; the log replays."""
    start = PAPER_CM[0]
    obstacle = along(PAPER_CM, 0.42, 0.04)
    n = tick_at(learned_skill, PAPER_CM, 0.3)
    sock = tmp_path / "run.sock"
    cfg = config(skill_path, tmp_path, PAPER_CM, obstacle, **{"run.socket": str(sock)})
    runner = _Paused(cfg, serve=True, pause_at=(n - 100, n))
    th, out = run_in_thread(runner)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if request(sock, "status")["state"] == "IDLE":
                    break
            except DaemonNotRunning:
                assert time.monotonic() < deadline
                time.sleep(0.02)
        request(sock, "task", {"start": list(start), "goal": list(PAPER_CM[1]), "unit": "cm"})
        off = announce(runner, sock, {"obstacle": [0.30, 0.05, 0.04]})
        assert isinstance(off, RequestFailed) and off.code == "bad_args" and "off the" in off.message
        reply = announce(runner, sock, {"obstacle": list(obstacle)})
        assert reply["outcome"] == "stopped" and reply["kind"] == "too_late", reply
        st = request(sock, "status")
        while st["state"] != "IDLE":
            st = request(sock, "status")
        assert st["obstacle_stop"].startswith(OBSTACLE_STOP_PREFIX) and not st["replan_pending"]
        with pytest.raises(RequestFailed, match="stopped for an obstacle"):
            request(sock, "task", {"start": list(start), "goal": list(PAPER_CM[1]), "unit": "cm"})
        assert request(sock, "reset")["cleared"] == "the stop for an obstacle"
        time.sleep(0.3)  # the hold after the stop, logged
        assert request(sock, "status")["obstacle_stop"] == ""
        request(sock, "stop")
    finally:
        runner.resume.set()
        th.join(60)
    assert out["r"].state == State.IDLE
    log = read_log(tmp_path / "run.mcap")
    stop = [e for e in log["events"] if e["kind"] == "transition" and e["to_state"] == "STOPPING"]
    assert stop[0]["reason"].startswith(OBSTACLE_STOP_PREFIX + "too late")
    assert event(log, OBSTACLE_STOP)["detail"]["kind"] == "too_late"
    ended = event(log, "task ended")["detail"]
    assert ended["why"].startswith(OBSTACLE_STOP_PREFIX)
    # held, not dropped: after the ramp the serving daemon commands the gravity hold and
    # the tool stays where it stopped
    tail = slice(-200, None)
    assert np.all(np.abs(log["tau"][tail]).sum(axis=1) > 1e-3)
    assert np.ptp(log["tool"][tail][:, 2]) < 1e-3
    r = replay_run(tmp_path / "run.mcap")
    assert r.identical(r.default_tolerance_nm), (r.max_diff_nm, r.notes, r.end)


def test_an_obstacle_beside_the_path_changes_nothing(skill_path, learned_skill, tmp_path):
    obstacle = (0.10, 0.11, 0.04)
    n = tick_at(learned_skill, PAPER_CM, 0.3)
    script = TaskScript([ScriptedObstacle(n, obstacle, 0.9, n + MARGIN)])
    result = Runner(config(skill_path, tmp_path, PAPER_CM, obstacle), serve_socket=False, script=script).run()
    assert result.reason == TASK_DONE
    log = read_log(tmp_path / "run.mcap")
    assert "no change" in event(log, OBSTACLE_OUT_OF_REACH)["detail"]["why"]
    assert not [e for e in log["events"] if e["reason"] in (OBSTACLE_REACTION, OBSTACLE_STOP)]
    s, g = np.array(PAPER_CM[0]) / 100, np.array(PAPER_CM[1]) / 100
    ordinary = generalize(learned_skill, s, g, dt_s=DT).x
    m = min(len(ordinary), len(log["ref"]))
    assert np.abs(log["ref"][:m] - ordinary[:m]).max() < 1e-12


def test_a_served_task_reacts_and_its_log_replays(skill_path, learned_skill, tmp_path):
    """A served task (from a task script) with an obstacle at 30 % of its path."""
    obstacle = along(PAPER_CM, 0.65, 0.04)
    n = tick_at(learned_skill, PAPER_CM, 0.3)
    start, goal = (tuple(v / 100 for v in p) for p in PAPER_CM)
    t0 = 20
    script = TaskScript([ScriptedTask(t0, learned_skill, start, goal, None, None),
                         ScriptedObstacle(t0 + n, obstacle, 0.9, n + MARGIN),
                         ScriptedRequest(t0 + 3200, "stop")])
    result = Runner(config(skill_path, tmp_path, PAPER_CM, obstacle), serve_socket=False, serve=True,
                    script=script).run()
    assert result.state == State.IDLE
    log = read_log(tmp_path / "run.mcap")
    assert int(event(log, OBSTACLE_REACTION)["detail"]["k_swap"]) == n + MARGIN
    assert event(log, "task ended")["detail"]["why"] == TASK_DONE
    check_cleared(learned_skill, log, obstacle, n + MARGIN, (start, goal), ref_from=t0)
    r = replay_run(tmp_path / "run.mcap")
    assert r.identical(r.default_tolerance_nm), (r.max_diff_nm, r.notes, r.end)


def test_bad_obstacle_requests_are_refused_and_the_daemon_runs_on(skill_path, tmp_path, capsys):
    for args, message in (({"obstacle": [0.1, 0.05]}, "got 2 elements"),
                          ({"obstacle": [0.1, float("nan"), 0.04]}, "args.obstacle[1]: expected a finite"),
                          ({"obstacle": [0.1, 0.05, 0.0]}, "the height must be > 0"),
                          ({"obstacle": "10,5,4"}, "an array of 3 numbers"),
                          ({}, "args.obstacle: missing"),
                          ({"obstacle": [0.1, 0.05, 0.04], "goal": [1, 2, 3]}, "unknown key for obstacle"),
                          ({"obstacle": [0.1, 0.05, 0.04], "unit": "mm"}, "args.unit")):
        with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
            validate_args("obstacle", args)
    cm = validate_args("obstacle", {"obstacle": [10, 5, 4], "unit": "cm"})
    assert cm["obstacle_m"] == (0.1, 0.05, 0.04) and cm["strategy"] is None
    sock = tmp_path / "serve.sock"
    runner = Runner(config(skill_path, tmp_path, PAPER_CM, (0.1, 0.05, 0.04), **{"run.socket": str(sock)}),
                    serve=True)
    th, out = run_in_thread(runner)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                request(sock, "status")
                break
            except DaemonNotRunning:
                assert time.monotonic() < deadline
                time.sleep(0.02)
        for args, code, message in (({"obstacle": [0.1, 0.05, 0.04]}, "refused", "needs a running task"),
                                    ({"obstacle": [0.1, float("nan"), 0.04]}, "bad_args", "finite"),
                                    ({"obstacle": [1, 2]}, "bad_args", "got 2 elements")):
            with pytest.raises(RequestFailed) as e:
                request(sock, "obstacle", args)
            assert e.value.code == code and message in e.value.message
        assert main(["obstacle", "10,5,4", "--unit", "cm", "--socket", str(sock)]) == 2
        assert "needs a running task" in capsys.readouterr().err
        assert main(["obstacle", "10,5", "--socket", str(sock)]) == 2
        assert "expected 3 finite numbers" in capsys.readouterr().err
        st = request(sock, "status")
        assert st["state"] == "IDLE" and st["replan_pending"] is False and st["obstacle_m"] is None
        request(sock, "stop")
    finally:
        th.join(60)
    assert out["r"].state == State.IDLE


def test_a_plan_not_ready_by_the_swap_stops_a_clocked_loop_and_replays(skill_path, learned_skill, tmp_path,
                                                                       monkeypatch):
    """A loop paced by a clock does not wait for the worker: here its re-plan does not
    finish before the run has ended, and the task stops at k_s; the replay (lockstep,
    which would wait) repeats the stop from the log."""
    from reflexd.daemon.loop import react

    release = threading.Event()

    def slow(*a: Any, **k: Any) -> Any:
        release.wait(60)
        return real(*a, **k)

    real = react.replan
    monkeypatch.setattr(react, "replan", slow)
    bind = react.ObstacleReactor.bind
    monkeypatch.setattr(react.ObstacleReactor, "bind",
                        lambda self, *a, realtime, **k: bind(self, *a, realtime=True, **k))
    obstacle = along(PAPER_CM, 0.65, 0.04)
    n = tick_at(learned_skill, PAPER_CM, 0.3)
    script = TaskScript([ScriptedObstacle(n, obstacle, 0.9, n + MARGIN)])
    try:
        result = Runner(config(skill_path, tmp_path, PAPER_CM, obstacle), serve_socket=False,
                        script=script).run()
    finally:
        release.set()
    assert result.reason.startswith(OBSTACLE_STOP_PREFIX + "late: the re-plan was not ready by tick")
    log = read_log(tmp_path / "run.mcap")
    stop = event(log, OBSTACLE_STOP)["detail"]
    assert (stop["kind"], int(stop["k_stop"])) == ("late", n + MARGIN)
    monkeypatch.undo()
    r = replay_run(tmp_path / "run.mcap")
    assert r.identical(r.default_tolerance_nm), (r.max_diff_nm, r.notes, r.end)
    assert r.end.startswith("IDLE: " + OBSTACLE_STOP_PREFIX + "late")


def test_a_reaction_the_arm_cannot_follow_within_its_torque_stops_safely(skill_path, learned_skill,
                                                                          tmp_path, monkeypatch):
    """Announced late, the reaction is compressed in time: its inverse dynamics need
    more than 80 % of joint 2's torque, so the task stops on the ramp with the reason.
    With the check relaxed the same run saturates the clamp: the check is what keeps it."""
    import reflexd.daemon.loop.react as react

    cube = (0.13, 0.046, 0.04)
    n = tick_at(learned_skill, PAPER_CM, 0.33)
    script = [ScriptedObstacle(n, cube, 0.9, None, on_reference=True)]
    result = Runner(config(skill_path, tmp_path, PAPER_CM, cube, **{"task.strategy": "left-forward"}),
                    serve_socket=False, script=TaskScript(script)).run()
    assert result.state == State.IDLE
    assert result.reason.startswith(OBSTACLE_STOP_PREFIX + "limits: the re-planned reference needs joint 2")
    assert "too late to react within the arm's torque" in result.reason
    log = read_log(tmp_path / "run.mcap")
    stop = event(log, OBSTACLE_STOP)["detail"]
    assert stop["kind"] == "limits" and int(stop["k_swap"]) == n + MARGIN
    stopped_peak = float(np.abs(log["tau"][:, 1]).max())
    assert stopped_peak < 0.7 * 0.35  # the arm never neared joint 2's limit
    check_replay(tmp_path / "run.mcap")

    monkeypatch.setattr(react, "REPLAN_TORQUE_FRACTION", 10.0)
    relaxed = tmp_path / "relaxed"
    relaxed.mkdir()
    result = Runner(config(skill_path, relaxed, PAPER_CM, cube, **{"task.strategy": "left-forward"}),
                    serve_socket=False, script=TaskScript(script)).run()
    assert result.reason == TASK_DONE
    peak = float(np.abs(read_log(relaxed / "run.mcap")["tau"][:, 1]).max())
    assert peak > 0.8 * 0.35  # what the check predicted: the run needs more than 80 % of the limit
