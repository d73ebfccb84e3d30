"""The control socket: protocol, validation, fuzz, many clients, lifecycle.

Every test talks to a real server thread over a real Unix socket. Waits are
reads with a deadline (socket timeouts), never sleeps that hope for the best.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import socket
import stat
import tempfile
import threading
import time
import tracemalloc
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from reflexd.daemon.config import values
from reflexd.daemon.config.values import ConfigError, default_socket_path
from reflexd.daemon.control.access import PeerAccess
from reflexd.daemon.control.client import request
from reflexd.daemon.control.protocol import (
    COMMANDS,
    ERROR_CODES,
    BadRequest,
    CommandRefused,
    ControlSocketError,
    DaemonNotRunning,
    InvalidArguments,
    Peer,
    RequestFailed,
    SocketInUse,
    decode_line,
    encode_reply,
    error_reply,
    truncated_repr,
    validate_request,
)
from reflexd.daemon.control.server import AuditRecord, ControlSocketServer, Deferred

THREAD_NAME = "reflexd-control-socket"


# --------------------------------------------------------------------------- helpers

class Recorder:
    """A handler that records what it is given and answers like a status snapshot."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, dict[str, Any]]] = []
        self.lock = threading.Lock()

    def __call__(self, command: str, args: dict[str, Any], peer: Peer) -> dict[str, Any]:
        with self.lock:
            self.calls.append((command, args))
            n = len(self.calls)
        return {"state": "IDLE", "n": n, "command": command}

    def count(self) -> int:
        with self.lock:
            return len(self.calls)

    def assert_all_valid(self) -> None:
        """Every call the handler saw is a known command with normalised arguments."""
        for command, args in self.calls:
            assert command in COMMANDS
            if command in ("status", "stop", "estop", "reset"):
                assert args == {}
            elif command == "load":
                assert set(args) == {"path"} and os.path.isabs(args["path"])
            else:
                assert set(args) == {"start_m", "goal_m", "obstacle_m", "strategy"}
                for k in ("start_m", "goal_m"):
                    assert len(args[k]) == 3 and all(math.isfinite(x) for x in args[k])


class Conn:
    """A raw client connection that reads replies line by line, with a deadline."""

    def __init__(self, path: str, timeout_s: float = 5.0) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.connect(path)  # blocking: a timed AF_UNIX connect fails on a full backlog
        self.sock.settimeout(timeout_s)
        self.buf = b""

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def ask(self, obj: Any) -> dict[str, Any]:
        self.send((json.dumps(obj) + "\n").encode())
        return self.replies(1)[0]

    def replies(self, n: int) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        while len(out) < n:
            while b"\n" not in self.buf:
                chunk = self.sock.recv(65536)
                if not chunk:
                    raise EOFError(f"server closed after {len(out)} of {n} replies")
                self.buf += chunk
            line, self.buf = self.buf.split(b"\n", 1)
            out.append(json.loads(line))
        return out

    def at_eof(self) -> bool:
        """Block (up to the socket timeout) until the server closes; True if it did."""
        try:
            while True:
                chunk = self.sock.recv(65536)
                if not chunk:
                    return True
        except TimeoutError:
            return False

    def close(self) -> None:
        self.sock.close()


def _ok(reply: dict[str, Any]) -> dict[str, Any]:
    assert reply["ok"] is True, reply
    return reply["result"]


def _err(reply: dict[str, Any], code: str) -> str:
    assert reply["ok"] is False, reply
    assert reply["error"]["code"] == code, reply
    assert isinstance(reply["error"]["message"], str) and reply["error"]["message"]
    return reply["error"]["message"]


@pytest.fixture
def sock_dir() -> Iterator[str]:
    # sun_path is 108 bytes; pytest's tmp_path can be longer than that.
    d = tempfile.mkdtemp(prefix="rfx")
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def sock_path(sock_dir: str) -> str:
    return os.path.join(sock_dir, "ctl.sock")


@pytest.fixture
def handler() -> Recorder:
    return Recorder()


#: a rate no protocol test reaches (the rate limit has tests of its own)
UNLIMITED = {"requests_per_s": 1e9, "burst": 1_000_000}


@pytest.fixture
def server(sock_path: str, handler: Recorder) -> Iterator[ControlSocketServer]:
    srv = ControlSocketServer(sock_path, handler, **UNLIMITED)
    srv.start()
    yield srv
    srv.stop()
    assert srv.stats()["dropped_error"] == 0


@pytest.fixture
def make_server() -> Iterator[Any]:
    """A factory whose servers are all stopped at teardown, even when the test fails:
    the server thread is not a daemon thread, so a leaked one would hang pytest's exit."""
    made: list[ControlSocketServer] = []

    def make(*args: Any, **kwargs: Any) -> ControlSocketServer:
        made.append(ControlSocketServer(*args, **kwargs))
        return made[-1]

    yield make
    for srv in made:
        srv.stop()


VALID_TASK = {"start": [4, 6, 0], "goal": [18, 4, 0], "obstacle": [10, 5, 4],
              "strategy": "left-forward", "unit": "cm"}


# ------------------------------------------------------------------------- protocol

