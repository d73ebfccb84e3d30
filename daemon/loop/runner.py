"""The control daemon's run: wire the configured arm, EMG, skill, law,
supervisor, logger, control socket and systemd notifier together and run the
fixed-rate loop until the task ends, the duration runs out, a stop arrives or
the supervisor faults.

One tick (design.md): the pacer wakes at its absolute deadline and reads now
once; arm.read(); emg.poll(now); reference step (online DMP with the blended
reaction) and stiffness (live EMG when an EMG backend is present and fresh,
the safe value while it is stale, the skill's profile without EMG); joint
reference; TDE law; supervisor (which may replace the command by the stop
ramp or zero); arm.write(); log hand-off; socket requests between ticks; the
systemd watchdog while healthy. Any exception inside a tick makes the
supervisor fault and command its safe torque before it propagates
(libfranka's rule).

Threads: the loop runs on the calling thread; the control socket has its own
(near idle); the MCAP encoder is a separate process. The socket never touches
loop state: requests go through a bounded queue the loop drains, status comes
from a snapshot the loop refreshes.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from reflexd.drivers.arm import Arm
from reflexd.drivers.emg import Emg
from reflexd.skills.emg_calibration import StiffnessMap
from reflexd.skills.generalize import generalize, reference_steppers, strategy_value
from reflexd.skills.impedance import TdeImpedanceLaw
from reflexd.skills.joint_reference import JointReference
from reflexd.skills.skillfile import load_skill, skill_hash
from reflexd.daemon.loop.clock import Pacer
from reflexd.daemon.config.values import ClockKind
from reflexd.daemon.config.root import Config
from reflexd.daemon.control.protocol import CommandRefused
from reflexd.daemon.control.server import ControlSocketServer
from reflexd.daemon.loop.realtime import RealtimePolicy, apply_realtime, undo_realtime
from reflexd.daemon.control.sdnotify import Notifier
from reflexd.daemon.loop.setup import (
    build_arm,
    build_emg,
    emg_filter_for,
    hold_gravity,
    make_clock,
    other_cpus,
    supervisor_settings,
    wait_fresh,
)
from reflexd.daemon.safety.types import State
from reflexd.daemon.safety.supervisor import Supervisor

__all__ = ["RunResult", "Runner", "resolve_strategy"]

log = logging.getLogger(__name__)

_STATE_CODE = {s: i for i, s in enumerate(State)}
_SRC_EMG, _SRC_SKILL, _SRC_SAFE = 0, 1, 2
# tick costs kept for RunResult.timing: the latest 2^17 ticks (about 2 min at 1 kHz), 1 MiB
_COST_RING = 1 << 17


@dataclass
class RunResult:
    """How a run ended.

    Attributes:
        state: the supervisor's final state.
        reason: why it ended (task done, duration, stop request, the fault's reason).
        ticks: ticks run; missed: deadlines missed; log_drops: log records dropped.
        log_files: the MCAP files written.
        timing: the pacer's :meth:`~reflexd.daemon.loop.clock.Pacer.stats`, plus
            ``tick_cost_p50_ns``/``_p99_ns``/``_p999_ns``/``_max_ns``/``_mean_ns``
            (wake-up to the end of the tick's work, over the latest
            ``tick_cost_samples`` ticks), ``loop_wall_ns`` (wall time from the
            pacer's start to the loop's end) and ``realtime`` (step name -> ``{"status", "detail"}``, empty
            for lockstep runs).
    """

    state: State
    reason: str
    ticks: int
    missed: int
    log_drops: int
    log_files: list[Path]
    timing: dict[str, Any] = field(default_factory=dict)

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
    ``"none"``.
    """

    def __init__(self, config: Config, *, serve_socket: bool = True, serve: bool = False,
                 emg_activation: float | tuple[np.ndarray, np.ndarray] | None = None,
                 arm: Arm | None = None, emg: Emg | None = None) -> None:
        self.config = config.check_for_run()
        if emg is not None and self.config.run.emg == "none":
            raise ValueError('Runner: an emg backend was given but run.emg is "none"')
        self.serve_socket = serve_socket
        self.serve = serve
        self._pending_task: dict[str, Any] | None = None
        self._last_p = np.zeros(3)
        self._pending_emg: tuple[Any, StiffnessMap] | None = None
        self.emg_activation = emg_activation
        self._arm = arm
        self._emg = emg
        self._requests: queue.Queue = queue.Queue(maxsize=64)
        self._status_lock = threading.Lock()
        self._status: dict[str, Any] = {"state": State.IDLE.value}
        self._stop_flag = False
        self._stop_reason = ""

    # -- socket side (server thread) ------------------------------------------
    def _handle(self, command: str, args: dict[str, Any]) -> dict[str, Any]:
        if command == "status":
            with self._status_lock:
                return dict(self._status)
        done = threading.Event()
        slot: dict[str, Any] = {}
        try:
            self._requests.put_nowait((command, args, done, slot))
        except queue.Full:
            raise CommandRefused("the control loop is busy; try again") from None
        if not done.wait(2.0):
            raise CommandRefused("the control loop did not answer in time")
        if "refused" in slot:
            raise CommandRefused(slot["refused"])
        return slot.get("result", {})

    # -- loop side -------------------------------------------------------------
    def _apply_requests(self, now_ns: int, sup: Supervisor) -> None:
        while True:
            try:
                command, args, done, slot = self._requests.get_nowait()
            except queue.Empty:
                return
            try:
                if command == "stop":
                    self._stop_flag = True
                    self._stop_reason = "stop requested"
                    if self.serve and sup.state == State.IDLE:
                        # nothing moves: a stop ends the serving daemon
                        slot["result"] = {"state": sup.state.value, "ending": True}
                        continue
                    v = sup.stop(now_ns, "stop requested over the control socket")
                elif command == "estop":
                    v = sup.estop(now_ns, "estop requested over the control socket")
                elif command == "reset":
                    v = sup.reset(now_ns)
                elif not self.serve or sup.state != State.IDLE:
                    slot["refused"] = (f"{command!r} is accepted only between tasks of a serving "
                                       f"daemon (reflexd run --serve); it is {sup.state.value}")
                    continue
                elif command == "load":
                    try:
                        skill = load_skill(args["path"])
                        # the next tasks' stiffness comes from this skill's
                        # EMG calibration: a skill without one is refused
                        # while an armband drives the stiffness
                        emg_parts = (None if self.config.run.emg == "none"
                                     else emg_filter_for(skill, Path(args["path"])))
                    except ValueError as e:
                        slot["refused"] = str(e)
                        continue
                    self._skill, self._pending_emg = skill, emg_parts
                    self._skill_path = Path(args["path"])
                    slot["result"] = {"state": sup.state.value, "skill": str(self._skill_path),
                                      "skill_sha256": skill_hash(self._skill)}
                    continue
                else:  # task: planned now so a bad one is refused with its reason
                    # a served task starts where the tool is (between tasks the
                    # arm is passive and may have moved): the request's start
                    # is replaced by the measured tool position
                    args = dict(args) | {"start_m": self._last_p.copy()}
                    try:
                        self._pending_task = self._plan(args)
                    except ValueError as e:
                        slot["refused"] = str(e)
                        continue
                    slot["result"] = {"state": sup.state.value, "queued": True,
                                      "start_m": [float(v) for v in self._last_p]}
                    continue
                if v:
                    slot["result"] = {"state": sup.state.value}
                else:
                    slot["refused"] = v.reason
            finally:
                done.set()

    def _plan(self, task: dict[str, Any]) -> dict[str, Any]:
        """Generalise the current skill to a task (start_m, goal_m, obstacle_m, strategy)."""
        skill = self._skill
        start = np.array(task.get("start_m") if task.get("start_m") is not None
                         else skill.ordinary.start, dtype=float)
        goal = np.array(task.get("goal_m") if task.get("goal_m") is not None
                        else skill.ordinary.goal, dtype=float)
        obstacle = None if task.get("obstacle_m") is None else np.array(task["obstacle_m"], dtype=float)
        strategy = resolve_strategy(task.get("strategy"), skill.strategy_map)
        g = generalize(skill, start, goal, obstacle, strategy, dt_s=self._period_s)
        pos, stiff = reference_steppers(skill, g)
        return {"g": g, "pos": pos, "stiff": stiff}

    @staticmethod
    def _note_emg_link(now_ns: int, emg: Emg, was_up: bool, logger: Any) -> tuple[bool, dict[str, Any]]:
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
            detail = {"device": emg.name, "connected": str(st.connected).lower(),
                      "received_samples": str(st.received_samples), "lost_samples": str(st.lost_samples)}
            link = getattr(emg, "link_status", None)
            if link is not None:
                detail["reconnects"] = str(getattr(link, "reconnects", ""))
                detail["disconnects"] = str(getattr(link, "disconnects", ""))
            logger.log_event(now_ns, "warning", reason=f"EMG link {what}", detail=detail)
        return st.connected, summary

    def _request_stop(self, signum: int, _frame: object) -> None:
        self._stop_flag = True
        self._stop_reason = f"signal {signal.Signals(signum).name}"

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
        cfg = self.config
        run = cfg.run
        skill_path = Path(str(run.skill))
        skill = load_skill(skill_path)
        task = cfg.task
        period_s = 1.0 / run.rate_hz
        self._skill, self._skill_path, self._period_s = skill, skill_path, period_s
        obstacle = None if task.obstacle_m is None else np.array(task.obstacle_m)
        plan = self._plan({"start_m": task.start_m, "goal_m": task.goal_m,
                           "obstacle_m": task.obstacle_m, "strategy": task.strategy})
        g, pos, stiff_skill = plan["g"], plan["pos"], plan["stiff"]

        arm = self._arm if self._arm is not None else build_arm(cfg, g.x[0], obstacle)
        emg = None
        emg_filter = None
        smap = StiffnessMap()
        if run.emg != "none":
            emg = self._emg if self._emg is not None else build_emg(cfg, self.emg_activation)
            emg_filter, smap = emg_filter_for(skill, skill_path)

        model = arm.model
        law = TdeImpedanceLaw(model, cfg.controller.gains(), arm.limits.tau_max_nm, period_s,
                              delay_ticks=int(arm.command_delay_ticks))
        jref = JointReference(model)
        sup = Supervisor(supervisor_settings(cfg.supervisor), arm.limits)
        # the wall clock paces the loop, or the arm's servo loop does (both CLOCK_MONOTONIC)
        realtime = run.clock in (ClockKind.REALTIME, ClockKind.DEVICE)
        clock = make_clock(run, arm)
        period_ns = int(round(period_s * 1e9))
        pacer = Pacer(clock, period_ns)

        logger = None
        if run.log is not None:
            from reflexd.daemon.runlog.logger import Logger

            Path(run.log).parent.mkdir(parents=True, exist_ok=True)
            logger = Logger.start(
                run.log, cfg.to_toml(),
                {"skill_sha256": skill_hash(skill), "arm": run.arm,
                 "emg": run.emg, "clock": run.clock.value},
                {skill_path.name: skill_path.read_bytes()},
                rotate_bytes=None if run.log_rotate_mb is None else int(run.log_rotate_mb * 1e6),
                rotate_s=run.log_rotate_s, overwrite=True,
                # lockstep runs as fast as the writer keeps up: wait rather than drop
                block_when_full=not realtime,
                # a loop pinned to a CPU keeps it to itself: the writer runs on the others
                writer_cpus=other_cpus(run.realtime_cpu) if realtime else None)
        server = None
        notifier = Notifier.from_env()
        rt_report = None
        n_ref = g.t_s.shape[0]
        ticks_at_start = 0
        status_state: State | None = None
        hold_idle = self.serve
        hold = np.zeros(3)
        tmax = arm.limits.tau_max_nm * 0.999
        max_ticks = None if run.duration_s is None else int(round(run.duration_s * run.rate_hz))
        ticks = 0
        reason: str | None = None
        # The sim arm stamps its samples on its own simulated time, which
        # advances one period a write; paced by the wall clock, a skipped tick
        # would make it look stale although it is sampled on demand: in
        # realtime runs its samples are taken as fresh at read.
        restamp = realtime and run.arm == "sim"
        # a device arm samples on its own thread and stamps on CLOCK_MONOTONIC,
        # the loop's own timeline: its stamps are used as they are (their age is real)
        device_arm = realtime and arm.backend not in ("sim", "replay")
        arm_offset_ns: int | None = 0 if device_arm else None
        emg_last_ns: int | None = None
        x_emg = smap.safe_x
        emg_up = True  # open() returned: the link is up
        emg_status: dict[str, Any] | None = None  # for the socket's status
        costs = array("q", bytes(8 * _COST_RING))
        loop_t0_ns = loop_t1_ns = 0
        try:
            # the armband first: connecting it can take seconds (a BLE scan),
            # and an open arm waits on zero torque, a Touch's stylus sinking
            if emg is not None:
                emg.open()
            arm.open()
            if device_arm:
                # a device arm holds its last command between servo ticks: until
                # the loop runs, hold it against gravity (passive, as recording
                # does) rather than let it sink through the setup below
                hold_gravity(arm, tmax)
                # a device's tool is where the operator left it, not at the
                # configured start: the task starts from there (as a served
                # task does), so the reference begins where the tool is; the
                # plan above checked the task before any device was opened
                p_tool = arm.read().p_board_tool_m.copy()
                log.info("the task starts at the tool's position (%.1f, %.1f, %.1f) mm",
                         *(p_tool * 1e3))
                plan = self._plan({"start_m": p_tool, "goal_m": task.goal_m,
                                   "obstacle_m": task.obstacle_m, "strategy": task.strategy})
                g, pos, stiff_skill = plan["g"], plan["pos"], plan["stiff"]
                n_ref = g.t_s.shape[0]
            if self.serve_socket:
                server = ControlSocketServer(run.socket, self._handle)
                server.start()
            if realtime:
                rt_report = apply_realtime(RealtimePolicy(
                    fifo_priority=run.realtime_fifo_priority, lock_memory=run.lock_memory,
                    cpu=run.realtime_cpu))
                rt_report.log(log)
            if device_arm:
                # a device arm samples on its own thread: the setup above (the
                # GC freeze above all) may have held the GIL for tens of ms, so
                # its latest sample is old. Start on a fresh one.
                wait_fresh(arm, clock, int(round(cfg.supervisor.arm_stale_ms * 1e6)))
            # paced by the arm's servo loop, the deadlines fall half a period
            # before its ticks: a tick whose stamp came late (the callback waits
            # for the GIL) still serves its own deadline, not the next one
            pacer.start(arm.read().stamp_ns - period_ns // 2 if run.clock == ClockKind.DEVICE else None)
            loop_t0_ns = time.perf_counter_ns()
            t0 = clock.now_ns()
            if emg is not None:
                emg_last_ns = t0  # "opened at": staleness counts from here until a sample comes
            sup.arm(t0)
            sup.start(t0)
            notifier.ready(f"running {skill_path.name}")
            watchdog_s = notifier.watchdog_interval_s()
            last_wd = 0.0
            last_state = sup.state
            while True:
                timing = pacer.wait()
                now = timing.now_ns
                c0 = time.perf_counter_ns()
                try:
                    s = arm.read()
                    if arm_offset_ns is None or restamp:
                        arm_offset_ns = now - s.stamp_ns
                    if emg is not None:
                        batch = emg.poll(now - t0)
                        if len(batch):
                            x_emg = emg_filter.process(batch.samples)
                            emg_last_ns = now
                            if logger is not None:
                                logger.log_emg(batch)
                    ref = pos.step()
                    x_skill = float(stiff_skill.step()[0, 0])
                    if emg is None:
                        x_sf, src = x_skill, _SRC_SKILL
                    elif sup.stiffness_ok(now, emg_last_ns):
                        x_sf, src = x_emg, _SRC_EMG
                    else:
                        x_sf, src = smap.safe_x, _SRC_SAFE
                    q_d, qd_d, qdd_d = jref.step(ref[0], ref[1], ref[2])
                    terms = law.step(s.q_rad, s.qd_rad_s, q_d, qd_d, qdd_d, x_sf)
                    # only a backend on its own time base needs its stamp moved
                    stamped = s if arm_offset_ns == 0 else _Restamped(s, s.stamp_ns + arm_offset_ns)
                    tau = sup.check(now, stamped, terms.tau_nm, emg_last_ns, pacer.missed_ticks)
                    if hold_idle and sup.state in (State.IDLE, State.STOPPING):
                        # a serving daemon holds the arm passively between tasks
                        # (gravity only, clipped: the arm yields to any push);
                        # its stop ramp ends in that hold rather than in zero
                        # torque, so the arm does not sag before the next task
                        # (FAULT and ESTOP still end in the supervisor's zero)
                        model.gravity(s.q_rad, out=hold)
                        hold += tau
                        np.clip(hold, -tmax, tmax, out=hold)
                        tau = hold
                    arm.write(tau)
                except Exception as exc:
                    tau = sup.on_exception(now, exc)
                    if arm.is_open:
                        try:
                            arm.write(tau)
                        except Exception:  # the arm itself failed: nothing more to command
                            log.exception("could not command the safe torque")
                    raise
                ticks += 1
                self._last_p[:] = s.p_board_tool_m
                if logger is not None:
                    logger.log_arm_state(now, s.q_rad, s.qd_rad_s, s.gimbal_rad, s.buttons,
                                         s.p_board_tool_m)
                    logger.log_command(now, tau, terms.tau_unclamped_nm, terms.tau_e_hat_nm,
                                       terms.k_imp_nm_s_rad, terms.r_rad_s, terms.saturated,
                                       _STATE_CODE[sup.state])
                    logger.log_reference(now, ref[0], ref[1], ref[2], q_d, x_sf)
                    act = 0.0 if emg_filter is None else emg_filter.activation
                    logger.log_stiffness(now, x_sf, act, src)
                    for ev in sup.drain_events():
                        d = ev.to_dict()
                        logger.log_event(ev.stamp_ns, str(d["kind"]), from_state=str(d["from_state"]),
                                         to_state=str(d["to_state"]), reason=str(d["reason"]),
                                         detail={k: str(v) for k, v in dict(d["detail"]).items()})
                    logger.log_timing(now, timing.k, timing.lateness_ns,
                                      time.perf_counter_ns() - c0, pacer.missed_ticks)
                    logger.flush_tick()
                    # writer_alive() costs a waitpid: ask ten times a second
                    if (run.log_required and ticks % 100 == 0 and not logger.writer_alive()
                            and sup.state == State.RUNNING):
                        sup.stop(now, "the log writer died and logging is required")
                        self._stop_flag, self._stop_reason = True, "log writer died"
                else:
                    sup.drain_events()
                self._apply_requests(now, sup)
                if self._pending_emg is not None:  # a skill loaded between tasks
                    (emg_filter, smap), self._pending_emg = self._pending_emg, None
                    x_emg = smap.safe_x
                if sup.state != last_state:
                    notifier.status(f"{sup.state.value}")
                    last_state = sup.state
                # the EMG link (connected or not) is asked for every 20 ticks;
                # each change is an /events warning with the link's counters
                if emg is not None and ticks % 20 == 0:
                    emg_up, emg_status = self._note_emg_link(now, emg, emg_up, logger)
                # the socket's status snapshot: refreshed every 20 ticks and on
                # every state change, not every tick (a dict and a lock each time)
                if ticks % 20 == 0 or sup.state != status_state:
                    status_state = sup.state
                    with self._status_lock:
                        self._status = {"state": sup.state.value, "tick": ticks,
                                        "missed": pacer.missed_ticks,
                                        "tracking_error_mm":
                                            float(np.linalg.norm(s.p_board_tool_m - ref[0]) * 1e3),
                                        "stiffness": x_sf, "fault": sup.fault_reason or ""}
                        if emg_status is not None:
                            self._status["emg"] = emg_status
                if watchdog_s and sup.state in (State.RUNNING, State.STOPPING, State.IDLE):
                    wall = time.monotonic()
                    if wall - last_wd >= watchdog_s / 2:
                        notifier.watchdog()
                        last_wd = wall
                costs[(ticks - 1) % _COST_RING] = time.perf_counter_ns() - c0
                # end of the run
                if sup.state == State.RUNNING:
                    if self._stop_flag:
                        sup.stop(now, self._stop_reason)
                        reason = self._stop_reason
                    elif max_ticks is not None and ticks >= max_ticks:
                        sup.stop(now, "duration reached")
                        reason = "duration reached"
                    elif max_ticks is None and pos.done and ticks - ticks_at_start >= n_ref:
                        sup.stop(now, "task done")
                        reason = "task done"
                elif sup.state == State.IDLE:
                    if not self.serve or self._stop_flag:
                        break
                    if self._pending_task is not None:  # the next task of a serving daemon
                        plan, self._pending_task = self._pending_task, None
                        g, pos, stiff_skill = plan["g"], plan["pos"], plan["stiff"]
                        n_ref, ticks_at_start = g.t_s.shape[0], ticks
                        law.reset()
                        sup.arm(now)
                        sup.start(now)
                        reason = None
                elif sup.state in (State.FAULT, State.ESTOP):
                    reason = sup.fault_reason or sup.state.value
                    # hold the safe command until the ramp is done, then end the run
                    if np.all(tau == 0.0) or self._stop_flag:
                        break
        finally:
            loop_t1_ns = time.perf_counter_ns()
            notifier.stopping("stopping")
            pacer.flush_overrun_log()
            if server is not None:
                server.stop()
            if emg is not None:
                emg.close()
            arm.close()
            if logger is not None:
                for ev in sup.drain_events():
                    d = ev.to_dict()
                    logger.log_event(ev.stamp_ns, str(d["kind"]), from_state=str(d["from_state"]),
                                     to_state=str(d["to_state"]), reason=str(d["reason"]))
                logger.flush_tick()
                logger.close()
            if rt_report is not None:
                undo_realtime(rt_report)
            notifier.close()
        if reason is None:
            reason = self._stop_reason or "stopped"
        timing: dict[str, Any] = dict(pacer.stats())
        n_cost = min(ticks, _COST_RING)
        c = np.frombuffer(costs, dtype=np.int64)[:n_cost]
        timing["tick_cost_samples"] = n_cost
        timing["tick_cost_mean_ns"] = float(c.mean()) if n_cost else 0.0
        timing["loop_wall_ns"] = loop_t1_ns - loop_t0_ns
        for key, q in (("p50", 50.0), ("p99", 99.0), ("p999", 99.9), ("max", 100.0)):
            timing[f"tick_cost_{key}_ns"] = int(np.percentile(c, q)) if n_cost else 0
        timing["realtime"] = {} if rt_report is None else {
            r.name: {"status": r.status.value, "detail": r.detail} for r in rt_report.steps}
        return RunResult(sup.state, reason, ticks, pacer.missed_ticks,
                         0 if logger is None else logger.drops,
                         [] if logger is None else logger.files(), timing)


class _Restamped:
    """An ArmState view with its stamp moved onto the loop's clock (the sim arm
    stamps on its own simulated time; the supervisor compares with now)."""

    __slots__ = ("_s", "stamp_ns")

    def __init__(self, s: Any, stamp_ns: int) -> None:
        self._s = s
        self.stamp_ns = stamp_ns

    def __getattr__(self, name: str) -> Any:
        return getattr(self._s, name)
