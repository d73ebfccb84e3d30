"""Latched stops: a FAULT or ESTOP recorded in the state directory, so that it
outlives the process that saw it.

The supervisor latches FAULT and ESTOP within a run: nothing moves until a
reset. A stop that ended the process (a fault exits the run; a service manager
may start it again) must stay latched as well, or a restart would move the arm
with nobody having looked at why it stopped. :class:`StopLatch` keeps one small
JSON file, ``latched-stop.json``, in the state directory:

* the run records it at the transition to FAULT or ESTOP (and again when it
  closes in one of them), written atomically (a temporary file, fsync, rename,
  fsync of the directory), so a kill -9 right after still leaves it;
* a run that finds it refuses to start (:class:`StopLatched`, naming the
  reason and ``reflexd reset``) before any device is opened;
* ``reflexd reset`` clears it: over the control socket when a daemon is up
  (after the supervisor accepted the reset), directly in the state directory
  otherwise.

A latch file that cannot be read or parsed counts as latched: the safe reading
of a damaged record is "something stopped here".

The state directory is ``run.state_dir``, or by default ``$STATE_DIRECTORY``
(systemd's ``StateDirectory=``), else ``$XDG_STATE_HOME/reflexd``, else
``~/.local/state/reflexd``
(:func:`~reflexd.daemon.config.values.default_state_dir`).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from reflexd.daemon.config.values import default_state_dir
from reflexd.drivers.errors import ReflexdError

__all__ = ["LATCH_FILE", "LatchedStop", "StopLatch", "StopLatched"]

LATCH_FILE = "latched-stop.json"


@dataclass(frozen=True)
class LatchedStop:
    """What stopped: the supervisor's state (``FAULT`` or ``ESTOP``), its reason, when
    (UTC, ISO 8601) and which process recorded it."""

    state: str
    reason: str
    since: str
    pid: int

    def describe(self) -> str:
        return f"{self.state} since {self.since} (pid {self.pid}): {self.reason}"


class StopLatched(ReflexdError, ValueError):
    """A run was refused: a stop is latched in the state directory."""

    def __init__(self, stop: LatchedStop, state_dir: Path) -> None:
        self.stop = stop
        self.state_dir = state_dir
        super().__init__(f"a stop is latched: {stop.describe()}; nothing moves until it is reset: "
                         f"reflexd reset (over the socket of a running daemon, or "
                         f"reflexd reset --state-dir {state_dir} when none runs)")


class StopLatch:
    """The latch file in ``state_dir``, or in
    :func:`~reflexd.daemon.config.values.default_state_dir` when it is None
    (module docstring). No I/O in the constructor."""

    def __init__(self, state_dir: str | os.PathLike[str] | None = None) -> None:
        self.state_dir = default_state_dir() if state_dir is None else Path(state_dir)

    @property
    def path(self) -> Path:
        return self.state_dir / LATCH_FILE

    def read(self) -> LatchedStop | None:
        """The latched stop, or None when there is none. A file that cannot be read
        or parsed is returned as a latched stop whose reason says so."""
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        except OSError as e:
            return LatchedStop("UNKNOWN", f"the latch file {self.path} cannot be read ({e.strerror or e})",
                               "unknown", 0)
        try:
            d = json.loads(text)
            return LatchedStop(str(d["state"]), str(d["reason"]), str(d["since"]), int(d["pid"]))
        except (ValueError, KeyError, TypeError) as e:
            return LatchedStop("UNKNOWN", f"the latch file {self.path} is damaged ({type(e).__name__}: {e})",
                               "unknown", 0)

    def record(self, state: str, reason: str, *, now_s: float | None = None) -> LatchedStop:
        """Record a stop, replacing any earlier record atomically; returns it.

        Raises:
            OSError: the directory or the file cannot be written (the caller
                reports it: the stop itself still holds in the running process).
        """
        stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(time.time() if now_s is None else now_s))
        stop = LatchedStop(state, reason, stamp, os.getpid())
        self.state_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        tmp = self.path.with_name(f".{LATCH_FILE}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, (json.dumps(asdict(stop)) + "\n").encode("utf-8"))
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, self.path)
        dfd = os.open(self.state_dir, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
        return stop

    def clear(self) -> LatchedStop | None:
        """Remove the record; returns what was latched (None when nothing was)."""
        stop = self.read()
        try:
            self.path.unlink()
        except FileNotFoundError:
            return None
        return stop
