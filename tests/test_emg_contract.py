"""Contract of every EMG backend (reflexd.drivers.emg.Emg), parametrised over backends.

Each backend enters through an :class:`EmgCase`: a factory of a fresh,
unopened backend and the clock its ``poll(now_ns)`` is driven with. For
``"sim"`` the clock is simulated (advancing it costs nothing); a hardware case
would use the real clock, whose ``advance`` waits. To add a backend, add one
entry to ``CASES``:

* a scripted real MYO backend (bleak with a custom ``backend=`` class): a
  factory building it on the scripted armband, with a simulated clock if the
  script is driven by ``now_ns``;
* hardware: a ``--hil-myo ADDRESS`` option registered in ``conftest.py``
  (``pytest_addoption``) and a case built from
  ``request.config.getoption("--hil-myo")``, deselected unless given.

The tests only use the :class:`Emg` interface and the registry.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from reflexd.drivers.emg import Emg, EmgStatus
from reflexd.drivers.errors import NotOpen
from reflexd.drivers.registry import emg_backend
from reflexd.drivers.types import EMG_CHANNELS, EMG_RATE_HZ, EmgBatch

MS = 1_000_000
S = 1_000_000_000


class SimulatedClock:
    """A caller's clock under test control, ns; ``advance`` returns the new time at once."""

    def __init__(self, start_ns: int = 0) -> None:
        self.now_ns = start_ns

    def advance(self, dt_ns: int) -> int:
        self.now_ns += dt_ns
        return self.now_ns


@dataclass(frozen=True)
class EmgCase:
    """One backend under the contract: ``make()`` -> (unopened backend, its clock)."""

    name: str
    make: Callable[[], tuple[Emg, SimulatedClock]]


def _sim() -> tuple[Emg, SimulatedClock]:
    # The default sim streams from t0 = 0 on the caller's clock.
    return emg_backend("sim")(), SimulatedClock(0)


CASES = [EmgCase("sim", _sim)]


@pytest.fixture(params=CASES, ids=[c.name for c in CASES])
def case(request: pytest.FixtureRequest) -> EmgCase:
    return request.param


def stream(emg: Emg, clock: SimulatedClock, duration_ns: int, step_ns: int = 1 * MS) -> list[EmgBatch]:
    """Poll every ``step_ns`` for ``duration_ns`` of the case's clock."""
    batches = []
    for _ in range(duration_ns // step_ns):
        batches.append(emg.poll(clock.advance(step_ns)))
    return batches


def test_registry_gives_an_emg_class(case: EmgCase) -> None:
    emg, _ = case.make()
    assert isinstance(emg, Emg)
    assert emg.backend == case.name and not emg.is_open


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
    # a hardware case adds a wall-clock bound on top.
    monkeypatch.setattr(time, "sleep", no_sleep)
    emg, clock = case.make()
    with emg:
        batches = stream(emg, clock, 500 * MS)
        batches.append(emg.poll(clock.now_ns))  # again at the same instant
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
    batches = stream(emg, clock, 1 * S)
    st = emg.status()
    assert st.connected is True
    assert st.battery_pct is None or (isinstance(st.battery_pct, int) and 0 <= st.battery_pct <= 100)
    assert st.received_samples == sum(len(b) for b in batches) > 0
    assert st.lost_samples == sum(b.lost for b in batches)
    last = [b for b in batches if len(b)][-1]
    assert st.last_sample_ns == int(last.stamp_ns[-1]) <= clock.now_ns
    emg.close()
    assert emg.status().connected is False
