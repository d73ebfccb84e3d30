"""Paper-like figures of a generalised skill (matplotlib, drawn off-screen).

matplotlib is an optional dependency (the ``plots`` extra); importing this
module does not import it, :func:`plot_generalization` does, and raises a
clear error when it is missing.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from reflexd.drivers.types import Trial
from reflexd.skills.generalize import Generalized
from reflexd.skills.skill import Skill

__all__ = ["plot_generalization", "plot_pick_place", "plot_stiffness_cases", "read_run_extras",
           "PlotUnavailable"]


class PlotUnavailable(RuntimeError):
    """matplotlib is not installed."""


def _mpl():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise PlotUnavailable("plotting needs matplotlib: pip install 'reflexd[plots]'") from e
    return plt


def _box(ax, xyh: np.ndarray, size: float, **kw) -> None:
    from matplotlib.patches import Rectangle

    h = size / 2
    ax.add_patch(Rectangle(((xyh[0] - h) * 100, (xyh[1] - h) * 100), size * 100, size * 100, **kw))


def _board_panel(ax, plt, skill: Skill, g: Generalized, obstacle_xyh_m: np.ndarray | None,
                 demos: Sequence[Trial], variants: Sequence[tuple[str, Generalized]]) -> None:
    """(a) top view of the board: demonstrations, the ordinary and generalised paths, the obstacle."""
    bx, by = skill.board_size_m
    ax.set_xlim(-1, bx * 100 + 1)
    ax.set_ylim(-1, by * 100 + 1)
    ax.add_patch(plt.Rectangle((0, 0), bx * 100, by * 100, fill=False, lw=1.5, color="k"))
    for i, t in enumerate(demos):
        ax.plot(t.p_board_tool_m[:, 0] * 100, t.p_board_tool_m[:, 1] * 100, color="0.8", lw=0.6,
                label="demonstrations (synthetic)" if i == 0 and t.synthetic else
                ("demonstrations" if i == 0 else None))
    for i, (_name, v) in enumerate(variants):
        ax.plot(v.x[:, 0] * 100, v.x[:, 1] * 100, color="0.5", lw=1, ls="--",
                label="other strategies" if i == 0 else None)
    ax.plot(g.x_ordinary[:, 0] * 100, g.x_ordinary[:, 1] * 100, color="tab:blue", lw=2,
            label="ordinary (generalised)")
    ax.plot(g.x[:, 0] * 100, g.x[:, 1] * 100, color="tab:red", lw=2, label="generalised reaction")
    if obstacle_xyh_m is not None:
        _box(ax, obstacle_xyh_m, skill.obstacle_size_m, color="k", alpha=0.35,
             label=f"obstacle {obstacle_xyh_m[2] * 100:.0f} cm")
    ax.plot(*(g.start[:2] * 100), "go", label="start")
    ax.plot(*(g.goal[:2] * 100), "k*", ms=12, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    ax.set_title("(a) paths on the board")
    ax.legend(fontsize=7, loc="upper left")


def _side_panel(ax, plt, skill: Skill, g: Generalized, obstacle_xyh_m: np.ndarray | None,
                variants: Sequence[tuple[str, Generalized]]) -> None:
    """(b) height along the straight line from start to goal, with the obstacle's profile."""
    ex = (g.goal - g.start)[:2]
    ex = ex / np.linalg.norm(ex)
    along = lambda x: ((x[:, :2] - g.start[:2]) @ ex) * 100  # noqa: E731
    ax.plot(along(g.x_ordinary), g.x_ordinary[:, 2] * 100, color="tab:blue", lw=2, label="ordinary")
    for _name, v in variants:
        ax.plot(along(v.x), v.x[:, 2] * 100, color="0.5", lw=1, ls="--")
    ax.plot(along(g.x), g.x[:, 2] * 100, color="tab:red", lw=2, label="generalised")
    if obstacle_xyh_m is not None:
        p_o = float((obstacle_xyh_m[:2] - g.start[:2]) @ ex) * 100
        s = skill.obstacle_size_m * 100
        ax.add_patch(plt.Rectangle((p_o - s / 2, 0), s, obstacle_xyh_m[2] * 100, color="k", alpha=0.35))
    ax.set_xlabel("distance along the path (cm)")
    ax.set_ylabel("height z (cm)")
    ax.set_title(f"(b) side view — clearance {g.clearance_m * 1e3:.1f} mm")
    ax.set_aspect("equal")
    ax.legend(fontsize=7)


