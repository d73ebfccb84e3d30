"""DMP: public API, reproduction, generalisation, the task frame (eq. (3)'s
vanishing amplitude and lateral mirroring),
the online stepper."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from reflexd.skills.dmp import DMP
from reflexd.skills.frames import task_frame
from reflexd.skills.smoothing import smooth_derivatives


def reach(n: int = 1000, duration: float = 2.0, start=(0.02, 0.03, 0.0), goal=(0.20, 0.09, 0.0),
          lift: float = 0.03, bow: float = 0.01, noise: float = 0.0, seed: int = 0):
    """A minimum-jerk reach with a vertical lift and a bow to the left (+y')."""
    t = np.linspace(0.0, duration, n)
    u = t / duration
    mj = 10 * u**3 - 15 * u**4 + 6 * u**5
    start = np.asarray(start, float)
    goal = np.asarray(goal, float)
    fr = task_frame(start, goal)
    xt = np.column_stack([fr.length * mj, bow * np.sin(np.pi * mj), lift * np.sin(np.pi * mj) ** 2])
    x = fr.to_world(xt)
    if noise:
        x = x + np.random.default_rng(seed).normal(0.0, noise, x.shape)
    return t, x


def test_public_api_reproduces_the_demonstration():
    t, x = reach()
    dmp = DMP(n_basis=50)
    assert dmp.fit(t, x) is dmp
    r = dmp.rollout()
    assert r.t_s.shape == (1000,) and r.x.shape == (1000, 3)
    assert r.xd.shape == (1000, 3) and r.xdd.shape == (1000, 3)
    np.testing.assert_allclose(r.t_s, t, atol=1e-12)
    rmse = np.sqrt(np.mean((r.x - x) ** 2))
    assert rmse < 1e-5, rmse  # 10 um on a 19 cm reach
    assert np.linalg.norm(r.x[-1] - x[-1]) < 1e-5
    np.testing.assert_allclose(r.x[0], x[0], atol=1e-12)


def test_reproduction_with_sensor_noise_is_within_noise():
    t, x = reach(noise=2e-5)
    r = DMP(50).fit(t, x).rollout()
    t0, x0 = reach()
    assert np.sqrt(np.mean((r.x - x0) ** 2)) < 5e-5


def test_velocity_and_acceleration_are_consistent_with_position():
    t, x = reach()
    r = DMP(50).fit(t, x).rollout()
    dt = t[1] - t[0]
    v_fd = np.gradient(r.x, dt, axis=0)
    a_fd = np.gradient(r.xd, dt, axis=0)
    assert np.abs(v_fd - r.xd)[5:-5].max() < 2e-3 * np.abs(r.xd).max()
    assert np.abs(a_fd - r.xdd)[5:-5].max() < 2e-2 * np.abs(r.xdd).max()


def test_new_goal_start_and_duration():
    t, x = reach()
    dmp = DMP(50).fit(t, x)
    start, goal = np.array([0.05, 0.05, 0.01]), np.array([0.15, 0.11, 0.02])
    r = dmp.rollout(start=start, goal=goal, duration_s=3.0, dt_s=0.002)
    assert r.t_s[-1] == pytest.approx(3.0)
    assert r.t_s.shape == (1501,)
    np.testing.assert_allclose(r.x[0], start, atol=1e-12)
    assert np.linalg.norm(r.x[-1] - goal) < 5e-5
    # a slower movement has lower peak speed, in proportion
    assert np.abs(r.xd).max() < np.abs(dmp.rollout().xd).max()


def test_goal_is_reached_and_held_after_the_duration():
    t, x = reach()
    dmp = DMP(50).fit(t, x)
    r = dmp.rollout(n_steps=3000)
    tail = r.x[1000:]
    assert np.linalg.norm(tail - x[-1], axis=1).max() < 2e-4
    assert np.linalg.norm(r.x[-1] - x[-1]) < 2e-5


def test_stable_at_coarse_and_fine_steps():
    t, x = reach()
    dmp = DMP(50).fit(t, x)
    for dt in (1e-4, 1e-3, 0.05):
        r = dmp.rollout(dt_s=dt)
        assert np.all(np.isfinite(r.x))
        assert np.linalg.norm(r.x[-1] - x[-1]) < 2e-3


def test_elementwise_scaling_loses_vertical_motion():
    """Start and goal share z: eq. (3)'s A = g - x0 deletes the lift."""
    t, x = reach(lift=0.04)
    lit = DMP(50, scaling="elementwise").fit(t, x).rollout()
    task = DMP(50).fit(t, x).rollout()
    assert np.abs(task.x[:, 2] - x[:, 2]).max() < 1e-4
    assert task.x[:, 2].max() > 0.039
    # the paper-literal DMP cannot leave the plane z = 0
    assert np.abs(lit.x[:, 2]).max() < 1e-9


def test_task_frame_keeps_a_left_detour_on_the_left():
    """The paper's Fig. 9 task flips the sign of the y displacement."""
    t, x = reach(bow=0.02, lift=0.0)
    new_start, new_goal = np.array([0.04, 0.06, 0.0]), np.array([0.18, 0.04, 0.0])
    fr = task_frame(new_start, new_goal)
    lateral = {}
    for scaling in ("task", "elementwise"):
        r = DMP(50, scaling=scaling).fit(t, x).rollout(new_start, new_goal)
        lateral[scaling] = fr.to_task(r.x)[:, 1]
    mid = slice(400, 600)
    assert lateral["task"][mid].min() > 0.015  # still 2 cm to the left
    assert lateral["elementwise"][mid].max() < 0.0  # mirrored to the right


def test_stepper_equals_rollout_and_does_not_allocate():
    t, x = reach()
    dmp = DMP(50).fit(t, x)
    goal = np.array([0.17, 0.05, 0.0])
    r = dmp.rollout(goal=goal, duration_s=1.5)
    st = dmp.stepper(goal=goal, duration_s=1.5)
    out = np.empty((r.t_s.shape[0], 3, 3))
    for k in range(r.t_s.shape[0]):
        out[k] = st.step()
    np.testing.assert_allclose(out[:, 0], r.x, atol=1e-12)
    np.testing.assert_allclose(out[:, 1], r.xd, atol=1e-10)
    np.testing.assert_allclose(out[:, 2], r.xdd, atol=1e-8)
    assert st.done
    # past the table it holds the goal
    for _ in range(2000):
        ref = st.step()
    assert np.linalg.norm(ref[0] - goal) < 1e-4
    # no allocation per step: the same output buffer every tick, and nothing
    # retained (the tick counter's int object aside)
    st.reset()
    assert st.step() is st.step()
    tracemalloc.start()
    snap0 = tracemalloc.take_snapshot()
    for _ in range(500):
        st.step()
    snap1 = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in snap1.compare_to(snap0, "filename")
                if "dmp.py" in str(s.traceback))
    assert grown < 256, grown


