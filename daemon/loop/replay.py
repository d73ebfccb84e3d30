"""Rerun the controller on a run log's inputs and compare its commands with the
logged ones (what ``reflexd replay`` does).

What a replay does (:func:`replay_run`):

1. :func:`~reflexd.daemon.runlog.read.load_run_log` reads the log: its config
   (TOML, from the ``"reflexd"`` metadata), the skill (the attachment, unless
   ``--skill`` names another file), the ``/arm/state`` samples, the
   ``/emg/raw`` batches with the ticks that received them, and the
   ``/arm/command`` torques.
2. The logged config runs again with a :class:`~reflexd.daemon.loop.runner.Runner`
   in ``lockstep`` (whatever clock it was recorded with), without a log, a
   control socket or realtime settings, on a
   :class:`~reflexd.drivers.replay.ReplayArm` (tick ``k`` reads the ``k``-th
   logged sample; the arm's nominal model is rebuilt from the config) and,
   when the run had EMG, a :class:`~reflexd.drivers.replay.ReplayEmg`. Every
   other step of the tick -- reference, stiffness, law, supervisor -- is the
   daemon's own code, so a lockstep log replayed with its own skill gives
   bit-identical commands.
3. The commands the replay arm received are compared with the logged
   ``tau_nm``, tick by tick: per joint the largest absolute difference (N m)
   and the tick where it happens.

The replay ends where the run ended, or when the log's input runs out (a log
cut off by kill -9: every tick up to its last complete chunk is replayed, and
the cut is noted). A skill whose hash differs from the logged
``skill_sha256`` is reported (the commands will then differ).

The command ``reflexd replay`` around it is :mod:`reflexd.daemon.cli.replay`.

A served log (``reflexd run --serve``: its metadata says ``serve = true``, or it
has ``task started`` events) is replayed in serve mode, without a socket: a
:class:`~reflexd.daemon.loop.runner.TaskScript` made from its ``/events``
(:func:`served_script`) feeds the Runner each task at the tick its ``task
started`` event names, with the skill that event names by its sha256 (the
run's own skill, i.e. the attachment or ``--skill``, or the attachment
``skills/<sha256>.json``) and the plan's logged inputs; each ``skill loaded``
at the tick it was swapped in (its EMG filter serving the next tick, as in the
run); the requests that left a trace in the supervisor's transitions (an
``estop``, a ``reset``, a stop of a running task) at their ticks; and the stop
that ended the daemon after the log's last tick. A task's skill that the log
does not attach is a :class:`ReplayLogError` naming its sha256.

A pick and place (a run's ``task.pick_place``, a served task's ``pick_place``)
is replayed with its gripper from the log: its phases (how long the arm held
the start while the jaw closed, when it released at the goal) were timed by the
gripper's feedback, so a :class:`~reflexd.daemon.loop.gripper_replay.ReplayLink`
feeds the pick-and-place machine, at each poll, the ``/gripper/state`` reading
logged at that poll's tick (with the command it followed, the link's error flag
and, simulated, whether the object was held), and the machine makes the same
decisions at the same ticks; its grasp, drop and release events, and a failed
grasp's FAULT, come again. Readings that run out or disagree with what the
replayed machine asks (a gap, a command never logged) end the replay with a
note (:attr:`ReplayResult.end`), the commands up to there compared. A pick and
place logged by an older reflexd (readings without their tick and command
sequence) is refused, naming why (:func:`~reflexd.daemon.loop.gripper_replay.gripper_track`).
A run with a gripper but no pick and place is replayed without it (the arm's
model with the gripper's mass, as the run had it): the gripper's readings never
reached the commands. Logs without a gripper (every older log) replay as before.

Obstacles announced during a task (a run's or a served task's ``obstacle
announced`` events) are announced again at their logged ticks with their
logged swap ticks (:func:`obstacle_steps`), so the replay re-plans and swaps
at the same tick, or stops there as the run did.

A log recorded with the ``realtime`` clock is replayed in lockstep: its ticks
are taken one period apart, so where the recorded timing mattered (missed
deadlines, jittered stamps, the stop ramp's timing) the commands can differ.

Machines. Bit-identity holds where the same numpy SIMD loops, OpenBLAS kernels,
scipy and libm run: every log records those facts
(:mod:`reflexd.daemon.runlog.machine`), and the replay compares them with its
own (:attr:`ReplayResult.fact_differences`). When they match, the replay must
be bit-identical (:meth:`ReplayResult.default_tolerance_nm` is 0); when any
differs, or the log records none (an older reflexd), the last bits may differ
and grow through the closed loop, and the commands are compared within
:data:`CROSS_MACHINE_TOLERANCE_NM`.
"""

