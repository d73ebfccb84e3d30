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

__all__ = ["generalization_figure", "plot_generalization", "plot_pick_place", "plot_recording", "plot_run",
           "plot_stiffness_cases", "read_run_extras", "read_run_log", "run_figure", "PlotUnavailable"]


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


def _legend_below(ax, ncol: int = 3) -> None:
    """The legend under the axes, so that it covers no path, start or goal."""
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=ncol, frameon=False)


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
    _legend_below(ax)


def _side_panel(ax, plt, skill: Skill, g: Generalized, obstacle_xyh_m: np.ndarray | None,
                variants: Sequence[tuple[str, Generalized]]) -> None:
    """(b) the view along the path, start to goal: the lateral offset from the
    start-goal line against the height, with the obstacle's cross-section. A view
    from the side (height along the path) would hide the lateral clearance, which
    is how most reactions pass; here both show. The stretch of each path beside the
    obstacle (its along-path extent) is drawn bold, the rest faint."""
    ex = (g.goal - g.start)[:2]
    ex = ex / np.linalg.norm(ex)
    ey = np.array([-ex[1], ex[0]])  # to the left of the direction of motion
    s = skill.obstacle_size_m
    if obstacle_xyh_m is not None:
        p_o = float((obstacle_xyh_m[:2] - g.start[:2]) @ ex)
        y_o = float((obstacle_xyh_m[:2] - g.start[:2]) @ ey)
        half = s / 2 * (abs(ex[0]) + abs(ex[1]))  # the box's half extent along the path (axis-aligned box)
        lat = s / 2 * (abs(ey[0]) + abs(ey[1]))
        ax.add_patch(plt.Rectangle(((y_o - lat) * 100, 0), 2 * lat * 100, obstacle_xyh_m[2] * 100,
                                   color="k", alpha=0.35, label=f"obstacle {obstacle_xyh_m[2] * 100:.0f} cm"))
    for x, color, lw, label in [(g.x_ordinary, "tab:blue", 2, "ordinary"),
                                *[(v.x, "0.5", 1, None) for _, v in variants],
                                (g.x, "tab:red", 2, "generalised")]:
        d = x[:, :2] - g.start[:2]
        y_cm, z_cm = d @ ey * 100, x[:, 2] * 100
        ax.plot(y_cm, z_cm, color=color, lw=0.6, alpha=0.4)
        if obstacle_xyh_m is not None:
            beside = np.abs(d @ ex - p_o) <= half
            y_cm, z_cm = np.where(beside, y_cm, np.nan), np.where(beside, z_cm, np.nan)
        ax.plot(y_cm, z_cm, color=color, lw=lw, ls="-" if label else "--", marker="o" if label else None,
                ms=3, label=label)
    ax.set_xlabel("lateral offset from the start-goal line (cm, + = left)")
    ax.set_ylabel("height z (cm)")
    ax.set_title(f"(b) view along the path — clearance {g.clearance_m * 1e3:.1f} mm")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7, loc="upper right")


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
    ax.set_xlabel("enhancement groups")
    ax.set_ylabel("error: path RMSE (mm), forcing (relative)")
    if stages:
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
    fig = generalization_figure(skill, g, obstacle_xyh_m, demos, variants, low_tall)
    path = Path(path)
    fig.savefig(path, dpi=110)
    _mpl().close(fig)
    return path


def generalization_figure(skill: Skill, g: Generalized, obstacle_xyh_m: np.ndarray | None,
                          demos: Sequence[Trial] = (), variants: Sequence[tuple[str, Generalized]] = (),
                          low_tall: Sequence[tuple[str, Generalized]] = ()) -> Any:
    """:func:`plot_generalization`'s figure, not yet saved (the caller closes it)."""
    plt = _mpl()
    fig, axs = plt.subplots(2, 2, figsize=(12, 8.5))
    _board_panel(axs[0, 0], plt, skill, g, obstacle_xyh_m, demos, variants)
    _side_panel(axs[0, 1], plt, skill, g, obstacle_xyh_m, variants)
    _stiffness_panel(axs[1, 0], g, low_tall)
    _curve_panel(axs[1, 1], skill)
    fig.suptitle("reflexd — generalised skill" + (" (synthetic demonstrations)"
                                                 if skill.provenance.get("synthetic") else ""))
    fig.tight_layout()
    return fig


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


