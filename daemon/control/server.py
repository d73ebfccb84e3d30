"""The daemon's control socket: line-delimited JSON over a Unix stream socket.

The protocol (request and reply lines, error codes, commands and their
arguments) is in :mod:`reflexd.daemon.control.protocol`, the client in
:mod:`reflexd.daemon.control.client`; the names of all three are importable
from :mod:`reflexd.daemon.control`.

Decoupling: the server owns no daemon state. It calls
``handler(command, args, peer) -> dict | Deferred`` on its own thread for each
valid request (``peer``: the connection's
:class:`~reflexd.daemon.control.protocol.Peer`). The handler must not block:
while it runs, no other client is served. It answers at once (a dict, e.g.
from a status snapshot), or returns a :class:`Deferred` that any thread settles
later (the daemon's loop, its planner); the server keeps serving every other
client meanwhile, holds that client's further lines until the reply (replies
stay in order) and answers the Deferred's timeout message itself when it is
not settled in time. It raises :class:`CommandRefused` to refuse (->
``refused``) or :class:`InvalidArguments` (-> ``bad_args``); any other
exception becomes an ``internal`` reply, logged with its traceback once per
exception type, and the server keeps running. So does a result that is not a
dict or not strict JSON (NaN included): the handler must map non-finite values
to null itself.

Access and audit: every accepted connection's ``SO_PEERCRED`` is checked
against a :class:`~reflexd.daemon.control.access.PeerAccess`; a peer it does
not allow gets one ``refused`` line naming its uid and the configuration keys,
and is closed (counted as ``refused_peers``). The final outcome of every
request of :data:`~reflexd.daemon.control.protocol.STATE_COMMANDS` (accepted,
or the error code and message, also when the server itself refused it) goes to
the ``audit`` callback as an :class:`AuditRecord`, on the server thread.

Threads: :class:`ControlSocketServer` runs one non-daemon thread with a
``selectors`` event loop over non-blocking sockets (no thread per client). It
wakes on socket activity, on :meth:`~ControlSocketServer.stop` and on a
settled :class:`Deferred` (a self-pipe), at a Deferred's deadline and once per
``wake_interval_s`` (1 s) to close idle clients, so it stays near idle next to
the 1 kHz control loop it shares the GIL with. Per client it buffers at most
``max_line_bytes + 1`` incoming and ``max_out_bytes`` outgoing bytes; a client
that exceeds the outgoing bound (it sends without reading) is dropped.

Idle clients: only a complete, non-blank request line restarts a client's idle
timer, so a client sending no request for ``idle_timeout_s`` is closed however
many bytes it trickles; a partial line older than ``line_timeout_s`` (5 s) also
closes it. A client waiting for a deferred reply is neither.

Capacity: at most ``max_clients`` are connected, of which
``reserved_clients`` slots are kept for the stops: when the ordinary slots are
taken, a newcomer gets a reserved slot, where only
:data:`~reflexd.daemon.control.protocol.URGENT_COMMANDS` and ``status`` are
served (it is promoted to an ordinary slot when one is free). When every slot is
taken, the client idle the longest (no request for the longest time; ordinary
slots first) is told why and closed to make room, so ``reflexd estop`` always
finds a slot; only when every client waits for a reply is the newcomer
refused. A full server first reads its clients once, so those that already hung
up free their slots.

Fairness: each client has a token bucket of ``requests_per_s`` with ``burst``;
a request beyond it gets ``rate_limited`` (``stop`` and ``estop`` never do).
At most ``lines_per_turn`` lines of one client are handled per loop turn, so
one client pipelining thousands of requests does not starve the others.
"""

from __future__ import annotations

import errno
import logging
import os
import selectors
import socket
import stat
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from reflexd.daemon.config.values import user_runtime_dir
from reflexd.daemon.control.access import PeerAccess, TokenBucket, peer_of
from reflexd.daemon.control.protocol import (
    STATE_COMMANDS,
    URGENT_COMMANDS,
    BadRequest,
    CommandError,
    ControlSocketError,
    Peer,
    SocketInUse,
    decode_line,
    encode_reply,
    error_reply,
    truncated_repr,
    validate_request,
)

__all__ = [
    "DEFAULT_MAX_LINE_BYTES", "DEFAULT_MAX_CLIENTS", "DEFAULT_MAX_OUT_BYTES", "DEFAULT_IDLE_TIMEOUT_S",
    "DEFAULT_LINE_TIMEOUT_S", "DEFAULT_RESERVED_CLIENTS", "DEFAULT_REQUESTS_PER_S", "DEFAULT_BURST",
    "AuditRecord", "Deferred", "Handler", "ControlSocketServer", "RUN_HINT", "ensure_private_dir",
]

