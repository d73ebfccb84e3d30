"""The loop's priority ceiling for the threads that share its interpreter lock.

Once the loop has SCHED_FIFO, a thread that joins runs at FIFO just below it (with
reset-on-fork); without a FIFO loop joining changes nothing; a refusal is logged
once and never raises; in a realtime run the control socket's thread is at the
ceiling, and the loop's missed deadlines with it are in ``benchmarks/loop.py``.
Needs the privilege to set SCHED_FIFO (root or CAP_SYS_NICE, as CI has); where it
is refused the tests that need it say so and the refusal path is checked instead.
"""

from __future__ import annotations

import logging
import os
import sys
import threading

import pytest

from reflexd.daemon.loop import gil_ceiling

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux scheduling API")


def _can_fifo() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except OSError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


def _in_thread(fn):
    out = {}

    def run():
        out["joined"] = fn()
        out["policy"] = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
        out["priority"] = os.sched_getparam(0).sched_priority

    t = threading.Thread(target=run)
    t.start()
    t.join(10)
    return out


@pytest.fixture(autouse=True)
def _no_ceiling_after():
    yield
    gil_ceiling.set_loop_priority(None)


def test_without_a_fifo_loop_joining_changes_nothing():
    gil_ceiling.set_loop_priority(None)
    got = _in_thread(gil_ceiling.join)
    assert got == {"joined": False, "policy": os.SCHED_OTHER, "priority": 0}


@pytest.mark.skipif(not _can_fifo(), reason="SCHED_FIFO refused here (needs root or CAP_SYS_NICE)")
def test_a_thread_joins_just_below_the_loop_and_by_native_id():
    gil_ceiling.set_loop_priority(80)
    assert gil_ceiling.ceiling() == 80 - gil_ceiling.BELOW_LOOP
    got = _in_thread(gil_ceiling.join)
    assert got == {"joined": True, "policy": os.SCHED_FIFO, "priority": 70}
    # another thread raised from outside, by its native id
    ready, done = threading.Event(), threading.Event()
    seen = {}

    def idle():
        seen["tid"] = threading.get_native_id()
        ready.set()
        done.wait(10)
        seen["policy"] = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)

    t = threading.Thread(target=idle)
    t.start()
    ready.wait(10)
    assert gil_ceiling.join(seen["tid"])
    done.set()
    t.join(10)
    assert seen["policy"] == os.SCHED_FIFO
    gil_ceiling.set_loop_priority(5)  # never below 1
    assert gil_ceiling.ceiling() == 1


def test_a_refusal_is_logged_once_and_never_raises(monkeypatch, caplog):
    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(gil_ceiling, "_warned", False)
    gil_ceiling.set_loop_priority(80)
    with caplog.at_level(logging.WARNING, logger=gil_ceiling.__name__):
        assert gil_ceiling.join() is False
        assert gil_ceiling.join() is False
    assert len([r for r in caplog.records if "cannot run at SCHED_FIFO 70" in r.getMessage()]) == 1
