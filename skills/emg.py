"""EMG -> muscle stiffness factor X^sf (the paper's Remark 4 and eq. 37).

Input: MYO raw EMG, 8 channels of int8 at 200 Hz, delivered two samples at a
time. Output: the dimensionless stiffness factor ``X^sf`` of eq. (37),
``K_imp = k_s X^sf``.

Pipeline, per channel ``c`` and sample ``n``:

1. Offset removal: a one-pole high-pass (first-order Butterworth designed by
   the bilinear transform, ``scipy.signal.butter(1, highpass_hz, "highpass")``;
   -3 dB exactly at ``highpass_hz``, default 10 Hz, unit gain at Nyquist).
   This is a DC blocker ``y[n] = k (x[n] - x[n-1]) + p y[n-1]``; 10 Hz also
   attenuates motion artefact (mostly below 10-20 Hz) while passing the EMG
   band that a 200 Hz stream carries (20-100 Hz). Its state starts from the
   *first sample* (``x[-1] = x[0]``, ``y[-1] = 0``) so an armband offset
   produces no start transient.
2. Rectification ``|y|``.
3. Envelope: 2nd-order Butterworth low-pass, default 3 Hz, zero initial
   state (DC gain 1; group delay about 75 ms at DC).
4. Normalisation by the calibration ``(env_c - rest_c) / (mvc_c - rest_c)``
   and a weighted channel sum ``sum_c w_c (...)``, then **one** clip to [0, 1]
   giving the activation ``a``.
5. :class:`StiffnessMap`: monotone saturating ``a -> X^sf``.

The calibration (step 4) and the map (step 5) are plain data defined in
:mod:`reflexd.skills.emg_calibration`; import them from there. Two estimates
of a calibration live here: :func:`calibration_from_segments`, from an
explicit protocol (relaxed rest and maximal voluntary contractions, the
documented way), and :func:`estimate_calibration`, percentiles of pooled
recordings (the fallback when no calibration was recorded).

Implementation note (why one scalar low-pass, and no per-channel clip).
Steps 3 and 4 are linear and time-invariant, so
``sum_c w_c (LP(|y_c|) - rest_c) / (mvc_c - rest_c)
= LP(sum_c g_c |y_c|) - sum_c g_c rest_c`` with ``g_c = w_c / (mvc_c - rest_c)``:
the online filter runs one low-pass instead of eight. Clipping each channel to
[0, 1] before combining would break this identity, and it would also bias the
rest level upwards: a channel whose envelope fluctuates around its rest level
would have its negative excursions cut off while the positive ones count.
The clip therefore happens once, after combining. Consequence: per-channel
envelopes are not available online (use :func:`envelopes_offline`).

Online vs offline. :class:`EmgStiffnessFilter` is causal and stateful (for the
control loop). :func:`activation_offline` with ``zero_phase=False`` computes
the same numbers from a whole recording with ``scipy.signal`` (a test checks
them against each other sample by sample, 1e-12). With ``zero_phase=True``
(default, for learning from recordings) the envelope low-pass runs forward
and backward (``sosfiltfilt``): no lag (the causal envelope trails a step by
about 15 samples at the defaults), but its effective magnitude response is
the *square* of the causal one (-6 dB at ``lowpass_hz`` instead of -3 dB,
twice the stop-band attenuation in dB, so a smoother envelope), and it is not
realisable online. The offset-removal high-pass stays the causal one in both
modes: its phase does not move the envelope (rectification discards phase),
while a forward-backward high-pass would square its magnitude too and remove
a few per cent more EMG power, so calibrated levels would not match the
online filter. With the same rectified signal and DC gain 1 in both
low-passes, steady envelope levels agree between online and offline.

Staleness: this module does not read clocks. When EMG is
stale or missing the caller must use :attr:`StiffnessMap.safe_x` (and log
it), then :meth:`EmgStiffnessFilter.reset` before the first sample after the
gap, because the filter state is stale too (the control loop's
:class:`~reflexd.daemon.loop.tick.EmgInput` does so, and defines the gap). A
reset filter is exactly a freshly constructed one. Re-filling from its zero
state, the envelope approaches the signal's level from below: at the defaults
the low-pass's step response is within 5 % of its final value after 31
samples (155 ms) and overshoots by at most 4.3 %. ``safe_x`` defaults to 1.0 = ``x_min``: the
nominal rest stiffness ``K_imp = k_s``, which is also the lowest the map
commands. Low is the safe side: a stiff arm driven by a wrong or old
reference produces larger contact forces, while the controller's robust term
keeps tracking stable at low stiffness.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import signal

from reflexd.skills.emg_calibration import N_CHANNELS, EmgCalibration, StiffnessMap

# N_CHANNELS, EmgCalibration and StiffnessMap live in .emg_calibration and stay
# importable from here (daemon.learn, tests and benchmarks import them from here).
__all__ = [
    "MAX_RAIL_FRACTION", "MIN_MVC_REST_RATIO", "MIN_REST_S", "PEAK_WINDOW_S", "REST_SETTLE_S",
    "EmgStiffnessFilter", "activation_offline", "calibration_from_segments", "envelopes_offline",
    "estimate_calibration", "stiffness_offline",
]

_DEFAULT_FS_HZ = 200.0
_DEFAULT_HIGHPASS_HZ = 10.0
_DEFAULT_LOWPASS_HZ = 3.0
_MIN_ZERO_PHASE_SAMPLES = 10   # sosfiltfilt's default padding needs N > 9
_INT8 = np.dtype(np.int8)
_F64 = np.dtype(np.float64)


# ---------------------------------------------------------------- helpers
def _check_rates(fs_hz: float, highpass_hz: float, lowpass_hz: float) -> tuple[float, float, float]:
    fs, hp, lp = float(fs_hz), float(highpass_hz), float(lowpass_hz)
    if not (math.isfinite(fs) and fs > 0.0):
        raise ValueError(f"fs_hz must be finite and > 0, got {fs_hz!r}")
    for name, f in (("highpass_hz", hp), ("lowpass_hz", lp)):
        if not (math.isfinite(f) and 0.0 < f < 0.5 * fs):
            raise ValueError(f"{name} must be in (0, fs_hz/2 = {0.5 * fs}), got {f!r}")
    return fs, hp, lp


def _design(fs_hz: float, highpass_hz: float, lowpass_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(hp_sos (1, 6), lp_sos (1, 6)): 1st-order Butterworth HP, 2nd-order LP."""
    fs, hp, lp = _check_rates(fs_hz, highpass_hz, lowpass_hz)
    hp_sos = signal.butter(1, hp, btype="highpass", fs=fs, output="sos")
    lp_sos = signal.butter(2, lp, btype="lowpass", fs=fs, output="sos")
    return hp_sos, lp_sos


