"""The control socket of a serving daemon: requests that must never hang or kill the
loop (a FIFO, a skill nested 100000 deep, a task that plans too long), an estop
that gets through 40 idle clients, and the audit in ``/events``.

Each test runs a realtime serving daemon on the simulated arm, without EMG, whose
first task ends at once (duration 0.1 s), so it is IDLE and takes requests.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from reflexd.daemon.config.root import Config
from reflexd.daemon.control.client import request
from reflexd.daemon.control.protocol import RequestFailed
from reflexd.daemon.loop import planner as planner_module
from reflexd.daemon.loop import runner as runner_module
from reflexd.daemon.loop.runner import Runner
from reflexd.daemon.safety.types import State
from reflexd.skills.skillfile import save_skill, skill_hash


@pytest.fixture(scope="module")
def skill_path(tmp_path_factory: pytest.TempPathFactory, learned_skill: Any) -> Path:
    p = tmp_path_factory.mktemp("ctl") / "skill.json"
    save_skill(learned_skill, p)
    return p


def _config(skill_path: Path, tmp_path: Path, **over: Any) -> Config:
    return Config().with_overrides(**({
        "run.skill": str(skill_path), "task.start_cm": (4.0, 6.0, 0.5), "task.goal_cm": (18.0, 4.0, 0.5),
        "run.emg": "none", "run.clock": "realtime", "run.duration_s": 0.1,
        "run.socket": str(tmp_path / "ctl.sock"), "run.state_dir": str(tmp_path / "state"),
        "run.realtime_fifo_priority": None, "run.lock_memory": False} | over))


def _status(sock: Path) -> dict[str, Any]:
    return request(sock, "status")


def _wait_state(sock: Path, want: str, limit_s: float = 30.0) -> dict[str, Any]:
    deadline = time.monotonic() + limit_s
    last: dict[str, Any] = {}
    while time.monotonic() < deadline:
        try:
            last = _status(sock)
            if last.get("state") == want and "tick" in last:  # from the loop, not the initial one
                return last
        except Exception:  # not listening yet  # noqa: BLE001
            pass
        time.sleep(0.02)
    raise AssertionError(f"never {want}: {last}")


def _assert_ticking(sock: Path, ticks: int = 200) -> None:
    """The loop runs: the status's tick count grows by ``ticks``."""
    start = _status(sock)["tick"]
    deadline = time.monotonic() + 20.0
    while _status(sock)["tick"] < start + ticks:
        assert time.monotonic() < deadline, "the control loop stopped ticking"
        time.sleep(0.02)


@contextmanager
def serving(cfg: Config) -> Iterator[tuple[Runner, Path, dict[str, Any]]]:
    runner = Runner(cfg, serve=True)
    sock = Path(cfg.run.socket)
    out: dict[str, Any] = {}
    th = threading.Thread(target=lambda: out.setdefault("r", runner.run()))
    th.start()
    try:
        _wait_state(sock, "IDLE")
        yield runner, sock, out
    finally:
        try:
            request(sock, "stop")
        except Exception:  # noqa: BLE001 - the loop is told directly then
            runner._stop_flag = True
        th.join(30)
        assert not th.is_alive(), "the serving daemon did not end"


def test_a_fifo_is_refused_as_not_a_regular_file_and_the_loop_keeps_ticking(skill_path: Path,
                                                                             tmp_path: Path) -> None:
    fifo = tmp_path / "skill.fifo"
    os.mkfifo(fifo)
    try:
        with serving(_config(skill_path, tmp_path)) as (_, sock, out):
            with pytest.raises(RequestFailed, match="not a regular file") as e:
                request(sock, "load", {"path": str(fifo)})
            assert e.value.code == "refused"
            _assert_ticking(sock)
            assert request(sock, "estop")["state"] == "ESTOP"
            _wait_state(sock, "ESTOP")
    finally:
        try:  # a loop blocked in open() on the FIFO is let go, so the daemon can end
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        except OSError:
            pass
    assert out["r"].state == State.ESTOP


def test_a_skill_nested_100000_deep_is_refused_naming_the_depth(skill_path: Path, tmp_path: Path) -> None:
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with serving(_config(skill_path, tmp_path)) as (_, sock, out):
        with pytest.raises(RequestFailed, match="nested 100000 deep, more than the 64 levels"):
            request(sock, "load", {"path": str(deep)})
        _assert_ticking(sock)
        # a good skill still loads after it
        assert request(sock, "load", {"path": str(skill_path)})["skill"] == str(skill_path)
    assert out["r"].state == State.IDLE


