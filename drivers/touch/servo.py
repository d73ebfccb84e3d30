"""The ctypes side of the Touch's servo tick in C (``servo_shim.c``, built as ``_servo``).

:class:`ServoShim` owns one servo context: the C callback's address to hand to
``hdScheduleAsynchronous``, and the functions the control thread uses on it
(set-up, command, stop, state, fault, counters, waiting for a tick). The
extension is imported (which builds nothing: it is compiled at install) and
loaded a second time with ``ctypes.CDLL(module.__file__)``: the loader returns
the same image, and ctypes releases the GIL during every call, so no call here
can hold the servo callback off (the callback itself takes no GIL at all).

The tick's contract (one frame per tick, what torque is applied, how errors
and the command timeout act) is in ``servo_shim.c``'s header comment and in
:mod:`reflexd.drivers.touch.arm`.
"""

from __future__ import annotations

import ctypes
import importlib
from ctypes import POINTER, c_double, c_int, c_int32, c_int64, c_uint, c_uint32, c_uint64, c_void_p
from dataclasses import dataclass

__all__ = ["ServoShim", "ServoCounters", "ServoFault", "RawState", "FAULT_HD", "FAULT_INTERNAL",
           "INTERNAL_NOT_SET_UP", "load_shim"]

#: fault kinds of :meth:`ServoShim.take_fault`
FAULT_HD = 1
FAULT_INTERNAL = 2
#: internal fault codes
INTERNAL_NOT_SET_UP = 1


class RawState(ctypes.Structure):
    """The state the callback publishes every tick (``rx_state`` in the C source)."""

    _fields_ = [("stamp_ns", c_int64), ("q", c_double * 3), ("qd", c_double * 3), ("gimbal", c_double * 3),
                ("tau_mnm", c_double * 3), ("rate_hz", c_double), ("buttons", c_int32),
                ("expired", c_int32), ("tick", c_uint64)]


class _RawCounters(ctypes.Structure):
    _fields_ = [("ticks", c_uint64), ("expired_ticks", c_uint64), ("expiries", c_uint64),
                ("torn_commands", c_uint64), ("errors", c_uint64), ("dropped_faults", c_uint64),
                ("command_stamp_ns", c_int64), ("timeout_ns", c_int64)]


@dataclass(frozen=True)
class ServoCounters:
    """What the servo callback has counted since the arm opened.

    Attributes:
        ticks: servo ticks run.
        expired_ticks: ticks that applied zero because the latest command was
            older than the command timeout (a recorded, non-fatal condition).
        expiries: times the command went from fresh to expired.
        torn_commands: ticks that applied zero because the command was being
            written all through the callback's attempts to read it.
        errors: HD errors popped in servo ticks.
        dropped_faults: faults latched while an earlier one was still unread
            (counted, not raised).
        command_stamp_ns: CLOCK_MONOTONIC stamp of the latest command, ns (0: none).
        command_timeout_ns: the command timeout in force, ns.
    """

    ticks: int
    expired_ticks: int
    expiries: int
    torn_commands: int
    errors: int
    dropped_faults: int
    command_stamp_ns: int
    command_timeout_ns: int


@dataclass(frozen=True)
class ServoFault:
    """A fault the callback latched: ``kind`` (FAULT_HD: ``code`` is the HD error
    code; FAULT_INTERNAL: one of the INTERNAL_* codes), the vendor's internal
    code and whether the servo stopped after it."""

    kind: int
    code: int
    internal_code: int
    fatal: bool


_FUNCTIONS = {
    "rxservo_new": (c_void_p, ()),
    "rxservo_free": (None, (c_void_p,)),
    "rxservo_callback": (c_void_p, ()),
    "rxservo_tick": (c_uint, (c_void_p,)),
    "rxservo_setup": (c_int, (c_void_p, c_uint, c_void_p, c_void_p, c_void_p, c_void_p, c_void_p,
                              c_void_p, c_void_p, c_int64, c_double, c_double)),
    "rxservo_command": (c_int64, (c_void_p, c_double, c_double, c_double)),
    "rxservo_stop": (None, (c_void_p,)),
    "rxservo_done": (c_int, (c_void_p,)),
    "rxservo_tick_seq": (c_uint32, (c_void_p,)),
    "rxservo_wait": (None, (c_void_p, c_uint32, c_int64)),
    "rxservo_wake": (None, (c_void_p,)),
    "rxservo_read_state": (c_int, (c_void_p, POINTER(RawState))),
    "rxservo_fault_pending": (c_int, (c_void_p,)),
    "rxservo_take_fault": (c_int, (c_void_p, POINTER(c_uint), POINTER(c_int), POINTER(c_int))),
    "rxservo_counters": (None, (c_void_p, POINTER(_RawCounters))),
    "rxservo_state_size": (ctypes.c_size_t, ()),
    "rxservo_counters_size": (ctypes.c_size_t, ()),
}

_cdll: ctypes.CDLL | None = None


