"""The ``reflexd`` command line.

Here: the parser of every command (:func:`build_parser`), :func:`main`, and
the commands ``synth`` (simulated demonstrations to recordings), ``learn``
(recordings to a skill file, with the learning curve), ``generalize`` (a skill
to a reference CSV and a figure), ``demo`` (all of them on the paper's
scenario), ``run`` (the controller, the daemon's mode with ``--serve``) and
``status|stop|estop|reset|load|task|obstacle`` (one request over the control socket).
``record``, ``devices`` and ``replay`` are registered by
:mod:`reflexd.daemon.cli.record`, :mod:`reflexd.daemon.cli.devices` and
:mod:`reflexd.daemon.loop.replay`. Errors in the user's input end the command
with ``reflexd: error: ...`` on stderr and exit status 2; nothing is
half-written.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from reflexd import __version__
from reflexd.daemon.cli.progress import progress, write

log = logging.getLogger("reflexd")

#: The paper's generalisation scenario (Fig. 9), cm.
PAPER_START_CM = (4.0, 6.0, 0.0)
PAPER_GOAL_CM = (18.0, 4.0, 0.0)
PAPER_OBSTACLE_CM = (10.0, 5.0, 4.0)
PAPER_STRATEGY = "left-forward"


class CliError(Exception):
    """An error to report to the user without a traceback."""


def _vec(text: str, n: int, name: str) -> np.ndarray:
    parts = [p for p in text.replace(" ", "").split(",") if p]
    try:
        v = np.array([float(p) for p in parts])
    except ValueError:
        raise CliError(f"--{name}: expected {n} numbers separated by commas, got {text!r}") from None
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise CliError(f"--{name}: expected {n} finite numbers separated by commas, got {text!r}")
    return v


def parse_strategy(text: str, strategy_map: dict[str, float]) -> float:
    """``--strategy``: see :func:`reflexd.skills.generalize.strategy_value`."""
    from reflexd.skills.generalize import strategy_value

    try:
        return strategy_value(text, strategy_map)
    except ValueError as e:
        raise CliError(f"--strategy: {e}") from None


def write_reference_csv(path: Path, g) -> Path:
    """CSV ``t_s,x_m,y_m,z_m,stiffness``, one row per sample of the reference."""
    data = np.column_stack([g.t_s, g.x, g.stiffness])
    tmp = path.with_name(path.name + ".tmp")
    np.savetxt(tmp, data, delimiter=",", header="t_s,x_m,y_m,z_m,stiffness", comments="",
               fmt=["%.6f", "%.9f", "%.9f", "%.9f", "%.6f"])
    tmp.replace(path)
    return path


# ---------------------------------------------------------------------------
# commands


def _check_trials(n: int) -> None:
    if n < 1:
        raise CliError(f"--trials: need at least 1 trial per condition, got {n}")


def refuse_existing(paths: Sequence[Path], what: str = "recording") -> None:
    """CliError naming the first of ``paths`` that exists (and how many do), suggesting
    ``--overwrite``; nothing when none does.

    The commands that write files under fixed names (``synth``'s ``CONDITION-NNN.mcap``,
    ``record --calibrate -o FILE``) refuse before they start rather than number the
    files anew: the names are the trials' ids (the recordings hold them), a second
    ``synth`` into the folder would otherwise silently replace the demonstrations
    ``reflexd record`` put there, and the refusal costs the user one flag.
    """
    taken = [p for p in paths if p.exists()]
    if taken:
        more = f" (and {len(taken) - 1} more of the {len(paths)} to write)" if len(taken) > 1 else ""
        raise CliError(f"{taken[0]}: a {what} exists there{more}; nothing was written: "
                       "pass --overwrite to replace, or write to another folder")


def cmd_synth(args: argparse.Namespace) -> int:
    from reflexd.daemon.recording.trials import write_trial
    from reflexd.sim_backend.demonstrator.config import condition_labels
    from reflexd.sim_backend.demonstrator.trials import synthesize

    _check_trials(args.trials)
    out = Path(args.out)
    if not args.overwrite:  # the names synthesize gives its trials
        refuse_existing([out / f"{label.key.replace('/', '-')}-{k:03d}.mcap"
                         for label in condition_labels() for k in range(args.trials)])
    out.mkdir(parents=True, exist_ok=True)
    trials = synthesize(trials_per_condition=args.trials, seed=args.seed)
    for t in progress(trials, desc="writing", unit="recording"):  # the writes are most of the time
        write_trial(out / f"{t.trial_id}.mcap", t, overwrite=args.overwrite)
    print(f"wrote {len(trials)} synthetic recordings to {out}/")
    return 0


def _print_curve(skill) -> None:
    print("reactive learning curve (paper Fig. 8):")
    print("| groups | columns | forcing error (rel.) | path RMSE (mm) |")
    print("|---:|---:|---:|---:|")
    last = skill.curve[-1].update if skill.curve else 0
    for p in skill.curve:
        if p.update == last:  # an updated skill: the latest fit's points
            print(f"| {p.groups} | {p.columns} | {p.forcing_rel_rmse:.4f} | {p.path_rmse_m * 1e3:.3f} |")


def cmd_learn(args: argparse.Namespace) -> int:
    if args.update is not None:
        return _cmd_learn_update(args)
    from reflexd.daemon.recording.calibration import calibration_from_recordings, is_calibration
    from reflexd.daemon.recording.learn import learn_from_trials
    from reflexd.daemon.recording.trials import find_recordings
    from reflexd.skills.skill import LearnConfig
    from reflexd.skills.skillfile import save_skill, skill_hash

    paths = find_recordings(args.recordings)
    if not paths:
        raise CliError("no recordings (*.mcap) found in " + " ".join(args.recordings))
    trials = _read_with_progress(paths)
    if args.calibration:  # the flag's calibration replaces any among the recordings
        _, calibrations = calibration_from_recordings(args.calibration)
        trials = [t for t in trials if not is_calibration(t)] + calibrations
    cfg = LearnConfig(max_groups=args.max_groups, normalise=args.normalise, rank=args.rank,
                      seed=args.seed, n_basis=args.n_basis)
    skill = learn_from_trials(trials, cfg, sources=[str(p) for p in paths])
    trials = [t for t in trials if not is_calibration(t)]
    counts: dict[str, int] = {}
    for t in trials:
        counts[t.label.key] = counts.get(t.label.key, 0) + 1
    names = skill.emg.get("calibration_recordings")
    print(f"EMG calibration: {skill.emg['source']}" + (f" ({', '.join(names)})" if names else ""))
    print(f"learned from {len(trials)} trials in {len(counts)} groups:")
    for k in sorted(counts):
        print(f"  {k:<22} {counts[k]} trials")
    _print_curve(skill)
    save_skill(skill, args.output)
    print(f"skill written to {args.output} (sha256 {skill_hash(skill)[:12]})")
    return 0


def _read_with_progress(paths: Sequence[Path]) -> list:
    """Every recording of ``paths`` read (calibrations included), one file at a time
    under a progress bar: reading is most of ``learn``'s time (about 85 ms a recording)."""
    from reflexd.daemon.recording.trials import read_trials

    return [t for p in progress(paths, desc="reading", unit="recording")
            for t in read_trials([p], include_calibration=True)]