def test_a_task_that_plans_too_long_is_refused_and_its_late_plan_discarded(
        skill_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(planner_module, "PLAN_TIME_LIMIT_S", 0.5)
    task = {"start": [0.05, 0.05, 0.006], "goal": [0.15, 0.08, 0.006]}
    with serving(_config(skill_path, tmp_path)) as (_, sock, _out):
        release, entered = threading.Event(), threading.Event()
        generalize = runner_module.generalize

        def stuck(*a: Any, **k: Any) -> Any:
            entered.set()
            release.wait(30)
            return generalize(*a, **k)

        monkeypatch.setattr(runner_module, "generalize", stuck)
        try:
            with pytest.raises(RequestFailed, match="planning took longer than 0.5 s"):
                request(sock, "task", task)
            assert entered.is_set()
            with pytest.raises(RequestFailed, match="another load or task is being planned"):
                request(sock, "task", task)
            _assert_ticking(sock)
            assert _status(sock)["state"] == "IDLE"  # the late plan is not waiting to start
        finally:
            release.set()
        monkeypatch.setattr(runner_module, "generalize", generalize)
        deadline = time.monotonic() + 10
        while True:  # the stuck job ends and its plan is discarded; then a task is taken again
            try:
                assert request(sock, "task", task)["queued"] is True
                break
            except RequestFailed as e:
                assert "another load or task" in e.message and time.monotonic() < deadline


def test_an_estop_gets_through_forty_idle_clients(skill_path: Path, tmp_path: Path) -> None:
    with serving(_config(skill_path, tmp_path)) as (_, sock, out):
        idle = []
        for _ in range(40):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(str(sock))
            idle.append(s)
        try:
            assert request(sock, "estop")["state"] == "ESTOP"
            _wait_state(sock, "ESTOP")  # the snapshot follows within a tick
        finally:
            for s in idle:
                s.close()
    assert out["r"].state == State.ESTOP


def _events(log: Path) -> list[dict[str, Any]]:
    with open(log, "rb") as f:
        return [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/events"]


def test_requests_are_audited_in_the_events_with_who_sent_them(skill_path: Path, tmp_path: Path,
                                                               learned_skill: Any) -> None:
    log = tmp_path / "audit.mcap"
    with serving(_config(skill_path, tmp_path, **{"run.log": str(log)})) as (_, sock, _out):
        request(sock, "load", {"path": str(skill_path)})
        with pytest.raises(RequestFailed):
            request(sock, "reset")  # IDLE: nothing to reset
        request(sock, "estop")
        _wait_state(sock, "ESTOP")
    events = _events(log)
    me = {"uid": str(os.geteuid()), "pid": str(os.getpid()), "gid": str(os.getegid())}
    audit = [e for e in events if e["reason"].startswith("control ")]
    got = [(e["reason"], e["detail"]["command"]) for e in audit]
    assert got[:3] == [("control load accepted", "load"), ("control reset refused", "reset"),
                       ("control estop accepted", "estop")]
    assert all(e["detail"][k] == v for e in audit for k, v in me.items())
    assert audit[0]["detail"]["path"] == str(skill_path) and audit[0]["kind"] == "info"
    assert audit[1]["kind"] == "warning" and audit[1]["detail"]["outcome"] == "refused"
    loaded = [e for e in events if e["reason"] == "skill loaded"]
    assert len(loaded) == 1 and loaded[0]["detail"]["skill_sha256"] == skill_hash(learned_skill)
    assert loaded[0]["detail"]["path"] == str(skill_path) and loaded[0]["detail"]["uid"] == me["uid"]
    # the loaded file itself is in the log, under the name its hash gives
    sha = skill_hash(learned_skill)
    assert loaded[0]["detail"]["attachment"] == f"skills/{sha}.json"
    assert loaded[0]["detail"]["attached"] == "true"
    with open(log, "rb") as f:
        attached = {a.name: a.data for a in make_reader(f).iter_attachments()}
    assert attached[f"skills/{sha}.json"] == skill_path.read_bytes()
