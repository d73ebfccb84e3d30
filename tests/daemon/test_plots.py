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
