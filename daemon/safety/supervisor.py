"""The safety supervisor: the state machine and the per-tick checks between the
impedance law and ``arm.write``.

Pure logic: no I/O, no threads, no clock. Every method takes the time ``now_ns``
(int, ns, on the loop's clock) and the supervisor never reads a clock itself, so
``realtime``, ``lockstep`` and replayed runs behave the same.

States (:class:`State`) and transitions::

    IDLE --arm()--> ARMED --start()--> RUNNING --stop()--> STOPPING --ramp done--> IDLE
    ARMED --stop()--> IDLE                        (disarm: nothing is moving yet)
    ARMED / RUNNING / STOPPING --check fails--> FAULT
    any state except ESTOP --on_exception()--> FAULT
    any state --estop()--> ESTOP
    FAULT / ESTOP --reset()--> IDLE                (refused while the arm still moves)

What :meth:`Supervisor.check` returns to send, by state:

* RUNNING and healthy: the law's command, unchanged;
* STOPPING and FAULT: the stop ramp, the damping torque ``-D qd`` scaled from 1
  down to 0 over ``stop_ramp_s`` from the moment the stop began, then exactly
  zero (a FAULT is "stopping because of a fault, then holding zero"). Without a
  fresh, finite joint velocity the ramp commands zero: damping on an unknown
  velocity is not safe;
* IDLE, ARMED, ESTOP: zero (ESTOP: plain damping ``-D qd`` instead, only when
  ``estop_damping`` is configured).

Every transition appends an :class:`Event` to a bounded queue that the logger
drains (:meth:`Supervisor.drain_events`) and writes to ``/events``; a stale EMG
stream in a run that does not require EMG is a ``warning`` event, not a fault:
the daemon falls back to a safe stiffness (:meth:`Supervisor.stiffness_ok`).
Refused requests change nothing (no event either); the :class:`Verdict` they
return says why.

Not thread-safe: call everything from the control thread (the control socket
hands its requests to the loop, which applies them between ticks).
"""
from __future__ import annotations

import math
from collections import deque
from typing import Any, NamedTuple

import numpy as np

from reflexd import compiled
from reflexd.daemon.safety.types import (
    MONITORED,
    NS_PER_MS,
    Check,
    Event,
    EventKind,
    State,
    SupervisorConfig,
    Verdict,
)
from reflexd.drivers.arm import ArmLimits
from reflexd.drivers.types import ArmState

__all__ = ["Supervisor"]

#: Relative slack on the torque limit, as in :func:`reflexd.drivers.arm.check_torque`:
#: a command clamped exactly to the limit must pass.
_TORQUE_TOLERANCE = 1e-12
_STATE_FIELDS = ("q_rad", "qd_rad_s", "gimbal_rad", "p_board_tool_m")
_AXES = ("x", "y", "z")


class _Trip(NamedTuple):
    check: Check
    reason: str
    detail: dict[str, Any]


def _g(x: float) -> str:
    """A number for a reason: three significant digits, no trailing zeros."""
    return f"{float(x):.3g}"


def _nonfinite_word(x: float) -> str:
    return "NaN" if math.isnan(x) else "infinity"


#: the compiled healthy-tick test's module, or None (then :meth:`Supervisor._passes` runs in Python)
_COMPILED = compiled.load("reflexd.daemon.safety._cchecks")


def _floats3(a: np.ndarray) -> list[float]:
    """A (3,) array's values as Python numbers (``tolist`` for an ndarray)."""
    if type(a) is np.ndarray:
        return a.tolist()
    return [float(a[0]), float(a[1]), float(a[2])]


def _all_finite(v: list[float]) -> bool:
    """All three values finite. The sum is the fast test (inf - inf is NaN); only
    a non-finite sum, which an overflow could also give, looks at each value."""
    x0, x1, x2 = v
    if math.isfinite(x0 + x1 + x2):
        return True
    return math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2)