#: ``learn`` flag -> LearnConfig field, for the flags an update must not change
_LEARN_FLAGS = {"max_groups": "--max-groups", "normalise": "--normalise", "rank": "--rank",
                "n_basis": "--n-basis", "seed": "--seed"}


class _ExplicitFlag(argparse.Action):
    """Stores the value and records that the flag was given (``args.explicit``),
    so that ``learn --update`` can tell a flag's default from a user's choice."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        namespace.explicit = set(getattr(namespace, "explicit", ())) | {self.dest}


def _cmd_learn_update(args: argparse.Namespace) -> int:
    """``reflexd learn RECORDINGS --update SKILL -o OUT``: the recordings' reactive
    trials added to SKILL (:mod:`reflexd.daemon.recording.update`), written to OUT."""
    from reflexd.daemon.recording.trials import find_recordings
    from reflexd.daemon.recording.update import update_from_trials
    from reflexd.skills.skillfile import load_skill, save_skill, skill_hash

    skill = load_skill(args.update)
    if skill.learning is None:
        raise CliError(f"--update {args.update}: the skill file has no learning statistics (it was "
                       "written by an earlier reflexd); relearn in batch: reflexd learn with all "
                       "the recordings, without --update")
    cfg = skill.learning.config
    for dest in sorted(getattr(args, "explicit", ())):
        if dest in _LEARN_FLAGS and getattr(args, dest) != getattr(cfg, dest):
            raise CliError(f"{_LEARN_FLAGS[dest]} {getattr(args, dest)}: the skill was learned with "
                           f"{dest} = {getattr(cfg, dest)!r} and an update keeps the first learn's "
                           "settings; drop the flag, or relearn in batch")
    paths = find_recordings(args.recordings)
    if not paths:
        raise CliError("no recordings (*.mcap) found in " + " ".join(args.recordings))
    trials = _read_with_progress(paths)
    calibration, emg_source, trials = _update_calibration(args, trials)
    try:
        updated = update_from_trials(skill, trials, calibration=calibration, sources=[str(p) for p in paths])
    except ValueError as e:
        raise CliError(f"--update {args.update}: {e}") from None
    if emg_source:
        updated.emg = dict(updated.emg) | emg_source
    entry = updated.provenance["updates"][-1]
    print(f"updated {args.update} with {len(trials)} trials "
          f"(update {len(updated.provenance['updates'])}):")
    print(f"  classes added:    {', '.join(entry['classes_added']) or '-'}")
    print(f"  classes extended: {', '.join(entry['classes_extended']) or '-'}")
    print(f"  enhancement groups: {entry['groups_before']} -> {entry['groups_after']}")
    _print_curve(updated)
    save_skill(updated, args.output)
    print(f"skill written to {args.output} (sha256 {skill_hash(updated)[:12]})")
    return 0


def _update_calibration(args: argparse.Namespace, trials: list) -> tuple[Any, dict, list]:
    """(calibration or None to keep the skill's, the ``skill.emg`` source entries, the
    demonstrations) for ``learn --update``: the stored calibration unless
    ``--recalibrate``, which takes ``--calibration`` or the calibration recordings
    among the recordings."""
    from reflexd.daemon.recording.calibration import (
        CalibrationError,
        calibration_from_recordings,
        calibration_from_trials,
        is_calibration,
    )

    among = [t for t in trials if is_calibration(t)]
    demos = [t for t in trials if not is_calibration(t)]
    if not args.recalibrate:
        if args.calibration:
            raise CliError("--calibration with --update: an update keeps the skill's EMG calibration "
                           "(every stiffness it learned is on that scale); add --recalibrate to use "
                           "this one for the new trials and from then on")
        if among:
            print(f"note: the skill's EMG calibration is kept; {len(among)} calibration recording(s) "
                  "among the recordings are not used (--recalibrate uses them)")
        return None, {}, demos
    try:
        if args.calibration:
            cal, read = calibration_from_recordings(args.calibration)
            names = [t.trial_id for t in read]
        elif among:
            cal, names = calibration_from_trials(among), [t.trial_id for t in among]
        else:
            raise CliError("--recalibrate: no calibration recording among the recordings and no "
                           "--calibration (record one with: reflexd record --calibrate)")
    except CalibrationError as e:
        raise CliError(f"--recalibrate: {e}") from None
    return cal, {"source": "trials", "calibration_recordings": names}, demos


def _generalize(skill, start, goal, obstacle, strategy, args):
    from reflexd.skills.generalize import generalize

    return generalize(skill, start, goal, obstacle, strategy,
                      duration_s=getattr(args, "duration_s", None),
                      dt_s=getattr(args, "dt_s", 0.001),
                      extrapolate=getattr(args, "extrapolate", False))


def _summary(g) -> None:
    print(f"reference: {g.t_s.shape[0]} samples, {g.t_s[-1]:.3f} s "
          f"(movement duration {g.duration_s:.3f} s, then the reaction's end and settling)")
    print(f"  goal error      {g.goal_error_m * 1e3:.3f} mm")
    if np.isfinite(g.clearance_m):
        print(f"  clearance       {g.clearance_m * 1e3:.1f} mm from the obstacle's box")
        print("  inputs          " + ", ".join(f"{k}={v:.3g}" for k, v in g.inputs.items()))
        print(f"  peak stiffness  {g.stiffness.max():.3f}")
    for n in g.notes:
        print(f"  note: {n}")


def _plot(path, skill, g, obstacle, strategy, args_like, start, goal, demos: list | None = None) -> None:
    """The generalisation figure; ``demos``: the skill's demonstrations (without its
    calibration), already read, else read from the skill's recordings if they exist."""
    from reflexd.daemon.cli.plots import plot_generalization
    from reflexd.daemon.recording.decode import RecordingError
    from reflexd.daemon.recording.trials import read_trials

    recs = [Path(p) for p in skill.provenance.get("recordings", [])]
    if demos is None:
        demos = []
        if recs and all(p.exists() for p in recs):
            try:
                demos = read_trials(recs)
            except RecordingError as e:
                log.warning("demonstrations not drawn: %s", e)
    variants, low_tall = [], []
    if obstacle is not None:
        for name, val in sorted(skill.strategy_map.items()):
            try:
                variants.append((name, _generalize(skill, start, goal, obstacle, val, args_like)))
            except ValueError:
                pass
        lo_h, hi_h = skill.ranges["height"]
        for name, hgt in (("low obstacle", lo_h), ("tall obstacle", hi_h)):
            o = np.array([obstacle[0], obstacle[1], hgt])
            try:
                low_tall.append((name, _generalize(skill, start, goal, o, strategy, args_like)))
            except ValueError:
                pass
    plot_generalization(path, skill, g, obstacle, demos, variants, low_tall)


#: ``generalize --dt-s``, s: the sample periods of ``run.rate_hz`` (10 kHz .. 1 Hz)
GENERALIZE_DT_S = (1e-4, 1.0)
#: ``generalize --duration-s``, s: a movement of up to ten minutes (demonstrations last seconds)
GENERALIZE_DURATION_S = (1e-3, 600.0)


