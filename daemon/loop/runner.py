"""The control daemon's run: its lifecycle, the run/serve state machine and the
housekeeping between ticks, around one :class:`~reflexd.daemon.loop.tick.Tick`.

Lifecycle (:meth:`Runner.run`):

1. *Build* (no I/O): the skill and the task's plan (a bad task is refused before
   any device opens), the arm and EMG backends, the law, the supervisor, the
   clock and pacer, the log.
2. *Open*, in a safe order: the armband first (a BLE scan can take seconds,
   and an open arm would wait on zero torque), then the arm, then the gripper if
   one is configured (a simulated gripper lives in the arm's world). An arm that samples
   on its own thread (:attr:`~reflexd.drivers.types.TimeBase.MONOTONIC`: a
   device) is held against gravity until the loop starts, the task is planned
   again from where its tool is (a run; a serving daemon has no task yet), and
   the loop starts on a fresh sample. Then the control socket, the real-time
   settings, the first deadline.
3. *Loop*: the pacer wakes at its absolute deadline; the tick runs; its record
   goes to the log; requests from the socket are applied; the status snapshot,
   the EMG link's bookkeeping and the systemd watchdog are served; the state
   machine decides whether the task is done, the next task starts or the run ends.
4. *Close*, the torque zeroed first: ``arm.close()`` before the gripper, the
   socket, the armband and the log are shut down (each of those may take seconds).

A pick and place (``task.pick_place``, a ``task`` request's ``pick_place``) is
handed to the gripper's machine (:mod:`reflexd.daemon.loop.pickplace`), serviced
in the housekeeping: it holds the start while the jaw closes, follows the
reference, releases at the goal, and the task is done once the object is placed.

State machine. A run starts RUNNING the configured ``[task]``. RUNNING ends in
a stop (a request, a signal, the duration, the task done) whose ramp leads to
IDLE, which ends the run. The task is done when its reference is used up (a pick
and place: the object placed) and ``run.hold_s`` (default 0) has passed holding
its end; ``run.duration_s`` only bounds the run, it never extends it. A serving
daemon (``serve=True``, the service's mode) starts IDLE instead and never runs
the configured task by itself: it holds the arm against gravity and takes tasks
and skills only over the socket (``task``, ``load``), returning to that hold after each, until a stop. The
configured task only places the simulated arm and is checked before anything
opens; a ``task`` request names its own start and goal. So a restart of the
service cannot move the arm. FAULT and ESTOP are latched in the state directory
(:mod:`reflexd.daemon.safety.latch`): a run ends on them once the ramp has
reached zero torque, a serving daemon stays up in them, commanding the
supervisor's safe torque, until ``reset`` (which also clears the latch) or a
stop; a run that finds a stop latched refuses to start. A ``stop`` in FAULT or
ESTOP ends the daemon and is answered so (accepted, ``ending: true``): the arm
is at the safe torque already and the latch outlives the process, while a
refusal would leave ``reset`` (which clears the latch) or a signal as the only
ways to end it.

A serving daemon's tasks in its log. Each task that starts is an ``/events``
``info`` ``task started`` with what reproduces its plan: the skill's sha256,
``start_m``, ``goal_m``, ``obstacle_m`` (JSON arrays of floats, read back bit
for bit, or ``none``), the resolved ``strategy`` (or ``none``) and ``tick``, the
count of ticks run when it started (its first tick is the next); each that ends
(back in IDLE, or in FAULT or ESTOP) a ``task ended`` with its reason. A queued
task the supervisor refuses to arm or start is not followed: a ``warning``
``queued task not started`` says why (its client was told ``queued``), and the
daemon stays IDLE, holding. The log's metadata records ``serve``. A
:class:`TaskScript` feeds a serving Runner its tasks, loads and stops instead of
the socket (``reflexd replay`` of a served log, :mod:`reflexd.daemon.loop.replay`).

Threads: the loop runs on the calling thread; the control socket has its own
(near idle); ``load`` and ``task`` are read, checked and planned on the
planner's worker thread (:mod:`reflexd.daemon.loop.planner`); the MCAP encoder
is a separate process. The socket never touches loop state and never waits for
the loop: its replies are deferred (:class:`~reflexd.daemon.control.server.Deferred`)
and settled by the loop. ``stop`` and ``estop`` go into a list the loop checks
every tick, ahead of everything else and never refused as busy; ``reset`` goes
through a bounded queue; the loop swaps a planned skill or task in from the
planner's ready slot, only between tasks; status comes from a snapshot the loop
refreshes. Every state-changing request is audited (who, what, the outcome):
in the journal (Python logging, on the server thread) and as an ``/events``
``info`` (accepted) or ``warning`` (refused) event, logged by the loop thread
from a queue; a loaded skill adds an ``info`` event ``skill loaded`` with its
path, sha256 and who loaded it.
"""

from __future__ import annotations

import json
import logging
import queue
import signal
import threading
import time
from array import array
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from reflexd.daemon.config.root import Config
from reflexd.daemon.config.values import ClockKind
from reflexd.daemon.control.access import PeerAccess
from reflexd.daemon.control.protocol import CommandRefused, Peer
from reflexd.daemon.control.sdnotify import Notifier
from reflexd.daemon.control.server import AuditRecord, ControlSocketServer, Deferred
from reflexd.daemon.loop import gil_ceiling
from reflexd.daemon.loop.clock import Pacer
from reflexd.daemon.loop.gripper_setup import build_pick_place
from reflexd.daemon.loop.planner import Job, Planner, read_skill_file
from reflexd.daemon.loop.react import ObstacleReactor, ScriptedObstacle
from reflexd.daemon.loop.realtime import RealtimePolicy, RealtimeReport, apply_realtime, undo_realtime
from reflexd.daemon.loop.setup import (
    build_arm,
    build_emg,
    emg_filter_for,
    hold_gravity,
    loop_cpu,
    make_clock,
    other_cpus,
    supervisor_settings,
    wait_fresh,
)
from reflexd.daemon.loop.tick import EmgInput, Reference, Tick, TickRecord
from reflexd.daemon.runlog.logger import Logger, check_log_target
from reflexd.daemon.runlog.scene import TASK_ATTACHMENT, SceneGeometry, task_document
from reflexd.daemon.safety.instance import InstanceLock
from reflexd.daemon.safety.latch import StopLatch, StopLatched
from reflexd.daemon.safety.supervisor import Supervisor
from reflexd.daemon.safety.types import State
from reflexd.daemon.safety.workspace import check_reference_inside
from reflexd.drivers.arm import Arm
from reflexd.drivers.emg import Emg
from reflexd.drivers.types import TimeBase
from reflexd.skills.generalize import (
    GeneralizationError,
    Generalized,
    generalize,
    reference_steppers,
    strategy_value,
)
from reflexd.skills.impedance import TdeImpedanceLaw
from reflexd.skills.joint_reference import JointReference
from reflexd.skills.replan import PlannedTask
from reflexd.skills.skill import Skill
from reflexd.skills.skillfile import load_skill, loads_skill, skill_hash

