"""Tests of reflexd.skills.emg: EMG envelope, activation and stiffness (eq. 37)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reflexd.skills.emg import (
    EmgStiffnessFilter,
    activation_offline,
    envelopes_offline,
    estimate_calibration,
    stiffness_offline,
)
from reflexd.skills.emg_calibration import N_CHANNELS, EmgCalibration, StiffnessMap

FS_HZ = 200.0
REST_AMP = 3.0
MVC_AMP = 50.0


def synth(rng: np.random.Generator, amp, n: int | None = None, offset: float = 0.0) -> np.ndarray:
    """Synthetic raw EMG: Gaussian noise times an amplitude envelope, as int8 counts.

    ``amp`` is a scalar (then ``n`` samples) or an (N,) amplitude profile.
    """
    a = np.full(n, float(amp)) if n is not None else np.asarray(amp, dtype=float)
    x = rng.normal(size=(a.shape[0], N_CHANNELS)) * a[:, None] + offset
    return np.clip(np.round(x), -128, 127).astype(np.int8)


def run_online(filt: EmgStiffnessFilter, x: np.ndarray, batch: int = 2):
    """Feed ``x`` in batches; return per-batch (activation, stiffness) arrays."""
    acts, stiff = [], []
    for i in range(0, x.shape[0], batch):
        stiff.append(filt.process(x[i:i + batch]))
        acts.append(filt.activation)
    return np.array(acts), np.array(stiff)


@pytest.fixture(scope="module")
def calibration() -> EmgCalibration:
    rng = np.random.default_rng(10)
    return estimate_calibration([synth(rng, REST_AMP, 2000), synth(rng, MVC_AMP, 2000)])


def test_calibration_recovers_rest_below_mvc(calibration: EmgCalibration) -> None:
    # Rectified Gaussian noise has mean sigma * sqrt(2/pi); the 10 Hz high-pass
    # removes a little power and the percentiles sit below/above the means.
    mean_rest = REST_AMP * math.sqrt(2 / math.pi)
    mean_mvc = MVC_AMP * math.sqrt(2 / math.pi)
    assert np.all(calibration.rest < calibration.mvc)
    assert np.all((calibration.rest > 0.5 * mean_rest) & (calibration.rest < 1.0 * mean_rest))
    assert np.all((calibration.mvc > 1.0 * mean_mvc) & (calibration.mvc < 1.4 * mean_mvc))
    np.testing.assert_array_equal(calibration.channel_weights, np.full(8, 0.125))


def test_rest_gives_zero_activation_and_amplitude_is_monotone(
        calibration: EmgCalibration) -> None:
    rng = np.random.default_rng(11)
    filt = EmgStiffnessFilter(calibration)
    means = []
    for amp in [REST_AMP, 6.0, 12.0, 25.0, 40.0, MVC_AMP]:
        filt.reset()
        acts, stiff = run_online(filt, synth(rng, amp, 1200))
        settled = acts[150:]          # 1.5 s settling (envelope group delay ~75 ms)
        means.append(settled.mean())
        assert np.all((acts >= 0.0) & (acts <= 1.0))
        np.testing.assert_allclose(stiff, StiffnessMap()(acts), rtol=0, atol=1e-15)
    assert means[0] < 0.03
    assert means[-1] > 0.7
    assert np.all(np.diff(means) > 0.03)


def test_offset_gives_no_start_transient(calibration: EmgCalibration) -> None:
    rng = np.random.default_rng(12)
    x = synth(rng, 10.0, 600)
    shifted = (x.astype(np.int16) + 60).clip(-128, 127).astype(np.int8)
    assert np.array_equal(shifted.astype(np.int16) - 60, x)   # no clipping happened
    a0, _ = run_online(EmgStiffnessFilter(calibration), x)
    a1, _ = run_online(EmgStiffnessFilter(calibration), shifted)
    np.testing.assert_allclose(a1, a0, rtol=0, atol=1e-12)


@pytest.mark.parametrize("batch", [2, 1, 3, 7])
def test_causal_filter_equals_offline_causal(calibration: EmgCalibration, batch: int) -> None:
    rng = np.random.default_rng(13)
    amp = np.concatenate([np.full(300, REST_AMP), np.full(400, 35.0), np.full(301, 8.0)])
    x = synth(rng, amp, offset=-7.0)
    smap = StiffnessMap(x_min=0.5, x_max=4.0, a_sat=0.25, safe_x=0.5)
    filt = EmgStiffnessFilter(calibration, smap)
    acts, stiff = run_online(filt, x, batch)
    last = np.minimum(np.arange(batch, x.shape[0] + batch, batch), x.shape[0]) - 1
    a_off = activation_offline(x, FS_HZ, calibration, zero_phase=False)
    x_off = stiffness_offline(x, FS_HZ, calibration, smap, zero_phase=False)
    np.testing.assert_allclose(acts, a_off[last], rtol=0, atol=1e-12)
    np.testing.assert_allclose(stiff, x_off[last], rtol=0, atol=1e-12)
    assert filt.n_samples == x.shape[0]
    assert 0.3 < a_off.max() <= 1.0   # the comparison covered a real excursion


def test_float_input_equals_int8(calibration: EmgCalibration) -> None:
    rng = np.random.default_rng(14)
    x = synth(rng, 20.0, 200)
    a_int, _ = run_online(EmgStiffnessFilter(calibration), x)
    a_flt, _ = run_online(EmgStiffnessFilter(calibration), x.astype(np.float64))
    np.testing.assert_array_equal(a_int, a_flt)


def _midpoint_crossing(y: np.ndarray, lo: float, hi: float) -> float:
    """First index (linearly interpolated) where y crosses (lo + hi) / 2 upwards."""
    mid = 0.5 * (lo + hi)
    k = int(np.argmax(y >= mid))
    return k - 1 + (mid - y[k - 1]) / (y[k] - y[k - 1])


def test_zero_phase_envelope_has_no_lag_causal_lags(calibration: EmgCalibration) -> None:
    rng = np.random.default_rng(15)
    step_at = 600
    amp = np.where(np.arange(1200) < step_at, 5.0, 40.0)
    x = synth(rng, amp)
    for zero_phase, lag_range in ((True, (-3.0, 3.0)), (False, (8.0, 25.0))):
        a = activation_offline(x, FS_HZ, calibration, zero_phase=zero_phase)
        lo, hi = a[300:500].mean(), a[900:1100].mean()
        lag = _midpoint_crossing(a[400:], lo, hi) + 400 - step_at
        assert lag_range[0] <= lag <= lag_range[1], (zero_phase, lag)


def test_envelope_lag_on_deterministic_step() -> None:
    # Alternating +-A: the rectified signal is exactly A, so the envelope is
    # the low-pass step response itself (no noise).
    n, step_at = 1200, 600
    amp = np.where(np.arange(n) < step_at, 5, 40)
    x = (amp * np.where(np.arange(n) % 2 == 0, 1, -1))[:, None].repeat(8, 1).astype(np.int8)
    lags = {}
    for zero_phase in (True, False):
        env = envelopes_offline(x, FS_HZ, zero_phase=zero_phase)
        assert np.allclose(env[900:1100], 40.0, atol=1e-6)   # DC gain 1
        lags[zero_phase] = _midpoint_crossing(env[400:, 0], 5.0, 40.0) + 400 - step_at
    assert abs(lags[True]) < 1.0
    # 2nd-order Butterworth at 3 Hz: ~75 ms group delay, i.e. ~15 samples at 200 Hz.
    assert 12.0 < lags[False] < 17.0


def test_zero_phase_and_causal_agree_on_steady_levels(calibration: EmgCalibration) -> None:
    rng = np.random.default_rng(16)
    x = synth(rng, 25.0, 3000)
    env_zp = envelopes_offline(x, FS_HZ, zero_phase=True)[500:-500].mean(axis=0)
    env_c = envelopes_offline(x, FS_HZ, zero_phase=False)[500:-500].mean(axis=0)
    np.testing.assert_allclose(env_zp, env_c, rtol=0.005)


def test_reset_restores_identical_outputs(calibration: EmgCalibration) -> None:
    rng = np.random.default_rng(17)
    x = synth(rng, np.linspace(2.0, 60.0, 800), offset=12.0)
    filt = EmgStiffnessFilter(calibration)
    assert filt.stiffness == filt.stiffness_map.safe_x and filt.n_samples == 0
    first = run_online(filt, x)
    assert filt.activation > 0.5
    filt.reset()
    assert filt.stiffness == filt.stiffness_map.safe_x
    assert filt.activation == 0.0 and filt.envelope == 0.0 and filt.n_samples == 0
    second = run_online(filt, x)
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((2, 8), dtype=np.int16),
        np.zeros((2, 8), dtype=np.float32),
        np.zeros((2, 8), dtype=bool),
        np.zeros(8, dtype=np.int8),
        np.zeros((2, 7), dtype=np.int8),
        np.zeros((0, 8), dtype=np.int8),
        np.zeros((1, 2, 8), dtype=np.int8),
        np.array([[0.0] * 7 + [math.nan]] * 2),
        np.array([[0.0] * 7 + [math.inf]] * 2),
        [[0] * 8, [0] * 8],
    ],
)
def test_bad_online_input_rejected(calibration: EmgCalibration, bad) -> None:
    filt = EmgStiffnessFilter(calibration)
    with pytest.raises(ValueError):
        filt.process(bad)
    assert filt.n_samples == 0


def test_bad_offline_input_rejected(calibration: EmgCalibration) -> None:
    with pytest.raises(ValueError, match="non-finite"):
        activation_offline(np.full((50, 8), math.nan), FS_HZ, calibration)
    with pytest.raises(ValueError, match="shape"):
        activation_offline(np.zeros((50, 7)), FS_HZ, calibration)
    with pytest.raises(ValueError, match="at least"):
        activation_offline(np.zeros((5, 8)), FS_HZ, calibration)
    with pytest.raises(ValueError, match="lowpass_hz"):
        activation_offline(np.zeros((50, 8)), FS_HZ, calibration, lowpass_hz=150.0)
    with pytest.raises(ValueError, match="highpass_hz"):
        EmgStiffnessFilter(calibration, highpass_hz=0.0)


def test_estimate_calibration_rejects_flat_channel() -> None:
    rng = np.random.default_rng(18)
    x = synth(rng, np.concatenate([np.full(500, 3.0), np.full(500, 40.0)]))
    x[:, 5] = 0
    with pytest.raises(ValueError, match="channel 5"):
        estimate_calibration([x])
    with pytest.raises(ValueError, match="non-empty"):
        estimate_calibration([])
    with pytest.raises(ValueError, match="percentile"):
        estimate_calibration([x], rest_percentile=50.0, mvc_percentile=40.0)
    with pytest.raises(ValueError, match="recording 1"):
        estimate_calibration([x, np.zeros((20, 3), dtype=np.int8)])


def test_calibration_validation_names_field_and_channel() -> None:
    rest = np.ones(8)
    mvc = np.full(8, 5.0)
    mvc[3] = 1.0
    with pytest.raises(ValueError, match=r"mvc\[channel 3\]"):
        EmgCalibration(rest=rest, mvc=mvc)
    bad = np.ones(8)
    bad[6] = math.nan
    with pytest.raises(ValueError, match=r"rest\[channel 6\]"):
        EmgCalibration(rest=bad, mvc=np.full(8, 5.0))
    w = np.full(8, 0.125)
    w[2], w[3] = -0.125, 0.375
    with pytest.raises(ValueError, match=r"channel_weights\[channel 2\]"):
        EmgCalibration(rest=rest, mvc=np.full(8, 5.0), channel_weights=w)
    with pytest.raises(ValueError, match="sum to 1"):
        EmgCalibration(rest=rest, mvc=np.full(8, 5.0), channel_weights=np.full(8, 0.2))
    with pytest.raises(ValueError, match="shape"):
        EmgCalibration(rest=np.ones(7), mvc=np.full(7, 5.0))


def test_calibration_round_trip_and_bad_dicts(calibration: EmgCalibration) -> None:
    back = EmgCalibration.from_dict(json.loads(json.dumps(calibration.to_dict())))
    assert back == calibration
    assert back != EmgCalibration(rest=calibration.rest, mvc=calibration.mvc * 2)
    for name in ("rest", "mvc", "channel_weights"):
        np.testing.assert_array_equal(getattr(back, name), getattr(calibration, name))
    d = calibration.to_dict()
    d.pop("channel_weights")
    np.testing.assert_array_equal(EmgCalibration.from_dict(d).channel_weights, np.full(8, 0.125))
    for mutate, key in [
        (lambda d: d.pop("rest"), "rest"),
        (lambda d: d.update(gain=1.0), "gain"),
        (lambda d: d.update(mvc=d["mvc"][:7]), "mvc"),
        (lambda d: d["mvc"].__setitem__(0, "9"), "mvc"),
        (lambda d: d["channel_weights"].__setitem__(0, True), "channel_weights"),
    ]:
        d = calibration.to_dict()
        mutate(d)
        with pytest.raises(ValueError, match=key):
            EmgCalibration.from_dict(d)


def test_calibration_is_frozen(calibration: EmgCalibration) -> None:
    with pytest.raises(AttributeError):
        calibration.rest = np.zeros(8)  # type: ignore[misc]
    with pytest.raises(ValueError):
        calibration.rest[0] = 0.0


def test_stiffness_map_endpoints_monotone_saturating() -> None:
    smap = StiffnessMap()
    assert smap(0.0) == 1.0 and smap(1.0) == 3.0
    assert smap(-5.0) == 1.0 and smap(7.0) == 3.0          # clipped
    a = np.linspace(0.0, 1.0, 10001)
    x = smap(a)
    assert np.all(np.diff(x) > 0.0)                         # strictly monotone
    assert np.all(np.diff(x, 2) < 1e-12)                    # concave: saturating
    slope0 = (x[1] - x[0]) / (a[1] - a[0])
    slope1 = (x[-1] - x[-2]) / (a[1] - a[0])
    assert slope0 > 5.0 * slope1
    # The literal formula.
    ref = 1.0 + 2.0 * (1 - np.exp(-a / 0.4)) / (1 - np.exp(-1 / 0.4))
    np.testing.assert_allclose(x, ref, rtol=1e-14)
    for v in (0.0, 1e-9, 0.3, 0.999999, 1.0):
        assert smap.scalar(v) == pytest.approx(float(smap(v)), rel=1e-15)
    assert smap.scalar(1.0) == 3.0 and smap.scalar(0.0) == 1.0 and smap.scalar(-1.0) == 1.0


@settings(max_examples=200, deadline=None)
@given(x_min=st.floats(1e-3, 10.0), span=st.floats(1e-3, 100.0), a_sat=st.floats(1e-3, 10.0))
def test_property_stiffness_map_endpoints_exact(x_min: float, span: float, a_sat: float) -> None:
    smap = StiffnessMap(x_min=x_min, x_max=x_min + span, a_sat=a_sat, safe_x=x_min)
    assert smap(0.0) == smap.x_min
    assert smap(1.0) == smap.x_max
    assert smap.scalar(0.0) == smap.x_min and smap.scalar(1.0) == smap.x_max
    x = smap(np.linspace(0.0, 1.0, 257))
    assert np.all(np.diff(x) >= 0.0)
    assert np.all((x >= smap.x_min) & (x <= smap.x_max))


def test_stiffness_map_validation_and_round_trip() -> None:
    for kwargs, name in [
        ({"x_min": 0.0}, "x_min"),
        ({"x_max": 0.5}, "x_max"),
        ({"a_sat": 0.0}, "a_sat"),
        ({"safe_x": 5.0}, "safe_x"),
        ({"a_sat": math.nan}, "a_sat"),
        ({"x_max": "3"}, "x_max"),
    ]:
        with pytest.raises(ValueError, match=name):
            StiffnessMap(**kwargs)
    with pytest.raises(ValueError, match="finite"):
        StiffnessMap()(np.array([0.1, math.nan]))
    smap = StiffnessMap(x_min=0.8, x_max=2.5, a_sat=0.3, safe_x=1.0)
    assert StiffnessMap.from_dict(json.loads(json.dumps(smap.to_dict()))) == smap
    assert StiffnessMap.from_dict({}) == StiffnessMap()
    with pytest.raises(ValueError, match="gain"):
        StiffnessMap.from_dict({"gain": 2.0})
    with pytest.raises(ValueError, match="a_sat"):
        StiffnessMap.from_dict({"a_sat": "0.4"})