log = logging.getLogger(__name__)

DEFAULT_MAX_LINE_BYTES = 64 * 1024
DEFAULT_MAX_CLIENTS = 32
DEFAULT_MAX_OUT_BYTES = 1024 * 1024
DEFAULT_IDLE_TIMEOUT_S = 60.0
DEFAULT_LINE_TIMEOUT_S = 5.0
DEFAULT_RESERVED_CLIENTS = 4
DEFAULT_REQUESTS_PER_S = 20.0
DEFAULT_BURST = 40
SOCKET_MODE = 0o660
#: What every error about binding the socket ends with: the ways round it.
RUN_HINT = ("reflexd run takes --socket PATH to use another path, "
            "or --no-socket to run without the control socket")

#: what only a reserved slot serves
_RESERVED_COMMANDS = (*URGENT_COMMANDS, "status")


class Deferred:
    """A reply the handler gives later: returned by the handler, settled once from any
    thread with :meth:`resolve` or :meth:`refuse`.

    Unsettled ``timeout_s`` after the handler returned it, the server settles it
    itself with ``refused`` and ``timeout_message``. Only the first settlement
    counts: the later ones return False, so whoever settles second (a late
    planner, a loop applying a result that timed out) knows its result was not
    delivered and must discard it.
    """

    def __init__(self, timeout_s: float, timeout_message: str) -> None:
        if not timeout_s > 0:
            raise ValueError("Deferred: timeout_s must be > 0")
        self.timeout_s = float(timeout_s)
        self.timeout_message = timeout_message
        self._lock = threading.Lock()
        self._reply: dict[str, Any] | None = None
        self._notify: Callable[[], None] | None = None

    @property
    def settled(self) -> bool:
        """True once resolved, refused or timed out."""
        return self._reply is not None

    def resolve(self, result: Mapping[str, Any]) -> bool:
        """Answer ``{"ok": true, "result": result}``; False if already settled."""
        return self._settle({"ok": True, "result": dict(result)})

    def refuse(self, message: str, code: str = "refused") -> bool:
        """Answer an error reply (``refused`` or ``bad_args``); False if already settled."""
        return self._settle({"ok": False, "error": {"code": code, "message": message}})

    def _settle(self, reply: dict[str, Any]) -> bool:
        with self._lock:
            if self._reply is not None:
                return False
            self._reply = reply
            notify = self._notify
        if notify is not None:
            notify()
        return True

    def _bind(self, notify: Callable[[], None]) -> None:
        """The server's wake-up, called once settled (at once if it already is)."""
        with self._lock:
            self._notify = notify
            settled = self._reply is not None
        if settled:
            notify()


@dataclass(frozen=True)
class AuditRecord:
    """The outcome of one state-changing request.

    Attributes:
        command: one of :data:`~reflexd.daemon.control.protocol.STATE_COMMANDS`.
        args: its normalised arguments.
        peer: who sent it.
        outcome: ``"accepted"``, or the reply's error code.
        message: the refusal's message (empty when accepted).
    """

    command: str
    args: Mapping[str, Any]
    peer: Peer
    outcome: str
    message: str = ""

    @property
    def accepted(self) -> bool:
        return self.outcome == "accepted"


#: ``handler(command, args, peer) -> result | Deferred``; see the module docstring.
Handler = Callable[[str, dict[str, Any], Peer], "Mapping[str, Any] | Deferred"]
#: ``audit(record)``, on the server thread; must not block.
Audit = Callable[[AuditRecord], None]


# --------------------------------------------------------------------------- server

@dataclass(eq=False)
class _Pending:
    command: str
    args: dict[str, Any]
    rid: str | int | None
    deferred: Deferred
    deadline_s: float


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    peer: Peer
    bucket: TokenBucket
    last_request_s: float
    reserved: bool = False
    partial_since_s: float | None = None
    pending: _Pending | None = None
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    discarding: bool = False
    read_closed: bool = False
    closed: bool = False
    events: int = 0


_LISTENER = object()
_WAKE = object()
_STAT_KEYS = ("connections", "requests", "handled", "bad_json", "too_long", "unknown_command",
              "bad_args", "refused", "rate_limited", "internal", "timed_out", "rejected_connections",
              "refused_peers", "evicted", "dropped_slow", "dropped_idle", "dropped_partial",
              "dropped_error", "peak_inbuf_bytes", "peak_outbuf_bytes")


