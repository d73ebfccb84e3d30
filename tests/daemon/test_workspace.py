"""The whole-path workspace check: every sample of a reference inside the
supervisor's box (its margin not counted), the first one out named."""

from __future__ import annotations

import numpy as np
import pytest

from reflexd.daemon.safety.types import SupervisorConfig
from reflexd.daemon.safety.workspace import OutsideWorkspace, check_reference_inside

SETTINGS = SupervisorConfig()  # the board, 210 x 130 mm, z from -5 mm to 150 mm; margin 20 mm


def line(a, b, n=101, dt=0.01):
    s = np.linspace(0.0, 1.0, n)[:, None]
    return np.arange(n) * dt, (1 - s) * np.asarray(a, float) + s * np.asarray(b, float)


def test_a_reference_inside_passes_its_box_edges_included():
    check_reference_inside(*line((0.04, 0.06, 0.005), (0.18, 0.04, 0.005)), SETTINGS)
    check_reference_inside(*line((0.0, 0.0, -0.005), (0.21, 0.13, 0.15)), SETTINGS)


def test_the_first_sample_out_is_named_with_tick_time_point_axis_and_limit():
    t, x = line((0.10, 0.05, 0.0), (0.10, 0.05, 0.50))  # z climbs 5 mm per sample to 50 cm
    with pytest.raises(OutsideWorkspace) as e:
        check_reference_inside(t, x, SETTINGS)
    err = e.value
    assert (err.tick, err.axis, err.limit_m) == (31, "z", 0.15)
    assert err.t_s == pytest.approx(0.31) and err.point_m == pytest.approx((0.10, 0.05, 0.155))
    assert str(err).startswith("the task's reference leaves the workspace at tick 31 (t = 0.310 s): "
                               "point (100.0, 50.0, 155.0) mm, z = 155.0 mm above the upper limit 150.0 mm")
    assert isinstance(err, ValueError)


def test_the_margin_is_not_counted_and_every_axis_is_checked():
    # 1 cm off the board in -x: inside the supervisor's 2 cm margin, refused all the same
    with pytest.raises(OutsideWorkspace, match=r"x = -10.0 mm below the lower limit 0.0 mm") as e:
        check_reference_inside(*line((0.05, 0.05, 0.01), (-0.01, 0.05, 0.01), n=7), SETTINGS)
    assert e.value.tick == 6
    with pytest.raises(OutsideWorkspace, match=r"y = 140.0 mm above the upper limit 130.0 mm"):
        check_reference_inside(*line((0.05, 0.12, 0.01), (0.05, 0.14, 0.01), n=3), SETTINGS)
    with pytest.raises(OutsideWorkspace, match=r"z = -6.0 mm below"):
        check_reference_inside(*line((0.05, 0.05, 0.0), (0.05, 0.05, -0.006), n=2), SETTINGS)


def test_a_custom_workspace_and_bad_samples():
    tight = SupervisorConfig(workspace_max_board_m=(0.21, 0.13, 0.02))
    with pytest.raises(OutsideWorkspace, match="upper limit 20.0 mm"):
        check_reference_inside(*line((0.05, 0.05, 0.01), (0.05, 0.05, 0.03), n=3), tight)
    t, x = line((0.05, 0.05, 0.01), (0.06, 0.05, 0.01), n=4)
    x[2, 1] = np.nan
    with pytest.raises(OutsideWorkspace) as e:
        check_reference_inside(t, x, SETTINGS)
    assert (e.value.tick, e.value.axis) == (2, "y")
    with pytest.raises(ValueError, match=r"\(T, 3\) positions"):
        check_reference_inside(t, x[:, :2], SETTINGS)
