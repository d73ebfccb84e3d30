"""Tests of the simulated (synthetic) demonstrator."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import savgol_filter

from reflexd.drivers.touch import kinematics as tk
from reflexd.drivers.types import Direction, Trial, TrialLabel
from reflexd.sim_backend.demonstrator import trials as dm

CFG = dm.DemoConfig()
START = np.array(CFG.start_board_m)
GOAL = np.array(CFG.goal_board_m)
ROT, LENGTH = dm.task_frame(START, GOAL)
DT = 1.0 / CFG.arm_rate_hz
#: A window safely inside every trial's plateau (plateau half-width 0.025 m - 10 %).
WINDOW_HALF_M = 0.02


@pytest.fixture(scope="module")
def trials() -> list[Trial]:
    return dm.synthesize()


def _task(trial: Trial) -> np.ndarray:
    """(T, 3) tool position in the nominal task frame (x' along, y' left, z' up), m."""
    return (trial.p_board_tool_m - START) @ ROT.T


def _p_obstacle(trial: Trial) -> float:
    assert trial.obstacle is not None
    return float(((np.r_[trial.obstacle.p_board_m, 0.0] - START) @ ROT.T)[0])


def _box_distance(points: np.ndarray, trial: Trial) -> np.ndarray:
    assert trial.obstacle is not None
    lo, hi = trial.obstacle.box_min_m, trial.obstacle.box_max_m
    return np.linalg.norm(np.maximum(np.maximum(lo - points, points - hi), 0.0), axis=1)


def _reactive(trials: list[Trial], **match: str) -> list[Trial]:
    out = []
    for t in trials:
        if t.label.kind != "reactive":
            continue
        d = t.label.to_dict()
        if all(d[k] == v for k, v in match.items()):
            out.append(t)
    return out


def _assert_trials_equal(a: Trial, b: Trial) -> None:
    assert a.trial_id == b.trial_id and a.label == b.label and a.meta == b.meta
    for name in ("t_s", "p_board_tool_m", "q_rad", "qd_rad_s", "gimbal_rad", "buttons",
                 "emg_t_s", "emg"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_same_seed_is_identical_and_another_seed_differs() -> None:
    a = dm.synthesize(trials_per_condition=1, seed=7)
    b = dm.synthesize(trials_per_condition=1, seed=7)
    c = dm.synthesize(trials_per_condition=1, seed=8)
    assert len(a) == len(b) == len(c) == 13
    for x, y in zip(a, b, strict=True):
        _assert_trials_equal(x, y)
    for x, z in zip(a, c, strict=True):
        assert not np.array_equal(x.p_board_tool_m[:100], z.p_board_tool_m[:100])
        n = min(x.emg.shape[0], z.emg.shape[0])
        assert not np.array_equal(x.emg[:n], z.emg[:n])


def test_trial_k_does_not_depend_on_how_many_are_generated() -> None:
    few = {t.trial_id: t for t in dm.synthesize(trials_per_condition=2, seed=3)}
    many = {t.trial_id: t for t in dm.synthesize(trials_per_condition=4, seed=3)}
    assert set(few) < set(many)
    for tid, t in few.items():
        _assert_trials_equal(t, many[tid])
    # Within a condition, trials differ from one another.
    assert not np.array_equal(few["ordinary-000"].p_board_tool_m[300:400],
                              few["ordinary-001"].p_board_tool_m[300:400])


def test_label_counts_and_metadata(trials: list[Trial]) -> None:
    assert len(trials) == 65
    keys = [t.label.key for t in trials]
    assert keys.count("ordinary") == 5
    expected = {f"{d}/{h}/{r}" for d in ("short", "long") for h in ("low", "tall")
                for r in ("left", "forward", "right")}
    assert {k for k in keys if k != "ordinary"} == expected
    for k in expected:
        assert keys.count(k) == 5
    assert len({t.trial_id for t in trials}) == 65
    for t in trials:
        assert t.synthetic is True
        assert t.meta["synthetic"] == "true"
        assert t.meta["seed"] == "0"
        assert t.meta["generator"] == "reflexd.sim_backend.demonstrator"
        np.testing.assert_array_equal(t.start_board_m, START)
        np.testing.assert_array_equal(t.goal_board_m, GOAL)
        if t.label.kind == "reactive":
            assert t.obstacle is not None
            assert t.obstacle.height_m == CFG.height_m(str(t.label.height))
            assert t.obstacle.size_m == 0.02
        else:
            assert t.obstacle is None


def test_obstacles_sit_on_the_nominal_straight_path() -> None:
    for distance, x in (("short", 0.08), ("long", 0.13)):
        o = CFG.obstacle_board_m(distance)
        assert o[0] == x
        assert abs(((np.r_[o, 0.0] - START) @ ROT.T)[1]) < 1e-12


def test_sample_clocks_and_buttons(trials: list[Trial]) -> None:
    for t in trials:
        n = t.t_s.shape[0]
        np.testing.assert_array_equal(t.t_s, np.arange(n) * 0.001)
        m = t.emg_t_s.shape[0]
        np.testing.assert_array_equal(t.emg_t_s, np.arange(m) * 0.005)
        assert t.emg_t_s[-1] <= t.t_s[-1] < t.emg_t_s[-1] + 0.005
        assert np.all(t.buttons[:50] == 1) and np.all(t.buttons[-50:] == 1)
        assert np.all(t.buttons[50:-50] == 0)
        # Rest (0.25 s + 0.3 s) plus a movement of at least the jittered nominal 2 s.
        assert t.t_s[-1] > 0.55 + 0.95 * 2.0


def test_starts_and_ends_near_the_nominal_points_at_rest(trials: list[Trial]) -> None:
    n_rest = int(0.2 / DT)
    for t in trials:
        p = t.p_board_tool_m
        assert np.linalg.norm(p[:n_rest].mean(axis=0) - START) < 0.003, t.trial_id
        assert np.linalg.norm(p[-n_rest:].mean(axis=0) - GOAL) < 0.003, t.trial_id
        assert np.abs(p[:n_rest] - START).max() < 0.003
        assert np.abs(p[-n_rest:] - GOAL).max() < 0.003
        v = savgol_filter(p, 51, 3, deriv=1, delta=DT, axis=0)
        speed = np.linalg.norm(v, axis=1)
        # (The filter's first and last 25 samples are polynomial extrapolations.)
        assert speed[25:n_rest].max() < 0.005, t.trial_id
        assert speed[-n_rest:-25].max() < 0.005, t.trial_id
        # ... and it does move in between.
        assert speed.max() > 0.1


def test_every_reaction_clears_the_obstacle_by_15_mm(trials: list[Trial]) -> None:
    reactive = [t for t in trials if t.label.kind == "reactive"]
    assert len(reactive) == 60
    worst = min(_box_distance(t.p_board_tool_m, t).min() for t in reactive)
    assert worst >= 0.015


def test_more_trials_also_clear_the_obstacle() -> None:
    many = dm.synthesize(trials_per_condition=8, seed=11)
    worst = min(_box_distance(t.p_board_tool_m, t).min() for t in many if t.obstacle is not None)
    assert worst >= 0.015


def test_ordinary_trials_stay_near_the_straight_line(trials: list[Trial]) -> None:
    for t in trials:
        if t.label.kind != "ordinary":
            continue
        x = _task(t)
        assert np.abs(x[:, 1]).max() < 0.01
        assert x[:, 2].max() < 0.008 and x[:, 2].min() > -0.001


def _window(trial: Trial) -> np.ndarray:
    x = _task(trial)
    p_o = _p_obstacle(trial)
    sel = np.abs(x[:, 0] - p_o) <= WINDOW_HALF_M
    assert sel.sum() > 50
    return x[sel]


def test_left_goes_left_and_right_goes_right(trials: list[Trial]) -> None:
    for t in _reactive(trials, direction="left"):
        assert _window(t)[:, 1].mean() > 0.025, t.trial_id
    for t in _reactive(trials, direction="right"):
        assert _window(t)[:, 1].mean() < -0.025, t.trial_id
    for t in _reactive(trials, direction="forward"):
        assert abs(_window(t)[:, 1].mean()) < 0.006, t.trial_id


def test_forward_goes_over_the_top(trials: list[Trial]) -> None:
    for t in _reactive(trials, direction="forward"):
        assert t.obstacle is not None
        assert _window(t)[:, 2].min() > t.obstacle.height_m + 0.015, t.trial_id
    # The side passes stay below the top of a tall obstacle.
    for t in _reactive(trials, height="tall", direction="left") + \
            _reactive(trials, height="tall", direction="right"):
        assert _task(t)[:, 2].max() < CFG.height_tall_m


def _deviation_on_grid(trial: Trial, grid: np.ndarray) -> np.ndarray:
    """(len(grid), 2) y' and z' of the trial as functions of the along-path coordinate."""
    x = _task(trial)
    p = np.maximum.accumulate(x[:, 0])
    pu, idx = np.unique(p, return_index=True)
    return np.stack([np.interp(grid, pu, x[idx, 1]), np.interp(grid, pu, x[idx, 2])], axis=1)


def test_reaction_starts_earlier_when_the_obstacle_is_near(trials: list[Trial]) -> None:
    grid = np.linspace(0.0, LENGTH, 1901)
    ordinary = np.mean([_deviation_on_grid(t, grid) for t in trials
                        if t.label.kind == "ordinary"], axis=0)
    onset: dict[str, float] = {}
    for key in {t.label.key for t in trials if t.label.kind == "reactive"}:
        group = [t for t in trials if t.label.key == key]
        dev = np.mean([_deviation_on_grid(t, grid) for t in group], axis=0) - ordinary
        direction = group[0].label.direction
        # The deviation in the direction of the reaction (robust to the random bow).
        signed = {Direction.LEFT: dev[:, 0], Direction.RIGHT: -dev[:, 0],
                  Direction.FORWARD: dev[:, 1]}[direction]
        first = int(np.argmax(signed > 0.002))
        assert signed[first] > 0.002
        onset[key] = grid[first] - _p_obstacle(group[0])
    lag = np.array([onset[f"long/{h}/{d}"] - onset[f"short/{h}/{d}"]
                    for h in ("low", "tall") for d in ("left", "forward", "right")])
    assert all(v < 0 for v in onset.values())  # the reaction starts before the obstacle
    assert lag.mean() > 0.002
    assert np.sum(lag > 0) >= 5


def _emg_envelope(trial: Trial) -> np.ndarray:
    """(N,) channel-mean envelope: offset removed, rectified, 0.1 s moving average."""
    x = trial.emg.astype(float)
    x = np.abs(x - np.median(x, axis=0))
    k = np.ones(20) / 20
    return np.mean([np.convolve(x[:, c], k, mode="same") for c in range(x.shape[1])], axis=0)


def _emg_in_window(trial: Trial) -> float:
    x = _task(trial)
    p_emg = np.interp(trial.emg_t_s, trial.t_s, x[:, 0])
    sel = np.abs(p_emg - _p_obstacle(trial)) <= WINDOW_HALF_M
    assert sel.sum() > 5
    return float(_emg_envelope(trial)[sel].mean())


def test_emg_envelope_rises_with_obstacle_height(trials: list[Trial]) -> None:
    for d in ("short", "long"):
        for r in ("left", "forward", "right"):
            low = np.mean([_emg_in_window(t) for t in _reactive(trials, distance=d, height="low",
                                                                 direction=r)])
            tall = np.mean([_emg_in_window(t) for t in _reactive(trials, distance=d,
                                                                  height="tall", direction=r)])
            assert tall > 1.5 * low, (d, r, low, tall)
    # And above the rest level at the start of the recording.
    for t in _reactive(trials, height="low"):
        rest = _emg_envelope(t)[5:40].mean()
        assert _emg_in_window(t) > 2.0 * rest, t.trial_id


def test_emg_is_raw_int8(trials: list[Trial]) -> None:
    for t in trials:
        assert t.emg.dtype == np.int8
        assert t.emg.shape == (t.emg_t_s.shape[0], 8)
        assert t.emg.min() >= -128 and t.emg.max() <= 127
        # Not constant, and no channel is dead.
        assert np.all(t.emg.std(axis=0) > 1.0)


def test_joint_angles_within_limits_and_consistent(trials: list[Trial]) -> None:
    for t in trials:
        assert np.all(tk.within_limits(t.q_rad, CFG.geometry))
        p = tk.device_to_board(tk.fk(t.q_rad, CFG.geometry), CFG.placement)
        np.testing.assert_allclose(p, t.p_board_tool_m, atol=1e-10)
        # qd is the velocity of the motion: close to a smoothed derivative of q.
        qd = savgol_filter(t.q_rad, 51, 3, deriv=1, delta=DT, axis=0)
        assert np.abs(qd[30:-30] - t.qd_rad_s[30:-30]).max() < 0.05
        assert np.all(np.isfinite(t.gimbal_rad)) and np.abs(t.gimbal_rad).max() < 0.1
        assert np.abs(np.diff(t.gimbal_rad, axis=0)).max() < 1e-3


def test_paths_are_smooth(trials: list[Trial]) -> None:
    worst_jerk = {"ordinary": 0.0, "reactive": 0.0}
    worst_acc = {"ordinary": 0.0, "reactive": 0.0}
    for t in trials:
        p = t.p_board_tool_m
        acc = savgol_filter(p, 101, 3, deriv=2, delta=DT, axis=0)[60:-60]
        jerk = savgol_filter(p, 101, 3, deriv=3, delta=DT, axis=0)[60:-60]
        kind = t.label.kind
        worst_acc[kind] = max(worst_acc[kind], float(np.linalg.norm(acc, axis=1).max()))
        worst_jerk[kind] = max(worst_jerk[kind], float(np.linalg.norm(jerk, axis=1).max()))
    # Minimum jerk over 0.19 m in 2 s peaks at about 1.4 m/s^3 and 0.28 m/s^2.
    assert worst_jerk["ordinary"] < 10.0
    assert worst_acc["ordinary"] < 0.6
    assert worst_jerk["reactive"] < 200.0
    assert worst_acc["reactive"] < 5.0


def test_reactions_slow_the_movement_down(trials: list[Trial]) -> None:
    ordinary = [t.t_s[-1] for t in trials if t.label.kind == "ordinary"]
    for t in trials:
        if t.label.kind == "reactive":
            assert t.t_s[-1] > max(ordinary) - 0.05, t.trial_id
    tall_forward = np.mean([t.t_s[-1] for t in _reactive(trials, height="tall",
                                                          direction="forward")])
    assert tall_forward > np.mean(ordinary) + 0.5
    # The tool's path speed stays near the ordinary peak (arc-length timing).
    peak = max(np.linalg.norm(savgol_filter(t.p_board_tool_m, 51, 3, deriv=1, delta=DT,
                                            axis=0), axis=1).max() for t in trials)
    assert peak < 1.875 * 0.19 / (0.95 * 2.0) * 1.1


def test_literal_progress_timing_is_available_and_faster() -> None:
    label = TrialLabel(kind="reactive", distance="long", height="tall",
                       direction=Direction.FORWARD)
    obstacle = dm.obstacle_for(label)
    literal = replace(CFG, arc_length_timing=False)
    a = dm.synthesize_trial(label, obstacle, np.random.default_rng(5), CFG, "a")
    b = dm.synthesize_trial(label, obstacle, np.random.default_rng(5), literal, "b")
    assert b.t_s[-1] < a.t_s[-1] - 0.5
    # The geometry does not depend on the timing model: it still clears the box.
    assert _box_distance(b.p_board_tool_m, b).min() >= 0.015
    peak_literal = np.linalg.norm(np.gradient(b.p_board_tool_m, DT, axis=0), axis=1).max()
    peak_default = np.linalg.norm(np.gradient(a.p_board_tool_m, DT, axis=0), axis=1).max()
    assert peak_literal > 2.0 * peak_default


def test_synthesize_trial_directly() -> None:
    label = TrialLabel(kind="reactive", distance="short", height="low", direction="left")
    obstacle = dm.obstacle_for(label)
    t = dm.synthesize_trial(label, obstacle, np.random.default_rng(0), CFG, "x",
                            meta={"operator": "sim"})
    assert t.trial_id == "x" and t.meta["operator"] == "sim" and t.meta["synthetic"] == "true"
    with pytest.raises(ValueError, match="obstacle"):
        dm.synthesize_trial(label, None, np.random.default_rng(0), CFG, "x")
    with pytest.raises(ValueError, match="obstacle"):
        dm.synthesize_trial(TrialLabel(), obstacle, np.random.default_rng(0), CFG, "x")


def test_config_validates() -> None:
    with pytest.raises(ValueError, match="duration_s"):
        dm.DemoConfig(duration_s=0.0)
    with pytest.raises(ValueError, match="emg_gains_counts"):
        dm.DemoConfig(emg_gains_counts=(40.0,) * 7)
    with pytest.raises(ValueError, match="emg_band_hz"):
        dm.DemoConfig(emg_band_hz=(20.0, 120.0))
    with pytest.raises(ValueError, match="slowdown"):
        dm.DemoConfig(slowdown=1.0)
    with pytest.raises(ValueError, match="trials_per_condition"):
        dm.synthesize(trials_per_condition=-1)


def test_reaction_bump_shape() -> None:
    p = np.linspace(0.0, 0.2, 2001)
    b = dm.reaction_bump(p, 0.1, 0.02, 0.03, 0.025)
    assert b.min() == 0.0 and b.max() == 1.0
    assert np.all(b[(p >= 0.08) & (p <= 0.12)] == 1.0)
    assert np.all(b[p <= 0.05] == 0.0) and np.all(b[p >= 0.145] == 0.0)
    rising = b[(p > 0.05) & (p < 0.08)]
    assert np.all(np.diff(rising) > 0)