def _check_sampling(args: argparse.Namespace) -> None:
    """``--dt-s`` and ``--duration-s`` within their ranges: together they set the
    reference's length (duration / dt samples), so a tiny period or a huge duration
    would allocate without end."""
    for flag, v, (lo, hi) in (("--dt-s", args.dt_s, GENERALIZE_DT_S),
                              ("--duration-s", args.duration_s, GENERALIZE_DURATION_S)):
        if v is not None and not lo <= v <= hi:  # NaN fails too
            raise CliError(f"{flag}: expected a number in [{lo:g}, {hi:g}] s, got {v:g}")


def _check_workspace(g, extrapolate: bool) -> None:
    """The whole reference inside the supervisor's default workspace
    (:func:`~reflexd.daemon.safety.workspace.check_reference_inside`), or with
    ``--extrapolate`` a warning on stderr.

    Raises:
        CliError: the first point outside, without ``--extrapolate``.
    """
    from reflexd.daemon.safety.types import SupervisorConfig
    from reflexd.daemon.safety.workspace import OutsideWorkspace, check_reference_inside

    try:
        check_reference_inside(g.t_s, g.x, SupervisorConfig())
    except OutsideWorkspace as e:
        if not extrapolate:
            raise CliError(f"{e}; reflexd run would refuse it (--extrapolate writes it anyway)") from None
        print(f"reflexd: warning: {e} (written anyway: --extrapolate)", file=sys.stderr)


def cmd_generalize(args: argparse.Namespace) -> int:
    from reflexd.skills.skillfile import load_skill

    skill = load_skill(args.skill)
    scale = 0.01 if args.unit == "cm" else 1.0
    start = _vec(args.start, 3, "start") * scale
    goal = _vec(args.goal, 3, "goal") * scale
    obstacle = None
    strategy = None
    if args.obstacle is not None:
        obstacle = _vec(args.obstacle, 3, "obstacle") * scale
        if args.strategy is None:
            raise CliError("--obstacle needs --strategy "
                           "(a number or left, forward, right, left-forward, ...)")
        strategy = parse_strategy(args.strategy, skill.strategy_map)
    _check_sampling(args)
    from reflexd.skills.generalize import GeneralizationError

    try:
        g = _generalize(skill, start, goal, obstacle, strategy, args)
    except GeneralizationError as e:  # the remedy in the command line's words
        raise CliError(e.describe("--extrapolate")) from None
    _check_workspace(g, args.extrapolate)
    write_reference_csv(Path(args.out), g)
    _summary(g)
    print(f"reference written to {args.out}")
    if args.plot:
        _plot(args.plot, skill, g, obstacle, strategy, args, start, goal)
        print(f"figure written to {args.plot}")
    return 0


class _DemoSteps:
    """The demo's numbered steps: :meth:`begin` prints ``[i/n] text`` and ends the step
    before it, whose wall time (``time.perf_counter``) :meth:`describe` lists for the
    summary, so a slow step shows where the demo's time goes."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.wall_s: list[float] = []
        self._t: float | None = None

    def begin(self, text: str) -> None:
        self.end()
        print(f"[{len(self.wall_s) + 1}/{self.n}] {text}", flush=True)
        self._t = time.perf_counter()

    def end(self) -> None:
        """End the step under way (if any), keeping its wall time."""
        if self._t is not None:
            self.wall_s.append(time.perf_counter() - self._t)
            self._t = None

    def describe(self) -> str:
        """``1: 12.3, 2: 4.5, ... s``: each ended step's wall time."""
        return ", ".join(f"{i}: {w:.1f}" for i, w in enumerate(self.wall_s, 1)) + " s per step"


def _demo_figures(fig: Path, stiffness_fig: Path, skill, g, obstacle, strategy, args, start, goal,
                  demos: list, trials: list) -> None:
    """The demo's step 4: the generalisation figure and the stiffness cases."""
    from reflexd.daemon.cli.plots import plot_stiffness_cases

    _plot(fig, skill, g, obstacle, strategy, args, start, goal, demos=demos)
    plot_stiffness_cases(stiffness_fig, skill, trials)


class _Background:
    """``fn(*args)`` in a forked child process, or at once in this one.

    The child is forked only where that is safe and asked for (``fork``, a platform
    with fork, and no other thread in this process, whose state the child would
    copy half-way); it shares the arguments as they are (nothing is pickled) and
    gives nothing back but its exit status, so ``fn`` must leave its results in
    files. :meth:`wait` joins it; if it failed, ``fn`` runs again here, so that its
    result (or its error, raised as it would be inline) is this process's own.
    The demo draws its first figures this way while the daemon runs (they take
    seconds of matplotlib, and the runs use one core of two)."""

    def __init__(self, fn: Any, args: tuple, *, fork: bool) -> None:
        import multiprocessing

        self._fn, self._args = fn, args
        self._proc = None
        if fork and threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods():
            sys.stdout.flush()  # else the child would print this process's pending output again
            sys.stderr.flush()
            self._proc = multiprocessing.get_context("fork").Process(target=fn, args=args)
            self._proc.start()
        else:
            fn(*args)

    def wait(self) -> None:
        """Wait for the child (if any); run ``fn`` here if it did not succeed."""
        if self._proc is None:
            return
        self._proc.join()
        if self._proc.exitcode != 0:
            log.warning("the background process exited with %s: running it here", self._proc.exitcode)
            self._fn(*self._args)
        self._proc = None


