"""The calibration estimate from an explicit protocol (:func:`calibration_from_segments`)."""

from __future__ import annotations

import numpy as np
import pytest

from reflexd.skills.emg import (
    MAX_RAIL_FRACTION,
    PEAK_WINDOW_S,
    REST_SETTLE_S,
    calibration_from_segments,
    envelopes_offline,
)

FS = 200.0


def protocol_recording(seed: int = 0, rest_sd: float = 2.0, mvc_sds=(25.0, 30.0, 35.0)):
    """Gaussian 'EMG': 5 s rest, then per repetition 3 s at ``sd`` and 4 s of rest."""
    rng = np.random.default_rng(seed)
    parts, rest, mvc = [rest_sd * rng.standard_normal((1000, 8))], [(0, 1000)], []
    i = 1000
    for sd in mvc_sds:
        parts.append(sd * rng.standard_normal((600, 8)))
        mvc.append((i, i + 600))
        parts.append(rest_sd * rng.standard_normal((800, 8)))
        i += 1400
    x = np.clip(np.rint(np.concatenate(parts)), -128, 127).astype(np.int8)
    return x, rest, mvc


def brute_force(x, rest, mvc):
    env = envelopes_offline(x, FS)
    settle, w = int(REST_SETTLE_S * FS), int(PEAK_WINDOW_S * FS)
    r = np.concatenate([env[a + settle:b] for a, b in rest]).mean(axis=0)
    peaks = []
    for a, b in mvc:
        peaks.append(np.max([env[j:j + w].mean(axis=0) for j in range(a, b - w + 1)], axis=0))
    return r, np.mean(peaks, axis=0)


def test_rest_is_the_mean_settled_envelope_and_mvc_the_mean_of_the_peak_seconds() -> None:
    x, rest, mvc = protocol_recording()
    cal = calibration_from_segments([(x, rest, mvc)], FS)
    r, m = brute_force(x, rest, mvc)
    np.testing.assert_allclose(cal.rest, r, rtol=1e-12)
    np.testing.assert_allclose(cal.mvc, m, rtol=1e-9)
    # the three efforts (25, 30, 35 counts) average to about the middle one's envelope
    np.testing.assert_allclose(cal.mvc / cal.rest, 30.0 / 2.0 * np.ones(8), rtol=0.25)


def test_the_first_second_of_rest_does_not_count() -> None:
    x, rest, mvc = protocol_recording()
    y = x.copy()
    y[:100] = 100  # the operator still moving when told to relax: offset spikes
    a = calibration_from_segments([(x, rest, mvc)], FS)
    b = calibration_from_segments([(y, rest, mvc)], FS)
    # the zero-phase envelope spreads the disturbance a little beyond the settling second
    np.testing.assert_allclose(a.rest, b.rest, rtol=0.02)
    np.testing.assert_allclose(a.mvc, b.mvc, rtol=1e-9)  # the IIR tails reach that far, barely


def test_recordings_are_pooled() -> None:
    one, two = protocol_recording(1), protocol_recording(2, rest_sd=3.0, mvc_sds=(40.0,))
    cal = calibration_from_segments([one, two], FS)
    (r1, m1), (r2, m2) = brute_force(*one), brute_force(*two)
    np.testing.assert_allclose(cal.rest, (r1 * 800 + r2 * 800) / 1600, rtol=1e-12)
    np.testing.assert_allclose(cal.mvc, (3 * m1 + m2) / 4, rtol=1e-9)


@pytest.mark.parametrize("edit, message", [
    (lambda x, r, m: (x, [], m), "recording 0: no rest segment"),
    (lambda x, r, m: (x, r, []), "recording 0: no contraction segment"),
    (lambda x, r, m: (x, r, [(5000, 99999)]),
     r"recording 0: contraction range \(5000, 99999\) is not inside"),
    (lambda x, r, m: (x, r, [(1000, 1150)]), "recording 0: contraction 1 holds 0.75 s of EMG, shorter than "
                                             "the 1 s peak window"),
    (lambda x, r, m: (x, [(0, 350)], m), r"0.75 s of settled rest \(after 1 s of settling per rest "
                                         r"segment\), need at least 1 s"),
])
def test_bad_segments_are_refused(edit, message) -> None:
    with pytest.raises(ValueError, match=message):
        calibration_from_segments([edit(*protocol_recording())], FS)
    with pytest.raises(ValueError, match="no calibration recordings"):
        calibration_from_segments([], FS)


def test_flat_and_saturated_channels_are_refused_naming_each() -> None:
    x, rest, mvc = protocol_recording()
    x = x.astype(np.int32)
    rng = np.random.default_rng(9)
    x[:, 2] = np.rint(2.0 * rng.standard_normal(x.shape[0]))     # electrode off: the floor only
    x[:, 6] = np.clip(x[:, 6] * 8, -128, 127)                     # clipped at every contraction
    with pytest.raises(ValueError) as e:
        calibration_from_segments([(x.astype(np.int8), rest, mvc)], FS)
    msg = str(e.value)
    assert "channel 2: flat (MVC level" in msg and "is not above 2 x its rest level" in msg
    assert "channel 6: saturated (" in msg and f"more than {MAX_RAIL_FRACTION:.0%})" in msg
    assert "channel 0" not in msg


def test_a_channel_stuck_at_a_rail_is_saturated_at_rest() -> None:
    x, rest, mvc = protocol_recording()
    x[:, 4] = 127
    with pytest.raises(ValueError, match=r"channel 4: saturated \(100% of its samples in the contractions"):
        calibration_from_segments([(x, rest, mvc)], FS)
