"""The control socket's client: :func:`request`, one request to the daemon and its reply.

:func:`request` is the client the CLI's ``reflexd status|stop|estop|reset|load|task``
use: one connection per request, one deadline for connect, send and reply.
The protocol is :mod:`reflexd.daemon.control.protocol`, the server
:mod:`reflexd.daemon.control.server`.
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Mapping
from typing import Any

from reflexd.daemon.control.protocol import (
    PLAN_TIME_LIMIT_S,
    ControlSocketError,
    ControlSocketTimeout,
    DaemonNotRunning,
    RequestFailed,
    truncated_repr,
)

__all__ = ["CLIENT_HINT", "request"]

#: What errors about reaching the daemon end with: the way to point the client elsewhere.
CLIENT_HINT = "give --socket PATH if the daemon listens elsewhere"


def _connect(sock: socket.socket, path: str, deadline_s: float) -> None:
    """Connect before ``deadline_s`` (monotonic). A full listen backlog makes a
    timed AF_UNIX connect fail with EAGAIN at once instead of waiting, so retry."""
    pause_s = 0.001
    while True:
        left_s = deadline_s - time.monotonic()
        if left_s <= 0:
            raise TimeoutError
        sock.settimeout(left_s)
        try:
            sock.connect(path)
            return
        except BlockingIOError:
            time.sleep(min(pause_s, max(deadline_s - time.monotonic(), 0.0)))
            pause_s = min(2 * pause_s, 0.05)


def request(path: str | os.PathLike[str], command: str, args: Mapping[str, Any] | None = None,
            timeout_s: float | None = None, *, request_id: str | int | None = None,
            max_reply_bytes: int = 16 * 1024 * 1024) -> dict[str, Any]:
    """Send one request to the daemon on ``path`` and return the reply's ``result``.

    Opens a connection, sends one line, reads one line, closes. Blocks for at
    most about ``timeout_s`` in total: by default 2 s, and for ``load``, ``obstacle`` and
    ``task``, which the daemon plans for up to
    :data:`~reflexd.daemon.control.protocol.PLAN_TIME_LIMIT_S`, 2 s more than that.

    Errors about reaching the daemon end with :data:`CLIENT_HINT`.

    Raises:
        DaemonNotRunning: no file at ``path``, or nothing listens on it.
        ControlSocketTimeout: no complete reply within ``timeout_s``.
        RequestFailed: the daemon answered with an error (``code``, ``message``).
        ControlSocketError: permission denied, a broken connection or a reply that
            is not the protocol's.
    """
    p = os.fspath(path)
    if timeout_s is None:
        timeout_s = PLAN_TIME_LIMIT_S + 2.0 if command in ("load", "task", "obstacle") else 2.0
    deadline = time.monotonic() + timeout_s
    msg: dict[str, Any] = {"command": command}
    if args is not None:
        msg["args"] = dict(args)
    if request_id is not None:
        msg["id"] = request_id
    line = (json.dumps(msg) + "\n").encode("utf-8")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        try:
            _connect(sock, p, deadline)
        except (FileNotFoundError, ConnectionRefusedError) as e:
            raise DaemonNotRunning(f"no reflexd is listening on {p} (is it running?); "
                                   f"{CLIENT_HINT}") from e
        except PermissionError as e:
            raise ControlSocketError(f"permission denied on {p} (the socket is mode 0660: "
                                     f"add your user to its group, or {CLIENT_HINT})") from e
        except TimeoutError as e:
            raise ControlSocketTimeout(f"reflexd on {p} did not accept within {timeout_s} s") from e
        except OSError as e:
            raise ControlSocketError(f"cannot connect to {p}: {e}; {CLIENT_HINT}") from e
        buf = bytearray()
        try:
            try:
                sock.sendall(line)
            except (BrokenPipeError, ConnectionResetError):
                # The server may have answered and closed before reading (too many
                # clients): its reply is still in our receive buffer.
                pass
            while b"\n" not in buf:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                sock.settimeout(left)
                chunk = sock.recv(65536)
                if not chunk:
                    raise ControlSocketError(f"reflexd on {p} closed the connection without a reply")
                buf += chunk
                if len(buf) > max_reply_bytes:
                    raise ControlSocketError(f"reply from {p} longer than {max_reply_bytes} bytes")
        except TimeoutError as e:
            raise ControlSocketTimeout(f"reflexd on {p} did not answer {command!r} within "
                                       f"{timeout_s} s") from e
        except (BrokenPipeError, ConnectionResetError) as e:
            raise ControlSocketError(f"reflexd on {p} closed the connection: {e}") from e
    finally:
        sock.close()
    return _result(bytes(buf), p)


def _result(buf: bytes, p: str) -> dict[str, Any]:
    """The ``result`` of the reply line in ``buf``; an error reply raises RequestFailed."""
    try:
        reply = json.loads(buf[: buf.index(b"\n")].decode("utf-8"))
    except ValueError as e:
        raise ControlSocketError(f"reply from {p} is not JSON: {e}") from e
    if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
        raise ControlSocketError(f"reply from {p} is not a reflexd reply: {truncated_repr(reply, 200)}")
    if not reply["ok"]:
        err = reply.get("error")
        if not isinstance(err, dict):
            raise ControlSocketError(f"error reply from {p} without an error object")
        raise RequestFailed(str(err.get("code", "?")), str(err.get("message", "")))
    result = reply.get("result")
    if not isinstance(result, dict):
        raise ControlSocketError(f"reply from {p} has no result object")
    return result