def _run_task(reader: Any) -> dict[str, np.ndarray]:
    """The obstacles a run log knows (its configured ``[task]`` one, the simulated
    world's, those of the tasks served and those announced during the run, each once)
    as ``obstacles_m`` (k, 3), with ``obstacle_size_m`` and ``board_size_m`` from the
    skill it attaches (2 cm and the paper's board when it attaches none)."""
    import json
    import tomllib

    found: list[tuple[float, float, float]] = []

    def add(v: Any) -> None:
        if isinstance(v, list | tuple) and len(v) == 3:
            t = tuple(round(float(x), 9) for x in v)
            if t not in found:
                found.append(t)

    size, board = 0.02, (0.21, 0.13)
    for m in reader.iter_metadata():
        if m.name == "reflexd" and "config" in m.metadata:
            cfg = tomllib.loads(m.metadata["config"])
            if m.metadata.get("serve") != "true":
                add(cfg.get("task", {}).get("obstacle_m"))
            for o in cfg.get("sim", {}).get("obstacles_m", []):
                add(o)
    for a in reader.iter_attachments():
        if a.name.endswith(".json"):
            try:
                d = json.loads(a.data)
                size, board = float(d["obstacle_size_m"]), tuple(d["board_size_m"])
            except (ValueError, KeyError, TypeError):
                pass
            break
    for _, _, m in reader.iter_messages(topics=["/events"]):
        detail = json.loads(m.data).get("detail", {})
        if detail.get("obstacle_m", "none") != "none":
            try:
                add(json.loads(detail["obstacle_m"]))
            except ValueError:
                pass
    return {"obstacles_m": np.asarray(found, dtype=float).reshape(-1, 3),
            "obstacle_size_m": np.array([size]), "board_size_m": np.asarray(board, dtype=float)}


def read_run_log(path: str | Path) -> dict[str, np.ndarray]:
    """Arrays of a daemon run log for plotting: the columns below (``t_arm``, ``p``
    (n, 3); ``t_ref``, ``p_ref`` (n, 3); ``t_cmd``, ``tau`` (n, 3), ``running`` (1 while
    the supervisor was RUNNING, 0 in its stop ramp and after); ``t_k``, ``k``,
    ``src`` (the stiffness and its source); ``t_tm``, ``cost``, ``late`` (tick cost
    and lateness, us)) and :func:`_run_task`'s ``obstacles_m``, ``obstacle_size_m``,
    ``board_size_m``."""
    import json

    from mcap.reader import make_reader

    src_code = {"emg": 0, "skill": 1, "safe": 2}
    # topic -> its time column, then (column, value from the message) pairs
    wanted: dict[str, tuple[str, tuple[tuple[str, Callable[[dict], Any]], ...]]] = {
        "/arm/state": ("t_arm", (("p", lambda d: d["p_board_tool_m"]),)),
        "/reference": ("t_ref", (("p_ref", lambda d: d["p_board_m"]),)),
        "/arm/command": ("t_cmd", (("tau", lambda d: d["tau_nm"]),
                                   ("running", lambda d: d.get("supervisor_state") == "RUNNING"))),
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
        f.seek(0)
        task = _run_task(make_reader(f))
    return {k: np.asarray(v, dtype=float) for k, v in cols.items()} | task


def _run_path_panel(ax, plt, log: dict[str, np.ndarray], n: int) -> None:
    """(a) the planned and the real tool path on the board, the obstacles, start and goal."""
    size = float(log.get("obstacle_size_m", [0.02])[0])
    if "board_size_m" in log:
        bx, by = log["board_size_m"]
        ax.add_patch(plt.Rectangle((0, 0), bx * 100, by * 100, fill=False, lw=1.2, color="k"))
    for i, o in enumerate(log.get("obstacles_m", np.zeros((0, 3)))):
        _box(ax, o, size, color="k", alpha=0.35, label=f"obstacle {o[2] * 100:.0f} cm" if i == 0 else None)
    ax.plot(log["p_ref"][:n, 0] * 100, log["p_ref"][:n, 1] * 100, "k--", lw=1, label="planned")
    ax.plot(log["p"][:n, 0] * 100, log["p"][:n, 1] * 100, color="tab:red", lw=1.5, label="real")
    if n:
        ax.plot(*(log["p_ref"][0, :2] * 100), "go", label="start")
        ax.plot(*(log["p_ref"][n - 1, :2] * 100), "k*", ms=11, label="goal")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    ax.set_title("(a) planned and real path")
    _legend_below(ax)


def _tick_cost_panel(ax, cost_us: np.ndarray) -> None:
    """(f) the tick cost histogram, log-spaced bins on log axes: the bulk and the rare
    slow ticks (hundreds of times the median) both show."""
    cost = cost_us[np.isfinite(cost_us) & (cost_us > 0)]
    if cost.size:
        ax.hist(cost, bins=np.geomspace(cost.min(), cost.max() * 1.0001, 60), color="tab:gray")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"(f) loop: median {np.median(cost):.0f} us, p99 {np.percentile(cost, 99):.0f} us")
    else:
        ax.set_title("(f) loop: no timing logged")
    ax.set_xlabel("tick cost (us)")
    ax.set_ylabel("ticks")


