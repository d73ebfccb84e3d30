"""Tests of reflexd.drivers.myo.sample_clock with synthetic arrival sequences (no clocks read).

An armband model generates notification j (2 samples) when its second sample
is measured, ``(2j + 1) * 5 ms / (1 + ppm)``; a BLE link delivers everything
generated so far at each connection event, late by a latency plus jitter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reflexd.drivers.myo.sample_clock import SampleClock, TimelineMap

T = 5_000_000
MS = 1_000_000


@dataclass
class Run:
    stamps: np.ndarray        # (n,) stamps of every received sample, ns
    truth: np.ndarray         # (n,) true host times of those samples, ns
    arrivals: np.ndarray      # (n,) arrival time of each sample's notification, ns
    lost: list[int]           # lost reported per notification
    clock: SampleClock

    def after(self, samples: int) -> Run:
        return Run(self.stamps[samples:], self.truth[samples:], self.arrivals[samples:], self.lost,
                   self.clock)


def simulate(interval_ms: float = 15.0, ppm: float = 0.0, drops: set[int] | frozenset[int] = frozenset(),
             seconds: float = 20.0, latency_ms: float = 2.0, jitter_ms: float = 1.0, seed: int = 0,
             clock: SampleClock | None = None, gaps: dict[int, int] | None = None,
             stalls: tuple[tuple[int, int], ...] = ()) -> Run:
    """Bursty delivery of a 200 Hz stream.

    ``gaps`` {notification: pause ns}: the armband pauses its stream before that
    notification; ``stalls`` ((start, end) ns, ...): the host is stalled, so what
    arrives meanwhile is seen at ``end`` all at once.
    """
    rng = np.random.default_rng(seed)
    clock = SampleClock() if clock is None else clock
    interval = int(interval_ms * MS)
    event = int(rng.uniform(0, interval))
    n_total = int(seconds * 100)
    stamps, truth, arrivals, lost = [], [], [], []
    j = 0
    shift = 0

    def gen(i: int) -> int:
        return int((2 * i + 1) * T / (1 + ppm * 1e-6))

    while j < n_total:
        burst = []
        while j < n_total and gen(j) + shift <= event:
            if gaps and j in gaps:
                shift += gaps.pop(j)
                if gen(j) + shift > event:
                    break
            burst.append(j)
            j += 1
        seen = event + int(latency_ms * MS + rng.uniform(0, jitter_ms * MS))
        for start, end in stalls:
            if start <= seen < end:
                seen = end
        for b in burst:
            if b in drops:
                continue
            first, n_lost = clock.on_notification(seen, 2)
            lost.append(n_lost)
            stamps += [first, first + T]
            truth += [gen(b) + shift - T, gen(b) + shift]
            arrivals += [seen] * 2
        event += interval
    return Run(np.array(stamps), np.array(truth), np.array(arrivals), lost, clock)


def steps(run: Run) -> np.ndarray:
    return np.diff(run.stamps) / T


@pytest.mark.parametrize("interval_ms", [7.5, 12.5, 15.0, 30.0, 45.0])
def test_bursts_are_not_jitter(interval_ms: float) -> None:
    run = simulate(interval_ms)
    assert sum(run.lost) == 0 and run.clock.lost == 0
    assert run.clock.received == run.stamps.size == 4000
    assert np.all(np.diff(run.stamps) > 0)
    settled = run.after(400)  # past the acquisition window
    d = steps(settled)
    np.testing.assert_allclose(d, 1.0, atol=0.01)
    # Stamps follow the true sample times up to a constant (the smallest latency) within a
    # fraction of a notification, although arrivals scatter by a whole connection interval.
    err = settled.stamps - settled.truth
    assert np.ptp(err) < 6 * MS
    assert np.ptp(settled.arrivals - settled.truth) > 0.7 * interval_ms * MS


@pytest.mark.parametrize("ppm", [100.0, -100.0])
@pytest.mark.parametrize("interval_ms", [7.5, 15.0, 37.5])
def test_crystal_drift_is_tracked(ppm: float, interval_ms: float) -> None:
    run = simulate(interval_ms, ppm=ppm, seconds=60.0)
    # 60 s at 100 ppm is 0.6 notifications of drift: at most one shows as a lost notification.
    assert 0 <= run.clock.lost <= 2
    assert np.all(np.diff(run.stamps) > 0)
    settled = run.after(400)
    err = settled.stamps - settled.truth
    assert np.ptp(err) < 8 * MS  # the grid follows the drifting armband (6 ms in 60 s)
    np.testing.assert_allclose(steps(settled), np.round(steps(settled)), atol=0.01)


@pytest.mark.parametrize("interval_ms", [7.5, 15.0, 45.0])
def test_isolated_drops_are_counted_exactly(interval_ms: float) -> None:
    drops = {300, 301, 700, 1100, 1101, 1102, 1103, 1104, 1105, 1106, 1107, 1500}
    run = simulate(interval_ms, drops=drops, seconds=20.0)
    assert run.clock.lost == sum(run.lost) == 2 * len(drops)
    assert min(run.lost) >= 0
    d = np.round(steps(run.after(400))).astype(int)
    # Every lost sample left a hole in the grid: the stamps skip exactly the lost samples.
    assert d.sum() == run.stamps.size - 400 - 1 + 2 * len(drops)
    assert np.all(d >= 1)


def test_a_long_drop_is_counted_at_once() -> None:
    drops = set(range(500, 540))  # 400 ms
    run = simulate(15.0, drops=drops)
    counted = [(i, n) for i, n in enumerate(run.lost) if n]
    assert len(counted) == 1 and counted[0][1] == 80  # all at once, exact
    # As soon as the window (160 ms of arrivals, >= 3 bursts) holds only arrivals after the gap.
    assert 500 + 2 <= counted[0][0] <= 500 + 16


@pytest.mark.parametrize("stall_ms", [40, 150, 600])
def test_host_stalls_are_not_loss(stall_ms: int) -> None:
    # The event loop starved: a backlog arrives at once, its newest notifications fresh.
    stalls = tuple((s * MS, (s + stall_ms) * MS) for s in (3_000, 7_000, 11_000))
    run = simulate(15.0, stalls=stalls)
    assert run.clock.lost == 0 and run.clock.reanchors == 0
    assert np.all(np.diff(run.stamps) > 0)
    settled = run.after(400)
    np.testing.assert_allclose(steps(settled), 1.0, atol=0.01)  # the grid ignores the stalls


@pytest.mark.parametrize("every", [3, 7, 20])
def test_frequent_drops_never_overcount(every: int) -> None:
    drops = set(range(200, 2000, every))
    run = simulate(15.0, drops=drops, seconds=20.0)
    truth = 2 * len(drops)
    assert 0 <= run.clock.lost <= truth
    # Pending at most the drops within two windows (2 x 160 ms = 32 notifications).
    assert run.clock.lost >= truth - 2 * (32 // every + 2)
    assert np.all(np.diff(run.stamps) > 0)


def test_long_silence_reanchors_without_counting() -> None:
    run = simulate(15.0, gaps={1000: 3_000_000_000})  # the stream pauses 3 s
    assert run.clock.reanchors == 1 and run.clock.lost == 0
    assert np.all(np.diff(run.stamps) > 0)
    # Once the window has seen the pause (16 notifications), stamps follow the new arrivals
    # again, as close to the true sample times as before the pause.
    before = run.stamps[1000:2000] - run.truth[1000:2000]
    after = run.stamps[2100:] - run.truth[2100:]
    assert abs(np.median(after) - np.median(before)) < 3 * MS and np.ptp(after) < 6 * MS


def test_reset_reanchors_and_keeps_the_counter() -> None:
    clock = SampleClock()
    for i in range(50):
        clock.on_notification(1_000 * MS + i * 2 * T, 2)
    k = clock.next_index
    clock.reset()
    first, lost = clock.on_notification(1_000 * MS + 50 * 2 * T + 500 * MS, 2)  # reconnect 0.5 s later
    assert lost == 0 and clock.reanchors == 1 and clock.next_index == k + 2
    assert first == 1_000 * MS + 50 * 2 * T + 500 * MS - T


def test_a_late_first_arrival_is_corrected_during_acquisition() -> None:
    clock = SampleClock()
    stamps = []
    for i in range(40):
        late = 20 * MS if i == 0 else 0
        first, lost = clock.on_notification(i * 2 * T + T + late, 2)
        assert lost == 0
        stamps += [first, first + T]
    assert np.all(np.diff(stamps) > 0)
    assert stamps[-1] == 39 * 2 * T + T  # converged onto the envelope


@settings(max_examples=150, deadline=None)
@given(gaps=st.lists(st.integers(0, 400 * MS), min_size=1, max_size=200))
def test_loss_is_never_negative_and_stamps_increase(gaps: list[int]) -> None:
    clock = SampleClock()
    t = 10**12
    last = None
    for g in gaps:
        t += g
        first, lost = clock.on_notification(t, 2)
        assert lost >= 0
        if last is not None:
            assert first > last
        last = first + T
    assert clock.lost >= 0 and clock.received == 2 * len(gaps)


def test_invalid_parameters() -> None:
    with pytest.raises(ValueError, match="window_ns"):
        SampleClock(window_ns=0)
    with pytest.raises(ValueError, match="burst_gap_ns"):
        SampleClock(burst_gap_ns=200_000_000)
    with pytest.raises(ValueError, match="reanchor_gap_ns"):
        SampleClock(reanchor_gap_ns=T)
    with pytest.raises(ValueError, match="n=0"):
        SampleClock().on_notification(0, 0)


def test_timeline_map_takes_the_least_delayed_reading() -> None:
    rng = np.random.default_rng(1)
    tm = TimelineMap()
    true_offset = 7 * 10**9
    mono = 10**12
    offsets = []
    for _ in range(2000):
        mono += 1 * MS
        delay = int(rng.exponential(20_000)) + (int(3 * MS) if rng.random() < 0.01 else 0)
        offsets.append(tm.update(mono + true_offset, mono + delay))
    tail = np.array(offsets[100:])
    assert np.all(tail <= true_offset) and np.all(true_offset - tail < 200_000)
    # A caller clock that jumps is followed at once.
    assert tm.update(mono + true_offset - 50 * MS, mono) == true_offset - 50 * MS
    assert tm.update(mono + 2 * MS + true_offset, mono + 2 * MS) == true_offset
