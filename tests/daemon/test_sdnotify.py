"""Tests of sd_notify (reflexd.daemon.control.sdnotify) against real AF_UNIX datagram sockets."""

from __future__ import annotations

import logging
import os
import socket
import tempfile
import threading

import pytest

from reflexd.daemon.control.sdnotify import Notifier, parse_address, parse_watchdog


@pytest.fixture
def short_dir():
    # AF_UNIX paths are limited to 107 bytes; pytest's tmp_path can be longer.
    with tempfile.TemporaryDirectory(prefix="rfx-", dir="/tmp") as d:
        yield d


def receiver(address: str | bytes) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(address)
    s.settimeout(5.0)
    return s


def drain(s: socket.socket) -> list[bytes]:
    out = []
    s.setblocking(False)
    try:
        while True:
            out.append(s.recv(4096))
    except BlockingIOError:
        pass
    return out


def the_sequence(n: Notifier) -> list[bool]:
    return [n.ready("loop running at 1000 Hz"), n.status("RUNNING"), n.watchdog(), n.watchdog(),
            n.notify(STATUS="two\nlines", ERRNO=0), n.stopping("stopping: SIGTERM"), n.stopping(),
            n.ready()]


EXPECTED = [b"READY=1\nSTATUS=loop running at 1000 Hz", b"STATUS=RUNNING", b"WATCHDOG=1", b"WATCHDOG=1",
            b"STATUS=two lines\nERRNO=0", b"STOPPING=1\nSTATUS=stopping: SIGTERM", b"STOPPING=1",
            b"READY=1"]


def test_path_socket_messages_arrive_in_order_with_the_exact_bytes(short_dir):
    path = os.path.join(short_dir, "notify")
    with receiver(path) as rx, Notifier.from_env({"NOTIFY_SOCKET": path}) as n:
        assert n.enabled
        assert the_sequence(n) == [True] * len(EXPECTED)
        got = [rx.recv(4096) for _ in EXPECTED]
        assert got == EXPECTED
        assert drain(rx) == []
        assert n.errors == 0


def test_abstract_socket_messages_arrive_in_order_with_the_exact_bytes():
    name = f"reflexd-test-{os.getpid()}"
    assert parse_address("@" + name) == b"\0" + name.encode()
    with receiver(b"\0" + name.encode()) as rx, Notifier.from_env({"NOTIFY_SOCKET": "@" + name}) as n:
        assert the_sequence(n) == [True] * len(EXPECTED)
        assert [rx.recv(4096) for _ in EXPECTED] == EXPECTED
        assert "@" + name in repr(n)


def test_field_names_values_and_order(short_dir):
    path = os.path.join(short_dir, "n")
    with receiver(path) as rx, Notifier(path) as n:
        assert n.notify(status="a", READY=True, MAINPID=1234, X_REFLEXD_TICK=7, EXTEND=False)
        assert rx.recv(4096) == b"STATUS=a\nREADY=1\nMAINPID=1234\nX_REFLEXD_TICK=7\nEXTEND=0"
        assert n.notify(STATUS="nul\0and\nnewline")
        assert rx.recv(4096) == b"STATUS=nul and newline"
        assert n.notify(STATUS="µs ✓")
        assert rx.recv(4096) == "STATUS=µs ✓".encode()
        assert not n.notify()  # nothing to send
        with pytest.raises(ValueError, match="field name"):
            n.notify(**{"BAD-KEY": 1})
        with pytest.raises(ValueError, match="field name"):
            n.notify(**{"1X": 1})
        assert drain(rx) == []


def test_unset_notify_socket_is_a_no_op(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    for n in (Notifier.from_env({}), Notifier.from_env({"NOTIFY_SOCKET": ""}), Notifier.from_env(),
              Notifier(None)):
        assert not n.enabled
        assert the_sequence(n) == [False] * len(EXPECTED)
        assert n.watchdog_if_due(0.0) is False
        assert n.errors == 0
        n.close()
        n.close()


def test_unsupported_address_is_a_no_op_with_a_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="reflexd.daemon.control.sdnotify"):
        n = Notifier.from_env({"NOTIFY_SOCKET": "relative/path"})
    assert not n.enabled and not n.ready()
    assert "NOTIFY_SOCKET" in caplog.text
    assert parse_address("vsock:2:1234") is None