def plot_run(path: str | Path, log: dict[str, np.ndarray], title: str = "") -> Path:
    """The run figure (the paper's Fig. 11 analogue) from :func:`read_run_log`'s arrays:
    (a) the planned and real tool path on the board with the obstacles, start and
    goal; (b) the tracking error over time (its own panel: an inset would cover the
    path's end); (c) the joint torques; (d) the stiffness the controller used; (e) the
    view along the path (lateral offset against height) with the obstacles'
    cross-sections; (f) the tick cost
    histogram on log scales."""
    fig = run_figure(log, title)
    path = Path(path)
    fig.savefig(path, dpi=110)
    _mpl().close(fig)
    return path


def _task_ticks(log: dict[str, np.ndarray]) -> tuple[int, float | None]:
    """How many leading ticks of the paths to draw, and when the task's motion ended
    (s, or None): the path panels stop where the supervisor left RUNNING (its stop
    ramp lets the arm go, and what it does then is not tracking); the time panels
    shade what follows."""
    n = min(len(log["p"]), len(log["p_ref"]))
    running = log.get("running")
    if running is None or not len(running) or not running.any():
        return n, None
    last = int(np.flatnonzero(running > 0.5)[-1])
    if last + 1 >= len(running):
        return n, None
    return min(n, last + 1), float(log["t_cmd"][last + 1])


def _shade_stop(ax, t_end: float | None) -> None:
    """Shade a time panel from the end of the task's motion on (the stop ramp and after)."""
    if t_end is not None:
        ax.axvspan(t_end, ax.get_xlim()[1], color="0.85", zorder=0, label="stop ramp")


