"""Ask the OS for real-time treatment of the control thread, and say what it granted.

:func:`apply_realtime` attempts each step of a :class:`RealtimePolicy`
independently and never raises for a refusal: where the process may, it gets
SCHED_FIFO, locked memory, a pinned CPU, a frozen garbage collector, a
1 ns timer slack and CPUs kept out of their idle state; where it may not, the
:class:`RealtimeReport` records the
reason (the errno text and a hint) and the caller logs it once with
:meth:`RealtimeReport.log`, then runs anyway: without those privileges the loop
still runs, with worse timing, and says once why.

Which steps act on what (Linux):

- ``sched_fifo``, ``cpu_affinity``, ``timer_slack`` act on the *calling
  thread* only: call :func:`apply_realtime` from the control-loop thread.
  SCHED_FIFO is requested with SCHED_RESET_ON_FORK, so threads and processes
  created afterwards (the BLE thread, the MCAP writer process, helpers)
  start under SCHED_OTHER. CPU affinity and timer slack *are* inherited by
  threads created afterwards, so start helper threads before pinning.
- ``lock_memory`` (mlockall) and ``freeze_gc`` act on the whole process.
- ``idle_poll`` (:mod:`~reflexd.daemon.loop.idle_poll`) acts on the CPUs the
  calling thread may run on, as they are after ``cpu_affinity``: the PM QoS
  latency request where a cpuidle driver is active (every CPU), else a
  SCHED_IDLE poller on each of those CPUs.

Timer slack matters only while the thread is not real-time: the kernel
applies no slack to SCHED_FIFO threads (since Linux 6.7 their slack even
reads 0 and PR_SET_TIMERSLACK leaves it alone), so it is the fallback that
still tightens ``time.sleep`` when FIFO is refused. It is therefore set
before SCHED_FIFO is requested.

Every :func:`apply_realtime` step that was applied can be undone with
:func:`undo_realtime` (or the single helpers :func:`restore_scheduler`,
:func:`unlock_memory`, :func:`restore_gc`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import enum
import errno as _errno
import gc
import logging
import os
import sys
from dataclasses import dataclass, field

from reflexd.daemon.loop import idle_poll as _idle

__all__ = [
    "STEP_NAMES",
    "RealtimePolicy",
    "StepStatus",
    "StepResult",
    "RealtimeReport",
    "apply_realtime",
    "undo_realtime",
    "restore_scheduler",
    "unlock_memory",
    "restore_gc",
]

# <sys/mman.h> and <linux/prctl.h>
_MCL_CURRENT = 1
_MCL_FUTURE = 2
_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30

STEP_NAMES = ("freeze_gc", "lock_memory", "cpu_affinity", "idle_poll", "timer_slack", "sched_fifo")
"""The steps, in the order they are attempted and reported."""


@dataclass(frozen=True)
class RealtimePolicy:
    """What to ask for; ``None`` / ``False`` leaves a step out ("not requested").

    Attributes:
        fifo_priority: SCHED_FIFO priority, 1..99, for the calling thread.
        lock_memory: ``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page faults to disk.
        cpu: CPU index to pin the calling thread to.
        freeze_gc: ``gc.collect(); gc.freeze(); gc.disable()`` (see :func:`apply_realtime`).
        timer_slack_ns: the calling thread's timer slack, ns (>= 1).
        idle_poll: keep the CPUs the thread may run on out of their idle state
            (:mod:`~reflexd.daemon.loop.idle_poll`).

    Raises:
        ValueError: a priority outside 1..99, a negative CPU, a slack < 1 ns.
    """

    fifo_priority: int | None = 80
    lock_memory: bool = True
    cpu: int | None = None
    freeze_gc: bool = True
    timer_slack_ns: int | None = 1
    idle_poll: bool = True

    def __post_init__(self) -> None:
        if self.fifo_priority is not None and not 1 <= self.fifo_priority <= 99:
            raise ValueError(f"fifo_priority must be in 1..99 or None, got {self.fifo_priority}")
        if self.cpu is not None and self.cpu < 0:
            raise ValueError(f"cpu must be >= 0 or None, got {self.cpu}")
        if self.timer_slack_ns is not None and self.timer_slack_ns < 1:
            raise ValueError(f"timer_slack_ns must be >= 1 or None, got {self.timer_slack_ns}")

    @classmethod
    def none(cls) -> RealtimePolicy:
        """A policy that requests nothing."""
        return cls(fifo_priority=None, lock_memory=False, cpu=None, freeze_gc=False, timer_slack_ns=None,
                   idle_poll=False)


class StepStatus(enum.StrEnum):
    """Outcome of one step."""

    APPLIED = "applied"
    REFUSED = "refused"
    NOT_REQUESTED = "not requested"
    UNSUPPORTED = "unsupported"


@dataclass(frozen=True)
class StepResult:
    """The outcome of one step.

    Attributes:
        name: one of :data:`STEP_NAMES`.
        status: applied, refused, not requested or unsupported.
        detail: what was applied (and any caveat, e.g. no SCHED_RESET_ON_FORK),
            or why it was refused (errno text plus a hint).
        errno: the OS error number of a refusal, else ``None``.
    """

    name: str
    status: StepStatus
    detail: str = ""
    errno: int | None = None

    @property
    def applied(self) -> bool:
        return self.status is StepStatus.APPLIED

    def __str__(self) -> str:
        return f"{self.name}: {self.status.value}" + (f" ({self.detail})" if self.detail else "")


@dataclass(frozen=True)
class _Previous:
    """State before :func:`apply_realtime`, for :func:`undo_realtime`."""

    scheduler: int | None = None
    sched_priority: int = 0
    affinity: frozenset[int] | None = None
    timer_slack_ns: int | None = None
    gc_enabled: bool = True
    idle_hold: _idle.Hold | None = None


@dataclass(frozen=True)
class RealtimeReport:
    """What :func:`apply_realtime` obtained, one :class:`StepResult` per step in :data:`STEP_NAMES` order."""

    steps: tuple[StepResult, ...]
    previous: _Previous = field(default_factory=_Previous, repr=False)

    def step(self, name: str) -> StepResult:
        """The result of step ``name``.

        Raises:
            KeyError: an unknown step name (the message lists the valid ones).
        """
        for result in self.steps:
            if result.name == name:
                return result
        raise KeyError(f"unknown step {name!r}; valid: {', '.join(STEP_NAMES)}")

    @property
    def applied(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.steps if r.status is StepStatus.APPLIED)

    @property
    def refused(self) -> tuple[StepResult, ...]:
        """Steps that were requested and not obtained (refused or unsupported)."""
        return tuple(r for r in self.steps if r.status in (StepStatus.REFUSED, StepStatus.UNSUPPORTED))

    @property
    def complete(self) -> bool:
        """Every requested step was applied."""
        return not self.refused

    def log(self, logger: logging.Logger) -> None:
        """Log the outcome: one INFO line for what was applied, one WARNING line for what was not.

        Call it once (at start-up); nothing is logged for steps not requested.
        """
        applied = [str(r) for r in self.steps if r.status is StepStatus.APPLIED]
        if applied:
            logger.info("realtime: %s", "; ".join(applied))
        refused = self.refused
        if refused:
            logger.warning("realtime: not granted, running without: %s", "; ".join(str(r) for r in refused))

    def __str__(self) -> str:
        return "\n".join(str(r) for r in self.steps)


# -- libc ---------------------------------------------------------------------

_libc: ctypes.CDLL | None = None


def _load_libc() -> ctypes.CDLL:
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    return _libc


def _errno_text(err: int) -> str:
    return f"{os.strerror(err)} [errno {err}]"


def _rlimit_text(resource_name: str) -> str:
    try:
        import resource

        soft, hard = resource.getrlimit(getattr(resource, resource_name))
    except (ImportError, AttributeError, OSError, ValueError):
        return f"{resource_name} unknown"

    def fmt(v: int) -> str:
        return "unlimited" if v == resource.RLIM_INFINITY else str(v)

    return f"{resource_name} soft={fmt(soft)} hard={fmt(hard)}"


# -- steps ----------------------------------------------------------------------


def _freeze_gc() -> StepResult:
    gc.collect()
    gc.freeze()
    gc.disable()
    return StepResult("freeze_gc", StepStatus.APPLIED,
                      f"collected, froze {gc.get_freeze_count()} objects, automatic collection off")


def _lock_memory() -> StepResult:
    try:
        libc = _load_libc()
    except OSError as exc:
        return StepResult("lock_memory", StepStatus.UNSUPPORTED, f"libc not loadable: {exc}")
    if libc.mlockall(ctypes.c_int(_MCL_CURRENT | _MCL_FUTURE)) == 0:
        return StepResult("lock_memory", StepStatus.APPLIED, "mlockall(MCL_CURRENT|MCL_FUTURE)")
    err = ctypes.get_errno()
    return StepResult("lock_memory", StepStatus.REFUSED,
                      f"mlockall: {_errno_text(err)}; needs CAP_IPC_LOCK or a large enough "
                      f"{_rlimit_text('RLIMIT_MEMLOCK')} (systemd: LimitMEMLOCK=)", err)


def _pin_cpu(cpu: int) -> StepResult:
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as exc:
        return StepResult("cpu_affinity", StepStatus.REFUSED,
                          f"sched_setaffinity({{{cpu}}}): {_errno_text(exc.errno or 0)}; "
                          f"allowed CPUs {sorted(os.sched_getaffinity(0))}", exc.errno)
    return StepResult("cpu_affinity", StepStatus.APPLIED, f"calling thread pinned to CPU {cpu}")


def _keep_awake() -> tuple[StepResult, _idle.Hold | None]:
    """The ``idle_poll`` step, on the CPUs the calling thread may run on now."""
    cpus = frozenset(os.sched_getaffinity(0))
    listed = ",".join(str(c) for c in sorted(cpus))
    driver = _idle.cpuidle_driver()
    if driver is not None:
        try:
            hold = _idle.hold_dma_latency()
        except OSError as exc:
            return StepResult("idle_poll", StepStatus.REFUSED,
                              f"cpuidle driver {driver}: {_idle.DMA_LATENCY}: "
                              f"{_errno_text(exc.errno) if exc.errno else exc}; needs root or write access "
                              "to it (a udev rule; systemd: DeviceAllow=)", exc.errno), None
        return StepResult("idle_poll", StepStatus.APPLIED,
                          f"cpuidle driver {driver}: {_idle.DMA_LATENCY} held at 0 us "
                          "(every CPU polls when idle)"), hold
    try:
        hold = _idle.start_pollers(cpus)
    except ModuleNotFoundError:
        return StepResult("idle_poll", StepStatus.UNSUPPORTED,
                          f"no cpuidle driver, and {_idle.POLLER_MODULE} is not built"), None
    except (OSError, RuntimeError) as exc:
        return StepResult("idle_poll", StepStatus.REFUSED, f"SCHED_IDLE pollers: {exc}",
                          getattr(exc, "errno", None)), None
    return StepResult("idle_poll", StepStatus.APPLIED,
                      f"no cpuidle driver (idle CPUs halt): a SCHED_IDLE poller on CPU {listed}"), hold


def _set_timer_slack(slack_ns: int) -> tuple[StepResult, int | None]:
    try:
        libc = _load_libc()
    except OSError as exc:
        return StepResult("timer_slack", StepStatus.UNSUPPORTED, f"libc not loadable: {exc}"), None
    zero = ctypes.c_ulong(0)
    previous = libc.prctl(ctypes.c_int(_PR_GET_TIMERSLACK), zero, zero, zero, zero)
    if libc.prctl(ctypes.c_int(_PR_SET_TIMERSLACK), ctypes.c_ulong(slack_ns), zero, zero, zero) == 0:
        return (StepResult("timer_slack", StepStatus.APPLIED, f"{slack_ns} ns (was {previous} ns)"),
                previous if previous > 0 else None)
    err = ctypes.get_errno()
    return StepResult("timer_slack", StepStatus.REFUSED, f"prctl(PR_SET_TIMERSLACK): {_errno_text(err)}",
                      err), None


def _set_fifo(priority: int) -> StepResult:
    reset_on_fork = getattr(os, "SCHED_RESET_ON_FORK", None)
    caveat = ""
    if reset_on_fork is None:
        policy = os.SCHED_FIFO
        caveat = "; os.SCHED_RESET_ON_FORK unavailable: children and new threads inherit SCHED_FIFO"
    else:
        policy = os.SCHED_FIFO | reset_on_fork
    try:
        try:
            os.sched_setscheduler(0, policy, os.sched_param(priority))
        except OSError as exc:
            # A kernel without the flag rejects it with EINVAL: fall back to plain FIFO.
            if reset_on_fork is None or exc.errno != _errno.EINVAL:
                raise
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            caveat = "; kernel rejected SCHED_RESET_ON_FORK: children and new threads inherit SCHED_FIFO"
    except OSError as exc:
        return StepResult("sched_fifo", StepStatus.REFUSED,
                          f"sched_setscheduler(SCHED_FIFO, {priority}): {_errno_text(exc.errno or 0)}; "
                          f"needs CAP_SYS_NICE or {_rlimit_text('RLIMIT_RTPRIO')} >= {priority} "
                          "(systemd: LimitRTPRIO=; with RT group scheduling also cgroup cpu.rt_runtime_us)",
                          exc.errno)
    flag = "" if caveat else " | SCHED_RESET_ON_FORK"
    return StepResult("sched_fifo", StepStatus.APPLIED, f"SCHED_FIFO{flag} priority {priority}{caveat}")


def apply_realtime(policy: RealtimePolicy) -> RealtimeReport:
    """Attempt each requested step of ``policy`` independently; never raises for a refusal.

    Steps, in order: ``freeze_gc``, ``lock_memory``, ``cpu_affinity``,
    ``idle_poll``, ``timer_slack``, ``sched_fifo`` (see the module docstring for which act on
    the calling thread). Nothing is logged here: pass the report to
    :meth:`RealtimeReport.log` once.

    Why the garbage collector is frozen: the cyclic collector runs at
    arbitrary allocation points and a full collection of a heap with numpy,
    PyBullet and the skill takes milliseconds, a missed tick at 1 kHz.
    ``gc.collect()`` clears existing garbage, ``gc.freeze()`` moves every
    surviving object to a permanent generation that later collections never
    scan, and ``gc.disable()`` stops automatic collection; reference counting
    still frees everything that forms no cycle, and the tick path allocates
    no cycles. Undo with :func:`restore_gc` (``gc.unfreeze()`` and
    ``gc.enable()``), or run ``gc.collect()`` at a safe point (idle, between
    runs) if a long-running process builds cycles outside the loop.

    On platforms other than Linux every requested step is reported
    "unsupported". Blocks only for the garbage collection and for mlockall
    faulting in the process's pages (milliseconds to a second for a large
    process).

    Returns:
        The report, with the state needed by :func:`undo_realtime`.
    """
    requested = {
        "freeze_gc": policy.freeze_gc,
        "lock_memory": policy.lock_memory,
        "cpu_affinity": policy.cpu is not None,
        "idle_poll": policy.idle_poll,
        "timer_slack": policy.timer_slack_ns is not None,
        "sched_fifo": policy.fifo_priority is not None,
    }
    if not sys.platform.startswith("linux"):
        return RealtimeReport(tuple(
            StepResult(name, StepStatus.UNSUPPORTED, f"not available on {sys.platform}") if requested[name]
            else StepResult(name, StepStatus.NOT_REQUESTED) for name in STEP_NAMES))

    results: dict[str, StepResult] = {}
    previous_gc = gc.isenabled()
    previous_affinity = None
    previous_slack = None
    previous_scheduler = None
    previous_priority = 0

    if policy.freeze_gc:
        results["freeze_gc"] = _freeze_gc()
    if policy.lock_memory:
        results["lock_memory"] = _lock_memory()
    if policy.cpu is not None:
        previous_affinity = frozenset(os.sched_getaffinity(0))
        results["cpu_affinity"] = _pin_cpu(policy.cpu)
    idle_hold = None
    if policy.idle_poll:
        results["idle_poll"], idle_hold = _keep_awake()
    if policy.timer_slack_ns is not None:
        results["timer_slack"], previous_slack = _set_timer_slack(policy.timer_slack_ns)
    if policy.fifo_priority is not None:
        previous_scheduler = os.sched_getscheduler(0)
        previous_priority = os.sched_getparam(0).sched_priority
        results["sched_fifo"] = _set_fifo(policy.fifo_priority)

    steps = tuple(results.get(name, StepResult(name, StepStatus.NOT_REQUESTED)) for name in STEP_NAMES)
    return RealtimeReport(steps, _Previous(
        scheduler=previous_scheduler, sched_priority=previous_priority,
        affinity=previous_affinity, timer_slack_ns=previous_slack, gc_enabled=previous_gc,
        idle_hold=idle_hold))


# -- undo ------------------------------------------------------------------------


def restore_scheduler(policy: int | None = None, priority: int = 0) -> None:
    """Put the calling thread back under ``policy`` (default SCHED_OTHER) at ``priority``.

    Leaving a real-time policy needs no privilege.

    Raises:
        OSError: the kernel refused (e.g. returning *to* SCHED_FIFO without the right).
    """
    os.sched_setscheduler(0, os.SCHED_OTHER if policy is None else policy, os.sched_param(priority))


def unlock_memory() -> None:
    """``munlockall()``: undo ``lock_memory``.

    Raises:
        OSError: munlockall failed (it does not on Linux).
    """
    libc = _load_libc()
    if libc.munlockall() != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def restore_gc(enable: bool = True) -> None:
    """Undo ``freeze_gc``: ``gc.unfreeze()`` (frozen objects rejoin the oldest generation),
    then ``gc.enable()`` unless ``enable`` is False (the collector was off before)."""
    gc.unfreeze()
    if enable:
        gc.enable()


def undo_realtime(report: RealtimeReport) -> None:
    """Undo every step the report says was applied, restoring the state recorded before it.

    Call from the thread that called :func:`apply_realtime` (scheduler,
    affinity and timer slack are per thread).

    Raises:
        OSError: the first step that could not be undone (the remaining ones are still attempted).
    """
    prev = report.previous
    errors: list[OSError] = []
    applied = set(report.applied)
    if "sched_fifo" in applied:
        try:
            restore_scheduler(prev.scheduler, prev.sched_priority)
        except OSError as exc:
            errors.append(exc)
    if "timer_slack" in applied and prev.timer_slack_ns is not None:
        zero = ctypes.c_ulong(0)
        slack = ctypes.c_ulong(prev.timer_slack_ns)
        if _load_libc().prctl(ctypes.c_int(_PR_SET_TIMERSLACK), slack, zero, zero, zero):
            err = ctypes.get_errno()
            errors.append(OSError(err, os.strerror(err)))
    if "cpu_affinity" in applied and prev.affinity is not None:
        try:
            os.sched_setaffinity(0, prev.affinity)
        except OSError as exc:
            errors.append(exc)
    if prev.idle_hold is not None:
        prev.idle_hold.release()
    if "lock_memory" in applied:
        try:
            unlock_memory()
        except OSError as exc:
            errors.append(exc)
    if "freeze_gc" in applied:
        restore_gc(prev.gc_enabled)
    if errors:
        raise errors[0]