def test_stepper_reset_repeats_the_same_reference():
    t, x = reach()
    st = DMP(20).fit(t, x).stepper()
    a = np.array([st.step().copy() for _ in range(50)])
    st.reset()
    b = np.array([st.step().copy() for _ in range(50)])
    np.testing.assert_array_equal(a, b)


def test_fit_many_averages_demonstrations():
    runs = [reach(noise=1e-5, seed=s, lift=0.03 + 0.002 * s) for s in range(4)]
    dmp = DMP(50).fit_many(runs)
    r = dmp.rollout()
    mean_lift = np.mean([x[:, 2].max() for _, x in runs])
    assert abs(r.x[:, 2].max() - mean_lift) < 5e-4


def test_one_dimensional_absolute_dmp_for_stiffness():
    t = np.linspace(0, 2, 1000)
    k = 1.0 + 1.5 * np.exp(-((t - 1.0) / 0.25) ** 2)
    r = DMP(50).fit(t, k[:, None]).rollout()
    assert DMP(50)._policy(1) == "absolute"
    assert np.abs(r.x[:, 0] - k).max() < 3e-3  # 0.2 % of the bump


@pytest.mark.parametrize("bad, msg", [
    (lambda t, x: (t[:3], x[:3]), "at least 5"),
    (lambda t, x: (t, x[:-1]), "shape"),
    (lambda t, x: (t[::-1], x), "increasing"),
    (lambda t, x: (t, np.where(np.arange(len(t))[:, None] == 10, np.nan, x)), "NaN"),
])
def test_bad_demonstrations_are_refused(bad, msg):
    t, x = reach()
    with pytest.raises(ValueError, match=msg):
        DMP(10).fit(*bad(t, x))