from __future__ import annotations

import json
import math
import platform
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from reflexd.daemon.config.root import Config, parse_config
from reflexd.daemon.config.values import NO_EMG, ClockKind
from reflexd.daemon.runlog.machine import PREFIX as MACHINE_PREFIX
from reflexd.daemon.runlog.machine import describe, differences, machine_facts
from reflexd.daemon.runlog.read import ReplayLogError, RunLog, load_run_log
from reflexd.drivers.arm import ArmLimits, ArmModel
from reflexd.drivers.replay import ReplayArm, ReplayEmg, ReplayExhausted
from reflexd.skills.skill import Skill
from reflexd.skills.skillfile import load_skill, skill_hash

if TYPE_CHECKING:
    from reflexd.daemon.loop.runner import TaskScript

__all__ = ["CROSS_MACHINE_TOLERANCE_NM", "ReplayResult", "arm_model_for", "has_pick_place", "is_served",
           "obstacle_steps", "replay_run", "served_script"]

#: How far a replay's commands may be from the logged ones when the machine facts
#: differ, N m. Measured across CPUs (an Intel with AVX-512 against an AMD EPYC
#: with AVX2) the regression logs differ by at most 1.4e-13 N m on commands of up
#: to 0.08 N m; 1e-9 leaves four orders of magnitude for other CPUs and library
#: builds and still catches a change of the controller (a relative change of 1e-9
#: in a single DMP weight moves the commands by 8e-10 N m).
CROSS_MACHINE_TOLERANCE_NM = 1e-9


