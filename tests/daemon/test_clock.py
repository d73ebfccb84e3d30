"""Clocks and the pacer: absolute deadlines, lateness, skipped overruns, throttled logging, statistics.

Everything runs on the fake and lockstep clocks except one smoke test of the
real clock, which asserts no timing thresholds.
"""

from __future__ import annotations

import logging
import re
import time
import tracemalloc

import pytest
from hypothesis import given
from hypothesis import strategies as st

from reflexd.daemon.loop import clock as clock_mod
from reflexd.daemon.loop.clock import FakeClock, LockstepClock, Pacer, Pacing, RealtimeClock

P = 1_000_000  # 1 kHz, ns
LOGGER = "reflexd.daemon.loop.clock"


def _overrun_records(caplog: pytest.LogCaptureFixture) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]


def _counts(record: logging.LogRecord) -> tuple[int, int]:
    m = re.search(r"(\d+) overrun\(s\), (\d+) missed tick\(s\)", record.getMessage())
    assert m is not None, record.getMessage()
    return int(m.group(1)), int(m.group(2))


def paced(late: list[int], period_ns: int = P) -> Pacer:
    """A started pacer on a fake clock (not recording its sleeps) that has served
    one tick per entry of ``late``, waking that many ns after each deadline."""
    pacer = Pacer(FakeClock(lateness_ns=late, record=False), period_ns)
    pacer.start()
    for _ in late:
        pacer.wait()
    return pacer


# -- deadlines and lateness ------------------------------------------------------


def test_deadlines_are_absolute_whatever_each_tick_costs() -> None:
    t0 = 5_000_123
    clk = FakeClock(start_ns=t0)
    pacer = Pacer(clk, P)
    pacer.start()
    work_ns = [0, 300_000, 999_999, 10, 512_345, 700_000, 1, 999_000]
    for i, work in enumerate(work_ns * 3):
        timing = pacer.wait()
        assert timing.k == i
        assert timing.deadline_ns == t0 + i * P
        assert timing.now_ns == t0 + i * P  # the fake clock wakes exactly on time
        clk.advance_ns(work)  # the tick body
    # Every sleep targeted t0 + k * P; "sleep one period" after a slow tick would drift.
    assert clk.sleeps == [t0 + k * P for k in range(len(work_ns) * 3)]
    assert pacer.overruns == 0 and pacer.missed_ticks == 0


def test_lateness_is_measured_and_dt_is_zero_on_the_first_tick() -> None:
    late = [7_000, 0, 123_456, 999_999, 42]
    clk = FakeClock(start_ns=0, lateness_ns=late)
    pacer = Pacer(clk, P)
    pacer.start()
    seen = []
    for _ in late:
        t = pacer.wait()
        seen.append((t.k, t.lateness_ns, t.now_ns - t.deadline_ns, t.dt_ns, t.skipped))
    assert [s[1] for s in seen] == late
    assert all(s[1] == s[2] for s in seen)
    assert seen[0][3] == 0  # first tick: zero duration
    assert [s[3] for s in seen[1:]] == [P + late[i + 1] - late[i] for i in range(len(late) - 1)]
    assert all(s[4] == 0 for s in seen)