def test_rollout_before_fit_and_bad_arguments():
    with pytest.raises(RuntimeError, match="not fitted"):
        DMP(10).rollout()
    t, x = reach()
    dmp = DMP(10).fit(t, x)
    with pytest.raises(ValueError, match="duration_s"):
        dmp.rollout(duration_s=-1.0)
    with pytest.raises(ValueError, match="shape"):
        dmp.rollout(goal=np.zeros(2))
    with pytest.raises(ValueError, match="scaling"):
        DMP(10, scaling="bogus")


def test_savitzky_golay_derivatives_of_a_cubic_are_exact():
    t = np.linspace(0, 1, 200)
    dt = t[1] - t[0]
    x = np.column_stack([t**3 - 2 * t, 0.5 * t**2])
    xs, xd, xdd = smooth_derivatives(x, dt, 15)
    np.testing.assert_allclose(xs, x, atol=1e-12)
    np.testing.assert_allclose(xd, np.column_stack([3 * t**2 - 2, t]), atol=1e-9)
    np.testing.assert_allclose(xdd, np.column_stack([6 * t, np.ones_like(t)]), atol=1e-6)


def test_task_frame_is_right_handed_and_vertical_tasks_work():
    fr = task_frame(np.zeros(3), np.array([0.1, 0.1, 0.0]))
    np.testing.assert_allclose(fr.R.T @ fr.R, np.eye(3), atol=1e-12)
    assert np.linalg.det(fr.R) == pytest.approx(1.0)
    assert fr.R[2, 2] == pytest.approx(1.0)  # z' is up
    fv = task_frame(np.zeros(3), np.array([0.0, 0.0, 0.1]))
    np.testing.assert_allclose(fv.R.T @ fv.R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(fv.to_world(fv.to_task([0.01, 0.02, 0.03])), [0.01, 0.02, 0.03])


def _path_error(dmp, t, x):
    return float(np.sum((dmp.rollout().x - x) ** 2))


def test_path_objective_minimises_the_rollout_error():
    """The default fit is the least-squares fit of the rollout to the path: moving
    any weight either way (on any axis) makes the reproduction worse."""
    t, x = reach(bow=0.02, noise=2e-5)
    x = x + 0.003 * np.sin(2 * np.pi * 9 * t / 2.0)[:, None] * np.sin(np.pi * t / 2.0)[:, None]
    dmp = DMP(30).fit(t, x)
    e0 = _path_error(dmp, t, x)
    w0 = dmp.weights.copy()
    scale = np.abs(w0).max()
    for i in range(0, 30, 3):
        for a in range(3):
            for sign in (1.0, -1.0):
                dmp.weights = w0.copy()
                dmp.weights[i, a] += sign * 1e-4 * scale
                assert _path_error(dmp, t, x) > e0, (i, a, sign)


def test_forcing_objective_is_eq20_against_the_eq21_target():
    t, x = reach(noise=2e-5)
    dmp = DMP(20, objective="forcing").fit(t, x)
    t_norm, Af, _, _ = dmp.forcing_targets(t, x)
    A = dmp.amplitude(x[0], x[-1])
    B = dmp.basis(dmp.phase(t_norm))
    G = B.T @ B
    G[np.diag_indices_from(G)] += dmp.ridge * np.trace(G) / G.shape[0]
    np.testing.assert_allclose(dmp.weights, np.linalg.solve(G, B.T @ (Af / A)), rtol=1e-6,
                               atol=1e-9 * np.abs(dmp.weights).max())
    # both objectives reproduce a smooth reach; the path objective more closely
    path = DMP(20).fit(t, x)
    assert _path_error(path, t, x) < _path_error(dmp, t, x)


def test_path_objective_fits_several_demonstrations_of_different_lengths():
    runs = [reach(n=800, duration=1.6, lift=0.03), reach(n=1200, duration=2.4, lift=0.03)]
    dmp = DMP(50).fit_many(runs)
    assert dmp.duration_s == pytest.approx(1.6)
    for t, x in runs:
        r = dmp.rollout(x[0], x[-1], duration_s=t[-1], dt_s=t[1] - t[0])
        assert np.sqrt(np.mean((r.x - x) ** 2)) < 2e-5


def test_bad_objective_is_refused():
    with pytest.raises(ValueError, match="objective"):
        DMP(10, objective="position")