@dataclass(frozen=True)
class ReplayResult:
    """What a replay found.

    Attributes:
        files: the log's files read.
        ticks_logged: ``/arm/state`` samples in the log.
        ticks_replayed: ticks the replay ran (commands the replay arm received).
        commands_nm: (ticks_replayed, 3) the replay's commands, N m, row k = tick k.
        ran_out: the replay wanted more ticks than the log has.
        end: how the replayed run ended (its final state and reason, or that
            the input ran out).
        commands_logged: ``/arm/command`` messages in the log.
        commands_compared: those of them whose tick the replay reached.
        max_abs_diff_nm: (3,) per joint, the largest ``|new - logged|`` torque,
            N m (0 when identical; inf where one side is NaN and the other not).
        max_diff_tick: per joint, the tick (0-based) of that largest difference,
            or None when the joint's difference is 0 everywhere.
        max_diff_t_s: per joint, that tick's time from the log's first tick, s (or None).
        skill_source: where the skill came from (the attachment's name or a path).
        skill_sha256: hash of the skill the replay used.
        logged_skill_sha256: the hash the log records (None when absent).
        log_complete: no file of the log was cut off.
        notes: what to know about the log and the replay (cut file, dropped
            records, realtime recording, skill mismatch, tick counts).
        recorded_on: the machine the log was recorded on, one line
            (:func:`~reflexd.daemon.runlog.machine.describe`).
        replayed_on: the machine of this replay, the same way.
        fact_differences: the deciding machine facts that differ, each as
            ``"key: recorded -> here"`` (empty: the same kernels ran).
        served: the log is of a serving daemon and was replayed in serve mode,
            its tasks, loads and stops fed at their logged ticks.
    """

    files: tuple[Path, ...]
    ticks_logged: int
    ticks_replayed: int
    commands_nm: np.ndarray
    ran_out: bool
    end: str
    commands_logged: int
    commands_compared: int
    max_abs_diff_nm: np.ndarray
    max_diff_tick: tuple[int | None, int | None, int | None]
    max_diff_t_s: tuple[float | None, float | None, float | None]
    skill_source: str
    skill_sha256: str
    logged_skill_sha256: str | None
    log_complete: bool
    notes: tuple[str, ...]
    recorded_on: str = ""
    replayed_on: str = ""
    fact_differences: tuple[str, ...] = ()
    served: bool = False

    @property
    def facts_match(self) -> bool:
        """The log's machine facts are this replay's: the commands must be bit-identical."""
        return not self.fact_differences

    @property
    def default_tolerance_nm(self) -> float:
        """The tolerance the facts call for, N m: 0 when they match, else
        :data:`CROSS_MACHINE_TOLERANCE_NM`."""
        return 0.0 if self.facts_match else CROSS_MACHINE_TOLERANCE_NM

    @property
    def skill_matches(self) -> bool:
        """The skill used is the one the log records (False when the log records none)."""
        return self.logged_skill_sha256 == self.skill_sha256

    @property
    def max_diff_nm(self) -> float:
        """The largest difference over all joints, N m."""
        return float(np.max(self.max_abs_diff_nm))

    @property
    def ticks_match(self) -> bool:
        """The replay ran as many ticks as the log holds (and, for a complete log,
        ended by itself there)."""
        return (self.ticks_replayed == self.ticks_logged
                and (not self.log_complete or not self.ran_out))

    def identical(self, tolerance_nm: float = 0.0) -> bool:
        """Every logged command was reproduced within ``tolerance_nm`` (N m; 0:
        bit-identical) and the tick counts match."""
        return (self.ticks_match and self.commands_compared == self.commands_logged
                and self.max_diff_nm <= tolerance_nm)


def arm_model_for(cfg: Config, log_path: Path) -> tuple[ArmModel, ArmLimits]:
    """The nominal model and limits that the recorded run's controller used.

    For ``run.arm = "sim"`` this is the simulated arm's nominal
    :class:`~reflexd.drivers.touch.model.TouchModel` (its board placement and
    gripper from ``cfg``), as :class:`~reflexd.sim_backend.arm.SimArm`
    reports it.

    Raises:
        ReplayLogError: an arm backend whose model replay does not know.
    """
    from reflexd.drivers.touch.model import TouchModel

    if cfg.run.arm == "sim":
        # a run with a gripper simulated the arm's gripper variant (daemon.loop.setup)
        sc = cfg.sim.arm_config(cfg.run.rate_hz, gripper=cfg.gripper.enabled)
        model = TouchModel(placement=sc.board_placement, gripper=sc.gripper)
        return model, model.limits
    raise ReplayLogError(log_path, f"recorded on arm backend {cfg.run.arm!r}, whose model replay "
                                   "does not know (it knows 'sim')")


def _pick_attachment(log: RunLog, cfg: Config) -> str:
    """Name of the skill attachment: the one named as run.skill, else the only JSON one."""
    wanted = None if cfg.run.skill is None else Path(cfg.run.skill).name
    if wanted in log.attachments:
        return wanted
    json_names = [n for n in log.attachments if n.lower().endswith(".json")]
    if len(json_names) == 1:
        return json_names[0]
    if not json_names:
        raise ReplayLogError(log.path, "the log has no skill attachment; give the skill with --skill")
    raise ReplayLogError(log.path, f"the log has several JSON attachments {sorted(json_names)} and "
                                   f"none is named {wanted!r}; give the skill with --skill")


