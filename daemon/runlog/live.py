"""The live view: the run log's channels served over the Foxglove WebSocket protocol.

``reflexd run --live [HOST:]PORT`` (``[live] address``) makes the writer process
(:mod:`reflexd.daemon.runlog.writer`) also publish every message it writes to the
log, on the same topics with the same schemas (the 3D scene's included), to
Foxglove clients connected to a WebSocket server (``foxglove.websocket.v1``).
Foxglove connects with "Open connection" -> "Foxglove WebSocket" ->
``ws://HOST:PORT``.

The server is the ``foxglove-sdk`` package's (its protocol, handshake and
subscription handling are its own, in Rust, on threads of its own). It lives in
the writer process, never in the control process: the control loop hands off
exactly what it hands off without a live view, and a client costs the writer, not
the tick. What a slow or vanished client does: ``Channel.log`` only queues a
message for each subscribed client (bounded, :data:`BACKLOG_MESSAGES` per client;
when it is full the oldest data message is dropped; a client whose control queue
fills is disconnected), so publishing never waits for a client's socket and never
blocks the writer (``tests/daemon/test_live.py`` runs a task with a client that
subscribes to everything and never reads). A channel nobody subscribes to costs one
call that finds no sink.

A client that connects late still gets the scene drawn once per task and file
(``/scene/arm``, ``/scene/task``): they are latched here, and republished on the
writer's next message after any subscription. Log times are the log's (simulated
time in lockstep, ``CLOCK_MONOTONIC`` otherwise), as in the file.

Addresses: ``PORT`` or ``HOST:PORT`` (``[ADDR]:PORT`` for IPv6), host by default
127.0.0.1 (this machine only; the protocol has no authentication, so serving on
another interface is an explicit choice); port 0 picks a free one, which the
writer reports (:attr:`LiveServer.address`). :func:`parse_address` checks them.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

__all__ = ["BACKLOG_MESSAGES", "DEFAULT_HOST", "LiveServer", "parse_address"]

#: Host served on when an address gives only a port.
DEFAULT_HOST = "127.0.0.1"
#: Messages queued per client before the oldest is dropped (0.4 s of the 1 kHz tick's
#: five messages; the server's default is 1024).
BACKLOG_MESSAGES = 2048
_ADDRESS = re.compile(r"^(?:(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.\-]+):)?(\d{1,5})$")


def parse_address(text: str) -> tuple[str, int]:
    """``"[HOST:]PORT"`` -> (host, port); host 127.0.0.1 when only a port is given.

    Raises:
        ValueError: not such an address, or the port outside 0..65535 (the message
            says what was expected; the caller names the key or flag).
    """
    if not isinstance(text, str):
        raise ValueError(f'expected "[HOST:]PORT" (e.g. "127.0.0.1:8765" or "8765"), got {text!r}')
    m = _ADDRESS.match(text.strip())
    if m is None:
        raise ValueError(f'expected "[HOST:]PORT" (e.g. "127.0.0.1:8765", "8765" or "[::1]:8765"), '
                         f'got {text!r}')
    host, port = m.group(1), int(m.group(2))
    if port > 65535:
        raise ValueError(f"port {port} outside 0..65535 in {text!r}")
    if host is None:
        host = DEFAULT_HOST
    elif host.startswith("["):
        host = host[1:-1]
    return host, port


class LiveServer:
    """A Foxglove WebSocket server with one channel per log topic (module docstring).

    Args:
        host, port: where to listen (port 0: a free one; see :attr:`address`).
        channels: per channel index, ``(topic, schema name, JSON Schema bytes)``, in
            the log's channel order (the writer's topic indexes).
        latched: channel indexes whose last message is republished after a subscription.

    Raises:
        OSError: the server cannot listen there (the address is in use, not this
            machine's ...), naming the address.
    """

    def __init__(self, host: str, port: int, channels: Sequence[tuple[str, str, bytes]],
                 latched: Sequence[int] = ()) -> None:
        import foxglove
        from foxglove.websocket import ServerListener

        self._ctx = foxglove.Context()
        self._channels = [
            foxglove.Channel(topic, message_encoding="json", context=self._ctx,
                             schema=foxglove.Schema(name=name, encoding="jsonschema", data=data))
            for topic, name, data in channels]
        self._latched = {i: b"" for i in latched}
        self._latched_stamp = {i: 0 for i in latched}
        self._resend = False
        outer = self

        class _Listener(ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:  # a server thread
                outer._resend = True

        try:
            self._server = foxglove.start_server(name="reflexd", host=host, port=port, context=self._ctx,
                                                 server_listener=_Listener(),
                                                 message_backlog_size=BACKLOG_MESSAGES)
        except Exception as e:  # the SDK raises its own error type for a failed bind
            raise OSError(f"cannot serve the live view on {host}:{port}: {e}") from None
        self.host = host
        self.port = int(self._server.port)

    @property
    def address(self) -> str:
        """``HOST:PORT`` actually listened on."""
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"

    def publish(self, index: int, stamp_ns: int, data: bytes) -> None:
        """One message on channel ``index`` (never blocks: module docstring)."""
        if self._resend:
            self._republish()
        if index in self._latched:
            self._latched[index] = data
            self._latched_stamp[index] = stamp_ns
        self._channels[index].log(data, log_time=stamp_ns)

    def publish_many(self, stamp_ns: int, indexes: Sequence[int], datas: Sequence[bytes]) -> None:
        """A tick's messages (none of them latched) at one stamp."""
        if self._resend:
            self._republish()
        chans = self._channels
        for i, d in zip(indexes, datas, strict=True):
            chans[i].log(d, log_time=stamp_ns)

    def _republish(self) -> None:
        self._resend = False
        for i, data in self._latched.items():
            if data:
                self._channels[i].log(data, log_time=self._latched_stamp[i])

    def close(self) -> None:
        """Stop the server (clients are disconnected)."""
        self._server.stop()
        for ch in self._channels:
            ch.close()
