"""apply_realtime: every step applied or refused with a reason, never raising; undo restores.

As root (CI) the steps may really be applied to the test process: each test
that can apply them undoes them in a ``finally``.
"""

from __future__ import annotations

import ctypes
import errno
import gc
import logging
import os
import subprocess
import sys
import threading

import pytest

from reflexd.daemon.loop import realtime as rt
from reflexd.daemon.loop.realtime import (
    STEP_NAMES,
    RealtimePolicy,
    RealtimeReport,
    StepResult,
    StepStatus,
    apply_realtime,
    undo_realtime,
)

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux scheduling API")


def _policy_name(policy: int) -> int:
    return policy & ~getattr(os, "SCHED_RESET_ON_FORK", 0)


def _vm_locked_kb() -> int:
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmLck:"):
                return int(line.split()[1])
    raise AssertionError("no VmLck in /proc/self/status")


def _timer_slack_ns() -> int:
    zero = ctypes.c_ulong(0)
    return rt._load_libc().prctl(ctypes.c_int(30), zero, zero, zero, zero)


def _child_scheduler() -> int:
    out = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                         check=True, capture_output=True, text=True, timeout=60)
    return int(out.stdout)


def _thread_scheduler() -> int:
    seen: list[int] = []
    t = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))
    t.start()
    t.join()
    return seen[0]


def _assert_applied_or_refused(result: StepResult) -> None:
    assert result.status in (StepStatus.APPLIED, StepStatus.REFUSED), result
    assert result.detail, result
    if result.status is StepStatus.REFUSED:
        assert result.errno is not None, result
        assert os.strerror(result.errno) in result.detail, result


def test_everything_requested_each_step_applied_or_refused_with_a_reason_and_undone() -> None:
    cpu = min(os.sched_getaffinity(0))
    sched_before = os.sched_getscheduler(0)
    affinity_before = os.sched_getaffinity(0)
    slack_before = _timer_slack_ns()
    gc_before = gc.isenabled()
    report = apply_realtime(RealtimePolicy(fifo_priority=80, lock_memory=True, cpu=cpu,
                                           freeze_gc=True, timer_slack_ns=1))
    try:
        assert [r.name for r in report.steps] == list(STEP_NAMES)
        for result in report.steps:
            _assert_applied_or_refused(result)
        if report.step("sched_fifo").applied:
            assert _policy_name(os.sched_getscheduler(0)) == os.SCHED_FIFO
            assert os.sched_getparam(0).sched_priority == 80
        if report.step("lock_memory").applied:
            assert _vm_locked_kb() > 0
        if report.step("cpu_affinity").applied:
            assert os.sched_getaffinity(0) == {cpu}
        if report.step("timer_slack").applied:
            # Linux >= 6.7 gives a SCHED_FIFO thread no slack at all (it reads 0).
            assert _timer_slack_ns() <= 1
        if report.step("freeze_gc").applied:
            assert not gc.isenabled()
            assert gc.get_freeze_count() > 0
    finally:
        undo_realtime(report)
    assert os.sched_getscheduler(0) == sched_before
    assert os.sched_getaffinity(0) == affinity_before
    assert _timer_slack_ns() == slack_before
    assert gc.isenabled() == gc_before
    assert gc.get_freeze_count() == 0
    assert _vm_locked_kb() == 0


def test_nothing_requested_reports_not_requested_and_changes_nothing() -> None:
    sched_before = os.sched_getscheduler(0)
    gc_before = gc.isenabled()
    report = apply_realtime(RealtimePolicy.none())
    assert [(r.name, r.status) for r in report.steps] == [(n, StepStatus.NOT_REQUESTED) for n in STEP_NAMES]
    assert report.complete and report.applied == () and report.refused == ()
    assert os.sched_getscheduler(0) == sched_before
    assert gc.isenabled() == gc_before and gc.get_freeze_count() == 0


def test_children_and_new_threads_do_not_inherit_sched_fifo() -> None:
    report = apply_realtime(RealtimePolicy(fifo_priority=80, lock_memory=False, cpu=None,
                                           freeze_gc=False, timer_slack_ns=None))
    try:
        fifo = report.step("sched_fifo")
        if fifo.applied:
            assert _policy_name(os.sched_getscheduler(0)) == os.SCHED_FIFO
            assert "SCHED_RESET_ON_FORK" in fifo.detail
            assert _child_scheduler() == os.SCHED_OTHER
            assert _policy_name(_thread_scheduler()) == os.SCHED_OTHER
        else:
            assert fifo.status is StepStatus.REFUSED
            assert fifo.errno is not None and os.strerror(fifo.errno) in fifo.detail
            assert "sched_setscheduler" in fifo.detail
    finally:
        undo_realtime(report)
    assert _policy_name(os.sched_getscheduler(0)) == os.SCHED_OTHER


class _RefusingLibc:
    """Stands in for libc: every call fails with the errno a locked-down host gives."""

    def mlockall(self, _flags: object) -> int:
        ctypes.set_errno(errno.ENOMEM)
        return -1

    def munlockall(self) -> int:
        return 0

    def prctl(self, option: ctypes.c_int, *_args: object) -> int:
        if option.value == 30:  # PR_GET_TIMERSLACK
            return 50_000
        ctypes.set_errno(errno.EPERM)
        return -1