def _replay_config(cfg: Config, skill_file: Path, state_dir: Path, pick_place: bool = False) -> Config:
    """The logged config as a replay runs it: lockstep, no log, the given skill, and
    its own state directory (a replayed FAULT must not latch a real arm's runs). With
    ``pick_place`` (:func:`has_pick_place`) the gripper section stays as logged (the
    machine's settings; its link is the replay's); without, no gripper: its readings
    never reached the arm's commands."""
    over: dict[str, Any] = {
        "run.skill": str(skill_file), "run.clock": ClockKind.LOCKSTEP.value, "run.log": None,
        "run.log_required": False, "run.log_rotate_mb": None, "run.log_rotate_s": None,
        "run.state_dir": str(state_dir)}
    if not pick_place:
        over |= {"gripper.backend": "none", "task.pick_place": False}
    return cfg.with_overrides(**over)


def has_pick_place(log: RunLog, cfg: Config) -> bool:
    """The log holds a pick and place: the run's task (``task.pick_place``, not served)
    or a served task whose ``task started`` event says ``pick_place``."""
    served = any(e.get("reason") == "task started" and e.get("detail", {}).get("pick_place") == "true"
                 for e in log.events)
    return served or (cfg.task.pick_place and not is_served(log))


def _abs_diff(new: np.ndarray, old: np.ndarray) -> np.ndarray:
    """|new - old|, 0 where both are NaN, inf where exactly one is."""
    with np.errstate(invalid="ignore"):
        d = np.abs(new - old)
    nan_new, nan_old = np.isnan(new), np.isnan(old)
    d[nan_new & nan_old] = 0.0
    d[nan_new ^ nan_old] = math.inf
    return d


def _timing_notes(log: RunLog, cfg: Config) -> list[str]:
    """What the log's own timing means for a lockstep replay."""
    notes = []
    if cfg.run.clock != ClockKind.LOCKSTEP:
        notes.append(f"recorded with the {cfg.run.clock.value} clock and replayed in lockstep: "
                     "where the recorded timing mattered the commands can differ")
    period_ns = int(round(cfg.run.period_s * 1e9))
    steps = np.diff(log.arm.stamp_ns)
    if steps.size and np.any(steps != period_ns):
        notes.append(f"the logged ticks are not all {period_ns} ns apart (missed deadlines or "
                     "dropped records): the replay runs them one period apart")
    return notes


def _skill_file(log: RunLog, cfg: Config, skill: str | Path | None, tmp: Path) -> tuple[Path, str]:
    """The skill file to replay with (the log's attachment, written to ``tmp``, or
    ``skill``) and where it came from."""
    if skill is not None:
        return Path(skill), str(skill)
    name = _pick_attachment(log, cfg)
    path = tmp / Path(name).name
    path.write_bytes(log.attachments[name])
    return path, f"the log's attachment {name}"


def _skill_note(source: str, used_hash: str, logged_hash: str | None) -> list[str]:
    if logged_hash is None:
        return ["the log records no skill hash: the skill cannot be checked"]
    if logged_hash != used_hash:
        return [f"skill mismatch: the skill used ({source}, sha256 {used_hash[:16]}) is not "
                f"the one the log was recorded with (sha256 {logged_hash[:16]}); the "
                "commands are expected to differ"]
    return []


def is_served(log: RunLog) -> bool:
    """The log is of a serving daemon (``reflexd run --serve``): its metadata says so,
    or it has ``task started`` events."""
    from reflexd.daemon.loop.runner import TASK_STARTED

    return log.metadata.get("serve") == "true" or any(e["reason"] == TASK_STARTED for e in log.events)


