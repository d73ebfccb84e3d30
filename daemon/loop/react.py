"""An obstacle that appears during a task: the re-plan off the loop and the swap on it.

``reflexd obstacle X,Y,HEIGHT`` (the socket's ``obstacle`` request) or a
:class:`ScriptedObstacle` (replay) tells a running task -- a configured run or
a served task -- that an obstacle has appeared. :class:`ObstacleReactor` does
the rest, with a few hooks in the :class:`~reflexd.daemon.loop.runner.Runner`
(it never touches what the task does at its ends, so any task that follows a
generalised reference can use it):

1. *Announce* (loop thread, between ticks, once the request reaches it at tick
   k_r of the task's reference): the steppers' state is copied
   (:meth:`~reflexd.skills.zoh.DMPStepper.state`), the swap tick is
   k_s = k_r + ``margin_ticks`` (:data:`REPLAN_MARGIN_S`, 100 ms: the worker's
   latency measured in ``benchmarks/replan.py`` with room to spare), an
   ``/events`` ``obstacle announced`` records the obstacle (JSON floats, read
   back bit for bit), the strategy, k_r, k_s and who asked, and a worker
   thread starts.
2. *Re-plan* (the worker thread): :func:`~reflexd.skills.replan.replan`
   (out of reach, or the new rows from k_s and their predicted reference),
   then the daemon's own checks of the prediction: every point inside the
   supervisor's workspace (:func:`~reflexd.daemon.safety.workspace.check_reference_inside`)
   and every joint speed (the arm's inverse kinematics and Jacobian, every
   5 ms from k_s) within the supervisor's limit. It reads the steppers' tables,
   which the loop only reads. The worker shares the GIL with the loop, so while
   it runs the interpreter's switch interval is 0.2 ms
   (:data:`WORKER_SWITCH_INTERVAL_S`) instead of 5 ms: the loop waits at most
   about that long for the GIL at a wake-up.
   Why not the :class:`~reflexd.daemon.loop.planner.Planner`: its one slot is
   shared with ``load`` and ``task`` and it discards a result whose client timed
   out, while the loop must act on every re-plan (a discarded one would leave
   the arm running at the obstacle).
3. *Swap* (loop thread): in the housekeeping after the tick that leaves the
   steppers at k_s, :meth:`~reflexd.skills.zoh.DMPStepper.replace_forcing` on
   both (no allocation; the new ``Reference`` was made by the worker; the
   replaced tables are kept and freed by the next worker, since freeing
   thousands of row lists cost 0.1-0.3 ms in the tick) and an ``obstacle
   reaction`` event with k_s, the side, the clearance, the worker's latency and
   the swap's cost. From then on ``/reference`` carries the new reference.

Outcomes. Every outcome but one takes effect at k_s, whenever the worker
finished, so the tick a run stops or swaps at does not depend on the worker's
speed (a replay reproduces it). The exception changes nothing: an obstacle out
of reach leaves the path as it is (an ``obstacle out of reach`` info event, the
reply says so, as soon as the worker knows). An obstacle too close to react to in
time, one the reaction cannot clear, one the generaliser refuses, a prediction
that leaves the workspace or exceeds a joint speed, and a re-plan that is not
ready by k_s stop the task with the supervisor's stop ramp (the arm held, not
dropped, in a serving daemon), the reason beginning with
:data:`OBSTACLE_STOP_PREFIX` in the transition and in an ``obstacle stop``
warning event. Late plans: a loop paced by a clock (realtime, device) does not
wait, so a plan not ready when the steppers reach k_s stops the task (no
second re-plan: the obstacle is nearer by then, and the margin is what the
worker needs); a lockstep loop, whose time is simulated, waits for the worker
at k_s (up to :data:`~reflexd.daemon.control.protocol.PLAN_TIME_LIMIT_S`), so a
lockstep run is deterministic whatever the worker's speed. A stop for an
obstacle stays stopped until ``reset``: a serving daemon refuses ``task``
until then (the obstacle is still there; the latch is not kept across
restarts, unlike a FAULT's). A replay (:class:`ScriptedObstacle`) announces at
the logged tick with the logged k_s.

Bad requests (no running task, a re-plan already pending, a strategy name the
skill does not know, an obstacle off the board) are refused and change nothing.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from reflexd.daemon.control.protocol import PLAN_TIME_LIMIT_S, CommandRefused, Peer
from reflexd.daemon.control.server import Deferred
from reflexd.daemon.loop import gil_ceiling
from reflexd.daemon.loop.tick import Reference, Tick
from reflexd.daemon.runlog.logger import Logger
from reflexd.daemon.safety.supervisor import Supervisor
from reflexd.daemon.safety.types import State, SupervisorConfig
from reflexd.daemon.safety.workspace import check_reference_inside
from reflexd.skills.generalize import strategy_value
from reflexd.skills.replan import PlannedTask, Replan, ReplanRefused, replan
from reflexd.skills.skill import Skill
from reflexd.skills.zoh import DMPStepper

__all__ = ["DEFAULT_STRATEGY", "OBSTACLE_ANNOUNCED", "OBSTACLE_OUT_OF_REACH", "OBSTACLE_REACTION",
           "OBSTACLE_STOP", "OBSTACLE_STOP_PREFIX", "REPLAN_MARGIN_S", "ObstacleReactor", "ScriptedObstacle"]

log = logging.getLogger(__name__)

#: The share of each joint's torque limit a re-planned reference may take by the arm
#: model's inverse dynamics (:meth:`ObstacleReactor._check`); the rest is the
#: impedance's headroom.
REPLAN_TORQUE_FRACTION = 0.8
#: How far ahead of the request's tick the new rows start, s.
REPLAN_MARGIN_S = 0.1
#: The interpreter's switch interval while a re-plan runs, s (``sys.setswitchinterval``;
#: the default 5 ms is how long the loop may wait for the GIL the worker holds).
WORKER_SWITCH_INTERVAL_S = 2e-4
#: The strategy of an obstacle announced without one, for a task that has none.
DEFAULT_STRATEGY = "left-forward"
#: The ``/events`` reasons.
OBSTACLE_ANNOUNCED = "obstacle announced"
OBSTACLE_REACTION = "obstacle reaction"
OBSTACLE_OUT_OF_REACH = "obstacle out of reach"
OBSTACLE_STOP = "obstacle stop"
#: Every stop for an obstacle has a reason that begins so (replay tells it from a stop request).
OBSTACLE_STOP_PREFIX = "obstacle: "


@dataclass(frozen=True)
class ScriptedObstacle:
    """An obstacle a :class:`~reflexd.daemon.loop.runner.TaskScript` announces once
    ``tick`` ticks have run, with the logged swap tick ``k_swap`` (m; ``strategy``
    the resolved number); ``late``: the run stopped because its plan was not ready
    by ``k_swap``, which the replay repeats.

    ``on_reference``: ``tick`` counts the running task's reference instead (the
    ticks its position reference has stepped), so a script can announce an
    obstacle at a point of the motion whatever came before it (the grasp of a pick
    and place takes as long as the jaw does); ``k_swap`` None: the reactor's
    margin after the announcement, as for a request."""

    tick: int
    obstacle_m: tuple[float, float, float]
    strategy: float | None
    k_swap: int | None
    late: bool = False
    on_reference: bool = False


@dataclass(eq=False)
class _Job:
    """One re-plan: its inputs, and what the worker left (``finished`` set last)."""

    reference: Reference
    skill: Skill
    task: PlannedTask
    k_request: int
    k_swap: int
    obstacle: tuple[float, float, float]
    strategy: float
    deferred: Deferred | None
    ticks: int
    t0_ns: int = field(default_factory=time.perf_counter_ns)
    result: Replan | None = None
    new_reference: Reference | None = None
    error: tuple[str, str] | None = None
    late: bool = False
    latency_ns: int = 0
    finished: threading.Event = field(default_factory=threading.Event)


def _floats(v: Any) -> str:
    return json.dumps([float(x) for x in v])


class ObstacleReactor:
    """Obstacles announced during a task (module docstring).

    Args:
        period_s: the loop's period (the reference's dt).
        settings: the supervisor's settings (the workspace and speed limits checked).
        margin_s: k_s - k_r, s (at least one tick).

    Threads: :meth:`submit` on the socket's thread; the re-plan on a worker of its
    own; everything else on the loop thread.
    """

    def __init__(self, period_s: float, settings: SupervisorConfig, *,
                 margin_s: float = REPLAN_MARGIN_S) -> None:
        self.period_s = float(period_s)
        self.settings = settings
        self.margin_ticks = max(1, int(round(margin_s / self.period_s)))
        self._inbox: deque[tuple[dict[str, Any], Peer, Deferred]] = deque()
        self._job: _Job | None = None
        self._tick: Tick | None = None
        self._sup: Supervisor | None = None
        self._logger: Logger | None = None
        self._wait = True
        self._on_stop: Callable[[str], None] = lambda reason: None
        self._qd_max = np.full(3, np.inf)
        self._reference: Reference | None = None
        # jobs done with: kept until the next worker (or the next task) drops them, so
        # the tables a swap retired are freed off the control loop
        self._spent: list[_Job] = []
        self._skill: Skill | None = None
        self._task: PlannedTask | None = None
        #: the reason of the latest stop for an obstacle, until ``reset`` ("" when none)
        self.stopped = ""
        #: the last job's worker latency, ns (for the benchmark)
        self.last_latency_ns = 0

    # -- wiring (loop thread) ----------------------------------------------------
    def bind(self, tick: Tick, supervisor: Supervisor, logger: Logger | None, *, realtime: bool,
             on_stop: Callable[[str], None]) -> None:
        """The run's parts, once they exist (``on_stop(reason)`` records a stop's reason)."""
        self._tick, self._sup, self._logger, self._wait = tick, supervisor, logger, not realtime
        self._on_stop = on_stop
        qd = np.asarray(tick.arm.limits.qd_max_rad_s, dtype=float)
        if self.settings.qd_max_rad_s is not None:
            qd = np.minimum(qd, np.asarray(self.settings.qd_max_rad_s, dtype=float))
        self._qd_max = qd

    def follow(self, reference: Reference, skill: Skill, task: PlannedTask) -> None:
        """A task starts following ``reference``, planned as ``task`` from ``skill``."""
        self._reference, self._skill, self._task = reference, skill, task
        self._spent.clear()  # between tasks

    @property
    def reference_tick(self) -> int | None:
        """The ticks the running task's reference has stepped, while the task follows
        it (None otherwise: no task, or a pick and place grasping or releasing)."""
        sup, tick, ref = self._sup, self._tick, self._reference
        if (sup is None or tick is None or ref is None or sup.state != State.RUNNING
                or tick.reference is not ref):
            return None
        return getattr(ref.position, "k", None)

    @property
    def busy(self) -> bool:
        """A request waits or a re-plan is under way: :meth:`service` has work."""
        return self._job is not None or bool(self._inbox)

    def status(self) -> dict[str, Any]:
        """For the status reply: a re-plan pending, the obstacles the running task
        reacts to (its own and those announced), the stop for an obstacle."""
        sup, tick = self._sup, self._tick
        moving = (sup is not None and tick is not None and sup.state in (State.RUNNING, State.STOPPING)
                  and self._reference is not None and tick.reference is self._reference)
        task = self._task if moving else None
        obstacles = [] if task is None else [list(o) for o in task.obstacles]
        return {"replan_pending": self.busy, "obstacle_m": obstacles[-1] if obstacles else None,
                "obstacles_m": obstacles, "obstacle_stop": self.stopped}

    # -- requests --------------------------------------------------------------
    def submit(self, args: dict[str, Any], peer: Peer, state: str | None) -> Deferred:
        """The socket's ``obstacle`` (its thread): queued for the loop, answered with
        the outcome once the loop knows it.

        Raises:
            CommandRefused: no task is running, or a re-plan is pending.
        """
        if state != State.RUNNING.value:
            raise CommandRefused(f"'obstacle' needs a running task (reflexd run, or a task of reflexd run "
                                 f"--serve); the daemon is {state}")
        if self.busy:
            raise CommandRefused("a re-plan for another obstacle is pending; try again when it is answered")
        d = Deferred(PLAN_TIME_LIMIT_S, f"obstacle: no outcome within {PLAN_TIME_LIMIT_S:g} s; see "
                                        "reflexd status and the run log's /events")
        self._inbox.append((dict(args), peer, d))
        return d

    def check_task_allowed(self) -> None:
        """Raises CommandRefused while a stop for an obstacle holds (until ``reset``)."""
        if self.stopped:
            raise CommandRefused(f"stopped for an obstacle ({self.stopped}); reflexd reset first")

    def clear_stop(self) -> bool:
        """``reset`` after a stop for an obstacle: True if there was one to clear."""
        was, self.stopped = self.stopped, ""
        return bool(was)

    def script(self, now_ns: int, ticks: int, step: ScriptedObstacle) -> None:
        """A replayed announcement (:class:`ScriptedObstacle`)."""
        self.announce(now_ns, ticks, step.obstacle_m, step.strategy, {"by": "task script"}, None,
                      k_swap=step.k_swap, late=step.late)

    def service(self, now_ns: int, ticks: int) -> None:
        """Between ticks while :attr:`busy`: take requests, swap or stop at k_s."""
        while self._inbox:
            args, peer, d = self._inbox.popleft()
            who = {"uid": str(peer.uid), "pid": str(peer.pid), "gid": str(peer.gid)}
            self.announce(now_ns, ticks, args["obstacle_m"], args.get("strategy"), who, d)
        job = self._job
        if job is not None:
            self._advance(now_ns, job)

    # -- the loop's side -----------------------------------------------------------
    def _refuse(self, now_ns: int, deferred: Deferred | None, message: str, code: str = "refused") -> None:
        log.warning("obstacle refused: %s", message)
        if deferred is not None:
            deferred.refuse(message, code)
        if self._logger is not None:
            self._logger.log_event(now_ns, "warning", reason="obstacle refused", detail={"why": message})

    def _resolve_strategy(self, skill: Skill, strategy: Any) -> float:
        if strategy is None:
            task = self._task
            if task is not None and task.strategy is not None:
                return float(task.strategy)
            return strategy_value(DEFAULT_STRATEGY, skill.strategy_map)
        return strategy_value(strategy, skill.strategy_map)

    def announce(self, now_ns: int, ticks: int, obstacle_m: Any, strategy: Any, who: dict[str, str],
                 deferred: Deferred | None, *, k_swap: int | None = None, late: bool = False) -> None:
        """An obstacle for the running task (module docstring, step 1); a request the
        loop cannot take now is refused (its Deferred, a warning event)."""
        sup, tick, ref, skill, task = self._sup, self._tick, self._reference, self._skill, self._task
        if (sup is None or tick is None or sup.state != State.RUNNING or ref is None
                or tick.reference is not ref):
            return self._refuse(now_ns, deferred, "'obstacle' needs a running task; "
                                f"the daemon is {None if sup is None else sup.state.value}")
        if self._job is not None:
            return self._refuse(now_ns, deferred, "a re-plan for another obstacle is pending")
        assert skill is not None and task is not None
        pos, stiff = ref.position, ref.stiffness
        if not (isinstance(pos, DMPStepper) and isinstance(stiff, DMPStepper)):
            return self._refuse(now_ns, deferred, "this task's reference cannot be re-planned")
        obs = tuple(float(v) for v in obstacle_m)
        bx, by = skill.board_size_m
        if not (0.0 <= obs[0] <= bx and 0.0 <= obs[1] <= by):
            return self._refuse(now_ns, deferred, f"args.obstacle: ({obs[0]:.3f}, {obs[1]:.3f}) m is off the "
                                f"{bx:.2f} m x {by:.2f} m board", "bad_args")
        try:
            value = self._resolve_strategy(skill, strategy)
        except ValueError as e:
            return self._refuse(now_ns, deferred, f"args.strategy: {e}", "bad_args")
        k_r = pos.k
        k_s = k_r + self.margin_ticks if k_swap is None else int(k_swap)
        job = _Job(ref, skill, task, k_r, k_s, obs, value, deferred, ticks, late=late)
        states = (pos.state(), stiff.state())
        if self._logger is not None:
            self._logger.log_event(now_ns, "info", reason=OBSTACLE_ANNOUNCED, detail={
                "obstacle_m": _floats(obs), "strategy": repr(value), "tick": str(ticks),
                "k_request": str(k_r), "k_swap": str(k_s), "margin_ticks": str(k_s - k_r), **who})
        self._job = job
        threading.Thread(target=self._work, args=(job, states), daemon=True, name="reflexd-replan").start()
        return None

    def _advance(self, now_ns: int, job: _Job) -> None:
        """The pending job at this tick: cancelled, waited for, swapped in or stopped."""
        sup, tick = self._sup, self._tick
        assert sup is not None and tick is not None
        if sup.state != State.RUNNING or tick.reference is not job.reference:
            self._job = None
            self._spent.append(job)
            self._answer(job, {"outcome": "cancelled", "why": "the task ended before the re-plan was "
                                                              "swapped in", "k_swap": job.k_swap})
            return
        k = job.reference.position.k  # type: ignore[attr-defined]
        done = job.finished.is_set()
        if k < job.k_swap:
            if not done or job.result is None or job.result.outcome != "out_of_reach":
                return  # the swap or the stop is at k_s: the tick does not depend on the worker's speed
        elif job.late:
            done = False  # a replay of a run whose plan was late
        elif not done and self._wait:
            done = job.finished.wait(PLAN_TIME_LIMIT_S)  # lockstep: simulated time waits for the worker
        self._job = None
        self._spent.append(job)
        if not done:
            return self._stop(now_ns, job, "late", f"the re-plan was not ready by tick {job.k_swap} "
                                                   f"(the loop is at tick {k})")
        if job.error is not None:
            return self._stop(now_ns, job, *job.error)
        rp = job.result
        assert rp is not None
        if rp.outcome == "out_of_reach":
            return self._out_of_reach(now_ns, job, rp)
        if k != job.k_swap:
            return self._stop(now_ns, job, "late", f"the loop is at tick {k}, past the swap at tick "
                                                   f"{job.k_swap}")
        return self._swap(now_ns, job, rp)

    def _swap(self, now_ns: int, job: _Job, rp: Replan) -> None:
        tick = self._tick
        assert tick is not None and rp.position is not None and rp.stiffness is not None
        assert job.new_reference is not None
        c0 = time.perf_counter_ns()
        job.reference.position.replace_forcing(rp.position)  # type: ignore[attr-defined]
        job.reference.stiffness.replace_forcing(rp.stiffness)  # type: ignore[attr-defined]
        tick.reference = job.new_reference
        swap_ns = time.perf_counter_ns() - c0
        self._reference, self._task = job.new_reference, rp.task
        g = rp.generalized
        detail = {"obstacle_m": _floats(job.obstacle), "k_swap": str(job.k_swap), "tick": str(job.ticks),
                  "reaction": "none" if g is None else g.reaction,
                  "clearance_mm": f"{rp.clearance_m * 1e3:.3f}", "ticks_planned": str(rp.n_ticks),
                  "latency_ms": f"{job.latency_ns / 1e6:.3f}", "swap_us": f"{swap_ns / 1e3:.1f}",
                  "notes": "; ".join(rp.notes)}
        log.info("obstacle at %s m: the reaction is swapped in at tick %d (clearance %.1f mm)",
                 job.obstacle, job.k_swap, rp.clearance_m * 1e3)
        if self._logger is not None:
            self._logger.log_event(now_ns, "info", reason=OBSTACLE_REACTION, detail=detail)
        self._answer(job, {"outcome": "react", "k_swap": job.k_swap, "clearance_mm": rp.clearance_m * 1e3,
                           "reaction": detail["reaction"], "ticks_planned": rp.n_ticks})

    def _out_of_reach(self, now_ns: int, job: _Job, rp: Replan) -> None:
        why = "; ".join(rp.notes)
        log.info("obstacle at %s m is out of reach: %s", job.obstacle, why)
        if self._logger is not None:
            self._logger.log_event(now_ns, "info", reason=OBSTACLE_OUT_OF_REACH, detail={
                "obstacle_m": _floats(job.obstacle), "tick": str(job.ticks), "k_request": str(job.k_request),
                "clearance_mm": f"{rp.clearance_m * 1e3:.3f}", "why": why})
        self._answer(job, {"outcome": "out_of_reach", "clearance_mm": rp.clearance_m * 1e3, "why": why})

    def _stop(self, now_ns: int, job: _Job, kind: str, message: str) -> None:
        """Stop the task for the obstacle (the supervisor's ramp), the reason logged."""
        sup = self._sup
        assert sup is not None
        reason = f"{OBSTACLE_STOP_PREFIX}{kind.replace('_', ' ')}: {message}"
        log.warning("stopping for the obstacle at %s m: %s", job.obstacle, reason)
        sup.stop(now_ns, reason)
        self._on_stop(reason)
        self.stopped = reason
        if self._logger is not None:
            self._logger.log_event(now_ns, "warning", reason=OBSTACLE_STOP, detail={
                "obstacle_m": _floats(job.obstacle), "kind": kind, "why": message, "tick": str(job.ticks),
                "k_request": str(job.k_request), "k_swap": str(job.k_swap),
                "k_stop": str(job.reference.position.k)})  # type: ignore[attr-defined]
        self._answer(job, {"outcome": "stopped", "kind": kind, "why": reason, "k_swap": job.k_swap})

    @staticmethod
    def _answer(job: _Job, result: dict[str, Any]) -> None:
        if job.deferred is not None:
            job.deferred.resolve({"obstacle_m": list(job.obstacle), **result})

    # -- the worker --------------------------------------------------------------
    def _work(self, job: _Job, states: Any) -> None:
        """On the worker thread: the re-plan and its checks; ``finished`` set last."""
        gil_ceiling.join()  # it holds the loop's interpreter lock for tens of ms
        self._spent.clear()  # the earlier jobs' retired tables are freed here, off the loop
        switch = sys.getswitchinterval()
        sys.setswitchinterval(min(switch, WORKER_SWITCH_INTERVAL_S))
        try:
            ref = job.reference
            ws = (self.settings.workspace_min_board_m, self.settings.workspace_max_board_m)
            rp = replan(job.skill, job.task, ref.position, ref.stiffness, states,  # type: ignore[arg-type]
                        job.k_swap, job.obstacle, job.strategy, workspace_m=ws)
            if rp.outcome == "react":
                self._check(rp)
                job.new_reference = replace(ref, n_ticks=max(ref.n_ticks, rp.n_ticks))
            job.result = rp
        except ReplanRefused as e:
            job.error = (e.kind, str(e))
        except ValueError as e:  # the daemon's checks (workspace, speed, reach of the arm)
            job.error = ("limits", str(e))
        except Exception as e:  # a bug: the task stops, the daemon goes on
            log.error("re-planning for an obstacle failed", exc_info=True)
            job.error = ("internal", f"{type(e).__name__}: {e}")
        finally:
            sys.setswitchinterval(switch)
            job.latency_ns = time.perf_counter_ns() - job.t0_ns
            self.last_latency_ns = job.latency_ns
            job.finished.set()

    def _check(self, rp: Replan) -> None:
        """The daemon's checks of a predicted reference: the workspace, the joint
        speeds and the torque it takes (raises ValueError naming the first point out).

        The torque: the arm model's inverse dynamics M(q) q_dd + C(q, q_d) q_d + G(q)
        of the predicted joint path must stay within :data:`REPLAN_TORQUE_FRACTION` of
        each joint's limit. A reaction announced late is compressed in time (and the
        catch-up adds to it), so its accelerations can be several times those of the
        same reaction planned from the start; a reference the arm cannot follow within
        its torque would saturate the clamp and leave the path by millimetres next to
        the obstacle. Such an obstacle is one too close to react to in time: the task
        stops on the ramp instead. The rest of the limit is the impedance's headroom
        (and an unmodelled payload's weight)."""
        t = (rp.k_request + np.arange(rp.x.shape[0])) * self.period_s
        check_reference_inside(t, rp.x, self.settings)
        assert self._tick is not None
        model = self._tick.arm.model
        # from the swap on, every 5 ms: the speeds change slowly, and an IK with a solve
        # costs about 14 us a point
        stride = max(1, int(round(0.005 / self.period_s)))
        tau_max = np.asarray(self._tick.arm.limits.tau_max_nm, dtype=float) * REPLAN_TORQUE_FRACTION
        # the torque from the swap on, every tick of the catch-up's reach (the peaks are
        # short), every 5 ms after it
        first = max(0, rp.k_swap - rp.k_request)
        dense = range(first, min(rp.x.shape[0], first + int(round(0.4 / self.period_s))))
        sparse = range(dense.stop, rp.x.shape[0], stride)
        for i in (*dense, *sparse):
            q = model.ik(rp.x[i])
            J = model.jacobian(q)
            qd = np.linalg.solve(J, rp.xd[i])
            if (i - first) % stride == 0:
                over = np.abs(qd) > self._qd_max
                if over.any():
                    j = int(np.argmax(over))
                    raise ValueError(f"the re-planned reference needs joint {j + 1} at {abs(qd[j]):.3g} "
                                     f"rad/s at tick {rp.k_request + i}, above the supervisor's limit "
                                     f"{self._qd_max[j]:.3g} rad/s")
            qdd = np.linalg.solve(J, rp.xdd[i] - model.jacobian_dot(q, qd) @ qd)
            tau = model.mass_matrix(q) @ qdd + model.coriolis(q, qd) @ qd + model.gravity(q)
            over = np.abs(tau) > tau_max
            if over.any():
                j = int(np.argmax(over))
                raise ValueError(f"the re-planned reference needs joint {j + 1} at {abs(tau[j]):.3g} N m "
                                 f"at tick {rp.k_request + i}, above {REPLAN_TORQUE_FRACTION:.0%} of its "
                                 f"{tau_max[j] / REPLAN_TORQUE_FRACTION:.3g} N m limit: too late to react "
                                 "within the arm's torque")
