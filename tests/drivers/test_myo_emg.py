"""The ``myo`` backend end to end: bleak's real BleakClient / BleakScanner driving the scripted armband.

Every wait is on a condition with a generous deadline (``wait_for``); nothing
is synchronised by sleeping. Back-off times are made small through MyoConfig.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
from bleak.backends.scanner import BaseBleakScanner
from bleak.exc import BleakBluetoothNotAvailableError, BleakBluetoothNotAvailableReason

from reflexd.drivers.errors import DeviceNotFound, PermissionDenied
from reflexd.drivers.myo import protocol as p
from reflexd.drivers.myo.emg import MyoConfig, MyoEmg, probe
from reflexd.drivers.myo.scripted import ArmbandScript, ScriptedArmband
from reflexd.drivers.types import EmgBatch

T_NS = 5_000_000
DEADLINE_S = 15.0
SETUP = [bytes.fromhex("090101"), bytes.fromhex("0103030000"), bytes.fromhex("030101")]


def config(armband: ScriptedArmband, **kw) -> MyoConfig:
    base = dict(ble_backend=armband.backends, scan_timeout_s=0.5, connect_timeout_s=10.0,
                reconnect_backoff_initial_s=0.02, reconnect_backoff_max_s=0.1)
    base.update(kw)
    return MyoConfig(**base)


def wait_for(cond: Callable[[], bool], what: str, timeout_s: float = DEADLINE_S) -> None:
    """Poll ``cond`` until true; fail after ``timeout_s`` (a generous bound, not a speed check)."""
    end = time.monotonic() + timeout_s
    pause = threading.Event()
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        pause.wait(0.002)


class Collector:
    """Polls an open MyoEmg on the monotonic clock and keeps everything it returned."""

    def __init__(self, emg: MyoEmg) -> None:
        self.emg = emg
        self.batches: list[EmgBatch] = []
        self.poll_ns: list[int] = []

    def poll(self) -> EmgBatch:
        now = time.monotonic_ns()
        batch = self.emg.poll(now)
        self.batches.append(batch)
        self.poll_ns.append(now)
        return batch

    def until(self, cond: Callable[[], bool], what: str) -> None:
        def step() -> bool:
            self.poll()
            return cond()
        wait_for(step, what)

    @property
    def received(self) -> int:
        return sum(len(b) for b in self.batches)

    @property
    def lost(self) -> int:
        return sum(b.lost for b in self.batches)

    def stamps(self) -> np.ndarray:
        return np.concatenate([b.stamp_ns for b in self.batches if len(b)])

    def samples(self) -> np.ndarray:
        return np.concatenate([b.samples for b in self.batches if len(b)])


def no_link_thread() -> bool:
    return not any(t.name == "myo-link" and t.is_alive() for t in threading.enumerate())


def setup_events(armband: ScriptedArmband) -> list[tuple[str, object]]:
    """The session-relevant events: firmware reads, commands, subscriptions, disconnects."""
    keep = {"command", "subscribe", "disconnect", "refused", "invalid", "connected"}
    return [(k, d) for k, d in armband.events()
            if k in keep or (k == "read" and d == p.FIRMWARE_VERSION_UUID)]


def session(armband: ScriptedArmband) -> list[tuple[str, object]]:
    return ([("connected", None), ("read", p.FIRMWARE_VERSION_UUID), ("command", SETUP[0])]
            + [("subscribe", u) for u in p.EMG_DATA_UUIDS] + [("command", SETUP[1]), ("command", SETUP[2])])


def same(events: list[tuple[str, object]], expected: list[tuple[str, object]]) -> bool:
    return [(k, None if k == "connected" else d) for k, d in events] == expected


def test_session_sequence_in_order_and_close() -> None:
    armband = ScriptedArmband()
    emg = MyoEmg(config(armband))
    assert no_link_thread()  # construction does no I/O
    emg.open()
    c = Collector(emg)
    c.until(lambda: c.received >= 100, "100 samples")
    assert same(setup_events(armband), session(armband))
    emg.close()
    events = setup_events(armband)
    assert same(events[:9], session(armband))
    # Close: stop streaming, normal sleep, our own disconnect -- and nothing after it.
    assert events[9:] == [("command", bytes.fromhex("0103000000")), ("command", bytes.fromhex("090100")),
                          ("disconnect", "local")]
    assert not armband.events("invalid") and not [c for c in armband.commands() if c[0] == 0x04]
    assert armband.connected is False
    assert no_link_thread()


def test_samples_are_what_the_armband_sent_at_200_hz() -> None:
    armband = ScriptedArmband(ArmbandScript(conn_interval_s=0.0125))
    with MyoEmg(config(armband)) as emg:
        c = Collector(emg)
        c.until(lambda: c.received >= 300, "300 samples")
        sent = armband.sent_payloads()
        status = emg.status()
    assert c.lost == 0 and status.lost_samples == 0 and status.received_samples == c.received
    expected = np.concatenate([p.decode_emg(x) for x in sent])
    np.testing.assert_array_equal(c.samples(), expected[:c.received])  # content and order
    stamps = c.stamps()
    assert np.all(np.diff(stamps) > 0) and status.last_sample_ns == stamps[-1]
    steps = np.diff(stamps[64:]) / T_NS  # past the sample clock's acquisition
    np.testing.assert_allclose(steps, 1.0, atol=0.02)
    # The 5 ms grid keeps pace with the arrivals: every batch's newest stamp is recent.
    for now, b in zip(c.poll_ns, c.batches, strict=True):
        if len(b):
            assert 0 <= now - int(b.stamp_ns[-1]) < 200_000_000
    assert status.battery_pct == 87
    assert emg.link_status is not None and emg.link_status.firmware == (1, 5, 1970, 2)


def test_dropped_notifications_are_counted_as_lost() -> None:
    drops = frozenset({40, 41, 90, 150, 151, 152})
    armband = ScriptedArmband(ArmbandScript(drop_notifications=drops))
    with MyoEmg(config(armband)) as emg:
        c = Collector(emg)
        c.until(lambda: c.lost >= 2 * len(drops) and armband.generated > 200, "the drops to be counted")
        c.until(lambda: armband.generated > 240, "a full window after the last drop")
        st = emg.status()
    assert c.lost == 2 * len(drops) == st.lost_samples
    stamps = c.stamps()[40:]  # past the sample clock's acquisition (16 notifications)
    holes = np.round(np.diff(stamps) / T_NS).astype(int) - 1
    assert holes.sum() == 2 * len(drops) and holes.min() == 0  # the grid skips exactly the lost samples
    assert sorted(d for _, d in armband.events("dropped")) == sorted(drops)


def test_frequent_drops_are_never_overcounted() -> None:
    armband = ScriptedArmband(ArmbandScript(drop_every=5))
    with MyoEmg(config(armband)) as emg:
        c = Collector(emg)
        c.until(lambda: armband.generated > 300, "300 notifications")
    dropped = 2 * len(armband.events("dropped"))
    assert 0 < c.lost <= dropped
    assert c.lost >= dropped - 40  # pending at most a burst tolerance plus a window


def test_unexpected_disconnect_reconnects_and_replays_the_setup() -> None:
    armband = ScriptedArmband(ArmbandScript(disconnect_after_s=(0.3,), readvertise_after_s=0.05))
    with MyoEmg(config(armband)) as emg:
        c = Collector(emg)
        c.until(lambda: armband.connections == 2 and (emg.link_status or 0) and emg.link_status.sessions == 2,
                "the second session")
        n = c.received
        c.until(lambda: c.received > n + 100, "samples after the reconnect")
        ls = emg.link_status
        connected = emg.status().connected
    assert ls is not None and ls.reconnects == 1 and ls.disconnects == 1 and connected
    events = setup_events(armband)
    first = events.index(("disconnect", "remote"))
    assert same(events[:first], session(armband))
    assert same(events[first + 1:first + 10], session(armband))  # the whole setup, again
    assert c.lost == 0  # the outage is not counted as loss
    assert np.all(np.diff(c.stamps()) > 0)


def test_our_close_never_reconnects() -> None:
    armband = ScriptedArmband()
    emg = MyoEmg(config(armband))
    emg.open()
    emg.close()
    emg.close()  # safe twice
    # BlueZ-like: the disconnected callback fired for our own disconnect, and was ignored.
    assert armband.events("disconnected-callback") == [("disconnected-callback", "local")]
    assert no_link_thread()  # joined: nothing is left that could reconnect
    assert armband.connect_attempts == 1 and armband.connections == 1
    assert emg.link_status is not None and emg.link_status.disconnects == 0
    assert emg.status().connected is False


def test_a_refused_write_is_retried_on_the_next_attempt_and_reported() -> None:
    armband = ScriptedArmband(ArmbandScript(refuse_writes=1, refuse_command=0x01))
    with MyoEmg(config(armband)) as emg:
        ls = emg.link_status
        c = Collector(emg)
        c.until(lambda: c.received > 20, "samples")
    assert ls is not None and ls.attempts == 2 and ls.sessions == 1 and ls.refused_writes == 1
    assert ls.last_error is not None and "refused set_mode (01 03 03 00 00)" in ls.last_error
    events = setup_events(armband)
    refused = events.index(("refused", SETUP[1]))
    assert events[refused + 1] == ("disconnect", "local")  # the failed attempt hangs up
    assert same(events[refused + 2:refused + 11], session(armband))  # and the next one starts afresh


def test_refused_connections_back_off_then_succeed() -> None:
    armband = ScriptedArmband(ArmbandScript(refuse_connections=3))
    emg = MyoEmg(config(armband, reconnect_backoff_initial_s=0.04, reconnect_backoff_max_s=0.1))
    with emg:
        ls = emg.link_status
    assert ls is not None and ls.attempts == 4 and ls.sessions == 1
    assert ls.backoffs_s == (0.04, 0.08, 0.1)  # doubled, capped
    times = armband.event_times("connect-attempt")
    assert len(times) == 4
    assert all(b - a >= d for a, b, d in zip(times[:-1], times[1:], ls.backoffs_s, strict=True))


def test_no_armband_is_device_not_found_with_a_clear_message() -> None:
    armband = ScriptedArmband(ArmbandScript(advertise_after_s=math.inf, decoys=("11:22:33:44:55:66",)))
    emg = MyoEmg(config(armband, scan_timeout_s=0.1, connect_timeout_s=0.5))
    with pytest.raises(DeviceNotFound) as err:
        emg.open()
    msg = str(err.value)
    assert "no MYO advertising the control service" in msg and "tap it / plug USB" in msg
    assert not emg.is_open and no_link_thread()
    emg.close()  # safe after a failed open
    emg2 = MyoEmg(config(armband, address="02:4D:59:4F:00:01", scan_timeout_s=0.1, connect_timeout_s=0.3))
    with pytest.raises(DeviceNotFound, match="with address 02:4D:59:4F:00:01"):
        emg2.open()
    assert armband.connect_attempts == 0  # the decoy was never taken for a MYO


def test_a_silent_armband_is_found_when_it_starts_advertising() -> None:
    armband = ScriptedArmband(ArmbandScript(advertise_after_s=0.3))
    with MyoEmg(config(armband, address="02:4d:59:4f:00:01", scan_timeout_s=0.1)) as emg:
        ls = emg.link_status
    assert ls is not None and ls.sessions == 1 and ls.attempts >= 2
    assert ls.last_phase == "not-found"


def test_poll_never_blocks_and_a_stalled_link_thread_is_not_loss() -> None:
    armband = ScriptedArmband()
    with MyoEmg(config(armband)) as emg:
        c = Collector(emg)
        c.until(lambda: c.received > 100, "samples")
        stuck, release = threading.Event(), threading.Event()

        def block() -> None:
            stuck.set()
            release.wait(30)
            threading.Event().wait(0.3)  # the scenario: the loop stays stalled 0.3 s more

        emg._link._loop.call_soon_threadsafe(block)  # type: ignore[union-attr]
        assert stuck.wait(DEADLINE_S)
        results: list[EmgBatch] = []
        poller = threading.Thread(
            target=lambda: results.extend(emg.poll(time.monotonic_ns()) for _ in range(50)))
        poller.start()
        poller.join(DEADLINE_S)
        finished = not poller.is_alive()
        release.set()
        poller.join()
        # The stalled loop hands over its backlog in one burst: late, not lost.
        n = c.received
        c.until(lambda: c.received > n + 200, "samples after the stall")
    assert finished and len(results) == 50
    assert c.lost == 0 and np.all(np.diff(c.stamps()) > 0)


def test_full_buffer_drops_oldest_and_counts_them_lost() -> None:
    armband = ScriptedArmband()
    with MyoEmg(config(armband, buffer_samples=20)) as emg:
        c = Collector(emg)
        c.until(lambda: c.received > 0, "first samples")
        start = armband.sent_count
        wait_for(lambda: armband.sent_count > start + 30, "30 notifications unpolled")
        ls = emg.link_status  # before the poll: everything it counts is in the drain
        batch = c.poll()
    assert ls is not None and ls.dropped_samples > 0
    # The buffer's 20 plus a notification held back by the previous poll (stamped after its now).
    assert len(batch) <= 22 and batch.lost >= ls.dropped_samples


def test_stamps_are_on_the_callers_timeline() -> None:
    armband = ScriptedArmband()
    offset = 123 * 10**9
    with MyoEmg(config(armband)) as emg:
        batches: list[EmgBatch] = []
        got = 0
        end = time.monotonic() + DEADLINE_S
        while got < 40 and time.monotonic() < end:
            now = time.monotonic_ns() + offset
            b = emg.poll(now)
            batches.append(b)
            got += len(b)
            assert len(b) == 0 or b.stamp_ns[-1] <= now
            threading.Event().wait(0.002)
    stamps = np.concatenate([b.stamp_ns for b in batches if len(b)])
    assert got >= 40 and abs(int(stamps[-1]) - (time.monotonic_ns() + offset)) < 5 * 10**9


def test_emg_amplitude_follows_the_activation() -> None:
    armband = ScriptedArmband(ArmbandScript(activation=0.05))
    with MyoEmg(config(armband)) as emg:
        c = Collector(emg)
        c.until(lambda: c.received >= 200, "rest samples")
        rest = c.samples().astype(float).std()
        armband.set_activation(0.8)
        n = c.received
        c.until(lambda: c.received >= n + 200, "active samples")
        active = c.samples()[n + 20:].astype(float).std()
    assert active > 4 * rest


def test_callback_errors_are_caught_and_counted() -> None:
    armband = ScriptedArmband(ArmbandScript(battery_pct=None))
    with MyoEmg(config(armband)) as emg:
        link = emg._link
        assert link is not None and emg.status().battery_pct is None  # 2A19 hidden: optional
        link._on_emg(None, bytearray(15))  # a payload that does not decode
        original = link._clock.on_notification
        link._clock.on_notification = lambda *a: 1 / 0  # type: ignore[method-assign]
        link._on_emg(None, bytearray(16))
        link._clock.on_notification = original  # type: ignore[method-assign]
        st = link.status
    assert st.bad_payloads == 1 and st.callback_errors == 1


class _NoBus(BaseBleakScanner):
    """A platform without a system D-Bus: scanning fails as bleak's BlueZ backend does."""

    error: Exception = FileNotFoundError(2, "No such file or directory")

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(None, None)

    async def start(self) -> None:
        raise self.error

    async def stop(self) -> None:
        return None