def test_refusals_are_recorded_with_the_errno_text_and_never_raise(monkeypatch) -> None:
    def refuse_fifo(*_args: object) -> None:
        raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    def refuse_affinity(*_args: object) -> None:
        raise OSError(errno.EINVAL, os.strerror(errno.EINVAL))

    monkeypatch.setattr(os, "sched_setscheduler", refuse_fifo)
    monkeypatch.setattr(os, "sched_setaffinity", refuse_affinity)
    monkeypatch.setattr(rt, "_libc", _RefusingLibc())
    report = apply_realtime(RealtimePolicy(fifo_priority=50, lock_memory=True, cpu=0,
                                           freeze_gc=False, timer_slack_ns=1, idle_poll=False))
    expected = {"sched_fifo": errno.EPERM, "lock_memory": errno.ENOMEM,
                "cpu_affinity": errno.EINVAL, "timer_slack": errno.EPERM}
    for name, err in expected.items():
        result = report.step(name)
        assert result.status is StepStatus.REFUSED, result
        assert result.errno == err
        assert os.strerror(err) in result.detail
    assert "RLIMIT_RTPRIO" in report.step("sched_fifo").detail
    assert "RLIMIT_MEMLOCK" in report.step("lock_memory").detail
    assert report.step("freeze_gc").status is StepStatus.NOT_REQUESTED
    assert not report.complete
    assert {r.name for r in report.refused} == set(expected)
    undo_realtime(report)  # nothing was applied: nothing to undo, no error


def test_fifo_is_requested_with_reset_on_fork(monkeypatch) -> None:
    calls: list[tuple[int, int, int]] = []
    monkeypatch.setattr(os, "sched_setscheduler",
                        lambda pid, policy, param: calls.append((pid, policy, param.sched_priority)))
    report = apply_realtime(RealtimePolicy(fifo_priority=70, lock_memory=False, freeze_gc=False,
                                           timer_slack_ns=None, idle_poll=False))
    assert calls == [(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, 70)]
    assert report.step("sched_fifo").applied


def test_without_reset_on_fork_it_falls_back_to_plain_fifo_and_says_so(monkeypatch) -> None:
    calls: list[int] = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, policy, param: calls.append(policy))
    monkeypatch.delattr(os, "SCHED_RESET_ON_FORK", raising=False)
    report = apply_realtime(RealtimePolicy(fifo_priority=70, lock_memory=False, freeze_gc=False,
                                           timer_slack_ns=None, idle_poll=False))
    assert calls == [os.SCHED_FIFO]
    fifo = report.step("sched_fifo")
    assert fifo.applied and "unavailable" in fifo.detail and "inherit" in fifo.detail


def test_other_platforms_report_every_requested_step_unsupported(monkeypatch) -> None:
    monkeypatch.setattr(sys, "platform", "darwin")
    gc_before = gc.isenabled()
    report = apply_realtime(RealtimePolicy(cpu=0))
    assert [r.status for r in report.steps] == [StepStatus.UNSUPPORTED] * len(STEP_NAMES)
    assert all("darwin" in r.detail for r in report.steps)
    assert gc.isenabled() == gc_before and gc.get_freeze_count() == 0
    report = apply_realtime(RealtimePolicy(fifo_priority=None, lock_memory=False, freeze_gc=False,
                                           timer_slack_ns=None, idle_poll=False))
    assert all(r.status is StepStatus.NOT_REQUESTED for r in report.steps)


def test_report_log_warns_once_for_what_was_not_granted(caplog) -> None:
    report = RealtimeReport((
        StepResult("freeze_gc", StepStatus.APPLIED, "froze"),
        StepResult("lock_memory", StepStatus.REFUSED, "mlockall: Cannot allocate memory", errno.ENOMEM),
        StepResult("cpu_affinity", StepStatus.NOT_REQUESTED),
        StepResult("timer_slack", StepStatus.APPLIED, "1 ns"),
        StepResult("sched_fifo", StepStatus.REFUSED, "Operation not permitted", errno.EPERM),
    ))
    logger = logging.getLogger("test.realtime")
    caplog.set_level(logging.INFO, logger="test.realtime")
    report.log(logger)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    infos = [r for r in caplog.records if r.levelno == logging.INFO]
    assert len(warnings) == 1 and len(infos) == 1
    text = warnings[0].getMessage()
    assert "lock_memory" in text and "Cannot allocate memory" in text
    assert "sched_fifo" in text and "Operation not permitted" in text
    assert "cpu_affinity" not in text and "freeze_gc" not in text
    assert "freeze_gc" in infos[0].getMessage() and "timer_slack" in infos[0].getMessage()
    with pytest.raises(KeyError, match="valid"):
        report.step("nice")


def test_nothing_refused_nothing_warned(caplog) -> None:
    caplog.set_level(logging.DEBUG, logger="test.realtime")
    apply_realtime(RealtimePolicy.none()).log(logging.getLogger("test.realtime"))
    assert caplog.records == []


def test_restore_gc_undoes_freeze() -> None:
    was_enabled = gc.isenabled()
    report = apply_realtime(RealtimePolicy(fifo_priority=None, lock_memory=False, freeze_gc=True,
                                           timer_slack_ns=None, idle_poll=False))
    try:
        assert report.step("freeze_gc").applied
        assert not gc.isenabled() and gc.get_freeze_count() > 0
    finally:
        rt.restore_gc(enable=was_enabled)
    assert gc.isenabled() == was_enabled and gc.get_freeze_count() == 0


@pytest.mark.parametrize("kwargs", [{"fifo_priority": 0}, {"fifo_priority": 100}, {"cpu": -1},
                                    {"timer_slack_ns": 0}])
def test_policy_rejects_out_of_range_values(kwargs: dict[str, int]) -> None:
    with pytest.raises(ValueError):
        RealtimePolicy(**kwargs)
