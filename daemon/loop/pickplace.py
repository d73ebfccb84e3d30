"""Pick and place as a task: grasp at the start, carry along the reference, place at the goal.

:class:`PickPlace` is a small state machine the runner drives between ticks
(its housekeeping), never inside the tick: it talks to the gripper through a
:class:`~reflexd.daemon.loop.gripper_link.GripperLink` (non-blocking slots; a
device's serial I/O runs on the link's worker thread) and switches what the
tick follows with :meth:`~reflexd.daemon.loop.tick.Tick.follow`. Phases
(``/gripper/state`` field ``phase``):

``grasp``
    The arm holds the task's start (a reference standing still there, at the
    skill's first stiffness) and the jaw closes to ``closed_rad`` with
    ``grip_current_a``. Once a reading taken after that command shows the jaw at
    rest, the grasp is judged by the gripper's feedback alone: stopped at least
    ``grasp_min_gap_rad`` short of closed, pressing with at least
    ``grasp_current_fraction`` of the grip current (something is between the
    fingers), having closed at least that gap from ``open_rad`` (a reading taken
    as the jaw sets off is not one), is a grasp; a jaw closed to within that gap, or still moving after
    ``grasp_timeout_s``, is not, and the task stops: a FAULT (latched, as every
    FAULT) with the reason, e.g. "grasp failed: the jaw closed to 1.5 rad with
    0.01 A, no object between the fingers"; the arm gets the supervisor's safe
    torque.
``carry``
    The task's reference, from its first sample. The jaw position at the grasp
    is kept; closing more than ``drop_margin_rad`` beyond it means the object
    is gone (in simulation the object's detachment counts too): a drop, an
    ``/events`` warning or a FAULT as ``on_drop`` says. The carry ends when the
    reference is used up and the tool has settled (within ``settle_error_m`` of
    the goal and its joints below 0.05 rad/s), or ``settle_timeout_s`` after the
    reference ended.
``release``
    The arm holds the goal and the jaw opens to ``open_rad``; once the jaw is
    there and at rest the task is done (``done``), and the runner ends it as it
    ends any task (the stop ramp; a serving daemon returns to its hold). A jaw
    that does not open within ``release_timeout_s`` is a gripper error.

Gripper errors (the link's I/O failing, a hardware error bit, a jaw that does
not open) are an ``/events`` warning (once per kind until it clears) or a FAULT,
as ``on_gripper_error`` says. The gripper is read every ``poll_ticks`` ticks
(10 at 1 kHz: 100 Hz) and each reading goes to ``/gripper/state``, with the
simulated object's pose to ``/sim/object`` when the gripper is the simulated
one; also between tasks, with phase ``none``. With each reading go what the
machine decided by besides the jaw: the ticks run, the link's ``applied``
command (its number and values) and whether the link reported an error, so
that a replay (:mod:`reflexd.daemon.loop.gripper_replay`) feeds the machine the
same snapshots at the same ticks.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from enum import IntEnum
from typing import Any

import numpy as np

from reflexd.daemon.config.gripper import GripperSection
from reflexd.daemon.loop.gripper_link import GripperLink, GripperSnapshot
from reflexd.daemon.loop.tick import Reference, Tick, TickRecord
from reflexd.daemon.safety.supervisor import Supervisor
from reflexd.daemon.safety.types import Check, State

__all__ = ["HoldStill", "Phase", "PickPlace", "PickPlaceSettings", "hold_reference"]

log = logging.getLogger(__name__)

#: joints slower than this have settled, rad/s
_SETTLED_RAD_S = 0.05
#: a jaw within this of its goal position is there, rad
_AT_GOAL_RAD = 0.05


class Phase(IntEnum):
    """The pick-and-place phase; its code is its index in
    :data:`~reflexd.daemon.runlog.records.PICK_PLACE_PHASES`."""

    NONE = 0
    GRASP = 1
    CARRY = 2
    RELEASE = 3
    DONE = 4
    FAILED = 5


_KEYS = GripperSection()


@dataclass(frozen=True)
class PickPlaceSettings:
    """How the gripper is used (the ``[gripper]`` keys of the same names; module docstring).

    Attributes:
        open_rad, closed_rad: the jaw's open and closed positions, rad (either order).
        grip_current_a: the current limit the jaw grips with, A.
        grasp_min_gap_rad, grasp_current_fraction: the grasp check.
        drop_margin_rad: closing this far beyond the grasp position is a drop, rad.
        grasp_timeout_s, release_timeout_s, settle_timeout_s: s.
        settle_error_m: the tool within this of the goal has arrived, m.
        on_drop, on_gripper_error: ``"warn"`` or ``"fault"``.
        io_error_s: a link error counts once it has lasted this long, s.
        poll_ticks: the gripper is read every this many ticks.
    """

    # the defaults are the [gripper] section's (one source for both)
    open_rad: float = _KEYS.open_rad
    closed_rad: float = _KEYS.closed_rad
    grip_current_a: float = _KEYS.grip_current_a
    grasp_min_gap_rad: float = _KEYS.grasp_min_gap_rad
    grasp_current_fraction: float = _KEYS.grasp_current_fraction
    drop_margin_rad: float = _KEYS.drop_margin_rad
    grasp_timeout_s: float = _KEYS.grasp_timeout_s
    release_timeout_s: float = _KEYS.release_timeout_s
    settle_timeout_s: float = _KEYS.settle_timeout_s
    settle_error_m: float = _KEYS.settle_error_m
    on_drop: str = _KEYS.on_drop
    on_gripper_error: str = _KEYS.on_gripper_error
    poll_ticks: int = 10  # [gripper] poll_hz at the default 1 kHz
    io_error_s: float = _KEYS.io_error_s

    @classmethod
    def from_section(cls, section: GripperSection, rate_hz: float) -> PickPlaceSettings:
        """The settings of a ``[gripper]`` section at the control rate ``rate_hz`` (Hz)."""
        keys = {f.name: getattr(section, f.name) for f in fields(cls) if f.name != "poll_ticks"}
        return cls(**keys, poll_ticks=max(1, round(rate_hz / section.poll_hz)))

    @property
    def closing(self) -> float:
        """+1 when closing increases the position, -1 when it decreases it."""
        return 1.0 if self.closed_rad > self.open_rad else -1.0


class HoldStill:
    """A reference stepper standing still at one point: rows (position, 0, 0); never done."""

    def __init__(self, value: np.ndarray) -> None:
        v = np.asarray(value, dtype=float).reshape(-1)
        self._rows = np.zeros((3, v.shape[0]))
        self._rows[0] = v

    def step(self) -> np.ndarray:
        return self._rows

    @property
    def done(self) -> bool:
        return False


def hold_reference(point_m: np.ndarray, stiffness: float) -> Reference:
    """A :class:`Reference` holding the tool at ``point_m`` with a constant stiffness."""
    return Reference(HoldStill(point_m), HoldStill(np.array([stiffness])), 0)


class PickPlace:
    """The pick-and-place machine and the gripper's log (module docstring).

    Args:
        link: the gripper's link (opened and closed with :meth:`open` / :meth:`close`).
        settings: how the gripper is used.
        supervisor, tick: the run's (a failure trips the supervisor; the phases
            switch what the tick follows).
        object_pose: the simulated object's ``() -> (p_board_m, quat, held) | None``
            (the ``/sim/object`` channel and the simulated drop), or None.
    """

    def __init__(self, link: GripperLink, settings: PickPlaceSettings, supervisor: Supervisor, tick: Tick,
                 object_pose: Callable[[], tuple[np.ndarray, np.ndarray, bool] | None] | None = None) -> None:
        self.link, self.settings, self.supervisor, self.tick = link, settings, supervisor, tick
        self._object_pose = object_pose
        self.phase = Phase.NONE
        self._count = 0
        self._ticks = 0  # service() calls: the ticks run (logged with each reading)
        self._reference: Reference | None = None
        self._start = self._goal = np.zeros(3)
        self._x_start = self._x_goal = 1.0
        self._t_phase: int | None = None
        self._seq = 0
        self._grasp_rad = math.nan
        self._carry_ticks = 0
        self._dropped = False
        self._errors: set[str] = set()
        self._io_since: int | None = None  # when the link's current failure began, ns
        self._t_finished: int | None = None
        #: the reason the machine failed ("" while it has not)
        self.failure = ""

    # -- lifecycle ---------------------------------------------------------------
    def open(self) -> None:
        self.link.open()

    def close(self) -> None:
        """Close the link (the worker, then the gripper). Never raises: it runs on the way
        out, where the stop's latch and the log must still be kept."""
        try:
            self.link.close()
        except Exception:
            log.exception("%s: closing the gripper failed", self.link.name)

    @property
    def active(self) -> bool:
        """A pick-and-place task is under way (grasp, carry or release)."""
        return self.phase in (Phase.GRASP, Phase.CARRY, Phase.RELEASE)

    @property
    def finished(self) -> bool:
        """The object has been placed and the jaw opened: the task may end."""
        return self.phase == Phase.DONE

    def begin(self, reference: Reference, start_m: np.ndarray, goal_m: np.ndarray,
              stiffness: tuple[float, float] = (1.0, 1.0)) -> None:
        """Start a pick and place along ``reference`` (from ``start_m`` to ``goal_m``, m;
        ``stiffness`` the skill's first and last X^sf): the arm holds the start and the
        jaw closes (the phase's clock starts at the next :meth:`service`)."""
        s = self.settings
        self._reference = reference
        self._start, self._goal = np.array(start_m, dtype=float), np.array(goal_m, dtype=float)
        self._x_start, self._x_goal = float(stiffness[0]), float(stiffness[1])
        self._dropped, self.failure, self._errors = False, "", set()
        self._io_since = None
        self._carry_ticks, self._t_finished = 0, None
        self.tick.follow(hold_reference(self._start, self._x_start))
        self._enter(Phase.GRASP, None)
        self._seq = self.link.command(s.closed_rad, s.grip_current_a)

    def stand_aside(self) -> None:
        """A plain task follows (no pick and place): the phase is ``none`` from now on, so
        the last pick and place's ``done`` does not end it."""
        self._enter(Phase.NONE, None)

    # -- between ticks -----------------------------------------------------------
    def service(self, now_ns: int, rec: TickRecord, logger: Any) -> None:
        """Called after every tick (the runner's housekeeping): every ``poll_ticks`` ticks
        the gripper is read, logged and the phase advanced."""
        if self.phase == Phase.CARRY:
            self._carry_ticks += 1
        self._ticks += 1
        self._count += 1
        if self._count < self.settings.poll_ticks:
            return
        self._count = 0
        snap = self.link.poll()
        self._log(now_ns, snap, logger)
        if self._t_phase is None:
            self._t_phase = now_ns
        sup_state = self.supervisor.state
        if self.active and sup_state != State.RUNNING:
            # stopped from outside (a stop, an estop, a fault of the tick's): the task is over
            # and the jaw stays as it is (an object held stays held)
            self.failure = self.failure or f"interrupted in {self.phase.name.lower()} ({sup_state.value})"
            self._enter(Phase.FAILED, now_ns)
            return
        if self.phase in (Phase.DONE, Phase.FAILED) and sup_state == State.IDLE:
            self._enter(Phase.NONE, now_ns)  # between tasks
        self._check_health(now_ns, snap)
        st = snap.state
        if st is None or snap.applied < self._seq:
            return
        if self.phase == Phase.GRASP:
            self._judge_grasp(now_ns, st, logger)
        elif self.phase == Phase.CARRY:
            self._carry(now_ns, rec, st, logger)
        elif self.phase == Phase.RELEASE:
            self._release(now_ns, st, logger)

    def _enter(self, phase: Phase, now_ns: int | None) -> None:
        self.phase, self._t_phase = phase, now_ns

    def _elapsed_s(self, now_ns: int) -> float:
        return 0.0 if self._t_phase is None else (now_ns - self._t_phase) * 1e-9

    def _judge_grasp(self, now_ns: int, st: Any, logger: Any) -> None:
        s = self.settings
        gap = s.closing * (s.closed_rad - st.position_rad)
        pressing = s.closing * st.current_a >= s.grasp_current_fraction * s.grip_current_a
        # a reading taken as the jaw sets off (at rest, the current already high) is no grasp
        travelled = s.closing * (st.position_rad - s.open_rad) >= s.grasp_min_gap_rad
        if not st.moving and gap >= s.grasp_min_gap_rad and pressing and travelled:
            self._grasp_rad = st.position_rad
            self._info(logger, now_ns, "pick and place: grasp confirmed", {
                "position_rad": f"{st.position_rad:.4g}", "current_a": f"{st.current_a:.4g}"})
            assert self._reference is not None
            self.tick.follow(self._reference)
            self._carry_ticks = 0
            self._enter(Phase.CARRY, now_ns)
            return
        timed_out = self._elapsed_s(now_ns) >= s.grasp_timeout_s
        if st.moving and not timed_out:
            return
        if gap < s.grasp_min_gap_rad:
            why = (f"grasp failed: the jaw closed to {st.position_rad:.3g} rad with {st.current_a:.3g} A, "
                   "no object between the fingers")
        elif not timed_out and not (pressing and travelled):
            return  # not under way yet, or stopped short with the current still rising
        else:
            why = (f"grasp failed: after {s.grasp_timeout_s:g} s the jaw is at {st.position_rad:.3g} rad "
                   f"with {st.current_a:.3g} A{', moving' if st.moving else ''} (a grasp is the jaw at rest "
                   f"at least {s.grasp_min_gap_rad:g} rad short of closed, pressing with at least "
                   f"{s.grasp_current_fraction * s.grip_current_a:.3g} A)")
        self._fail(now_ns, why, {"position_rad": f"{st.position_rad:.4g}",
                                 "current_a": f"{st.current_a:.4g}"})

    def _carry(self, now_ns: int, rec: TickRecord, st: Any, logger: Any) -> None:
        s = self.settings
        if not self._dropped:
            closed_beyond = s.closing * (st.position_rad - self._grasp_rad) > s.drop_margin_rad
            pose = None if self._object_pose is None else self._object_pose()
            detached = pose is not None and not pose[2]
            if closed_beyond or detached:
                self._dropped = True
                what = (f"the jaw closed to {st.position_rad:.3g} rad, beyond the grasp at "
                        f"{self._grasp_rad:.3g} rad" if closed_beyond else "the simulated object came loose")
                self._react(now_ns, s.on_drop, f"object dropped during the carry: {what}",
                            {"position_rad": f"{st.position_rad:.4g}", "grasp_rad": f"{self._grasp_rad:.4g}"})
                if self.phase != Phase.CARRY:
                    return
        assert self._reference is not None
        if not self._reference.finished(self._carry_ticks):
            return
        if self._t_finished is None:
            self._t_finished = now_ns
        err = float(np.linalg.norm(rec.state.p_board_tool_m - self._goal))
        settled = err <= s.settle_error_m and float(np.abs(rec.state.qd_rad_s).max()) <= _SETTLED_RAD_S
        if settled or (now_ns - self._t_finished) * 1e-9 >= s.settle_timeout_s:
            self.tick.follow(hold_reference(self._goal, self._x_goal))
            self._seq = self.link.command(s.open_rad, s.grip_current_a)
            self._info(logger, now_ns, "pick and place: at the goal, releasing",
                       {"goal_error_mm": f"{err * 1e3:.3f}", "settled": str(settled).lower()})
            self._enter(Phase.RELEASE, now_ns)

    def _release(self, now_ns: int, st: Any, logger: Any) -> None:
        s = self.settings
        if abs(st.position_rad - s.open_rad) <= _AT_GOAL_RAD and not st.moving:
            self._info(logger, now_ns, "pick and place: placed", {"position_rad": f"{st.position_rad:.4g}"})
            self._enter(Phase.DONE, now_ns)
        elif self._elapsed_s(now_ns) >= s.release_timeout_s:
            self._react(now_ns, s.on_gripper_error,
                        f"gripper error: the jaw did not open within {s.release_timeout_s:g} s "
                        f"(at {st.position_rad:.3g} rad, {st.current_a:.3g} A)", {"kind": "release"})
            if self.phase == Phase.RELEASE:
                self._enter(Phase.DONE, now_ns)

    def _check_health(self, now_ns: int, snap: GripperSnapshot) -> None:
        """The link's errors and the hardware error bits: reported once per kind until they clear."""
        kinds = {}
        if snap.error:
            # a transient failure (one lost status packet) is no error: it counts once
            # the link has failed for io_error_s without a good reading
            if self._io_since is None:
                self._io_since = now_ns
            if (now_ns - self._io_since) * 1e-9 >= self.settings.io_error_s:
                kinds["io"] = f"gripper error: {snap.error}"
        else:
            self._io_since = None
        if snap.state is not None and snap.state.hardware_error:
            kinds["hardware"] = f"gripper error: hardware error bits 0x{snap.state.hardware_error:02X}"
        for kind, why in kinds.items():
            if kind not in self._errors:
                self._errors.add(kind)
                policy = self.settings.on_gripper_error if self.active else "warn"
                self._react(now_ns, policy, why, {"kind": kind})
        self._errors &= set(kinds)

    def _react(self, now_ns: int, policy: str, why: str, detail: dict[str, str]) -> None:
        """A warning event, or (``"fault"``) the task's failure."""
        log.warning("%s: %s", self.link.name, why)
        if policy == "fault" and self.active:
            self._fail(now_ns, why, detail)
        else:
            self.supervisor.warn(now_ns, Check.GRIPPER, why, {"phase": self.phase.name.lower(), **detail})

    def _fail(self, now_ns: int, why: str, detail: dict[str, str]) -> None:
        """The task stops: a FAULT with the reason (the arm gets the safe torque)."""
        self.failure = why
        log.error("%s: %s", self.link.name, why)
        self.supervisor.trip(now_ns, Check.GRIPPER, why, {"phase": self.phase.name.lower(), **detail})
        self._enter(Phase.FAILED, now_ns)

    @staticmethod
    def _info(logger: Any, now_ns: int, reason: str, detail: dict[str, str]) -> None:
        if logger is not None:
            logger.log_event(now_ns, "info", reason=reason, detail=detail)

    def _log(self, now_ns: int, snap: GripperSnapshot, logger: Any) -> None:
        if logger is None:
            return
        st = snap.state
        if st is not None:
            nan = math.nan
            logger.log_gripper(now_ns, st.position_rad, st.current_a, st.moving, st.hardware_error,
                               int(self.phase), self._ticks, snap.applied,
                               snap.command if snap.command is not None else (nan, nan), bool(snap.error))
        if self._object_pose is not None:
            pose = self._object_pose()
            if pose is not None:
                logger.log_sim_object(now_ns, pose[0], pose[1], pose[2])