class Supervisor:
    """The safety state machine and checks (module docstring).

    Construct once per run (no I/O); starts in IDLE. Call :meth:`check` on every
    tick in every state, and the requests (:meth:`arm`, :meth:`start`,
    :meth:`stop`, :meth:`estop`, :meth:`reset`) between ticks. Requests never
    raise on a bad state: they return a refused :class:`Verdict`.

    Args:
        config: limits and timings.
        limits: the arm's limits (torque; speed unless the config tightens it).

    Raises:
        TypeError: config or limits of the wrong type.
    """

    def __init__(self, config: SupervisorConfig, limits: ArmLimits) -> None:
        if not isinstance(config, SupervisorConfig):
            raise TypeError(f"config must be a SupervisorConfig, got {type(config).__name__}")
        if not isinstance(limits, ArmLimits):
            raise TypeError(f"limits must be ArmLimits, got {type(limits).__name__}")
        self._cfg = config
        self._limits = limits
        self._tau_max = np.array(limits.tau_max_nm, dtype=float)
        self._neg_tau_max = -self._tau_max
        self._tau_trip = self._tau_max * (1.0 + _TORQUE_TOLERANCE)
        qd = np.array(limits.qd_max_rad_s, dtype=float)
        if config.qd_max_rad_s is not None:
            qd = np.minimum(qd, np.asarray(config.qd_max_rad_s, dtype=float))
        self._qd_max = qd
        m = config.workspace_margin_m
        self._ws_min = np.asarray(config.workspace_min_board_m, dtype=float) - m
        self._ws_max = np.asarray(config.workspace_max_board_m, dtype=float) + m
        # the same limits as Python floats for the per-tick comparisons
        self._tau_trip_f = tuple(self._tau_trip.tolist())
        self._qd_max_f = tuple(self._qd_max.tolist())
        self._ws_min_f = tuple(self._ws_min.tolist())
        self._ws_max_f = tuple(self._ws_max.tolist())
        # the same limits for the compiled healthy-tick test (_passes)
        self._limits12 = np.array([*self._tau_trip_f, *self._qd_max_f, *self._ws_min_f, *self._ws_max_f])
        self._cpasses = _COMPILED.passes if _COMPILED is not None else None
        self._ramp_ns = config.stop_ramp_ns
        self._damping = config.damping_nm_s_rad
        self._arm_stale_ns = config.arm_stale_ns
        self._emg_stale_ns = config.emg_stale_ns

        # The command is written into one preallocated array: the healthy path allocates nothing.
        self._out = np.zeros(3)

        self._state = State.IDLE
        self._ramp_start_ns = 0
        self._fault_reason: str | None = None
        self._emg_stale = False

        self._ring: list[ArmState | None] = [None] * config.history_len
        self._ring_i = 0
        self._ring_n = 0
        self._latest: ArmState | None = None
        self._sample_ns = 0  # the latest state's sample time on the loop's clock, ns

        self._overruns_seen: int | None = None
        self._consecutive = 0
        self._window: list[int] = [0] * config.overrun_window_ticks
        self._window_i = 0
        self._window_sum = 0

        self._events: deque[Event] = deque(maxlen=config.max_events)
        self._events_dropped = 0

    # -- read-only views -----------------------------------------------------
    @property
    def state(self) -> State:
        """The current state."""
        return self._state

    @property
    def config(self) -> SupervisorConfig:
        return self._cfg

    @property
    def fault_reason(self) -> str | None:
        """Why the supervisor is in FAULT or ESTOP (None otherwise)."""
        return self._fault_reason

    @property
    def emg_stale(self) -> bool:
        """Whether the last monitored tick saw a stale EMG stream."""
        return self._emg_stale

    @property
    def has_events(self) -> bool:
        """Whether events wait to be drained (a check that allocates nothing)."""
        return bool(self._events)

    @property
    def events_dropped(self) -> int:
        """Events lost because the queue was full before it was drained."""
        return self._events_dropped

    # -- the tick ------------------------------------------------------------
    def check(self, now_ns: int, state: ArmState, tau_cmd_nm: np.ndarray,
              emg_last_ns: int | None, overruns: int, *, sample_ns: int | None = None) -> np.ndarray:
        """Run every check on this tick and return the torque to send, N m (3,).

        Args:
            now_ns: the tick's time, ns (read once per tick by the loop).
            state: this tick's arm state; kept in the post-mortem ring.
            sample_ns: the state's sample time on the loop's clock, ns, when the
                arm stamps on another time base (default: ``state.stamp_ns``);
                the staleness checks and the stop ramp use it.
            tau_cmd_nm: the law's clamped command (3,), N m.
            emg_last_ns: time of the newest EMG sample, ns; None when the run has
                no EMG. (A backend with no sample yet passes the time it opened.)
            overruns: the loop's running count of missed deadlines (monotone);
                the supervisor works on its increase since the previous call.

        Returns:
            The same preallocated (3,) array on every call, overwritten by the
            next call: copy it to keep it. See the module docstring for what it
            holds in each state.

        In ARMED, RUNNING and STOPPING a failed check drives FAULT (its event
        names the check and the numbers); the first failing check in the order
        NaN, arm staleness, torque, speed, workspace, EMG, loop health is the
        one reported (the workspace is not checked in STOPPING: the ramp
        already leaves the arm to itself). Never raises on bad data: bad data
        is a fault.
        """
        self._remember(state)
        self._sample_ns = state.stamp_ns if sample_ns is None else sample_ns
        late = self._count_overruns(overruns)
        s = self._state
        # RUNNING first: the common case, without the set lookup's Python-level enum hash
        if ((s is State.RUNNING or s in MONITORED)
                and not self._passes(now_ns, state, tau_cmd_nm, emg_last_ns)):
            trip = self._find_trip(now_ns, state, tau_cmd_nm, emg_last_ns, late)
            if trip is not None:
                self._enter_fault(now_ns, trip)
        return self._command(now_ns, state, tau_cmd_nm)

    def stiffness_ok(self, now_ns: int, emg_last_ns: int | None) -> bool:
        """Whether stiffness may come from live EMG now: False when the stream is
        older than ``emg_stale_ns`` (use the safe stiffness then). True when the
        run has no EMG (``emg_last_ns`` None): stiffness comes from the skill."""
        return emg_last_ns is None or now_ns - emg_last_ns <= self._emg_stale_ns

    def on_exception(self, now_ns: int, exc: BaseException) -> np.ndarray:
        """An exception escaped the tick: drive FAULT with its text and return the
        torque to send before the loop re-raises (libfranka's rule).

        From IDLE, ARMED, RUNNING and STOPPING this is a FAULT transition (a
        stop already under way keeps its ramp start, so the stop stays within
        ``stop_ramp_s``). In FAULT or ESTOP the state is kept and a warning
        event records the exception. Returns the preallocated command array
        (the ramp's first value from the latest fresh arm state, or zero); a
        loop that keeps ticking continues the ramp through :meth:`check`, one
        that exits should command zero (``Arm.close`` does).
        """
        text = f"{type(exc).__name__}: {exc}"
        detail = {"check": Check.EXCEPTION.value, "type": type(exc).__name__, "message": str(exc)}
        if self._state in (State.FAULT, State.ESTOP):
            self._push(Event(now_ns, EventKind.WARNING, self._state, self._state,
                             f"exception in the tick while in {self._state.value}: {text}", detail))
        else:
            self._enter_fault(now_ns, _Trip(Check.EXCEPTION, f"exception in the tick: {text}", detail))
        latest = self._latest
        if latest is None:
            self._out.fill(0.0)
            return self._out
        return self._command(now_ns, latest, self._out)

    def trip(self, now_ns: int, check: Check, reason: str, detail: dict[str, Any] | None = None) -> Verdict:
        """A check made outside the tick failed (the gripper: a grasp that failed, a
        dropped object, a stalled servo): FAULT with ``reason``, as a failed check of
        the tick's, from ARMED, RUNNING and STOPPING (its ramp kept). Refused in IDLE
        (nothing moves), FAULT and ESTOP (already stopped: a warning event records it)."""
        d = {"check": check.value, **(detail or {})}
        if self._state in (State.FAULT, State.ESTOP):
            self.warn(now_ns, check, f"{reason} (while in {self._state.value})", detail)
            return Verdict(False, self._state, f"already in {self._state.value}")
        if self._state is State.IDLE:
            return self._refuse("trip", "ARMED, RUNNING or STOPPING")
        self._enter_fault(now_ns, _Trip(check, reason, d))
        return Verdict(True, State.FAULT, reason)

    def warn(self, now_ns: int, check: Check, reason: str, detail: dict[str, Any] | None = None) -> None:
        """A warning event from a check made outside the tick (the state is kept)."""
        self._push(Event(now_ns, EventKind.WARNING, self._state, self._state, reason,
                         {"check": check.value, **(detail or {})}))

    # -- requests ------------------------------------------------------------
    def arm(self, now_ns: int) -> Verdict:
        """IDLE -> ARMED: checks start to count; output stays zero. Also clears
        the loop-health window, so stalls while idle do not trip the run."""
        if self._state is not State.IDLE:
            return self._refuse("arm", "IDLE")
        self._consecutive = 0
        self._window_sum = 0
        for i in range(len(self._window)):
            self._window[i] = 0
        return self._accept(now_ns, State.ARMED, "armed", Check.REQUEST)

    def start(self, now_ns: int) -> Verdict:
        """ARMED -> RUNNING: the law's command goes to the arm."""
        if self._state is not State.ARMED:
            return self._refuse("start", "ARMED")
        return self._accept(now_ns, State.RUNNING, "started", Check.REQUEST)

    def stop(self, now_ns: int, reason: str = "stop requested") -> Verdict:
        """RUNNING -> STOPPING (the stop ramp; IDLE when it is done), or ARMED ->
        IDLE (disarm). ``reason`` goes into the event, e.g. ``"task finished"``."""
        if self._state is State.RUNNING:
            self._ramp_start_ns = now_ns
            return self._accept(now_ns, State.STOPPING, reason, Check.REQUEST)
        if self._state is State.ARMED:
            return self._accept(now_ns, State.IDLE, reason, Check.REQUEST)
        return self._refuse("stop", "RUNNING or ARMED")

    def estop(self, now_ns: int, reason: str = "emergency stop requested") -> Verdict:
        """Any state -> ESTOP: zero torque from the next command on (damping only
        if ``estop_damping``). Never refused; in ESTOP already it changes nothing."""
        if self._state is State.ESTOP:
            return Verdict(True, State.ESTOP, "already in ESTOP")
        self._fault_reason = reason
        return self._accept(now_ns, State.ESTOP, reason, Check.REQUEST)

    def reset(self, now_ns: int) -> Verdict:
        """FAULT / ESTOP -> IDLE. Refused while the latest arm state (from
        :meth:`check`) is missing, older than ``arm_stale_ns``, non-finite, or
        shows a joint faster than ``reset_qd_max_rad_s``."""
        if self._state not in (State.FAULT, State.ESTOP):
            return self._refuse("reset", "FAULT or ESTOP")
        latest = self._latest
        why: str | None = None
        if latest is None:
            why = "no arm state seen yet, the arm's speed is unknown"
        else:
            age_ns = now_ns - self._sample_ns  # the sample on the loop's clock
            qd = np.asarray(latest.qd_rad_s, dtype=float)
            if age_ns > self._arm_stale_ns:
                why = (f"the latest arm state is {_g(age_ns / NS_PER_MS)} ms old (limit "
                       f"{_g(self._arm_stale_ns / NS_PER_MS)} ms), the arm's speed is unknown")
            elif not np.all(np.isfinite(qd)):
                why = "the arm's joint speed is not finite"
            else:
                j = int(np.argmax(np.abs(qd)))
                if abs(qd[j]) > self._cfg.reset_qd_max_rad_s:
                    why = (f"joint {j + 1} still moving at {_g(abs(qd[j]))} rad/s "
                           f"(reset needs at most {_g(self._cfg.reset_qd_max_rad_s)} rad/s)")
        if why is not None:
            return Verdict(False, self._state, f"cannot reset: {why}")
        cleared = self._fault_reason
        self._fault_reason = None
        return self._accept(now_ns, State.IDLE, f"reset (was: {cleared})", Check.REQUEST)

    # -- post-mortem and events ---------------------------------------------
    def recent_states(self) -> list[ArmState]:
        """The last ``history_len`` arm states given to :meth:`check`, oldest first."""
        n, size = self._ring_n, len(self._ring)
        start = (self._ring_i - n) % size
        out: list[ArmState] = []
        for k in range(n):
            s = self._ring[(start + k) % size]
            assert s is not None
            out.append(s)
        return out

    def drain_events(self) -> list[Event]:
        """Every event since the last drain, oldest first; empties the queue."""
        out = list(self._events)
        self._events.clear()
        return out

    # -- internals -----------------------------------------------------------
    def _remember(self, state: ArmState) -> None:
        self._ring[self._ring_i] = state
        self._ring_i = (self._ring_i + 1) % len(self._ring)
        if self._ring_n < len(self._ring):
            self._ring_n += 1
        self._latest = state

    def _count_overruns(self, overruns: int) -> int:
        """Deadlines missed since the previous call; keeps the run and the window."""
        seen = self._overruns_seen
        self._overruns_seen = overruns
        late = 0 if seen is None else overruns - seen
        if late < 0:  # the loop restarted its counter: take the new value as the baseline
            late = 0
        self._consecutive = self._consecutive + late if late > 0 else 0
        i = self._window_i
        self._window_sum += late - self._window[i]
        self._window[i] = late
        self._window_i = i + 1 if i + 1 < len(self._window) else 0
        return late

    def _finite(self, a: np.ndarray) -> bool:
        """All of a (3,) array finite (:func:`_all_finite` on its values)."""
        return _all_finite(_floats3(a))

    def _passes(self, now_ns: int, state: ArmState, tau_cmd_nm: np.ndarray, emg_last_ns: int | None) -> bool:
        """The healthy tick's fast path: True only when every check of :meth:`_find_trip`
        passes and none has anything to record (no EMG staleness change to warn of).
        One call, the arrays read with ``tolist`` and every limit compared inline (or the
        same comparisons compiled, ``daemon/safety/checks.c``, when built); False
        (anything unusual: a failing check, an EMG change, inputs that are not (3,)
        float arrays, a sum of the values that overflows) sends the tick through
        :meth:`_find_trip`, which finds the trip or the event, so the outcome of a
        check is :meth:`_find_trip`'s whichever path it takes."""
        cp = self._cpasses
        if cp is not None:
            try:
                if not cp(self._limits12, state.q_rad, state.qd_rad_s, state.gimbal_rad, state.p_board_tool_m,
                          tau_cmd_nm, self._state is not State.STOPPING):
                    return False
            except (AttributeError, TypeError, ValueError):
                return False
            return self._passes_timing(now_ns, emg_last_ns)
        try:
            q0, q1, q2 = state.q_rad.tolist()
            w0, w1, w2 = state.qd_rad_s.tolist()
            g0, g1, g2 = state.gimbal_rad.tolist()
            p0, p1, p2 = state.p_board_tool_m.tolist()
            t0, t1, t2 = tau_cmd_nm.tolist()
        except (AttributeError, TypeError, ValueError):
            return False
        # a NaN or an infinity anywhere makes the sum non-finite (inf - inf is NaN)
        if not math.isfinite(q0 + q1 + q2 + w0 + w1 + w2 + g0 + g1 + g2 + p0 + p1 + p2 + t0 + t1 + t2):
            return False
        a0, a1, a2 = self._tau_trip_f
        if abs(t0) > a0 or abs(t1) > a1 or abs(t2) > a2:
            return False
        a0, a1, a2 = self._qd_max_f
        if abs(w0) > a0 or abs(w1) > a1 or abs(w2) > a2:
            return False
        if self._state is not State.STOPPING:
            (a0, a1, a2), (b0, b1, b2) = self._ws_min_f, self._ws_max_f
            if p0 < a0 or p1 < a1 or p2 < a2 or p0 > b0 or p1 > b1 or p2 > b2:
                return False
        return self._passes_timing(now_ns, emg_last_ns)

    def _passes_timing(self, now_ns: int, emg_last_ns: int | None) -> bool:
        """The fast path's checks on times and counts: a fresh arm sample, no EMG
        staleness change, the overrun limits kept."""
        if now_ns - self._sample_ns > self._arm_stale_ns:
            return False
        if emg_last_ns is not None and (now_ns - emg_last_ns > self._emg_stale_ns) != self._emg_stale:
            return False
        cfg = self._cfg
        return not (self._consecutive > cfg.max_consecutive_overruns
                    or self._window_sum > cfg.max_overrun_fraction * len(self._window))

    def _find_trip(self, now_ns: int, state: ArmState, tau_cmd_nm: np.ndarray,
                   emg_last_ns: int | None, late: int) -> _Trip | None:
        """The first failing check, or None (allocation-free when all pass).

        Every array is read once into floats (numpy's per-call cost is most of
        a check on three numbers); a failing check builds its reason from the
        arrays themselves."""
        cfg = self._cfg
        q = _floats3(state.q_rad)
        qd = _floats3(state.qd_rad_s)
        gimbal = _floats3(state.gimbal_rad)
        p = _floats3(state.p_board_tool_m)
        # one test for all twelve (as _all_finite); the fields one by one only after it failed
        if not math.isfinite(q[0] + q[1] + q[2] + qd[0] + qd[1] + qd[2] + gimbal[0] + gimbal[1] + gimbal[2]
                             + p[0] + p[1] + p[2]):
            for name, v in zip(_STATE_FIELDS, (q, qd, gimbal, p), strict=True):
                if not _all_finite(v):
                    a = getattr(state, name)
                    j = int(np.argmin(np.isfinite(a)))
                    where = f"axis {_AXES[j]}" if name == "p_board_tool_m" else f"joint {j + 1}"
                    return _Trip(Check.NAN_STATE, f"{_nonfinite_word(a[j])} in arm state {name} {where}",
                                 {"check": Check.NAN_STATE.value, "field": name, "index": j})
        if type(tau_cmd_nm) is np.ndarray and tau_cmd_nm.shape == (3,):
            tau = tau_cmd_nm
        else:
            tau = np.asarray(tau_cmd_nm)
            if tau.ndim != 1 or tau.size != 3:
                return _Trip(Check.COMMAND_SHAPE, f"command has shape {tau.shape}, expected (3,)",
                             {"check": Check.COMMAND_SHAPE.value, "shape": list(tau.shape)})
        t = tau.tolist()
        if not _all_finite(t):
            j = int(np.argmin(np.isfinite(tau)))
            return _Trip(Check.NAN_COMMAND, f"{_nonfinite_word(tau[j])} in command joint {j + 1}",
                         {"check": Check.NAN_COMMAND.value, "joint": j + 1})
        age_ns = now_ns - self._sample_ns
        if age_ns > self._arm_stale_ns:
            return _Trip(Check.ARM_STALE, f"arm state stale for {_g(age_ns / NS_PER_MS)} ms "
                         f"(limit {_g(self._arm_stale_ns / NS_PER_MS)} ms)",
                         {"check": Check.ARM_STALE.value, "age_ns": int(age_ns),
                          "limit_ns": self._arm_stale_ns})
        trip = self._over(t, self._tau_trip_f, self._tau_max, Check.TORQUE, "torque", "N m")
        if trip is not None:
            return trip
        trip = self._over(qd, self._qd_max_f, self._qd_max, Check.SPEED, "speed", "rad/s")
        if trip is not None:
            return trip
        # A stop already drives the safe command and leaves the arm to itself:
        # a passive Touch sinks under gravity as the ramp ends, and that must
        # not turn a routine stop into a FAULT. The workspace is not checked
        # in STOPPING; everything else is.
        if self._state is not State.STOPPING:
            (p0, p1, p2), (lo0, lo1, lo2), (hi0, hi1, hi2) = p, self._ws_min_f, self._ws_max_f
            if (p0 < lo0 or p1 < lo1 or p2 < lo2) or (p0 > hi0 or p1 > hi1 or p2 > hi2):
                return self._outside(state.p_board_tool_m)
        trip = self._check_emg(now_ns, emg_last_ns)
        if trip is not None:
            return trip
        if self._consecutive > cfg.max_consecutive_overruns:
            return _Trip(Check.OVERRUNS, f"{self._consecutive} deadlines missed in a row "
                         f"(limit {cfg.max_consecutive_overruns})",
                         {"check": Check.OVERRUNS.value, "consecutive": self._consecutive,
                          "limit": cfg.max_consecutive_overruns})
        window = len(self._window)
        if self._window_sum > cfg.max_overrun_fraction * window:
            return _Trip(Check.OVERRUNS, f"{self._window_sum} deadlines missed over the last {window} ticks "
                         f"({_g(100 * self._window_sum / window)} %, limit "
                         f"{_g(100 * cfg.max_overrun_fraction)} %)",
                         {"check": Check.OVERRUNS.value, "missed": self._window_sum, "window_ticks": window,
                          "limit_fraction": cfg.max_overrun_fraction})
        return None

    def _outside(self, p: np.ndarray) -> _Trip:
        """The workspace trip for a tool position ``p`` (3,) outside the box."""
        j = int(np.argmax((p < self._ws_min) | (p > self._ws_max)))
        lo, hi = float(self._ws_min[j]), float(self._ws_max[j])
        return _Trip(Check.WORKSPACE, f"tool {_AXES[j]} = {float(p[j]):.4g} m outside the workspace "
                     f"[{lo:.4g}, {hi:.4g}] m (margin included)",
                     {"check": Check.WORKSPACE.value, "axis": _AXES[j], "value_m": float(p[j]),
                      "min_m": lo, "max_m": hi})

    def _over(self, a: list[float], trip_at: tuple[float, ...], limit: np.ndarray, check: Check,
              what: str, unit: str) -> _Trip | None:
        """The trip of the first joint whose ``|a|`` exceeds ``trip_at`` (floats), or None."""
        a0, a1, a2 = a
        t0, t1, t2 = trip_at
        if not (abs(a0) > t0 or abs(a1) > t1 or abs(a2) > t2):
            return None
        j = 0 if abs(a0) > t0 else (1 if abs(a1) > t1 else 2)
        v, lim = float(a[j]), float(limit[j])
        return _Trip(check, f"joint {j + 1} {what} {_g(abs(v))} {unit} above {_g(lim)} {unit}",
                     {"check": check.value, "joint": j + 1, "value": v, "limit": lim})

    def _check_emg(self, now_ns: int, emg_last_ns: int | None) -> _Trip | None:
        """EMG staleness: a trip when required, else a warning event on each change."""
        if emg_last_ns is None:
            return None
        age_ns = now_ns - emg_last_ns
        stale = age_ns > self._emg_stale_ns
        if stale == self._emg_stale:
            return None
        age = f"{_g(age_ns / NS_PER_MS)} ms (limit {_g(self._emg_stale_ns / NS_PER_MS)} ms)"
        detail = {"check": Check.EMG_STALE.value, "age_ns": int(age_ns), "limit_ns": self._emg_stale_ns,
                  "stale": stale}
        if stale and self._cfg.emg_required:
            self._emg_stale = True
            return _Trip(Check.EMG_STALE, f"EMG stale for {age}, and EMG is required", detail)
        self._emg_stale = stale
        reason = (f"EMG stale for {age}: safe stiffness" if stale
                  else f"EMG fresh again ({age}): stiffness from EMG")
        self._push(Event(now_ns, EventKind.WARNING, self._state, self._state, reason, detail))
        return None

    def _command(self, now_ns: int, state: ArmState, tau_cmd_nm: np.ndarray) -> np.ndarray:
        out = self._out
        s = self._state
        if s is State.RUNNING:
            out[:] = tau_cmd_nm  # np.copyto's copy at a third of its call cost
            return out
        if s is State.STOPPING or s is State.FAULT:
            elapsed = now_ns - self._ramp_start_ns
            if elapsed >= self._ramp_ns:
                if s is State.STOPPING:
                    self._transition(now_ns, State.IDLE,
                                     f"stop ramp done after {_g(elapsed / NS_PER_MS)} ms",
                                     {"check": Check.RAMP_DONE.value, "elapsed_ns": int(elapsed)})
                out.fill(0.0)
                return out
            scale = 1.0 if elapsed <= 0 else 1.0 - elapsed / self._ramp_ns
            return self._damp(now_ns, state, scale)
        if s is State.ESTOP and self._cfg.estop_damping:
            return self._damp(now_ns, state, 1.0)
        out.fill(0.0)
        return out

    def _damp(self, now_ns: int, state: ArmState, scale: float) -> np.ndarray:
        """``-scale D qd`` within the torque limits; zero without a fresh, finite qd."""
        out = self._out
        qd = state.qd_rad_s
        if now_ns - self._sample_ns > self._arm_stale_ns or not self._finite(qd):
            out.fill(0.0)
            return out
        np.multiply(qd, -scale * self._damping, out=out)
        np.clip(out, self._neg_tau_max, self._tau_max, out=out)
        return out

    def _enter_fault(self, now_ns: int, trip: _Trip) -> None:
        # A stop under way keeps its ramp start: the stop stays within stop_ramp_s.
        if self._state is not State.STOPPING:
            self._ramp_start_ns = now_ns
        self._fault_reason = trip.reason
        self._transition(now_ns, State.FAULT, trip.reason, trip.detail)

    def _transition(self, now_ns: int, to: State, reason: str, detail: dict[str, Any]) -> None:
        ev = Event(now_ns, EventKind.TRANSITION, self._state, to, reason, detail)
        self._state = to
        self._push(ev)

    def _push(self, ev: Event) -> None:
        if len(self._events) == self._events.maxlen:
            self._events_dropped += 1
        self._events.append(ev)

    def _accept(self, now_ns: int, to: State, reason: str, check: Check) -> Verdict:
        self._transition(now_ns, to, reason, {"check": check.value})
        return Verdict(True, to, reason)

    def _refuse(self, request: str, needs: str) -> Verdict:
        s = self._state
        hint = ""
        if s in (State.FAULT, State.ESTOP):
            hint = f"; reset() first (in {s.value} because: {self._fault_reason})"
        return Verdict(False, s, f"cannot {request} in {s.value}: {request} needs {needs}{hint}")