def cmd_demo(args: argparse.Namespace) -> int:
    from reflexd.daemon.recording.calibration import is_calibration
    from reflexd.daemon.recording.learn import learn_from_trials
    from reflexd.skills.skill import LearnConfig
    from reflexd.skills.skillfile import save_skill, skill_hash

    _check_trials(args.trials)
    out = Path(args.out)
    rec_dir = out / "recordings"
    rec_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    steps = _DemoSteps(7)
    steps.begin("recording an EMG calibration and demonstrations: the simulated demonstrator's "
                f"hand on the simulated arm, with the simulated armband (seed {args.seed}) ...")
    paths, trials = _demo_record(rec_dir, args.trials, args.seed, args.jobs)
    size = sum(p.stat().st_size for p in paths)
    print(f"      {len(paths)} recordings, {size / 1e6:.1f} MB in {rec_dir}/")
    steps.begin("learning ordinary, reactive and stiffness skills ...")
    skill = learn_from_trials(trials, LearnConfig(seed=args.seed), sources=[str(p) for p in paths])
    skill_path = save_skill(skill, out / "skill.json")
    _print_curve(skill)
    steps.begin(f"generalising to the paper's scenario (start {PAPER_START_CM} cm, "
                f"goal {PAPER_GOAL_CM} cm, {PAPER_OBSTACLE_CM[2]:.0f} cm obstacle at "
                f"{PAPER_OBSTACLE_CM[:2]} cm, {PAPER_STRATEGY}) ...")
    start = np.array(PAPER_START_CM) / 100
    goal = np.array(PAPER_GOAL_CM) / 100
    obstacle = np.array(PAPER_OBSTACLE_CM) / 100
    strategy = parse_strategy(PAPER_STRATEGY, skill.strategy_map)
    g = _generalize(skill, start, goal, obstacle, strategy, args)
    csv = write_reference_csv(out / "reference.csv", g)
    _summary(g)
    steps.begin("plotting ...")
    fig, stiffness_fig = out / "generalization.png", out / "stiffness.png"
    demos = [t for t in trials if not is_calibration(t)]  # as the figure reads the skill's recordings
    plots = _Background(_demo_figures, (fig, stiffness_fig, skill, g, obstacle, strategy, args, start, goal,
                                        demos, trials), fork=args.jobs != 1)
    steps.begin("running the daemon in lockstep on the simulated arm and armband ...")
    run_log = out / "run.mcap"
    result, run_stats = _demo_run(skill, skill_path, run_log, g)
    print(f"      run ended in {result.state.value}: {result.reason} ({result.ticks} ticks)")
    pp_log = out / "pick_place.mcap"
    pp_result, pp = _demo_pick_place_step(steps, skill, skill_path, pp_log)
    steps.begin("plotting the runs ...")
    from reflexd.daemon.cli.plots import plot_run, read_run_log

    pp_fig = _demo_pick_place_figure(out / "pick_place.png", skill, pp_log, pp)

    log_arrays = read_run_log(run_log)
    n = min(len(log_arrays["p"]), len(log_arrays["p_ref"]), run_stats["running_ticks"])
    # the motion only: after the task the stop ramp hands the arm to gravity
    run_fig = plot_run(out / "run.png", {k: v[:n] for k, v in log_arrays.items()})
    err = np.linalg.norm(log_arrays["p"][:n] - log_arrays["p_ref"][:n], axis=1) * 1e3
    _print_skill_rows(trials, size, skill, g)
    print(f"| run: tracking error (RMSE / max) | {np.sqrt(np.mean(err**2)):.3f} / {err.max():.3f} mm |")
    print(f"| run: tick cost (median / p99) | {np.median(log_arrays['cost']):.0f} / "
          f"{np.percentile(log_arrays['cost'], 99):.0f} us |")
    print(f"| run: ticks, lockstep rate | {result.ticks}, {run_stats['ticks_per_s']:.0f} ticks/s |")
    print(f"| run: log | {run_log.stat().st_size / 1e6:.1f} MB, {result.log_drops} records dropped |")
    _print_pick_place_rows(pp)
    plots.wait()
    steps.end()
    print(f"| wall time | {time.perf_counter() - t0:.1f} s ({steps.describe()}) |")
    print()
    print(f"skill {skill_path} (sha256 {skill_hash(skill)[:12]}), reference {csv}, figures {fig}, "
          f"{stiffness_fig}, {run_fig}, {pp_fig}, run logs {run_log}, {pp_log} (open them in Foxglove)")
    return 0 if not (result.failed or pp_result.failed) else 1


#: The demo's pick and place: the payload the controller does not know, kg; the
#: obstacle announced during the carry (x, y, height in cm) and where (the fraction
#: of the start -> goal line the carry has covered when it is announced).
DEMO_PAYLOAD_KG = 0.02
DEMO_LATE_OBSTACLE_CM = (13.0, 4.6, 4.0)
DEMO_ANNOUNCE_FRAC = 0.2


def _demo_pick_place(skill, skill_path: Path, log_path: Path):
    """A pick and place on the simulated arm with its gripper: the object grasped at the
    paper's start, carried along the ordinary path (no obstacle known at the start) and
    placed at its goal; when the carry has covered ``DEMO_ANNOUNCE_FRAC`` of the way an
    obstacle is announced (a scripted ``reflexd obstacle``, placed on the task's
    reference so it comes at that point of the motion whatever the grasp took), and the
    daemon re-plans and swaps the reaction in. Lockstep, so the run is reproducible
    (``reflexd replay`` of the log re-plans and swaps at the same tick)."""
    from reflexd.daemon.cli.plots import read_run_extras, read_run_log
    from reflexd.daemon.config.root import Config
    from reflexd.daemon.loop.react import ScriptedObstacle
    from reflexd.daemon.loop.runner import Runner, TaskScript
    from reflexd.skills.generalize import box_clearance, generalize, obstacle_box

    lift_cm = 0.5
    start = np.array([PAPER_START_CM[0], PAPER_START_CM[1], lift_cm]) / 100
    goal = np.array([PAPER_GOAL_CM[0], PAPER_GOAL_CM[1], lift_cm]) / 100
    cube = tuple(v / 100 for v in DEMO_LATE_OBSTACLE_CM)
    cfg = Config().with_overrides(**{
        "run.skill": str(skill_path), "run.log": str(log_path), "run.clock": "lockstep", "run.emg": "none",
        "run.state_dir": str(log_path.parent / "state"), "run.log_overwrite": True,
        "task.start_cm": tuple(start * 100), "task.goal_cm": tuple(goal * 100),
        "task.strategy": PAPER_STRATEGY, "task.pick_place": True,
        "gripper.backend": "sim", "gripper.payload_kg": DEMO_PAYLOAD_KG,
        "sim.obstacles_m": [list(cube)]})
    plain = generalize(skill, start, goal, dt_s=1.0 / cfg.run.rate_hz)
    along = (plain.x - start) @ (goal - start) / float(np.sum((goal - start) ** 2))
    k = int(np.argmax(along >= DEMO_ANNOUNCE_FRAC))
    script = TaskScript([ScriptedObstacle(k, cube, None, None, on_reference=True)])
    result = Runner(cfg, serve_socket=False, script=script).run()
    log = read_run_log(log_path)
    extras = read_run_extras(log_path)
    lo, hi = obstacle_box(skill, np.array(cube))
    phase_t = np.asarray(extras["phase_t"])
    carry = [t for t, ph in zip(phase_t, extras["phase"], strict=True) if ph == "carry"]
    n = min(len(log["p"]), len(log["p_ref"]))
    t_arm = log["t_arm"][:n]
    in_carry = (t_arm >= carry[0]) & (t_arm <= carry[-1]) if carry else np.zeros(n, bool)
    err = np.linalg.norm(log["p"][:n] - log["p_ref"][:n], axis=1)[in_carry] * 1e3
    times = {reason: t for t, _, reason, _ in extras["events"]}
    t0 = float(log["t_arm"][0]) if len(log["t_arm"]) else 0.0  # the run's first tick
    announced = (f"{times['obstacle announced'] - t0:.3f} s / {times['obstacle reaction'] - t0:.3f} s"
                 if "obstacle announced" in times and "obstacle reaction" in times else "-")
    obj = extras["object_p"]
    return result, {
        "log": log, "extras": extras, "start_m": start, "goal_m": goal, "size_m": float(hi[0] - lo[0]),
        "placed_error_mm": float(np.linalg.norm(obj[-1, :2] - goal[:2]) * 1e3) if len(obj) else float("nan"),
        "clearance_mm": float(box_clearance(log["p"], lo, hi).min() * 1e3),
        "carry_rmse_mm": float(np.sqrt(np.mean(err ** 2))) if err.size else float("nan"),
        "carry_max_mm": float(err.max()) if err.size else float("nan"),
        "announced": announced}


