"""Contract of every EMG backend (reflexd.drivers.emg.Emg), parametrised over backends.

Each backend enters through an :class:`EmgCase`: a factory of a fresh,
unopened backend and the clock its ``poll(now_ns)`` is driven with, and the
name the backend reports (its name in the daemon's backend table). For ``"sim"`` the clock is simulated
(advancing it costs nothing); the other cases use the real clock
(:class:`RealClock`), whose ``advance`` waits. To add a backend, add one
entry to ``CASES``. The cases:

* ``sim``: the simulated armband (reflexd.sim_backend.emg);
* ``myo-scripted``: the real ``myo`` backend (bleak's real client code) on the
  scripted armband of reflexd.drivers.myo.scripted through bleak's
  ``backend=`` classes, on the real clock (the armband streams in real time);
* ``myo-hil``: the ``myo`` backend on a real armband over BlueZ, collected only
  when ``--hil-myo ADDRESS`` is given (``any`` for the first armband
  advertising), e.g. ``python -m pytest tests/drivers/test_emg_contract.py
  --hil-myo C8:2F:6E:12:34:56``; wear or tap the armband so it is awake.

The tests only use the :class:`Emg` interface and the daemon's backend table;
the replay armband, built from a track rather than by name, has its own test
at the end.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest

from reflexd.daemon.loop.backends import emg_backend
from reflexd.drivers.emg import Emg
from reflexd.drivers.errors import NotOpen
from reflexd.drivers.types import EMG_CHANNELS, EMG_RATE_HZ, EmgBatch, EmgStatus

MS = 1_000_000
S = 1_000_000_000


class SimulatedClock:
    """A caller's clock under test control, ns; ``advance`` returns the new time at once."""

    def __init__(self, start_ns: int = 0) -> None:
        self.now_ns = start_ns

    def advance(self, dt_ns: int) -> int:
        self.now_ns += dt_ns
        return self.now_ns


class RealClock:
    """The real monotonic clock, ns; ``advance`` waits until ``dt_ns`` after the previous deadline.

    Deadlines are absolute (a late wake-up is caught up, not accumulated), and the
    first ``advance`` starts them from now. It waits on a threading.Event, not
    time.sleep, so the test that forbids sleeping in poll() can drive it.
    """

    def __init__(self) -> None:
        self._deadline_ns: int | None = None
        self._wait = threading.Event()

    @property
    def now_ns(self) -> int:
        return time.monotonic_ns()

    def advance(self, dt_ns: int) -> int:
        if self._deadline_ns is None:
            self._deadline_ns = time.monotonic_ns()
        self._deadline_ns += dt_ns
        while (left := self._deadline_ns - time.monotonic_ns()) > 0:
            self._wait.wait(left / 1e9)
        return time.monotonic_ns()


@dataclass(frozen=True)
class EmgCase:
    """One backend under the contract: ``make()`` -> (unopened backend, its clock); ``backend``
    is its name in the daemon's backend table."""

    name: str
    make: Callable[[], tuple[Emg, SimulatedClock | RealClock]]
    backend: str
    #: like ``make``, but the link drops about 0.5 s after it starts streaming
    #: and comes back a few tenths of a second later; None where the link
    #: cannot be dropped on demand (a real armband)
    outage: Callable[[], tuple[Emg, SimulatedClock | RealClock]] | None = None


def _sim() -> tuple[Emg, SimulatedClock]:
    # The default sim streams from t0 = 0 on the caller's clock.
    return emg_backend("sim")(), SimulatedClock(0)


def _sim_outage() -> tuple[Emg, SimulatedClock]:
    from reflexd.sim_backend.emg_config import SimEmgConfig

    return emg_backend("sim")(SimEmgConfig(disconnect_at_s=0.5, reconnect_at_s=0.8)), SimulatedClock(0)


def _myo_scripted(script: object = None) -> tuple[Emg, RealClock]:
    from reflexd.drivers.myo.emg import MyoConfig
    from reflexd.drivers.myo.scripted import ArmbandScript, ScriptedArmband

    armband = ScriptedArmband(ArmbandScript() if script is None else script)
    config = MyoConfig(ble_backend=armband.backends, scan_timeout_s=1.0, connect_timeout_s=10.0,
                       reconnect_backoff_initial_s=0.05, reconnect_backoff_max_s=0.2)
    return emg_backend("myo")(config), RealClock()


