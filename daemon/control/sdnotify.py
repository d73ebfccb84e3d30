"""The service manager's notification protocol (sd_notify(3)), written out.

systemd passes ``NOTIFY_SOCKET`` to a ``Type=notify`` service: an AF_UNIX
datagram socket, a file system path (``/run/systemd/notify``) or an abstract
name (``@name``: a leading NUL byte in the address). A notification is one
datagram of newline-separated ``KEY=value`` assignments, such as
``READY=1\\nSTATUS=running``. With ``WatchdogSec=`` the manager also passes
``WATCHDOG_USEC`` (and ``WATCHDOG_PID``, the process it is meant for) and
expects ``WATCHDOG=1`` more often than that, else it kills the service.

Rules of this module:

* Sending never blocks (the socket is non-blocking) and never raises: a
  failure (no listener, a full queue) is logged once at WARNING, counted in
  :attr:`Notifier.errors`, and the call returns False. So the control loop
  may call :meth:`Notifier.watchdog_if_due` every tick.
* Without ``NOTIFY_SOCKET`` (not under systemd) every call is a no-op that
  returns False.
* Values are sent as text; a newline or NUL in a value is replaced by a
  space, so text such as a file name in ``STATUS=`` cannot inject another
  assignment.

The daemon's use: :meth:`~Notifier.ready` once the devices are open and the
loop runs, :meth:`~Notifier.status` on state changes, :meth:`~Notifier.watchdog_if_due`
from the control loop only while it keeps its deadlines (a stalled loop
stops the pings and the manager restarts the service), :meth:`~Notifier.stopping`
when a stop begins.
"""

from __future__ import annotations

import logging
import os
import re
import socket
from collections.abc import MutableMapping
from types import TracebackType

__all__ = ["Notifier", "parse_address", "parse_watchdog"]

log = logging.getLogger(__name__)

_KEY = re.compile(r"[A-Z][A-Z0-9_]*")
_ENV_KEYS = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")


def parse_address(text: str | None) -> str | bytes | None:
    """The socket address of a ``NOTIFY_SOCKET`` value: an absolute path
    (str), an abstract name ``@name`` (bytes with a leading NUL), or None when
    unset, empty or of a kind this module does not speak (``vsock:``, relative)."""
    if not text:
        return None
    if text.startswith("@"):
        return b"\0" + os.fsencode(text[1:])
    if text.startswith("/"):
        return text
    return None


def parse_watchdog(usec: str | None, watchdog_pid: str | None, pid: int) -> float | None:
    """The watchdog interval, s, from ``WATCHDOG_USEC`` and ``WATCHDOG_PID``
    (as sd_watchdog_enabled(3)): None when unset, not a positive integer, or
    when ``WATCHDOG_PID`` is set and is not ``pid``."""
    if not usec:
        return None
    try:
        us = int(usec)
    except ValueError:
        log.debug("WATCHDOG_USEC=%r is not an integer; watchdog off", usec)
        return None
    if us <= 0:
        return None
    if watchdog_pid:
        try:
            if int(watchdog_pid) != pid:
                return None
        except ValueError:
            log.debug("WATCHDOG_PID=%r is not an integer; watchdog off", watchdog_pid)
            return None
    return us / 1e6


def _text(value: object) -> str:
    if value is True:
        return "1"
    if value is False:
        return "0"
    return str(value).replace("\n", " ").replace("\0", " ")