def _demo_pick_place_step(steps: _DemoSteps, skill, skill_path: Path, pp_log: Path):
    steps.begin(f"pick and place with an unknown {DEMO_PAYLOAD_KG * 1e3:.0f} g payload; an obstacle "
                f"{DEMO_LATE_OBSTACLE_CM[2]:.0f} cm tall at {DEMO_LATE_OBSTACLE_CM[:2]} cm is announced when "
                f"the carry has run {DEMO_ANNOUNCE_FRAC:.0%} of its path ...")
    pp_result, pp = _demo_pick_place(skill, skill_path, pp_log)
    print(f"      ended in {pp_result.state.value}: {pp_result.reason}")
    return pp_result, pp


def _print_skill_rows(trials: list, size: int, skill, g) -> None:
    """The head of the demo's summary table: the recordings, the skill, the generalised path."""
    ordinary = [t for t in trials if t.label.kind == "ordinary"]
    rep = skill.ordinary.rollout()
    print()
    print("| result | value |")
    print("|---|---|")
    print(f"| recordings | {len(trials)} ({size / 1e6:.1f} MB) |")
    print(f"| ordinary skill: nominal duration | {skill.ordinary.duration_s:.3f} s "
          f"({len(ordinary)} demonstrations) |")
    print(f"| reactive skill: enhancement groups | {len(skill.basis.groups)} "
          f"(path RMSE {skill.curve[-1].path_rmse_m * 1e3:.3f} mm) |")
    print(f"| generalised path: goal error | {g.goal_error_m * 1e3:.3f} mm |")
    print(f"| generalised path: clearance | {g.clearance_m * 1e3:.1f} mm |")
    print(f"| generalised peak stiffness | {g.stiffness.max():.3f} |")
    end_err_mm = np.linalg.norm(rep.x[-1] - skill.ordinary.goal) * 1e3
    print(f"| ordinary reproduction end error | {end_err_mm:.3f} mm |")


def _print_pick_place_rows(pp: dict) -> None:
    print(f"| pick and place: object placed from the goal | {pp['placed_error_mm']:.1f} mm "
          f"({DEMO_PAYLOAD_KG * 1e3:.0f} g) |")
    print(f"| pick and place: obstacle announced / swapped in | {pp['announced']} |")
    print(f"| pick and place: tool's clearance from it | {pp['clearance_mm']:.1f} mm |")
    print(f"| pick and place: tracking error in the carry (RMSE / max) | {pp['carry_rmse_mm']:.3f} / "
          f"{pp['carry_max_mm']:.3f} mm |")


def _demo_pick_place_figure(path: Path, skill, pp_log: Path, pp: dict) -> Path:
    """The pick and place figure, from the run log ``pp_log`` as :func:`_demo_pick_place` read it."""
    from reflexd.daemon.cli.plots import plot_pick_place

    return plot_pick_place(path, pp["log"], pp["extras"], start_m=pp["start_m"],
                           goal_m=pp["goal_m"], obstacle_size_m=pp["size_m"], board_size_m=skill.board_size_m,
                           title=f"reflexd — pick and place, {DEMO_PAYLOAD_KG * 1e3:.0f} g payload, "
                                 "obstacle announced mid-motion (the paper's Fig. 11 analogue)")


def _demo_record_job(job: tuple[Path, Any, int, int]) -> tuple[str, list[Path], list]:
    """One recording session of the demo: the EMG calibration (``label`` None) or
    ``trials`` demonstrations of ``label``; returns (the line to print, the recordings'
    paths, their trials).

    The trials are the recorder's own, the ones it wrote: a recording holds every
    sample bit for bit (shortest-repr JSON numbers) with the trial's label, task and
    metadata, so :func:`~reflexd.daemon.recording.trials.read_trial` of the file gives
    back equal trials (tests/daemon/test_demo_record.py checks it on the demo's own
    sessions). Learning from them spares reading the 66 files back (6 s of CPU).

    A session is a function of (label, trials, seed) alone (its own simulated arm,
    hand and armband, seeded with ``seed``; its files named by its condition), so the
    sessions may run in any order, in any process, and record the same files."""
    from reflexd.daemon.cli.record import build_sim_calibration_plant, build_sim_plant
    from reflexd.daemon.recording.record import (
        CalibrationProtocol,
        RecordError,
        RecordSettings,
        record,
        record_calibration,
    )
    from reflexd.sim_backend.demonstrator.config import obstacle_for

    rec_dir, label, trials, seed = job
    if label is None:  # the documented way: calibrate the EMG first (rest, then maximal contractions)
        protocol = CalibrationProtocol()
        cal = build_sim_calibration_plant(protocol, seed)
        done = record_calibration(cal.arm, cal.emg, protocol, rec_dir / "calibration-000.mcap",
                                  clock_kind="lockstep", meta=cal.meta, synthetic=True)
        if done.path is None or done.trial is None:
            raise RecordError(f"the simulated calibration did not complete ({done.reason})")
        return f"      {'calibration':<22} rest and 3 maximal contractions", [done.path], [done.trial]
    obstacle = obstacle_for(label)
    plant = build_sim_plant(label, trials, seed, obstacle=obstacle, emg=True)
    settings = RecordSettings(label=label, out_dir=rec_dir, trials=trials, obstacle=obstacle,
                              start_board_m=plant.start_board_m, goal_board_m=plant.goal_board_m,
                              synthetic=True, meta=plant.meta, clock="lockstep",
                              timeout_s=plant.duration_s + 2.0)
    recorded: list = []
    result = record(plant.arm, plant.emg, settings, on_trial=lambda _path, trial: recorded.append(trial))
    if len(result.paths) != trials:
        raise CliError(f"recording {label.key}: {len(result.paths)} of {trials} trials ({result.reason})")
    return f"      {label.key:<22} {len(result.paths)} trials", result.paths, recorded


def _demo_workers(n_jobs: int, requested: int | None) -> int:
    """Processes for the demo's recording sessions: ``--jobs``, else one per CPU this
    process may run on, at most 2 (and at most one per session). Two halve the
    recording's wall time on a 2-core machine; more would only contend for the cores."""
    if requested is not None:
        if requested < 1:
            raise CliError(f"--jobs: need at least 1 process, got {requested}")
        return min(requested, n_jobs)
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    return max(1, min(2, cpus, n_jobs))


