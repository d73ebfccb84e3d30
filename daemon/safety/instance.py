"""One daemon per state directory: an exclusive ``flock`` on ``run.lock`` in it.

Two runs on one state directory would share its latched stop and, through
``run.log``, the same log files: the second would refuse (or, told to, replace)
the first's live log. :class:`InstanceLock` is taken first in a run, before
any other file is touched, and held until the run has closed everything; a
second run fails at once with :class:`AlreadyRunning`, naming the holder's pid
and the state directory, having written nothing.

``flock`` (not ``fcntl``/POSIX record locks): the lock belongs to the open file
description, so it is released when the holder's process dies however it dies
(kill -9 included), and two opens in one process exclude each other as well
(two runners in threads of one test collide as two processes would). The
descriptor is not inherited by the log writer (Python's descriptors are
non-inheritable), so a writer still finishing its file does not hold the lock.
The file stays in place after the run (removing it would race with the next
run's open); it holds the pid of the latest holder, for the message.
"""

from __future__ import annotations

import errno
import fcntl
import os
from pathlib import Path
from types import TracebackType

from reflexd.drivers.errors import ReflexdError

__all__ = ["LOCK_FILE", "AlreadyRunning", "InstanceLock"]

LOCK_FILE = "run.lock"


class AlreadyRunning(ReflexdError, ValueError):
    """A run was refused: another run holds the state directory's lock."""

    def __init__(self, state_dir: Path, pid: int | None) -> None:
        self.state_dir = state_dir
        self.pid = pid
        who = "another reflexd run" + (f" (pid {pid})" if pid else " (pid unknown)")
        super().__init__(f"{who} is using the state directory {state_dir}; stop it first "
                         f"(reflexd stop), or give this run a state directory of its own "
                         f"(--state-dir, run.state_dir)")


class InstanceLock:
    """The lock file in ``state_dir``; :meth:`acquire` takes it, :meth:`release` (or
    leaving the ``with`` block) gives it back. No I/O in the constructor."""

    def __init__(self, state_dir: str | os.PathLike[str]) -> None:
        self.state_dir = Path(state_dir)
        self._fd = -1

    @property
    def path(self) -> Path:
        return self.state_dir / LOCK_FILE

    @property
    def held(self) -> bool:
        return self._fd >= 0

    def acquire(self) -> InstanceLock:
        """Take the lock without waiting and write this process's pid into the file.

        Raises:
            AlreadyRunning: another open file holds it (naming its pid, when written).
            OSError: the state directory or the file cannot be created.
        """
        if self._fd >= 0:
            raise RuntimeError(f"{self.path} is already held by this InstanceLock")
        self.state_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = _read_pid(fd)
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise AlreadyRunning(self.state_dir, holder) from None
            raise
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError:
            os.close(fd)
            raise
        self._fd = fd
        return self

    def release(self) -> None:
        """Give the lock back (closing the descriptor releases it); safe to call twice."""
        fd, self._fd = self._fd, -1
        if fd >= 0:
            os.close(fd)

    def __enter__(self) -> InstanceLock:
        return self.acquire()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.release()


def _read_pid(fd: int) -> int | None:
    """The pid the holder wrote, or None (not written yet, or not a number)."""
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None