def _myo_scripted_outage() -> tuple[Emg, RealClock]:
    from reflexd.drivers.myo.scripted import ArmbandScript

    return _myo_scripted(ArmbandScript(disconnect_after_s=(0.5,), readvertise_after_s=0.3))


def _myo_hil(address: str) -> Callable[[], tuple[Emg, RealClock]]:
    def make() -> tuple[Emg, RealClock]:
        from reflexd.drivers.myo.emg import MyoConfig

        config = MyoConfig(address=None if address.lower() == "any" else address, connect_timeout_s=30.0)
        return emg_backend("myo")(config), RealClock()

    return make


CASES = [EmgCase("sim", _sim, "sim", _sim_outage),
         EmgCase("myo-scripted", _myo_scripted, "myo", _myo_scripted_outage)]


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    # The hardware case exists only when --hil-myo is given (otherwise it is not collected).
    if "case" in metafunc.fixturenames:
        cases = list(CASES)
        address = metafunc.config.getoption("--hil-myo")
        if address:
            cases.append(EmgCase("myo-hil", _myo_hil(address), "myo"))
        metafunc.parametrize("case", cases, ids=[c.name for c in cases])


def stream(emg: Emg, clock: SimulatedClock | RealClock, duration_ns: int,
           step_ns: int = 1 * MS) -> list[EmgBatch]:
    """Poll every ``step_ns`` for ``duration_ns`` of the case's clock."""
    batches = []
    for _ in range(duration_ns // step_ns):
        batches.append(emg.poll(clock.advance(step_ns)))
    return batches


def test_registry_gives_an_emg_class(case: EmgCase) -> None:
    emg, _ = case.make()
    assert isinstance(emg, Emg)
    assert emg.backend == case.backend and not emg.is_open


def test_open_and_close_twice(case: EmgCase) -> None:
    emg, clock = case.make()
    emg.open()
    emg.open()
    assert emg.is_open
    assert isinstance(emg.poll(clock.advance(1 * MS)), EmgBatch)
    emg.close()
    emg.close()
    assert not emg.is_open


def test_context_manager_closes_also_on_error(case: EmgCase) -> None:
    emg, clock = case.make()
    with emg as entered:
        assert entered is emg and emg.is_open
        emg.poll(clock.advance(1 * MS))
    assert not emg.is_open
    emg2, _ = case.make()
    with pytest.raises(RuntimeError, match="inside"), emg2:
        raise RuntimeError("inside")
    assert not emg2.is_open


def test_not_open_outside_the_lifecycle(case: EmgCase) -> None:
    emg, clock = case.make()
    with pytest.raises(NotOpen):
        emg.poll(clock.now_ns)
    with emg:
        emg.poll(clock.advance(1 * MS))
    with pytest.raises(NotOpen):
        emg.poll(clock.advance(1 * MS))


def test_poll_never_sleeps_and_returns_batches(case: EmgCase, monkeypatch: pytest.MonkeyPatch) -> None:
    def no_sleep(_: float) -> None:
        raise AssertionError("poll() slept")

    # A backend that waits for data inside poll() would go through time.sleep;
    # a real-clock case adds a wall-clock bound on top (generous: it catches a poll that
    # waits for the radio, not a slow one).
    monkeypatch.setattr(time, "sleep", no_sleep)
    emg, clock = case.make()
    with emg:
        batches = stream(emg, clock, 500 * MS)
        batches.append(emg.poll(clock.now_ns))  # again at the same instant
        if isinstance(clock, RealClock):
            longest = 0
            for _ in range(200):
                t = time.monotonic_ns()
                emg.poll(clock.now_ns)
                longest = max(longest, time.monotonic_ns() - t)
            assert longest < 1 * S, "poll() blocked"
    assert all(isinstance(b, EmgBatch) for b in batches)
    full = [b for b in batches if len(b)]
    assert full, "no samples in 0.5 s"
    for b in batches:
        assert b.stamp_ns.dtype == np.int64
        assert b.samples.dtype == np.int8 and b.samples.shape == (len(b), EMG_CHANNELS)
        assert b.lost >= 0
    stamps = np.concatenate([b.stamp_ns for b in full])
    assert np.all(np.diff(stamps) > 0), "samples repeated or out of order across polls"


def test_rate_is_200_hz(case: EmgCase) -> None:
    emg, clock = case.make()
    with emg:
        stream(emg, clock, 500 * MS)  # settle
        batches = stream(emg, clock, 2 * S)
    received = sum(len(b) for b in batches)
    lost = sum(b.lost for b in batches)
    assert (received + lost) / 2.0 == pytest.approx(EMG_RATE_HZ, rel=0.05)
    stamps = np.concatenate([b.stamp_ns for b in batches if len(b)])
    # Nominal sample clock: consecutive samples one period apart unless lost.
    steps = np.diff(stamps) / (1e9 / EMG_RATE_HZ)
    np.testing.assert_allclose(steps, np.round(steps), atol=0.01)
    assert np.all(np.round(steps) >= 1)


def test_status_fields(case: EmgCase) -> None:
    emg, clock = case.make()
    emg.open()
    st = emg.status()
    assert isinstance(st, EmgStatus)
    assert st.received_samples == 0 and st.lost_samples == 0 and st.last_sample_ns is None
    assert st.reconnects == 0 and st.disconnects == 0
    batches = stream(emg, clock, 1 * S)
    st = emg.status()
    assert st.connected is True
    for count in (st.received_samples, st.lost_samples, st.reconnects, st.disconnects):
        assert isinstance(count, int) and count >= 0
    assert st.reconnects == 0 and st.disconnects == 0  # the link held
    assert st.battery_pct is None or (isinstance(st.battery_pct, int) and 0 <= st.battery_pct <= 100)
    assert st.received_samples == sum(len(b) for b in batches) > 0
    assert st.lost_samples == sum(b.lost for b in batches)
    last = [b for b in batches if len(b)][-1]
    assert st.last_sample_ns == int(last.stamp_ns[-1]) <= clock.now_ns
    emg.close()
    assert emg.status().connected is False


def test_a_lost_link_goes_stale_and_recovers(case: EmgCase) -> None:
    if case.outage is None:
        pytest.skip(f"{case.name}: the link cannot be dropped on demand")
    emg, clock = case.outage()
    polls = []  # (now, samples, connected, last_sample_ns)
    stamps = []
    with emg:
        for _ in range(1000):
            now = clock.advance(2 * MS)
            b = emg.poll(now)
            st = emg.status()
            polls.append((now, len(b), st.connected, st.last_sample_ns))
            stamps.append(b.stamp_ns)
        st = emg.status()
    assert st.disconnects >= 1 and st.reconnects >= 1, "the outage is counted"
    s = np.concatenate(stamps)
    assert np.all(np.diff(s) > 0), "samples repeated or out of order across the outage"
    down = [i for i, p in enumerate(polls) if not p[2]]
    assert down, "the link never reported down"
    first_down, last_down = down[0], down[-1]
    assert polls[first_down - 1][2] and polls[-1][2], "connected before and after the outage"
    # stale: no new sample for longer than the daemon's 100 ms limit while down
    ages = [now - last for now, _, _, last in polls[first_down:last_down + 1] if last is not None]
    assert max(ages) > 100 * MS
    # recovered: the stream is back at its rate after the outage
    after = sum(n for now, n, _, _ in polls[last_down + 1:])
    span_s = (polls[-1][0] - polls[last_down][0]) / S
    assert span_s > 0.3 and after / span_s == pytest.approx(EMG_RATE_HZ, rel=0.25)


def test_the_replay_armband_reports_every_status_field() -> None:
    from reflexd.drivers.replay import EmgTrack, ReplayEmg

    samples = np.ones((4, EMG_CHANNELS), np.int8)
    track = EmgTrack(np.array([1 * MS, 3 * MS]), np.array([0, 2, 4]), np.array([10, 15, 20, 25]) * MS,
                     samples, np.array([0, 1]))
    emg = ReplayEmg(track, battery_pct=50)
    st = emg.status()
    assert isinstance(st, EmgStatus) and st.connected is False
    with emg:
        emg.poll(5 * MS)
        st = emg.status()
    assert st == EmgStatus(connected=True, battery_pct=50, received_samples=4, lost_samples=1,
                           reconnects=0, disconnects=0, last_sample_ns=25 * MS)
