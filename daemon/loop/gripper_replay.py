"""Replay a pick and place's gripper from its log: the logged readings, poll by poll.

A pick and place is timed by the gripper's feedback (how long the arm holds the
start while the jaw closes, when it releases at the goal), so a replay of its
commands must give the machine (:mod:`reflexd.daemon.loop.pickplace`) what the
run's machine saw. What the machine decides by, at each poll (every
``poll_ticks`` ticks), is the link's :class:`~reflexd.daemon.loop.gripper_link.GripperSnapshot`
(the reading, the number of the last command sent before it, whether the link
reported an error) and, with the simulated gripper, whether the object is still
held; all of it is logged with the reading on ``/gripper/state`` (and
``/sim/object``). :class:`ReplayLink` stands in the link's place (the same
``command`` / ``poll`` slots, a :class:`ReplayGripper` behind them): the ``n``-th
poll, after ``n * poll_ticks`` ticks, returns the snapshot of the reading logged
at that tick, so the machine makes the same decisions at the same ticks.

What does not line up ends the replay with a note (:attr:`ReplayLink.note`),
never a crash: the link calls ``on_end`` (the replay's arm then ends the run at
the next tick, so the commands up to the poll are still compared) and answers
with an empty snapshot. A mismatch is

- a poll that finds no reading logged at its tick once the run had readings (a
  reading removed or dropped; before the first reading the link has none, as in
  the run), or readings that run out while the replay still polls;
- a reading logged at a tick the replay did not poll at;
- a reading that follows a command the replayed machine has not sent, or whose
  command (position, current: bit for bit) is not the one the replayed machine
  sent with that number (a command never logged).

Decisions where the log is silent: a link error is logged as a fact, not its
text, so a replayed gripper error's reason reads "a link error (logged without
its text)"; a poll the run had no reading at (a threaded link before its first
transaction) is not logged, so the replay gives no reading there either, with no
error. Logs whose ``/gripper/state`` has no ``tick`` (an older reflexd) are
refused by :func:`gripper_track`, naming why.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from reflexd.daemon.loop.gripper_link import GripperLink, GripperSnapshot
from reflexd.daemon.runlog.read import ReplayLogError, RunLog
from reflexd.drivers.gripper import Gripper, GripperLimits, GripperState

__all__ = ["LINK_ERROR_TEXT", "GripperReading", "GripperTrack", "ReplayGripper", "ReplayLink",
           "gripper_track"]

#: the error a replayed link reports where the log says the run's link had one
LINK_ERROR_TEXT = "a link error (logged without its text)"

_EMPTY = GripperSnapshot(None, 0, "")


@dataclass(frozen=True)
class GripperReading:
    """One logged poll: the snapshot the run's machine saw (module docstring).

    Attributes:
        tick: ticks run at the poll.
        state: the reading (its stamp the poll's log time).
        applied: the number of the last command sent before it (0: none).
        command: that command (rad, A), or None before the first.
        link_error: the link reported an error.
        sim_object: the simulated object's logged (position, quaternion, held) at the poll
            (None: no ``/sim/object`` there).
    """

    tick: int
    state: GripperState
    applied: int
    command: tuple[float, float] | None
    link_error: bool
    sim_object: tuple[np.ndarray, np.ndarray, bool] | None = None

    def snapshot(self) -> GripperSnapshot:
        return GripperSnapshot(self.state, self.applied, LINK_ERROR_TEXT if self.link_error else "",
                               self.command)


@dataclass(frozen=True)
class GripperTrack:
    """The logged polls in tick order, and whether the run had a simulated object."""

    readings: tuple[GripperReading, ...]
    has_object: bool


def _num(d: dict[str, Any], key: str, nullable: bool = False) -> float:
    v = d[key]
    if v is None and nullable:
        return math.nan
    if type(v) not in (int, float):
        raise ValueError(f"{key}: expected a number, got {v!r}")
    return float(v)


def _int(d: dict[str, Any], key: str) -> int:
    v = d[key]
    if type(v) is not int or v < 0:
        raise ValueError(f"{key}: expected an integer >= 0, got {v!r}")
    return v


def _bool(d: dict[str, Any], key: str) -> bool:
    v = d[key]
    if type(v) is not bool:
        raise ValueError(f"{key}: expected true or false, got {v!r}")
    return v


def _objects(log: RunLog) -> dict[int, tuple[np.ndarray, np.ndarray, bool]]:
    out = {}
    for d in log.sim_object:
        try:
            p, q = np.array(d["p_board_m"], dtype=float), np.array(d["quat_board_xyzw"], dtype=float)
            if p.shape != (3,) or q.shape != (4,):
                raise ValueError("expected 3 position and 4 quaternion numbers")
            out[d["stamp_ns"]] = (p, q, _bool(d, "held"))
        except (KeyError, ValueError, TypeError) as e:
            raise ReplayLogError(log.path, f"/sim/object message at log time {d['stamp_ns']} ns does not "
                                           f"read: {type(e).__name__}: {e}") from None
    return out


def gripper_track(log: RunLog) -> GripperTrack:
    """The log's gripper polls (module docstring).

    Raises:
        ReplayLogError: readings without their tick (an older reflexd: the pick and place
            cannot be replayed, with the reason), or a reading that does not read (named).
    """
    objects = _objects(log)
    readings = []
    for d in log.gripper:
        stamp = d["stamp_ns"]
        if "tick" not in d or "applied" not in d or d["tick"] == -1:
            raise ReplayLogError(log.path, (
                f"the /gripper/state reading at log time {stamp} ns has no tick and command sequence "
                "(recorded by an older reflexd): a pick and place's grasp and release were timed by "
                "the gripper's feedback, which this log cannot feed back, so it cannot be replayed"))
        try:
            cmd = (_num(d, "command_rad", True), _num(d, "command_a", True))
            applied = _int(d, "applied")
            state = GripperState(stamp, _num(d, "position_rad"), _num(d, "current_a"), _bool(d, "moving"),
                                 _int(d, "hardware_error"))
            readings.append(GripperReading(_int(d, "tick"), state, applied, cmd if applied else None,
                                           _bool(d, "link_error"), objects.get(stamp)))
        except (KeyError, ValueError, TypeError) as e:
            raise ReplayLogError(log.path, f"/gripper/state message at log time {stamp} ns does not read: "
                                           f"{type(e).__name__}: {e}") from None
    ticks = [r.tick for r in readings]
    if any(b <= a for a, b in zip(ticks, ticks[1:], strict=False)):
        raise ReplayLogError(log.path, "the /gripper/state readings' ticks do not rise: not one run's polls")
    return GripperTrack(tuple(readings), bool(objects))


class ReplayGripper(Gripper):
    """The gripper behind a :class:`ReplayLink`: its state is the reading of the current
    poll; it computes only (the link calls it on the loop thread); with a log of the
    simulated gripper, the object's logged pose and hold (``object_pose``, ``holding``)."""

    backend = "replay"
    io_blocks = False

    def __init__(self, link: ReplayLink, has_object: bool) -> None:
        super().__init__()
        self._link = link
        if has_object:
            self.object_pose = self._object_pose

    @property
    def limits(self) -> GripperLimits:
        # the run checked its commands against its gripper's limits; the replay compares them
        return GripperLimits(-1e9, 1e9, 1e9)

    @property
    def holding(self) -> bool:
        got = self._link.current.sim_object if self._link.current is not None else None
        return bool(got is not None and got[2])

    def _object_pose(self) -> tuple[np.ndarray, np.ndarray] | None:
        got = self._link.current.sim_object if self._link.current is not None else None
        return None if got is None else (got[0], got[1])

    def _open(self) -> None:
        return

    def _close(self) -> None:
        return

    def _command(self, position_rad: float, current_limit_a: float) -> None:
        return

    def _state(self) -> GripperState:
        cur = self._link.current
        return GripperState(0, math.nan, math.nan, False, 0) if cur is None else cur.state

    def _recover(self) -> None:
        return


class ReplayLink(GripperLink):
    """A :class:`GripperLink` whose polls return the logged snapshots (module docstring).

    Args:
        track: the log's polls.
        poll_ticks: the run's ``poll_ticks`` (the ``n``-th poll comes after ``n * poll_ticks`` ticks).
        on_end: called once with the note when the log and the replay part.
    """

    def __init__(self, track: GripperTrack, poll_ticks: int, on_end: Callable[[str], None]) -> None:
        self.track, self.poll_ticks, self._on_end = track, int(poll_ticks), on_end
        self._next = 0
        self._polls = 0
        self.sent: list[tuple[float, float]] = []
        #: the reading of the current poll (None: none at this poll)
        self.current: GripperReading | None = None
        #: why the replay of the gripper ended early ("" while it has not)
        self.note = ""
        super().__init__(ReplayGripper(self, track.has_object))

    @property
    def left(self) -> int:
        """Logged readings no poll has taken."""
        return len(self.track.readings) - self._next

    def command(self, position_rad: float, current_limit_a: float) -> int:
        """Note the replayed machine's command; its number, as the run's link numbered it."""
        self.sent.append((float(position_rad), float(current_limit_a)))
        return len(self.sent)

    def poll(self) -> GripperSnapshot:
        """The snapshot logged at this poll's tick (module docstring)."""
        self._polls += 1
        self.current = None
        if self.note:
            return _EMPTY
        tick = self._polls * self.poll_ticks
        rs = self.track.readings
        r = rs[self._next] if self._next < len(rs) else None
        seen = self._next > 0
        if r is None or r.tick > tick:
            if not seen:
                return _EMPTY  # no reading yet, as in the run
            if r is None:
                return self._end(f"the log's gripper readings end at tick {rs[-1].tick}, and the replay "
                                 f"polled again after {tick} ticks")
            return self._end(f"no /gripper/state reading logged at tick {tick} (the readings go from tick "
                             f"{rs[self._next - 1].tick} to {r.tick}: removed or dropped)")
        if r.tick < tick:
            return self._end(f"the log has a gripper reading at tick {r.tick}, where the replay did not "
                             f"poll (it polled after {tick} ticks): the polls do not line up")
        if r.applied > len(self.sent):
            return self._end(f"the gripper reading at tick {tick} follows command #{r.applied}, which the "
                             f"replayed machine has not sent (it sent {len(self.sent)})")
        if r.applied and not _same(r.command, self.sent[r.applied - 1]):
            q, i = self.sent[r.applied - 1]
            return self._end(f"gripper command #{r.applied} was logged as {r.command} at tick {tick}; the "
                             f"replayed machine asked for ({q!r}, {i!r})")
        self._next += 1
        self.current = r
        return r.snapshot()

    def unsent_note(self) -> str:
        """A note when the replayed machine sent commands the log never shows applied, else ""."""
        logged = max((r.applied for r in self.track.readings[:self._next]), default=0)
        if len(self.sent) > logged and not self.note:
            q, i = self.sent[logged]
            return (f"the replayed machine sent gripper command #{logged + 1} ({q:.4g} rad, {i:.4g} A), "
                    "which no logged reading follows")
        return ""

    def _end(self, note: str) -> GripperSnapshot:
        self.note = note
        self._on_end(note)
        return _EMPTY


def _same(logged: tuple[float, float] | None, sent: tuple[float, float]) -> bool:
    """Bit for bit (a NaN never matches: the log has no command there)."""
    return logged is not None and logged[0] == sent[0] and logged[1] == sent[1]