def test_request_roundtrip_and_normalised_task(server: ControlSocketServer, sock_path: str,
                                               handler: Recorder) -> None:
    assert request(sock_path, "status") == {"state": "IDLE", "n": 1, "command": "status"}
    request(sock_path, "task", VALID_TASK)
    command, args = handler.calls[-1]
    assert command == "task"
    assert args["start_m"] == pytest.approx((0.04, 0.06, 0.0))
    assert args["goal_m"] == pytest.approx((0.18, 0.04, 0.0))
    assert args["obstacle_m"] == pytest.approx((0.10, 0.05, 0.04))
    assert args["strategy"] == "left-forward"
    request(sock_path, "task", {"start": [0.1, 0, 0], "goal": [0.2, 0, 0], "obstacle": None})
    assert handler.calls[-1][1] == {"start_m": (0.1, 0.0, 0.0), "goal_m": (0.2, 0.0, 0.0),
                                    "obstacle_m": None, "strategy": None}
    request(sock_path, "task", {"start": [0, 0, 0], "goal": [1, 0, 0], "obstacle": [0.5, 0, 0.1],
                                "strategy": -0.5})
    assert handler.calls[-1][1]["strategy"] == -0.5
    request(sock_path, "load", {"path": "/var/lib/reflexd/skill.json"})
    assert handler.calls[-1] == ("load", {"path": "/var/lib/reflexd/skill.json"})
    for cmd in ("stop", "estop", "reset"):
        assert request(sock_path, cmd)["command"] == cmd
    assert handler.count() == 8
    handler.assert_all_valid()


def test_ids_echoed_in_order_on_one_pipelined_connection(server: ControlSocketServer,
                                                         sock_path: str) -> None:
    c = Conn(sock_path)
    lines = [{"id": i, "command": "status"} for i in range(200)]
    lines[7] = {"id": "seven", "command": "nope"}
    lines[9] = {"id": 9}
    c.send(b"".join((json.dumps(x) + "\r\n").encode() for x in lines) + b"\n  \n")
    replies = c.replies(200)
    assert [r["id"] for r in replies] == [x["id"] for x in lines]
    _err(replies[7], "unknown_command")
    _err(replies[9], "bad_args")
    assert all(r["ok"] for i, r in enumerate(replies) if i not in (7, 9))
    # blank lines get no reply: the next reply answers the next request
    assert c.ask({"command": "status"})["id"] is None
    c.close()


def test_half_closed_client_still_gets_its_replies(server: ControlSocketServer, sock_path: str) -> None:
    c = Conn(sock_path)
    c.send(b'{"id": 1, "command": "status"}\n{"id": 2, "command": "status"}\n')
    c.sock.shutdown(socket.SHUT_WR)
    assert [r["id"] for r in c.replies(2)] == [1, 2]
    assert c.at_eof()
    c.close()


# ------------------------------------------------------------------------------ fuzz

MALFORMED = [b"{", b"}", b'{"command": "status"', b"{'command': 'status'}", b'{"command": status}',
             b"status", b"nul\x00l", b'{"command": "status",}', b"[" * 20000 + b"]" * 20000,
             b'{"command": "status", "command": "stop"}', b"1" * 5000, b"NaNx", b'"\\ud800',
             b"\xc3\x28", b"\xff\xfe{}", b'{"command": "status"}\x00']
NON_OBJECTS = [b"[]", b'["status"]', b"1", b"-0.5", b'"status"', b"null", b"true", b"NaN", b"Infinity"]


def test_malformed_and_non_object_json_are_bad_json(server: ControlSocketServer, sock_path: str,
                                                    handler: Recorder) -> None:
    c = Conn(sock_path)
    lines = MALFORMED + NON_OBJECTS
    c.send(b"\n".join(lines) + b"\n")
    replies = c.replies(len(lines))
    for line, r in zip(lines, replies, strict=True):
        msg = _err(r, "bad_json")
        assert r["id"] is None, line
        if line in NON_OBJECTS:
            assert "JSON object" in msg
    assert "duplicate key" in _err(replies[MALFORMED.index(b'{"command": "status", "command": "stop"}')],
                                   "bad_json")
    assert "nested too deeply" in _err(replies[8], "bad_json")
    assert handler.count() == 0
    assert _ok(c.ask({"command": "status"}))["n"] == 1
    c.close()


def test_binary_garbage_gets_one_error_per_line_and_changes_nothing(
        server: ControlSocketServer, sock_path: str, handler: Recorder, rng: np.random.Generator) -> None:
    c = Conn(sock_path)
    expected = 0
    pending = b""
    for _ in range(300):
        n = int(rng.integers(1, 400))
        chunk = rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
        if rng.random() < 0.3:
            chunk = chunk.replace(b"\n", b"") + b"\x00\n"  # NUL-laden lines too
        c.send(chunk)
        pending += chunk
        *complete, pending = pending.split(b"\n")
        expected += sum(1 for line in complete if line.strip())
    c.send(b"\n")  # finish the last partial line
    expected += 1 if pending.strip() else 0
    assert expected > 100
    replies = c.replies(expected)
    assert all(r["ok"] is False and r["error"]["code"] in ("bad_json", "too_long") for r in replies)
    assert handler.count() == 0
    assert _ok(c.ask({"id": "after", "command": "status"}))["n"] == 1
    assert server.stats()["internal"] == 0
    c.close()


def test_ten_megabyte_line_is_refused_with_bounded_memory(server: ControlSocketServer, sock_path: str,
                                                          handler: Recorder) -> None:
    huge = b'{"command": "status", "pad": "' + b"x" * (10 * 1024 * 1024) + b'"}'
    c = Conn(sock_path, timeout_s=10.0)
    tracemalloc.start()
    try:
        c.send(huge)
        c.send(b'\n{"id": "next", "command": "status"}\n')
        replies = c.replies(2)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert "65536 bytes" in _err(replies[0], "too_long")
    assert _ok(replies[1])["n"] == 1 and replies[1]["id"] == "next"
    assert handler.count() == 1  # the huge line reached nobody
    assert server.stats()["peak_inbuf_bytes"] <= 64 * 1024 + 1
    assert peak < 2 * 1024 * 1024, f"server allocated {peak} bytes for a 10 MB line"
    c.close()