def test_dead_socket_path_raises_nothing_and_warns_once(short_dir, caplog):
    missing = os.path.join(short_dir, "nobody-here")
    refused = os.path.join(short_dir, "closed")
    receiver(refused).close()  # the file stays, nobody listens: ECONNREFUSED
    for path in (missing, refused):
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="reflexd.daemon.control.sdnotify"):
            n = Notifier.from_env({"NOTIFY_SOCKET": path})
            assert n.enabled
            assert the_sequence(n) == [False] * len(EXPECTED)
        assert n.errors == len(EXPECTED)
        warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == 1 and path in warnings[0].getMessage()
        n.close()


def test_a_full_queue_does_not_block(short_dir):
    path = os.path.join(short_dir, "slow")
    with receiver(path) as rx, Notifier(path) as n:
        results: list[bool] = []
        t = threading.Thread(target=lambda: results.extend(n.watchdog() for _ in range(20000)), daemon=True)
        t.start()
        t.join(timeout=20.0)
        assert not t.is_alive(), "a send blocked on the full queue"
        assert results.count(False) == n.errors > 0
        assert results[0] is True
        assert rx.recv(4096) == b"WATCHDOG=1"


def test_closed_notifier_sends_nothing(short_dir):
    path = os.path.join(short_dir, "c")
    with receiver(path) as rx:
        n = Notifier(path)
        n.close()
        n.close()
        assert not n.enabled and not n.ready("x")
        assert drain(rx) == []


@pytest.mark.parametrize("usec, wpid, expected", [
    ("2000000", None, 2.0),
    ("2000000", "4242", 2.0),
    ("500", "4242", 0.0005),
    ("2000000", "4243", None),   # meant for another process
    ("2000000", "x", None),
    (None, "4242", None),
    ("", None, None),
    ("0", None, None),
    ("-5", None, None),
    ("2s", None, None),
])
def test_watchdog_env_parsing(usec, wpid, expected):
    assert parse_watchdog(usec, wpid, 4242) == expected
    env = {"NOTIFY_SOCKET": "@reflexd-none"}
    if usec is not None:
        env["WATCHDOG_USEC"] = usec
    if wpid is not None:
        env["WATCHDOG_PID"] = wpid
    n = Notifier.from_env(env, pid=4242)
    assert n.watchdog_interval_s() == expected
    n.close()


def test_watchdog_pid_defaults_to_this_process():
    env = {"NOTIFY_SOCKET": "@reflexd-none", "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid())}
    assert Notifier.from_env(env).watchdog_interval_s() == 1.0
    env["WATCHDOG_PID"] = str(os.getpid() + 1)
    assert Notifier.from_env(env).watchdog_interval_s() is None


def test_unset_environment_removes_the_variables():
    env = {"NOTIFY_SOCKET": "@reflexd-none", "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1", "OTHER": "x"}
    n = Notifier.from_env(env, pid=1, unset_environment=True)
    assert env == {"OTHER": "x"}
    assert n.enabled and n.watchdog_interval_s() == 2.0
    n.close()


def test_watchdog_if_due_pings_at_half_the_interval(short_dir):
    path = os.path.join(short_dir, "wd")
    with receiver(path) as rx:
        n = Notifier.from_env({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})
        times = [10.0, 10.5, 10.999, 11.0, 11.2, 12.1, 12.2, 14.0]
        sent = [n.watchdog_if_due(t) for t in times]
        assert sent == [True, False, False, True, False, True, False, True]
        assert drain(rx) == [b"WATCHDOG=1"] * 4
        n.close()
        off = Notifier.from_env({"NOTIFY_SOCKET": path})
        assert off.watchdog_if_due(0.0) is False and drain(rx) == []
        off.close()
