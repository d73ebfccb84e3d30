"""Clocks and the fixed-rate pacer of the control loop.

Only this module reads the system clock, and only :class:`RealtimeClock`
does it: everything else is handed "now" as an integer of nanoseconds, so a
simulated (:class:`LockstepClock`) or scripted (:class:`FakeClock`) time
drops in unchanged (style point 7).

:class:`Pacer` keeps the loop on absolute deadlines ``t0 + k * period_ns``
(it never sleeps "one period"), reads now once per tick after waking, and
when the loop falls behind it skips the missed ticks instead of bursting to
catch up, as ros2_control's node does, serving the tick whose period is in
progress. Overruns are counted and logged at
most once per ``log_interval_s``; lateness statistics are kept in a
fixed-size log-linear histogram so the tick path allocates nothing.

All times are integer nanoseconds of the clock's own timeline
(CLOCK_MONOTONIC for :class:`RealtimeClock`), never wall-clock time.
"""

from __future__ import annotations

import enum
import logging
import time
from array import array
from collections import deque
from collections.abc import Iterable
from typing import Protocol

__all__ = [
    "Clock",
    "Pacing",
    "RealtimeClock",
    "LockstepClock",
    "FakeClock",
    "TickTiming",
    "Pacer",
]

_log = logging.getLogger(__name__)

_NS_PER_S = 1_000_000_000



def _forward(dt_ns: int) -> int:
    """``dt_ns`` when it moves a clock forward (>= 0); ValueError otherwise."""
    if dt_ns < 0:
        raise ValueError(f"dt_ns must be >= 0, got {dt_ns}")
    return dt_ns

class Clock(Protocol):
    """A monotonic time source the loop paces itself against.

    ``now_ns()`` returns the current time, ns, never decreasing.
    ``sleep_until_ns(deadline_ns)`` blocks until ``now_ns() >= deadline_ns``
    (returns at once when the deadline has passed); a real clock may return
    late, never early.
    """

    def now_ns(self) -> int: ...

    def sleep_until_ns(self, deadline_ns: int) -> None: ...


class Pacing(enum.StrEnum):
    """How :class:`RealtimeClock` waits for a deadline."""

    SLEEP = "sleep"
    """``time.sleep`` for the whole wait: cheapest, woken late by the timer slack and scheduler."""
    SPIN = "spin"
    """Sleep until ``deadline - spin_margin_ns``, then busy-wait: tighter, burns one CPU for the margin."""