def _check_recording(samples: Any, name: str = "samples") -> np.ndarray:
    """(N, 8) finite float64 copy of a recording (int8 or float input)."""
    arr = np.asarray(samples)
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.integer)
                                     or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"{name} must be an integer or float array, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != N_CHANNELS or arr.shape[0] < 1:
        raise ValueError(f"{name} must have shape (N>=1, {N_CHANNELS}), got {arr.shape}")
    out = arr.astype(np.float64)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} contains non-finite values")
    return out


def envelopes_offline(
    samples: np.ndarray,
    fs_hz: float = _DEFAULT_FS_HZ,
    highpass_hz: float = _DEFAULT_HIGHPASS_HZ,
    lowpass_hz: float = _DEFAULT_LOWPASS_HZ,
    zero_phase: bool = True,
) -> np.ndarray:
    """Per-channel envelopes of a recording (pipeline steps 1-3).

    Args:
        samples: (N, 8) raw EMG (int8 counts; float accepted), N >= 10 when
            ``zero_phase`` (``sosfiltfilt``'s padding).
        fs_hz: sample rate, Hz.
        highpass_hz: offset-removal cut-off, Hz.
        lowpass_hz: envelope cut-off, Hz.
        zero_phase: forward-backward envelope low-pass (no lag, squared
            magnitude); ``False`` gives the causal low-pass with the online
            initial state. The offset-removal high-pass is causal in both.

    Returns:
        (N, 8) envelopes in raw EMG units.
    """
    x = _check_recording(samples)
    hp_sos, lp_sos = _design(fs_hz, highpass_hz, lowpass_hz)
    if zero_phase and x.shape[0] < _MIN_ZERO_PHASE_SAMPLES:
        raise ValueError(f"zero-phase filtering needs at least {_MIN_ZERO_PHASE_SAMPLES} "
                         f"samples, got {x.shape[0]}")
    # Offset removal is the causal DC blocker in both modes, started at
    # y[-1] = 0, x[-1] = x[0] (first output 0); in transposed direct form II
    # that is the state -b0 * x[0].
    zi_hp = np.zeros((1, 2, N_CHANNELS))
    zi_hp[0, 0, :] = -hp_sos[0, 0] * x[0]
    rectified = np.abs(signal.sosfilt(hp_sos, x, axis=0, zi=zi_hp)[0])
    if zero_phase:
        # sosfiltfilt starts each pass from the steady state of its first
        # (padded) sample, so the envelope has no start transient either.
        return signal.sosfiltfilt(lp_sos, rectified, axis=0)
    return signal.sosfilt(lp_sos, rectified, axis=0)