class _ServedSkills:
    """The skill files a served log names by sha256: the run's own (``own_file``, the
    attachment or ``--skill``) for the hash the metadata records, else the attachment
    ``skills/<sha256>.json`` written to ``tmp``; each loaded once."""

    def __init__(self, log: RunLog, own_file: Path, tmp: Path) -> None:
        self.log, self.own_file, self.tmp = log, own_file, tmp
        self.files: dict[str, Path] = {}
        self.skills: dict[str, Skill] = {}
        self.notes: list[str] = []

    def file(self, sha: str, what: str) -> Path:
        """The file of the skill ``sha``, which ``what`` used (for the error)."""
        from reflexd.daemon.loop.runner import skill_attachment_name

        if sha == self.log.skill_sha256:
            return self.own_file
        if sha not in self.files:
            name = skill_attachment_name(sha)
            data = self.log.attachments.get(name)
            if data is None:
                raise ReplayLogError(self.log.path, (
                    f"{what} used the skill with sha256 {sha}, which the log does not attach (no "
                    f"{name}): that skill cannot be replayed; --skill replaces only the run's own "
                    f"skill (sha256 {self.log.skill_sha256})"))
            path = self.tmp / "skills" / f"{sha}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
            self.files[sha] = path
        return self.files[sha]

    def skill(self, sha: str, what: str) -> Skill:
        """The skill ``sha`` (loaded from :meth:`file`; a file whose hash is not ``sha``
        is noted: the commands are then expected to differ)."""
        if sha not in self.skills:
            path = self.file(sha, what)
            skill = load_skill(path)
            got = skill_hash(skill)
            if got != sha and path != self.own_file:
                self.notes.append(f"skill mismatch: the attachment for sha256 {sha[:16]} hashes to "
                                  f"{got[:16]}; the commands are expected to differ")
            self.skills[sha] = skill
        return self.skills[sha]


def _tick_after(log: RunLog, stamp_ns: int) -> int | None:
    """The count of ticks run when an event stamped ``stamp_ns`` happened (its tick's
    index + 1), None when no logged tick has that stamp."""
    stamps = log.arm.stamp_ns
    i = int(np.searchsorted(stamps, stamp_ns))
    return i + 1 if i < stamps.shape[0] and stamps[i] == stamp_ns else None


def _task_inputs(log: RunLog, ev: dict[str, Any]) -> tuple[int, str, Any, Any, Any, float | None]:
    """A ``task started`` event's tick, skill hash, start, goal, obstacle (m) and strategy."""
    d = ev["detail"]

    def vec(key: str) -> tuple[float, float, float] | None:
        text = d[key]
        if text == "none":
            return None
        v = json.loads(text)
        if not (isinstance(v, list) and len(v) == 3 and all(type(x) in (int, float) for x in v)):
            raise ValueError(f"{key}: expected 3 numbers, got {text!r}")
        return float(v[0]), float(v[1]), float(v[2])

    try:
        start, goal = vec("start_m"), vec("goal_m")
        if start is None or goal is None:
            raise ValueError("start_m and goal_m must be given")
        strategy = None if d["strategy"] == "none" else float(d["strategy"])
        return int(d["tick"]), d["skill_sha256"], start, goal, vec("obstacle_m"), strategy
    except (KeyError, ValueError) as e:
        raise ReplayLogError(log.path, f"the 'task started' event at log time {ev['stamp_ns']} ns "
                                       f"does not read: {type(e).__name__}: {e}") from None


def served_script(log: RunLog, own_file: Path, tmp: Path) -> tuple[TaskScript, list[str]]:
    """The :class:`~reflexd.daemon.loop.runner.TaskScript` that replays a served log
    (module docstring), and notes on it. ``own_file``: the run's own skill (the
    attachment or ``--skill``); ``tmp``: where loaded skills' attachments are written.

    Raises:
        ReplayLogError: an event does not read, or names a skill the log does not attach.
    """
    from reflexd.daemon.loop.runner import (
        DURATION_REACHED,
        ESTOP_REQUESTED,
        TASK_DONE,
        TASK_STARTED,
        ScriptedLoad,
        ScriptedRequest,
        ScriptedTask,
        TaskScript,
    )

    skills = _ServedSkills(log, own_file, tmp)
    steps: list[Any] = obstacle_steps(log)
    tasks = loads = 0
    for ev in log.events:
        reason, tick = ev["reason"], _tick_after(log, ev["stamp_ns"])
        if reason == TASK_STARTED:
            k, sha, start, goal, obstacle, strategy = _task_inputs(log, ev)
            pick_place = ev["detail"].get("pick_place") == "true"
            steps.append(ScriptedTask(k, skills.skill(sha, f"the task started after {k} ticks"), start, goal,
                                      obstacle, strategy, pick_place=pick_place))
            tasks += 1
        elif reason == "skill loaded" and ev["kind"] == "info" and tick is not None:
            sha = ev["detail"].get("skill_sha256", "")
            skills.skill(sha, f"the skill load after {tick} ticks")  # attached and loadable
            steps.append(ScriptedLoad(tick, skills.file(sha, "")))
            loads += 1
        elif ev["kind"] == "transition" and tick is not None:
            command = _request_of(ev, ESTOP_REQUESTED, (TASK_DONE, DURATION_REACHED))
            if command is not None:
                steps.append(ScriptedRequest(tick, command))
    steps.append(ScriptedRequest(len(log.arm), "stop"))  # what ended the daemon, after its last tick
    notes = [f"a served log: replayed in serve mode with its {tasks} tasks and {loads} skill loads "
             "at their logged ticks", *skills.notes]
    if len(steps) > tasks + loads:
        notes.append(_obstacle_note(steps))
    return TaskScript(steps), notes