class RealtimeClock:
    """The system's CLOCK_MONOTONIC (``time.monotonic_ns``), the one reader of the system clock.

    Args:
        pacing: ``"sleep"`` or ``"spin"`` (see :class:`Pacing`).
        spin_margin_ns: with ``"spin"``, how long before the deadline the
            sleep ends and the busy-wait begins, ns (>= 0).

    Raises:
        ValueError: unknown pacing (the message lists the valid ones) or a
            negative margin.

    No I/O and no clock read in the constructor. ``sleep_until_ns`` blocks
    the calling thread; it never returns before the deadline.
    """

    __slots__ = ("_pacing", "_spin_margin_ns")

    def __init__(self, pacing: Pacing | str = Pacing.SLEEP, spin_margin_ns: int = 200_000) -> None:
        try:
            self._pacing = Pacing(pacing)
        except ValueError:
            valid = ", ".join(p.value for p in Pacing)
            raise ValueError(f"pacing must be one of {valid}, got {pacing!r}") from None
        if int(spin_margin_ns) < 0:
            raise ValueError(f"spin_margin_ns must be >= 0, got {spin_margin_ns}")
        self._spin_margin_ns = int(spin_margin_ns)

    @property
    def pacing(self) -> Pacing:
        return self._pacing

    @property
    def spin_margin_ns(self) -> int:
        return self._spin_margin_ns

    def now_ns(self) -> int:
        """CLOCK_MONOTONIC, ns (arbitrary epoch; comparable only within this boot)."""
        return time.monotonic_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Block until CLOCK_MONOTONIC reaches ``deadline_ns``; return at once if it has.

        ``time.sleep`` is called again for any remainder, so an early wake-up
        (a signal, a coarse timer) never shortens the wait.
        """
        if self._pacing is Pacing.SLEEP:
            remaining_ns = deadline_ns - time.monotonic_ns()
            while remaining_ns > 0:
                time.sleep(remaining_ns * 1e-9)
                remaining_ns = deadline_ns - time.monotonic_ns()
            return
        coarse_ns = deadline_ns - self._spin_margin_ns
        remaining_ns = coarse_ns - time.monotonic_ns()
        if remaining_ns > 0:
            time.sleep(remaining_ns * 1e-9)
        # time.sleep(0) gives up the GIL on every turn: a busy-wait that kept it
        # held the control socket's and the BLE thread's requests off for the
        # interpreter's switch interval (5 ms), replies then took 8-13 ms
        while time.monotonic_ns() < deadline_ns:
            time.sleep(0)

    def __repr__(self) -> str:
        return f"RealtimeClock(pacing={self._pacing.value!r}, spin_margin_ns={self._spin_margin_ns})"


class LockstepClock:
    """Simulated time that moves only when the loop waits: deterministic, as fast as possible.

    ``sleep_until_ns(d)`` sets now to ``d`` at once (a deadline in the past
    leaves now unchanged: time never runs backwards). Nothing here reads the
    system clock or sleeps, so a run is bit-identical however busy the
    machine is. Used by tests, replay and the demo.

    Args:
        start_ns: the initial simulated time, ns.
    """

    __slots__ = ("_now_ns",)

    def __init__(self, start_ns: int = 0) -> None:
        self._now_ns = int(start_ns)

    def now_ns(self) -> int:
        """The simulated time, ns."""
        return self._now_ns

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Jump to ``deadline_ns`` if it is ahead; never blocks."""
        if deadline_ns > self._now_ns:
            self._now_ns = deadline_ns

    def advance_ns(self, dt_ns: int) -> None:
        """Move simulated time forward by ``dt_ns`` >= 0 (e.g. to model a slow tick);
        ValueError for ``dt_ns`` < 0."""
        self._now_ns += _forward(dt_ns)

    def __repr__(self) -> str:
        return f"LockstepClock(now_ns={self._now_ns})"


