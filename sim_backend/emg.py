"""Simulated MYO armband: raw EMG as the host receives it over BLE (backend ``"sim"``).

What is modelled (the MYO's raw EMG stream as it reaches a host), and nothing more: the armband samples
8 int8 channels at 200 Hz and sends them as notifications of two consecutive
samples (100 notifications/s, the pair 5 ms apart). A notification is queued
when its second sample has been measured (its *generation time*) and reaches
the host at the first BLE connection event at or after that time; a connection
event can be late by a random extra delay (``jitter_s``), and a late event
delays the ones after it (BLE delivers in order). Notifications can be lost
(``loss_prob``) and the link can drop for a while (``disconnect_at_s`` ..
``reconnect_at_s``). The payload carries no timestamp and no sequence number,
so the batches carry what a host driver reconstructs: the nominal 200 Hz
sample clock ``t0_ns + k * 5 ms`` and the number of samples known lost from
gaps in that sample counter. Nothing here exposes the activation or the noise
behind the counts.

Signal. Sample k is generated from the activation ``a(t_k)``, ``t_k = k / 200``
s after ``t0_ns``, with the noise model of the simulated demonstrator
(:mod:`reflexd.sim_backend.demonstrator.trials`), whose configuration values are the
defaults here::

    raw_c = clip(rint(offset_c + g_c a(t_k) n_c(k) + floor w_c(k)), -128, 127)

``n_c`` is unit-variance white noise band-passed to ``band_hz`` with raised-
cosine edges of width ``band_taper_hz``, ``w_c`` unit white noise. The
demonstrator shapes its band in the FFT domain over a whole trial; a stream
cannot, so here the same magnitude response is realised by a causal
linear-phase FIR (``_FIR_TAPS`` taps, designed with ``scipy.signal.firwin2``)
scaled to unit noise gain, whose input history is carried from one block to
the next (and starts on white noise, so the carrier is stationary from
sample 0). Per-trial normalisation, which the demonstrator applies, has no
streaming equivalent: the variance is 1 in expectation.

Losses and the link window. ``lost`` counts the samples missing from the
sample counter between two received notifications of one connection: the
first notification received after ``open()`` or after a reconnect anchors the
counter (a host cannot know what it missed before its first arrival), so the
outage itself and notifications queued when the link dropped (they die with
it) are not counted. Stamps after a reconnect stay on the armband's grid
``t0_ns + k * 5 ms``; ``status().connected`` is False inside the window.

Determinism. The stream is computed in fixed blocks of ``_BLOCK_NOTIFICATIONS``
notifications, each from four independent generators spawned from ``seed``
(band noise, floor noise, loss draws, connection-event delays), so the samples,
their delivery times and the losses depend only on the configuration, never on
when or how often :meth:`SimEmg.poll` is called. Changing ``loss_prob``,
``jitter_s`` or the disconnect window changes which samples arrive and when,
not their values.

Cost (development machine, 2 cores, ``OPENBLAS_NUM_THREADS=1``, medians):
a poll with nothing new takes about 0.2-0.3 us (one integer comparison, a
shared empty batch); a poll returning a burst about 4 us; generating a block
of 16 notifications 47 us (60 us with loss, jitter and a link window), i.e.
3-4 us per notification, paid by the poll that first needs the block.
No I/O, no threads, no clock reads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from reflexd.checks import config_or_default
from reflexd.drivers.emg import Emg, empty_batch
from reflexd.drivers.types import EMG_CHANNELS, EMG_RATE_HZ, EmgBatch, EmgStatus
from reflexd.sim_backend.emg_config import REST_ACTIVATION, SimEmgConfig

__all__ = ["SimEmg", "SAMPLE_PERIOD_NS", "SAMPLES_PER_NOTIFICATION"]

#: Nominal sample period of the MYO raw stream, ns (200 Hz).
SAMPLE_PERIOD_NS = round(1e9 / EMG_RATE_HZ)
#: Samples per BLE notification (16 bytes = 2 x 8 int8).
SAMPLES_PER_NOTIFICATION = 2

# 63 taps resolve the 5 Hz raised-cosine edges at 200 Hz (the band's Welch PSD
# matches the demonstrator's within the estimate's scatter); the FIR's 155 ms
# delay is irrelevant for noise.
_FIR_TAPS = 63
# Blocks amortise numpy's per-call overhead; 16 notifications (160 ms of
# stream) keep the poll that generates a block well below 0.1 ms.
_BLOCK_NOTIFICATIONS = 16
_NOTIFICATION_NS = SAMPLES_PER_NOTIFICATION * SAMPLE_PERIOD_NS
_NEVER_NS = np.iinfo(np.int64).max


_EMPTY = empty_batch(readonly=True)


def _band_response(f_hz: np.ndarray, band_hz: tuple[float, float], taper_hz: float) -> np.ndarray:
    """The demonstrator's band-pass magnitude: raised-cosine edges below lo and above hi."""
    lo, hi = band_hz
    up = 0.5 - 0.5 * np.cos(np.pi * np.clip((f_hz - (lo - taper_hz)) / taper_hz, 0.0, 1.0))
    down = 0.5 - 0.5 * np.cos(np.pi * np.clip(((hi + taper_hz) - f_hz) / taper_hz, 0.0, 1.0))
    return up * down


