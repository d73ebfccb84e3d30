"""The figure's learning-curve panel draws each stage of a skill's curve (the
first learn, then every update) as its own pair of lines."""

from __future__ import annotations

import dataclasses

from reflexd.daemon.cli.plots import _curve_panel


def _lines(skill):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    try:
        _curve_panel(ax, skill)
        return [(line.get_label(), list(line.get_xdata())) for line in ax.get_lines()]
    finally:
        plt.close(fig)


def test_a_learned_skill_has_one_curve(learned_skill):
    lines = _lines(learned_skill)
    assert [label for label, _ in lines] == ["path RMSE (mm)", "forcing error (rel.)"]
    assert lines[0][1] == [p.groups for p in learned_skill.curve]


def test_an_updated_skill_draws_each_stage_apart(learned_skill):
    later = [dataclasses.replace(p, update=1) for p in learned_skill.curve]
    skill = dataclasses.replace(learned_skill, curve=list(learned_skill.curve) + later)
    lines = _lines(skill)
    assert [label for label, _ in lines] == [
        "path RMSE (mm) learn", "forcing error (rel.) learn",
        "path RMSE (mm) update 1", "forcing error (rel.) update 1"]
    # each stage restarts at 0 groups: one line per stage, not a zigzag through both
    assert lines[2][1] == [p.groups for p in later]


# -- the Table I stiffness figure (Fig. 7 analogue) --------------------------------------


def test_stiffness_cases_are_the_demonstrations_profiles(learned_skill, synthetic_trials):
    import numpy as np

    from reflexd.daemon.cli.plots import stiffness_cases

    cases = stiffness_cases(learned_skill, synthetic_trials, n=101)
    keys = {t.label.key for t in synthetic_trials}
    assert set(cases) == keys and len(keys) == 13
    for key, (mean, lo, hi, count) in cases.items():
        assert count == sum(t.label.key == key for t in synthetic_trials)
        assert mean.shape == (101,) and np.all(lo <= mean + 1e-12) and np.all(mean <= hi + 1e-12)
    # the simulated demonstrator stiffens more for a tall obstacle than for a low
    # one, and more in any reaction than in the ordinary motion: the figure shows it
    for dist in ("short", "long"):
        for direction in ("left", "forward", "right"):
            low = cases[f"{dist}/low/{direction}"][0].max()
            tall = cases[f"{dist}/tall/{direction}"][0].max()
            assert tall > low + 0.3 > cases["ordinary"][0].max() + 0.3


