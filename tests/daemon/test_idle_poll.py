"""run.idle_poll: the CPUs the loop runs on are kept out of their idle state, and let go.

Both ways are exercised: the SCHED_IDLE pollers (no cpuidle driver, as on this
kind of virtual machine), and the PM QoS latency request (a cpuidle driver),
whose device is replaced by a file so the request's bytes can be read back.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from reflexd.daemon.config.root import Config
from reflexd.daemon.loop import idle_poll
from reflexd.daemon.loop.realtime import RealtimePolicy, StepStatus, apply_realtime, undo_realtime
from reflexd.daemon.loop.runner import Runner
from reflexd.skills.skillfile import save_skill

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux scheduling API")

SCHED_IDLE = 5
needs_pollers = pytest.mark.skipif(
    idle_poll.pollers() is None, reason="reflexd.daemon.loop._idlepoll is not built (the build is optional)")


def _threads() -> dict[int, tuple[int, str]]:
    """``tid -> (scheduling policy, allowed CPU list)`` of this process's threads."""
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            stat = Path(f"/proc/self/task/{tid}/stat").read_text()
            status = Path(f"/proc/self/task/{tid}/status").read_text()
        except OSError:  # the thread ended meanwhile
            continue
        policy = int(stat.rsplit(")", 1)[1].split()[38])
        cpus = status.split("Cpus_allowed_list:")[1].split()[0]
        out[int(tid)] = (policy, cpus)
    return out


def _idle_threads() -> list[str]:
    return sorted(cpus for policy, cpus in _threads().values() if policy == SCHED_IDLE)


def _only_idle_poll(**over: object) -> RealtimePolicy:
    return RealtimePolicy(**({"fifo_priority": None, "lock_memory": False, "cpu": None, "freeze_gc": False,
                              "timer_slack_ns": None, "idle_poll": True} | over))


@pytest.fixture
def no_cpuidle_driver(tmp_path, monkeypatch):
    path = tmp_path / "current_driver"
    path.write_text("none\n")
    monkeypatch.setattr(idle_poll, "CPUIDLE_DRIVER", path)


@pytest.fixture
def cpuidle_driver(tmp_path, monkeypatch):
    path = tmp_path / "current_driver"
    path.write_text("intel_idle\n")
    monkeypatch.setattr(idle_poll, "CPUIDLE_DRIVER", path)
    latency = tmp_path / "cpu_dma_latency"
    latency.write_bytes(b"")
    monkeypatch.setattr(idle_poll, "DMA_LATENCY", latency)
    return latency


@needs_pollers
def test_without_a_cpuidle_driver_one_sched_idle_poller_runs_on_each_allowed_cpu(no_cpuidle_driver):
    allowed = sorted(os.sched_getaffinity(0))
    assert _idle_threads() == []
    report = apply_realtime(_only_idle_poll())
    try:
        step = report.step("idle_poll")
        assert step.status is StepStatus.APPLIED, step
        assert "SCHED_IDLE" in step.detail and ",".join(map(str, allowed)) in step.detail
        # one thread per CPU, each pinned to its own, all under SCHED_IDLE
        assert _idle_threads() == sorted(str(c) for c in allowed)
        assert idle_poll.pollers().cpus() == tuple(allowed)
    finally:
        undo_realtime(report)
    assert _idle_threads() == []
    assert idle_poll.pollers().cpus() == ()


@needs_pollers
def test_a_pinned_loop_gets_a_poller_on_its_cpu_only(no_cpuidle_driver):
    cpu = max(os.sched_getaffinity(0))
    before = os.sched_getaffinity(0)
    report = apply_realtime(_only_idle_poll(cpu=cpu))
    try:
        assert report.step("cpu_affinity").applied
        assert report.step("idle_poll").applied
        assert _idle_threads() == [str(cpu)]
    finally:
        undo_realtime(report)
    assert _idle_threads() == [] and os.sched_getaffinity(0) == before


@needs_pollers
def test_a_second_hold_is_refused_and_the_first_still_lets_go(no_cpuidle_driver):
    first = apply_realtime(_only_idle_poll())
    try:
        second = apply_realtime(_only_idle_poll())
        step = second.step("idle_poll")
        assert step.status is StepStatus.REFUSED and "running already" in step.detail
        undo_realtime(second)  # refused: releases nothing of the first
        assert len(_idle_threads()) == len(os.sched_getaffinity(0))
    finally:
        undo_realtime(first)
    assert _idle_threads() == []


def test_without_the_extension_the_step_is_unsupported_and_says_why(no_cpuidle_driver, monkeypatch):
    monkeypatch.setattr(idle_poll, "POLLER_MODULE", "reflexd.daemon.loop._no_such_module")
    report = apply_realtime(_only_idle_poll())
    step = report.step("idle_poll")
    assert step.status is StepStatus.UNSUPPORTED
    assert "_no_such_module is not built" in step.detail and "no cpuidle driver" in step.detail
    assert report.refused == (step,)
    undo_realtime(report)


