"""Tests of reflexd.sim_backend.emg: the simulated MYO armband.

Time is simulated throughout: every poll gets its ``now_ns`` from the test, so
nothing here sleeps or measures wall-clock time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy import signal

from reflexd.drivers.errors import DeviceError, NotOpen
from reflexd.drivers.types import EMG_CHANNELS, EmgBatch
from reflexd.sim_backend.emg import SAMPLE_PERIOD_NS, SimEmg
from reflexd.sim_backend.emg_config import SimEmgConfig
from reflexd.skills.emg import EmgStiffnessFilter, estimate_calibration

MS = 1_000_000
S = 1_000_000_000


@dataclass
class Run:
    """Everything a polling run returned, concatenated."""

    stamps: np.ndarray
    samples: np.ndarray
    lost: int
    batches: list[tuple[int, EmgBatch]]

    @property
    def data_polls(self) -> int:
        return sum(1 for _, b in self.batches if len(b))


def poll_run(emg: SimEmg, poll_times_ns) -> Run:
    """Poll an open backend at the given times and collect the batches."""
    batches = [(int(t), emg.poll(int(t))) for t in poll_times_ns]
    stamps = [b.stamp_ns for _, b in batches if len(b)]
    samples = [b.samples for _, b in batches if len(b)]
    return Run(np.concatenate(stamps) if stamps else np.zeros(0, np.int64),
               np.concatenate(samples) if samples else np.zeros((0, EMG_CHANNELS), np.int8),
               sum(b.lost for _, b in batches), batches)


def run_config(cfg: SimEmgConfig, step_ns: int, end_ns: int) -> Run:
    """Open a fresh SimEmg, poll every ``step_ns`` from t0 and once more at ``end_ns``."""
    emg = SimEmg(cfg)
    emg.open()
    times = list(range(cfg.t0_ns, cfg.t0_ns + end_ns, step_ns)) + [cfg.t0_ns + end_ns]
    return poll_run(emg, times)


# ------------------------------------------------------------- stream shape
def test_one_second_of_1ms_polling_gives_200_samples_5ms_apart() -> None:
    t0 = 123 * S  # a caller clock that does not start at zero
    run = run_config(SimEmgConfig(t0_ns=t0), 1 * MS, 1 * S + 50 * MS)
    within = run.stamps[run.stamps < t0 + 1 * S]
    assert within.shape == (200,)
    assert run.stamps.dtype == np.int64
    np.testing.assert_array_equal(within, t0 + np.arange(200) * 5 * MS)
    assert np.all(np.diff(run.stamps) == 5 * MS)
    assert run.samples.dtype == np.int8 and run.samples.shape == (run.stamps.shape[0], EMG_CHANNELS)
    assert run.lost == 0
    for now, batch in run.batches:
        assert isinstance(batch, EmgBatch)
        assert batch.samples.dtype == np.int8 and batch.samples.shape == (len(batch), EMG_CHANNELS)
        # Whole notifications only, never a sample before it was measured.
        assert len(batch) % 2 == 0
        if len(batch):
            assert batch.stamp_ns[-1] <= now


def test_samples_arrive_in_bursts_per_connection_event() -> None:
    interval_s = 0.030
    run = run_config(SimEmgConfig(conn_interval_s=interval_s), 1 * MS, 1 * S)
    # One burst per connection event (about 33 per second), not one per
    # notification (100 per second).
    assert abs(run.data_polls - 1 / interval_s) <= 2
    sizes = [len(b) for _, b in run.batches if len(b)]
    assert np.mean(sizes) == pytest.approx(6.0, abs=0.5)  # 3 notifications of 2 samples
    # Without jitter a notification waits at most one interval after its second sample.
    for now, batch in run.batches:
        if len(batch):
            assert now - batch.stamp_ns[-1] <= round(interval_s * S)
            assert (now - 0) % round(interval_s * S) == 0  # data comes only at connection events


def test_default_interval_delivers_each_notification_at_its_own_event() -> None:
    # 7.5 ms events are more frequent than notifications (10 ms): no bursts.
    run = run_config(SimEmgConfig(), 1 * MS, 1 * S)
    assert run.data_polls == 100


def test_jitter_delays_events_but_keeps_order_and_values() -> None:
    plain = run_config(SimEmgConfig(conn_interval_s=0.015, seed=5), 1 * MS, 2 * S)
    late = run_config(SimEmgConfig(conn_interval_s=0.015, jitter_s=0.010, seed=5), 1 * MS, 2 * S)
    n = min(plain.stamps.shape[0], late.stamps.shape[0])
    np.testing.assert_array_equal(plain.stamps[:n], late.stamps[:n])
    np.testing.assert_array_equal(plain.samples[:n], late.samples[:n])

    def latency(run: Run) -> np.ndarray:
        return np.array([now - b.stamp_ns[-1] for now, b in run.batches if len(b)])

    assert latency(late).mean() > latency(plain).mean() + 2 * MS
    assert np.all(np.diff(late.stamps) > 0)


def test_jitter_longer_than_the_interval_keeps_ble_order() -> None:
    # An event late by more than one interval holds back the events after it.
    run = run_config(SimEmgConfig(conn_interval_s=0.0075, jitter_s=0.030, seed=2), 1 * MS, 3 * S)
    assert run.stamps.shape[0] > 550
    np.testing.assert_array_equal(np.diff(run.stamps), 5 * MS)
    assert run.lost == 0


# ------------------------------------------------------------ determinism
def test_polling_pattern_does_not_change_the_stream() -> None:
    cfg = SimEmgConfig(conn_interval_s=0.0125, loss_prob=0.1, jitter_s=0.004, seed=11,
                       activation_times_s=(0.0, 1.0, 2.0), activation_values=(0.05, 0.9, 0.2))
    end = 3 * S
    fine = run_config(cfg, 1 * MS, end)
    coarse = run_config(cfg, 37 * MS, end)
    rng = np.random.default_rng(3)
    irregular_times = np.r_[np.cumsum(rng.integers(0, 60 * MS, 200)), end]
    emg = SimEmg(cfg)
    emg.open()
    irregular = poll_run(emg, irregular_times[irregular_times <= end])
    assert fine.stamps.shape[0] > 500
    for other in (coarse, irregular):
        np.testing.assert_array_equal(fine.stamps, other.stamps)
        np.testing.assert_array_equal(fine.samples, other.samples)
        assert fine.lost == other.lost
    assert coarse.data_polls < fine.data_polls


def test_same_seed_identical_different_seed_differs() -> None:
    a = run_config(SimEmgConfig(seed=1), 10 * MS, 1 * S)
    b = run_config(SimEmgConfig(seed=1), 10 * MS, 1 * S)
    c = run_config(SimEmgConfig(seed=2), 10 * MS, 1 * S)
    np.testing.assert_array_equal(a.samples, b.samples)
    np.testing.assert_array_equal(a.stamps, c.stamps)
    assert np.mean(a.samples != c.samples) > 0.5


def test_link_parameters_do_not_change_sample_values() -> None:
    clean = run_config(SimEmgConfig(seed=4), 5 * MS, 3 * S)
    lossy = run_config(SimEmgConfig(seed=4, loss_prob=0.3, jitter_s=0.002), 5 * MS, 3 * S)
    index = (clean.stamps - clean.stamps[0]) // SAMPLE_PERIOD_NS
    position = dict(zip(index.tolist(), range(index.shape[0]), strict=True))
    rows = [position[k] for k in ((lossy.stamps - clean.stamps[0]) // SAMPLE_PERIOD_NS).tolist()]
    np.testing.assert_array_equal(clean.samples[rows], lossy.samples)


# ------------------------------------------------------------------ losses
def test_loss_prob_drops_notifications_and_lost_counts_the_gaps() -> None:
    run = run_config(SimEmgConfig(loss_prob=0.2, seed=9), 3 * MS, 20 * S)
    k = run.stamps // SAMPLE_PERIOD_NS
    assert np.all(np.diff(k) > 0)  # never duplicated, in order
    assert np.all(k[0::2] % 2 == 0) and np.all(k[1::2] == k[0::2] + 1)  # whole notifications
    span = int(k[-1] - k[0] + 1)
    missing = span - k.shape[0]
    assert run.lost == missing
    assert missing / span == pytest.approx(0.2, abs=0.03)
    # Each batch reports exactly the gap before it (relative to the previous batch).
    last = None
    for _, batch in run.batches:
        if len(batch):
            kb = batch.stamp_ns // SAMPLE_PERIOD_NS
            expected = 0 if last is None else int(kb[0] - last - 1)
            expected += int(np.sum(np.diff(kb) - 1))
            assert batch.lost == expected
            last = int(kb[-1])
        else:
            assert batch.lost == 0


def test_status_counts_received_and_lost() -> None:
    emg = SimEmg(SimEmgConfig(loss_prob=0.25, seed=2, battery_pct=55))
    emg.open()
    run = poll_run(emg, range(0, 5 * S, 4 * MS))
    st = emg.status()
    assert st.connected and st.battery_pct == 55
    assert st.received_samples == run.stamps.shape[0]
    assert st.lost_samples == run.lost > 0
    assert st.last_sample_ns == run.stamps[-1]


# ------------------------------------------------------------------- signal
def test_stronger_activation_gives_larger_envelope_and_higher_stiffness(synthetic_trials) -> None:
    calibration = estimate_calibration([t.emg for t in synthetic_trials])
    rms = {}
    stiffness = {}
    for level in (0.06, 0.1, 0.8):
        emg = SimEmg(SimEmgConfig(activation_level=level, seed=21))
        emg.open()
        filt = EmgStiffnessFilter(calibration)
        x, chunks = [], []
        for now in range(0, 3 * S, 1 * MS):
            batch = emg.poll(now)
            if len(batch):
                x.append(filt.process(batch.samples))
                chunks.append(batch.samples)
        raw = np.concatenate(chunks).astype(float)
        rms[level] = np.sqrt(np.mean((raw - raw.mean(axis=0)) ** 2, axis=0))
        stiffness[level] = float(np.mean(x[len(x) // 2:]))  # after the envelope settled
    assert np.all(rms[0.8] > 4 * rms[0.1])
    assert stiffness[0.8] > stiffness[0.1] + 1.0
    # The demonstrator's rest level looks like the recordings' rest.
    assert stiffness[0.06] < stiffness[0.1] < 1.5


def test_activation_profile_is_followed_in_time() -> None:
    cfg = SimEmgConfig(activation_times_s=(0.0, 1.0, 1.01, 2.0), activation_values=(0.05, 0.05, 0.6, 0.6),
                       t0_ns=5 * S)
    run = run_config(cfg, 2 * MS, 2 * S)
    t_s = (run.stamps - cfg.t0_ns) / S
    centred = run.samples.astype(float) - np.asarray(cfg.offsets_counts)
    before = np.sqrt(np.mean(centred[(t_s > 0.2) & (t_s < 0.95)] ** 2))
    after = np.sqrt(np.mean(centred[(t_s > 1.2) & (t_s < 1.95)] ** 2))
    assert after > 6 * before


def test_channel_spread_follows_the_demonstrator_noise_model() -> None:
    cfg = SimEmgConfig(activation_level=0.3, seed=8)
    run = run_config(cfg, 50 * MS, 60 * S)
    std = run.samples.astype(float).std(axis=0)
    gains = np.asarray(cfg.gains_counts)
    expected = np.sqrt((0.3 * gains) ** 2 + cfg.noise_floor_counts ** 2 + 1 / 12)  # + rounding
    np.testing.assert_allclose(std, expected, rtol=0.03)
    mean = run.samples.astype(float).mean(axis=0)
    np.testing.assert_allclose(mean, cfg.offsets_counts, atol=0.5)


def test_carrier_is_band_limited_like_the_demonstrator() -> None:
    cfg = SimEmgConfig(activation_level=0.5, seed=6)
    run = run_config(cfg, 100 * MS, 60 * S)
    f, p = signal.welch(run.samples.astype(float), fs=200.0, nperseg=256, axis=0)
    total = p.sum(axis=0)
    in_band = p[(f >= 20) & (f <= 90)].sum(axis=0) / total
    below = p[f <= 12].sum(axis=0) / total
    assert np.all(in_band > 0.9)
    assert np.all(below < 0.01)


def test_full_activation_saturates_at_int8() -> None:
    run = run_config(SimEmgConfig(activation_level=1.0, seed=3), 20 * MS, 5 * S)
    assert run.samples.max() == 127 and run.samples.min() == -128


# -------------------------------------------------------------- link window
def test_disconnect_window_stops_the_stream_and_it_resumes() -> None:
    emg = SimEmg(SimEmgConfig(disconnect_at_s=1.0, reconnect_at_s=2.0, seed=1))
    emg.open()
    seen = []
    for now in range(0, 3 * S, 1 * MS):
        batch = emg.poll(now)
        st = emg.status()
        in_window = 1 * S <= now < 2 * S
        assert st.connected is (not in_window)
        if in_window:
            assert len(batch) == 0
            assert st.last_sample_ns is not None and st.last_sample_ns < 1 * S
        seen.append(batch.stamp_ns)
        assert batch.lost == 0  # the outage is not counted as link loss
    stamps = np.concatenate(seen)
    assert not np.any((stamps >= 1 * S) & (stamps < 2 * S))
    assert stamps[stamps < 1 * S][-1] >= 1 * S - 20 * MS  # streaming up to the drop
    after = stamps[stamps >= 2 * S]
    assert after.shape[0] == pytest.approx(200, abs=4)
    assert after[0] < 2 * S + 20 * MS
    assert np.all(np.diff(after) == 5 * MS)


def test_disconnect_without_reconnect_never_resumes() -> None:
    run = run_config(SimEmgConfig(disconnect_at_s=0.5), 1 * MS, 2 * S)
    assert run.stamps.shape[0] > 90 and run.stamps.max() < 0.5 * S


# ---------------------------------------------------------------- lifecycle
def test_poll_outside_the_lifecycle_raises_not_open() -> None:
    emg = SimEmg()
    with pytest.raises(NotOpen) as info:
        emg.poll(0)
    assert isinstance(info.value, DeviceError) and info.value.device == "emg/sim"
    emg.close()  # close before open is harmless
    emg.open()
    emg.poll(10 * MS)
    emg.close()
    emg.close()
    assert not emg.is_open and not emg.status().connected
    with pytest.raises(NotOpen):
        emg.poll(20 * MS)


def test_reopen_discards_what_arrived_while_closed() -> None:
    emg = SimEmg()
    emg.open()
    first = poll_run(emg, range(0, 1 * S, 1 * MS))
    emg.close()
    emg.open()
    st = emg.status()
    assert st.received_samples == 0 and st.last_sample_ns is None
    assert len(emg.poll(2 * S)) == 0  # the host was not subscribed in between
    later = poll_run(emg, range(2 * S, 3 * S, 1 * MS))
    assert later.stamps[0] > 2 * S - 10 * MS
    assert later.stamps[0] > first.stamps[-1]
    assert later.lost == 0
    assert emg.status().received_samples == later.stamps.shape[0]


def test_context_manager_opens_and_closes() -> None:
    with SimEmg() as emg:
        assert emg.is_open
        assert isinstance(emg.poll(0), EmgBatch)
    assert not emg.is_open


def test_config_must_be_a_sim_emg_config() -> None:
    with pytest.raises(ValueError, match="SimEmgConfig"):
        SimEmg({"seed": 1})  # type: ignore[arg-type]


# --------------------------------------------------------------- validation
@pytest.mark.parametrize(("changes", "field"), [
    ({"activation_level": 1.5}, "activation_level"),
    ({"activation_level": float("nan")}, "activation_level"),
    ({"activation_times_s": (0.0, 1.0), "activation_values": (0.1,)}, "activation_values"),
    ({"activation_times_s": (1.0, 0.5), "activation_values": (0.1, 0.2)}, "activation_times_s"),
    ({"activation_times_s": (0.0,), "activation_values": (1.2,)}, "activation_values"),
    ({"activation_times_s": (0.0,), "activation_values": (0.2,), "activation_level": 0.3},
     "activation_level"),
    ({"t0_ns": 1.5}, "t0_ns"),
    ({"conn_interval_s": 0.001}, "conn_interval_s"),
    ({"conn_interval_s": 5.0}, "conn_interval_s"),
    ({"loss_prob": 1.0}, "loss_prob"),
    ({"loss_prob": -0.1}, "loss_prob"),
    ({"jitter_s": -0.001}, "jitter_s"),
    ({"battery_pct": 101}, "battery_pct"),
    ({"battery_pct": True}, "battery_pct"),
    ({"seed": -1}, "seed"),
    ({"gains_counts": (1.0,) * 7}, "gains_counts"),
    ({"offsets_counts": (200,) * 8}, "offsets_counts"),
    ({"noise_floor_counts": -1.0}, "noise_floor_counts"),
    ({"band_hz": (20.0, 120.0)}, "band_hz"),
    ({"band_taper_hz": 0.0}, "band_taper_hz"),
    ({"disconnect_at_s": -1.0}, "disconnect_at_s"),
    ({"reconnect_at_s": 2.0}, "reconnect_at_s"),
    ({"disconnect_at_s": 2.0, "reconnect_at_s": 1.0}, "reconnect_at_s"),
])
def test_config_errors_name_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ValueError, match=rf"SimEmgConfig\.{field}"):
        SimEmgConfig(**changes)


def test_config_defaults_come_from_the_demonstrator() -> None:
    from reflexd.sim_backend.demonstrator.config import DemoConfig

    demo, cfg = DemoConfig(), SimEmgConfig()
    assert cfg.gains_counts == demo.emg_gains_counts
    assert cfg.offsets_counts == tuple(float(o) for o in demo.emg_offsets_counts)
    assert cfg.noise_floor_counts == demo.emg_floor_counts
    assert cfg.band_hz == demo.emg_band_hz and cfg.band_taper_hz == demo.emg_band_taper_hz
    assert cfg.conn_interval_s == 0.0075 and cfg.loss_prob == 0.0
    # Arrays are accepted and stored immutably.
    prof = SimEmgConfig(activation_times_s=np.array([0.0, 1.0]), activation_values=np.array([0.1, 0.2]))
    assert prof.activation_times_s == (0.0, 1.0)