def test_the_stiffness_figure_has_a_panel_per_distance_and_height(tmp_path, learned_skill,
                                                                  synthetic_trials, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from reflexd.daemon.cli import plots

    seen = []
    real_close = plt.close

    def keep(fig):
        seen.append([(ax.get_title(), [line.get_label() for line in ax.get_lines()]) for ax in fig.axes])
        real_close(fig)

    monkeypatch.setattr(plt, "close", keep)
    out = plots.plot_stiffness_cases(tmp_path / "s.png", learned_skill, synthetic_trials)
    assert out.stat().st_size > 10_000
    (panels,) = seen
    assert [title for title, _ in panels] == [
        "(a) short distance, low obstacle", "(b) short distance, tall obstacle",
        "(c) long distance, low obstacle", "(d) long distance, tall obstacle"]
    assert all(labels == ["ordinary", "left (3 trials)", "forward (3 trials)", "right (3 trials)"]
               for _, labels in panels)


def test_a_skill_without_its_emg_calibration_cannot_draw_the_cases(learned_skill, synthetic_trials):
    import dataclasses

    import pytest

    from reflexd.daemon.cli.plots import stiffness_cases

    bare = dataclasses.replace(learned_skill, emg={})
    with pytest.raises(ValueError, match="lacks its calibration or map"):
        stiffness_cases(bare, synthetic_trials)


# -- the pick and place figure (Fig. 11 analogue) ---------------------------------------


def test_the_pick_place_figure_marks_the_phases_and_where_the_obstacle_appeared(tmp_path, monkeypatch):
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from reflexd.daemon.cli import plots

    t = np.arange(0.0, 2.0, 0.001)
    p = np.column_stack([0.04 + 0.07 * t, 0.06 - 0.01 * t, np.full_like(t, 0.005)])
    log = {"t_cmd": t, "tau": np.column_stack([0.01 * np.sin(t), 0.1 + 0 * t, 0.05 + 0 * t]),
           "t_arm": t, "p": p, "p_ref": p + 1e-4}
    phases = ["grasp"] * 200 + ["carry"] * 1500 + ["release"] * 300
    extras = {"events": [(0.6, "info", "obstacle announced", {"obstacle_m": json.dumps([0.13, 0.046, 0.04])}),
                         (0.7, "info", "obstacle reaction", {"k_swap": "500"})],
              "phase_t": list(t), "phase": phases, "object_p": p.copy(), "object_held": [True] * len(t)}
    seen = {}
    real_close = plt.close

    def keep(fig):
        axes = fig.axes
        seen["titles"] = [ax.get_title() for ax in axes]
        seen["vlines"] = sorted({float(line.get_xdata()[0]) for line in axes[0].get_lines()
                                 if line.get_linestyle() in ("--", ":")})
        seen["spans"] = [patch for patch in axes[0].patches]
        top = axes[3]
        seen["boxes"] = [(patch.get_x(), patch.get_y(), patch.get_width()) for patch in top.patches]
        seen["marker"] = [tuple(line.get_xydata()[0]) for line in top.get_lines()
                          if line.get_label() == "where it appeared"]
        real_close(fig)

    monkeypatch.setattr(plt, "close", keep)
    out = plots.plot_pick_place(tmp_path / "pp.png", log, extras, start_m=p[0], goal_m=p[-1],
                                obstacle_size_m=0.02, board_size_m=(0.21, 0.13))
    assert out.stat().st_size > 10_000
    assert seen["titles"] == ["(a) joint 1", "(b) joint 2", "(c) joint 3", "(d) planned and real path"]
    assert seen["vlines"] == [0.6, 0.7]  # announced, swapped in
    assert len(seen["spans"]) == 3  # grasp, carry, release
    (box,) = seen["boxes"]
    assert np.allclose(box, (12.0, 3.6, 2.0))  # the 2 cm box centred at (13, 4.6) cm
    (marker,) = seen["marker"]
    assert np.allclose(marker, p[600, :2] * 100)  # the tool's position when it was announced


def test_the_run_figure_draws_the_paths_while_running_and_shades_the_stop():
    import numpy as np

    from reflexd.daemon.cli import plots

    n = 100
    t = np.arange(n) * 1e-3
    p = np.zeros((n, 3))
    p[:, 0] = np.linspace(0.04, 0.18, n)
    p_real = p.copy()
    p_real[80:, 2] -= np.linspace(0.0, 0.04, 20)  # the arm sags in the stop ramp
    running = np.r_[np.ones(80), np.zeros(20)]
    log = {"t_arm": t, "p": p_real, "t_ref": t, "p_ref": p, "t_cmd": t, "tau": np.zeros((n, 3)),
           "running": running, "t_k": t, "k": np.ones(n), "src": np.ones(n), "t_tm": t,
           "cost": np.full(n, 50.0), "late": np.zeros(n), "obstacles_m": np.array([[0.10, 0.02, 0.04]]),
           "obstacle_size_m": np.array([0.02])}
    assert plots._task_ticks(log) == (80, t[80])
    fig = plots.run_figure(log)
    err = fig.axes[1].lines[0].get_ydata()
    assert len(err) == 80 and float(np.max(err)) < 1e-9  # the sag is not drawn as tracking error
    torques = fig.axes[2]
    assert any(getattr(p, "get_label", lambda: "")() == "stop ramp" for p in torques.patches)
    assert fig.axes[4].get_xlabel().startswith("lateral offset")
    plots._mpl().close(fig)
    # a log that never left RUNNING draws everything
    log["running"] = np.ones(n)
    assert plots._task_ticks(log) == (n, None)
