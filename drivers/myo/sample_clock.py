"""Nominal 200 Hz sample clock for a stream without timestamps (pure; no clock reads).

The MYO's EMG payload carries neither a timestamp nor a sequence number.
The host knows only when each notification arrived, and BLE delivers
notifications in bursts, one burst per connection interval (7.5-50 ms), so
arrival times scatter by up to a connection interval although the armband
samples on a steady 200 Hz grid. :class:`SampleClock` rebuilds that grid: the
k-th received-or-lost sample gets the stamp

    stamp_k = anchor + k * period_ns

and a notification of n samples advances k by n. Every notification implies an
anchor ``arrival - k_last * period`` (``k_last`` its newest sample); arrivals
are late by a latency that is never negative, so the *lower envelope* of the
implied anchors is the grid itself (plus the smallest latency). The envelope
is their minimum over a window of the arrivals of the last ``window_ns``
(160 ms); a window is *full* when it spans ``window_ns`` and holds at least
``min_bursts`` distinct arrival times (bursts more than ``burst_gap_ns``
apart). The anchor follows the envelope:

* acquisition: until the first full window after (re)anchoring it jumps down
  to the lowest implied anchor seen, at most ``period/2`` a notification so
  that stamps keep strictly increasing;
* tracking: afterwards it moves toward the envelope by at most ``slew_up_ppm``
  (later) or ``slew_down_ppm`` (earlier) of the elapsed time (the armband's
  crystal is off by up to about 100 ppm), so bursts never jitter the stamps;
  an envelope earlier than the anchor by more than ``jump_ns`` is followed
  fast (again at most ``period/2`` a notification). Stamps may therefore run
  ahead of the arrivals by up to about ``jump_ns``.

Loss (never negative). ``residual = implied - anchor`` grows by one period per
sample that never arrived. Late notifications alone raise some residuals,
never all of several bursts: each connection event delivers a fresh
notification, and a host stall (the event loop starved, then the backlog
handled at once) is one burst, followed by ordinary ones. So loss is read
from the envelope only: when even the *minimum* residual over a full window
exceeds 0.8 of a notification period, the envelope has moved by the lost
notifications (rounded to whole ones). They are added to the counter k (later
stamps stay on the grid) and reported. Detection takes one window;
notifications in between are stamped early by the missing time. When losses
come faster than one per window, up to two windows' worth stay pending (the
long-run count is right).
This is what "received samples against elapsed time x 200" means here, with
the elapsed time read from the arrivals' envelope instead of single arrivals.

Crystal drift and commensurate intervals. When the connection interval is a
multiple of the notification period (BlueZ's 30 or 50 ms), every burst holds
the same number of notifications and the envelope does not move with drift at
all; an armband slower than nominal by p ppm instead delivers one notification
fewer every ``1 / (100 * p * 1e-6)`` s (100 s at 100 ppm). That is exactly
what a lost notification looks like, and it is counted as one (2 samples per
100 s at 100 ppm); a faster armband's extra notification moves the envelope
one notification earlier, which the fast path follows.

Re-anchoring. After :meth:`SampleClock.reset` (a reconnect: the armband
restarted its stream) the next arrival anchors the grid again; an envelope
that moved by more than ``reanchor_gap_ns`` (a silence while connected)
anchors it on the newest arrival. The outage is not counted as lost (what the
armband did meanwhile is unknown), the counter k continues and stamps keep
increasing. :attr:`SampleClock.reanchors` counts these.

:class:`TimelineMap` maps stamps from the backend's monotonic clock onto a
caller's clock (module docstring of :mod:`reflexd.drivers.myo.emg`).

Threads: neither class is thread-safe; each is driven by one thread.
"""

from __future__ import annotations

from collections import deque

__all__ = ["SampleClock", "TimelineMap", "DEFAULT_PERIOD_NS"]

#: 200 Hz.
DEFAULT_PERIOD_NS = 5_000_000
_ENVELOPE_THRESHOLD = 0.8