def _stiffness_panel(ax, g: Generalized, low_tall: Sequence[tuple[str, Generalized]]) -> None:
    """(c) the stiffness factor over time, ordinary, generalised and the ``low_tall`` variants."""
    ax.plot(g.t_s, g.stiffness_ordinary, color="tab:blue", label="ordinary")
    for name, v in low_tall:
        ax.plot(v.t_s, v.stiffness, ls="--", label=name)
    ax.plot(g.t_s, g.stiffness, color="tab:red", lw=2, label="generalised")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("stiffness factor X^sf")
    ax.set_title("(c) muscle stiffness")
    ax.legend(fontsize=7)


def _curve_panel(ax, skill: Skill) -> None:
    """(d) the reactive learning curve: path and forcing error against enhancement
    groups, one pair of lines per stage (the first learn, then each update: every
    stage re-walks the groups on all the demonstrations learned so far)."""
    stages = sorted({p.update for p in skill.curve})
    for n in stages:
        pts = [p for p in skill.curve if p.update == n]
        gr = [p.groups for p in pts]
        tag = "" if len(stages) == 1 else (" learn" if n == 0 else f" update {n}")
        ax.semilogy(gr, [p.path_rmse_m * 1e3 for p in pts], "o-", label=f"path RMSE (mm){tag}")
        ax.semilogy(gr, [p.forcing_rel_rmse for p in pts], "s--", label=f"forcing error (rel.){tag}")
    if stages:
        ax.set_xlabel("enhancement groups")
        ax.legend(fontsize=7)
    ax.set_title("(d) reactive learning curve")


def plot_generalization(path: str | Path, skill: Skill, g: Generalized,
                        obstacle_xyh_m: np.ndarray | None,
                        demos: Sequence[Trial] = (),
                        variants: Sequence[tuple[str, Generalized]] = (),
                        low_tall: Sequence[tuple[str, Generalized]] = ()) -> Path:
    """Draw the figure: (a) top view of the board with demonstrations, the
    ordinary and generalised paths and the obstacle; (b) height along the path;
    (c) stiffness; (d) the learning curve. Axes in cm as in the paper.

    ``variants`` are other strategies to draw in grey (Fig. 9c); ``low_tall``
    the same task with the low and tall obstacle for the stiffness panel (Fig. 9d).
    """
    plt = _mpl()
    fig, axs = plt.subplots(2, 2, figsize=(12, 8.5))
    _board_panel(axs[0, 0], plt, skill, g, obstacle_xyh_m, demos, variants)
    _side_panel(axs[0, 1], plt, skill, g, obstacle_xyh_m, variants)
    _stiffness_panel(axs[1, 0], g, low_tall)
    _curve_panel(axs[1, 1], skill)
    fig.suptitle("reflexd — generalised skill" + (" (synthetic demonstrations)"
                                                 if skill.provenance.get("synthetic") else ""))
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def stiffness_cases(skill: Skill, trials: Sequence[Trial], n: int = 200
                    ) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
    """The measured stiffness profile of each demonstrated condition (the data
    of :func:`plot_stiffness_cases`): per condition key, on ``n`` points of
    normalised time t / T in [0, 1], the mean, the smallest and the largest
    stiffness factor over its trials, and the trial count.

    Each trial's profile is what the learner fitted: the EMG through the skill's
    own calibration and stiffness map (``skill.emg``), cut to the movement.
    Calibration recordings are left out. Raises ValueError naming a skill without
    an EMG calibration."""
    from reflexd.daemon.recording.learn import trial_to_demo
    from reflexd.skills.emg_calibration import EmgCalibration, StiffnessMap

    emg = skill.emg or {}
    if "calibration" not in emg or "map" not in emg:
        raise ValueError("the skill's emg section lacks its calibration or map: "
                         "the stiffness profiles cannot be rebuilt")
    cal = EmgCalibration.from_dict(emg["calibration"])
    smap = StiffnessMap.from_dict(emg["map"])
    u = np.linspace(0.0, 1.0, n)
    per: dict[str, list[np.ndarray]] = {}
    for t in trials:
        if t.label.kind not in ("ordinary", "reactive"):
            continue
        d = trial_to_demo(t, cal, smap, skill.strategy_map)
        per.setdefault(d.condition, []).append(np.interp(u, d.t_s / d.t_s[-1], d.stiffness))
    return {k: (np.mean(v, axis=0), np.min(v, axis=0), np.max(v, axis=0), len(v))
            for k, v in per.items()}