def test_a_wake_up_stall_of_3_5_periods_skips_exactly_3_ticks_without_a_burst() -> None:
    clk = FakeClock(start_ns=0, lateness_ns=[0, 0, 0, 0, 0, 3 * P + P // 2])
    pacer = Pacer(clk, P)
    pacer.start()
    for k in range(5):
        assert pacer.wait().k == k
    t = pacer.wait()  # waits for tick 5, wakes 3.5 periods late
    assert clk.sleeps[-1] == 5 * P
    assert (t.k, t.skipped, t.deadline_ns, t.lateness_ns) == (8, 3, 8 * P, P // 2)
    assert (pacer.overruns, pacer.missed_ticks, pacer.overrun_streak) == (1, 3, 1)
    now_before = clk.now_ns()
    t = pacer.wait()
    # No catch-up burst: the next sleep goes to the first deadline still in the future.
    assert clk.sleeps[-1] == 9 * P > now_before
    assert (t.k, t.skipped, t.lateness_ns) == (9, 0, 0)
    assert (pacer.overruns, pacer.missed_ticks, pacer.overrun_streak) == (1, 3, 0)
    assert len(clk.sleeps) == 7  # one sleep per tick served, none for the skipped ones


def test_a_slow_tick_body_skips_the_fully_missed_periods_and_serves_the_current_one() -> None:
    clk = FakeClock(start_ns=0)
    pacer = Pacer(clk, P)
    pacer.start()
    pacer.wait()
    pacer.wait()  # tick 1 at 1 ms
    clk.advance_ns(3 * P + P // 2)  # the body of tick 1 runs until 4.5 ms
    t = pacer.wait()
    assert clk.sleeps[-1] == 2 * P  # already past: returned at once
    # Deadlines 2 and 3 ms passed unserved; tick 4 (4..5 ms) is in progress and runs now.
    assert (t.k, t.skipped, t.lateness_ns, t.dt_ns) == (4, 2, P // 2, 3 * P + P // 2)
    assert (pacer.overruns, pacer.missed_ticks) == (1, 2)
    t = pacer.wait()
    assert clk.sleeps[-1] == 5 * P and t.k == 5 and t.skipped == 0


def test_a_tick_late_by_less_than_a_period_is_served_not_skipped() -> None:
    clk = FakeClock(start_ns=0, lateness_ns=[0, P - 1])
    pacer = Pacer(clk, P)
    pacer.start()
    pacer.wait()
    t = pacer.wait()
    assert (t.k, t.skipped, t.lateness_ns) == (1, 0, P - 1)
    assert pacer.overruns == 0
    assert pacer.stats()["stall_max_ns"] == P - 1


def test_consecutive_overruns_are_counted_as_a_streak() -> None:
    clk = FakeClock(start_ns=0, lateness_ns=[0, 2 * P, 2 * P, 2 * P, 0])
    pacer = Pacer(clk, P)
    pacer.start()
    streaks = [pacer.wait() and pacer.overrun_streak for _ in range(5)]
    assert streaks == [0, 1, 2, 3, 0]
    assert pacer.stats()["max_overrun_streak"] == 3
    assert pacer.missed_ticks == 6


# -- throttled overrun log ---------------------------------------------------------


def test_overrun_log_is_throttled_to_one_line_per_interval_with_the_counts(caplog) -> None:
    caplog.set_level(logging.WARNING, logger=LOGGER)
    clk = FakeClock(start_ns=0, record=False)
    pacer = Pacer(clk, P, log_interval_s=1.0)
    pacer.start()
    line_times = []
    n_lines = 0
    for i in range(3_500):  # 3.5 s simulated, an overrun of 2 ticks every 50 ticks
        if i % 50 == 49:
            clk.push_lateness(2 * P + 10)
        pacer.wait()
        records = _overrun_records(caplog)
        if len(records) > n_lines:
            assert len(records) == n_lines + 1  # never more than one line per tick
            n_lines = len(records)
            line_times.append(clk.now_ns())
    assert pacer.overruns > 50
    assert len(line_times) == 4  # at once, then after 1, 2 and 3 s
    assert all(b - a >= 1_000_000_000 for a, b in zip(line_times, line_times[1:], strict=False))
    pacer.flush_overrun_log()
    records = _overrun_records(caplog)
    assert len(records) == 5
    assert sum(_counts(r)[0] for r in records) == pacer.overruns
    assert sum(_counts(r)[1] for r in records) == pacer.missed_ticks
    assert _counts(records[0]) == (1, 2)
    pacer.flush_overrun_log()  # nothing pending: no new line
    assert len(_overrun_records(caplog)) == 5


def test_no_overrun_no_log_line(caplog) -> None:
    caplog.set_level(logging.DEBUG, logger=LOGGER)
    pacer = Pacer(LockstepClock(), P)
    pacer.start()
    for _ in range(2_000):
        pacer.wait()
    pacer.flush_overrun_log()
    assert [r for r in caplog.records if r.name == LOGGER] == []


# -- statistics ----------------------------------------------------------------------


def test_stats_percentiles_are_exact_for_small_lateness() -> None:
    late = [(v * 37) % 200 for v in range(200)]  # 0..199 ns, each once, shuffled
    assert sorted(late) == list(range(200))
    pacer = paced(late)
    s = pacer.stats()
    assert s["ticks"] == 200
    assert s["lateness_p50_ns"] == 99  # the 100th of 200
    assert s["lateness_p99_ns"] == 197  # the 198th
    assert s["lateness_p999_ns"] == 199  # the 200th
    assert (s["lateness_min_ns"], s["lateness_max_ns"]) == (0, 199)
    assert s["lateness_mean_ns"] == pytest.approx(99.5)
    assert pacer.lateness_percentile_ns(0) == 0


def test_stats_percentiles_on_a_known_microsecond_sequence() -> None:
    period = 10_000_000  # 10 ms, so no lateness below reaches a period
    late = [((v * 7919) % 1000 + 1) * 1_000 for v in range(1000)]  # 1..1000 us, each once
    assert sorted(late) == [i * 1_000 for i in range(1, 1001)]
    s = paced(late, period).stats()
    assert s["lateness_p50_ns"] == pytest.approx(500_000, rel=0.008)
    assert s["lateness_p99_ns"] == pytest.approx(990_000, rel=0.008)
    assert s["lateness_p999_ns"] == pytest.approx(999_000, rel=0.008)
    assert s["lateness_max_ns"] == 1_000_000
    assert s["lateness_p999_ns"] <= s["lateness_max_ns"]
    assert s["lateness_mean_ns"] == pytest.approx(500_500)
    assert (s["overruns"], s["missed_ticks"], s["missed_fraction"]) == (0, 0, 0.0)


def test_stats_count_missed_ticks_and_restart_resets_them() -> None:
    clk = FakeClock(lateness_ns=[0, 5 * P], record=False)
    pacer = Pacer(clk, P)
    pacer.start()
    for _ in range(10):
        pacer.wait()
    s = pacer.stats()
    assert (s["ticks"], s["overruns"], s["missed_ticks"]) == (10, 1, 5)
    assert s["missed_fraction"] == pytest.approx(5 / 15)
    assert s["stall_max_ns"] == 5 * P
    pacer.start()
    s = pacer.stats()
    assert (s["ticks"], s["overruns"], s["missed_ticks"], s["lateness_max_ns"]) == (0, 0, 0, 0)
    assert pacer.wait().k == 0


@given(st.integers(min_value=0, max_value=(1 << 42) - 1))
def test_histogram_buckets_hold_their_value_within_0_8_percent(value_ns: int) -> None:
    index = clock_mod._bucket_index(value_ns)
    low, width = clock_mod._bucket_bounds(index)
    assert low <= value_ns < low + width
    assert width == 1 or width <= value_ns / 128


def test_histogram_buckets_are_contiguous() -> None:
    end = 0
    for index in range(clock_mod._N_BUCKETS):
        low, width = clock_mod._bucket_bounds(index)
        assert low == end
        end = low + width


def test_no_allocation_per_tick_and_the_timing_object_is_reused() -> None:
    pacer = Pacer(FakeClock(record=False), P)
    pacer.start()
    first = pacer.wait()
    for _ in range(1_000):  # warm up
        assert pacer.wait() is first
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for _ in range(20_000):
            pacer.wait()
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # A single retained 8-byte object per tick would be 160 kB.
    assert after - before < 2_048
    assert first.k == 21_000 and pacer.timing is first


# -- clocks --------------------------------------------------------------------------


def test_lockstep_10000_ticks_at_1khz_end_exactly_at_10_s_without_touching_the_system_clock(
        monkeypatch) -> None:
    def forbidden(*_args: object) -> None:
        raise AssertionError("lockstep must neither sleep nor read the system clock")

    monkeypatch.setattr(time, "sleep", forbidden)
    monkeypatch.setattr(time, "monotonic_ns", forbidden)
    clk = LockstepClock(start_ns=0)
    pacer = Pacer(clk, P)
    pacer.start()
    dts = set()
    late = set()
    for k in range(10_000):
        t = pacer.wait()
        assert t.k == k
        if k:
            dts.add(t.dt_ns)
        late.add(t.lateness_ns)
    assert (t.k, t.now_ns) == (9_999, 9_999_000_000)
    assert dts == {P} and late == {0}
    assert pacer.missed_ticks == 0
    # The 10 000 periods of ticks 0..9999 end exactly at 10 s simulated.
    assert pacer.wait().now_ns == 10_000_000_000 == clk.now_ns()


def test_lockstep_never_runs_backwards() -> None:
    clk = LockstepClock(start_ns=100)
    clk.sleep_until_ns(50)
    assert clk.now_ns() == 100
    clk.advance_ns(5)
    clk.sleep_until_ns(200)
    assert clk.now_ns() == 200
    with pytest.raises(ValueError):
        clk.advance_ns(-1)


@pytest.mark.parametrize("pacing", ["spin", "sleep"])
def test_realtime_clock_smoke(pacing: str) -> None:
    clk = RealtimeClock(pacing=pacing)
    pacer = Pacer(clk, P)
    pacer.start()
    nows = []
    for _ in range(20):
        t = pacer.wait()
        nows.append(t.now_ns)
        assert t.now_ns >= t.deadline_ns  # never wakes early
    assert all(b > a for a, b in zip(nows, nows[1:], strict=False))
    # k == 19 unless the machine stalled the test, which shows up as missed ticks.
    assert t.k == 19 + pacer.missed_ticks


def test_realtime_clock_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="sleep, spin"):
        RealtimeClock(pacing="busy")
    with pytest.raises(ValueError):
        RealtimeClock(spin_margin_ns=-1)
    assert RealtimeClock("spin").pacing is Pacing.SPIN


def test_fake_clock_records_and_injects_lateness() -> None:
    clk = FakeClock(start_ns=10, lateness_ns=[3])
    clk.sleep_until_ns(100)
    assert clk.now_ns() == 103
    clk.sleep_until_ns(50)  # past deadline: returns at once, no lateness left
    assert clk.now_ns() == 103
    assert clk.sleeps == [100, 50]
    with pytest.raises(ValueError):
        clk.push_lateness(-1)


def test_pacer_rejects_bad_use() -> None:
    with pytest.raises(ValueError):
        Pacer(LockstepClock(), 0)
    with pytest.raises(ValueError):
        Pacer(LockstepClock(), P, log_interval_s=0)
    pacer = Pacer(LockstepClock(), P)
    with pytest.raises(RuntimeError):
        pacer.wait()
    with pytest.raises(ValueError):
        pacer.start()
        pacer.wait()
        pacer.lateness_percentile_ns(101)