def load_shim() -> ctypes.CDLL:
    """The extension's image through ctypes, its functions declared (loaded once).

    Raises ImportError when the extension was not built (the package was not
    installed with ``pip install``), RuntimeError when the structures here and
    in the C source disagree.
    """
    global _cdll
    if _cdll is None:
        module = importlib.import_module("reflexd.drivers.touch._servo")
        cdll = ctypes.CDLL(module.__file__)
        for name, (restype, argtypes) in _FUNCTIONS.items():
            fn = getattr(cdll, name)
            fn.restype, fn.argtypes = restype, list(argtypes)
        if (cdll.rxservo_state_size() != ctypes.sizeof(RawState)
                or cdll.rxservo_counters_size() != ctypes.sizeof(_RawCounters)):
            raise RuntimeError(f"{module.__file__}: its structures do not match reflexd.drivers.touch.servo "
                               "(a stale build: reinstall the package)")
        _cdll = cdll
    return _cdll


def _address(fn: object) -> int:
    """The C address of a ctypes function."""
    value = ctypes.cast(fn, c_void_p).value
    if not value:
        raise ValueError(f"no address for {fn!r}")
    return value


class ServoShim:
    """One servo context of the C shim (module docstring). Not thread-safe by itself
    except where a method says so; the arm calls it from its control thread.

    The context is freed only by :meth:`free`, which the owner calls once the
    callback can no longer run (unscheduled and the scheduler stopped).
    """

    def __init__(self) -> None:
        self._c = load_shim()
        self._ctx = self._c.rxservo_new()
        if not self._ctx:
            raise MemoryError("rxservo_new failed")

    @property
    def context(self) -> int:
        """The context's address: the ``user`` pointer of the scheduled callback."""
        return int(self._ctx)

    @property
    def callback_address(self) -> int:
        """The address of ``rxservo_tick``, for ``hdScheduleAsynchronous``."""
        return int(self._c.rxservo_callback())

    def setup(self, lib: object, handle: int, timeout_ns: int, period_s: float,
              filter_hz: float | None) -> None:
        """Reset the context for a run on ``lib`` (an HDLibrary) and device ``handle``.

        ``timeout_ns``: the command timeout; ``period_s``: the servo period;
        ``filter_hz``: the velocity low-pass cut-off (None: raw). Call before
        scheduling the callback. Raises ValueError if the shim refuses.
        """
        fns = [_address(getattr(lib, n)) for n in ("hdBeginFrame", "hdEndFrame", "hdGetDoublev",
                                                    "hdGetIntegerv", "hdSetDoublev", "hdGetError",
                                                    "hdDisable")]
        rc = self._c.rxservo_setup(self._ctx, handle, *fns, int(timeout_ns), float(period_s),
                                   0.0 if filter_hz is None else float(filter_hz))
        if rc != 0:
            raise ValueError(f"the servo shim refused its set-up (timeout {timeout_ns} ns, "
                             f"period {period_s} s)")

    def command(self, t1_mnm: float, t2_mnm: float, t3_mnm: float) -> int:
        """Store a joint-torque command, mN m, stamped now (CLOCK_MONOTONIC); returns
        the stamp. Zero is stored while a fault is pending. Any thread."""
        return int(self._c.rxservo_command(self._ctx, t1_mnm, t2_mnm, t3_mnm))

    def stop(self) -> None:
        """Ask the callback for one zero frame and DONE. Any thread."""
        self._c.rxservo_stop(self._ctx)

    def done(self) -> bool:
        """The callback has returned DONE. Any thread."""
        return bool(self._c.rxservo_done(self._ctx))

    def tick_seq(self) -> int:
        """A number that changes after every tick (and at DONE, stop, wake). Any thread."""
        return int(self._c.rxservo_tick_seq(self._ctx))

    def wait(self, seq: int, timeout_ns: int) -> None:
        """Block until :meth:`tick_seq` differs from ``seq`` or ``timeout_ns`` has
        passed; may return early. Any thread (the GIL is released)."""
        self._c.rxservo_wait(self._ctx, seq, int(timeout_ns))

    def wake(self) -> None:
        """Wake every :meth:`wait`. Any thread."""
        self._c.rxservo_wake(self._ctx)

    def read_state(self) -> RawState | None:
        """A copy of the latest published state, or None before the first tick.
        Retries until a consistent copy is made. Any thread."""
        st = RawState()
        while not self._c.rxservo_read_state(self._ctx, ctypes.byref(st)):
            pass
        return st if st.tick > 0 else None

    def fault_pending(self) -> bool:
        return bool(self._c.rxservo_fault_pending(self._ctx))

    def take_fault(self) -> ServoFault | None:
        """The latched fault, taken (the callback may latch the next one), or None."""
        code, internal, fatal = c_uint(0), c_int(0), c_int(0)
        kind = self._c.rxservo_take_fault(self._ctx, ctypes.byref(code), ctypes.byref(internal),
                                          ctypes.byref(fatal))
        if kind == 0:
            return None
        return ServoFault(int(kind), int(code.value), int(internal.value), bool(fatal.value))

    def counters(self) -> ServoCounters:
        """The callback's counters (:class:`ServoCounters`). Any thread."""
        c = _RawCounters()
        self._c.rxservo_counters(self._ctx, ctypes.byref(c))
        return ServoCounters(int(c.ticks), int(c.expired_ticks), int(c.expiries), int(c.torn_commands),
                             int(c.errors), int(c.dropped_faults), int(c.command_stamp_ns),
                             int(c.timeout_ns))

    def tick_now(self) -> int:
        """Run the callback once in this thread (tests of the shim alone)."""
        return int(self._c.rxservo_tick(self._ctx))

    def free(self) -> None:
        """Free the context (only once the callback can no longer run); idempotent."""
        if self._ctx:
            self._c.rxservo_free(self._ctx)
            self._ctx = None
