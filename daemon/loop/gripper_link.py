"""The control loop's line to a gripper: non-blocking slots, the device's I/O on a worker thread.

A gripper on a serial bus answers in milliseconds per transaction, which a 1 kHz
loop cannot wait for. :class:`GripperLink` stands between them: the loop calls
:meth:`GripperLink.command` (a goal into a one-deep slot: the latest wins) and
:meth:`GripperLink.poll` (the latest :class:`GripperSnapshot`), neither of which
waits on the device. For a gripper whose calls wait on I/O
(:attr:`~reflexd.drivers.gripper.Gripper.io_blocks`) a worker thread owns the
device: every ``period_s`` it sends the pending command, if any, then reads the
state and publishes it. A gripper that only computes (the simulated one, part
of the simulation's physics) is called on the loop thread by the same two
methods, so the loop's side does not change.

Errors never reach the loop as exceptions: a refused command, a timeout or a
lost line is kept as :attr:`GripperSnapshot.error` (the worker goes on trying
every period; the loop decides what it means), and the device's hardware error
bits travel in the state.

Lifecycle: :meth:`open` (opens the gripper, starts the worker), :meth:`close`
(stops the worker within ``JOIN_S``, then closes the gripper: a Dynamixel's torque
goes off); safe to call twice.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from reflexd.daemon.loop import gil_ceiling
from reflexd.drivers.errors import ReflexdError
from reflexd.drivers.gripper import Gripper, GripperState

__all__ = ["JOIN_S", "GripperLink", "GripperSnapshot"]

log = logging.getLogger(__name__)

#: how long close() waits for the worker to finish its transaction, s
JOIN_S = 2.0


@dataclass(frozen=True)
class GripperSnapshot:
    """What the loop knows of the gripper.

    Attributes:
        state: the latest reading, or None before the first.
        applied: the sequence number of the last command sent to the device before
            that reading (0: none yet); :meth:`GripperLink.command` returns each
            command's number, so the loop can tell a reading that follows its command.
        error: the latest communication or command error (``""``: the latest
            transaction went through).
        command: the command numbered ``applied`` (jaw position rad, current limit A),
            or None before the first (logged with the reading, so a replay can tell
            that the replayed machine asked for the same).
    """

    state: GripperState | None
    applied: int
    error: str
    command: tuple[float, float] | None = None


_EMPTY = GripperSnapshot(None, 0, "")


class GripperLink:
    """The loop's side of a gripper (module docstring).

    Args:
        gripper: the gripper, constructed, not opened.
        period_s: the worker's cycle (one command and one reading), s.
    """

    def __init__(self, gripper: Gripper, period_s: float = 0.01) -> None:
        if not period_s > 0:
            raise ValueError(f"GripperLink: period_s must be > 0, got {period_s!r}")
        self.gripper = gripper
        self.period_s = float(period_s)
        self.threaded = bool(gripper.io_blocks)
        self._lock = threading.Lock()
        self._pending: tuple[int, float, float] | None = None
        self._seq = 0
        self._applied = 0
        self._applied_command: tuple[float, float] | None = None
        self._snapshot = _EMPTY
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def name(self) -> str:
        return self.gripper.name

    def open(self) -> None:
        """Open the gripper (blocks for its set-up) and start the worker of a device."""
        self.gripper.open()
        if self.threaded:
            self._stop.clear()
            self._thread = threading.Thread(target=self._work, name="reflexd-gripper", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Stop the worker (bounded wait), then close the gripper; safe twice."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join(JOIN_S)
            if thread.is_alive():
                log.warning("%s: the gripper's worker did not finish within %.1f s", self.name, JOIN_S)
        try:
            self.gripper.close()
        except ReflexdError as e:
            log.warning("%s: close failed: %s", self.name, e)

    def command(self, position_rad: float, current_limit_a: float) -> int:
        """Ask for a goal; never waits on the device. Returns the command's sequence
        number (:attr:`GripperSnapshot.applied` reaches it once it was sent)."""
        with self._lock:
            self._seq += 1
            self._pending = (self._seq, float(position_rad), float(current_limit_a))
            seq = self._seq
        if not self.threaded:
            self._cycle()
        return seq

    def poll(self) -> GripperSnapshot:
        """The latest snapshot (a gripper on the loop thread is read now)."""
        if not self.threaded and self.gripper.is_open:
            self._cycle()
        return self._snapshot

    def _cycle(self) -> None:
        """One transaction: the pending command, then a reading."""
        with self._lock:
            pending, self._pending = self._pending, None
        error = ""
        if pending is not None:
            seq, q, i = pending
            try:
                self.gripper.command(q, i)
            except ReflexdError as e:
                error = f"command ({q:.4g} rad, {i:.4g} A) failed: {e}"
            self._applied = seq  # sent, refused or not: the loop judges by the reading and the error
            self._applied_command = (q, i)
        state = self._snapshot.state
        try:
            state = self.gripper.state()
        except ReflexdError as e:
            error = error or f"reading the gripper failed: {e}"
        self._snapshot = GripperSnapshot(state, self._applied, error, self._applied_command)

    def _work(self) -> None:
        """The worker: one transaction a period until close()."""
        gil_ceiling.join()  # it shares the loop's interpreter lock
        while not self._stop.is_set():
            try:
                self._cycle()
            except Exception as e:  # never let the worker die silently: the loop sees it
                log.exception("%s: the gripper's worker failed", self.name)
                self._snapshot = GripperSnapshot(self._snapshot.state, self._applied,
                                                 f"the gripper's worker failed: {type(e).__name__}: {e}",
                                                 self._applied_command)
            self._stop.wait(self.period_s)
