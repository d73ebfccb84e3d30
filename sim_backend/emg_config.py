"""Configuration of the simulated MYO armband: :class:`SimEmgConfig` and its validation.

A frozen dataclass validated on construction (errors name the field,
``SimEmgConfig.<field> ...``), with its validation helpers, the BLE
connection-interval bounds it enforces and the demonstrator defaults
(:class:`~reflexd.sim_backend.demonstrator.config.DemoConfig`) its channel and band
fields start from, and :func:`calibration_activation`, the simulated operator's
activation over an EMG calibration protocol. The armband it configures is
:class:`~reflexd.sim_backend.emg.SimEmg`, whose module docstring explains the
stream, the losses and the link window.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from reflexd.checks import float_array
from reflexd.drivers.types import EMG_CHANNELS, EMG_RATE_HZ
from reflexd.sim_backend.demonstrator.config import DemoConfig

__all__ = ["REST_ACTIVATION", "SimEmgConfig", "calibration_activation"]

# BLE allows connection intervals from 7.5 ms to 4 s (Bluetooth Core Specification, LL connection
# parameters); a value outside cannot be negotiated with a real armband.
_CONN_INTERVAL_MIN_S = 0.0075
_CONN_INTERVAL_MAX_S = 4.0
_DEMO = DemoConfig()
#: The activation of a :class:`SimEmgConfig` with neither a level nor a profile:
#: the demonstrator's rest level (``DemoConfig.emg_rest_level``), dimensionless.
REST_ACTIVATION: float = _DEMO.emg_rest_level


def _is_real(v: object) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _is_int(v: object) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _float_tuple(value: object, name: str) -> tuple[float, ...]:
    arr = float_array(value, f"SimEmgConfig.{name}", "a sequence of numbers")
    if arr.ndim != 1:
        raise ValueError(f"SimEmgConfig.{name} must be 1-D, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"SimEmgConfig.{name} must be finite, got {value!r}")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class SimEmgConfig:
    """Configuration of the simulated armband, validated on construction.

    Activation (dimensionless, in [0, 1]; the demonstrator's ``a(t)``): either
    a constant ``activation_level`` or a profile ``activation_times_s`` /
    ``activation_values`` (times in s after ``t0_ns``, strictly increasing;
    linear interpolation, the end values held outside). With neither, the
    demonstrator's rest level ``DemoConfig.emg_rest_level`` (0.06).

    Attributes:
        activation_level: constant activation, or None.
        activation_times_s: (M,) profile times, s after ``t0_ns``.
        activation_values: (M,) profile activations.
        t0_ns: time of sample 0 on the caller's clock, ns (give the clock's
            reading at ``open()``).
        conn_interval_s: BLE connection interval, s, in [0.0075, 4].
        loss_prob: probability that a notification is lost, in [0, 1).
        jitter_s: largest extra delay of a connection event, s (uniform in
            [0, jitter_s]), >= 0.
        battery_pct: battery level reported by ``status()``, 0..100, or None
            (BlueZ often hides the battery service).
        seed: non-negative integer seed of every random draw.
        gains_counts: (8,) channel gains ``g_c``, counts per unit activation.
        offsets_counts: (8,) channel offsets, counts, within int8.
        noise_floor_counts: standard deviation of the white floor, counts.
        band_hz: (lo, hi) pass band of the EMG carrier, Hz, 0 < lo < hi < 100.
        band_taper_hz: width of the raised-cosine band edges, Hz, > 0.
        disconnect_at_s: link drop, s after ``t0_ns``, or None (never).
        reconnect_at_s: link back, s after ``t0_ns`` (> ``disconnect_at_s``),
            or None (never, once dropped).

    Raises:
        ValueError: naming the field (``SimEmgConfig.<field> ...``).
    """

    activation_level: float | None = None
    activation_times_s: Sequence[float] = ()
    activation_values: Sequence[float] = ()
    t0_ns: int = 0
    conn_interval_s: float = 0.0075
    loss_prob: float = 0.0
    jitter_s: float = 0.0
    battery_pct: int | None = 87
    seed: int = 0
    gains_counts: Sequence[float] = _DEMO.emg_gains_counts
    offsets_counts: Sequence[float] = _DEMO.emg_offsets_counts
    noise_floor_counts: float = _DEMO.emg_floor_counts
    band_hz: Sequence[float] = _DEMO.emg_band_hz
    band_taper_hz: float = _DEMO.emg_band_taper_hz
    disconnect_at_s: float | None = None
    reconnect_at_s: float | None = None

    def __post_init__(self) -> None:
        self._check_activation()
        if not _is_int(self.t0_ns):
            raise ValueError(f"SimEmgConfig.t0_ns must be an integer (ns), got {self.t0_ns!r}")
        object.__setattr__(self, "t0_ns", int(self.t0_ns))
        ci = self.conn_interval_s
        if not (_is_real(ci) and _CONN_INTERVAL_MIN_S - 1e-12 <= ci <= _CONN_INTERVAL_MAX_S):
            raise ValueError(f"SimEmgConfig.conn_interval_s must be in [{_CONN_INTERVAL_MIN_S}, "
                             f"{_CONN_INTERVAL_MAX_S}] s (BLE), got {ci!r}")
        if not (_is_real(self.loss_prob) and 0.0 <= self.loss_prob < 1.0):
            raise ValueError(f"SimEmgConfig.loss_prob must be in [0, 1), got {self.loss_prob!r}")
        for name in ("jitter_s", "noise_floor_counts"):
            v = getattr(self, name)
            if not (_is_real(v) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"SimEmgConfig.{name} must be finite and >= 0, got {v!r}")
        bp = self.battery_pct
        if bp is not None and not (_is_int(bp) and 0 <= bp <= 100):
            raise ValueError(f"SimEmgConfig.battery_pct must be an integer in 0..100 or None, got {bp!r}")
        if not (_is_int(self.seed) and self.seed >= 0):
            raise ValueError(f"SimEmgConfig.seed must be a non-negative integer, got {self.seed!r}")
        self._check_channels()
        self._check_band()
        self._check_link_window()

    def _check_activation(self) -> None:
        times = _float_tuple(self.activation_times_s, "activation_times_s")
        values = _float_tuple(self.activation_values, "activation_values")
        object.__setattr__(self, "activation_times_s", times)
        object.__setattr__(self, "activation_values", values)
        if len(times) != len(values):
            raise ValueError(f"SimEmgConfig.activation_values must have one value per "
                             f"activation_times_s entry ({len(times)}), got {len(values)}")
        if times:
            if self.activation_level is not None:
                raise ValueError("SimEmgConfig.activation_level must be None when a profile "
                                 "(activation_times_s, activation_values) is given")
            if any(b <= a for a, b in zip(times[:-1], times[1:], strict=True)):
                raise ValueError("SimEmgConfig.activation_times_s must be strictly increasing")
            if any(not 0.0 <= v <= 1.0 for v in values):
                raise ValueError(f"SimEmgConfig.activation_values must lie in [0, 1], got {values!r}")
            return
        level = self.activation_level
        if level is None:
            return
        if not (_is_real(level) and 0.0 <= level <= 1.0):
            raise ValueError(f"SimEmgConfig.activation_level must be in [0, 1], got {level!r}")
        object.__setattr__(self, "activation_level", float(level))

    def _check_channels(self) -> None:
        gains = _float_tuple(self.gains_counts, "gains_counts")
        offsets = _float_tuple(self.offsets_counts, "offsets_counts")
        if len(gains) != EMG_CHANNELS or min(gains) < 0.0:
            raise ValueError(f"SimEmgConfig.gains_counts must be {EMG_CHANNELS} numbers >= 0, "
                             f"got {self.gains_counts!r}")
        if len(offsets) != EMG_CHANNELS or any(not -128.0 <= o <= 127.0 for o in offsets):
            raise ValueError(f"SimEmgConfig.offsets_counts must be {EMG_CHANNELS} numbers within "
                             f"int8 [-128, 127], got {self.offsets_counts!r}")
        object.__setattr__(self, "gains_counts", gains)
        object.__setattr__(self, "offsets_counts", offsets)

    def _check_band(self) -> None:
        band = _float_tuple(self.band_hz, "band_hz")
        nyquist = EMG_RATE_HZ / 2.0
        if len(band) != 2 or not 0.0 < band[0] < band[1] < nyquist:
            raise ValueError(f"SimEmgConfig.band_hz must be (lo, hi) with 0 < lo < hi < {nyquist} Hz, "
                             f"got {self.band_hz!r}")
        object.__setattr__(self, "band_hz", band)
        tp = self.band_taper_hz
        if not (_is_real(tp) and math.isfinite(tp) and tp > 0.0):
            raise ValueError(f"SimEmgConfig.band_taper_hz must be finite and > 0, got {tp!r}")

    def _check_link_window(self) -> None:
        d, r = self.disconnect_at_s, self.reconnect_at_s
        if d is not None and not (_is_real(d) and math.isfinite(d) and d >= 0.0):
            raise ValueError(f"SimEmgConfig.disconnect_at_s must be finite and >= 0 or None, got {d!r}")
        if r is not None:
            if d is None:
                raise ValueError("SimEmgConfig.reconnect_at_s needs disconnect_at_s")
            if not (_is_real(r) and math.isfinite(r) and r > d):
                raise ValueError(f"SimEmgConfig.reconnect_at_s must be finite and > disconnect_at_s "
                                 f"({d!r}), got {r!r}")


def calibration_activation(contractions_s: Sequence[tuple[float, float]], end_s: float, *,
                           rest_level: float = REST_ACTIVATION, mvc_level: float = 1.0,
                           reaction_s: float = 0.25, rise_s: float = 0.4, fall_s: float = 0.3,
                           period_s: float = 0.005) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The simulated operator's activation over a calibration protocol (synthetic).

    At ``rest_level`` (the demonstrator's rest, 0.06) everywhere except the
    prompted contractions ``(start_s, end_s)``: each begins ``reaction_s``
    after its prompt (a simple reaction time), rises to ``mvc_level`` (1.0:
    the activation scale's maximal voluntary contraction) over ``rise_s``,
    holds, and relaxes ``reaction_s`` after the prompt ends, over ``fall_s``
    (raised-cosine ramps). Sampled every ``period_s`` from 0 to ``end_s``.

    Returns:
        (times_s, values) for :attr:`SimEmgConfig.activation_times_s` /
        :attr:`SimEmgConfig.activation_values`.

    Raises:
        ValueError: levels outside [0, 1], non-positive durations, or a
            contraction whose end is not after its start.
    """
    for name, v in (("rest_level", rest_level), ("mvc_level", mvc_level)):
        if not (_is_real(v) and 0.0 <= v <= 1.0):
            raise ValueError(f"calibration_activation: {name} must be in [0, 1], got {v!r}")
    for name, v in (("end_s", end_s), ("reaction_s", reaction_s), ("rise_s", rise_s),
                    ("fall_s", fall_s), ("period_s", period_s)):
        if not (_is_real(v) and math.isfinite(v) and v > 0.0):
            raise ValueError(f"calibration_activation: {name} must be finite and > 0, got {v!r}")
    t = np.arange(0.0, end_s + period_s / 2, period_s)
    a = np.full(t.shape, float(rest_level))
    for start, end in contractions_s:
        if not end > start:
            raise ValueError(f"calibration_activation: contraction ({start!r}, {end!r}) "
                             "must end after it starts")
        up = np.clip((t - start - reaction_s) / rise_s, 0.0, 1.0)
        down = np.clip((t - end - reaction_s) / fall_s, 0.0, 1.0)
        shape = (0.5 - 0.5 * np.cos(np.pi * up)) * (0.5 + 0.5 * np.cos(np.pi * down))
        a = np.maximum(a, rest_level + (mvc_level - rest_level) * shape)
    return tuple(t.tolist()), tuple(a.tolist())