class SampleClock:
    """Nominal sample clock anchored to host arrival times (module docstring).

    Args:
        period_ns: nominal sample period, ns (5 ms at 200 Hz).
        window_ns: arrival time the envelope window spans, ns; at least 3 BLE connection intervals.
        min_bursts: distinct arrival times a full window holds at least.
        burst_gap_ns: arrivals further apart than this are different bursts, ns.
        reanchor_gap_ns: an envelope shift larger than this re-anchors instead of counting loss, ns.
        slew_up_ppm: largest rate at which the anchor tracks a later envelope, ppm of elapsed time.
        slew_down_ppm: the same toward an earlier envelope, ppm.
        jump_ns: an envelope earlier than the anchor by more than this is followed fast, ns.

    Raises:
        ValueError: a parameter out of range (named in the message).
    """

    def __init__(self, period_ns: int = DEFAULT_PERIOD_NS, *, window_ns: int = 160_000_000,
                 min_bursts: int = 3, burst_gap_ns: int = 2_000_000, reanchor_gap_ns: int = 1_000_000_000,
                 slew_up_ppm: float = 300.0, slew_down_ppm: float = 1000.0,
                 jump_ns: int = DEFAULT_PERIOD_NS) -> None:
        checks = {"period_ns": period_ns > 0, "window_ns": window_ns > 0, "min_bursts": min_bursts >= 1,
                  "burst_gap_ns": 0 <= burst_gap_ns < window_ns,
                  "reanchor_gap_ns": reanchor_gap_ns > 2 * period_ns,
                  "slew_up_ppm": 0.0 <= slew_up_ppm < 1e5, "slew_down_ppm": 0.0 <= slew_down_ppm < 1e5,
                  "jump_ns": jump_ns > 0}
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"SampleClock {name} out of range: {locals()[name]!r}")
        self.period_ns = int(period_ns)
        self.window_ns = int(window_ns)
        self.min_bursts = int(min_bursts)
        self.burst_gap_ns = int(burst_gap_ns)
        self.reanchor_gap_ns = int(reanchor_gap_ns)
        self.slew_up_ppm = float(slew_up_ppm)
        self.slew_down_ppm = float(slew_down_ppm)
        self.jump_ns = int(jump_ns)
        self._anchor: int | None = None
        self._k = 0
        self._acquiring = True
        # One entry per burst: (its latest arrival, its lowest implied anchor).
        self._window: deque[tuple[int, int]] = deque()
        self._window_start = 0
        self._last_arrival: int | None = None
        self._last_stamp: int | None = None
        #: samples received (stamped) so far.
        self.received = 0
        #: samples detected lost so far.
        self.lost = 0
        #: times the grid was anchored again after a reset or a long silence.
        self.reanchors = 0

    @property
    def next_index(self) -> int:
        """Index k of the next sample (received + lost since the first arrival)."""
        return self._k

    @property
    def anchor_ns(self) -> int | None:
        """Stamp of sample index 0 on the arrival clock, or None before the first arrival."""
        return self._anchor

    def reset(self) -> None:
        """Re-anchor on the next arrival (after a reconnect); counters and k are kept."""
        if self._anchor is not None:
            self._anchor = None
            self.reanchors += 1

    def on_notification(self, arrival_ns: int, n: int = 2) -> tuple[int, int]:
        """Account one notification of ``n`` samples that arrived at ``arrival_ns``.

        Returns:
            (stamp of its first sample in ns on the arrival clock — the others
            follow one period apart —, samples detected lost just before it, >= 0).

        Raises:
            ValueError: ``n`` < 1.
        """
        if n < 1:
            raise ValueError(f"a notification carries at least 1 sample, got n={n}")
        period = self.period_ns
        arrival = int(arrival_ns)
        if self._last_arrival is not None and arrival < self._last_arrival:
            arrival = self._last_arrival  # host stamps do not go back; guard anyway
        k_first = self._k
        implied = arrival - (k_first + n - 1) * period
        lost = 0
        if self._anchor is None:
            self._anchor_at(implied, k_first, arrival)
        else:
            full = self._push(arrival, implied)
            shift = max(0, self._envelope() - self._anchor) if full and not self._acquiring else 0
            if shift > self.reanchor_gap_ns:
                self.reanchors += 1
                self._anchor_at(implied, k_first, arrival)
            else:
                if shift >= _ENVELOPE_THRESHOLD * n * period:
                    lost = n * int(shift / (n * period) + (1.0 - _ENVELOPE_THRESHOLD))
                    self._k += lost
                    k_first += lost
                    implied -= lost * period
                    self.lost += lost
                    self._restart_window(arrival, implied)
                self._follow(implied, arrival, full)
        self._k += n
        self.received += n
        self._last_arrival = arrival
        first = self._anchor + k_first * period
        self._last_stamp = first + (n - 1) * period
        return first, lost

    # ----------------------------------------------------------- internals
    def _anchor_at(self, implied: int, k_first: int, arrival: int) -> None:
        anchor = implied
        if self._last_stamp is not None:
            # Stamps keep increasing across a re-anchor (the grid only moves forward).
            anchor = max(anchor, self._last_stamp + self.period_ns - k_first * self.period_ns)
        self._anchor = anchor
        self._acquiring = True
        self._restart_window(arrival, implied)

    def _restart_window(self, arrival: int, implied: int) -> None:
        self._window.clear()
        self._window.append((arrival, implied))
        self._window_start = arrival

    def _push(self, arrival: int, implied: int) -> bool:
        """Add an arrival, drop bursts older than the window; True when the window is full."""
        w = self._window
        if w and arrival - w[-1][0] <= self.burst_gap_ns:
            w[-1] = (arrival, min(w[-1][1], implied))  # same burst
        else:
            w.append((arrival, implied))
        while w[0][0] < arrival - self.window_ns:
            w.popleft()
        return arrival - self._window_start >= self.window_ns and len(w) >= self.min_bursts

    def _envelope(self) -> int:
        return min(i for _, i in self._window)

    def _follow(self, implied: int, arrival: int, full: bool) -> None:
        assert self._anchor is not None
        half = self.period_ns // 2
        if self._acquiring:
            self._acquiring = not full
            if implied < self._anchor:
                self._anchor -= min(self._anchor - implied, half)
            return
        if not full:
            return  # hold the grid until the window again covers several bursts (after a stall)
        delta = self._envelope() - self._anchor
        if delta < -self.jump_ns:
            self._anchor -= min(-delta, half)
            return
        dt = 0 if self._last_arrival is None else arrival - self._last_arrival
        if delta > 0:
            self._anchor += min(delta, int(dt * self.slew_up_ppm / 1e6))
        else:
            self._anchor -= min(-delta, int(dt * self.slew_down_ppm / 1e6))