__all__ = ["ARM_CLOSE_S", "DURATION_REACHED", "EMG_CLOSE_S", "ESTOP_REQUESTED", "LOG_CLOSE_S",
           "LOG_KILL_GRACE_S", "SERVER_STOP_S", "SHUTDOWN_BUDGET_S", "STOP_RAMP_ALLOWANCE_S",
           "TASK_DONE", "TASK_ENDED", "TASK_NOT_STARTED", "TASK_STARTED", "RunResult", "Runner",
           "ScriptedLoad", "ScriptedRequest", "ScriptedTask", "TaskScript", "resolve_strategy",
           "skill_attachment_name"]

log = logging.getLogger(__name__)

# tick costs kept for RunResult.timing: the latest 2^17 ticks (about 2 min at 1 kHz), 1 MiB
_COST_RING = 1 << 17
# the socket's status snapshot and the EMG link are refreshed every this many ticks
_HOUSEKEEPING_TICKS = 20
# the log writer's liveness costs a waitpid: asked every this many ticks
_WRITER_CHECK_TICKS = 100
# how long a stop, estop or reset waits for the loop before the socket answers for it, s
_LOOP_ANSWER_S = 2.0
# audit records waiting for the loop to log them (a flood beyond this drops the oldest)
_AUDIT_QUEUE = 1024

# The shutdown budget: the longest a stop (SIGTERM) takes from the request to the
# process's exit, s. The service manager's TimeoutStopSec= must be at least
# SHUTDOWN_BUDGET_S (systemd/reflexd.service), or it kills the daemon while it
# still closes the log.
#: the stop ramp to the hold, with margin (``supervisor.stop_ramp_s``, 0.2 s by
#: default; a longer ramp needs a longer ``TimeoutStopSec=`` too)
STOP_RAMP_ALLOWANCE_S = 1.0
#: ``arm.close()``: the Touch waits up to two stall timeouts (2 x 0.05 s by
#: default) for its servo callback, then stops libHD's scheduler
ARM_CLOSE_S = 0.2
#: the control socket's thread, joined by ``ControlSocketServer.stop``
SERVER_STOP_S = 5.0
#: ``emg.close()``: the MYO's BLE link thread disconnects and is joined for up to
#: this long (``MyoLink.join``'s default)
EMG_CLOSE_S = 10.0
#: ``Logger.close``: the rest of the log handed off and the writer's summary ...
LOG_CLOSE_S = 5.0
#: ... and the grace between its SIGTERM and SIGKILL when it overruns
LOG_KILL_GRACE_S = 2.0
#: their sum, 23.2 s
SHUTDOWN_BUDGET_S = (STOP_RAMP_ALLOWANCE_S + ARM_CLOSE_S + SERVER_STOP_S + EMG_CLOSE_S
                     + LOG_CLOSE_S + LOG_KILL_GRACE_S)

#: why a task stops by itself: the end of its reference ...
TASK_DONE = "task done"
#: ... or ``run.duration_s`` (every other reason of a RUNNING -> STOPPING transition
#: is a stop from outside: a request, a signal, the log)
DURATION_REACHED = "duration reached"
#: what a refused task's message says where the Python API says ``pass extrapolate=True``:
#: a run, a ``[task]`` and a socket ``task`` have no such option
RUN_NEVER_EXTRAPOLATES = "a run never extrapolates (reflexd generalize --extrapolate shows such a path)"
#: the reason of the ESTOP transition an ``estop`` request makes
ESTOP_REQUESTED = "estop requested over the control socket"
#: the ``/events`` reasons of a serving daemon's tasks (:meth:`Runner._start_task`)
TASK_STARTED = "task started"
TASK_ENDED = "task ended"
TASK_NOT_STARTED = "queued task not started"


@dataclass(frozen=True)
class ScriptedTask:
    """A task a :class:`TaskScript` starts: the plan's inputs as a ``task started``
    event records them (m; ``strategy`` the number the skill's map resolved).

    ``tick`` is the count of ticks run when it starts (``tick`` ticks have run; its
    first tick is the next). ``skill`` is the skill it is generalised from, whatever
    the current skill is (the one the log names by its hash). ``pick_place``: the
    task is a pick and place (the socket's ``"pick_place": true``)."""

    tick: int
    skill: Skill
    start_m: tuple[float, float, float]
    goal_m: tuple[float, float, float]
    obstacle_m: tuple[float, float, float] | None
    strategy: float | None
    pick_place: bool = False


@dataclass(frozen=True)
class ScriptedLoad:
    """A skill file a :class:`TaskScript` loads once ``tick`` ticks have run, as a
    ``load`` request would (its EMG filter too)."""

    tick: int
    path: Path


@dataclass(frozen=True)
class ScriptedRequest:
    """A ``stop``, ``estop`` or ``reset`` a :class:`TaskScript` applies once ``tick``
    ticks have run, as the socket's request would."""

    tick: int
    command: str

    def __post_init__(self) -> None:
        if self.command not in ("stop", "estop", "reset"):
            raise ValueError(f"ScriptedRequest: command {self.command!r} is not stop, estop or reset")


#: what a :class:`TaskScript` holds
_Step = ScriptedTask | ScriptedLoad | ScriptedRequest | ScriptedObstacle


class TaskScript:
    """The requests of a serving :class:`Runner` from a script instead of the control
    socket (replay: the tasks, loads and stops of a served log, at their logged ticks).

    The Runner consults it between ticks, where it takes the socket's requests, in
    the socket's order: a ``stop``, an ``estop`` or an obstacle
    (:class:`~reflexd.daemon.loop.react.ScriptedObstacle`) at its tick whatever the
    state; then a load or a task once its tick has come and the daemon is IDLE with
    no task pending (one that comes while another task still runs waits, as a client
    would have had to, and the loads and tasks after it wait behind it); then a
    ``reset`` at its tick. A request never waits behind a load or task. A task whose
    plan fails is skipped with a warning in the journal. A script of obstacles alone
    also serves a configured run (its replay).
    """

    def __init__(self, steps: Iterable[_Step]) -> None:
        ordered = sorted(steps, key=lambda step: step.tick)
        # an obstacle comes at its tick whatever the state, as a stop does; one placed
        # on the task's reference comes when that reference has stepped so far
        self._urgent = deque(s for s in ordered if (isinstance(s, ScriptedObstacle) and not s.on_reference)
                             or (isinstance(s, ScriptedRequest) and s.command != "reset"))
        self._on_reference = deque(s for s in ordered if isinstance(s, ScriptedObstacle) and s.on_reference)
        self._planned = deque(s for s in ordered if isinstance(s, (ScriptedTask, ScriptedLoad)))
        self._reset = deque(s for s in ordered if isinstance(s, ScriptedRequest) and s.command == "reset")
        self._queues = (self._urgent, self._planned, self._reset, self._on_reference)
        self.next_tick = -1
        self._update()

    def _update(self) -> None:
        heads = [q[0].tick for q in self._queues if q and q is not self._on_reference]
        #: the tick of the earliest step left, -1 when none is (a plain int: the tick
        #: path only compares it); 0 while a step waits on the task's reference, whose
        #: tick the run's does not tell
        self.next_tick = 0 if self._on_reference else (min(heads) if heads else -1)

    def __len__(self) -> int:
        return sum(len(q) for q in self._queues)

    def steps(self) -> list[_Step]:
        """The steps left, by tick."""
        return sorted((s for q in self._queues for s in q), key=lambda step: step.tick)

    def take(self, ticks: int, idle: bool, reference_tick: int | None = None) -> _Step | None:
        """The next step due once ``ticks`` ticks have run (``idle``: the daemon is IDLE
        with no task pending, as a load or task needs; ``reference_tick``: the ticks the
        running task's reference has stepped, None while no reference runs), or None."""
        for q in self._queues:
            if q is self._on_reference:
                due = q and reference_tick is not None and q[0].tick <= reference_tick
            else:
                due = q and q[0].tick <= ticks and (idle or q is not self._planned)
            if due:
                step = q.popleft()
                self._update()
                return step
        return None


