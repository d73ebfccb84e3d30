"""DMP reproduction on handwriting-like shapes against movement_primitives.

The shapes are ``benchmarks/handwriting.py`` (loaded by path: the benchmark
compares both libraries live on the same shapes). movement_primitives is not a
test dependency, so its errors are committed below: measured with
movement_primitives 0.9.1 (``DMP(n_dims=3, execution_time=2, dt=0.002,
n_weights_per_dim=50)``, ``imitate``, ``configure(start_y, goal_y)``,
``open_loop``, interpolated onto the demonstration's times), as
``benchmarks/skills.py`` prints them.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from reflexd.skills.dmp import DMP


def _load_shapes():
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "handwriting.py"
    spec = importlib.util.spec_from_file_location("reflexd_bench_handwriting", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


hw = _load_shapes()

# relative RMSE (%) of movement_primitives' reproduction, 50 kernels
PEER_REL_RMSE_PCT = {
    "reach": 0.1498,
    "loops": 0.6802,
    "lissajous": 0.8727,
    "sines": 0.2630,
    "word": 0.5837,
    "line": 1.2506,
}
# ours must beat the committed number by this fraction, so that a few percent
# of platform or version drift in either library cannot flip the comparison
MARGIN = 0.05


def test_the_reference_covers_every_shape():
    assert tuple(PEER_REL_RMSE_PCT) == hw.SHAPES


@pytest.mark.parametrize("name", hw.SHAPES)
def test_reproduction_is_at_least_as_good_as_movement_primitives(name):
    t, x = hw.shape(name)
    r = DMP(n_basis=50).fit(t, x).rollout()
    ours = 100.0 * hw.relative_rmse(r.x, x)
    assert ours <= (1.0 - MARGIN) * PEER_REL_RMSE_PCT[name], (name, ours)


def test_the_lead_on_the_simple_reach_stays_fivefold():
    t, x = hw.shape("reach")
    ours = 100.0 * hw.relative_rmse(DMP(n_basis=50).fit(t, x).rollout().x, x)
    assert 5.0 * ours <= PEER_REL_RMSE_PCT["reach"], ours


@pytest.mark.parametrize("name", ["loops", "word"])
def test_a_1khz_rollout_is_as_faithful_as_the_demonstration_grid(name):
    """The path fit uses the demonstration's 2 ms grid; the daemon runs at 1 kHz."""
    t, x = hw.shape(name)
    dmp = DMP(n_basis=50).fit(t, x)
    fine = dmp.rollout(dt_s=0.001)
    on_demo = np.column_stack([np.interp(t, fine.t_s, fine.x[:, k]) for k in range(3)])
    assert hw.relative_rmse(on_demo, x) <= 1.01 * hw.relative_rmse(dmp.rollout().x, x)