class TimelineMap:
    """Offset from a backend's monotonic clock to a caller's clock, as seen at each poll.

    ``update(caller_now_ns, mono_now_ns)`` is given both clocks read at (almost)
    the same instant; the caller read its clock first, so a measurement is the
    true offset minus the delay between the two reads (a thread switch can make
    that milliseconds). The estimate is therefore the *largest* recent
    measurement: it follows a larger one at once, decreases toward a smaller
    one by at most ``slew_ppm`` of the elapsed time, and jumps to a
    measurement that differs by more than ``resync_ns`` (a caller clock that
    jumped). A stamp ``t`` on the monotonic clock is ``t + offset`` on the
    caller's.

    Args:
        resync_ns: disagreement beyond which the estimate jumps, ns.
        slew_ppm: largest downward tracking rate, parts per million.
    """

    def __init__(self, resync_ns: int = 10_000_000, slew_ppm: float = 1000.0) -> None:
        if resync_ns <= 0 or slew_ppm < 0:
            raise ValueError(f"TimelineMap needs resync_ns > 0 and slew_ppm >= 0, got {resync_ns}, "
                             f"{slew_ppm}")
        self.resync_ns = int(resync_ns)
        self.slew_ppm = float(slew_ppm)
        self._offset: int | None = None
        self._last_mono: int | None = None

    @property
    def offset_ns(self) -> int | None:
        """Current estimate (caller minus monotonic), ns, or None before the first update."""
        return self._offset

    def update(self, caller_now_ns: int, mono_now_ns: int) -> int:
        """Feed one pair of clock readings; returns the offset to add to monotonic stamps, ns."""
        measured = int(caller_now_ns) - int(mono_now_ns)
        est = self._offset
        if est is None or measured >= est or est - measured > self.resync_ns:
            est = measured
        else:
            assert self._last_mono is not None
            step = int(max(0, int(mono_now_ns) - self._last_mono) * self.slew_ppm / 1e6)
            est -= min(est - measured, step)
        self._offset = est
        self._last_mono = int(mono_now_ns)
        return est
