"""The supervisor's compiled healthy-tick test against its Python test.

``reflexd.daemon.safety._cchecks.passes`` replaces the comparisons of
``Supervisor._passes`` when built; a tick it passes must be one the Python test
passes, and the other way round, on random states with every kind of trip
(non-finite values, fast joints, the tool outside the box, over-limit torques,
stale samples, overruns, the STOPPING state that skips the workspace) and on
inputs that are not (3,) float64 arrays. It must be built wherever the package
is installed, unless ``REFLEXD_KERNELS=python`` asks for the Python code.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from reflexd.daemon.safety import supervisor as supervisor_module
from reflexd.daemon.safety.supervisor import Supervisor
from reflexd.daemon.safety.types import State, SupervisorConfig
from reflexd.drivers.touch.inertia import TOUCH_LIMITS
from reflexd.drivers.types import ArmState
from reflexd.skills import kernels

pytestmark = pytest.mark.skipif(os.environ.get(kernels.ENV_VAR, "").lower() == "python",
                                reason="REFLEXD_KERNELS=python asks for the Python code")

TMAX = np.asarray(TOUCH_LIMITS.tau_max_nm)


def pair(monkeypatch) -> tuple[Supervisor, Supervisor]:
    cfg = SupervisorConfig()
    compiled = Supervisor(cfg, TOUCH_LIMITS)
    with monkeypatch.context() as m:
        m.setattr(supervisor_module, "_COMPILED", None)
        python = Supervisor(cfg, TOUCH_LIMITS)
    assert compiled._cpasses is not None and python._cpasses is None
    for s in (compiled, python):
        s.arm(0)
        s.start(0)
    return compiled, python


def test_the_compiled_test_is_built():
    assert supervisor_module._COMPILED is not None


def test_the_compiled_test_passes_exactly_the_ticks_the_python_test_passes(monkeypatch):
    compiled, python = pair(monkeypatch)
    cfg = SupervisorConfig()
    lo, hi = np.asarray(cfg.workspace_min_board_m), np.asarray(cfg.workspace_max_board_m)
    rng = np.random.default_rng(3)
    verdicts = {True: 0, False: 0}
    for i in range(20000):
        t = 1_000_000 * (i + 1)
        q, qd, gim, p = rng.normal(0, 1, 3), rng.normal(0, 1.0, 3), rng.normal(0, 1, 3), rng.uniform(lo, hi)
        tau = rng.uniform(-1.2, 1.2, 3) * TMAX
        r = rng.random()
        if r < 0.05:
            qd[rng.integers(3)] *= 30.0
        elif r < 0.10:
            p[rng.integers(3)] += rng.choice([-1, 1]) * 0.05
        elif r < 0.13:
            (q, qd, gim, p, tau)[rng.integers(5)][rng.integers(3)] = rng.choice([np.nan, np.inf, -np.inf])
        elif r < 0.14:
            q[:2] = 1e308  # finite values whose sum overflows
        state = ArmState(t, q, qd, gim, 0, p)
        odd = r > 0.98
        if odd:  # not a C-contiguous float64 (3,) command
            odd_kinds = [tau.astype(np.float32), tau[:2], tau.tolist(), np.repeat(tau, 2)[::2]]
            tau = odd_kinds[int(rng.integers(4))]
        stopping = rng.random() < 0.2
        stale_ns = int(rng.choice([0] * 20 + [60_000_000]))
        emg = t - int(rng.choice([0] * 50 + [200_000_000]))
        got = []
        for s in (compiled, python):
            s._state = State.STOPPING if stopping else State.RUNNING
            s._sample_ns = t - stale_ns
            got.append(s._passes(t, state, tau, emg))
        if odd:  # the compiled test refuses what it cannot read; the full checks then decide
            assert not got[0] or got[1], (i, state, tau, stopping)
        else:
            assert got[0] == got[1], (i, state, tau, stopping)
        verdicts[got[0]] += 1
    assert verdicts[True] > 5000 and verdicts[False] > 3000, verdicts


@pytest.mark.parametrize("make", [lambda t: t.astype(np.float32), lambda t: np.repeat(t, 2)[::2],
                                  lambda t: t.tolist(), lambda t: t[:2]])
def test_a_command_the_compiled_test_cannot_read_gets_the_python_outcome(monkeypatch, make):
    compiled, python = pair(monkeypatch)
    cfg = SupervisorConfig()
    p = 0.5 * (np.asarray(cfg.workspace_min_board_m) + np.asarray(cfg.workspace_max_board_m))
    for k, scale in enumerate((0.5, 0.9, 1.5)):
        t = 1_000_000 * (k + 1)
        state = ArmState(t, np.zeros(3), np.zeros(3), np.zeros(3), 0, p)
        tau = make(TMAX * scale)
        a, b = compiled.check(t, state, tau, t, 0).copy(), python.check(t, state, tau, t, 0).copy()
        np.testing.assert_array_equal(a, b)
        assert compiled.state is python.state and compiled.fault_reason == python.fault_reason