class _NoAdapter(_NoBus):
    error = BleakBluetoothNotAvailableError("No Bluetooth adapters found.",
                                            BleakBluetoothNotAvailableReason.NO_BLUETOOTH)


class _Denied(_NoBus):
    error = PermissionError(13, "Permission denied")


@pytest.mark.parametrize(("scanner", "raised", "words"), [
    (_NoBus, PermissionDenied, "bluetoothd running"),
    (_Denied, PermissionDenied, "'bluetooth' group"),
    (_NoAdapter, DeviceNotFound, "no Bluetooth LE adapter"),
])
def test_bluez_problems_are_mapped_with_a_hint(scanner: type, raised: type, words: str) -> None:
    armband = ScriptedArmband()
    emg = MyoEmg(config(armband, ble_backend=(armband.client_class, scanner)))
    with pytest.raises(raised, match=words):
        emg.open()
    assert emg.link_status is not None and emg.link_status.attempts == 1  # no retries: fatal
    assert no_link_thread()


def test_probe_reports_adapter_armband_battery_and_firmware() -> None:
    armband = ScriptedArmband(ArmbandScript(decoys=("11:22:33:44:55:66",)))
    findings = probe(timeout_s=0.15, ble_backend=armband.backends)
    assert [f.device for f in findings] == ["bluetooth", "myo"] and all(f.ok for f in findings)
    assert "02:4D:59:4F:00:01" in findings[1].what and "battery 87 %" in findings[1].what
    assert "firmware 1.5.1970" in findings[1].what
    assert not armband.commands() and not armband.events("subscribe")  # not taken over
    hidden = ScriptedArmband(ArmbandScript(battery_pct=None))
    assert "battery not exposed" in probe(timeout_s=0.15, ble_backend=hidden.backends)[1].what
    silent = ScriptedArmband(ArmbandScript(advertise_after_s=math.inf))
    missing = probe(timeout_s=0.1, ble_backend=silent.backends)
    assert not missing[1].ok and "tap it / plug USB" in missing[1].hint
    broken = probe(timeout_s=0.1, ble_backend=(armband.client_class, _NoBus))
    assert len(broken) == 1 and not broken[0].ok and "D-Bus" in broken[0].what