def obstacle_steps(log: RunLog) -> list[Any]:
    """The log's ``obstacle announced`` events as
    :class:`~reflexd.daemon.loop.react.ScriptedObstacle` steps: at the logged tick, with
    the logged obstacle (JSON floats: bit for bit), strategy and swap tick, and
    ``late`` when an ``obstacle stop`` says its plan was not ready by then.

    Raises:
        ReplayLogError: an event does not read.
    """
    from reflexd.daemon.loop.react import OBSTACLE_ANNOUNCED, OBSTACLE_STOP, ScriptedObstacle

    steps: list[ScriptedObstacle] = []
    for ev in log.events:
        d = ev["detail"]
        try:
            if ev["reason"] == OBSTACLE_ANNOUNCED and ev["kind"] == "info":
                v = json.loads(d["obstacle_m"])
                if not (isinstance(v, list) and len(v) == 3 and all(type(x) in (int, float) for x in v)):
                    raise ValueError(f"obstacle_m: expected 3 numbers, got {d['obstacle_m']!r}")
                steps.append(ScriptedObstacle(int(d["tick"]), (float(v[0]), float(v[1]), float(v[2])),
                                              float(d["strategy"]), int(d["k_swap"])))
            elif ev["reason"] == OBSTACLE_STOP and d.get("kind") == "late" and steps:
                if steps[-1].k_swap == int(d["k_swap"]):
                    steps[-1] = ScriptedObstacle(steps[-1].tick, steps[-1].obstacle_m, steps[-1].strategy,
                                                 steps[-1].k_swap, late=True)
        except (KeyError, ValueError) as e:
            raise ReplayLogError(log.path, f"the {ev['reason']!r} event at log time {ev['stamp_ns']} ns does "
                                           f"not read: {type(e).__name__}: {e}") from None
    return list(steps)


def _obstacle_note(steps: list[Any]) -> str:
    from reflexd.daemon.loop.react import ScriptedObstacle

    n = sum(isinstance(s, ScriptedObstacle) for s in steps)
    return f"{n} obstacles announced during the run, announced again at their logged ticks and swap ticks"


def _request_of(ev: dict[str, Any], estop_reason: str, natural: tuple[str, ...]) -> str | None:
    """The request a supervisor transition shows, or None: an ``estop`` (its reason), a
    ``reset`` (FAULT or ESTOP -> IDLE), a ``stop`` (RUNNING -> STOPPING for another
    reason than the task's own end or an obstacle's stop, which the replay repeats by
    itself)."""
    from reflexd.daemon.loop.react import OBSTACLE_STOP_PREFIX

    frm, to = ev["from_state"], ev["to_state"]
    if ev["reason"].startswith(OBSTACLE_STOP_PREFIX):
        return None
    if to == "ESTOP" and ev["reason"] == estop_reason:
        return "estop"
    if frm in ("FAULT", "ESTOP") and to == "IDLE":
        return "reset"
    if frm == "RUNNING" and to == "STOPPING" and ev["reason"] not in natural:
        return "stop"
    return None