@dataclass
class RunResult:
    """How a run ended.

    Attributes:
        state: the supervisor's final state.
        reason: why it ended (task done, duration, stop request, the fault's reason).
        ticks: ticks run; missed: deadlines missed; log_drops: log records dropped.
        log_files: the MCAP files written.
        log_error: why the log stopped before the run's end (the writer died, the disk
            was full, the free space fell below ``run.log_min_free_mb``), else ``""``.
        timing: the pacer's :meth:`~reflexd.daemon.loop.clock.Pacer.stats`, plus
            ``tick_cost_p50_ns``/``_p99_ns``/``_p999_ns``/``_max_ns``/``_mean_ns``
            (wake-up to the end of the tick's housekeeping, over the latest
            ``tick_cost_samples`` ticks), ``loop_wall_ns`` (wall time from the
            pacer's start to the loop's end) and ``realtime`` (step name ->
            ``{"status", "detail"}``, empty for lockstep runs).
    """

    state: State
    reason: str
    ticks: int
    missed: int
    log_drops: int
    log_files: list[Path]
    timing: dict[str, Any] = field(default_factory=dict)
    log_error: str = ""

    @property
    def failed(self) -> bool:
        return self.state in (State.FAULT, State.ESTOP)


def resolve_strategy(value: str | float | None, strategy_map: dict[str, float]) -> float | None:
    """``task.strategy`` as a number (:func:`reflexd.skills.generalize.strategy_value`)."""
    if value is None:
        return None
    try:
        return strategy_value(value, strategy_map)
    except ValueError as e:
        raise ValueError(f"task.strategy: {e}") from None


def skill_attachment_name(sha256: str) -> str:
    """The log attachment of a skill loaded over the socket: ``skills/<sha256>.json``
    (the run's own skill keeps its file name)."""
    return f"skills/{sha256}.json"


def _audit_args(args: Any) -> str:
    """A request's key arguments for the journal: `` {'path': '/s.json'}``, or nothing."""
    return f" {dict(args)}" if args else ""


@dataclass
class _Plan:
    """A task generalised from a skill, ready to follow, with what reproduces it: the
    skill's hash and the inputs of :func:`~reflexd.skills.generalize.generalize` (m;
    ``strategy`` the resolved number)."""

    generalization: Generalized
    reference: Reference
    skill_sha256: str
    start_m: np.ndarray
    goal_m: np.ndarray
    obstacle_m: np.ndarray | None
    strategy: float | None
    pick_place: bool = False
    skill: Skill | None = None
    scene: bytes = b""  # the task's 3D scene for the log (made where the plan is, off the control thread)

    def started_detail(self, ticks: int) -> dict[str, str]:
        """The ``task started`` event's detail: the floats as JSON (``repr``: they read
        back bit for bit), ``"none"`` for no obstacle or strategy, and ``tick``, the
        ticks run when the task starts."""
        def floats(a: np.ndarray | None) -> str:
            return "none" if a is None else json.dumps([float(v) for v in a])

        return {"skill_sha256": self.skill_sha256, "start_m": floats(self.start_m),
                "goal_m": floats(self.goal_m), "obstacle_m": floats(self.obstacle_m),
                "strategy": "none" if self.strategy is None else repr(float(self.strategy)),
                "tick": str(ticks), "ticks_planned": str(self.reference.n_ticks),
                "pick_place": str(self.pick_place).lower()}


@dataclass
class _Run:
    """The parts of one run and the loop's bookkeeping (built by ``_build``)."""

    arm: Arm
    emg: Emg | None
    tick: Tick
    supervisor: Supervisor
    pacer: Pacer
    clock: Any
    logger: Logger | None
    notifier: Notifier
    realtime: bool
    device_arm: bool
    max_ticks: int | None
    hold_ticks: int = 0  # ``run.hold_s`` in ticks: how long the task's end is held
    done_at: int | None = None  # the tick count at which the current task was first done
    server: ControlSocketServer | None = None
    rt_report: RealtimeReport | None = None
    ticks: int = 0
    ticks_at_start: int = 0
    in_task: bool = False  # a serving daemon's task started and not yet ended
    reason: str | None = None
    last_state: State | None = None
    status_state: State | None = None
    emg_up: bool = True
    emg_status: dict[str, Any] | None = None
    costs: array = field(default_factory=lambda: array("q", bytes(8 * _COST_RING)))
    loop_t0_ns: int = 0
    loop_t1_ns: int = 0
    log_stopped: bool = False
    grip: Any = None  # the gripper's pick-and-place machine (gripper_setup), or None