class FakeClock:
    """A scripted clock for tests: now is what the test sets; sleeps are recorded.

    ``sleep_until_ns(d)`` appends ``d`` to :attr:`sleeps` (when ``record``),
    then sets now to ``max(now, d) + lateness``, where ``lateness`` is the
    next value of the injected lateness sequence (0 once it is used up). A
    test models a slow tick body with :meth:`advance_ns` between waits and an
    oversleeping OS with a lateness value.

    Args:
        start_ns: initial time, ns.
        lateness_ns: oversleep of each successive ``sleep_until_ns`` call, ns (each >= 0).
        record: keep the deadlines in :attr:`sleeps` (turn off for allocation tests).

    Raises:
        ValueError: a negative lateness.
    """

    def __init__(self, start_ns: int = 0, lateness_ns: Iterable[int] = (), *, record: bool = True) -> None:
        self.t_ns: int = int(start_ns)
        """The current time, ns; tests may assign it directly."""
        self.sleeps: list[int] = []
        """Every deadline passed to :meth:`sleep_until_ns`, in call order (when recording)."""
        self._record = record
        self._lateness: deque[int] = deque()
        self.push_lateness(*lateness_ns)

    def now_ns(self) -> int:
        return self.t_ns

    def set_ns(self, t_ns: int) -> None:
        """Set now to ``t_ns`` (any value: tests may model a misbehaving clock)."""
        self.t_ns = int(t_ns)

    def advance_ns(self, dt_ns: int) -> None:
        """Move now forward by ``dt_ns`` >= 0; ValueError for ``dt_ns`` < 0."""
        self.t_ns += _forward(dt_ns)

    def push_lateness(self, *lateness_ns: int) -> None:
        """Queue oversleeps for the next ``sleep_until_ns`` calls, ns (each >= 0).

        Raises:
            ValueError: a negative value.
        """
        for value in lateness_ns:
            if value < 0:
                raise ValueError(f"lateness must be >= 0 ns, got {value}")
            self._lateness.append(int(value))

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Record the call and jump to the deadline plus the next injected lateness; never blocks."""
        if self._record:
            self.sleeps.append(deadline_ns)
        late_ns = self._lateness.popleft() if self._lateness else 0
        self.t_ns = max(self.t_ns, deadline_ns) + late_ns


class TickTiming:
    """Timing of one tick, as :meth:`Pacer.wait` returns it.

    One instance per :class:`Pacer`, overwritten in place every tick (no
    allocation): copy the fields you keep beyond the tick.

    Attributes:
        k: tick index, 0 for the first; the tick's deadline is
            ``t0 + k * period_ns``. Advances by ``skipped + 1`` each tick.
        deadline_ns: ``t0 + k * period_ns``, ns: the latest deadline that had
            passed when the loop woke.
        now_ns: the clock, read once after waking, ns; the time the tick uses.
        lateness_ns: ``now_ns - deadline_ns``, ns; in [0, period) with a
            well-behaved clock, since longer delays become skipped ticks.
        dt_ns: ``now_ns`` minus the previous tick's ``now_ns``, ns; 0 on the
            first tick (as libfranka's first duration).
        skipped: ticks skipped between the previous tick and this one.
    """

    __slots__ = ("k", "deadline_ns", "now_ns", "lateness_ns", "dt_ns", "skipped")

    def __init__(self) -> None:
        self.k = -1
        self.deadline_ns = 0
        self.now_ns = 0
        self.lateness_ns = 0
        self.dt_ns = 0
        self.skipped = 0

    def __repr__(self) -> str:
        return (f"TickTiming(k={self.k}, deadline_ns={self.deadline_ns}, now_ns={self.now_ns}, "
                f"lateness_ns={self.lateness_ns}, dt_ns={self.dt_ns}, skipped={self.skipped})")


# Lateness histogram: log-linear buckets in the manner of HdrHistogram.
# Values below 2 * _SUB ns have one bucket each; above, every power-of-two
# range [2^e, 2^(e+1)) is split into _SUB equal buckets, so a bucket is at
# most 1/_SUB (0.8 %) of its value wide. Values beyond 2^_MAX_BITS ns
# (about 73 min) share the last bucket; the exact maximum is kept apart.
_SUB_BITS = 7
_SUB = 1 << _SUB_BITS
_MAX_BITS = 42
_N_BUCKETS = 2 * _SUB + (_MAX_BITS - _SUB_BITS - 1) * _SUB


def _bucket_index(value_ns: int) -> int:
    if value_ns < 2 * _SUB:
        return value_ns if value_ns > 0 else 0
    shift = value_ns.bit_length() - (_SUB_BITS + 1)
    index = 2 * _SUB + (shift - 1) * _SUB + ((value_ns >> shift) - _SUB)
    return index if index < _N_BUCKETS else _N_BUCKETS - 1


def _bucket_bounds(index: int) -> tuple[int, int]:
    """Lowest value and width of a bucket, ns."""
    if index < 2 * _SUB:
        return index, 1
    j = index - 2 * _SUB
    shift = j // _SUB + 1
    return (j % _SUB + _SUB) << shift, 1 << shift


class Pacer:
    """Paces a loop on absolute deadlines ``t0 + k * period_ns`` of a :class:`Clock`.

    Lifecycle: construct (no clock read), :meth:`start` (reads the clock
    unless ``t0_ns`` is given; may be called again to restart, which resets
    the counters), then :meth:`wait` once per tick.

    Each :meth:`wait` sleeps until the deadline of tick ``k`` and reads the
    clock once. Overruns: if the loop wakes ``s`` periods or more after that
    deadline (the OS woke it late, or the previous tick's body ran past the
    deadline, in which case the sleep returns at once), the later deadlines
    up to now have passed too. The tick is then served as the latest passed
    one, ``k + floor(s)``: ``floor(s)`` ticks are skipped (``k`` jumps), the
    event is counted in :attr:`overruns` and the ticks in
    :attr:`missed_ticks`, and the next wait goes to the first deadline still
    in the future. Missed ticks are never run back to back to catch up. So a
    wake-up 3.5 periods after the deadline waited for skips exactly 3 ticks
    and serves the tick whose period is in progress, 0.5 period late; a tick
    that is merely late by less than a period is served, not skipped.

    Statistics (:meth:`stats`) cost a few integer operations per tick and no
    allocation; overruns are summarised in one WARNING line at most every
    ``log_interval_s`` of the clock's time.

    Args:
        clock: the time source (:class:`RealtimeClock`, :class:`LockstepClock`, ...).
        period_ns: tick period, ns (> 0); 1_000_000 for 1 kHz.
        log_interval_s: minimum time between two overrun log lines, s (> 0).

    Raises:
        ValueError: a non-positive period or log interval.
    """

    def __init__(self, clock: Clock, period_ns: int, *, log_interval_s: float = 1.0) -> None:
        if int(period_ns) <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        if not log_interval_s > 0:
            raise ValueError(f"log_interval_s must be > 0, got {log_interval_s}")
        self._clock = clock
        self._period_ns = int(period_ns)
        self._log_interval_ns = int(round(log_interval_s * _NS_PER_S))
        self._timing = TickTiming()
        self._hist = array("q", bytes(8 * _N_BUCKETS))
        self._started = False
        self._t0_ns = 0
        self._k_next = 0
        self._reset_counters()

    def _reset_counters(self) -> None:
        self._prev_now_ns = self._ticks = self._overruns = self._missed = 0
        self._streak = self._max_streak = 0
        self._late_sum_ns = self._late_max_ns = self._late_min_ns = 0
        self._stall_max_ns = 0
        for i in range(_N_BUCKETS):
            self._hist[i] = 0
        # Overruns not yet reported by the throttled log line.
        self._pending_overruns = self._pending_missed = self._pending_worst_ns = 0
        self._last_log_ns = 0

    # -- lifecycle --------------------------------------------------------

    def start(self, t0_ns: int | None = None) -> None:
        """Set the deadline grid's origin and reset the counters.

        Args:
            t0_ns: deadline of tick 0, ns of the clock; ``None`` reads the
                clock, so the first :meth:`wait` returns at once.
        """
        self._t0_ns = self._clock.now_ns() if t0_ns is None else int(t0_ns)
        self._k_next = 0
        self._reset_counters()
        # The first overrun is reported at once; later ones at most once per interval.
        self._last_log_ns = self._t0_ns - self._log_interval_ns
        self._started = True

    def wait(self) -> TickTiming:
        """Block until the next tick's deadline, read the clock once, describe the tick.

        Blocks as the clock's ``sleep_until_ns`` does (not at all for the
        lockstep and fake clocks; returns at once when the deadline passed).

        Returns:
            The pacer's :class:`TickTiming`, updated in place (the same
            object every call).

        Raises:
            RuntimeError: before :meth:`start`.
        """
        if not self._started:
            raise RuntimeError("Pacer.wait() called before start()")
        clock = self._clock
        period_ns = self._period_ns
        k = self._k_next
        deadline_ns = self._t0_ns + k * period_ns
        clock.sleep_until_ns(deadline_ns)
        now_ns = clock.now_ns()
        behind_ns = now_ns - deadline_ns
        skipped = 0
        if behind_ns >= period_ns:
            # Later deadlines have passed too: serve the latest of them now and
            # skip the ones before it; never run the missed ticks back to back.
            skipped = behind_ns // period_ns
            k += skipped
            deadline_ns += skipped * period_ns
            self._overruns += 1
            self._missed += skipped
            self._pending_overruns += 1
            self._pending_missed += skipped
            if behind_ns > self._pending_worst_ns:
                self._pending_worst_ns = behind_ns
        if behind_ns > self._stall_max_ns:
            self._stall_max_ns = behind_ns
        lateness_ns = now_ns - deadline_ns

        timing = self._timing
        timing.k = k
        timing.deadline_ns = deadline_ns
        timing.now_ns = now_ns
        timing.lateness_ns = lateness_ns
        timing.dt_ns = now_ns - self._prev_now_ns if self._ticks else 0
        timing.skipped = skipped
        self._prev_now_ns = now_ns
        self._k_next = k + 1

        if skipped:
            self._streak += 1
            if self._streak > self._max_streak:
                self._max_streak = self._streak
        else:
            self._streak = 0
        if self._ticks == 0 or lateness_ns > self._late_max_ns:
            self._late_max_ns = lateness_ns
        if self._ticks == 0 or lateness_ns < self._late_min_ns:
            self._late_min_ns = lateness_ns
        self._ticks += 1
        self._late_sum_ns += lateness_ns
        self._hist[_bucket_index(lateness_ns)] += 1

        if self._pending_overruns and now_ns - self._last_log_ns >= self._log_interval_ns:
            self._log_overruns(now_ns)
        return timing

    def flush_overrun_log(self) -> None:
        """Log overruns not yet reported, regardless of the interval (call when the loop stops)."""
        if self._pending_overruns:
            self._log_overruns(self._prev_now_ns)

    def _log_overruns(self, now_ns: int) -> None:
        since_s = (now_ns - self._last_log_ns) / _NS_PER_S
        _log.warning(
            "loop overrun: %d overrun(s), %d missed tick(s) of %.3f ms in the last %.3f s "
            "(worst %.3f ms behind); total %d overrun(s), %d missed tick(s)",
            self._pending_overruns, self._pending_missed, self._period_ns / 1e6, since_s,
            self._pending_worst_ns / 1e6, self._overruns, self._missed,
        )
        self._pending_overruns = 0
        self._pending_missed = 0
        self._pending_worst_ns = 0
        self._last_log_ns = now_ns

    # -- counters and statistics -------------------------------------------

    @property
    def clock(self) -> Clock:
        return self._clock

    @property
    def period_ns(self) -> int:
        return self._period_ns

    @property
    def t0_ns(self) -> int:
        """Deadline of tick 0, ns (valid after :meth:`start`)."""
        return self._t0_ns

    @property
    def timing(self) -> TickTiming:
        """The :class:`TickTiming` of the latest tick (the object :meth:`wait` returns)."""
        return self._timing

    @property
    def ticks(self) -> int:
        """Ticks run since :meth:`start`."""
        return self._ticks

    @property
    def overruns(self) -> int:
        """Overrun events: waits that found one or more deadlines already past."""
        return self._overruns

    @property
    def missed_ticks(self) -> int:
        """Ticks skipped in total."""
        return self._missed

    @property
    def overrun_streak(self) -> int:
        """Consecutive latest ticks that each followed skipped ones (0 when the last tick was on time)."""
        return self._streak

    def lateness_percentile_ns(self, q: float) -> int:
        """Lateness percentile ``q`` in [0, 100] over all ticks since start, ns.

        Exact below 256 ns, otherwise within 0.8 % (histogram bucket width),
        and never above the exact maximum. Negative lateness counts as 0.
        Walks the histogram: for reports, not for the tick path.

        Raises:
            ValueError: ``q`` outside [0, 100]; no tick yet.
        """
        if not 0.0 <= q <= 100.0:
            raise ValueError(f"percentile must be in [0, 100], got {q}")
        if self._ticks == 0:
            raise ValueError("no ticks recorded")
        # rank = ceil(q / 100 * n) in integers, q to 0.001.
        rank = max(1, -(-(round(q * 1000) * self._ticks) // 100_000))
        seen = 0
        for index, count in enumerate(self._hist):
            seen += count
            if seen >= rank:
                low_ns, width_ns = _bucket_bounds(index)
                value_ns = low_ns + (width_ns - 1) // 2
                return max(0, min(value_ns, self._late_max_ns))
        return max(0, self._late_max_ns)

    @property
    def max_overrun_streak(self) -> int:
        """Longest run of consecutive ticks that each followed skipped ones."""
        return self._max_streak

    def stats(self) -> dict[str, float | int]:
        """Counters and lateness statistics since :meth:`start`.

        Keys: ``period_ns``, ``ticks``, ``overruns``, ``missed_ticks``,
        ``missed_fraction`` (missed / (ticks + missed)), ``max_overrun_streak``,
        ``stall_max_ns`` (largest wake-up delay after the deadline waited
        for, skipped periods included: the worst stall),
        ``lateness_min_ns``, ``lateness_mean_ns``, ``lateness_max_ns`` (exact),
        ``lateness_p50_ns``, ``lateness_p99_ns``, ``lateness_p999_ns``
        (histogram, see :meth:`lateness_percentile_ns`). Lateness keys are
        0 before the first tick.
        """
        n = self._ticks
        out: dict[str, float | int] = {
            "period_ns": self._period_ns,
            "ticks": n,
            "overruns": self._overruns,
            "missed_ticks": self._missed,
            "missed_fraction": self._missed / (n + self._missed) if n + self._missed else 0.0,
            "max_overrun_streak": self._max_streak,
            "stall_max_ns": self._stall_max_ns,
            "lateness_min_ns": self._late_min_ns,
            "lateness_mean_ns": self._late_sum_ns / n if n else 0.0,
            "lateness_max_ns": self._late_max_ns,
        }
        for key, q in (("lateness_p50_ns", 50.0), ("lateness_p99_ns", 99.0), ("lateness_p999_ns", 99.9)):
            out[key] = self.lateness_percentile_ns(q) if n else 0
        return out