def _demo_record(rec_dir: Path, trials: int, seed: int, jobs: int | None = None) -> tuple[list[Path], list]:
    """Record an EMG calibration, then ``trials`` demonstrations of each Table I condition
    (and ordinary ones) the way a user records them: button-cut trials from a passive arm and
    an armband, here the simulated arm played by the simulated demonstrator. Returns the
    recordings' paths and their trials (the calibration first).

    The 14 sessions are independent (:func:`_demo_record_job`) and run in
    :func:`_demo_workers` processes (forked where this process has no other thread,
    else spawned); the recordings are the same
    files as one process records, bit for bit, and are listed (and printed) in the
    sessions' order whatever order they end in."""
    import multiprocessing
    from concurrent.futures import Executor, ProcessPoolExecutor

    from reflexd.sim_backend.demonstrator.config import condition_labels

    todo = [(rec_dir, label, trials, seed) for label in (None, *condition_labels())]
    workers = _demo_workers(len(todo), jobs)
    for old in rec_dir.glob("*.mcap"):
        old.unlink()  # a demo folder is the demo's own: start it afresh
    paths: list[Path] = []
    read: list = []
    pool: Executor | None = None
    if workers > 1:
        # imported before the workers fork, so that they share it (and PyBullet's banner prints once)
        import reflexd.sim_backend.arm  # noqa: F401

        single = threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods()
        ctx = multiprocessing.get_context("fork" if single else "spawn")
        pool = ProcessPoolExecutor(workers, mp_context=ctx)
    try:
        for line, got, got_trials in progress((pool.map if pool is not None else map)(_demo_record_job, todo),
                                              total=len(todo), desc="recording", unit="session"):
            write(line)  # under the bar
            paths += got
            read += got_trials
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return paths, read


def _demo_run(skill, skill_path: Path, run_log: Path, g):
    """The daemon on the paper's task, lockstep, simulated arm and armband; the
    simulated operator's activation plays the skill's stiffness profile back."""
    from reflexd.daemon.config.root import Config
    from reflexd.daemon.loop.runner import Runner

    lift_cm = 0.5  # the tool tip is a 3 mm ball: keep it off the board
    # a simulated demo latches its stops in its own folder, never a real arm's state directory
    cfg = Config().with_overrides(**{
        "run.skill": str(skill_path), "run.log": str(run_log), "run.clock": "lockstep",
        "run.state_dir": str(run_log.parent / "state"),
        "run.log_overwrite": True,  # the demo's folder is its own: each demo writes it afresh
        "task.start_cm": (PAPER_START_CM[0], PAPER_START_CM[1], lift_cm),
        "task.goal_cm": (PAPER_GOAL_CM[0], PAPER_GOAL_CM[1], lift_cm),
        "task.obstacle_cm": PAPER_OBSTACLE_CM, "task.strategy": PAPER_STRATEGY})
    from reflexd.skills.emg_calibration import StiffnessMap

    smap = StiffnessMap.from_dict(skill.emg["map"])
    frac = np.clip((g.stiffness - smap.x_min) / (smap.x_max - smap.x_min), 0.0, 0.999)
    activation = -smap.a_sat * np.log1p(-frac * (1.0 - np.exp(-1.0 / smap.a_sat)))
    t0 = time.perf_counter()
    result = Runner(cfg, serve_socket=False, emg_activation=(g.t_s, activation)).run()
    wall = time.perf_counter() - t0
    return result, {"ticks_per_s": result.ticks / wall, "running_ticks": g.t_s.shape[0]}


def _run_config(args: argparse.Namespace):
    """The run's Config: the file (or defaults) with the CLI flags on top."""
    from reflexd.daemon.config.root import Config, load_config

    cfg = load_config(args.config) if args.config else Config()
    over: dict[str, object] = {}
    for flag, key in (("arm", "run.arm"), ("emg", "run.emg"), ("skill", "run.skill"),
                      ("clock", "run.clock"), ("rate_hz", "run.rate_hz"),
                      ("duration_s", "run.duration_s"), ("hold_s", "run.hold_s"), ("log", "run.log"),
                      ("socket", "run.socket"), ("state_dir", "run.state_dir"),
                      ("strategy", "task.strategy"), ("gripper", "gripper.backend"),
                      ("payload_kg", "gripper.payload_kg"), ("live", "live.address")):
        v = getattr(args, flag, None)
        if v is not None:
            over[key] = v
    if getattr(args, "overwrite", False):
        over["run.log_overwrite"] = True
    if getattr(args, "pick_place", False):
        over["task.pick_place"] = True
    if args.arm is not None and args.clock is None and cfg.run.clock == "lockstep":
        from reflexd.daemon.loop.backends import arm_runs_in_real_time

        if arm_runs_in_real_time(args.arm):
            # --arm names a device and nothing chose the clock: a device runs in real time
            over["run.clock"] = "realtime"
    unit = "cm" if args.unit == "cm" else "m"
    for flag, key, n in (("start", "start", 3), ("goal", "goal", 3), ("obstacle", "obstacle", 3)):
        v = getattr(args, flag, None)
        if v is not None:
            over[f"task.{key}_{unit}"] = tuple(_vec(v, n, flag))
    return cfg.with_overrides(**over) if over else cfg


#: ``reflexd run``'s exit statuses (:func:`cmd_run`); the unit's ``RestartPreventExitStatus=``
#: names :data:`EXIT_REFUSED`.
EXIT_CLEAN, EXIT_FAILED, EXIT_REFUSED, EXIT_LOG_INCOMPLETE = 0, 1, 2, 3


def cmd_run(args: argparse.Namespace) -> int:
    """``reflexd run``: the controller; with ``--serve`` the daemon (the service's mode),
    which starts IDLE, holding the arm against gravity, and runs tasks only when asked
    over the control socket (``reflexd task``, ``reflexd load``), never the configured
    ``[task]`` by itself.

    Exit status:
        0 (:data:`EXIT_CLEAN`): a clean stop (the task done, the duration, a stop
          request or SIGTERM/SIGINT), ending IDLE, its log (if any) whole.
        1 (:data:`EXIT_FAILED`): the run ended in FAULT or ESTOP (latched in the state
          directory), or an error ended the running loop (the arm got the safe
          torque first, and the error is a latched FAULT). A restart then refuses
          with 2 until ``reflexd reset``. This wins over a log's trouble.
        2 (:data:`EXIT_REFUSED`): refused at start, before the loop ran, nothing moved
          and no log written: a usage or configuration error, a stop latched in the
          state directory, another run on the state directory, an existing log
          without ``--overwrite``, a skill or task that does not load or plan, a
          device or the control socket that cannot be set up. Restarting does not
          help; the unit does not restart on it.
        3 (:data:`EXIT_LOG_INCOMPLETE`): the run itself ended well but its log stopped
          before the end (a full disk, the free-space floor, the writer gone; with
          ``run.log_required`` the task was stopped for it), its files finished with
          what they had. A code of its own, so a service manager or a script can
          tell a lost log from a stopped arm.
    """
    from reflexd.daemon.loop.runner import Runner
    from reflexd.daemon.runlog.logger import check_log_target

    cfg = _run_config(args)
    if args.serve and args.no_socket:
        raise CliError("--serve takes its tasks over the control socket: drop --no-socket")
    if args.config and cfg.run.log is not None:  # the skill is checked by the run itself
        check_log_target(cfg.run.log, overwrite=True, inputs=(args.config,))
    runner = Runner(cfg, serve_socket=not args.no_socket, serve=args.serve)
    try:
        result = runner.run()
    except Exception as e:
        if not runner.loop_started:
            raise  # refused at start: main's handler says why and exits 2
        from reflexd.drivers.errors import ReflexdError

        # the loop ran: the tick commanded the safe torque and latched a FAULT first
        if not isinstance(e, (ReflexdError, OSError)):  # not a device's: the traceback helps
            log.error("the running loop ended on an unexpected error", exc_info=True)
        print(f"reflexd: error: the run ended on an error in its loop: {type(e).__name__}: {e}",
              file=sys.stderr)
        return EXIT_FAILED
    files = ", ".join(str(p) for p in result.log_files) or "no log"
    print(f"run ended in {result.state.value}: {result.reason} "
          f"({result.ticks} ticks, {result.missed} missed deadlines, "
          f"{result.log_drops} log records dropped; {files})")
    if result.failed:
        print(f"reflexd: error: the run ended in {result.state.value}: {result.reason}",
              file=sys.stderr)
        return EXIT_FAILED
    if result.log_error:
        print(f"reflexd: error: the log stopped before the run's end: {result.log_error}",
              file=sys.stderr)
        return EXIT_LOG_INCOMPLETE
    return EXIT_CLEAN