def test_line_length_limit_is_exact(sock_path: str, handler: Recorder) -> None:
    limit = 1024
    with ControlSocketServer(sock_path, handler, max_line_bytes=limit) as srv:
        c = Conn(sock_path)
        head = b'{"command": "status"}'
        at_limit = head + b" " * (limit - len(head))
        assert len(at_limit) == limit
        c.send(at_limit + b"\n" + at_limit + b" \n")
        r = c.replies(2)
        _ok(r[0])
        _err(r[1], "too_long")
        # a long line split over many sends, then a good one in the same send as its end
        for _ in range(10):
            c.send(b"y" * 500)
        c.send(b'z\n{"command": "status"}\n')
        r = c.replies(2)
        _err(r[0], "too_long")
        _ok(r[1])
        assert handler.count() == 2
        assert srv.stats()["peak_inbuf_bytes"] <= limit + 1
        c.close()


def test_unknown_commands(server: ControlSocketServer, sock_path: str, handler: Recorder) -> None:
    c = Conn(sock_path)
    for cmd in ("", "STATUS", "shutdown", "status ", "x" * 10000, "estop\x00"):
        msg = _err(c.ask({"id": 5, "command": cmd}), "unknown_command")
        assert "status, stop, estop, reset, load, task" in msg
    assert handler.count() == 0
    c.close()


BAD_ARGS: list[tuple[bytes, str]] = [
    (b'{"command": 5}', "command"),
    (b'{"command": null}', "command"),
    (b'{"args": {}}', "command: missing"),
    (b'{"command": "status", "extra": 1}', "'extra'"),
    (b'{"command": "status", "id": true}', "id"),
    (b'{"command": "status", "id": 1.5}', "id"),
    (b'{"command": "status", "id": [1]}', "id"),
    (b'{"command": "status", "id": 9007199254740993}', "id"),
    (b'{"command": "status", "id": "' + b"i" * 129 + b'"}', "id"),
    (b'{"command": "status", "args": []}', "args"),
    (b'{"command": "status", "args": "x"}', "args"),
    (b'{"command": "stop", "args": {"now": true}}', "args.'now'"),
    (b'{"command": "load"}', "args.path"),
    (b'{"command": "load", "args": {"path": 3}}', "args.path"),
    (b'{"command": "load", "args": {"path": ""}}', "args.path"),
    (b'{"command": "load", "args": {"path": "skill.json"}}', "absolute"),
    (b'{"command": "load", "args": {"path": "/a\\u0000b"}}', "args.path"),
    (b'{"command": "load", "args": {"path": "/\\ud800"}}', "args.path"),
    (b'{"command": "load", "args": {"path": "/s", "force": 1}}', "args.'force'"),
    (b'{"command": "task", "args": {"goal": [0, 0, 0]}}', "args.start"),
    (b'{"command": "task", "args": {"start": [0, 0, 0]}}', "args.goal"),
    (b'{"command": "task", "args": {"start": [0, 0], "goal": [0, 0, 0]}}', "args.start"),
    (b'{"command": "task", "args": {"start": [0, 0, 0, 0], "goal": [0, 0, 0]}}', "args.start"),
    (b'{"command": "task", "args": {"start": "0,0,0", "goal": [0, 0, 0]}}', "args.start"),
    (b'{"command": "task", "args": {"start": {"x": 0}, "goal": [0, 0, 0]}}', "args.start"),
    (b'{"command": "task", "args": {"start": [0, NaN, 0], "goal": [0, 0, 0]}}', "args.start[1]"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [Infinity, 0, 0]}}', "args.goal[0]"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [0, -Infinity, 0]}}', "args.goal[1]"),
    (b'{"command": "task", "args": {"start": [0, 0, 1e999], "goal": [0, 0, 0]}}', "args.start[2]"),
    (b'{"command": "task", "args": {"start": [0, 0, ' + b"9" * 400 + b'], "goal": [0, 0, 0]}}',
     "args.start[2]"),
    (b'{"command": "task", "args": {"start": [0, true, 0], "goal": [0, 0, 0]}}', "args.start[1]"),
    (b'{"command": "task", "args": {"start": [0, "1", 0], "goal": [0, 0, 0]}}', "args.start[1]"),
    (b'{"command": "task", "args": {"start": [0, null, 0], "goal": [0, 0, 0]}}', "args.start[1]"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [0, 0, 0], "obstacle": [1, 1]}}',
     "args.obstacle"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [0, 0, 0], "obstacle": 1}}',
     "args.obstacle"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [0, 0, 0], "obstacle": [1, 1, NaN],'
     b' "strategy": 0}}', "args.obstacle[2]"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [0, 0, 0], "obstacle": [1, 1, 1]}}',
     "args.strategy"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [0, 0, 0], "obstacle": [1, 1, 1],'
     b' "strategy": true}}', "args.strategy"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [0, 0, 0], "strategy": NaN}}',
     "args.strategy"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [0, 0, 0], "strategy": "  "}}',
     "args.strategy"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [0, 0, 0], "strategy": "' + b"l" * 65
     + b'"}}', "args.strategy"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [0, 0, 0], "strategy": [0]}}',
     "args.strategy"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [0, 0, 0], "unit": "mm"}}', "args.unit"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [0, 0, 0], "unit": ["m"]}}',
     "args.unit"),
    (b'{"command": "task", "args": {"start": [0, 0, 0], "goal": [0, 0, 0], "speed": 2}}',
     "args.'speed'"),
]


def test_wrong_argument_types_lengths_and_nan_name_the_field(
        server: ControlSocketServer, sock_path: str, handler: Recorder) -> None:
    c = Conn(sock_path)
    c.send(b"".join(line + b"\n" for line, _ in BAD_ARGS))
    replies = c.replies(len(BAD_ARGS))
    for (line, fieldname), r in zip(BAD_ARGS, replies, strict=True):
        msg = _err(r, "bad_args")
        assert fieldname in msg, (line[:80], msg)
    # the id is echoed when it was valid, dropped when it was the problem
    r = c.ask({"id": "k", "command": "task", "args": {"start": [0, 0], "goal": [0, 0, 0]}})
    _err(r, "bad_args")
    assert r["id"] == "k"
    assert handler.count() == 0
    c.close()


