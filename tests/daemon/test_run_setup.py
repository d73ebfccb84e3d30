"""Each configuration key reaches the part of the run it configures."""

from __future__ import annotations

import pytest

from reflexd.daemon.config.root import Config
from reflexd.daemon.loop.clock import LockstepClock, Pacing, RealtimeClock
from reflexd.daemon.loop.setup import build_emg, make_clock, supervisor_settings


def test_supervisor_keys_reach_the_supervisor():
    cfg = Config().with_overrides(**{
        "supervisor.arm_stale_ms": 7.5, "supervisor.emg_stale_ms": 250.0, "supervisor.emg_required": True,
        "supervisor.max_consecutive_overruns": 3, "supervisor.max_overrun_fraction": 0.2,
        "supervisor.overrun_window_ticks": 50, "supervisor.stop_ramp_s": 0.5,
        "supervisor.damping_nm_s_rad": 0.03})
    s = supervisor_settings(cfg.supervisor)
    assert (s.arm_stale_ns, s.emg_stale_ns, s.emg_required) == (7_500_000, 250_000_000, True)
    assert (s.max_consecutive_overruns, s.max_overrun_fraction, s.overrun_window_ticks) == (3, 0.2, 50)
    assert (s.stop_ramp_s, s.damping_nm_s_rad) == (0.5, 0.03)


def test_the_clock_follows_run_clock_pacing_and_margin():
    clock = make_clock(Config().with_overrides(**{
        "run.clock": "realtime", "run.pacing": "spin", "run.spin_margin_us": 450.0}).run)
    assert isinstance(clock, RealtimeClock)
    assert clock.pacing is Pacing.SPIN and clock.spin_margin_ns == 450_000
    assert isinstance(make_clock(Config().run), LockstepClock)


@pytest.mark.parametrize("level", [0.0, 0.5])
def test_the_simulated_armband_gets_the_activation(level):
    emg = build_emg(Config().with_overrides(**{"run.emg": "sim"}), level)
    assert emg is not None and emg.backend == "sim" and emg.config.activation_level == level
    assert build_emg(Config().with_overrides(**{"run.emg": "none"}), level) is None


def test_a_pinned_loop_keeps_its_cpu_from_the_log_writer():
    import os

    from reflexd.daemon.loop.setup import other_cpus

    cpus = os.sched_getaffinity(0)
    assert other_cpus(None) is None
    c = min(cpus)
    assert other_cpus(c) == ((cpus - {c}) or None)
    assert other_cpus(max(cpus) + 1) == cpus  # a CPU outside the set takes nothing away