def test_with_a_cpuidle_driver_the_latency_request_is_held_at_zero_until_undone(cpuidle_driver):
    report = apply_realtime(_only_idle_poll())
    try:
        step = report.step("idle_poll")
        assert step.status is StepStatus.APPLIED, step
        assert "intel_idle" in step.detail and str(cpuidle_driver) in step.detail
        assert cpuidle_driver.read_bytes() == (0).to_bytes(4, sys.byteorder, signed=True)
        fd = report.previous.idle_hold.latency_fd
        os.fstat(fd)  # held open: the kernel keeps the request while it is
        assert _idle_threads() == []  # no pollers where the kernel polls itself
    finally:
        undo_realtime(report)
    with pytest.raises(OSError):
        os.fstat(fd)
    assert report.previous.idle_hold.latency_fd is None
    undo_realtime(report)  # a second release does nothing


def test_a_latency_request_that_cannot_be_opened_is_refused_with_the_reason(cpuidle_driver, monkeypatch):
    missing = cpuidle_driver.parent / "no-such-device"
    monkeypatch.setattr(idle_poll, "DMA_LATENCY", missing)
    report = apply_realtime(_only_idle_poll())
    step = report.step("idle_poll")
    assert step.status is StepStatus.REFUSED
    assert str(missing) in step.detail and os.strerror(2) in step.detail and "DeviceAllow" in step.detail
    assert step.errno == 2
    undo_realtime(report)


def test_the_driver_name_is_read_as_the_kernel_writes_it(tmp_path):
    path = tmp_path / "d"
    assert idle_poll.cpuidle_driver(path) is None  # no such file
    path.write_text("none\n")
    assert idle_poll.cpuidle_driver(path) is None
    path.write_text("haltpoll\n")
    assert idle_poll.cpuidle_driver(path) == "haltpoll"


@needs_pollers
def test_pollers_refuse_bad_cpus_and_leave_nothing_running():
    mod = idle_poll.pollers()
    with pytest.raises(ValueError, match="outside"):
        mod.start([-1])
    not_allowed = max(os.sched_getaffinity(0)) + 1
    with pytest.raises(OSError, match=f"CPU {not_allowed}"):
        mod.start([min(os.sched_getaffinity(0)), not_allowed])
    assert mod.cpus() == () and _idle_threads() == []
    assert mod.stop() == 0


@needs_pollers
def test_a_process_exits_with_its_pollers_running():
    code = ("import os, reflexd.daemon.loop._idlepoll as m; m.start(sorted(os.sched_getaffinity(0))); "
            "print(len(m.cpus()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) == len(os.sched_getaffinity(0))


@needs_pollers
def test_a_realtime_run_polls_while_it_runs_and_lets_go_after(tmp_path, learned_skill, no_cpuidle_driver):
    skill = save_skill(learned_skill, tmp_path / "skill.json")
    cfg = Config().with_overrides(**{
        "run.skill": str(skill), "task.start_cm": (4.0, 6.0, 0.5), "task.goal_cm": (18.0, 4.0, 0.5),
        "run.clock": "realtime", "run.duration_s": 0.3, "run.realtime_fifo_priority": None,
        "run.lock_memory": False, "run.state_dir": str(tmp_path / "state")})
    result = Runner(cfg, serve_socket=False).run()
    steps = result.timing["realtime"]
    step = steps["idle_poll"]
    assert step["status"] == "applied" and "SCHED_IDLE" in step["detail"]
    allowed = os.sched_getaffinity(0)
    if len(allowed) > 1:  # run.realtime_cpu "auto": the last CPU, and the poller on it alone
        last = max(allowed)
        assert steps["cpu_affinity"]["status"] == "applied"
        assert steps["cpu_affinity"]["detail"].endswith(f"CPU {last}")
        assert step["detail"].endswith(f"on CPU {last}")
    assert _idle_threads() == []
    off = Runner(cfg.with_overrides(**{"run.idle_poll": False}), serve_socket=False).run()
    assert off.timing["realtime"]["idle_poll"]["status"] == "not requested"


def test_auto_pins_the_loop_to_the_last_cpu_when_there_are_two_or_more(monkeypatch):
    from reflexd.daemon.loop.setup import loop_cpu, other_cpus

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 2, 5})
    assert loop_cpu("auto") == 5 and other_cpus(loop_cpu("auto")) == {0, 2}
    assert loop_cpu(2) == 2 and loop_cpu(None) is None
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3})
    assert loop_cpu("auto") is None  # one CPU: nothing to keep apart, nothing pinned
    assert loop_cpu(3) == 3