def test_request_raises_request_failed_with_code(server: ControlSocketServer, sock_path: str) -> None:
    with pytest.raises(RequestFailed) as e:
        request(sock_path, "task", {"start": [0, 0, 0], "goal": [0, math.nan, 0]})
    assert e.value.code == "bad_args" and "args.goal[1]" in e.value.message
    with pytest.raises(RequestFailed) as e:
        request(sock_path, "selfdestruct")
    assert e.value.code == "unknown_command"


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**60), 2**60)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=12)
task_like = st.fixed_dictionaries(
    {}, optional={"start": json_values | st.lists(st.floats(), min_size=3, max_size=3),
                  "goal": json_values | st.lists(st.integers(), min_size=3, max_size=3),
                  "obstacle": json_values, "strategy": json_values,
                  "unit": st.sampled_from(["m", "cm", "km"]),
                  "extra": json_values})
requests_like = st.fixed_dictionaries(
    {}, optional={"command": st.sampled_from(COMMANDS + ("nope",)) | json_values,
                  "args": task_like | json_values | st.fixed_dictionaries({"path": json_values}),
                  "id": json_values})


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(obj=requests_like | json_values)
def test_validate_request_accepts_only_valid_requests(obj: Any) -> None:
    try:
        command, args, rid = validate_request(obj)
    except BadRequest as e:
        assert e.code in ERROR_CODES and e.message
        return
    assert command in COMMANDS
    assert rid is None or (isinstance(rid, int | str) and not isinstance(rid, bool))
    if command == "task":
        for k in ("start_m", "goal_m"):
            assert len(args[k]) == 3 and all(isinstance(x, float) and math.isfinite(x) for x in args[k])
        if args["obstacle_m"] is not None:
            assert all(math.isfinite(x) for x in args["obstacle_m"]) and args["strategy"] is not None
        s = args["strategy"]
        assert s is None or isinstance(s, str) or (isinstance(s, float) and math.isfinite(s))


@pytest.mark.parametrize("line, words", [
    (b"\xff{}", "not UTF-8 text (byte 0)"),
    (b'{"id": 1, "id": 2}', "duplicate key 'id'"),
    (b"[" * 100_000, "nested too deeply"),
    (b"{nope", "not valid JSON"),
])
def test_decode_line_refuses_what_is_not_one_json_value(line: bytes, words: str) -> None:
    with pytest.raises(BadRequest, match="bad_json") as e:
        decode_line(line)
    assert e.value.code == "bad_json" and words in e.value.message
    assert decode_line('{"command": "status", "id": "\u00e9"}'.encode()) == {
        "command": "status", "id": "\u00e9"}


def test_replies_are_one_compact_ascii_line() -> None:
    line = encode_reply(error_reply("bad_args", "args.start[1]: \u00e9", 7))
    assert line == b'{"ok":false,"id":7,"error":{"code":"bad_args","message":"args.start[1]: \\u00e9"}}\n'
    assert json.loads(line)["error"] == {"code": "bad_args", "message": "args.start[1]: \u00e9"}
    with pytest.raises(ValueError):
        encode_reply({"ok": True, "id": None, "result": {"x": math.nan}})


def test_truncated_repr_keeps_short_values_and_cuts_long_ones() -> None:
    assert truncated_repr("abc") == "'abc'"
    cut = truncated_repr("x" * 100, 20)
    assert len(cut) == 20 and cut == repr("x" * 100)[:17] + "..."


# ---------------------------------------------------------------------- many clients