@pytest.mark.parametrize(("kw", "field"), [
    ({"address": "not-a-mac"}, "address"),
    ({"scan_timeout_s": 0}, "scan_timeout_s"),
    ({"connect_timeout_s": math.nan}, "connect_timeout_s"),
    ({"reconnect_backoff_initial_s": 2.0, "reconnect_backoff_max_s": 1.0}, "reconnect_backoff_max_s"),
    ({"emg_mode": 1}, "emg_mode"),
    ({"buffer_samples": 1}, "buffer_samples"),
    ({"vibrate_on_connect": 1}, "vibrate_on_connect"),
    ({"ble_backend": (object, None)}, "ble_backend"),
])
def test_config_is_validated(kw: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        MyoConfig(**kw)
    with pytest.raises(ValueError, match="MyoConfig"):
        MyoEmg("myo")  # type: ignore[arg-type]


def test_scripted_armband_validates_commands() -> None:
    armband = ScriptedArmband()
    client_cls, scanner_cls = armband.backends

    async def run() -> list[str]:
        from bleak import BleakClient, BleakScanner

        device = await BleakScanner.find_device_by_address(armband.script.address, timeout=2.0,
                                                           backend=scanner_cls)
        outcomes = []
        async with BleakClient(device, backend=client_cls) as client:
            for data, response in ((b"\x01\x03\x01\x00\x00", True), (b"\x01\x02\x03\x00", True),
                                   (b"\x03\x01\x01", False), (b"\x03\x01\x01", True)):
                try:
                    await client.write_gatt_char(p.COMMAND_UUID, data, response=response)
                    outcomes.append("ok")
                except Exception as e:
                    outcomes.append(type(e).__name__)
        return outcomes

    assert asyncio.run(run()) == ["BleakGATTProtocolError"] * 3 + ["ok"]
    assert armband.commands() == [b"\x03\x01\x01"] and len(armband.events("invalid")) == 3