def estimate_calibration(
    samples_list: Sequence[np.ndarray],
    fs_hz: float = _DEFAULT_FS_HZ,
    rest_percentile: float = 5.0,
    mvc_percentile: float = 99.5,
    *,
    highpass_hz: float = _DEFAULT_HIGHPASS_HZ,
    lowpass_hz: float = _DEFAULT_LOWPASS_HZ,
    channel_weights: np.ndarray | Sequence[float] | None = None,
) -> EmgCalibration:
    """Rest and MVC levels per channel from calibration recordings.

    Each recording is filtered on its own with the zero-phase offline
    pipeline (:func:`envelopes_offline`, so joins between recordings make no
    transient), the envelopes are pooled, and per channel
    ``rest = percentile(env, rest_percentile)``,
    ``mvc = percentile(env, mvc_percentile)``. The pool must therefore hold
    both relaxed periods (more than ``rest_percentile`` % of all samples) and
    maximal contractions (more than ``100 - mvc_percentile`` %); percentiles
    rather than min/max make the levels robust to filter ripple and spikes.
    Use the same ``highpass_hz`` / ``lowpass_hz`` as the online filter: the
    steady levels then agree (both filters have DC gain 1).

    Args:
        samples_list: recordings, each (N_k, 8) int8 (float accepted).
        fs_hz: sample rate, Hz.
        rest_percentile: percentile for the rest level, in [0, 100).
        mvc_percentile: percentile for the MVC level, in (rest_percentile, 100].
        highpass_hz, lowpass_hz: pipeline cut-offs, Hz.
        channel_weights: (8,) weights for the calibration (default uniform).

    Raises:
        ValueError: no recordings, bad percentiles, bad recordings, or a
            channel whose MVC level does not exceed its rest level.
    """
    if isinstance(samples_list, np.ndarray) or len(samples_list) == 0:
        raise ValueError("samples_list must be a non-empty sequence of (N, 8) arrays")
    lo, hi = float(rest_percentile), float(mvc_percentile)
    if not (0.0 <= lo < hi <= 100.0):
        raise ValueError(f"need 0 <= rest_percentile < mvc_percentile <= 100, got {lo}, {hi}")
    envs = []
    for k, s in enumerate(samples_list):
        try:
            envs.append(envelopes_offline(s, fs_hz, highpass_hz, lowpass_hz, zero_phase=True))
        except ValueError as exc:
            raise ValueError(f"recording {k}: {exc}") from exc
    pooled = np.concatenate(envs, axis=0)
    rest = np.percentile(pooled, lo, axis=0)
    mvc = np.percentile(pooled, hi, axis=0)
    if channel_weights is None:
        return EmgCalibration(rest=rest, mvc=mvc)
    return EmgCalibration(rest=rest, mvc=mvc, channel_weights=np.asarray(channel_weights))