def _band_fir(band_hz: tuple[float, float], taper_hz: float) -> np.ndarray:
    """(_FIR_TAPS,) linear-phase FIR with the band's magnitude and unit noise gain (sum h^2 = 1)."""
    f = np.linspace(0.0, EMG_RATE_HZ / 2.0, 1001)
    taps = signal.firwin2(_FIR_TAPS, f, _band_response(f, band_hz, taper_hz), fs=EMG_RATE_HZ)
    # Unit noise gain: unit white noise in, unit variance out, as the
    # demonstrator's carrier is normalised to unit variance.
    return taps / math.sqrt(float(np.sum(taps * taps)))


def _block_fir_matrix(taps: np.ndarray) -> np.ndarray:
    """(S, S + L - 1) Toeplitz matrix applying the FIR to one block of S samples.

    Row n holds the taps reversed at columns n .. n + L - 1, so
    ``M @ concat(last L - 1 inputs, S new inputs)`` is the causal FIR output of
    the S new samples. One small matrix product per block costs far less than
    ``scipy.signal.lfilter`` with carried state (about 3 us against 37 us).
    """
    n_taps = taps.shape[0]
    ns = _BLOCK_NOTIFICATIONS * SAMPLES_PER_NOTIFICATION
    m = np.zeros((ns, ns + n_taps - 1))
    for n in range(ns):
        m[n, n:n + n_taps] = taps[::-1]
    m.setflags(write=False)
    return m


@dataclass(frozen=True)
class _Block:
    """Delivered samples of one block of notifications, in delivery order (read-only arrays).

    ``due_ns`` (n,) delivery time of each sample's notification; ``cum_lost``
    (n,) samples lost in gaps up to and including the one before this
    sample's notification; ``horizon_ns`` delivery time of the block's last
    notification, delivered or not (nothing later is due before it).
    """

    due_ns: np.ndarray
    stamp_ns: np.ndarray
    samples: np.ndarray
    cum_lost: np.ndarray
    horizon_ns: int