def cmd_client(args: argparse.Namespace) -> int:
    import json

    from reflexd.daemon.config.values import client_socket_path
    from reflexd.daemon.control.client import request
    from reflexd.daemon.control.protocol import ControlSocketError, DaemonNotRunning

    path = args.socket or client_socket_path()
    payload: dict[str, object] = {}
    if args.command == "load":
        payload = {"path": str(Path(args.path).resolve())}
    elif args.command == "task":
        scale = 0.01 if args.unit == "cm" else 1.0
        payload = {"start": (_vec(args.start, 3, "start") * scale).tolist(),
                   "goal": (_vec(args.goal, 3, "goal") * scale).tolist(),
                   "obstacle": None if args.obstacle is None
                   else (_vec(args.obstacle, 3, "obstacle") * scale).tolist(),
                   "strategy": args.strategy, "unit": "m"}
        if args.pick_place:
            payload["pick_place"] = True
    elif args.command == "obstacle":
        scale = 0.01 if args.unit == "cm" else 1.0
        payload = {"obstacle": (_vec(args.obstacle, 3, "obstacle") * scale).tolist(),
                   "strategy": args.strategy, "unit": "m"}
    try:
        result = request(path, args.command, payload)
    except DaemonNotRunning as e:
        if args.command != "reset":
            raise CliError(str(e)) from None
        return _reset_latch(args.state_dir)
    except ControlSocketError as e:
        raise CliError(str(e)) from None
    print(json.dumps(result, indent=1, sort_keys=True))
    return 0


def _reset_latch(state_dir: str | None) -> int:
    """``reflexd reset`` with no daemon listening: clear the stop latched in the state
    directory, so the next run may move."""
    from reflexd.daemon.safety.latch import StopLatch

    latch = StopLatch(state_dir)
    cleared = latch.clear()
    if cleared is None:
        print(f"no daemon is listening and no stop is latched in {latch.state_dir}")
    else:
        print(f"cleared the stop latched in {latch.state_dir}: {cleared.describe()}")
    return 0


# ---------------------------------------------------------------------------


