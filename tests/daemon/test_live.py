"""The live view: ``reflexd run --live`` serves the log's channels over Foxglove's
WebSocket protocol from the writer process.

A realtime run on the simulated arm with ``--live 127.0.0.1:0``: a WebSocket client
(the ``websockets`` package, offering ``foxglove.websocket.v1`` and the SDK's
``foxglove.sdk.v1``) subscribes to every advertised channel and receives the log's
channels with the log's schemas, ``/arm/state`` at the loop's 1 kHz, the 3D scene;
a client that subscribes to everything and then never reads does not hold up the
writer; addresses and their errors.
"""

from __future__ import annotations

import base64
import json
import os
import queue
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter

import pytest
import websockets.sync.client as websockets_sync
from mcap.reader import make_reader

from reflexd.daemon.cli.commands import main
from reflexd.daemon.config.root import Config
from reflexd.daemon.config.values import ConfigError
from reflexd.daemon.loop.runner import Runner
from reflexd.daemon.runlog.live import parse_address
from reflexd.skills.skillfile import save_skill

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
TASK = ["--start", "4,6,0.5", "--goal", "18,4,0.5", "--obstacle", "10,5,4", "--strategy", "left-forward",
        "--unit", "cm"]
_LIVE = re.compile(r"live view on ws://([0-9.]+):(\d+)")


@pytest.fixture(scope="module")
def skill_path(tmp_path_factory, learned_skill):
    p = tmp_path_factory.mktemp("live") / "skill.json"
    save_skill(learned_skill, p)
    return p


def start_run(skill_path, log, *extra):
    """``reflexd run`` in a subprocess with ``--live 127.0.0.1:0``; returns it and the
    port it reports on stderr (read on, into a list, by a thread)."""
    code = "import sys; from reflexd.daemon.cli.commands import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "run", "--skill", str(skill_path), *TASK, "--log", str(log),
         "--no-socket", "--live", "127.0.0.1:0", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    found: queue.Queue[int] = queue.Queue()
    lines: list[str] = []

    def read_stderr() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if m := _LIVE.search(line):
                found.put(int(m.group(2)))

    threading.Thread(target=read_stderr, daemon=True).start()
    try:
        port = found.get(timeout=60)
    except queue.Empty:
        proc.kill()
        pytest.fail("no live view reported: " + "".join(lines))
    return proc, port, lines


class Client:
    """A minimal Foxglove WebSocket client: subscribes to every channel it is told of."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.channels: dict[int, dict] = {}
        self.subs: dict[int, str] = {}
        self.counts: Counter[str] = Counter()
        self.stamps: dict[str, list[int]] = {}
        self.arrived: dict[str, list[float]] = {}
        self.data: dict[tuple[str, int], bytes] = {}

    def run(self, timeout_s: float) -> None:
        """Receive until the server closes (the run ended) or ``timeout_s``."""
        from websockets.exceptions import ConnectionClosed

        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                m = self.ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            except ConnectionClosed:
                return
            if isinstance(m, str):
                self._text(json.loads(m))
                continue
            op, sid, stamp = struct.unpack_from("<BIQ", m)
            assert op == 1
            topic = self.subs[sid]
            json.loads(m[13:])  # every message is JSON
            self.counts[topic] += 1
            self.stamps.setdefault(topic, []).append(stamp)
            self.arrived.setdefault(topic, []).append(time.monotonic())
            self.data[(topic, stamp)] = bytes(m[13:])

    def _text(self, d: dict) -> None:
        if d["op"] != "advertise":
            return
        subs = []
        for c in d["channels"]:
            self.channels[c["id"]] = c
            sid = len(self.subs) + 1
            self.subs[sid] = c["topic"]
            subs.append({"id": sid, "channelId": c["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))


def log_channels(path):
    out, arm = {}, {}
    with open(path, "rb") as f:
        for schema, ch, m in make_reader(f).iter_messages():
            out[ch.topic] = (schema.name, schema.encoding, schema.data.decode())
            if ch.topic == "/arm/state":
                arm[m.log_time] = m.data
    return out, arm


def test_a_client_receives_the_log_s_channels_live(skill_path, tmp_path):
    log = tmp_path / "run.mcap"
    proc, port, lines = start_run(skill_path, log, "--clock", "realtime")
    try:
        with websockets_sync.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, compression=None,
                                     max_size=None, open_timeout=10) as ws:
            client = Client(ws)
            assert ws.subprotocol in SUBPROTOCOLS
            client.run(timeout_s=60)
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == 0, "".join(lines)
    logged, arm = log_channels(log)
    advertised = {c["topic"]: (c["schemaName"], c["schemaEncoding"], c["schema"])
                  for c in client.channels.values()}
    for topic, (name, enc, schema) in logged.items():  # the log's channels with the log's schemas
        assert advertised[topic] == (name, enc, schema), topic
        assert json.loads(schema)["type"] == "object"
    for topic in ("/tf", "/scene/arm", "/scene/task", "/scene/path", "/events", "/emg/raw"):
        assert client.counts[topic] >= 1, topic
    # /arm/state at the loop's rate: 1 kHz of log time, and as it happens (wall time)
    stamps, arrived = client.stamps["/arm/state"], client.arrived["/arm/state"]
    assert len(stamps) > 0.8 * len(arm)
    span_s = (stamps[-1] - stamps[0]) / 1e9
    assert len(stamps) / span_s == pytest.approx(1000.0, rel=0.05)
    assert len(stamps) / (arrived[-1] - arrived[0]) == pytest.approx(1000.0, rel=0.3)
    tf = client.stamps["/tf"]
    assert len(tf) / ((tf[-1] - tf[0]) / 1e9) == pytest.approx(50.0, rel=0.1)
    # the same messages as in the file
    same = [client.data[("/arm/state", t)] == arm[t] for t in stamps[::97]]
    assert same and all(same)


def _raw_subscriber(port: int) -> socket.socket:
    """A client that completes the handshake, subscribes to every channel, then never
    reads again (its socket buffers fill: a stalled or vanished viewer)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
               f"Sec-WebSocket-Protocol: {', '.join(SUBPROTOCOLS)}\r\n\r\n").encode())
    buf = b""
    while b"\r\n\r\n" not in buf:
        buf += s.recv(4096)
    assert b" 101 " in buf.split(b"\r\n", 1)[0]
    buf = buf.split(b"\r\n\r\n", 1)[1]
    ids: list[int] = []
    while not ids:  # text frames until the advertisement (unmasked, from the server)
        while len(buf) < 4:
            buf += s.recv(65536)
        n, head = buf[1] & 0x7F, 2
        if n == 126:
            n, head = struct.unpack_from(">H", buf, 2)[0], 4
        elif n == 127:
            n, head = struct.unpack_from(">Q", buf, 2)[0], 10
        while len(buf) < head + n:
            buf += s.recv(65536)
        payload, buf = buf[head:head + n], buf[head + n:]
        d = json.loads(payload)
        if d.get("op") == "advertise":
            ids = [c["id"] for c in d["channels"]]
    body = json.dumps({"op": "subscribe", "subscriptions": [{"id": i + 1, "channelId": c}
                                                             for i, c in enumerate(ids)]}).encode()
    mask = os.urandom(4)
    frame = bytes([0x81, 0x80 | 126]) + struct.pack(">H", len(body)) + mask
    s.sendall(frame + bytes(b ^ mask[i % 4] for i, b in enumerate(body)))
    return s