class SimEmg(Emg):
    """Simulated MYO armband (module docstring), registered as ``"sim"``.

    Lifecycle: construct (no I/O) -> :meth:`open` ->
    :meth:`poll` / :meth:`status` -> :meth:`close` (safe twice; ``with``
    supported). The simulated armband streams from ``config.t0_ns`` whether or
    not the host is subscribed: the first poll after the *first* ``open()``
    returns everything delivered since ``t0_ns``; after a re-open the first
    poll discards (without counting it lost) what was delivered while closed,
    since the host was not subscribed. Counters in :meth:`status` restart at
    every ``open()``.

    Args:
        config: the armband; default ``SimEmgConfig()`` (rest activation,
            stream from t = 0).

    Raises:
        ValueError: ``config`` is not a :class:`SimEmgConfig`.
    """

    backend = "sim"

    def __init__(self, config: SimEmgConfig | None = None) -> None:
        super().__init__()
        cfg = config_or_default(config, SimEmgConfig, "SimEmg")
        self.config = cfg
        lo_hz, hi_hz = cfg.band_hz
        self._fir_matrix = _block_fir_matrix(_band_fir((lo_hz, hi_hz), cfg.band_taper_hz))
        self._gains = np.asarray(cfg.gains_counts, dtype=np.float64)
        self._offsets = np.asarray(cfg.offsets_counts, dtype=np.float64)
        if cfg.activation_times_s:
            self._act_t = np.asarray(cfg.activation_times_s, dtype=np.float64)
            self._act_v = np.asarray(cfg.activation_values, dtype=np.float64)
            self._act_level = 0.0
        else:
            self._act_t = None
            self._act_v = None
            self._act_level = (REST_ACTIVATION if cfg.activation_level is None
                               else cfg.activation_level)
        self._interval_ns = round(cfg.conn_interval_s * 1e9)
        self._jitter_ns = round(cfg.jitter_s * 1e9)
        t0 = cfg.t0_ns
        self._disc_ns = None if cfg.disconnect_at_s is None else t0 + round(cfg.disconnect_at_s * 1e9)
        self._reconn_ns = None if cfg.reconnect_at_s is None else t0 + round(cfg.reconnect_at_s * 1e9)
        # First notification whose first sample is measured after the link is back.
        self._j_reconnect = (_NEVER_NS if self._reconn_ns is None
                             else -(-(self._reconn_ns - t0) // _NOTIFICATION_NS))
        self._ever_opened = False
        self._now_ns: int | None = None    # latest poll time, kept across close/open
        self._opened_after_ns: int | None = None  # latest poll time before the latest open
        self._reset_stream()
        self._reset_session()

    # ------------------------------------------------------------ lifecycle
    def _open(self) -> None:
        self._reset_session()
        # the link events status() counts are those after this open
        self._opened_after_ns = self._now_ns
        if self._ever_opened:
            # Force the slow path once: the first poll discards the backlog.
            self._discard_backlog = True
            self._next_check_ns = -_NEVER_NS
        self._ever_opened = True

    def _close(self) -> None:
        # Nothing to release: the simulated armband keeps streaming (its
        # stream state is kept), only the host-side session ends.
        return

    def _reset_stream(self) -> None:
        """Armband-side state: generators, filter state, schedule (kept across close/open)."""
        carrier, floor, loss, jitter = np.random.SeedSequence(self.config.seed).spawn(4)
        self._rng_carrier = np.random.default_rng(carrier)
        self._rng_floor = np.random.default_rng(floor)
        self._rng_loss = np.random.default_rng(loss)
        self._rng_jitter = np.random.default_rng(jitter)
        # Start the FIR on white noise, not zeros: the carrier is stationary
        # from sample 0 (a zero state would give the first 62 samples less power).
        self._history = self._rng_carrier.standard_normal((_FIR_TAPS - 1, EMG_CHANNELS))
        self._next_block = 0
        self._last_event = -1
        self._last_event_delay_ns = 0
        self._last_due_ns = self.config.t0_ns
        self._prev_delivered_j = -1
        self._cum_lost = 0
        self._block = self._make_block()
        self._cursor = 0

    def _reset_session(self) -> None:
        """Host-side state: counters of the current open() (the stream is untouched)."""
        self._received = 0
        self._lost_total = 0
        self._last_stamp_ns: int | None = None
        self._anchor = True        # the first received sample anchors the loss counter
        self._lost_base = 0
        self._discard_backlog = False
        self._next_check_ns = self._next_due()

    # ----------------------------------------------------------- generation
    def _make_block(self) -> _Block:
        """Generate the next block of notifications: samples, delivery times, losses."""
        cfg = self.config
        nb = _BLOCK_NOTIFICATIONS
        ns = nb * SAMPLES_PER_NOTIFICATION
        j = self._next_block * nb + np.arange(nb, dtype=np.int64)
        k = self._next_block * ns + np.arange(ns, dtype=np.int64)
        self._next_block += 1

        # Signal: every sample is generated, delivered or not, so the values do
        # not depend on the link parameters.
        if self._act_t is None:
            act = np.full(ns, self._act_level)
        else:
            act = np.interp(k / EMG_RATE_HZ, self._act_t, self._act_v)
        white = self._rng_carrier.standard_normal((ns, EMG_CHANNELS))
        history = np.concatenate((self._history, white))
        carrier = self._fir_matrix @ history
        self._history = history[ns:]
        raw = (self._offsets + self._gains * act[:, None] * carrier
               + cfg.noise_floor_counts * self._rng_floor.standard_normal((ns, EMG_CHANNELS)))
        counts = np.clip(np.rint(raw), -128, 127).astype(np.int8)

        # Schedule: a notification is queued when its second sample is measured
        # and leaves at the first connection event at or after that.
        t0 = cfg.t0_ns
        gen_ns = t0 + (SAMPLES_PER_NOTIFICATION * j + 1) * SAMPLE_PERIOD_NS
        event = -(-(gen_ns - t0) // self._interval_ns)
        due = t0 + event * self._interval_ns
        if self._jitter_ns > 0:
            # One delay per connection event that carries notifications (its
            # burst shares it), drawn in event order; an event that spans two
            # blocks keeps the delay drawn in the first.
            new = event != np.concatenate(([self._last_event], event[:-1]))
            drawn = np.rint(self._rng_jitter.uniform(0.0, self._jitter_ns, int(new.sum())))
            delay = np.concatenate(([self._last_event_delay_ns], drawn))[np.cumsum(new)]
            self._last_event_delay_ns = int(delay[-1])
            due = due + delay.astype(np.int64)
        # In-order delivery: a late event holds back the ones after it.
        due = np.maximum.accumulate(np.concatenate(([self._last_due_ns], due)))[1:]
        self._last_event = int(event[-1])
        self._last_due_ns = int(due[-1])

        delivered = np.ones(nb, dtype=bool)
        if cfg.loss_prob > 0.0:
            delivered &= self._rng_loss.random(nb) >= cfg.loss_prob
        if self._disc_ns is not None:
            # Queued notifications die with the link; the stream restarts after it.
            delivered &= (due < self._disc_ns) | (j >= self._j_reconnect)

        js = j[delivered]
        prev = np.concatenate(([self._prev_delivered_j], js))[:js.size]
        gaps = js - prev - 1
        # The host re-anchors its counter on the first notification after a reconnect.
        gaps[(prev < self._j_reconnect) & (js >= self._j_reconnect)] = 0
        gaps[prev < 0] = 0
        cum = self._cum_lost + np.cumsum(gaps * SAMPLES_PER_NOTIFICATION)
        if js.size:
            self._prev_delivered_j = int(js[-1])
            self._cum_lost = int(cum[-1])

        per_sample = np.repeat(delivered, SAMPLES_PER_NOTIFICATION)
        arrays = (np.repeat(due[delivered], SAMPLES_PER_NOTIFICATION),
                  t0 + k[per_sample] * SAMPLE_PERIOD_NS,
                  counts[per_sample],
                  np.repeat(cum, SAMPLES_PER_NOTIFICATION))
        for a in arrays:
            a.setflags(write=False)
        return _Block(*arrays, horizon_ns=int(due[-1]))

    def _next_due(self) -> int:
        """Earliest time at which a poll can have something to do."""
        if self._cursor < self._block.due_ns.shape[0]:
            return int(self._block.due_ns[self._cursor])
        return self._block.horizon_ns

    # ----------------------------------------------------------------- poll
    def _poll(self, now_ns: int) -> EmgBatch:
        """Samples delivered at or before ``now_ns`` and not returned before.

        Never blocks. ``now_ns`` should not decrease; an earlier time just
        returns nothing new. Returns a shared empty, read-only batch when nothing new
        arrived; otherwise an :class:`EmgBatch` with (n,) int64 nominal stamps
        and (n, 8) int8 counts (read-only views where possible), ``lost`` the
        samples missing from the sample counter since the previous batch.
        """
        self._now_ns = now_ns
        if now_ns < self._next_check_ns:
            return _EMPTY
        parts: list[tuple[_Block, int, int]] = []
        block = self._block
        while True:
            end = int(np.searchsorted(block.due_ns, now_ns, side="right"))
            if end > self._cursor:
                parts.append((block, self._cursor, end))
                self._cursor = end
            if self._cursor < block.due_ns.shape[0] or now_ns < block.horizon_ns:
                break
            block = self._block = self._make_block()
            self._cursor = 0
        self._next_check_ns = self._next_due()
        if self._discard_backlog:
            self._discard_backlog = False
            return _EMPTY
        if not parts:
            return _EMPTY
        if len(parts) == 1:
            b, i, e = parts[0]
            stamps, samples = b.stamp_ns[i:e], b.samples[i:e]
        else:
            stamps = np.concatenate([b.stamp_ns[i:e] for b, i, e in parts])
            samples = np.concatenate([b.samples[i:e] for b, i, e in parts])
        first_b, first_i, _ = parts[0]
        last_b, _, last_e = parts[-1]
        if self._anchor:
            self._lost_base = int(first_b.cum_lost[first_i])
            self._anchor = False
        cum = int(last_b.cum_lost[last_e - 1])
        lost = cum - self._lost_base
        self._lost_base = cum
        self._lost_total += lost
        self._received += int(stamps.shape[0])
        self._last_stamp_ns = int(stamps[-1])
        return EmgBatch(stamps, samples, lost)

    # --------------------------------------------------------------- status
    def _link_up(self, t_ns: int) -> bool:
        if self._disc_ns is None or t_ns < self._disc_ns:
            return True
        return self._reconn_ns is not None and t_ns >= self._reconn_ns

    def _after_open(self, at_ns: int | None, t_ns: int) -> int:
        """1 if a link event at ``at_ns`` (None: never) came after the latest open and by ``t_ns``."""
        since = self._opened_after_ns
        return int(at_ns is not None and at_ns <= t_ns and (since is None or at_ns > since))

    def status(self) -> EmgStatus:
        """Link status as of the latest :meth:`poll` (``t0_ns`` before the first).

        ``connected`` is False when closed or inside the disconnect window;
        ``lost_samples`` / ``received_samples`` count since the latest
        ``open()``; ``disconnects`` / ``reconnects`` are 1 once the window's
        drop / return (``disconnect_at_s`` / ``reconnect_at_s``) has passed after
        the latest ``open()``, else 0; ``last_sample_ns`` is the newest returned
        stamp. Never raises.
        """
        t = self.config.t0_ns if self._now_ns is None else self._now_ns
        return EmgStatus(connected=self.is_open and self._link_up(t),
                         battery_pct=self.config.battery_pct,
                         received_samples=self._received,
                         lost_samples=self._lost_total,
                         reconnects=self._after_open(self._reconn_ns, t),
                         disconnects=self._after_open(self._disc_ns, t),
                         last_sample_ns=self._last_stamp_ns)