class HelpFormatter(argparse.HelpFormatter):
    """Every command's help: an option whose help does not state its default gets
    ``(default: X)``, unless its default is None or False (a flag off, a value taken
    from the configuration, which the help then names). Chosen over
    :class:`argparse.ArgumentDefaultsHelpFormatter`, which would print ``(default:
    None)`` for the configuration's options and repeat the defaults the helps state."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if (action.option_strings and "default" not in text and "%(default)" not in text
                and action.default not in (None, False, argparse.SUPPRESS)):
            text += " (default: %(default)s)"
        return text


def _task_flags(s: argparse.ArgumentParser, required: bool) -> None:
    s.add_argument("--start", required=required, help="X,Y,Z of the start, board frame (in --unit)")
    s.add_argument("--goal", required=required, help="X,Y,Z of the goal, board frame (in --unit)")
    s.add_argument("--obstacle", help="X,Y,HEIGHT of the obstacle (omit for none)")
    s.add_argument("--strategy", help="a number, or left|forward|right, or e.g. left-forward")
    s.add_argument("--unit", choices=("m", "cm"), default="m", help="unit of the coordinates")


def _add_synth(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("synth", help="write simulated demonstrations as recordings")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--trials", type=int, default=5, help="trials per condition (default 5)")
    s.add_argument("--seed", type=int, default=0, help="seed of the simulated demonstrator")
    s.add_argument("--overwrite", action="store_true",
                   help="replace recordings of the same names in the folder (default: refuse, "
                        "writing nothing)")
    s.set_defaults(func=cmd_synth)


def _add_learn(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("learn", help="learn a skill from recordings")
    s.add_argument("recordings", nargs="+", help="recordings (*.mcap) or folders of them")
    s.add_argument("-o", "--output", required=True, help="skill file to write (JSON)")
    s.add_argument("--update", metavar="SKILL", default=None,
                   help="add the recordings' reactive trials to this learned skill instead of "
                        "learning from scratch (the settings below stay the skill's)")
    s.add_argument("--max-groups", type=int, default=20, action=_ExplicitFlag,
                   help="cap on enhancement groups")
    s.add_argument("--normalise", choices=("rbf", "paper"), default="rbf", action=_ExplicitFlag,
                   help="normalisation of the reactive basis: rbf, or paper (the paper's form as "
                        "printed; docs/method.md)")
    s.add_argument("--rank", type=int, default=None, action=_ExplicitFlag,
                   help="style rank (default: by energy)")
    s.add_argument("--n-basis", type=int, default=50, action=_ExplicitFlag,
                   help="basis functions of the ordinary and stiffness DMPs")
    s.add_argument("--seed", type=int, default=0, action=_ExplicitFlag,
                   help="seed of the enhancement nodes")
    s.add_argument("--calibration", nargs="+", metavar="CALIB",
                   help="EMG calibration recording(s) (reflexd record --calibrate); default: the "
                        "calibration recordings among the recordings, else the pooled percentile "
                        "estimate (with a warning); with --update only together with --recalibrate")
    s.add_argument("--recalibrate", action="store_true",
                   help="with --update: the new trials' stiffness, and the skill's from then on, use "
                        "the calibration recorded with them (--calibration, or the calibration "
                        "recordings among the recordings) instead of the skill's stored one")
    s.set_defaults(func=cmd_learn)


def _add_generalize(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("generalize", help="generalise a skill to a new task")
    s.add_argument("skill", help="skill file (JSON)")
    _task_flags(s, required=True)
    s.add_argument("--duration-s", type=float, default=None,
                   help="movement duration, s (default: the demonstrated speed)")
    s.add_argument("--dt-s", type=float, default=0.001, help="sample period, s (default 0.001)")
    s.add_argument("--extrapolate", action="store_true",
                   help="allow inputs outside the demonstrated range and a reference that "
                        "leaves the workspace (with a warning)")
    s.add_argument("--out", required=True, help="reference CSV to write")
    s.add_argument("--plot", help="figure to write (PNG)")
    s.set_defaults(func=cmd_generalize)


def _add_demo(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("demo", help="synthesise, learn, generalise and plot the paper's scenario")
    s.add_argument("--out", default="reflexd-demo", help="output folder (default ./reflexd-demo)")
    s.add_argument("--trials", type=int, default=5, help="trials per condition (default 5)")
    s.add_argument("--seed", type=int, default=0, help="seed of the simulated demonstrator and devices")
    s.add_argument("--jobs", type=int, default=None,
                   help="processes recording the demonstrations (default: one per CPU, at most 2; "
                        "the recordings are the same for any number)")
    s.set_defaults(func=cmd_demo)


def _add_run(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("run", help="run the controller on a skill (the daemon)",
                       description="Run the controller on a skill: the configured task, or with "
                                   "--serve the daemon, which waits IDLE for tasks over the control "
                                   "socket.",
                       epilog="exit status: 0 a clean stop; 1 the run ended in FAULT or ESTOP, "
                              "or an error ended its loop; 2 refused at start (usage, "
                              "configuration, a latched stop, a device or socket that cannot "
                              "be set up)")
    from reflexd.daemon.config.sections import RunConfig
    from reflexd.daemon.loop.backends import backend_names

    d = RunConfig()
    s.add_argument("--config", help="TOML configuration (flags override it; default: none, the "
                                    "defaults below)")
    s.add_argument("--arm", help=f"arm backend: {backend_names('arm')} (run.arm; default {d.arm}; a "
                                 "device arm runs on the realtime clock)")
    s.add_argument("--emg", help=f"EMG backend: {backend_names('emg')}, or none: the stiffness from "
                                 f"the skill (run.emg; default {d.emg})")
    s.add_argument("--skill", help="skill file (JSON; run.skill, required here or in --config)")
    _task_flags(s, required=False)
    s.add_argument("--clock", choices=("realtime", "lockstep", "device"),
                   help="realtime: the wall clock paces the loop; lockstep: simulated time; "
                        f"device: the arm's servo loop (touch) (run.clock; default {d.clock.value})")
    s.add_argument("--rate-hz", type=float,
                   help=f"control rate, Hz, in [1, 10000] (run.rate_hz; default {d.rate_hz:g})")
    s.add_argument("--duration-s", type=float,
                   help="the most the run lasts, s (run.duration_s): it ends when the task ends "
                        "or at this duration, whichever is first (default: no bound)")
    s.add_argument("--hold-s", type=float,
                   help="hold the task's end (the goal) this long after the task, s, before the "
                        "run stops (run.hold_s; default 0: the run ends with its task)")
    s.add_argument("--log", help="MCAP log file (run.log; default: none, no log; an existing one is "
                                 "refused without --overwrite)")
    s.add_argument("--live", metavar="[HOST:]PORT",
                   help="serve the log's channels to Foxglove live (WebSocket, host 127.0.0.1 unless given; "
                        "live.address; needs --log)")
    s.add_argument("--overwrite", action="store_true",
                   help="replace an existing log and its rotated parts (run.log_overwrite); "
                        "never the skill or the configuration file")
    s.add_argument("--socket", help="control socket path (default $RUNTIME_DIRECTORY/reflexd.sock "
                                    "under systemd, else $XDG_RUNTIME_DIR/reflexd/reflexd.sock "
                                    "or /tmp/reflexd-$UID/reflexd.sock)")
    s.add_argument("--no-socket", action="store_true",
                   help="run without the control socket (no status, stop or task from outside)")
    s.add_argument("--state-dir", help="where a FAULT or ESTOP stays latched until `reflexd reset` "
                                       "(default: $STATE_DIRECTORY, else $XDG_STATE_HOME/reflexd, "
                                       "else ~/.local/state/reflexd)")
    s.add_argument("--gripper", choices=("none", "sim", "dynamixel"),
                   help="the gripper on the tip (gripper.backend; default none); sim also simulates the "
                        "arm's gripper variant")
    s.add_argument("--pick-place", action="store_true",
                   help="the task is a pick and place: grasp at the start, carry, place at the goal "
                        "(task.pick_place; needs a gripper)")
    s.add_argument("--payload-kg", type=float,
                   help="the simulated object's mass, kg (gripper.payload_kg; default: the section's)")
    s.add_argument("--serve", action="store_true",
                   help="the service's mode: start IDLE, holding the arm against gravity, and "
                        "run only the tasks and skills sent over the control socket "
                        "(reflexd task, reflexd load), never the configured task by itself, "
                        "until stopped")
    s.set_defaults(func=cmd_run)


def _add_client_commands(sub: argparse._SubParsersAction) -> None:
    """The commands that talk to a running daemon over its control socket."""
    for name, text in (("status", "the daemon's state"), ("stop", "stop the motion (ramp)"),
                       ("estop", "emergency stop"), ("reset", "reset after FAULT or ESTOP"),
                       ("load", "load a skill file"), ("task", "set the next task"),
                       ("obstacle", "an obstacle has appeared in front of the running task")):
        s = sub.add_parser(name, help=text + " (over the control socket)")
        s.add_argument("--socket", help="the daemon's control socket (default: where reflexd run "
                                        "puts it, else the service's /run/reflexd/reflexd.sock)")
        if name == "reset":
            s.add_argument("--state-dir", help="with no daemon listening, clear the stop latched in "
                                               "this state directory (default: the run's default)")
        if name == "load":
            s.add_argument("path", help="skill file (JSON)")
        if name == "task":
            _task_flags(s, required=True)
            s.add_argument("--pick-place", action="store_true",
                           help="grasp at the start, carry, place at the goal (needs a gripper)")
        if name == "obstacle":
            s.add_argument("obstacle", help="X,Y,HEIGHT of the obstacle, board frame")
            s.add_argument("--strategy", help="how to pass it (default: the task's)")
            s.add_argument("--unit", choices=("m", "cm"), default="m", help="unit of the coordinates")
        s.set_defaults(func=cmd_client, command=name)


def build_parser() -> argparse.ArgumentParser:
    """The ``reflexd`` parser: every command, in the order ``reflexd --help`` lists them."""
    p = argparse.ArgumentParser(
        prog="reflexd",
        description="Learn ordinary and reactive motor skills from demonstrations and "
                    "generalise them to new tasks.")
    p.add_argument("--version", action="version", version=f"reflexd {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    p.formatter_class = HelpFormatter
    sub = p.add_subparsers(dest="command", required=True)
    _add_synth(sub)
    _add_learn(sub)
    _add_generalize(sub)
    _add_demo(sub)
    _add_run(sub)

    from reflexd.daemon.cli.devices import register as register_devices
    from reflexd.daemon.cli.plots import register as register_plot
    from reflexd.daemon.cli.record import register as register_record
    from reflexd.daemon.cli.replay import register as register_replay

    register_record(sub)
    register_replay(sub)
    register_plot(sub)
    register_devices(sub)
    _add_client_commands(sub)
    for s in sub.choices.values():  # every command's help states its defaults (HelpFormatter)
        s.formatter_class = HelpFormatter
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    from reflexd.daemon.recording.decode import RecordingError
    from reflexd.drivers.errors import ReflexdError
    from reflexd.skills.skillfile import SkillFileError

    try:
        return int(args.func(args) or 0)
    except (CliError, RecordingError, SkillFileError, ReflexdError, ValueError, OSError) as e:
        print(f"reflexd: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("reflexd: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