#: Calibration protocol estimator (:func:`calibration_from_segments`): seconds dropped at
#: the start of each rest segment (the operator settles after the prompt).
REST_SETTLE_S = 1.0
#: Settled rest needed over all rest segments, s.
MIN_REST_S = 1.0
#: Length of the moving window whose highest mean is a contraction's peak, s.
PEAK_WINDOW_S = 1.0
#: A channel's MVC level must exceed this multiple of its rest level.
MIN_MVC_REST_RATIO = 2.0
#: Largest share of a channel's samples at the int8 limits (-128, 127), in the
#: contractions or at rest, before the channel counts as saturated.
MAX_RAIL_FRACTION = 0.25

_RAILS = (-128, 127)


def _ranges(ranges: Any, n: int, what: str, k: int) -> list[tuple[int, int]]:
    out = []
    for r in ranges:
        i0, i1 = (int(v) for v in r)
        if not 0 <= i0 < i1 <= n:
            raise ValueError(f"recording {k}: {what} range ({i0}, {i1}) is not inside its {n} samples")
        out.append((i0, i1))
    return out


def _peak_window_mean(env: np.ndarray, w: int) -> np.ndarray:
    """(8,) highest mean over ``w`` consecutive rows of ``env`` (n >= w rows)."""
    c = np.concatenate((np.zeros((1, env.shape[1])), np.cumsum(env, axis=0)))
    return np.max((c[w:] - c[:-w]) / w, axis=0)


def _rail_share(raw: np.ndarray, ranges: list[tuple[int, int]]) -> np.ndarray:
    """(8,) share of the samples inside ``ranges`` at the int8 limits (0 without samples)."""
    parts = [raw[i0:i1] for i0, i1 in ranges]
    if not parts:
        return np.zeros(N_CHANNELS)
    x = np.concatenate(parts)
    return np.mean((x <= _RAILS[0]) | (x >= _RAILS[1]), axis=0)