class Runner:
    """One run of the daemon on a :class:`~reflexd.daemon.config.root.Config`.

    Construct (no I/O), then :meth:`run` (blocks until the run ends; returns a
    :class:`RunResult`). ``serve_socket=False`` runs without the control socket
    (tests, batch runs). ``emg_activation`` sets the simulated armband's
    activation: a constant, or a profile ``(times_s, values)`` over the run (the
    demo plays the skill's stiffness back as the operator's muscle activity;
    the sim EMG backend only). ``arm`` / ``emg`` replace the backends that
    ``run.arm`` / ``run.emg`` name (replay, tests): constructed, not opened;
    the run opens and closes them. ``emg`` needs ``run.emg`` other than
    ``"none"``. ``script`` (a serving daemon only) feeds it tasks, loads and stops
    from a :class:`TaskScript` (replay) besides the socket's. ``gripper_link``
    replaces the configured gripper's link (a replay's
    :class:`~reflexd.daemon.loop.gripper_replay.ReplayLink`; ``gripper.backend``
    still says there is a gripper).
    """

    def __init__(self, config: Config, *, serve_socket: bool = True, serve: bool = False,
                 emg_activation: float | tuple[np.ndarray, np.ndarray] | None = None,
                 arm: Arm | None = None, emg: Emg | None = None, script: TaskScript | None = None,
                 gripper_link: Any = None) -> None:
        self.config = config.check_for_run()
        if emg is not None and self.config.run.emg == "none":
            raise ValueError('Runner: an emg backend was given but run.emg is "none"')
        if script is not None and not serve and not all(isinstance(s, ScriptedObstacle)
                                                        for s in script.steps()):
            raise ValueError("Runner: a task script is for a serving daemon (serve=True), or holds "
                             "obstacles only")
        self._script = script
        self.serve_socket = serve_socket
        self.serve = serve
        self.emg_activation = emg_activation
        self._arm = arm
        self._emg = emg
        self._gripper_link = gripper_link  # a replay's GripperLink instead of the configured gripper's
        self._pending_task: _Plan | None = None
        self._pending_emg: tuple[Any, Any] | None = None
        self._last_p = np.zeros(3)
        self._requests: queue.Queue = queue.Queue(maxsize=64)
        self._status_lock = threading.Lock()
        self._status: dict[str, Any] = {"state": State.IDLE.value}
        self._stop_flag = False
        self._stop_reason = ""
        self._skill: Skill | None = None
        # the current skill with its hash, one tuple assigned at once: the socket's thread
        # reads the pair for a task (hashing a skill takes ~16 ms; done once per skill)
        self._skill_pair: tuple[Skill | None, str] = (None, "")
        self._skill_path = Path(str(self.config.run.skill))
        self._period_s = 1.0 / self.config.run.rate_hz
        self._latch = StopLatch(self.config.run.state_dir)
        # one set of settings for the supervisor and for the planning's workspace check
        self._supervisor_settings = supervisor_settings(self.config.supervisor)
        # the control socket's side (names resolved now: a typo fails before anything opens)
        ctl = self.config.control
        self._access = PeerAccess.resolve(ctl.allowed_users, ctl.allowed_groups) if serve_socket else None
        self._urgent: list[tuple[str, Peer, Deferred]] = []  # stop/estop, checked every tick
        self._urgent_lock = threading.Lock()
        self._audit: deque[AuditRecord] = deque(maxlen=_AUDIT_QUEUE)
        self._planner = Planner()
        self._react = ObstacleReactor(self._period_s, self._supervisor_settings)
        self._skill_bytes: bytes | None = None  # the file of the skill loaded over the socket
        #: True once the setup is done and the loop runs: an error raised by :meth:`run`
        #: before that refused the start, one after it ended a running loop (the CLI's
        #: exit statuses 2 and 1)
        self.loop_started = False

    # -- socket side (server thread) ------------------------------------------
    def _control_server(self) -> ControlSocketServer:
        ctl = self.config.control
        return ControlSocketServer(self.config.run.socket, self._handle, max_clients=ctl.max_clients,
                                   idle_timeout_s=ctl.idle_timeout_s, requests_per_s=ctl.requests_per_s,
                                   burst=ctl.burst, access=self._access, audit=self._on_audit)

    def _handle(self, command: str, args: dict[str, Any], peer: Peer) -> dict[str, Any] | Deferred:
        """The socket's handler: never blocks (status from the snapshot, the rest deferred)."""
        if command == "status":
            with self._status_lock:
                return dict(self._status)
        if command in ("load", "task"):
            return self._submit(command, args, peer)
        if command == "obstacle":  # re-planned on the reactor's worker, swapped in by the loop
            with self._status_lock:
                return self._react.submit(args, peer, self._status.get("state"))
        d = Deferred(_LOOP_ANSWER_S, f"the control loop did not answer {command!r} in time")
        if command in ("stop", "estop"):  # their own path: never refused as busy
            with self._urgent_lock:
                self._urgent.append((command, peer, d))
            return d
        try:
            self._requests.put_nowait((command, args, d))
        except queue.Full:
            raise CommandRefused("the control loop is busy; try again") from None
        return d

    def _submit(self, command: str, args: dict[str, Any], peer: Peer) -> Deferred:
        """A load or task for the planner's worker; the loop applies its result between tasks."""
        with self._status_lock:
            state = self._status.get("state")
        if not self.serve or state != State.IDLE.value:
            raise CommandRefused(f"{command!r} is accepted only between tasks of a serving daemon "
                                 f"(reflexd run --serve); it is {state}")
        if command == "task":
            self._react.check_task_allowed()
        d = self._planner.deferred(command)
        if command == "load":
            path = Path(args["path"])
            self._planner.submit(command, lambda: self._read_skill(path), peer, d)
        else:
            (skill, sha), start = self._skill_pair, self._last_p.copy()  # where the tool is
            task = dict(args) | {"start_m": start}
            self._planner.submit(command, lambda: (skill, self._plan(task, skill, sha), start), peer, d)
        return d

    def _read_skill(self, path: Path) -> tuple[Skill, Any, Path, bytes, str]:
        """On the planner's worker: the skill at ``path``, checked; the next tasks' stiffness
        comes from its EMG calibration, so one without is refused while an armband drives it."""
        data = read_skill_file(path)
        skill = loads_skill(data, str(path))
        emg_parts = None if self.config.run.emg == "none" else emg_filter_for(skill, path)
        return skill, emg_parts, path, data, skill_hash(skill)

    def _on_audit(self, rec: AuditRecord) -> None:
        """The server's audit hook (its thread): the journal now, ``/events`` from the loop."""
        how = "accepted" if rec.accepted else f"refused ({rec.outcome}: {rec.message})"
        log.info("control %s%s from uid %d pid %d gid %d: %s", rec.command, _audit_args(rec.args),
                 rec.peer.uid, rec.peer.pid, rec.peer.gid, how)
        self._audit.append(rec)

    # -- requests, on the loop thread between ticks ----------------------------
    def _apply_requests(self, now_ns: int, sup: Supervisor, logger: Logger | None = None) -> None:
        if self._urgent:  # a stop or an estop: ahead of everything else
            self._apply_urgent(now_ns, sup)
        if self._planner.ready is not None:
            self._apply_planned(now_ns, sup, logger)
        if self._audit:
            self._log_audit(now_ns, logger)
        if self._requests.empty():  # the usual tick: no exception raised and caught for nothing
            return
        while True:
            try:
                command, args, deferred = self._requests.get_nowait()
            except queue.Empty:
                return
            self._settle(deferred, self._request(command, args, now_ns, sup))

    @staticmethod
    def _settle(deferred: Deferred, outcome: dict[str, Any]) -> None:
        if "refused" in outcome:
            deferred.refuse(outcome["refused"])
        else:
            deferred.resolve(outcome.get("result", {}))

    def _apply_urgent(self, now_ns: int, sup: Supervisor) -> None:
        with self._urgent_lock:
            urgent, self._urgent = self._urgent, []
        for command, _peer, deferred in sorted(urgent, key=lambda u: u[0] != "estop"):  # estop first
            self._settle(deferred, self._request(command, {}, now_ns, sup))

    def _apply_planned(self, now_ns: int, sup: Supervisor, logger: Logger | None) -> None:
        """Swap in what the planner made, between tasks only; its Deferred settles it (a
        result whose client was already told it timed out is discarded)."""
        job = self._planner.take()
        if job is None:
            return
        if not self.serve or sup.state != State.IDLE:
            job.deferred.refuse(f"{job.kind!r} is accepted only between tasks of a serving daemon; "
                                f"it is {sup.state.value}")
            return
        if job.kind == "task":
            skill, plan, start = job.result
            if skill is not self._skill:
                job.deferred.refuse("the skill changed while the task was planned; send the task again")
            elif job.deferred.resolve({"state": sup.state.value, "queued": True,
                                       "start_m": [float(v) for v in start]}):
                self._pending_task = plan
            return
        self._apply_loaded(job, now_ns, sup, logger)

    def _apply_loaded(self, job: Job, now_ns: int, sup: Supervisor, logger: Logger | None) -> None:
        skill, emg_parts, path, data, sha = job.result
        if not job.deferred.resolve({"state": sup.state.value, "skill": str(path), "skill_sha256": sha}):
            return
        self._skill, self._pending_emg, self._skill_path, self._skill_bytes = skill, emg_parts, path, data
        self._skill_pair = (skill, sha)
        p = job.peer
        log.info("skill loaded from %s (sha256 %s) by uid %d pid %d", path, sha, p.uid, p.pid)
        self._log_loaded(logger, now_ns, path, sha, data,
                         {"uid": str(p.uid), "pid": str(p.pid), "gid": str(p.gid)})

    @staticmethod
    def _log_loaded(logger: Logger | None, now_ns: int, path: Path, sha: str, data: bytes,
                    who: dict[str, str]) -> None:
        """Attach a loaded skill's file and log its ``skill loaded`` event (stamped with
        the tick whose housekeeping swapped it in: its EMG filter serves the next tick)."""
        if logger is None:
            return
        # the file itself, under a name its hash makes unique: the tasks that follow
        # name the skill they used by that hash (their "task started" events)
        attached = logger.attach(skill_attachment_name(sha), data, now_ns)
        logger.log_event(now_ns, "info", reason="skill loaded", detail={
            "path": str(path), "skill_sha256": sha, "attachment": skill_attachment_name(sha),
            "attached": str(attached).lower(), **who})

    def _apply_script(self, r: _Run, now_ns: int) -> None:
        """The task script's steps due now (:class:`TaskScript`), applied as the socket's
        requests are: a request through :meth:`_request`, a load as ``load`` swaps its
        skill in, a task planned into the pending slot that :meth:`_advance` starts. A
        refused request, an unreadable skill or a plan that fails is logged, not raised."""
        assert self._script is not None
        sup = r.supervisor
        while (step := self._script.take(r.ticks, sup.state == State.IDLE and self._pending_task is None,
                                         self._react.reference_tick)) is not None:
            try:
                if isinstance(step, ScriptedObstacle):
                    self._react.script(now_ns, r.ticks, step)
                elif isinstance(step, ScriptedRequest):
                    outcome = self._request(step.command, {}, now_ns, sup)
                    if "refused" in outcome:
                        log.warning("scripted %s after %d ticks refused: %s", step.command, r.ticks,
                                    outcome["refused"])
                elif isinstance(step, ScriptedLoad):
                    skill, emg_parts, path, data, sha = self._read_skill(step.path)
                    self._skill, self._pending_emg, self._skill_path = skill, emg_parts, path
                    self._skill_bytes, self._skill_pair = data, (skill, sha)
                    self._log_loaded(r.logger, now_ns, path, sha, data, {"by": "task script"})
                else:
                    task = {"start_m": step.start_m, "goal_m": step.goal_m, "obstacle_m": step.obstacle_m,
                            "strategy": step.strategy, "pick_place": step.pick_place}
                    self._pending_task = self._plan(task, step.skill, skill_hash(step.skill))
            except ValueError as e:
                log.warning("scripted %s after %d ticks skipped: %s", type(step).__name__, r.ticks, e)

    def _log_audit(self, now_ns: int, logger: Logger | None) -> None:
        """The audit records into ``/events`` (a few per request: not on the usual tick)."""
        while self._audit:
            rec = self._audit.popleft()
            if logger is None:
                continue
            detail = {"command": rec.command, "outcome": rec.outcome, "uid": str(rec.peer.uid),
                      "pid": str(rec.peer.pid), "gid": str(rec.peer.gid)}
            detail |= {k: str(v) for k, v in rec.args.items()}
            if rec.message:
                detail["message"] = rec.message
            logger.log_event(now_ns, "info" if rec.accepted else "warning",
                             reason=f"control {rec.command} {'accepted' if rec.accepted else 'refused'}",
                             detail=detail)

    def _request(self, command: str, args: dict[str, Any], now_ns: int, sup: Supervisor) -> dict[str, Any]:
        """Apply one request; returns ``{"result": ...}`` or ``{"refused": reason}``."""
        if command == "stop":
            self._stop_flag, self._stop_reason = True, "stop requested"
            if self.serve and sup.state == State.IDLE:  # nothing moves: a stop ends the serving daemon
                return {"result": {"state": sup.state.value, "ending": True}}
            if sup.state in (State.FAULT, State.ESTOP):
                # the daemon ends (the loop's FAULT/ESTOP branch), so the reply says so: the
                # arm is at the supervisor's safe torque and the stop stays latched in the
                # state directory; a refusal would leave only reset (which clears the latch)
                # or a signal to end it
                return {"result": {"state": sup.state.value, "ending": True}}
            if sup.state == State.STOPPING:
                # the stop ramp is already running (a task ending, or an earlier stop): this
                # stop is what is happening, and the daemon ends once the ramp is done
                return {"result": {"state": sup.state.value, "ending": True}}
            v = sup.stop(now_ns, "stop requested over the control socket")
        elif command == "estop":
            v = sup.estop(now_ns, ESTOP_REQUESTED)
        elif command == "reset":
            if sup.state not in (State.FAULT, State.ESTOP) and self._react.clear_stop():
                return {"result": {"state": sup.state.value, "cleared": "the stop for an obstacle"}}
            v = sup.reset(now_ns)
            if v:
                self._latch.clear()
                self._react.clear_stop()
        else:  # load and task go through the planner (_submit), never this queue
            return {"refused": f"{command!r} cannot be applied here"}
        return {"result": {"state": sup.state.value}} if v else {"refused": v.reason}

    def _plan(self, task: dict[str, Any], skill: Skill | None = None, sha: str = "") -> _Plan:
        """Generalise ``skill`` (default: the current one) to a task (start_m, goal_m,
        obstacle_m, strategy); ``sha``, the skill's hash, is kept with the plan for its
        ``task started`` event (given by the caller, which knows it: hashing is slow).

        Raises:
            ValueError: the task cannot be generalised, or its whole reference does not stay
                inside the supervisor's workspace
                (:class:`~reflexd.daemon.safety.workspace.OutsideWorkspace`, naming the first
                point out); nothing has changed.
        """
        skill = self._skill if skill is None else skill
        assert skill is not None
        start = np.array(task["start_m"] if task.get("start_m") is not None else skill.ordinary.start,
                         dtype=float)
        goal = np.array(task["goal_m"] if task.get("goal_m") is not None else skill.ordinary.goal,
                        dtype=float)
        obstacle = None if task.get("obstacle_m") is None else np.array(task["obstacle_m"], dtype=float)
        strategy = resolve_strategy(task.get("strategy"), skill.strategy_map)
        pick_place = bool(task.get("pick_place", False))
        if pick_place and not self.config.gripper.enabled:
            raise ValueError('pick_place: needs a gripper (gripper.backend "sim" or "dynamixel", '
                             'reflexd run --gripper)')
        try:
            g = generalize(skill, start, goal, obstacle, strategy, dt_s=self._period_s)
        except GeneralizationError as e:  # its remedy in a run's terms: no extrapolate=True here
            raise GeneralizationError(e.describe(why_not=RUN_NEVER_EXTRAPOLATES)) from None
        check_reference_inside(g.t_s, g.x, self._supervisor_settings)
        pos, stiff = reference_steppers(skill, g)
        sim_obstacles = self.config.sim.obstacles_m if self.config.run.arm == "sim" else ()
        scene = task_document(skill.board_size_m, skill.obstacle_size_m, start, goal, obstacle, g.x,
                              other_obstacles_m=sim_obstacles or ())
        return _Plan(g, Reference(pos, stiff, g.t_s.shape[0]), sha, start, goal, obstacle, strategy,
                     pick_place, skill, scene)

    def _react_follow(self, plan: _Plan) -> None:
        """The obstacle reactor learns what the task that starts was planned from."""
        assert plan.skill is not None
        self._react.follow(plan.reference, plan.skill,
                           PlannedTask.from_generalized(plan.generalization, plan.obstacle_m, plan.strategy))

    def _configured_task(self, start_m: Any = None) -> _Plan:
        task = self.config.task
        return self._plan({"start_m": task.start_m if start_m is None else start_m, "goal_m": task.goal_m,
                           "obstacle_m": task.obstacle_m, "strategy": task.strategy,
                           "pick_place": task.pick_place})

    def _request_stop(self, signum: int, _frame: object) -> None:
        self._stop_flag = True
        self._stop_reason = f"signal {signal.Signals(signum).name}"

    # -- lifecycle -------------------------------------------------------------
    def run(self) -> RunResult:
        """Run until the end (module docstring)."""
        # SIGTERM / SIGINT ask for a clean stop from the very start (a stop
        # during setup ends the run at its first tick, with the ramp)
        if threading.current_thread() is not threading.main_thread():
            return self._run()
        old_term = signal.signal(signal.SIGTERM, self._request_stop)
        old_int = signal.signal(signal.SIGINT, self._request_stop)
        try:
            return self._run()
        finally:
            signal.signal(signal.SIGTERM, old_term)
            signal.signal(signal.SIGINT, old_int)

    def _run(self) -> RunResult:
        # first of all: a second run on this state directory stops here, having touched no file
        with InstanceLock(self._latch.state_dir):
            return self._run_locked()

    def _run_locked(self) -> RunResult:
        held = self._latch.read()
        if held is not None:  # before anything is built, let alone opened
            raise StopLatched(held, self._latch.state_dir)
        self._skill = load_skill(self._skill_path)
        self._skill_pair = (self._skill, skill_hash(self._skill))
        plan = self._configured_task()
        r = self._build(plan.generalization)
        try:
            self._open(r, plan)
            self.loop_started = True
            self._loop(r)
        finally:
            self._close(r)
        return self._result(r)

    def _latch_stop(self, sup: Supervisor) -> None:
        """Record the supervisor's FAULT or ESTOP in the state directory. A failure to
        write it is logged, never raised: the stop itself holds in this process."""
        try:
            self._latch.record(sup.state.value, sup.fault_reason or sup.state.value)
        except OSError as e:
            log.error("could not latch the %s in %s (%s): a restart would not know of it",
                      sup.state.value, self._latch.path, e.strerror or e)

    def _build(self, g: Generalized) -> _Run:
        """Every part of the run, constructed (no device opened). The log's target is
        checked first (refused before anything is built) and the log started last."""
        cfg, run = self.config, self.config.run
        assert self._skill is not None
        if run.log is not None:
            check_log_target(run.log, overwrite=run.log_overwrite, inputs=(self._skill_path,))
        obstacle = None if cfg.task.obstacle_m is None else np.array(cfg.task.obstacle_m)
        arm = self._arm if self._arm is not None else build_arm(cfg, g.x[0], obstacle)
        emg, emg_input = None, None
        if run.emg != "none":
            emg = self._emg if self._emg is not None else build_emg(cfg, self.emg_activation)
            emg_input = EmgInput(emg, *emg_filter_for(self._skill, self._skill_path))
        law = TdeImpedanceLaw(arm.model, cfg.controller.gains(), arm.limits.tau_max_nm, self._period_s,
                              delay_ticks=int(arm.command_delay_ticks))
        sup = Supervisor(self._supervisor_settings, arm.limits)
        # the wall clock paces the loop, or the arm's servo loop does (both CLOCK_MONOTONIC)
        realtime = run.clock in (ClockKind.REALTIME, ClockKind.DEVICE)
        tick = Tick(arm, law, sup, joint_reference=JointReference(arm.model), emg=emg_input,
                    realtime=realtime, hold_between_tasks=self.serve)
        grip = build_pick_place(cfg, arm, sup, tick, link=self._gripper_link)
        clock = make_clock(run, arm)
        r = _Run(arm=arm, emg=emg, tick=tick, supervisor=sup,
                 pacer=Pacer(clock, int(round(self._period_s * 1e9))), clock=clock, logger=None,
                 notifier=Notifier.from_env(), realtime=realtime,
                 # an arm sampling on its own thread is a device: where the operator left
                 # it, holding its last command between servo ticks
                 device_arm=realtime and arm.time_base is TimeBase.MONOTONIC,
                 max_ticks=None if run.duration_s is None else int(round(run.duration_s * run.rate_hz)),
                 hold_ticks=int(round(run.hold_s * run.rate_hz)))
        r.grip = grip
        # last: nothing after it can fail and leave a writer behind
        scene = SceneGeometry.from_model(arm.model) if hasattr(arm.model, "kernel_constants") else None
        r.logger = self._start_log(realtime, scene)
        return r

    def _start_log(self, realtime: bool, scene: SceneGeometry | None = None) -> Logger | None:
        """The log (None without ``run.log``): its limits per
        :meth:`~reflexd.daemon.config.sections.RunConfig.log_limits` (a serving daemon
        rotates, keeps a bounded history and a free-space floor by default); an existing
        log is replaced only with ``run.log_overwrite`` (checked before, in ``_build``)."""
        run = self.config.run
        if run.log is None:
            return None
        assert self._skill is not None
        limits = run.log_limits(self.serve)
        lg = Logger.start(
            run.log, self.config.to_toml(),
            {"skill_sha256": self._skill_pair[1], "arm": run.arm, "emg": run.emg,
             "clock": run.clock.value, "serve": str(self.serve).lower()},
            {self._skill_path.name: self._skill_path.read_bytes()},
            rotate_bytes=limits.rotate_bytes, rotate_s=limits.rotate_s,
            retain_bytes=limits.retain_bytes, min_free_bytes=limits.min_free_bytes,
            overwrite=run.log_overwrite, make_parents=True,
            # lockstep runs as fast as the writer keeps up: wait rather than drop
            block_when_full=not realtime,
            # a loop pinned to a CPU keeps it to itself: the writer runs on the others
            writer_cpus=other_cpus(loop_cpu(run.realtime_cpu)) if realtime else None, scene=scene,
            live=self.config.live.host_port)
        if lg.live_address is not None:  # a warning: shown by default, and the server has no authentication
            log.warning("live view on ws://%s (Foxglove: Open connection, Foxglove WebSocket); it has no "
                        "authentication: whoever reaches the port sees the run", lg.live_address)
        return lg

    def _open(self, r: _Run, plan: _Plan) -> None:
        """Open the devices in a safe order and start the loop's clock (module docstring)."""
        run = self.config.run
        if r.emg is not None:
            r.emg.open()
        r.arm.open()
        if r.grip is not None:
            r.grip.open()  # after the arm: a simulated gripper lives in the arm's world
        # where a served task starts until the first tick says otherwise (a task may
        # arrive as soon as the socket listens)
        self._last_p[:] = r.arm.read().p_board_tool_m
        if r.device_arm:
            hold_gravity(r.arm, r.arm.limits.tau_max_nm * 0.999)
            if not self.serve:
                # the plan was checked before any device opened; now it starts at the tool
                p_tool = r.arm.read().p_board_tool_m.copy()
                log.info("the task starts at the tool's position (%.1f, %.1f, %.1f) mm", *(p_tool * 1e3))
                plan = self._configured_task(start_m=p_tool)
        self._react.bind(r.tick, r.supervisor, r.logger, realtime=r.realtime,
                         on_stop=lambda reason: setattr(r, "reason", reason))
        if not self.serve:  # a serving daemon starts with no reference: a passive, held tick
            self._follow(r, plan)
            self._react_follow(plan)
        if self.serve_socket:
            r.server = self._control_server()
            r.server.start()
        if r.realtime:
            r.rt_report = apply_realtime(RealtimePolicy(fifo_priority=run.realtime_fifo_priority,
                                                        lock_memory=run.lock_memory,
                                                        cpu=loop_cpu(run.realtime_cpu),
                                                        idle_poll=run.idle_poll))
            r.rt_report.log(log)
            if r.rt_report.step("sched_fifo").applied:
                # the threads sharing the interpreter lock run just below the loop (gil_ceiling)
                gil_ceiling.set_loop_priority(run.realtime_fifo_priority)
                if r.server is not None:
                    gil_ceiling.join(r.server.thread_native_id)
        if r.device_arm:
            # the setup above (the GC freeze above all) may have held the GIL for tens
            # of ms, so the device thread's latest sample is old: start on a fresh one
            wait_fresh(r.arm, r.clock, int(round(self.config.supervisor.arm_stale_ms * 1e6)),
                       hold_nm=r.arm.limits.tau_max_nm * 0.999)
        # paced by the arm's servo loop, the deadlines fall half a period before its
        # ticks: a tick whose sample reached the loop late still serves its own
        # deadline, not the next one
        period_ns = r.pacer.period_ns
        r.pacer.start(r.arm.read().stamp_ns - period_ns // 2 if run.clock == ClockKind.DEVICE else None)
        r.loop_t0_ns = time.perf_counter_ns()
        t0 = r.clock.now_ns()
        if not self.serve:
            self._log_scene(r, plan, t0)
            r.tick.start(t0)  # armed and RUNNING from the first tick
        elif r.tick.emg is not None:
            r.tick.emg.start(t0)  # IDLE: the supervisor stays unarmed until a task comes
        r.last_state = r.supervisor.state
        r.notifier.ready(f"serving {self._skill_path.name}, IDLE until a task comes" if self.serve
                         else f"running {self._skill_path.name}")

    def _loop(self, r: _Run) -> None:
        pacer, tick = r.pacer, r.tick
        now = r.clock.now_ns()
        while True:
            in_tick = False
            try:
                timing = pacer.wait()
                now = timing.now_ns
                c0 = time.perf_counter_ns()
                in_tick = True
                rec = tick.step(now, timing.k, timing.lateness_ns, pacer.missed_ticks)
                in_tick = False
                r.ticks += 1
                self._last_p[:] = rec.state.p_board_tool_m
                self._housekeeping(r, rec)
                r.costs[(r.ticks - 1) % _COST_RING] = time.perf_counter_ns() - c0
                if not self._advance(r, rec):
                    return
            except Exception as exc:
                # outside the tick too (a stalled servo clock, the log, a request): the
                # safe torque first, then the exception (the tick commands its own)
                if not in_tick:
                    tick.fail(now, exc)
                raise

    def _housekeeping(self, r: _Run, rec: TickRecord) -> None:
        """Between ticks: the log hand-off, socket requests, status, EMG link, watchdog."""
        now, sup = rec.stamp_ns, r.supervisor
        if r.logger is not None:
            r.logger.put(rec)
            if (self.config.run.log_required and r.ticks % _WRITER_CHECK_TICKS == 0 and not r.log_stopped
                    and (why := r.logger.problem()) is not None):
                # the task stops (a serving daemon ends at IDLE too): what moves must be logged
                r.log_stopped = True
                if sup.state == State.RUNNING:
                    sup.stop(now, f"logging is required and the log stopped: {why}")
                self._stop_flag, self._stop_reason = True, f"the log stopped: {why}"
        self._apply_requests(now, sup, r.logger)
        if self._script is not None and 0 <= self._script.next_tick <= r.ticks:
            self._apply_script(r, now)
        if self._react.busy:
            self._react.service(now, r.ticks)
        if self._pending_emg is not None and r.tick.emg is not None:  # a skill loaded between tasks
            r.tick.emg.use(*self._pending_emg)
            self._pending_emg = None
        if sup.state != r.last_state:
            r.notifier.status(sup.state.value)
            r.last_state = sup.state
            if sup.state in (State.FAULT, State.ESTOP):
                self._latch_stop(sup)
        if r.emg is not None and r.ticks % _HOUSEKEEPING_TICKS == 0:
            r.emg_up, r.emg_status = self._note_emg_link(now, r.emg, r.emg_up, r.logger)
        if r.ticks % _HOUSEKEEPING_TICKS == 0 or sup.state != r.status_state:
            r.status_state = sup.state
            self._publish_status(r, rec)
        if sup.state in (State.RUNNING, State.STOPPING, State.IDLE):
            r.notifier.watchdog_if_due(time.monotonic())
        if r.grip is not None:
            r.grip.service(now, rec, r.logger)

    def _publish_status(self, r: _Run, rec: TickRecord) -> None:
        """The socket's status snapshot (a dict and a lock: not every tick)."""
        status = {"state": r.supervisor.state.value, "tick": r.ticks, "missed": r.pacer.missed_ticks,
                  "tracking_error_mm":
                      float(np.linalg.norm(rec.state.p_board_tool_m - rec.reference[0]) * 1e3),
                  "stiffness": rec.stiffness, "fault": r.supervisor.fault_reason or ""}
        if r.emg_status is not None:
            status["emg"] = r.emg_status
        status |= self._react.status()
        with self._status_lock:
            self._status = status

    @staticmethod
    def _note_emg_link(now_ns: int, emg: Emg, was_up: bool,
                       logger: Logger | None) -> tuple[bool, dict[str, Any]]:
        """Log a change of the EMG link (lost, back) as an /events warning; returns
        whether it is up and the link's status for the socket."""
        st = emg.status()
        summary = {"connected": st.connected, "battery_pct": st.battery_pct,
                   "received_samples": st.received_samples, "lost_samples": st.lost_samples}
        if st.connected == was_up:
            return was_up, summary
        what = "back" if st.connected else "lost"
        log.warning("EMG link %s (%s): %d samples received, %d lost", what, emg.name,
                    st.received_samples, st.lost_samples)
        if logger is not None:
            logger.log_event(now_ns, "warning", reason=f"EMG link {what}", detail={
                "device": emg.name, "connected": str(st.connected).lower(),
                "received_samples": str(st.received_samples), "lost_samples": str(st.lost_samples),
                "reconnects": str(st.reconnects), "disconnects": str(st.disconnects)})
        return st.connected, summary

    def _advance(self, r: _Run, rec: TickRecord) -> bool:
        """The run/serve state machine after a tick; False ends the loop."""
        sup, now = r.supervisor, rec.stamp_ns
        if sup.state == State.RUNNING:
            reference = r.tick.reference
            if self._stop_flag:
                r.reason = self._stop_reason
            elif r.max_ticks is not None and r.ticks >= r.max_ticks:
                r.reason = DURATION_REACHED
            elif self._held_after_task(r, reference):
                r.reason = TASK_DONE
            else:
                return True
            sup.stop(now, r.reason)
        elif sup.state == State.IDLE:
            if r.in_task:
                self._end_task(r, now, r.reason or self._stop_reason or "stopped")
            if not self.serve:
                return False
            if self._stop_flag:  # a serving daemon ends on the stop, not on its last task's end
                r.reason = self._stop_reason
                return False
            if self._pending_task is not None:  # the next task of a serving daemon
                plan, self._pending_task = self._pending_task, None
                self._start_task(r, plan, now)
        elif sup.state in (State.FAULT, State.ESTOP):
            r.reason = sup.fault_reason or sup.state.value
            if r.in_task:
                self._end_task(r, now, r.reason)
            # hold the safe command until the ramp is done, then end the run; a serving
            # daemon stays up on it (zero torque, latched) until a reset or a stop
            if self._stop_flag or (not self.serve and not rec.tau_nm.any()):
                return False
        return True

    def _start_task(self, r: _Run, plan: _Plan, now_ns: int) -> None:
        """Start a serving daemon's queued task, or leave it unstarted (IDLE, holding)
        when the supervisor refuses to arm or start: then a ``queued task not started``
        warning says why (its client was told ``queued`` already), and a start refused
        after the arm is disarmed again. A started task is followed from the next tick
        and logged as ``task started`` with what reproduces its plan
        (:meth:`_Plan.started_detail`); once per task, so its allocations are no
        concern of the tick path."""
        sup, logger = r.supervisor, r.logger
        v = sup.arm(now_ns)
        if v:
            v = sup.start(now_ns)
            if not v and sup.state == State.ARMED:
                sup.stop(now_ns, "the queued task was not started")
        if not v:
            log.warning("a queued task was not started (its client was told it was queued): %s", v.reason)
            if logger is not None:
                logger.log_event(now_ns, "warning", reason=TASK_NOT_STARTED, detail={
                    "why": v.reason, "queued": "true", "skill_sha256": plan.skill_sha256,
                    "tick": str(r.ticks),
                    "note": "the client was told the task was queued; it did not start"})
            return
        self._follow(r, plan)
        self._react_follow(plan)
        self._log_scene(r, plan, now_ns)
        r.ticks_at_start = r.ticks
        r.done_at = None
        r.reason = None
        r.in_task = True
        if logger is not None:
            logger.log_event(now_ns, "info", reason=TASK_STARTED, detail=plan.started_detail(r.ticks))

    def _held_after_task(self, r: _Run, reference: Reference | None) -> bool:
        """The task is done and its end has been held ``run.hold_s`` (0 by default: the
        tick it is done). ``run.duration_s`` is only an upper bound (checked before), so
        a run never outlasts its task by more than the hold asked for."""
        if r.done_at is None:
            if not self._task_done(r, reference):
                return False
            r.done_at = r.ticks
        return r.ticks - r.done_at >= r.hold_ticks

    @staticmethod
    def _task_done(r: _Run, reference: Reference | None) -> bool:
        """The task has used up its reference; a pick and place once the object is placed."""
        if r.grip is not None and (r.grip.active or r.grip.finished):
            return bool(r.grip.finished)
        return reference is not None and reference.finished(r.ticks - r.ticks_at_start)

    @staticmethod
    def _follow(r: _Run, plan: _Plan) -> None:
        """Follow a task's reference, or hand a pick and place to the gripper's machine
        (which holds the start while the jaw closes)."""
        if plan.pick_place and r.grip is not None:
            g = plan.generalization
            r.grip.begin(plan.reference, g.x[0], g.x[-1], (float(g.stiffness[0]), float(g.stiffness[-1])))
            return
        if r.grip is not None:
            r.grip.stand_aside()
        r.tick.follow(plan.reference)

    @staticmethod
    def _log_scene(r: _Run, plan: _Plan, now_ns: int) -> None:
        """The task's 3D scene to the log's writer, once per task, on the reliable path
        (its bytes were made with the plan, off the control thread when served)."""
        if r.logger is not None and plan.scene:
            r.logger.attach(TASK_ATTACHMENT, plan.scene, now_ns)

    def _end_task(self, r: _Run, now_ns: int, reason: str) -> None:
        """A serving daemon's task is over (back in IDLE, or in FAULT or ESTOP): a
        ``task ended`` event with its reason and the ticks it ran."""
        r.in_task = False
        if r.logger is not None:
            r.logger.log_event(now_ns, "info", reason=TASK_ENDED, detail={
                "why": reason, "state": r.supervisor.state.value, "tick": str(r.ticks),
                "ticks_run": str(r.ticks - r.ticks_at_start)})

    def _close(self, r: _Run) -> None:
        """Shut down, the torque zeroed first (``arm.close`` commands zero)."""
        r.loop_t1_ns = time.perf_counter_ns()
        try:
            r.arm.close()
        finally:
            if r.grip is not None:
                r.grip.close()
            if r.supervisor.state in (State.FAULT, State.ESTOP):
                self._latch_stop(r.supervisor)
            r.notifier.stopping("stopping")
            r.pacer.flush_overrun_log()
            if r.server is not None:
                r.server.stop(SERVER_STOP_S)
            if r.emg is not None:
                r.emg.close()
            if r.logger is not None:
                r.logger.log_events(r.supervisor.drain_events())
                r.logger.flush_tick()
                if r.loop_t0_ns == 0:  # refused or failed before the loop started: nothing to keep
                    r.logger.discard()
                else:
                    r.logger.close(LOG_CLOSE_S)
            if r.rt_report is not None:
                gil_ceiling.set_loop_priority(None)
                undo_realtime(r.rt_report)
            r.notifier.close()

    def _result(self, r: _Run) -> RunResult:
        timing: dict[str, Any] = dict(r.pacer.stats())
        n_cost = min(r.ticks, _COST_RING)
        c = np.frombuffer(r.costs, dtype=np.int64)[:n_cost]
        timing["tick_cost_samples"] = n_cost
        timing["tick_cost_mean_ns"] = float(c.mean()) if n_cost else 0.0
        timing["loop_wall_ns"] = r.loop_t1_ns - r.loop_t0_ns
        for key, q in (("p50", 50.0), ("p99", 99.0), ("p999", 99.9), ("max", 100.0)):
            timing[f"tick_cost_{key}_ns"] = int(np.percentile(c, q)) if n_cost else 0
        timing["realtime"] = {} if r.rt_report is None else {
            s.name: {"status": s.status.value, "detail": s.detail} for s in r.rt_report.steps}
        reason = r.reason if r.reason is not None else (self._stop_reason or "stopped")
        return RunResult(r.supervisor.state, reason, r.ticks, r.pacer.missed_ticks,
                         0 if r.logger is None else r.logger.drops,
                         [] if r.logger is None else r.logger.files(), timing,
                         "" if r.logger is None else (r.logger.problem() or ""))