def run_figure(log: dict[str, np.ndarray], title: str = "") -> Any:
    """:func:`plot_run`'s figure, not yet saved (the caller closes it). The path panels
    end where the task's motion ended (:func:`_task_ticks`); the time panels shade the
    stop after it."""
    plt = _mpl()
    fig, axs = plt.subplots(3, 2, figsize=(12, 12))
    n, t_end = _task_ticks(log)
    _run_path_panel(axs[0, 0], plt, log, n)
    ax = axs[0, 1]
    ax.plot(log["t_arm"][:n], np.linalg.norm(log["p"][:n] - log["p_ref"][:n], axis=1) * 1e3, lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("tracking error |p - p_ref| (mm)")
    ax.set_title("(b) tracking error (while RUNNING)")
    ax = axs[1, 0]
    for j in range(3):
        ax.plot(log["t_cmd"], log["tau"][:, j] * 1e3, lw=0.8, label=f"joint {j + 1}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("torque (mN m)")
    ax.set_title("(c) joint torques")
    _shade_stop(ax, t_end)
    ax.legend(fontsize=7)
    ax = axs[1, 1]
    ax.plot(log["t_k"], log["k"], color="tab:purple")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("stiffness factor X^sf")
    ax.set_title("(d) stiffness used by the controller")
    _shade_stop(ax, t_end)
    _run_height_panel(axs[2, 0], plt, log, n)
    _tick_cost_panel(axs[2, 1], log["cost"])
    fig.suptitle(title or "reflexd — run on the simulated arm")
    fig.tight_layout()
    return fig


def _run_height_panel(ax, plt, log: dict[str, np.ndarray], n: int) -> None:
    """(e) the view along the path, start to goal: the planned and real path's lateral
    offset from the start-goal line against the height, with each obstacle's
    cross-section; the stretch of the path beside an obstacle (within its extent along
    the line) is drawn bold, the rest faint. A side view (height along the line) would
    draw the path through a box it passes beside."""
    ax.set_xlabel("lateral offset from the start-goal line (cm, + = left)")
    ax.set_ylabel("height z (cm)")
    ax.set_title("(e) view along the path")
    if n < 2:
        return
    start = log["p_ref"][0]
    ex = _along(start, log["p_ref"][n - 1])
    ey = np.array([-ex[1], ex[0]])
    size = float(log.get("obstacle_size_m", [0.02])[0])
    beside = np.zeros(n, dtype=bool)
    along = (log["p_ref"][:n, :2] - start[:2]) @ ex
    for i, o in enumerate(log.get("obstacles_m", np.zeros((0, 3)))):
        d = np.asarray(o[:2], float) - start[:2]
        half = size / 2 * (abs(ex[0]) + abs(ex[1]))
        lat = size / 2 * (abs(ey[0]) + abs(ey[1]))
        ax.add_patch(plt.Rectangle((float(d @ ey - lat) * 100, 0), 2 * lat * 100, float(o[2]) * 100,
                                   color="k", alpha=0.35,
                                   label=f"obstacle {o[2] * 100:.0f} cm" if i == 0 else None))
        beside |= np.abs(along - float(d @ ex)) <= half
    paths = ((log["p_ref"][:n], "k", "--", "planned"), (log["p"][:n], "tab:red", "-", "real"))
    for x, color, ls, label in paths:
        y_cm, z_cm = (x[:, :2] - start[:2]) @ ey * 100, x[:, 2] * 100
        ax.plot(y_cm, z_cm, color=color, ls=ls, lw=0.6, alpha=0.4)
        if beside.any():
            y_cm, z_cm = np.where(beside, y_cm, np.nan), np.where(beside, z_cm, np.nan)
        ax.plot(y_cm, z_cm, color=color, ls=ls, lw=1.5, label=label)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7)


def _along(start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The unit vector from ``start`` to ``goal`` on the board (x, y)."""
    ex = (np.asarray(goal, float) - np.asarray(start, float))[:2]
    return ex / (np.linalg.norm(ex) or 1.0)


def _obstacle_profiles(ax, plt, start: np.ndarray, ex: np.ndarray, obstacles: np.ndarray,
                       size: float) -> None:
    """The obstacles' side profiles on a height-along-the-line axes: their extent along
    the line ``start + s ex`` (of the axis-aligned box) and their height, cm."""
    half = size / 2 * (abs(ex[0]) + abs(ex[1]))
    for i, o in enumerate(obstacles):
        p_o = float((o[:2] - start[:2]) @ ex)
        ax.add_patch(plt.Rectangle(((p_o - half) * 100, 0), 2 * half * 100, o[2] * 100, color="k", alpha=0.35,
                                   label="obstacle" if i == 0 else None))


def _recording_path_panels(axs, plt, trial: Trial, board: tuple[float, float]) -> None:
    """(a) the recording's tool path on the board with start, goal and obstacle;
    (b) its height along the start-goal line."""
    p = trial.p_board_tool_m
    size = trial.obstacle.size_m if trial.obstacle is not None else 0.02
    obstacles = np.zeros((0, 3))
    if trial.obstacle is not None:
        o = trial.obstacle
        obstacles = np.array([[o.p_board_m[0], o.p_board_m[1], o.height_m]])
    start, goal = np.asarray(trial.start_board_m, float), np.asarray(trial.goal_board_m, float)
    ax = axs[0]
    ax.add_patch(plt.Rectangle((0, 0), board[0] * 100, board[1] * 100, fill=False, lw=1.2, color="k"))
    for ob in obstacles:
        _box(ax, ob, size, color="k", alpha=0.35, label=f"obstacle {ob[2] * 100:.0f} cm")
    ax.plot(p[:, 0] * 100, p[:, 1] * 100, color="tab:red", lw=1.5, label="tool path")
    ax.plot(*(start[:2] * 100), "go", label="start")
    ax.plot(*(goal[:2] * 100), "k*", ms=11, label="goal")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    ax.set_title("(a) path on the board")
    _legend_below(ax, ncol=4)
    ax = axs[1]
    ex = _along(start, goal)
    _obstacle_profiles(ax, plt, start, ex, obstacles, size)
    ax.plot((p[:, :2] - start[:2]) @ ex * 100, p[:, 2] * 100, color="tab:red", lw=1.5)
    ax.set_xlabel("distance along the start-goal line (cm)")
    ax.set_ylabel("height z (cm)")
    ax.set_title("(b) side view")


def _recording_emg_panels(axs, trial: Trial, skill: Skill | None) -> None:
    """(c) the EMG envelope of each channel; (d) the stiffness factor from the EMG
    (:func:`plot_recording` says with which calibration)."""
    from reflexd.drivers.types import EMG_RATE_HZ
    from reflexd.skills.emg import envelopes_offline, estimate_calibration, stiffness_offline
    from reflexd.skills.emg_calibration import EmgCalibration, StiffnessMap

    has_emg = trial.emg.shape[0] >= 16
    ax = axs[0]
    if has_emg:
        env = envelopes_offline(trial.emg, EMG_RATE_HZ)
        for c in range(env.shape[1]):
            ax.plot(trial.emg_t_s, env[:, c], lw=0.7, label=f"ch {c}")
        ax.legend(fontsize=6, ncol=4)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("EMG envelope (int8 counts)")
    ax.set_title("(c) EMG" + ("" if has_emg else ": none recorded"))
    ax = axs[1]
    ax.set_xlabel("t (s)")
    ax.set_ylabel("stiffness factor X^sf")
    if not has_emg:
        ax.set_title("(d) stiffness: no EMG")
        return
    emg = (skill.emg or {}) if skill is not None else {}
    if "calibration" in emg and "map" in emg:
        cal, smap = EmgCalibration.from_dict(emg["calibration"]), StiffnessMap.from_dict(emg["map"])
        how = "the skill's calibration"
    else:
        cal, smap = estimate_calibration([trial.emg], EMG_RATE_HZ), StiffnessMap()
        how = "this recording's own levels"
    ax.plot(trial.emg_t_s, stiffness_offline(trial.emg, EMG_RATE_HZ, cal, smap), color="tab:purple")
    ax.set_title(f"(d) stiffness from the EMG ({how})")


def plot_recording(path: str | Path, trial: Trial, skill: Skill | None = None, title: str = "") -> Path:
    """The figure of one recording: (a) the tool path on the board with the task's
    start, goal and obstacle; (b) its height along the start-goal line; (c) the EMG
    envelope of each channel; (d) the stiffness factor from the EMG.

    The stiffness uses ``skill``'s EMG calibration and map when given (what that
    skill learned with); without one, this recording's own 5th / 99.5th percentile
    levels and the default map (said in the panel's title): a shape, not a scale
    to compare across recordings."""
    plt = _mpl()
    fig, axs = plt.subplots(2, 2, figsize=(12, 8.5))
    _recording_path_panels(axs[0], plt, trial, skill.board_size_m if skill is not None else (0.21, 0.13))
    _recording_emg_panels(axs[1], trial, skill)
    fig.suptitle(title or f"reflexd — recording {trial.trial_id} ({trial.label.key}"
                 + (", synthetic)" if trial.synthetic else ")"))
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


# ---------------------------------------------------------------- reflexd plot

def _mcap_kind(path: Path) -> str:
    """``"run"`` (a daemon's run log), ``"demonstration"`` or ``"calibration"`` (a
    recording): the ``kind`` of the file's ``reflexd`` metadata record.

    Raises:
        ValueError: not a readable MCAP file, or one reflexd did not write.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            for m in make_reader(f).iter_metadata():
                if m.name == "reflexd" and "kind" in m.metadata:
                    return m.metadata["kind"]
    except (McapError, EOFError, ValueError) as e:
        raise ValueError(f"{path}: not a readable MCAP file ({e})") from None
    raise ValueError(f"{path}: neither a reflexd run log nor a recording (no 'reflexd' metadata)")


def cmd_plot(args: Any) -> int:
    """``reflexd plot LOG_OR_RECORDING [--out PNG] [--skill SKILL]``: the run figure of a
    run log (:func:`plot_run`) or the figure of a recording (:func:`plot_recording`)."""
    src = Path(args.file)
    if not src.is_file():
        raise ValueError(f"{src}: no such file")
    out = Path(args.out) if args.out else src.with_suffix(".png")
    if out.resolve() == src.resolve():
        raise ValueError(f"--out {out}: that is the input")
    skill = None
    if args.skill:
        from reflexd.skills.skillfile import load_skill

        skill = load_skill(args.skill)
    kind = _mcap_kind(src)
    if kind == "run":
        plot_run(out, read_run_log(src), title=f"reflexd — run log {src.name}")
    else:
        from reflexd.daemon.recording.trials import read_trial

        plot_recording(out, read_trial(src), skill)
    print(f"figure written to {out}")
    return 0


def register(subparsers: Any) -> Any:
    """Add ``reflexd plot`` to ``subparsers``."""
    s = subparsers.add_parser(
        "plot", help="draw a run log or a recording (PNG)",
        description="Draw a run log (reflexd run --log): the planned and real path with the obstacles, "
                    "start and goal, tracking error, torques, stiffness, side view and loop timing; or "
                    "a recording (reflexd record, synth): its path, EMG and stiffness.")
    s.add_argument("file", metavar="LOG_OR_RECORDING", help="a run log or a recording (*.mcap)")
    s.add_argument("--out", "-o", help="figure to write (PNG; default: the input's name with .png)")
    s.add_argument("--skill", help="a recording's stiffness with this skill's EMG calibration and map "
                                   "(default: the recording's own levels)")
    s.set_defaults(func=cmd_plot)
    return s