class _EndingArm(ReplayArm):
    """A :class:`ReplayArm` that a replayed gripper can end early (:meth:`end`): its
    next read is the end of the input; nothing is stored after it."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.ended = False
        #: the pick and place's replayed gripper (None: the run had none)
        self.gripper_link: Any = None

    def end(self, note: str) -> None:
        self.ended = True

    def _read(self) -> Any:
        if self.ended:
            raise ReplayExhausted(self.name, self.ticks)
        return super()._read()

    def _write(self, tau_nm: np.ndarray) -> None:
        if not self.ended:
            super()._write(tau_nm)


def _rerun(log: RunLog, cfg: Config, skill_file: Path, tmp: Path,
           script: TaskScript | None = None) -> tuple[ReplayArm, bool, str]:
    """Run the logged configuration again on the log's inputs (``tmp``: a scratch
    folder; ``script``: a served log's, run in serve mode): the replay arm (holding the
    commands it received), whether the input ran out, and how the run ended. A pick
    and place runs on a :class:`~reflexd.daemon.loop.gripper_replay.ReplayLink` of the
    log's readings (``arm.gripper_link``), which can end the replay early with a note.

    Raises:
        ReplayLogError: a pick and place whose readings cannot be replayed (named).
    """
    from reflexd.daemon.loop.gripper_replay import ReplayLink, gripper_track
    from reflexd.daemon.loop.pickplace import PickPlaceSettings
    from reflexd.daemon.loop.runner import Runner

    pick_place = has_pick_place(log, cfg)
    model, limits = arm_model_for(cfg, log.path)
    arm = _EndingArm(log.arm, model=model, limits=limits, period_s=cfg.run.period_s)
    link = None
    if pick_place:
        poll_ticks = PickPlaceSettings.from_section(cfg.gripper, cfg.run.rate_hz).poll_ticks
        link = ReplayLink(gripper_track(log), poll_ticks, arm.end)
    arm.gripper_link = link
    emg = ReplayEmg(log.emg) if cfg.run.emg != NO_EMG else None
    runner = Runner(_replay_config(cfg, skill_file, tmp / "state", pick_place), serve_socket=False, arm=arm,
                    emg=emg, serve=is_served(log), script=script, gripper_link=link)
    try:
        result = runner.run()
    except ReplayExhausted:
        if link is not None and link.note:
            return arm, True, f"the gripper's replay ended after {arm.ticks} ticks: {link.note}"
        return arm, True, f"the log's input ended after {len(log.arm)} ticks"
    return arm, False, f"{result.state.value}: {result.reason}"


def _gripper_notes(arm: ReplayArm) -> list[str]:
    """What a pick and place's replayed gripper left to say: its early end, commands no
    reading follows, readings no poll took."""
    link = getattr(arm, "gripper_link", None)
    if link is None:
        return []
    notes = [f"a pick and place: its gripper replayed from the log's {len(link.track.readings)} readings"]
    if link.note:
        notes.append(f"the gripper's replay ended early: {link.note}")
    if unsent := link.unsent_note():
        notes.append(unsent)
    if link.left and not link.note:
        notes.append(f"{link.left} logged gripper readings were not taken by the replay")
    return notes


@dataclass(frozen=True)
class _Comparison:
    compared: int
    max_abs_diff_nm: np.ndarray
    at_tick: tuple[int | None, int | None, int | None]
    at_t_s: tuple[float | None, float | None, float | None]
    notes: tuple[str, ...]


def _compare(log: RunLog, new: np.ndarray) -> _Comparison:
    """The replay's commands against the logged ones, each logged command at the
    tick of the ``/arm/state`` sample with its stamp."""
    notes = []
    stamps = log.arm.stamp_ns
    tick_of = np.searchsorted(stamps, log.command_stamp_ns)
    in_range = tick_of < stamps.shape[0]
    known = np.zeros(tick_of.shape, dtype=bool)
    known[in_range] = stamps[tick_of[in_range]] == log.command_stamp_ns[in_range]
    if not np.all(known):
        notes.append(f"{int(np.sum(~known))} logged commands have no /arm/state of their tick "
                     "and are not compared")
    reached = known & (tick_of < new.shape[0])
    ticks = tick_of[reached]
    diff = _abs_diff(new[ticks], log.command_tau_nm[reached]) if ticks.size else np.zeros((0, 3))
    max_diff = diff.max(axis=0) if ticks.size else np.zeros(3)
    at_tick: list[int | None] = [None, None, None]
    at_t: list[float | None] = [None, None, None]
    for j in range(3):
        if ticks.size and max_diff[j] > 0:
            k = int(ticks[int(np.argmax(diff[:, j]))])
            at_tick[j], at_t[j] = k, float(stamps[k] - stamps[0]) * 1e-9
    return _Comparison(int(ticks.size), max_diff, (at_tick[0], at_tick[1], at_tick[2]),
                       (at_t[0], at_t[1], at_t[2]), tuple(notes))


def replay_run(log_path: str | Path, *, skill: str | Path | None = None) -> ReplayResult:
    """Replay the run log at ``log_path`` (module docstring) and compare its commands.

    Args:
        log_path: the log's first file (``*.mcap``).
        skill: a skill file to use instead of the log's attachment.

    Returns:
        The :class:`ReplayResult`.

    Raises:
        ReplayLogError: the file is not a replayable run log (named).
        ConfigError: the logged config does not parse with this reflexd.
        SkillFileError: the skill does not load.
    """
    log = load_run_log(log_path)
    # what decides the bits here: the machine, and the versions the logger records beside it
    here = {**machine_facts(), "numpy": np.__version__, "python": platform.python_version()}
    cfg = parse_config(log.config_text, source=f"{log.path} (logged config)")
    notes = list(log.notes) + _timing_notes(log, cfg)
    with tempfile.TemporaryDirectory(prefix="reflexd-replay-") as tmp:
        skill_file, source = _skill_file(log, cfg, skill, Path(tmp))
        used_hash = skill_hash(load_skill(skill_file))
        notes += _skill_note(source, used_hash, log.skill_sha256)
        script = None
        if is_served(log):
            script, served_notes = served_script(log, skill_file, Path(tmp))
            notes += served_notes
        elif obstacles := obstacle_steps(log):
            from reflexd.daemon.loop.runner import TaskScript

            script = TaskScript(obstacles)
            notes.append(_obstacle_note(obstacles))
        arm, ran_out, end = _rerun(log, cfg, skill_file, Path(tmp), script)
    notes += _gripper_notes(arm)
    new = arm.commands
    cmp = _compare(log, new)
    notes += cmp.notes
    n_new, n_logged = new.shape[0], len(log.arm)
    if n_new != n_logged:
        notes.append(f"the replay ran {n_new} ticks, the log holds {n_logged}")
    elif ran_out and log.complete:
        notes.append(f"the replay wanted more ticks than the {n_logged} the log holds")
    return ReplayResult(
        files=log.files, ticks_logged=n_logged, ticks_replayed=n_new, commands_nm=new.copy(),
        ran_out=ran_out, end=end, commands_logged=int(log.command_stamp_ns.shape[0]),
        commands_compared=cmp.compared, max_abs_diff_nm=cmp.max_abs_diff_nm, max_diff_tick=cmp.at_tick,
        max_diff_t_s=cmp.at_t_s, skill_source=source, skill_sha256=used_hash,
        logged_skill_sha256=log.skill_sha256, log_complete=log.complete, notes=tuple(notes),
        recorded_on=describe(log.metadata), replayed_on=describe(here),
        fact_differences=tuple(_fact_differences(log.metadata, here)), served=script is not None)


def _fact_differences(recorded: dict[str, str], here: dict[str, str]) -> list[str]:
    """:func:`~reflexd.daemon.runlog.machine.differences`, or one entry for a log
    that records no machine facts at all."""
    if not any(k.startswith(MACHINE_PREFIX) for k in recorded):
        return ["the log records no machine facts (recorded by an older reflexd)"]
    return differences(recorded, here)