def plot_stiffness_cases(path: str | Path, skill: Skill, trials: Sequence[Trial]) -> Path:
    """The paper's Fig. 7 analogue: the stiffness profile of each Table I case.

    Four panels, one per obstacle distance and height (the paper divides them so
    because the stiffness follows the obstacle's height and place far more than
    the direction of the pass); in each, the three directions' mean profiles
    with their trials' range shaded, and the ordinary demonstrations' mean in
    grey for reference. Time is normalised to each movement's duration."""
    cases = stiffness_cases(skill, trials)
    plt = _mpl()
    fig, axs = plt.subplots(2, 2, figsize=(11, 7.5), sharex=True, sharey=True)
    u = None
    for i, dist in enumerate(("short", "long")):
        for j, height in enumerate(("low", "tall")):
            ax = axs[i, j]
            if "ordinary" in cases:
                mean = cases["ordinary"][0]
                u = np.linspace(0.0, 1.0, mean.shape[0])
                ax.plot(u, mean, color="0.5", lw=1.5, label="ordinary")
            for direction, color in (("left", "tab:blue"), ("forward", "tab:green"),
                                     ("right", "tab:red")):
                key = f"{dist}/{height}/{direction}"
                if key not in cases:
                    continue
                mean, lo, hi, count = cases[key]
                u = np.linspace(0.0, 1.0, mean.shape[0])
                ax.fill_between(u, lo, hi, color=color, alpha=0.15, lw=0)
                ax.plot(u, mean, color=color, lw=1.8, label=f"{direction} ({count} trials)")
            ax.set_title(f"({'abcd'[2 * i + j]}) {dist} distance, {height} obstacle")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper left")
            if i == 1:
                ax.set_xlabel("t / T (movement duration)")
            if j == 0:
                ax.set_ylabel("stiffness factor X^sf")
    fig.suptitle("reflexd — stiffness of each Table I case (from the demonstrations' EMG)"
                 + (" (synthetic demonstrations)" if skill.provenance.get("synthetic") else ""))
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def read_run_log(path: str | Path) -> dict[str, np.ndarray]:
    """Arrays of a daemon run log for plotting: t_s, p, p_ref (n, 3), tau (n, 3),
    stiffness (n,), source (n,), tick_cost_us (n,), lateness_us (n,)."""
    import json

    from mcap.reader import make_reader

    src_code = {"emg": 0, "skill": 1, "safe": 2}
    # topic -> its time column, then (column, value from the message) pairs
    wanted: dict[str, tuple[str, tuple[tuple[str, Callable[[dict], Any]], ...]]] = {
        "/arm/state": ("t_arm", (("p", lambda d: d["p_board_tool_m"]),)),
        "/reference": ("t_ref", (("p_ref", lambda d: d["p_board_m"]),)),
        "/arm/command": ("t_cmd", (("tau", lambda d: d["tau_nm"]),)),
        "/emg/stiffness": ("t_k", (("k", lambda d: d["stiffness"]),
                                   ("src", lambda d: src_code.get(d["source"], -1)))),
        "/loop/timing": ("t_tm", (("cost", lambda d: d["tick_cost_ns"] / 1e3),
                                  ("late", lambda d: d["lateness_ns"] / 1e3))),
    }
    cols: dict[str, list] = {name: [] for t_col, fields in wanted.values()
                             for name in (t_col, *(f for f, _ in fields))}
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=list(wanted)):
            d = json.loads(m.data)
            t_col, fields = wanted[ch.topic]
            cols[t_col].append(m.log_time * 1e-9)
            for name, value in fields:
                cols[name].append(value(d))
    return {k: np.asarray(v, dtype=float) for k, v in cols.items()}


