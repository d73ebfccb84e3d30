"""Parameters and conditions of the simulated demonstrator (synthetic modelling choices).

The demonstrator that uses them is :mod:`reflexd.sim_backend.demonstrator.trials`,
whose module docstring explains what the parameters model and why the defaults
are what they are (geometry, timing, clearance, EMG):

* :class:`DemoConfig` -- every number of the model, validated on construction;
* :func:`condition_labels` -- the 13 conditions in generation (and seeding) order;
* :func:`obstacle_for` -- the obstacle of a condition.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from reflexd.drivers.touch import kinematics as tk
from reflexd.drivers.types import EMG_CHANNELS, Direction, Obstacle, TrialLabel

__all__ = [
    "DemoConfig",
    "condition_labels",
    "obstacle_for",
]

_DISTANCES = ("short", "long")
_HEIGHTS = ("low", "tall")
_DIRECTIONS = (Direction.LEFT, Direction.FORWARD, Direction.RIGHT)


@dataclass(frozen=True)
class DemoConfig:
    """Parameters of the simulated demonstrator (all synthetic modelling choices).

    Positions are in the board frame, metres; "task frame" is the trial's
    (x′ along start→goal, y′ left, z′ up). ``*_frac`` are relative jitters
    (uniform in ±frac); dimensionless gains have no unit suffix.
    """

    # Task and obstacles.
    start_board_m: tuple[float, float, float] = (0.02, 0.03, 0.0)
    goal_board_m: tuple[float, float, float] = (0.20, 0.09, 0.0)
    obstacle_short_board_m: tuple[float, float] = (0.08, 0.05)
    obstacle_long_board_m: tuple[float, float] = (0.13, 0.03 + 0.11 / 3.0)
    obstacle_size_m: float = 0.02
    height_low_m: float = 0.02
    height_tall_m: float = 0.08

    # Recording.
    arm_rate_hz: float = 1000.0
    emg_rate_hz: float = 200.0
    rest_before_s: float = 0.25
    rest_after_s: float = 0.30
    button_hold_s: float = 0.05

    # Ordinary motion.
    duration_s: float = 2.0
    duration_jitter_frac: float = 0.05
    endpoint_jitter_m: float = 0.0015
    bow_sd_m: float = 0.002
    lift_m: float = 0.004
    lift_jitter_m: float = 0.001
    tremor_rms_m: float = 1e-4
    tremor_cutoff_hz: float = 3.0
    sensor_noise_m: float = 2e-5

    # Reaction extents along the path.
    plateau_half_m: float = 0.025
    fall_m: float = 0.025
    lead_short_m: float = 0.030
    lead_long_m: float = 0.025
    extent_jitter_frac: float = 0.10

    # Reaction targets (task frame).
    amplitude_jitter_frac: float = 0.08
    side_offset_m: float = 0.035
    side_lift_m: float = 0.004
    side_lift_per_height: float = 0.1
    forward_clearance_m: float = 0.020
    right_low_lift_m: float = 0.004
    right_tall_offset_m: float = 0.034
    right_tall_lift_per_height: float = 0.3
    slowdown: float = 0.15
    arc_length_timing: bool = True
    corner_radius_m: float = 0.05
    corner_smoothing_m: float = 0.005

    # EMG.
    emg_rest_level: float = 0.06
    emg_speed_gain: float = 0.10
    emg_level_low: float = 0.25
    emg_level_tall: float = 0.75
    emg_level_jitter_frac: float = 0.10
    emg_early_short_m: float = 0.01
    emg_band_hz: tuple[float, float] = (20.0, 90.0)
    emg_band_taper_hz: float = 5.0
    emg_gains_counts: tuple[float, ...] = (45.0, 62.0, 80.0, 38.0, 55.0, 90.0, 30.0, 70.0)
    emg_offsets_counts: tuple[int, ...] = (1, -2, 0, 3, -1, 2, -3, 0)
    emg_floor_counts: float = 1.5

    # Gimbal.
    gimbal_centre_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gimbal_amplitude_rad: float = 0.05
    gimbal_freqs_hz: tuple[float, float, float] = (0.31, 0.23, 0.17)

    # Device.
    geometry: tk.TouchGeometry = field(default_factory=tk.TouchGeometry)
    placement: tk.BoardPlacement = field(default_factory=tk.BoardPlacement)

    def __post_init__(self) -> None:
        positive = ("obstacle_size_m", "height_low_m", "height_tall_m", "arm_rate_hz",
                    "emg_rate_hz", "duration_s", "plateau_half_m", "fall_m", "lead_short_m",
                    "lead_long_m", "tremor_cutoff_hz", "emg_band_taper_hz")
        for name in positive:
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"DemoConfig.{name} must be > 0, got {v!r}")
        non_negative = ("rest_before_s", "rest_after_s", "button_hold_s", "endpoint_jitter_m",
                        "bow_sd_m", "lift_m", "lift_jitter_m", "tremor_rms_m", "sensor_noise_m",
                        "side_offset_m", "forward_clearance_m", "right_tall_offset_m",
                        "emg_floor_counts", "gimbal_amplitude_rad", "emg_early_short_m",
                        "duration_jitter_frac", "extent_jitter_frac", "amplitude_jitter_frac",
                        "emg_level_jitter_frac", "corner_radius_m", "corner_smoothing_m")
        for name in non_negative:
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"DemoConfig.{name} must be >= 0, got {v!r}")
        for name in ("duration_jitter_frac", "extent_jitter_frac", "amplitude_jitter_frac",
                     "emg_level_jitter_frac"):
            if getattr(self, name) >= 1:
                raise ValueError(f"DemoConfig.{name} must be < 1, got {getattr(self, name)!r}")
        if not 0 <= self.slowdown < 1:
            raise ValueError(f"DemoConfig.slowdown must be in [0, 1), got {self.slowdown!r}")
        if self.start_board_m[2] != 0 or self.goal_board_m[2] != 0:
            raise ValueError("DemoConfig.start_board_m and goal_board_m must lie on the board (z = 0)")
        lo, hi = self.emg_band_hz
        if not 0 < lo < hi < self.emg_rate_hz / 2:
            raise ValueError(f"DemoConfig.emg_band_hz must satisfy 0 < lo < hi < "
                             f"{self.emg_rate_hz / 2} Hz, got {self.emg_band_hz!r}")
        if len(self.emg_gains_counts) != EMG_CHANNELS or min(self.emg_gains_counts) <= 0:
            raise ValueError(f"DemoConfig.emg_gains_counts must be {EMG_CHANNELS} positive "
                             f"numbers, got {self.emg_gains_counts!r}")
        if (len(self.emg_offsets_counts) != EMG_CHANNELS
                or any(not -128 <= int(o) <= 127 for o in self.emg_offsets_counts)):
            raise ValueError(f"DemoConfig.emg_offsets_counts must be {EMG_CHANNELS} int8 values, "
                             f"got {self.emg_offsets_counts!r}")
        ratio = self.arm_rate_hz * self.button_hold_s
        if self.button_hold_s > 0 and ratio < 1:
            raise ValueError("DemoConfig.button_hold_s is shorter than one arm sample")

    def height_m(self, height: str) -> float:
        """Metric height of a ``"low"``/``"tall"`` obstacle, m."""
        return {"low": self.height_low_m, "tall": self.height_tall_m}[height]

    def obstacle_board_m(self, distance: str) -> np.ndarray:
        """(2,) footprint centre of the ``"short"``/``"long"`` obstacle, m."""
        return np.array({"short": self.obstacle_short_board_m,
                         "long": self.obstacle_long_board_m}[distance], dtype=float)


def condition_labels() -> list[TrialLabel]:
    """The 13 conditions in generation order: ordinary, then distance x height x direction.

    The index in this list is the condition index used for seeding.
    """
    labels = [TrialLabel()]
    for d in _DISTANCES:
        for h in _HEIGHTS:
            for direction in _DIRECTIONS:
                labels.append(TrialLabel(kind="reactive", distance=d, height=h,
                                         direction=direction))
    return labels


def obstacle_for(label: TrialLabel, config: DemoConfig = DemoConfig()) -> Obstacle | None:
    """The obstacle of a condition (None for an ordinary trial)."""
    if label.kind == "ordinary":
        return None
    assert label.distance is not None and label.height is not None
    return Obstacle(p_board_m=config.obstacle_board_m(label.distance),
                    height_m=config.height_m(label.height), size_m=config.obstacle_size_m)