def test_a_client_that_stops_reading_does_not_hold_up_the_writer(skill_path, tmp_path):
    # lockstep: the loop waits for the writer, so a writer blocked on a client would stall the run
    log = tmp_path / "run.mcap"
    proc, port, lines = start_run(skill_path, log, "--clock", "lockstep")
    stalled = _raw_subscriber(port)
    try:
        t0 = time.monotonic()
        proc.wait(timeout=120)
        took = time.monotonic() - t0
    finally:
        stalled.close()
    out = proc.stdout.read() if proc.stdout is not None else ""
    assert proc.returncode == 0, "".join(lines)
    assert "task done" in out and " 0 log records dropped" in out, out
    logged, arm = log_channels(log)
    assert len(arm) > 3000 and took < 60


@pytest.mark.parametrize("text,want", [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:9000", ("0.0.0.0", 9000)),
                                       ("localhost:0", ("localhost", 0)), ("[::1]:8765", ("::1", 8765))])
def test_addresses(text, want):
    assert parse_address(text) == want
    cfg = Config().with_overrides(**{"live.address": text})
    assert cfg.live.host_port == want


@pytest.mark.parametrize("text", ["", "host:", ":80", "a:b", "99999", "1.2.3.4:70000", "x y:1", "::1:80"])
def test_a_malformed_address_is_refused_naming_the_key(text):
    with pytest.raises(ConfigError, match=r"live\.address.*\[HOST:\]PORT|live\.address.*port"):
        Config().with_overrides(**{"live.address": text})


def test_the_cli_refuses_a_bad_address_and_a_live_view_without_a_log(skill_path, capsys):
    assert main(["run", "--skill", str(skill_path), *TASK, "--live", "nowhere:", "--log", "x.mcap",
                 "--no-socket"]) == 2
    assert "live.address" in capsys.readouterr().err
    assert main(["run", "--skill", str(skill_path), *TASK, "--live", "8765", "--no-socket"]) == 2
    err = capsys.readouterr().err
    assert "live.address" in err and "run.log" in err


def test_an_address_in_use_refuses_the_run_and_leaves_no_log(skill_path, tmp_path):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    log = tmp_path / "run.mcap"
    cfg = Config().with_overrides(**{
        "run.skill": str(skill_path), "task.start_cm": (4.0, 6.0, 0.5), "task.goal_cm": (18.0, 4.0, 0.5),
        "task.obstacle_cm": (10.0, 5.0, 4.0), "task.strategy": "left-forward", "run.log": str(log),
        "live.address": f"127.0.0.1:{port}"})
    try:
        with pytest.raises(OSError, match=f"127.0.0.1:{port}"):
            Runner(cfg, serve_socket=False).run()
    finally:
        busy.close()
    assert not log.exists()


def test_a_late_client_gets_the_latched_scene_again():
    from reflexd.daemon.runlog.live import LiveServer

    schema = b'{"type":"object","properties":{}}'
    live = LiveServer("127.0.0.1", 0, [("/a", "t.A", schema), ("/scene/arm", "foxglove.SceneUpdate", schema)],
                      latched=[1])
    try:
        assert live.address == f"127.0.0.1:{live.port}" and live.port > 0
        live.publish(1, 5, b'{"entities":[]}')  # before anyone listens
        live.publish(0, 6, b'{"n":0}')
        got: list[tuple[int, bytes]] = []
        with websockets_sync.connect(f"ws://127.0.0.1:{live.port}", subprotocols=SUBPROTOCOLS,
                                     compression=None, open_timeout=10) as ws:
            client = Client(ws)
            while len(client.subs) < 2:
                client._text(json.loads(ws.recv(timeout=5)))
            end = time.monotonic() + 10
            while not any(t == 5 for t, _ in got) and time.monotonic() < end:
                live.publish(0, 7, b'{"n":1}')  # the next message after the subscription
                try:
                    m = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(m, bytes):
                    got.append((struct.unpack_from("<Q", m, 5)[0], bytes(m[13:])))
        assert (5, b'{"entities":[]}') in got
    finally:
        live.close()
