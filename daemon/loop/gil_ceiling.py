"""A priority ceiling for the threads that share the control loop's interpreter lock.

The loop's thread runs under SCHED_FIFO (:func:`~reflexd.daemon.loop.realtime.apply_realtime`),
but every tick needs CPython's GIL, which has no priority inheritance: when
another thread of the daemon holds it (the control socket answering a request,
an obstacle's re-plan, the planner, the gripper's link) and the kernel preempts
that thread for an ordinary process, the loop waits until the scheduler gives the
holder its CPU back -- a CFS time slice, 2-5 ms on a busy machine, several missed
ticks. ``benchmarks/loop.py`` showed exactly that on a loaded 2-core VM: stalls
of 2.3-4.7 ms and 0.03-0.47 % missed deadlines with the socket thread under
default scheduling, none over 0.45 ms and no missed deadline with it at FIFO.

So every thread that takes the GIL while the loop runs joins the ceiling: once
the loop has its FIFO priority P, :func:`join` gives the calling thread (or a
thread by native id) SCHED_FIFO at P - :data:`BELOW_LOOP` (with
SCHED_RESET_ON_FORK, so nothing it starts inherits it). It still yields to the
loop (a lower priority), it is never preempted by ordinary processes while it
holds the lock, and it costs nothing while it waits on I/O, which is where those
threads spend their time. A CPU-bound joiner (a re-plan, tens of ms) then holds
one core against ordinary processes for that long; the kernel's realtime
throttling (``sched_rt_runtime_us``) still bounds all FIFO threads together.

Without a FIFO loop (lockstep, or FIFO refused) there is no ceiling and
:func:`join` does nothing. A refusal is logged once and never raises.
"""

from __future__ import annotations

import logging
import os
import threading

__all__ = ["BELOW_LOOP", "ceiling", "join", "set_loop_priority"]

log = logging.getLogger(__name__)

#: How far below the loop's FIFO priority the sharing threads run.
BELOW_LOOP = 10

_lock = threading.Lock()
_ceiling: int | None = None
_warned = False


def set_loop_priority(priority: int | None) -> None:
    """The loop runs at SCHED_FIFO ``priority`` from now on (None: it does not; no ceiling)."""
    global _ceiling
    with _lock:
        _ceiling = None if priority is None else max(1, int(priority) - BELOW_LOOP)


def ceiling() -> int | None:
    """The FIFO priority the sharing threads get, or None (the loop is not FIFO)."""
    return _ceiling


def join(native_id: int | None = None) -> bool:
    """Run the calling thread (or the thread ``native_id``, ``threading.get_native_id()``'s
    number) at the ceiling. True when applied; False without a ceiling or when the OS
    refuses (logged once). Never raises."""
    global _warned
    prio = _ceiling
    if prio is None or not hasattr(os, "sched_setscheduler"):
        return False
    policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        os.sched_setscheduler(0 if native_id is None else int(native_id), policy, os.sched_param(prio))
    except OSError as exc:
        if not _warned:
            _warned = True
            log.warning("a thread sharing the loop's interpreter lock cannot run at SCHED_FIFO %d (%s); "
                        "it may delay the loop when the machine is busy", prio, exc)
        return False
    return True