def calibration_from_segments(
    recordings: Sequence[tuple[np.ndarray, Sequence[tuple[int, int]], Sequence[tuple[int, int]]]],
    fs_hz: float = _DEFAULT_FS_HZ,
    *,
    highpass_hz: float = _DEFAULT_HIGHPASS_HZ,
    lowpass_hz: float = _DEFAULT_LOWPASS_HZ,
    channel_weights: np.ndarray | Sequence[float] | None = None,
    rest_settle_s: float = REST_SETTLE_S,
    peak_window_s: float = PEAK_WINDOW_S,
    min_ratio: float = MIN_MVC_REST_RATIO,
    max_rail_fraction: float = MAX_RAIL_FRACTION,
) -> EmgCalibration:
    """Rest and MVC levels per channel from an explicit calibration protocol.

    Each recording is ``(samples, rest, contractions)``: (N, 8) raw EMG and the
    sample index ranges ``[i0, i1)`` in which the operator was told to relax and
    to contract as hard as possible (one range per repetition). Each recording
    is filtered as a whole with the zero-phase offline pipeline
    (:func:`envelopes_offline`, the online filter's cut-offs, so steady levels
    agree with the online filter: both have DC gain 1).

    Estimator (per channel):

    * ``rest`` = the **mean** envelope over the rest ranges, each without its
      first ``rest_settle_s`` (the operator settles after the prompt). The
      mean, not a low percentile, is the level the online filter's envelope
      fluctuates around at rest, so a relaxed arm gives an activation around 0.
    * ``mvc`` = the **mean over the repetitions of each contraction's peak
      window**: the highest mean envelope over ``peak_window_s`` (1 s) within
      the prompted range, i.e. the strongest sustained second of the effort.
      The window skips the reaction and the rise of the force; 1 s rather
      than 0.5 s because the maximum over windows is biased upwards by the
      envelope's ripple (on a constant simulated effort by about 5 % with 1 s,
      11 % with 0.5 s). The mean over repetitions is robust to one spike or
      one weak attempt (a later, stronger effort clips at activation 1, the
      map's saturated end).

    Refused, naming every bad channel:

    * flat: ``mvc <= min_ratio * rest`` (default 2: a channel whose electrode
      lost the skin, or a "contraction" that was none);
    * saturated: more than ``max_rail_fraction`` (25 %) of its samples in the
      contractions, or at rest, sit at the int8 limits (-128 or 127). A
      clipped carrier's envelope underestimates (by about 15 % for a Gaussian
      carrier clipped a quarter of the time) and stops growing with effort.

    Args:
        recordings: one or more ``(samples, rest, contractions)``; the rest
            and contraction ranges are pooled over all recordings.
        fs_hz: sample rate, Hz.
        highpass_hz, lowpass_hz: pipeline cut-offs, Hz.
        channel_weights: (8,) weights for the calibration (default uniform).
        rest_settle_s, peak_window_s, min_ratio, max_rail_fraction: as above.

    Raises:
        ValueError: no recordings; a recording without rest or contraction
            ranges, ranges outside it, under ``MIN_REST_S`` of settled rest
            over all, or a contraction shorter than the peak window (the
            message starts with ``recording k:``); flat or saturated channels.
    """
    if isinstance(recordings, np.ndarray) or len(recordings) == 0:
        raise ValueError("no calibration recordings")
    fs = _check_rates(fs_hz, highpass_hz, lowpass_hz)[0]
    settle, w = int(round(rest_settle_s * fs)), max(1, int(round(peak_window_s * fs)))
    rest_parts, peaks, rails_mvc, rails_rest = [], [], [], []
    for k, (samples, rest, contractions) in enumerate(recordings):
        raw = _check_recording(samples, f"recording {k}")
        n = raw.shape[0]
        rest_r = _ranges(rest, n, "rest", k)
        mvc_r = _ranges(contractions, n, "contraction", k)
        if not rest_r:
            raise ValueError(f"recording {k}: no rest segment")
        if not mvc_r:
            raise ValueError(f"recording {k}: no contraction segment")
        try:
            env = envelopes_offline(raw, fs, highpass_hz, lowpass_hz, zero_phase=True)
        except ValueError as exc:
            raise ValueError(f"recording {k}: {exc}") from exc
        rest_parts += [env[i0 + settle:i1] for i0, i1 in rest_r if i1 > i0 + settle]
        for j, (i0, i1) in enumerate(mvc_r):
            if i1 - i0 < w:
                raise ValueError(f"recording {k}: contraction {j + 1} holds {(i1 - i0) / fs:g} s of EMG, "
                                 f"shorter than the {w / fs:g} s peak window")
            peaks.append(_peak_window_mean(env[i0:i1], w))
        rails_mvc.append(_rail_share(raw, mvc_r) * sum(b - a for a, b in mvc_r))
        rails_rest.append(_rail_share(raw, rest_r) * sum(b - a for a, b in rest_r))
    n_rest = sum(p.shape[0] for p in rest_parts)
    if n_rest < MIN_REST_S * fs:
        raise ValueError(f"{n_rest / fs:g} s of settled rest (after {rest_settle_s:g} s of settling "
                         f"per rest segment), need at least {MIN_REST_S:g} s")
    rest_level = np.concatenate(rest_parts).mean(axis=0)
    mvc_level = np.mean(peaks, axis=0)
    n_mvc = sum(b - a for _, _, c in recordings for a, b in c)
    n_rest_all = sum(b - a for _, r, _ in recordings for a, b in r)
    share_mvc = np.sum(rails_mvc, axis=0) / n_mvc
    share_rest = np.sum(rails_rest, axis=0) / n_rest_all
    bad = []
    for c in range(N_CHANNELS):
        if max(share_mvc[c], share_rest[c]) > max_rail_fraction:
            where = "the contractions" if share_mvc[c] >= share_rest[c] else "rest"
            bad.append(f"channel {c}: saturated ({max(share_mvc[c], share_rest[c]):.0%} of its samples "
                       f"in {where} at the int8 limits, more than {max_rail_fraction:.0%})")
        elif not mvc_level[c] > min_ratio * rest_level[c]:
            bad.append(f"channel {c}: flat (MVC level {mvc_level[c]:.3g} is not above {min_ratio:g} x "
                       f"its rest level {rest_level[c]:.3g})")
    if bad:
        raise ValueError("; ".join(bad))
    if channel_weights is None:
        return EmgCalibration(rest=rest_level, mvc=mvc_level)
    return EmgCalibration(rest=rest_level, mvc=mvc_level, channel_weights=np.asarray(channel_weights))