def plot_run(path: str | Path, log: dict[str, np.ndarray], title: str = "") -> Path:
    """The run on the simulated arm (the paper's Fig. 11 analogue): tracking,
    joint torques, stiffness, loop timing."""
    plt = _mpl()
    fig, axs = plt.subplots(2, 2, figsize=(12, 8))
    n = min(len(log["p"]), len(log["p_ref"]))
    err_mm = np.linalg.norm(log["p"][:n] - log["p_ref"][:n], axis=1) * 1e3
    ax = axs[0, 0]
    ax.plot(log["p_ref"][:n, 0] * 100, log["p_ref"][:n, 1] * 100, "k--", lw=1, label="reference")
    ax.plot(log["p"][:n, 0] * 100, log["p"][:n, 1] * 100, color="tab:red", lw=1.5, label="arm")
    ax.set_aspect("equal")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    ax2 = ax.inset_axes([0.58, 0.08, 0.38, 0.3])
    ax2.plot(log["t_arm"][:n], err_mm, lw=0.8)
    ax2.set_title("tracking error (mm)", fontsize=7)
    ax2.tick_params(labelsize=6)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title("(a) planned and real path")
    ax = axs[0, 1]
    for j in range(3):
        ax.plot(log["t_cmd"], log["tau"][:, j] * 1e3, lw=0.8, label=f"joint {j + 1}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("torque (mN m)")
    ax.set_title("(b) joint torques")
    ax.legend(fontsize=7)
    ax = axs[1, 0]
    ax.plot(log["t_k"], log["k"], color="tab:purple")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("stiffness factor X^sf")
    ax.set_title("(c) stiffness used by the controller")
    ax = axs[1, 1]
    ax.hist(log["cost"], bins=60, color="tab:gray")
    ax.set_xlabel("tick cost (us)")
    ax.set_ylabel("ticks")
    ax.set_title(f"(d) loop: median {np.median(log['cost']):.0f} us, "
                 f"p99 {np.percentile(log['cost'], 99):.0f} us")
    fig.suptitle(title or "reflexd — run on the simulated arm")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def read_run_extras(path: str | Path) -> dict[str, Any]:
    """What a pick-and-place figure adds to :func:`read_run_log`: the ``/events``
    (t_s, level, reason, detail) in order, the gripper's phase over time
    (``/gripper/state``: t_s, phase) and the simulated object's centre
    (``/sim/object``: t_s, p (n, 3), held). Topics a log lacks give empty lists."""
    import json

    from mcap.reader import make_reader

    out: dict[str, Any] = {"events": [], "phase_t": [], "phase": [], "object_t": [], "object_p": [],
                           "object_held": []}
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=["/events", "/gripper/state", "/sim/object"]):
            d = json.loads(m.data)
            t = m.log_time * 1e-9
            if ch.topic == "/events":
                out["events"].append((t, d.get("level", ""), d.get("reason", ""), d.get("detail", {})))
            elif ch.topic == "/gripper/state":
                out["phase_t"].append(t)
                out["phase"].append(d.get("phase", ""))
            else:
                out["object_t"].append(t)
                out["object_p"].append(d["p_board_m"])
                out["object_held"].append(bool(d.get("held", False)))
    out["object_p"] = np.asarray(out["object_p"], dtype=float).reshape(-1, 3)
    return out


def _event_obstacles(events: Sequence[tuple]) -> list[tuple[float, np.ndarray, float | None]]:
    """(time announced, (x, y, height) m, time swapped in or None) of each obstacle
    announced during the run, from its ``obstacle announced`` and ``obstacle
    reaction`` events."""
    import json

    found: list[list] = []
    for t, _, reason, detail in events:
        if reason == "obstacle announced" and "obstacle_m" in detail:
            found.append([t, np.asarray(json.loads(detail["obstacle_m"]), dtype=float), None])
        elif reason == "obstacle reaction" and found:
            found[-1][2] = t
    return [(a, o, b) for a, o, b in found]