class Notifier:
    """Notifications to the service manager over an AF_UNIX datagram socket.

    Build it with :meth:`from_env`; ``Notifier(None)`` is the no-op notifier.
    Every method is safe to call from any thread and after :meth:`close`.

    Args:
        address: the socket address (:func:`parse_address`), or None: no-op.
        watchdog_interval_s: the manager's watchdog interval, s, or None.

    Attributes:
        errors: number of notifications that could not be sent.
    """

    def __init__(self, address: str | bytes | None, *, watchdog_interval_s: float | None = None) -> None:
        self._address = address
        self._watchdog_s = watchdog_interval_s
        self._last_ping_s: float | None = None
        self._warned = False
        self.errors = 0
        self._sock: socket.socket | None = None
        if address is not None:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._sock.setblocking(False)
            except OSError as e:
                self._failed(e)

    @classmethod
    def from_env(cls, environ: MutableMapping[str, str] | None = None, *, pid: int | None = None,
                 unset_environment: bool = False) -> Notifier:
        """The notifier the environment asks for (``NOTIFY_SOCKET``,
        ``WATCHDOG_USEC``, ``WATCHDOG_PID``; default ``os.environ``).

        Args:
            pid: this process's id (default ``os.getpid()``), matched against ``WATCHDOG_PID``.
            unset_environment: remove the three variables from ``environ``
                afterwards, so child processes do not inherit them.
        """
        env = os.environ if environ is None else environ
        raw = env.get("NOTIFY_SOCKET")
        address = parse_address(raw)
        if raw and address is None:
            log.warning("NOTIFY_SOCKET=%r is neither an absolute path nor an @abstract name; "
                        "service notifications are off", raw)
        interval = parse_watchdog(env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID"),
                                  os.getpid() if pid is None else pid)
        if unset_environment:
            for k in _ENV_KEYS:
                env.pop(k, None)
        return cls(address, watchdog_interval_s=interval)

    @property
    def enabled(self) -> bool:
        """True when notifications go somewhere (a socket was given and opened)."""
        return self._sock is not None

    def _where(self) -> str:
        a = self._address
        if isinstance(a, bytes):
            return "@" + os.fsdecode(a[1:])
        return str(a)

    def _failed(self, e: OSError) -> None:
        self.errors += 1
        if not self._warned:
            self._warned = True
            log.warning("service notification to %s failed: %s (further failures are counted, "
                        "not logged)", self._where(), e)

    def notify(self, **fields: object) -> bool:
        """Send one datagram ``KEY=value\\n...`` in the order given
        (``notify(READY=1, STATUS="running")``; lower-case names are upper-cased).

        Returns True if it was sent, False if not (no-op notifier, closed, or
        a send error: logged once, counted). Does not block. Raises
        ValueError only for a field name that is not ``[A-Z][A-Z0-9_]*``.
        """
        parts = []
        for key, value in fields.items():
            name = key.upper()
            if not _KEY.fullmatch(name):
                raise ValueError(f"sd_notify field name must be [A-Z][A-Z0-9_]*, got {key!r}")
            parts.append(f"{name}={_text(value)}")
        sock = self._sock
        if sock is None or not parts:
            return False
        try:
            sock.sendto("\n".join(parts).encode("utf-8"), self._address)  # type: ignore[arg-type]
        except OSError as e:
            self._failed(e)
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (start-up finished), with ``STATUS=`` when given."""
        return self.notify(READY=1, STATUS=status) if status is not None else self.notify(READY=1)

    def status(self, text: str) -> bool:
        """``STATUS=text``: one line shown by ``systemctl status``."""
        return self.notify(STATUS=text)

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1`` (shutdown begun), with ``STATUS=`` when given."""
        return self.notify(STOPPING=1, STATUS=status) if status is not None else self.notify(STOPPING=1)

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: the service is alive."""
        return self.notify(WATCHDOG=1)

    def watchdog_interval_s(self) -> float | None:
        """The manager's watchdog interval, s, or None when it watches nothing
        (or watches another process: ``WATCHDOG_PID``)."""
        return self._watchdog_s

    def watchdog_if_due(self, now_s: float) -> bool:
        """Send ``WATCHDOG=1`` if half the watchdog interval has passed since
        the last ping sent through this method (the first call always pings).

        Args:
            now_s: the loop's clock, s (monotonic; passed in, not read here).

        Returns:
            True if a ping was sent. No-op (False) without a watchdog.
        """
        if self._watchdog_s is None or self._sock is None:
            return False
        last = self._last_ping_s
        if last is not None and now_s - last < self._watchdog_s / 2:
            return False
        self._last_ping_s = now_s
        return self.watchdog()

    def close(self) -> None:
        """Close the socket; later calls are no-ops. Safe to call twice."""
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        where = self._where() if self._address is not None else "off"
        return f"Notifier({where}, watchdog_interval_s={self._watchdog_s})"
