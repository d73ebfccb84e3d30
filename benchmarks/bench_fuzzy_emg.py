"""Benchmarks of reflexd.skills.fuzzy and reflexd.skills.emg against peers.

``bench_fuzzy()`` times :meth:`RuleBase.blend_into` on the paper's 12-rule x
3-input base and simpful 2.12 (Takagi-Sugeno, product AND, crisp per-rule
outputs) on the same rules, and compares the two inferred outputs.
``bench_emg()`` times :meth:`EmgStiffnessFilter.process` on MYO-style
2-sample batches against ``scipy.signal.sosfilt`` with carried ``zi`` doing the
same pipeline per batch.

Timing: ``time.perf_counter_ns`` around many calls, repeated, median of the
repeats. Run with ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_fuzzy_emg.py``.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import math
import statistics
import time
from collections.abc import Callable

import numpy as np
from scipy import signal

from reflexd.skills.emg import EmgStiffnessFilter
from reflexd.skills.emg_calibration import EmgCalibration
from reflexd.skills.fuzzy import RuleBase

# The paper's conditions: distance as a fraction of path length, height in m,
# direction (dimensionless strategy, the paper's centres 0, 0.8, 1).
_DISTANCE_SETS = {"short": 0.33, "long": 0.58}
_HEIGHT_SETS = {"low": 0.02, "tall": 0.08}
_DIRECTION_SETS = {"d0": 0.0, "d08": 0.8, "d1": 1.0}
_WIDTHS = {"distance": 0.15, "height": 0.03, "direction": 0.3}


def _median_ns_per_call(fn: Callable[[int], None], calls: int, repeats: int) -> float:
    """Median over ``repeats`` of (elapsed ns / calls); ``fn(calls)`` runs the loop."""
    fn(max(1, calls // 10))  # warm-up
    per_call = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        fn(calls)
        per_call.append((time.perf_counter_ns() - t0) / calls)
    return statistics.median(per_call)


def _paper_rules() -> tuple[list[tuple[str, str, str]], np.ndarray, np.ndarray]:
    terms = list(itertools.product(_DISTANCE_SETS, _HEIGHT_SETS, _DIRECTION_SETS))
    centres = np.array([[_DISTANCE_SETS[a], _HEIGHT_SETS[b], _DIRECTION_SETS[c]]
                        for a, b, c in terms])
    widths = np.tile([_WIDTHS["distance"], _WIDTHS["height"], _WIDTHS["direction"]],
                     (len(terms), 1))
    return terms, centres, widths


def _simpful_system(sf, terms: list[tuple[str, str, str]], outputs: np.ndarray):
    """The same rule base as a simpful Sugeno system with product AND."""
    fs = sf.FuzzySystem(operators=["AND_PRODUCT"], show_banner=False, verbose=False)
    for name, sets in (("distance", _DISTANCE_SETS), ("height", _HEIGHT_SETS),
                       ("direction", _DIRECTION_SETS)):
        # simpful's Gaussian is exp(-(x-mu)^2 / (2 sigma^2)); eq. (30) has w^2.
        sigma = _WIDTHS[name] / math.sqrt(2.0)
        fsets = [sf.GaussianFuzzySet(mu=c, sigma=sigma, term=t) for t, c in sets.items()]
        fs.add_linguistic_variable(name, sf.LinguisticVariable(fsets, concept=name))
    rules = []
    for j, (a, b, c) in enumerate(terms):
        fs.set_crisp_output_value(f"y{j}", float(outputs[j]))
        rules.append(f"IF (distance IS {a}) AND (height IS {b}) AND (direction IS {c}) "
                     f"THEN (out IS y{j})")
    fs.add_rules(rules)
    return fs


def bench_fuzzy(n_points: int = 100, seed: int = 0) -> dict[str, float]:
    """Time ``blend_into`` vs simpful's Sugeno inference on the same 12 rules.

    Returns:
        ``reflexd_us``: median time of one ``blend_into`` call, us;
        ``simpful_us``: median time of one simpful inference (three
        ``set_variable`` plus ``Sugeno_inference``), us;
        ``max_abs_diff``: max over ``n_points`` random inputs of
        ``|sum_j w_j y_j - simpful|`` with crisp outputs ``y_j``.
    """
    import simpful as sf  # benchmark-only dependency

    terms, centres, widths = _paper_rules()
    rng = np.random.default_rng(seed)
    outputs = rng.uniform(-1.0, 1.0, len(terms))
    rb = RuleBase(["distance", "height", "direction"], centres, widths,
                  input_kinds=["path_fraction", "absolute", "strategy"])

    # simpful prints "Detected Sugeno model type" unconditionally; keep it quiet.
    with contextlib.redirect_stdout(io.StringIO()):
        fs = _simpful_system(sf, terms, outputs)

    points = np.column_stack([rng.uniform(0.1, 0.8, n_points), rng.uniform(0.0, 0.1, n_points),
                              rng.uniform(-0.1, 1.1, n_points)])

    def simpful_at(x: np.ndarray) -> float:
        fs.set_variable("distance", float(x[0]))
        fs.set_variable("height", float(x[1]))
        fs.set_variable("direction", float(x[2]))
        return float(fs.Sugeno_inference(["out"])["out"])

    weights = np.empty(rb.n_rules)
    diffs = []
    for x in points:
        rb.blend_into(x, weights)
        diffs.append(abs(float(weights @ outputs) - simpful_at(x)))

    point_list = list(points)

    def run_reflexd(calls: int) -> None:
        blend_into = rb.blend_into
        for k in range(calls):
            blend_into(point_list[k % n_points], weights)

    def run_simpful(calls: int) -> None:
        for k in range(calls):
            simpful_at(point_list[k % n_points])

    return {
        "reflexd_us": _median_ns_per_call(run_reflexd, 20000, 7) / 1e3,
        "simpful_us": _median_ns_per_call(run_simpful, 300, 5) / 1e3,
        "max_abs_diff": max(diffs),
    }


def bench_emg(n_batches: int = 5000, seed: int = 0) -> dict[str, float]:
    """Time ``EmgStiffnessFilter.process`` on 2-sample batches vs a scipy peer.

    The peer runs the same pipeline per batch with carried filter state:
    ``sosfilt`` (DC blocker, ``zi``) -> ``abs`` -> ``sosfilt`` (8-channel
    envelope low-pass, ``zi``) -> calibrated weighted sum of the last row.
    Its activations are checked against ours before timing.

    Returns:
        ``reflexd_us_per_sample`` and ``peer_us_per_sample``: median time per
        sample of 8 channels, us.
    """
    rng = np.random.default_rng(seed)
    amp = rng.uniform(3.0, 40.0, n_batches).repeat(2)
    raw = np.clip(np.round(rng.normal(size=(2 * n_batches, 8)) * amp[:, None]), -128, 127)
    batches = [b.copy() for b in raw.astype(np.int8).reshape(n_batches, 2, 8)]
    cal = EmgCalibration(rest=np.full(8, 2.0), mvc=np.full(8, 35.0))
    filt = EmgStiffnessFilter(cal)

    hp_sos = signal.butter(1, filt.highpass_hz, btype="highpass", fs=filt.fs_hz, output="sos")
    lp_sos = signal.butter(2, filt.lowpass_hz, btype="lowpass", fs=filt.fs_hz, output="sos")
    g = cal.channel_weights / (cal.mvc - cal.rest)
    offset = float(g @ cal.rest)
    state = {"hp": np.zeros((1, 2, 8)), "lp": np.zeros((1, 2, 8))}

    def peer_reset(first: np.ndarray) -> None:
        state["hp"] = np.zeros((1, 2, 8))
        state["hp"][0, 0, :] = -hp_sos[0, 0] * first.astype(np.float64)
        state["lp"] = np.zeros((1, 2, 8))

    def peer_process(batch: np.ndarray) -> float:
        y, state["hp"] = signal.sosfilt(hp_sos, batch, axis=0, zi=state["hp"])
        env, state["lp"] = signal.sosfilt(lp_sos, np.abs(y), axis=0, zi=state["lp"])
        a = float(env[-1] @ g) - offset
        return min(max(a, 0.0), 1.0)

    # Same numbers before timing.
    filt.reset()
    peer_reset(batches[0][0])
    for b in batches[:500]:
        filt.process(b)
        a_peer = peer_process(b)
        if abs(a_peer - filt.activation) > 1e-9:
            raise AssertionError(f"peer and reflexd disagree: {a_peer} vs {filt.activation}")

    def run_reflexd(calls: int) -> None:
        filt.reset()
        process = filt.process
        for k in range(calls):
            process(batches[k % n_batches])

    def run_peer(calls: int) -> None:
        peer_reset(batches[0][0])
        for k in range(calls):
            peer_process(batches[k % n_batches])

    return {
        "reflexd_us_per_sample": _median_ns_per_call(run_reflexd, 20000, 7) / 2e3,
        "peer_us_per_sample": _median_ns_per_call(run_peer, 5000, 7) / 2e3,
    }


if __name__ == "__main__":
    print("fuzzy:", bench_fuzzy())
    print("emg:", bench_emg())