_PHASE_COLORS = {"grasp": "tab:orange", "carry": "tab:blue", "release": "tab:green"}


def plot_pick_place(path: str | Path, log: dict[str, np.ndarray], extras: dict[str, Any], *,
                    start_m: np.ndarray, goal_m: np.ndarray, obstacle_size_m: float,
                    board_size_m: tuple[float, float] | None = None, title: str = "") -> Path:
    """The paper's Fig. 11 analogue for a pick and place: (a)-(c) the three joint
    torques over time with the task's phases shaded (grasp, carry, release) and
    where an obstacle was announced (dashed) and its reaction swapped in
    (dotted); (d) the board from above: the planned and the real tool path, the
    object's path, start, goal, the obstacle's box and the point of the path
    where the obstacle appeared. ``log`` is :func:`read_run_log`'s, ``extras``
    :func:`read_run_extras`'s."""
    plt = _mpl()
    fig, axs = plt.subplots(2, 2, figsize=(12, 8.5))
    obstacles = _event_obstacles(extras["events"])
    spans: list[tuple[str, float, float]] = []
    pt, ph = extras["phase_t"], extras["phase"]
    i = 0
    while i < len(ph):
        j = i
        while j + 1 < len(ph) and ph[j + 1] == ph[i]:
            j += 1
        if ph[i] in _PHASE_COLORS:
            spans.append((ph[i], pt[i], pt[j]))
        i = j + 1
    for j, ax in enumerate((axs[0, 0], axs[0, 1], axs[1, 0])):
        ax.plot(log["t_cmd"], log["tau"][:, j] * 1e3, color="k", lw=0.8)
        for name, a, b in spans:
            ax.axvspan(a, b, color=_PHASE_COLORS[name], alpha=0.12, lw=0, label=name)
        for k, (ta, _, ts) in enumerate(obstacles):
            ax.axvline(ta, color="tab:red", ls="--", lw=1, label="obstacle announced" if k == 0 else None)
            if ts is not None:
                ax.axvline(ts, color="tab:red", ls=":", lw=1, label="reaction swapped in" if k == 0 else None)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"joint {j + 1} torque (mN m)")
        ax.set_title(f"({'abc'[j]}) joint {j + 1}")
        ax.grid(alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        uniq = dict(zip(labels, handles, strict=True))
        ax.legend(uniq.values(), uniq.keys(), fontsize=7, loc="upper right")
    ax = axs[1, 1]
    n = min(len(log["p"]), len(log["p_ref"]))
    ax.plot(log["p_ref"][:n, 0] * 100, log["p_ref"][:n, 1] * 100, "k--", lw=1, label="planned")
    ax.plot(log["p"][:n, 0] * 100, log["p"][:n, 1] * 100, color="tab:red", lw=1.4, label="real")
    op = extras["object_p"]
    if len(op):
        ax.plot(op[:, 0] * 100, op[:, 1] * 100, color="tab:green", lw=1, alpha=0.8, label="object")
    for k, (ta, o, _) in enumerate(obstacles):
        _box(ax, o, obstacle_size_m, color="0.6", alpha=0.6, label="obstacle" if k == 0 else None)
        if len(log["t_arm"]):
            at = int(np.clip(np.searchsorted(log["t_arm"], ta), 0, len(log["p"]) - 1))
            ax.plot(log["p"][at, 0] * 100, log["p"][at, 1] * 100, "x", color="tab:red", ms=9,
                    mew=2, label="where it appeared" if k == 0 else None)
    ax.plot(start_m[0] * 100, start_m[1] * 100, "o", color="tab:orange", label="start (pick)")
    ax.plot(goal_m[0] * 100, goal_m[1] * 100, "s", color="tab:blue", label="goal (place)")
    if board_size_m is not None:
        ax.set_xlim(0.0, board_size_m[0] * 100)
        ax.set_ylim(0.0, board_size_m[1] * 100)
    ax.set_aspect("equal")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    ax.set_title("(d) planned and real path")
    ax.legend(fontsize=7, loc="best")
    fig.suptitle(title or "reflexd — pick and place on the simulated arm")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