class ControlSocketServer:
    """The control socket's server: one thread, one selector, many clients.

    Lifecycle: construct (no I/O) -> :meth:`start` (binds, starts the thread) ->
    :meth:`stop` (joins the thread, closes every connection, removes the socket
    file). Also a context manager. Not restartable: make a new one.

    Args:
        path: the socket's file system path (at most 107 bytes, the sun_path limit).
        handler: called on the server thread for each valid request; see the module docstring.
        max_line_bytes: the longest request line accepted, without its newline.
        max_clients: connections served at once, the reserved slots included.
        reserved_clients: slots kept for stop, estop and status (< ``max_clients``;
            at most ``min(DEFAULT_RESERVED_CLIENTS, max_clients - 1)`` by default).
        max_out_bytes: replies buffered for a client that does not read; beyond, it is dropped.
        idle_timeout_s: a client that sends no complete request for this long is closed.
        line_timeout_s: a client whose partial line is older than this is closed.
        wake_interval_s: the loop's longest sleep (idle-client sweep period).
        lines_per_turn: lines of one client handled per loop turn (fairness).
        requests_per_s, burst: each client's token bucket (rate, saved-up requests).
        access: who may connect (default: root and this process's user and group).
        audit: called with the outcome of each state-changing request (module docstring).
    """

    def __init__(self, path: str | os.PathLike[str], handler: Handler, *,
                 max_line_bytes: int = DEFAULT_MAX_LINE_BYTES,
                 max_clients: int = DEFAULT_MAX_CLIENTS,
                 reserved_clients: int | None = None,
                 max_out_bytes: int = DEFAULT_MAX_OUT_BYTES,
                 idle_timeout_s: float = DEFAULT_IDLE_TIMEOUT_S,
                 line_timeout_s: float = DEFAULT_LINE_TIMEOUT_S,
                 wake_interval_s: float = 1.0,
                 lines_per_turn: int = 64,
                 requests_per_s: float = DEFAULT_REQUESTS_PER_S,
                 burst: int = DEFAULT_BURST,
                 access: PeerAccess | None = None,
                 audit: Audit | None = None) -> None:
        if max_line_bytes < 64 or max_clients < 1 or max_out_bytes < 1024 or lines_per_turn < 1:
            raise ValueError("max_line_bytes >= 64, max_clients >= 1, max_out_bytes >= 1024 and "
                             "lines_per_turn >= 1 are required")
        if reserved_clients is None:
            reserved_clients = min(DEFAULT_RESERVED_CLIENTS, max_clients - 1)
        if not 0 <= reserved_clients < max_clients:
            raise ValueError("reserved_clients must be >= 0 and < max_clients")
        if not (idle_timeout_s > 0 and line_timeout_s > 0 and wake_interval_s > 0):
            raise ValueError("idle_timeout_s, line_timeout_s and wake_interval_s must be > 0")
        TokenBucket(requests_per_s, burst, 0.0)  # raises ValueError for a bad rate or burst
        self.path = os.fspath(path)
        self._handler = handler
        self._audit = audit
        self._access = access if access is not None else PeerAccess.resolve((), ())
        self._max_line = int(max_line_bytes)
        self._max_clients = int(max_clients)
        self._max_ordinary = self._max_clients - int(reserved_clients)
        self._max_out = int(max_out_bytes)
        self._idle_timeout_s = float(idle_timeout_s)
        self._line_timeout_s = float(line_timeout_s)
        self._wake_interval_s = float(wake_interval_s)
        self._lines_per_turn = int(lines_per_turn)
        self._rate = (float(requests_per_s), float(burst))
        self._stats = dict.fromkeys(_STAT_KEYS, 0)
        self._logged: set[str] = set()
        self._clients: dict[int, _Client] = {}
        self._backlog: set[_Client] = set()
        self._pending: set[_Client] = set()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._listener: socket.socket | None = None
        self._sel: selectors.BaseSelector | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._file_id: tuple[int, int] | None = None
        self._accept_paused_until_s = 0.0
        self._stopped = False

    # ------------------------------------------------------------ lifecycle

    def __enter__(self) -> ControlSocketServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        """True between :meth:`start` and :meth:`stop` while the thread lives."""
        return self._thread is not None and self._thread.is_alive()

    def stats(self) -> dict[str, int]:
        """A copy of the counters (requests, replies by error code, dropped clients,
        peak buffer sizes). Safe from any thread; does not block."""
        return dict(self._stats)

    def start(self) -> None:
        """Bind the socket (mode 0660), listen and start the server thread.

        A socket in the per-user runtime folder
        (:func:`~reflexd.daemon.config.values.user_runtime_dir`) gets that folder
        made private first (:func:`ensure_private_dir`). A stale socket file
        (nothing answers on it) is replaced; a live one is left alone. Blocks for
        at most about a second (the probe of an existing file). The message of
        every :class:`ControlSocketError` it raises ends with :data:`RUN_HINT`.

        Raises:
            SocketInUse: another server answers on the path.
            ControlSocketError: the path exists and is not a socket, is too long,
                or cannot be bound (the cause chained); the per-user runtime
                folder cannot be made or is not this user's private folder.
            RuntimeError: already started, or stopped.
        """
        if self._thread is not None or self._stopped:
            raise RuntimeError("the control socket server was already started; make a new one")
        folder = os.path.dirname(os.path.abspath(self.path))
        if folder == os.fspath(user_runtime_dir()):
            ensure_private_dir(folder)
        _clear_stale(self.path)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        bound = False
        try:
            try:
                sock.bind(self.path)
            except OSError as e:
                if e.errno == errno.EADDRINUSE:  # someone bound it since the probe
                    raise SocketInUse(f"another reflexd is running on {self.path}; {RUN_HINT}") from e
                raise ControlSocketError(f"cannot bind the control socket {self.path}: "
                                         f"{e.strerror or e}; {RUN_HINT}") from e
            bound = True
            # Nobody can connect before listen(), so chmod here closes the window
            # without touching the process-wide umask.
            os.chmod(self.path, SOCKET_MODE)
            st = os.stat(self.path)
            self._file_id = (st.st_dev, st.st_ino)
            sock.listen(128)
            sock.setblocking(False)
        except BaseException:
            sock.close()
            if bound:
                _unlink_quietly(self.path)
            raise
        self._listener = sock
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(sock, selectors.EVENT_READ, _LISTENER)
        self._sel.register(self._wake_r, selectors.EVENT_READ, _WAKE)
        self._thread = threading.Thread(target=self._run, name="reflexd-control-socket", daemon=False)
        self._thread.start()
        log.info("control socket listening on %s", self.path)

    @property
    def thread_native_id(self) -> int | None:
        """The server thread's native id (``threading.get_native_id()`` in it), None
        before :meth:`start`: for the loop's priority ceiling."""
        return None if self._thread is None else self._thread.native_id

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread, close every connection and remove the socket file.

        Idempotent; safe before :meth:`start`. Blocks until the thread has
        finished (one loop turn, normally well under a millisecond). The file is
        removed only if it is still the one this server bound.

        Raises:
            ControlSocketError: the thread did not finish within ``timeout_s``.
            RuntimeError: called from the server thread (from the handler).
        """
        if self._stopped:
            return
        if self._thread is not None and threading.current_thread() is self._thread:
            raise RuntimeError("ControlSocketServer.stop() called from its own thread (the handler)")
        self._stopped = True
        self._stopping.set()
        if self._thread is not None:
            self._wake()
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise ControlSocketError(f"the control socket thread did not stop within {timeout_s} s")
        for c in list(self._pending):  # the last word of each request whose answer is due
            assert c.pending is not None
            c.pending.deferred.refuse("the daemon is stopping; the request was not applied")
            self._deliver(c)
            self._flush(c)
        for c in list(self._clients.values()):
            self._close(c, None)
        for s in (self._listener, self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        if self._sel is not None:
            self._sel.close()
        if self._file_id is not None:
            try:
                st = os.stat(self.path)
                if (st.st_dev, st.st_ino) == self._file_id:
                    os.unlink(self.path)
            except FileNotFoundError:
                pass
        log.info("control socket on %s closed", self.path)

    def _wake(self) -> None:
        """Wake the server thread; callable from any thread (a Deferred's settlement)."""
        if self._wake_w is None:
            return
        try:
            self._wake_w.send(b"x")
        except BlockingIOError:
            pass  # a wake-up is already pending
        except OSError:
            pass  # stopped: the socket pair is closed

    # ------------------------------------------------------------ event loop

    def _run(self) -> None:
        assert self._sel is not None
        next_sweep_s = time.monotonic() + self._wake_interval_s
        try:
            while not self._stopping.is_set():
                events = self._sel.select(self._select_timeout())
                serviced: set[_Client] = set()
                listener_ready = False
                for key, mask in events:
                    if key.data is _LISTENER:
                        listener_ready = True
                    elif key.data is _WAKE:
                        self._drain_wake()
                    else:
                        serviced.add(key.data)
                        self._guarded(key.data, mask)
                if listener_ready:  # after the clients, so the slots of those that left are free
                    self._accept()
                for c in list(self._backlog - serviced):
                    self._guarded(c, 0)
                now = time.monotonic()
                if self._pending:
                    self._settle_pending(now)
                if self._accept_paused_until_s and now >= self._accept_paused_until_s:
                    self._accept_paused_until_s = 0.0
                    assert self._listener is not None
                    self._sel.register(self._listener, selectors.EVENT_READ, _LISTENER)
                if now >= next_sweep_s:
                    next_sweep_s = now + self._wake_interval_s
                    self._sweep_idle(now)
        except Exception:  # the server thread must end with a word, not a silent traceback
            log.critical("the control socket loop failed; the socket no longer answers", exc_info=True)

    def _select_timeout(self) -> float:
        if self._backlog:
            return 0.0
        timeout = self._wake_interval_s
        for c in self._pending:
            assert c.pending is not None
            timeout = min(timeout, c.pending.deadline_s - time.monotonic())
        return max(timeout, 0.0)

    def _settle_pending(self, now_s: float) -> None:
        """Deliver the deferred replies that are settled; time out those past their deadline."""
        for c in list(self._pending):
            p = c.pending
            assert p is not None
            if not p.deferred.settled and now_s >= p.deadline_s and p.deferred.refuse(
                    p.deferred.timeout_message):
                self._stats["timed_out"] += 1
            if p.deferred.settled:
                self._deliver(c)
                self._guarded(c, 0)  # the lines it sent meanwhile

    def _deliver(self, c: _Client) -> None:
        """Queue the reply of ``c``'s settled Deferred; its next lines may then be handled."""
        p = c.pending
        assert p is not None and p.deferred._reply is not None
        c.pending = None
        self._pending.discard(c)
        settled = p.deferred._reply
        reply = {"ok": settled["ok"], "id": p.rid, **{k: v for k, v in settled.items() if k != "ok"}}
        data = self._encode(c, p.command, p.args, reply)  # counted and audited, also for a client gone
        if not c.closed:
            self._queue_reply(c, data)

    def _drain_wake(self) -> None:
        assert self._wake_r is not None
        try:
            while self._wake_r.recv(64):
                pass
        except BlockingIOError:
            pass

    def _guarded(self, c: _Client, mask: int) -> None:
        if c.closed:
            return  # closed earlier in this turn
        try:
            self._service(c, mask)
        except Exception as e:  # one client's failure must not end the server: drop that client
            self._log_once(f"client:{type(e).__name__}", logging.ERROR,
                           "dropping a control client after an unexpected error", exc_info=True)
            self._close(c, "dropped_error")

    def _accept(self) -> None:
        assert self._listener is not None and self._sel is not None
        reaped = False
        for _ in range(64):
            try:
                sock, _addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                # EMFILE and the like: the listener stays readable, so stop polling
                # it for a moment instead of spinning.
                self._log_once(f"accept:{e.errno}", logging.WARNING,
                               "control socket cannot accept (%s); pausing accepts for 0.1 s", e)
                self._sel.unregister(self._listener)
                self._accept_paused_until_s = time.monotonic() + 0.1
                return
            sock.setblocking(False)
            peer = self._admit(sock)
            if peer is None:
                continue
            if len(self._clients) >= self._max_clients and not reaped:
                # Clients that hung up may not have been read yet: read them once
                # (non-blocking) so their slots are not held against a newcomer.
                reaped = True
                self._reap()
            if len(self._clients) >= self._max_clients and not self._evict_idlest():
                self._stats["rejected_connections"] += 1
                self._log_once("too_many", logging.WARNING, "control socket: %d clients, each waiting "
                               "for a reply; refusing new ones", self._max_clients)
                self._refuse_socket(sock, f"too many clients ({self._max_clients} connected, each "
                                          "waiting for a reply); try again later")
                continue
            reaped = False  # a reap per admitted client at most: bounded work
            self._add_client(sock, peer)

    def _admit(self, sock: socket.socket) -> Peer | None:
        """The peer, if its credentials are allowed; a refused one is told why and closed."""
        try:
            peer = peer_of(sock)
            allowed = self._access.allows(peer)
        except OSError as e:
            self._log_once("peercred", logging.WARNING, "control socket: no peer credentials (%s); "
                           "refusing the connection", e)
            sock.close()
            self._stats["refused_peers"] += 1
            return None
        if allowed:
            return peer
        self._stats["refused_peers"] += 1
        self._log_once(f"peer:{peer.uid}", logging.WARNING, "control socket: refused uid %d "
                       "(pid %d, gid %d): not in control.allowed_users or control.allowed_groups",
                       peer.uid, peer.pid, peer.gid)
        self._refuse_socket(sock, f"uid {peer.uid} may not use this control socket: add the user to "
                                  "control.allowed_users or one of its groups to control.allowed_groups "
                                  "in the daemon's configuration")
        return None

    def _refuse_socket(self, sock: socket.socket, message: str) -> None:
        try:
            sock.send(encode_reply(error_reply("refused", message)), socket.MSG_NOSIGNAL)
        except OSError:
            pass
        sock.close()

    def _add_client(self, sock: socket.socket, peer: Peer) -> None:
        now = time.monotonic()
        ordinary = sum(1 for c in self._clients.values() if not c.reserved)
        c = _Client(sock=sock, peer=peer, bucket=TokenBucket(*self._rate, now),
                    last_request_s=now, reserved=ordinary >= self._max_ordinary)
        self._clients[sock.fileno()] = c
        self._stats["connections"] += 1
        self._update_events(c)

    def _evict_idlest(self) -> bool:
        """Make room: close the client whose last request is the oldest (ordinary slots
        first), telling it why. False when every client waits for a reply."""
        idle = [c for c in self._clients.values() if c.pending is None]
        if not idle:
            return False
        c = min(idle, key=lambda c: (c.reserved, c.last_request_s))
        self._log_once("evict", logging.WARNING, "control socket full (%d clients): closing the one "
                       "idle the longest to make room", self._max_clients)
        self._queue_reply(c, encode_reply(error_reply(
            "refused", f"closed to make room: the control socket is full ({self._max_clients} clients) "
                       "and this connection sent no request for the longest time")))
        self._close(c, "evicted")
        return True

    def _reap(self) -> None:
        """Read every client a few times (non-blocking): data and then end of file."""
        for c in list(self._clients.values()):
            for _ in range(3):
                if c.closed or c.read_closed:
                    break
                self._guarded(c, selectors.EVENT_READ)

    def _service(self, c: _Client, mask: int) -> None:
        if mask & selectors.EVENT_READ and not c.read_closed:
            self._read(c)
        if not c.closed:
            self._process_lines(c)
        if not c.closed and c.outbuf and mask & selectors.EVENT_WRITE:
            self._flush(c)
        if not c.closed:
            self._settle(c)

    def _read(self, c: _Client) -> None:
        room = self._max_line + 1 - len(c.inbuf)
        if room <= 0:
            return  # complete lines are waiting in the backlog; they free room first
        try:
            data = c.sock.recv(room)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(c, None)
            return
        if not data:
            c.read_closed = True
            if c.inbuf and b"\n" not in c.inbuf:
                log.debug("control client closed mid-line; %d bytes dropped", len(c.inbuf))
                c.inbuf.clear()
            return
        if c.discarding:
            i = data.find(b"\n")
            if i < 0:
                return
            c.discarding = False
            data = data[i + 1:]
        c.inbuf += data
        if len(c.inbuf) > self._stats["peak_inbuf_bytes"]:
            self._stats["peak_inbuf_bytes"] = len(c.inbuf)

    def _process_lines(self, c: _Client) -> None:
        for _ in range(self._lines_per_turn):
            if c.pending is not None:  # replies stay in order: the next line waits for this one
                self._backlog.discard(c)
                return
            i = c.inbuf.find(b"\n")
            if i < 0:
                break
            line = bytes(c.inbuf[:i])
            del c.inbuf[: i + 1]
            if not line.strip():
                continue
            reply = self._answer(c, line)
            if reply is not None:
                self._queue_reply(c, reply)
            if c.closed:
                return
        if len(c.inbuf) > self._max_line and b"\n" not in c.inbuf:
            c.inbuf.clear()
            c.discarding = True
            self._stats["too_long"] += 1
            self._queue_reply(c, encode_reply(error_reply(
                "too_long", f"line longer than {self._max_line} bytes; discarded up to the next newline")))
        if b"\n" in c.inbuf:
            self._backlog.add(c)
        else:
            self._backlog.discard(c)

    def _answer(self, c: _Client, line: bytes) -> bytes | None:
        """One reply line for one request line, or None when the reply is deferred;
        calls the handler for valid ones."""
        self._stats["requests"] += 1
        now = time.monotonic()
        c.last_request_s = now
        try:
            command, args, rid = validate_request(decode_line(line))
        except BadRequest as e:
            self._stats[e.code] += 1
            c.bucket.take(now)  # bad lines cost the sender too
            return encode_reply(error_reply(e.code, e.message, e.request_id))
        refusal = self._gate(c, command, now)
        if refusal is not None:
            return self._encode(c, command, args, error_reply(*refusal, rid))
        try:
            result = self._handler(command, args, c.peer)
            if isinstance(result, Deferred):
                c.pending = _Pending(command, args, rid, result, now + result.timeout_s)
                self._pending.add(c)
                result._bind(self._wake)
                return None
            if not isinstance(result, Mapping):
                raise TypeError(f"the handler returned {type(result).__name__}, not a dict")
            reply = {"ok": True, "id": rid, "result": dict(result)}
        except CommandError as e:
            code = e.code if e.code in ("refused", "bad_args") else "refused"
            reply = error_reply(code, e.message, rid)
        except Exception as e:  # a handler bug is an "internal" reply, never a dead socket
            self._log_once(f"handler:{type(e).__name__}", logging.ERROR,
                           "control handler failed on %r; answering 'internal'", command, exc_info=True)
            why = f"{command} failed inside the daemon: {type(e).__name__}: {truncated_repr(str(e), 200)}"
            reply = error_reply("internal", why, rid)
        return self._encode(c, command, args, reply)

    def _gate(self, c: _Client, command: str, now_s: float) -> tuple[str, str] | None:
        """``(code, message)`` when the server itself refuses the request: over the
        client's rate, or an ordinary command on a reserved slot."""
        if command in URGENT_COMMANDS:
            return None  # never limited: a stop must get through
        if not c.bucket.take(now_s):
            return ("rate_limited", f"more than {self._rate[0]:g} requests a second (burst "
                                    f"{self._rate[1]:g}) on this connection; slow down "
                                    "(stop and estop are never limited)")
        if c.reserved and command not in _RESERVED_COMMANDS:
            ordinary = sum(1 for o in self._clients.values() if not o.reserved)
            if ordinary >= self._max_ordinary:
                return ("refused", f"the control socket is busy ({self._max_ordinary} clients): this "
                                   "connection holds a slot kept for status, stop and estop only; "
                                   "try again later")
            c.reserved = False  # an ordinary slot is free again
        return None

    def _encode(self, c: _Client, command: str, args: dict[str, Any], reply: dict[str, Any]) -> bytes:
        """The reply's line, counted and audited; a reply that is not strict JSON is
        an ``internal`` error."""
        try:
            data = encode_reply(reply)
        except (TypeError, ValueError) as e:
            self._log_once(f"result:{type(e).__name__}", logging.ERROR,
                           "control handler gave a result that is not JSON for %r", command, exc_info=True)
            reply = error_reply("internal", f"{command} failed inside the daemon: {type(e).__name__}: "
                                            f"{truncated_repr(str(e), 200)}", reply.get("id"))
            data = encode_reply(reply)
        if reply["ok"]:
            self._stats["handled"] += 1
        else:
            self._stats[reply["error"]["code"]] += 1
        if command in STATE_COMMANDS and self._audit is not None:
            err = reply.get("error") or {}
            record = AuditRecord(command, args, c.peer, err.get("code", "accepted"), err.get("message", ""))
            try:
                self._audit(record)
            except Exception:  # the audit must never cost the reply
                self._log_once("audit", logging.ERROR, "the control socket's audit hook failed",
                               exc_info=True)
        return data

    def _queue_reply(self, c: _Client, data: bytes) -> None:
        if len(c.outbuf) + len(data) > self._max_out:
            self._log_once("slow", logging.WARNING,
                           "dropping a control client that does not read its replies (> %d bytes queued)",
                           self._max_out)
            self._close(c, "dropped_slow")
            return
        c.outbuf += data
        if len(c.outbuf) > self._stats["peak_outbuf_bytes"]:
            self._stats["peak_outbuf_bytes"] = len(c.outbuf)
        self._flush(c)

    def _flush(self, c: _Client) -> None:
        while c.outbuf:
            try:
                n = c.sock.send(c.outbuf, socket.MSG_NOSIGNAL)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._close(c, None)  # the peer is gone; nothing to answer
                return
            del c.outbuf[:n]

    def _settle(self, c: _Client) -> None:
        if c.read_closed and not c.outbuf and c not in self._backlog and c.pending is None:
            self._close(c, None)
            return
        # a partial line's age counts from its first byte; not while the server holds the client
        partial = c.pending is None and (c.discarding or (bool(c.inbuf) and b"\n" not in c.inbuf))
        if not partial:
            c.partial_since_s = None
        elif c.partial_since_s is None:
            c.partial_since_s = time.monotonic()
        self._update_events(c)

    def _update_events(self, c: _Client) -> None:
        assert self._sel is not None
        # no reading while a reply is due or the buffer is full: the kernel's buffer waits
        reading = not c.read_closed and c.pending is None and len(c.inbuf) <= self._max_line
        want = (selectors.EVENT_READ if reading else 0) | (selectors.EVENT_WRITE if c.outbuf else 0)
        if want == c.events:
            return
        if c.events == 0:
            self._sel.register(c.sock, want, c)
        elif want == 0:
            self._sel.unregister(c.sock)
        else:
            self._sel.modify(c.sock, want, c)
        c.events = want

    def _sweep_idle(self, now_s: float) -> None:
        for c in list(self._clients.values()):
            if c.pending is not None:
                continue  # the server holds it, not the client
            if now_s - c.last_request_s > self._idle_timeout_s:
                log.debug("closing a control client without a request for %.0f s", now_s - c.last_request_s)
                self._close(c, "dropped_idle")
            elif c.partial_since_s is not None and now_s - c.partial_since_s > self._line_timeout_s:
                log.debug("closing a control client whose partial line is %.1f s old",
                          now_s - c.partial_since_s)
                self._close(c, "dropped_partial")

    def _close(self, c: _Client, reason: str | None) -> None:
        """Close ``c``; a reply it still waits for stays in ``_pending``, to be audited."""
        if c.closed:
            return
        c.closed = True
        if reason is not None:
            self._stats[reason] += 1
        self._backlog.discard(c)
        if c.events and self._sel is not None:
            try:
                self._sel.unregister(c.sock)
            except (KeyError, ValueError):
                pass
        c.events = 0
        self._clients.pop(c.sock.fileno(), None)
        c.sock.close()
        c.inbuf.clear()
        c.outbuf.clear()

    def _log_once(self, kind: str, level: int, msg: str, *args: object, exc_info: bool = False) -> None:
        if kind in self._logged:
            log.debug(msg, *args)
            return
        self._logged.add(kind)
        log.log(level, msg + " (further ones logged at debug level)", *args, exc_info=exc_info)


def _unlink_quietly(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def ensure_private_dir(path: str | os.PathLike[str]) -> None:
    """Create the folder ``path`` (mode 0700; its parent must exist), or accept
    it when it is a directory, not a symlink, owned by this user, with mode 0700.

    Another local user could have made the folder first, to catch the socket
    or swap it, so anything else is refused rather than repaired.

    Raises:
        ControlSocketError: the folder cannot be created, or is not this user's
            private folder (the message says which and ends with :data:`RUN_HINT`).
    """
    p = os.fspath(path)
    try:
        os.mkdir(p, 0o700)
        os.chmod(p, 0o700)  # mkdir's mode passes through the umask
    except FileExistsError:
        pass
    except OSError as e:
        raise ControlSocketError(f"cannot create the control socket's folder {p}: "
                                 f"{e.strerror or e}; {RUN_HINT}") from e
    st = os.lstat(p)
    uid = os.geteuid()
    if not stat.S_ISDIR(st.st_mode):  # lstat: a symlink is not a directory here
        fault = "is not a directory"
    elif st.st_uid != uid:
        fault = f"belongs to uid {st.st_uid}, not to this user (uid {uid})"
    elif stat.S_IMODE(st.st_mode) != 0o700:
        fault = f"has mode {stat.S_IMODE(st.st_mode):04o}, not 0700"
    else:
        return
    raise ControlSocketError(f"refusing the control socket's folder {p}: it {fault}, so another "
                             f"user could reach or replace the socket; remove it; {RUN_HINT}")


def _clear_stale(path: str) -> None:
    """Remove ``path`` if it is a socket nobody answers on; refuse anything else."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(st.st_mode):
        raise ControlSocketError(f"{path} exists and is not a socket; not replacing it; {RUN_HINT}")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(1.0)
    try:
        probe.connect(path)
    except ConnectionRefusedError:
        log.info("replacing the stale control socket %s", path)
        _unlink_quietly(path)
        return
    except FileNotFoundError:
        return
    except (TimeoutError, BlockingIOError) as e:  # a full listen backlog: alive and busy
        raise SocketInUse(f"another reflexd is running on {path}; {RUN_HINT}") from e
    except OSError as e:
        raise ControlSocketError(f"cannot check whether {path} is in use: {e}; {RUN_HINT}") from e
    finally:
        probe.close()
    raise SocketInUse(f"another reflexd is running on {path}; {RUN_HINT}")