# ------------------------------------------------------------ online filter
class EmgStiffnessFilter:
    """Causal, stateful EMG -> stiffness pipeline for the control loop.

    One call of :meth:`process` consumes a batch (typically the MYO's two
    samples) and returns ``X^sf`` after its last sample. The per-channel DC
    blockers run on Python floats; the weighted channel sum feeds one scalar
    biquad (see the module docstring for the identity). No numpy array is
    allocated per call. Measured on the development machine (2 cores,
    ``OPENBLAS_NUM_THREADS=1``, median of 7 x 20000 calls): about 3.2 us per
    2-sample call, i.e. 1.6 us per sample of 8 channels (the same pipeline
    with ``scipy.signal.sosfilt`` and carried ``zi`` takes about 26 us per
    sample).

    Args:
        calibration: rest/MVC levels and channel weights.
        stiffness_map: activation -> stiffness factor.
        fs_hz: sample rate, Hz (MYO raw: 200).
        highpass_hz: offset-removal cut-off, Hz (first-order Butterworth).
        lowpass_hz: envelope cut-off, Hz (second-order Butterworth).

    State before the first sample: ``activation = envelope = 0.0``,
    ``stiffness = stiffness_map.safe_x``, ``n_samples = 0``.
    """

    def __init__(
        self,
        calibration: EmgCalibration,
        stiffness_map: StiffnessMap | None = None,
        fs_hz: float = _DEFAULT_FS_HZ,
        highpass_hz: float = _DEFAULT_HIGHPASS_HZ,
        lowpass_hz: float = _DEFAULT_LOWPASS_HZ,
    ) -> None:
        if not isinstance(calibration, EmgCalibration):
            raise ValueError("calibration must be an EmgCalibration")
        smap = StiffnessMap() if stiffness_map is None else stiffness_map
        if not isinstance(smap, StiffnessMap):
            raise ValueError("stiffness_map must be a StiffnessMap")
        self._fs_hz, self._highpass_hz, self._lowpass_hz = _check_rates(
            fs_hz, highpass_hz, lowpass_hz)
        hp_sos, lp_sos = _design(fs_hz, highpass_hz, lowpass_hz)
        self.calibration = calibration
        self.stiffness_map = smap
        self._hk = float(hp_sos[0, 0])           # DC blocker gain k
        self._hp = float(-hp_sos[0, 4])          # DC blocker pole p
        b0, b1, b2, _, a1, a2 = (float(v) for v in lp_sos[0])
        self._lp = (b0, b1, b2, a1, a2)
        span = calibration.mvc - calibration.rest
        g = calibration.channel_weights / span
        self._g = g.tolist()
        self._offset = float(np.dot(g, calibration.rest))
        self._xp = [0.0] * N_CHANNELS
        self._yp = [0.0] * N_CHANNELS
        self.reset()

    def reset(self) -> None:
        """Return to the initial state (next sample re-initialises the DC blockers)."""
        for c in range(N_CHANNELS):
            self._xp[c] = 0.0
            self._yp[c] = 0.0
        self._s1 = 0.0
        self._s2 = 0.0
        self._started = False
        self._n = 0
        self._env = 0.0
        self._act = 0.0
        self._x = self.stiffness_map.safe_x

    @property
    def fs_hz(self) -> float:
        return self._fs_hz

    @property
    def highpass_hz(self) -> float:
        return self._highpass_hz

    @property
    def lowpass_hz(self) -> float:
        return self._lowpass_hz

    @property
    def activation(self) -> float:
        """Activation ``a`` in [0, 1] after the last sample."""
        return self._act

    @property
    def envelope(self) -> float:
        """Combined normalised envelope before the clip (``a`` unclipped)."""
        return self._env

    @property
    def stiffness(self) -> float:
        """Stiffness factor ``X^sf`` after the last sample (``safe_x`` before any)."""
        return self._x

    @property
    def n_samples(self) -> int:
        """Samples consumed since construction or :meth:`reset`."""
        return self._n

    def process(self, samples: np.ndarray) -> float:
        """Consume a batch of raw EMG and return ``X^sf`` after its last sample.

        Args:
            samples: (n >= 1, 8) int8 counts (float64 accepted, must be finite).

        Returns:
            The stiffness factor (dimensionless).

        Raises:
            ValueError: not an ndarray, wrong dtype or shape, non-finite values.
        """
        if type(samples) is not np.ndarray:
            raise ValueError(f"samples must be a numpy array, got {type(samples).__name__}")
        shape = samples.shape
        if len(shape) != 2 or shape[1] != N_CHANNELS or shape[0] < 1:
            raise ValueError(f"samples must have shape (n>=1, {N_CHANNELS}), got {shape}")
        dt = samples.dtype
        rows = samples.tolist()
        if dt != _INT8:
            if dt != _F64:
                raise ValueError(f"samples must be int8 (or float64), got dtype {dt}")
            isfinite = math.isfinite
            for row in rows:
                if not all(map(isfinite, row)):
                    raise ValueError("samples contain non-finite values")
        xp = self._xp
        yp = self._yp
        g = self._g
        k = self._hk
        p = self._hp
        b0, b1, b2, a1, a2 = self._lp
        s1 = self._s1
        s2 = self._s2
        if not self._started:
            # Start the DC blockers at the first sample: no offset transient.
            xp[:] = rows[0]
            self._started = True
        v = 0.0
        for row in rows:
            u = 0.0
            c = 0
            for x in row:
                y = k * (x - xp[c]) + p * yp[c]
                xp[c] = x
                yp[c] = y
                u += g[c] * abs(y)
                c += 1
            # Transposed direct form II biquad on the combined rectified signal.
            v = b0 * u + s1
            s1 = b1 * u - a1 * v + s2
            s2 = b2 * u - a2 * v
        self._s1 = s1
        self._s2 = s2
        self._n += len(rows)
        env = v - self._offset
        self._env = env
        act = 0.0 if env < 0.0 else (1.0 if env > 1.0 else env)
        self._act = act
        x_sf = self.stiffness_map.scalar(act)
        self._x = x_sf
        return x_sf


