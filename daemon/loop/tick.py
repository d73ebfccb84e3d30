"""The control tick: one pass of read -> reference -> stiffness -> joint reference
-> law -> supervisor -> write, then one record for the log.

:class:`Tick` is the only place a command reaches an arm. ``reflexd run`` (the
:class:`~reflexd.daemon.loop.runner.Runner`), ``reflexd replay`` (the runner on
replay backends), ``reflexd record`` (a passive tick: :class:`PassiveLaw` and no
reference) and the closed-loop benchmark (:func:`run_closed_loop`) all step it,
so every one of them has the same safety behaviour:

* every command passes the :class:`~reflexd.daemon.safety.supervisor.Supervisor`
  (finite, within the torque limits, speed, workspace, staleness, loop
  health), which replaces it by its stop ramp or zero when it must;
* any exception inside the tick first drives the supervisor to FAULT and
  commands its safe torque (when the arm is still open), then propagates;
  :meth:`Tick.fail` does the same for an exception in the loop around the tick
  (pacing, logging, requests).

Time. The tick is given ``now_ns`` (the loop's clock, read once by the pacer).
Arm samples are placed on that clock as the arm's
:attr:`~reflexd.drivers.arm.Arm.time_base` says (:class:`SampleClock`), so the
supervisor's staleness check compares like with like for every backend.

Allocation. :meth:`Tick.step` allocates nothing on the healthy path beyond what
the backends return: its :class:`TickRecord` is made once and overwritten every
tick (copy what you keep). The arm's state, the EMG batch, the joint reference
and the supervisor's events are held by reference.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from reflexd.daemon.runlog.records import StiffnessSource
from reflexd.daemon.safety.supervisor import Supervisor
from reflexd.daemon.safety.types import Check, Event, EventKind, State, SupervisorConfig
from reflexd.drivers.arm import Arm, ArmModel
from reflexd.drivers.emg import Emg
from reflexd.drivers.types import ArmState, EmgBatch, TimeBase
from reflexd.skills.emg import EmgStiffnessFilter, StiffnessMap
from reflexd.skills.impedance import LawTerms
from reflexd.skills.joint_reference import JointReference

__all__ = ["EMG_MAX_BRIDGED_SAMPLES", "EmgInput", "Law", "PassiveLaw", "Reference", "SampleClock", "Stepper",
           "Tick", "TickRecord"]

log = logging.getLogger(__name__)

_NO_EVENTS: tuple[Event, ...] = ()


class Law(Protocol):
    """A joint-space control law stepped once per tick (e.g.
    :class:`~reflexd.skills.impedance.TdeImpedanceLaw`)."""

    def step(self, q: np.ndarray, qd: np.ndarray, q_des: np.ndarray, qd_des: np.ndarray,
             qdd_des: np.ndarray, stiffness: float) -> LawTerms: ...

    def reset(self) -> None:
        """Forget the previous ticks (a new task starts)."""


class Stepper(Protocol):
    """An online reference: one call per tick, rows (value, rate, acceleration)."""

    def step(self) -> np.ndarray: ...

    @property
    def done(self) -> bool: ...


@dataclass(frozen=True)
class Reference:
    """What the tick follows: the tool path and the stiffness profile of one task.

    Attributes:
        position: ``step()`` -> (3, 3) rows position (m), velocity (m/s),
            acceleration (m/s^2) of the tool in the board frame.
        stiffness: ``step()`` -> (3, 1) whose ``[0, 0]`` is the skill's X^sf.
        n_ticks: the task's length in ticks (the planned reference's samples).
    """

    position: Stepper
    stiffness: Stepper
    n_ticks: int

    def finished(self, ticks_run: int) -> bool:
        """Whether ``ticks_run`` ticks of this task have used up the reference."""
        return self.position.done and ticks_run >= self.n_ticks


class PassiveLaw:
    """The law of a passive arm that a person guides (recording): gravity
    compensation ``tau = clip(G(q), -tau_max, tau_max)``, or zero torque.

    The desired motion and the stiffness are ignored. ``tau_unclamped_nm`` holds
    G(q) before the clip; the other terms stay zero. No array is allocated per call.

    The clip and the saturation flags are worked out on the three floats of G(q)
    (``min(max(g, -m), m)`` and ``!=``), then written into the terms: the same
    numbers as ``np.clip`` and ``np.not_equal`` bit for bit (a NaN stays NaN and
    counts as saturated, as there), at a fraction of the cost of two ufunc calls
    with ``out`` on (3,) arrays, which a recording pays on every tick.
    """

    def __init__(self, model: ArmModel, tau_max_nm: np.ndarray, *, gravity_compensation: bool = True) -> None:
        self._model = model
        self._tau_max = np.asarray(tau_max_nm, dtype=float).copy()
        self._neg = -self._tau_max
        self._limits = [(-m, m) for m in self._tau_max.tolist()]
        self._gravity = bool(gravity_compensation)
        self._terms = LawTerms()

    def step(self, q: np.ndarray, qd: np.ndarray, q_des: np.ndarray, qd_des: np.ndarray,
             qdd_des: np.ndarray, stiffness: float) -> LawTerms:
        t = self._terms
        if self._gravity:
            g = t.tau_unclamped_nm
            self._model.gravity(q, out=g)
            g0, g1, g2 = g.tolist()
            (lo0, hi0), (lo1, hi1), (lo2, hi2) = self._limits
            c0, c1, c2 = min(max(g0, lo0), hi0), min(max(g1, lo1), hi1), min(max(g2, lo2), hi2)
            t.tau_nm[:] = (c0, c1, c2)
            t.saturated[:] = (c0 != g0, c1 != g1, c2 != g2)
        return t

    def reset(self) -> None:
        """Nothing to forget (stateless)."""


class SampleClock:
    """Places arm samples on the loop's clock, as the arm's time base allows.

    * ``MONOTONIC`` (a device sampling on its own thread, stamped on
      CLOCK_MONOTONIC, the loop's own timeline): the stamp is used as it is,
      so a late sample looks as old as it is.
    * ``SIMULATED`` (stamps on simulated time that advances a period per write,
      sampled on demand): in lockstep the offset of the first sample is kept
      (both clocks advance a period per tick); paced by the wall clock the
      sample is current when it is read, so it is placed at the tick's time.
    * ``RECORDED`` (a log's timeline): the offset of the first sample is kept.
    """

    __slots__ = ("_fixed_zero", "_every_tick", "_offset_ns")

    def __init__(self, time_base: TimeBase, *, realtime: bool) -> None:
        self._fixed_zero = time_base is TimeBase.MONOTONIC
        self._every_tick = realtime and time_base is TimeBase.SIMULATED
        self._offset_ns: int | None = 0 if self._fixed_zero else None

    def place(self, now_ns: int, stamp_ns: int) -> int:
        """The sample's time on the loop's clock, ns."""
        if self._offset_ns is None or self._every_tick:
            self._offset_ns = now_ns - stamp_ns
        return stamp_ns + self._offset_ns


#: The longest run of missing EMG samples the online filter bridges (10 samples = 50 ms
#: at 200 Hz, about the envelope low-pass's time constant 1 / (2 pi 3 Hz) = 53 ms): a
#: shorter hole only delays the envelope by its length, a longer one leaves state that
#: describes a muscle from before the hole, so the filter restarts (:class:`EmgInput`).
EMG_MAX_BRIDGED_SAMPLES = 10


class EmgInput:
    """The EMG side of the tick: poll without blocking, filter to a stiffness
    factor, keep the time of the newest sample on the loop's clock.

    ``filter`` turns batches into X^sf (:class:`~reflexd.skills.emg.EmgStiffnessFilter`);
    ``stiffness_map.safe_x`` is the value used while the stream is stale.

    Restart after a gap. The filter's state is only valid for the samples that
    follow the ones it has seen, so before the first sample after a *gap* the
    filter is reset (:meth:`~reflexd.skills.emg.EmgStiffnessFilter.reset`) and
    fed only the post-gap samples: its outputs are then exactly those of a
    freshly constructed filter fed them. A gap, once the filter has seen a sample, is any of

    * a silence: the batch arrives more than ``stale_ns`` after the previous
      one (the supervisor's ``emg_stale_ms``, which :meth:`Tick.start` passes;
      the tick used ``safe_x`` meanwhile, the samples bridged nothing);
    * a loss: the batch (or empty batches before it) reports more than
      ``max_bridged_samples`` samples ``lost``;
    * a jump: a step between consecutive sample stamps (from the previous
      batch's last one, and inside the batch) of more than
      ``max_bridged_samples + 1.5`` sample periods (the half period allows for
      a driver's grid re-anchoring), or a stamp that does not increase. A
      jump inside a batch restarts the filter at the sample after it.

    While it re-fills, the restarted filter's output is used from its first
    sample, as at the start of every stream: from its zero state the envelope
    approaches the muscle's level from below (the 3 Hz Butterworth's step
    response is within 5 % after 31 samples, 155 ms, and overshoots by at most
    4.3 %), so the stiffness rises from ``x_min``, the low and safe side, to the
    live value without the step a held ``safe_x`` would make when it ends; and a
    restart is then exactly a fresh start, the same rule the first sample of a
    run follows. Each restart counts in :attr:`restarts` and leaves one event
    (:meth:`take_event`), which the tick logs with the supervisor's events.
    """

    __slots__ = ("emg", "filter", "stiffness_map", "x", "last_ns", "stale_ns", "max_bridged_samples",
                 "restarts", "_t0_ns", "_last_stamp_ns", "_lost", "_event")

    def __init__(self, emg: Emg, stiffness_filter: EmgStiffnessFilter | None,
                 stiffness_map: StiffnessMap | None = None, *, stale_ns: int | None = None,
                 max_bridged_samples: int = EMG_MAX_BRIDGED_SAMPLES) -> None:
        if isinstance(max_bridged_samples, bool) or int(max_bridged_samples) < 0:
            raise ValueError(f"max_bridged_samples must be >= 0, got {max_bridged_samples!r}")
        self.emg = emg
        self.filter = stiffness_filter
        self.stiffness_map = stiffness_map or StiffnessMap()
        self.x = self.stiffness_map.safe_x
        self.last_ns: int | None = None
        self.stale_ns = SupervisorConfig().emg_stale_ns if stale_ns is None else int(stale_ns)
        self.max_bridged_samples = int(max_bridged_samples)
        self.restarts = 0
        self._t0_ns = 0
        self._last_stamp_ns: int | None = None
        self._lost = 0
        self._event: tuple[int, str, dict[str, Any]] | None = None

    def start(self, now_ns: int, stale_ns: int | None = None) -> None:
        """The loop starts: staleness counts from now until a sample comes, and the
        backend is polled with the time since now. ``stale_ns``: the staleness
        limit of the run's supervisor, ns (None keeps the one given before)."""
        self._t0_ns = now_ns
        self.last_ns = now_ns
        if stale_ns is not None:
            self.stale_ns = int(stale_ns)

    def use(self, stiffness_filter: EmgStiffnessFilter, stiffness_map: StiffnessMap) -> None:
        """Filter with another skill's calibration from the next tick on."""
        self.filter, self.stiffness_map = stiffness_filter, stiffness_map
        self.x = stiffness_map.safe_x

    @property
    def activation(self) -> float:
        """The filter's current activation in [0, 1] (0 without a filter)."""
        return 0.0 if self.filter is None else float(self.filter.activation)

    @property
    def has_event(self) -> bool:
        """A restart waits to be logged (:meth:`take_event`)."""
        return self._event is not None

    def take_event(self, state: State) -> Event:
        """The pending restart as a warning event in supervisor ``state`` (and forget it).

        Raises:
            RuntimeError: no restart is pending (check :attr:`has_event`).
        """
        if self._event is None:
            raise RuntimeError("no EMG filter restart to log")
        now_ns, reason, detail = self._event
        self._event = None
        return Event(now_ns, EventKind.WARNING, state, state, reason, detail)

    def poll(self, now_ns: int) -> EmgBatch:
        batch = self.emg.poll(now_ns - self._t0_ns)
        n = len(batch)
        if not n:
            self._lost += batch.lost  # an empty batch can carry a loss count
            return batch
        lost, self._lost = self._lost + batch.lost, 0
        f = self.filter
        if f is not None:
            first = self._restart_at(now_ns, batch, lost) if f.n_samples else None
            if first is None:
                self.x = f.process(batch.samples)
            else:
                f.reset()
                self.x = f.process(batch.samples[first:] if first else batch.samples)
        self._last_stamp_ns = int(batch.stamp_ns[n - 1])
        self.last_ns = now_ns
        return batch

    def _restart_at(self, now_ns: int, batch: EmgBatch, lost: int) -> int | None:
        """The index of the batch's first post-gap sample, or None when there is no gap
        (class docstring); a gap also records the restart's event."""
        silent_ns = now_ns - self.last_ns if self.last_ns is not None else 0
        prev = self._last_stamp_ns
        limit_ns = (self.max_bridged_samples + 1.5) * 1e9 / self.filter.fs_hz
        cut, jump_ns = None, 0
        if prev is not None:
            for i, s in enumerate(batch.stamp_ns.tolist()):
                d = s - prev
                if d <= 0 or d > limit_ns:
                    cut, jump_ns = i, d
                prev = s
        why = []
        if silent_ns > self.stale_ns:
            why.append(f"stale for {silent_ns / 1e6:g} ms (limit {self.stale_ns / 1e6:g} ms)")
        if lost > self.max_bridged_samples:
            why.append(f"{lost} samples lost (more than {self.max_bridged_samples})")
        if cut is not None:
            why.append(f"a step of {jump_ns / 1e6:g} ms between sample stamps")
        if not why:
            return None
        self.restarts += 1
        first = 0 if cut is None else cut
        detail = {"check": Check.EMG_RESTART.value, "stale_ns": int(silent_ns), "lost": int(lost),
                  "stamp_step_ns": int(jump_ns), "first_sample": first, "restarts": self.restarts}
        self._event = (now_ns, "EMG filter restarted after a gap (" + "; ".join(why) + ")", detail)
        return first


class TickRecord:
    """What one tick saw and did; one instance per :class:`Tick`, overwritten
    every tick (copy to keep). The logger packs it as it is.

    Attributes:
        k: the pacer's tick index; stamp_ns: the tick's time on the loop's clock, ns.
        lateness_ns: how late the tick woke; missed: deadlines missed so far.
        cost_ns: wake-up to the end of the write, ns; write_ns: the write alone, ns.
        state: the arm sample read (the backend's object); sample_ns: its time on
            the loop's clock, ns.
        emg: the EMG batch this tick received (possibly empty), or None without EMG.
        reference: (3, 3) tool position, velocity, acceleration, board frame (m, m/s, m/s^2).
        q_ref_rad, qd_ref_rad_s, qdd_ref_rad_s2: (3,) the joint reference (held by
            reference: the joint reference's arrays, or in a passive tick the arm
            state's q and qd and a zero array; never write into them).
        stiffness: the X^sf the law used; activation: the EMG activation;
            source: where the stiffness came from.
        terms: the law's terms (the law's own object).
        tau_nm: (3,) the torque written, N m.
        supervisor_state: the supervisor's state after the check.
        events: the supervisor's events of this tick (the shared empty tuple on most ticks).
    """

    __slots__ = ("k", "stamp_ns", "lateness_ns", "missed", "cost_ns", "write_ns", "state", "sample_ns",
                 "emg", "reference", "q_ref_rad", "qd_ref_rad_s", "qdd_ref_rad_s2", "stiffness",
                 "activation", "source", "terms", "tau_nm", "supervisor_state", "events")

    def __init__(self) -> None:
        self.k = self.stamp_ns = self.lateness_ns = self.missed = 0
        self.cost_ns = self.write_ns = self.sample_ns = 0
        self.state: ArmState | None = None
        self.emg: EmgBatch | None = None
        self.reference = np.zeros((3, 3))
        self.q_ref_rad = np.zeros(3)
        self.qd_ref_rad_s = np.zeros(3)
        self.qdd_ref_rad_s2 = np.zeros(3)
        self.stiffness = 1.0
        self.activation = 0.0
        self.source = StiffnessSource.SKILL
        self.terms = LawTerms()
        self.tau_nm = np.zeros(3)
        self.supervisor_state = State.IDLE
        self.events: Sequence[Event] = _NO_EVENTS


class Tick:
    """One control tick on an open arm (module docstring).

    Args:
        arm: the arm (opened by the caller before :meth:`start`).
        law: the control law; its ``tau_nm`` is the command the supervisor checks.
        supervisor: the run's supervisor (the caller drives its requests).
        joint_reference: tool reference -> joint reference; needed with a reference.
        reference: the task to follow, or None for a passive tick (the measured
            state is the reference, the stiffness is the safe value).
        emg: the EMG input, or None: the stiffness then comes from the reference's
            profile (and is not checked for staleness).
        realtime: the loop is paced by a wall or device clock (not lockstep).
        hold_between_tasks: in IDLE and STOPPING, add the gravity torque of the
            current pose to the supervisor's command (clipped to the limits): a
            serving daemon holds the arm passively between tasks and its stop
            ramp ends in that hold instead of letting the arm sag. FAULT and
            ESTOP still end in the supervisor's zero.
    """

    def __init__(self, arm: Arm, law: Law, supervisor: Supervisor, *,
                 joint_reference: JointReference | None = None, reference: Reference | None = None,
                 emg: EmgInput | None = None, realtime: bool = False,
                 hold_between_tasks: bool = False) -> None:
        if reference is not None and joint_reference is None:
            raise ValueError("Tick: a reference needs a joint_reference")
        self.arm, self.law, self.supervisor = arm, law, supervisor
        self.joint_reference, self.reference, self.emg = joint_reference, reference, emg
        self.hold_between_tasks = bool(hold_between_tasks)
        self.record = TickRecord()
        # a joint reference that takes the (3, 3) rows whole (JointReference.step_rows)
        self._jr_rows = getattr(joint_reference, "step_rows", None)
        self._samples = SampleClock(arm.time_base, realtime=realtime)
        self._model = arm.model
        self._tau_max = np.asarray(arm.limits.tau_max_nm, dtype=float) * 0.999
        self._neg_tau_max = -self._tau_max
        self._hold = np.zeros(3)
        self._zero3 = np.zeros(3)

    def start(self, now_ns: int) -> None:
        """The loop's first deadline is now: EMG staleness counts from here, and the
        supervisor is armed and started (RUNNING) so the first tick is checked.

        Raises:
            RuntimeError: the supervisor refused (it is latched in FAULT or ESTOP,
                or not IDLE); its reason is the message.
        """
        if self.emg is not None:
            self.emg.start(now_ns, self.supervisor.config.emg_stale_ns)
        for request in (self.supervisor.arm, self.supervisor.start):
            verdict = request(now_ns)
            if not verdict:
                raise RuntimeError(verdict.reason)

    def follow(self, reference: Reference) -> None:
        """Follow another task from the next tick on (the law's memory is reset)."""
        self.reference = reference
        self.law.reset()

    def fail(self, now_ns: int, exc: BaseException) -> None:
        """An exception ended the tick or the loop around it: drive the supervisor to
        FAULT and command its safe torque while the arm is open (libfranka's rule:
        stop the motion, then let the exception propagate). Never raises; an arm
        that cannot take the command is logged (closing it commands zero)."""
        safe = self.supervisor.on_exception(now_ns, exc)
        if self.arm.is_open:
            try:
                self.arm.write(safe)
            except Exception:  # the arm itself failed: nothing more can be commanded from here
                log.exception("could not command the safe torque")

    def step(self, now_ns: int, k: int = 0, lateness_ns: int = 0, missed: int = 0) -> TickRecord:
        """Run one tick at ``now_ns`` and return its record.

        ``k``, ``lateness_ns`` and ``missed`` are the pacer's tick index, the
        wake-up's lateness and its running count of missed deadlines (the
        supervisor's loop-health check works on the count).

        Raises:
            whatever a backend, the reference or the law raises, after the
            supervisor has gone to FAULT and its safe torque was commanded.
        """
        rec = self.record
        sup = self.supervisor
        c0 = time.perf_counter_ns()
        try:
            s = self.arm.read()
            sample_ns = self._samples.place(now_ns, s.stamp_ns)
            emg = self.emg
            batch = emg.poll(now_ns) if emg is not None else None
            ref = self.reference
            if ref is not None:
                rows = ref.position.step()
                x_skill = float(ref.stiffness.step()[0, 0])
                if emg is None:
                    x_sf, src = x_skill, StiffnessSource.SKILL
                elif sup.stiffness_ok(now_ns, emg.last_ns):
                    x_sf, src = emg.x, StiffnessSource.EMG
                else:
                    x_sf, src = emg.stiffness_map.safe_x, StiffnessSource.SAFE
                jr_rows = self._jr_rows
                if jr_rows is not None:
                    q_d, qd_d, qdd_d = jr_rows(rows)
                else:
                    q_d, qd_d, qdd_d = self.joint_reference.step(rows[0], rows[1], rows[2])
            else:
                rows = None
                x_sf, src = (1.0 if emg is None else emg.stiffness_map.safe_x), StiffnessSource.SAFE
                q_d, qd_d, qdd_d = s.q_rad, s.qd_rad_s, self._zero3
            terms = self.law.step(s.q_rad, s.qd_rad_s, q_d, qd_d, qdd_d, x_sf)
            tau = sup.check(now_ns, s, terms.tau_nm, None if emg is None else emg.last_ns, missed,
                            sample_ns=sample_ns)
            if self.hold_between_tasks and sup.state in (State.IDLE, State.STOPPING):
                hold = self._hold
                self._model.gravity(s.q_rad, out=hold)
                hold += tau
                np.clip(hold, self._neg_tau_max, self._tau_max, out=hold)
                tau = hold
            c1 = time.perf_counter_ns()
            self.arm.write(tau)
        except Exception as exc:
            self.fail(now_ns, exc)
            raise
        c2 = time.perf_counter_ns()
        rec.k, rec.stamp_ns, rec.lateness_ns, rec.missed = k, now_ns, lateness_ns, missed
        rec.cost_ns, rec.write_ns = c2 - c0, c2 - c1
        rec.state, rec.sample_ns, rec.emg = s, sample_ns, batch
        # slice assignment: the same copy as np.copyto at a third of its call cost
        if rows is not None:
            rec.reference[:] = rows
        else:
            rec.reference[0] = s.p_board_tool_m
            rec.reference[1:] = 0.0
        # by reference: the joint reference's own arrays (overwritten by its next step, as
        # the record is by the next tick), or the arm state's in a passive tick
        rec.q_ref_rad, rec.qd_ref_rad_s, rec.qdd_ref_rad_s2 = q_d, qd_d, qdd_d
        rec.stiffness, rec.source = x_sf, src
        rec.activation = 0.0 if emg is None else emg.activation
        rec.terms = terms
        rec.tau_nm[:] = tau
        rec.supervisor_state = sup.state
        # most ticks have no event: no list is made for them
        rec.events = sup.drain_events() if sup.has_events else _NO_EVENTS
        if emg is not None and emg.has_event:  # the EMG filter's restart, with the supervisor's events
            rec.events = [*rec.events, emg.take_event(sup.state)]
        return rec