def test_fifty_concurrent_clients(sock_path: str, handler: Recorder) -> None:
    n_clients, n_each = 50, 20
    with ControlSocketServer(sock_path, handler, max_clients=64) as srv:
        barrier = threading.Barrier(n_clients)
        failures: list[BaseException] = []

        def client(k: int) -> None:
            try:
                c = Conn(sock_path)
                barrier.wait(timeout=10)
                for i in range(n_each):
                    r = c.ask({"id": f"{k}-{i}", "command": "status"})
                    assert r["id"] == f"{k}-{i}" and r["ok"], r
                    if i % 5 == 0:  # bad input mixed in from every client
                        c.send(b"\xff{garbage\n")
                        _err(c.replies(1)[0], "bad_json")
                c.close()
            except BaseException as e:  # noqa: BLE001 - reported by the main thread
                failures.append(e)

        threads = [threading.Thread(target=client, args=(k,)) for k in range(n_clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert not failures, failures[:3]
        assert handler.count() == n_clients * n_each
        assert srv.stats()["rejected_connections"] == 0
        handler.assert_all_valid()


def test_a_full_socket_keeps_slots_for_the_stops_and_makes_room(sock_path: str,
                                                               handler: Recorder) -> None:
    with ControlSocketServer(sock_path, handler, max_clients=4, reserved_clients=1) as srv:
        held = [Conn(sock_path) for _ in range(3)]
        for c in held:
            _ok(c.ask({"command": "status"}))
        # the ordinary slots are taken: the next client gets the slot kept for the stops
        spare = Conn(sock_path)
        msg = _err(spare.ask({"command": "task", "args": {"start": [0, 0, 0], "goal": [1, 1, 1]}}),
                   "refused")
        assert "status, stop and estop only" in msg
        _ok(spare.ask({"command": "status"}))
        assert _ok(spare.ask({"command": "estop"}))["command"] == "estop"
        # every slot is taken: the client idle the longest is told why and closed, the newcomer served
        late = Conn(sock_path)
        assert _ok(late.ask({"command": "stop"}))["command"] == "stop"
        assert "make room" in _err(held[0].replies(1)[0], "refused")
        assert held[0].at_eof()
        assert srv.stats()["evicted"] == 1 and srv.stats()["rejected_connections"] == 0
        # an ordinary slot freed: the reserved client is promoted on its next ordinary request
        late.close()
        deadline = time.monotonic() + 5
        while True:
            r = spare.ask({"command": "reset"})
            if r["ok"]:
                break
            assert time.monotonic() < deadline, r
        for c in (*held[1:], spare):
            _ok(c.ask({"command": "status"}))
            c.close()


def test_forty_idle_clients_cannot_keep_out_an_estop(sock_path: str, handler: Recorder) -> None:
    with ControlSocketServer(sock_path, handler) as srv:
        idle = [Conn(sock_path) for _ in range(40)]
        assert request(sock_path, "estop")["command"] == "estop"
        assert handler.calls[-1][0] == "estop"
        assert srv.stats()["evicted"] >= 8
        for c in idle:
            c.close()


def test_clients_that_vanish_never_hurt_the_server(server: ControlSocketServer, sock_path: str,
                                                   handler: Recorder, rng: np.random.Generator) -> None:
    for k in range(160):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(sock_path)
        kind = k % 4
        if kind == 1:
            s.sendall(b'{"command": "stop", "args"')  # mid-line
        elif kind == 3:
            s.sendall(b'{"command": "stop"}')  # a whole object, but no newline: not a request
        elif kind == 2:
            s.sendall(rng.integers(0, 256, size=int(rng.integers(1, 5000)), dtype=np.uint8).tobytes())
        s.close()
    # valid requests whose senders are gone before the reply: the reply fails, nothing else
    for _ in range(20):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(sock_path)
        s.sendall(b'{"command": "status"}\n')
        s.close()
    c = Conn(sock_path)
    deadline = time.monotonic() + 5
    while handler.count() < 20:
        assert time.monotonic() < deadline, handler.count()
        _ok(c.ask({"command": "status"}))  # each round trip is one more loop turn
    assert all(cmd == "status" for cmd, _ in handler.calls)  # no unterminated "stop" ran
    assert server.running and server.stats()["dropped_error"] == 0
    c.close()


def test_a_client_that_never_reads_is_dropped_and_others_are_served(sock_path: str,
                                                                    handler: Recorder) -> None:
    max_out = 8192
    with ControlSocketServer(sock_path, handler, max_out_bytes=max_out, **UNLIMITED) as srv:
        hog = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        hog.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        hog.settimeout(10)
        hog.connect(sock_path)
        line = b'{"command": "status"}\n'
        blob = line * 100_000  # ~2 MB of requests, replies never read
        outcome: list[str] = []

        def flood() -> None:
            try:
                hog.sendall(blob)
                outcome.append("sent")
            except (BrokenPipeError, ConnectionResetError):
                outcome.append("dropped")

        t = threading.Thread(target=flood)
        t.start()
        other = Conn(sock_path)
        for i in range(50):
            assert other.ask({"id": i, "command": "status"})["id"] == i
        t.join(15)
        assert outcome == ["dropped"]
        assert srv.stats()["dropped_slow"] == 1
        assert srv.stats()["peak_outbuf_bytes"] <= max_out
        _ok(other.ask({"command": "status"}))
        other.close()
        hog.close()


def test_idle_clients_are_closed(sock_path: str, handler: Recorder) -> None:
    with ControlSocketServer(sock_path, handler, idle_timeout_s=0.2, wake_interval_s=0.05) as srv:
        c = Conn(sock_path, timeout_s=5.0)
        t0 = time.monotonic()
        assert c.at_eof()
        assert time.monotonic() - t0 < 3.0
        assert srv.stats()["dropped_idle"] == 1
        c.close()


def _trickle(c: Conn, byte: bytes, limit_s: float = 10.0) -> bool:
    """Send ``byte`` every 0.2 s (the trickle's own pace) until the server closes; True if it did."""
    c.sock.settimeout(0.2)
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        try:
            c.send(byte)
        except (BrokenPipeError, ConnectionResetError):
            return True
        try:
            while True:
                chunk = c.sock.recv(65536)
                if not chunk:
                    return True
        except TimeoutError:
            pass
        except ConnectionResetError:
            return True
    return False


def test_blank_lines_do_not_keep_an_idle_client(sock_path: str, handler: Recorder) -> None:
    with ControlSocketServer(sock_path, handler, idle_timeout_s=0.5, wake_interval_s=0.05) as srv:
        c = Conn(sock_path)
        assert _trickle(c, b"\n")
        assert srv.stats()["dropped_idle"] == 1
        c.close()


def test_a_trickled_partial_line_closes_the_client(sock_path: str, handler: Recorder) -> None:
    with ControlSocketServer(sock_path, handler, line_timeout_s=0.5, wake_interval_s=0.05) as srv:
        c = Conn(sock_path)
        c.send(b'{"command": ')
        assert _trickle(c, b" ")
        assert srv.stats()["dropped_partial"] == 1 and srv.stats()["dropped_idle"] == 0
        c.close()


def test_a_flood_is_rate_limited_and_an_estop_still_gets_through(sock_path: str,
                                                                 handler: Recorder) -> None:
    with ControlSocketServer(sock_path, handler, requests_per_s=5, burst=10) as srv:
        flood = Conn(sock_path)
        lines = [{"id": i, "command": "status"} for i in range(200)]
        lines[150] = {"id": "e", "command": "estop"}
        flood.send(b"".join((json.dumps(x) + "\n").encode() for x in lines))
        replies = flood.replies(200)
        assert [r["id"] for r in replies] == [x["id"] for x in lines]
        limited = [r for r in replies if not r["ok"]]
        assert limited and all(r["error"]["code"] == "rate_limited" for r in limited)
        assert "stop and estop are never limited" in limited[0]["error"]["message"]
        assert replies[150]["ok"]  # its own estop too
        assert request(sock_path, "estop")["command"] == "estop"  # and another client's
        assert srv.stats()["rate_limited"] == len(limited)
        with pytest.raises(RequestFailed) as e:
            while True:  # the flooding connection stays limited for what it still sends
                flood.send(b'{"command": "reset"}\n')
                r = flood.replies(1)[0]
                if not r["ok"]:
                    raise RequestFailed(r["error"]["code"], r["error"]["message"])
        assert e.value.code == "rate_limited"
        flood.close()


def test_deferred_replies_leave_the_server_free_and_time_out(sock_path: str) -> None:
    release = threading.Event()
    made: list[Deferred] = []

    def handler(command: str, args: dict[str, Any], peer: Peer) -> Any:
        if command == "status":
            return {"state": "IDLE"}
        d = Deferred(0.5 if command == "task" else 30.0, f"{command} took too long")
        made.append(d)
        if command == "load":
            threading.Thread(target=lambda: release.wait(10) and d.resolve({"loaded": True})).start()
        return d

    with ControlSocketServer(sock_path, handler) as srv:
        slow = Conn(sock_path)
        slow.send(b'{"id": 1, "command": "load", "args": {"path": "/s.json"}}\n'
                  b'{"id": 2, "command": "status"}\n')
        for _ in range(20):  # the server keeps serving the others meanwhile
            assert request(sock_path, "status") == {"state": "IDLE"}
        release.set()
        first, second = slow.replies(2)  # in order: the deferred reply, then the next line's
        assert first == {"ok": True, "id": 1, "result": {"loaded": True}} and second["id"] == 2
        r = slow.ask({"id": 3, "command": "task", "args": {"start": [0, 0, 0], "goal": [1, 1, 1]}})
        assert "task took too long" in _err(r, "refused") and r["id"] == 3
        assert made[-1].resolve({"late": True}) is False  # the late result is not delivered
        assert srv.stats()["timed_out"] == 1
        slow.close()


def _ask_as(uid: int, path: str, line: bytes) -> str:
    """Send ``line`` from a child process running as ``uid`` (when root) and return
    what the server answered before closing."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: no Python-level machinery beyond plain system calls
        try:
            os.close(r)
            if os.geteuid() == 0:
                os.setgid(uid)
                os.setuid(uid)
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(10)
            s.connect(path)
            try:
                s.sendall(line)
            except OSError:
                pass
            data = b""
            try:
                while chunk := s.recv(4096):
                    data += chunk
            except OSError as e:
                data += f"recv: {e}".encode()
            os.write(w, data)
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        data = f.read()
    os.waitpid(pid, 0)
    return data.decode()


def test_a_peer_not_allowed_is_refused_naming_its_uid_and_the_keys(sock_path: str, sock_dir: str,
                                                                   handler: Recorder) -> None:
    if os.geteuid() == 0:  # root is always allowed: ask as nobody
        access, uid = PeerAccess(), 65534
    else:  # a rule that leaves this user out
        access, uid = PeerAccess(own_uid=os.geteuid() + 1, gids=()), os.geteuid()
    with ControlSocketServer(sock_path, handler, access=access) as srv:
        os.chmod(sock_dir, 0o755)
        os.chmod(sock_path, 0o666)  # the file's mode lets anyone connect: the credentials decide
        out = _ask_as(uid, sock_path, b'{"command": "estop"}\n')
        reply = json.loads(out.split("\n", 1)[0])  # the connection is reset after it
        assert f"uid {uid} may not use this control socket" in _err(reply, "refused")
        assert "control.allowed_users" in out and "control.allowed_groups" in out
        assert srv.stats()["refused_peers"] == 1 and handler.count() == 0
        assert request(sock_path, "status")["state"] == "IDLE" or os.geteuid() != 0


def test_peer_access_users_groups_and_supplementary_groups() -> None:
    me = os.geteuid()
    rule = PeerAccess(uids=(1001,), gids=(2002,), own_uid=me)
    assert rule.allows(Peer(1, 0, 0)) and rule.allows(Peer(1, me, 99999))  # root, the daemon's user
    assert rule.allows(Peer(1, 1001, 5)) and rule.allows(Peer(1, 7, 2002))
    assert not rule.allows(Peer(1, 7, 5))
    import grp
    import pwd
    for g in grp.getgrall():  # a supplementary group of some user, if the system has one
        for name in g.gr_mem:
            try:
                user = pwd.getpwnam(name)
            except KeyError:
                continue
            if user.pw_gid != g.gr_gid and user.pw_uid not in (0, me):
                assert PeerAccess(gids=(g.gr_gid,), own_uid=me).allows(Peer(1, user.pw_uid, user.pw_gid))
                break
    with pytest.raises(ConfigError, match="control.allowed_users: no user named 'no-such-user'"):
        PeerAccess.resolve(["no-such-user"], [])
    with pytest.raises(ConfigError, match="control.allowed_groups: no group named 'nogrp-x'"):
        PeerAccess.resolve([], ["nogrp-x"])
    assert PeerAccess.resolve(["root", 4242], []).uids >= {0, 4242}
    assert PeerAccess.resolve([], []).gids == {os.getegid()}


def test_state_changing_requests_are_audited_with_the_peer(sock_path: str, handler: Recorder) -> None:
    records: list[AuditRecord] = []
    with ControlSocketServer(sock_path, handler, audit=records.append, requests_per_s=1, burst=1):
        request(sock_path, "status")
        c = Conn(sock_path)
        _ok(c.ask({"command": "load", "args": {"path": "/skills/a.json"}}))
        _err(c.ask({"command": "reset"}), "rate_limited")
        _ok(c.ask({"command": "estop"}))
        c.close()
    assert [(r.command, r.outcome) for r in records] == [
        ("load", "accepted"), ("reset", "rate_limited"), ("estop", "accepted")]
    me = Peer(os.getpid(), os.geteuid(), os.getegid())
    assert all(r.peer == me for r in records)
    assert records[0].args == {"path": "/skills/a.json"} and "slow down" in records[1].message


# --------------------------------------------------------------------------- handler

def test_refusals_and_handler_failures(sock_path: str, caplog: pytest.LogCaptureFixture) -> None:
    def handler(command: str, args: dict[str, Any], peer: Peer) -> Any:
        if command == "task":
            raise CommandRefused("not in IDLE: the supervisor is in FAULT")
        if command == "load":
            raise InvalidArguments("args.path: no such file")
        if command == "stop":
            raise RuntimeError("boom")
        if command == "estop":
            return ["not", "a", "dict"]
        if command == "reset":
            return {"x": math.nan}
        return {"state": "IDLE"}

    with ControlSocketServer(sock_path, handler) as srv:
        c = Conn(sock_path)
        r = c.ask({"id": 1, "command": "task", "args": {"start": [0, 0, 0], "goal": [1, 1, 1]}})
        assert "FAULT" in _err(r, "refused") and r["id"] == 1
        assert "no such file" in _err(c.ask({"command": "load", "args": {"path": "/x"}}), "bad_args")
        with caplog.at_level(logging.DEBUG, logger="reflexd.daemon.control.server"):
            for _ in range(3):
                r = c.ask({"id": "s", "command": "stop"})
                assert "boom" in _err(r, "internal") and r["id"] == "s"
        tracebacks = [rec for rec in caplog.records if rec.exc_info and rec.levelno >= logging.ERROR]
        assert len(tracebacks) == 1  # logged once per kind
        _err(c.ask({"command": "estop"}), "internal")
        _err(c.ask({"command": "reset"}), "internal")
        assert _ok(c.ask({"command": "status"})) == {"state": "IDLE"}
        assert srv.running and srv.stats()["internal"] == 5
        with pytest.raises(RequestFailed) as e:
            request(sock_path, "task", {"start": [0, 0, 0], "goal": [1, 1, 1]})
        assert e.value.code == "refused"
        c.close()


# ------------------------------------------------------------------------- lifecycle

def test_socket_file_is_mode_0660_whatever_the_umask(sock_path: str, handler: Recorder,
                                                    make_server: Any) -> None:
    for umask in (0o000, 0o022, 0o077):
        old = os.umask(umask)
        try:
            srv = make_server(sock_path, handler)
            srv.start()
        finally:
            os.umask(old)
        try:
            st_ = os.stat(sock_path)
            assert stat.S_ISSOCK(st_.st_mode)
            assert stat.S_IMODE(st_.st_mode) == 0o660, oct(st_.st_mode)
        finally:
            srv.stop()


def test_stop_joins_the_thread_and_removes_the_file(sock_path: str, handler: Recorder,
                                                   make_server: Any) -> None:
    srv = make_server(sock_path, handler)
    assert not os.path.exists(sock_path)  # no I/O before start()
    srv.start()
    threads = [t for t in threading.enumerate() if t.name == THREAD_NAME]
    assert len(threads) == 1 and not threads[0].daemon
    c = Conn(sock_path)
    _ok(c.ask({"command": "status"}))
    srv.stop()
    assert not os.path.exists(sock_path)
    assert not any(t.name == THREAD_NAME for t in threading.enumerate())
    assert c.at_eof()  # open connections are closed
    srv.stop()  # idempotent
    with pytest.raises(RuntimeError):
        srv.start()
    with pytest.raises(DaemonNotRunning, match="no reflexd is listening on .*is it running"):
        request(sock_path, "status")
    c.close()


def test_a_second_server_on_a_live_path_is_refused(server: ControlSocketServer, sock_path: str,
                                                   handler: Recorder, make_server: Any) -> None:
    second = make_server(sock_path, handler)
    with pytest.raises(SocketInUse, match=f"another reflexd is running on {sock_path}") as e:
        second.start()
    second.stop()
    assert "--socket PATH" in str(e.value) and "--no-socket" in str(e.value)
    assert os.path.exists(sock_path)
    assert request(sock_path, "status")["state"] == "IDLE"  # the first one is untouched


def test_a_stale_socket_file_is_replaced(sock_path: str, handler: Recorder) -> None:
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(sock_path)
    dead.close()  # the file stays behind, as after kill -9
    assert stat.S_ISSOCK(os.stat(sock_path).st_mode)
    with pytest.raises(DaemonNotRunning, match="no reflexd is listening"):
        request(sock_path, "status")
    with ControlSocketServer(sock_path, handler):
        assert request(sock_path, "status")["state"] == "IDLE"
    assert not os.path.exists(sock_path)


def test_a_file_that_is_not_a_socket_is_left_alone(sock_path: str, handler: Recorder,
                                                   make_server: Any) -> None:
    with open(sock_path, "w") as f:
        f.write("precious")
    with pytest.raises(ControlSocketError, match="not a socket") as e:
        make_server(sock_path, handler).start()
    with open(sock_path) as f:
        assert f.read() == "precious"
    assert "--socket PATH" in str(e.value) and "--no-socket" in str(e.value)


def test_request_when_nothing_listens(sock_dir: str) -> None:
    missing = os.path.join(sock_dir, "nope.sock")
    with pytest.raises(DaemonNotRunning) as e:
        request(missing, "status")
    assert str(e.value) == (f"no reflexd is listening on {missing} (is it running?); "
                            "give --socket PATH if the daemon listens elsewhere")
    assert "--no-socket" not in str(e.value)  # a client has no such flag


def test_idle_server_stays_idle(server: ControlSocketServer, sock_path: str) -> None:
    c = Conn(sock_path)  # a connected but silent client must not make it spin either
    _ok(c.ask({"command": "status"}))
    cpu0, wall0 = time.process_time(), time.monotonic()
    time.sleep(0.5)
    cpu_s = time.process_time() - cpu0
    assert time.monotonic() - wall0 >= 0.5
    assert cpu_s < 0.05, f"the idle server used {cpu_s * 1e3:.1f} ms of CPU in 0.5 s"
    c.close()


# ------------------------------------------------------------------------- where the socket lives

@pytest.fixture
def off_systemd(monkeypatch: pytest.MonkeyPatch, sock_dir: str) -> str:
    """No service manager and no ``$XDG_RUNTIME_DIR``; the ``/tmp`` fallback moved to
    ``sock_dir`` so the test never touches the real ``/tmp/reflexd-$UID``. Returns the
    folder the socket is expected in."""
    monkeypatch.delenv("RUNTIME_DIRECTORY", raising=False)
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    monkeypatch.setattr(values, "FALLBACK_RUNTIME_BASE", values.Path(sock_dir))
    return os.path.join(sock_dir, f"reflexd-{os.geteuid()}")


def test_off_systemd_the_socket_gets_a_private_folder(off_systemd: str, handler: Recorder,
                                                      make_server: Any) -> None:
    path = default_socket_path()
    assert os.fspath(path) == os.path.join(off_systemd, "reflexd.sock")
    assert not os.path.exists(off_systemd)  # computing the default creates nothing
    old = os.umask(0o022)  # the folder is 0700 whatever the umask
    try:
        make_server(path, handler).start()
    finally:
        os.umask(old)
    st = os.lstat(off_systemd)
    assert stat.S_ISDIR(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o700
    assert st.st_uid == os.geteuid()
    assert request(path, "status")["state"] == "IDLE"


def test_an_existing_private_folder_is_reused(off_systemd: str, handler: Recorder,
                                              make_server: Any) -> None:
    os.mkdir(off_systemd, 0o700)
    os.chmod(off_systemd, 0o700)
    path = default_socket_path()
    make_server(path, handler).start()
    assert request(path, "status")["state"] == "IDLE"


@pytest.mark.parametrize("mode", [0o777, 0o755, 0o1777])
def test_a_folder_others_may_enter_is_refused(off_systemd: str, handler: Recorder,
                                              make_server: Any, mode: int) -> None:
    os.mkdir(off_systemd)
    os.chmod(off_systemd, mode)
    with pytest.raises(ControlSocketError) as e:
        make_server(default_socket_path(), handler).start()
    msg = str(e.value)
    assert f"refusing the control socket's folder {off_systemd}" in msg
    assert f"mode {mode:04o}, not 0700" in msg
    assert "--socket PATH" in msg and "--no-socket" in msg
    assert stat.S_IMODE(os.stat(off_systemd).st_mode) == mode  # refused, not repaired
    assert os.listdir(off_systemd) == []


def test_a_folder_of_another_user_is_refused(off_systemd: str, handler: Recorder,
                                             make_server: Any, monkeypatch: pytest.MonkeyPatch
                                             ) -> None:
    me = os.geteuid()
    os.mkdir(off_systemd, 0o700)
    os.chmod(off_systemd, 0o700)
    # the same folder seen by another uid (the folder's name follows the uid)
    monkeypatch.setattr(os, "geteuid", lambda: me + 4242)
    other = os.path.join(os.path.dirname(off_systemd), f"reflexd-{me + 4242}")
    os.rename(off_systemd, other)
    with pytest.raises(ControlSocketError, match=f"belongs to uid {me}, not to this user") as e:
        make_server(default_socket_path(), handler).start()
    assert "--socket PATH" in str(e.value) and "--no-socket" in str(e.value)
    assert os.listdir(other) == []


def test_a_symlink_in_place_of_the_folder_is_refused(off_systemd: str, sock_dir: str,
                                                     handler: Recorder, make_server: Any) -> None:
    target = os.path.join(sock_dir, "elsewhere")
    os.mkdir(target, 0o700)
    os.symlink(target, off_systemd)
    with pytest.raises(ControlSocketError, match="is not a directory"):
        make_server(default_socket_path(), handler).start()
    assert os.listdir(target) == []


def test_a_folder_that_cannot_be_made_names_the_flags(off_systemd: str, sock_dir: str,
                                                      handler: Recorder, make_server: Any,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(values, "FALLBACK_RUNTIME_BASE", values.Path(sock_dir, "missing"))
    with pytest.raises(ControlSocketError, match="cannot create the control socket's folder") as e:
        make_server(default_socket_path(), handler).start()
    assert "--socket PATH" in str(e.value) and "--no-socket" in str(e.value)


def test_an_explicit_path_elsewhere_keeps_its_folder_as_it_is(sock_dir: str, handler: Recorder,
                                                              make_server: Any) -> None:
    os.chmod(sock_dir, 0o755)  # not the per-user folder: its mode is the owner's business
    path = os.path.join(sock_dir, "ctl.sock")
    make_server(path, handler).start()
    assert request(path, "status")["state"] == "IDLE"
    assert stat.S_IMODE(os.stat(sock_dir).st_mode) == 0o755


def test_binding_in_a_missing_folder_names_the_flags(sock_dir: str, handler: Recorder,
                                                     make_server: Any) -> None:
    path = os.path.join(sock_dir, "no-such-dir", "ctl.sock")
    with pytest.raises(ControlSocketError, match="cannot bind the control socket") as e:
        make_server(path, handler).start()
    assert "--socket PATH" in str(e.value) and "--no-socket" in str(e.value)