# ------------------------------------------------------------------ offline
def activation_offline(
    samples: np.ndarray,
    fs_hz: float,
    calibration: EmgCalibration,
    highpass_hz: float = _DEFAULT_HIGHPASS_HZ,
    lowpass_hz: float = _DEFAULT_LOWPASS_HZ,
    zero_phase: bool = True,
) -> np.ndarray:
    """Activation per sample of a recording (pipeline steps 1-4).

    Computed literally: eight per-channel envelopes (:func:`envelopes_offline`),
    normalised per channel, weighted sum, one clip to [0, 1].

    Args:
        samples: (N, 8) raw EMG (int8 counts; float accepted).
        fs_hz: sample rate, Hz.
        calibration: rest/MVC levels and channel weights.
        highpass_hz, lowpass_hz: cut-offs, Hz.
        zero_phase: ``True`` (default, for learning): forward-backward, no lag,
            squared magnitude response. ``False``: causal, equal sample by
            sample to :class:`EmgStiffnessFilter` fed the same samples from
            its initial state.

    Returns:
        (N,) activations in [0, 1].
    """
    if not isinstance(calibration, EmgCalibration):
        raise ValueError("calibration must be an EmgCalibration")
    env = envelopes_offline(samples, fs_hz, highpass_hz, lowpass_hz, zero_phase=zero_phase)
    norm = (env - calibration.rest) / (calibration.mvc - calibration.rest)
    return np.clip(norm @ calibration.channel_weights, 0.0, 1.0)


def stiffness_offline(
    samples: np.ndarray,
    fs_hz: float,
    calibration: EmgCalibration,
    stiffness_map: StiffnessMap | None = None,
    highpass_hz: float = _DEFAULT_HIGHPASS_HZ,
    lowpass_hz: float = _DEFAULT_LOWPASS_HZ,
    zero_phase: bool = True,
) -> np.ndarray:
    """Stiffness factor ``X^sf`` per sample of a recording (pipeline steps 1-5).

    Args: as :func:`activation_offline`, plus ``stiffness_map`` (default
    :class:`StiffnessMap()`).

    Returns:
        (N,) stiffness factors (dimensionless).
    """
    smap = StiffnessMap() if stiffness_map is None else stiffness_map
    a = activation_offline(samples, fs_hz, calibration, highpass_hz, lowpass_hz, zero_phase)
    return smap(a)
