"""A scripted MYO armband behind bleak's backend interface, for tests and demos (no BlueZ, no radio).

``bleak.BleakClient(device, backend=armband.client_class)`` and
``bleak.BleakScanner(backend=armband.scanner_class)`` run bleak's real client
and scanner code against this armband: it advertises the control service,
accepts one connection at a time, exposes the MYO's GATT (firmware
info/version, command, IMU, classifier, four EMG characteristics, battery
unless hidden), answers reads, validates every command byte for byte
and, once set_mode enables EMG, streams notifications of two samples at 200 Hz
(round-robin over the four EMG characteristics, delivered in bursts at every
connection event, ``conn_interval_s``), and IMU at 50 Hz when asked.

What happens is set by an :class:`ArmbandScript` (frozen): drop every k-th
notification or a given set, drop the link at given times (firing the
disconnected callback as BlueZ does), refuse the first n writes or
connection attempts (raising what bleak raises on BlueZ), stay silent for a
while. The state lives in :class:`ScriptedArmband` and outlives clients, so a
reconnecting new client talks to the same armband (its stream counter, its
script, its log). BlueZ also calls the disconnected callback on the host's
own ``disconnect()``; so does this armband.

Signal: per channel ``clip(rint(offset_c + gain * a * n + floor * w), -128, 127)``
with ``n``, ``w`` seeded standard normal noise and ``a`` the activation level
(:meth:`ScriptedArmband.set_activation`, or the script's profile), so EMG
amplitude and thus stiffness follow ``a``.

bleak backends: :class:`ScriptedMyoClient` and :class:`ScriptedMyoScanner`
answer from the armband they are bound to; use ``ScriptedArmband(...).client_class``
/ ``.scanner_class`` (subclasses bound to that armband), not these classes
themselves (they refuse to be constructed unbound).

Threads: the armband runs in the event loop of whichever thread drives the
client (the link thread); its event log and counters may be read from any thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from bleak.backends.characteristic import BleakGATTCharacteristic
from bleak.backends.client import BaseBleakClient, NotifyCallback
from bleak.backends.scanner import AdvertisementData, BaseBleakScanner
from bleak.backends.service import BleakGATTService, BleakGATTServiceCollection
from bleak.exc import BleakDBusError, BleakDeviceNotFoundError, BleakError, BleakGATTProtocolError
from bleak.exc import BleakGATTProtocolErrorCode as Att

from reflexd.drivers.myo.protocol import (
    BATTERY_LEVEL_UUID,
    BATTERY_SERVICE_UUID,
    CLASSIFIER_EVENT_UUID,
    CLASSIFIER_SERVICE_UUID,
    COMMAND_UUID,
    CONTROL_SERVICE_UUID,
    EMG_DATA_UUIDS,
    EMG_SERVICE_UUID,
    FIRMWARE_INFO_UUID,
    FIRMWARE_VERSION_UUID,
    IMU_DATA_UUID,
    IMU_SERVICE_UUID,
    MOTION_EVENT_UUID,
)

__all__ = ["ArmbandScript", "ScriptedArmband", "ScriptedMyoClient", "ScriptedMyoScanner"]

_SAMPLE_PERIOD_S = 0.005
_IMU_PERIOD_S = 0.02
_OFFSETS_COUNTS = np.array([1, -2, 0, 3, -1, 2, -3, 0], dtype=np.float64)
# The device side's own command table: command -> allowed values of each payload byte.
_COMMANDS: dict[int, tuple[frozenset[int], ...]] = {
    0x01: (frozenset({0, 2, 3}), frozenset(range(5)), frozenset({0, 1})),   # set_mode
    0x03: (frozenset(range(4)),),                                            # vibrate
    0x04: (),                                                                # deep_sleep
    0x09: (frozenset({0, 1}),),                                              # set_sleep_mode
    0x0A: (frozenset(range(3)),),                                            # unlock
    0x0B: (frozenset({0}),),                                                 # user_action
}


@dataclass(frozen=True)
class ArmbandScript:
    """What the scripted armband does. Times in seconds on the host's monotonic clock.

    Attributes:
        address / name: what it advertises.
        conn_interval_s: BLE connection interval (notifications are delivered in bursts at each).
        adv_interval_s: advertising interval.
        advertise_after_s: silent (not advertising) for this long after construction (inf: never).
        readvertise_after_s: silent for this long after a connection ends.
        refuse_connections: the first n connection attempts fail as BlueZ reports it.
        refuse_writes: the first n writes (of ``refuse_command``, or any when None) are refused.
        refuse_command: command byte whose writes are refused, or None for any.
        drop_every: drop every k-th generated EMG notification (0: none).
        drop_notifications: indices (from 0, over the armband's life) of notifications to drop.
        disconnect_after_s: drop the link at these times after the first connection.
        battery_pct: battery level, or None to hide 2A19 (as BlueZ often does).
        firmware: (major, minor, patch, hardware revision).
        activation: activation level in [0, 1] (amplitude of the EMG noise).
        activation_profile: ((t_s, level), ...) after construction, linearly interpolated; overrides
            ``activation`` when given.
        gain_counts / floor_counts: counts of EMG per unit activation / of the noise floor (std).
        clock_ppm: the armband's crystal error (positive: samples come faster), ppm.
        seed: seed of the signal noise.
        decoys: addresses of other (non-MYO) devices advertising nearby.
    """

    address: str = "02:4D:59:4F:00:01"
    name: str = "Myo"
    conn_interval_s: float = 0.0125
    adv_interval_s: float = 0.02
    advertise_after_s: float = 0.0
    readvertise_after_s: float = 0.05
    refuse_connections: int = 0
    refuse_writes: int = 0
    refuse_command: int | None = None
    drop_every: int = 0
    drop_notifications: frozenset[int] = frozenset()
    disconnect_after_s: tuple[float, ...] = ()
    battery_pct: int | None = 87
    firmware: tuple[int, int, int, int] = (1, 5, 1970, 2)
    activation: float = 0.1
    activation_profile: tuple[tuple[float, float], ...] = ()
    gain_counts: float = 60.0
    floor_counts: float = 1.5
    clock_ppm: float = 0.0
    seed: int = 0
    decoys: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        positive = ("conn_interval_s", "adv_interval_s")
        for name in positive:
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"ArmbandScript.{name} must be > 0 and finite, got {getattr(self, name)!r}")
        for name in ("advertise_after_s", "readvertise_after_s", "refuse_connections", "refuse_writes",
                     "drop_every", "gain_counts", "floor_counts"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"ArmbandScript.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.drop_every == 1:
            raise ValueError("ArmbandScript.drop_every must be 0 (none) or >= 2, got 1")
        if self.battery_pct is not None and not 0 <= self.battery_pct <= 100:
            raise ValueError(f"ArmbandScript.battery_pct must be 0-100 or None, got {self.battery_pct!r}")
        if not 0.0 <= self.activation <= 1.0:
            raise ValueError(f"ArmbandScript.activation must be in [0, 1], got {self.activation!r}")
        if abs(self.clock_ppm) >= 1e4:
            raise ValueError(f"ArmbandScript.clock_ppm must be within +-1e4, got {self.clock_ppm!r}")
        if any(t < 0 for t in self.disconnect_after_s):
            raise ValueError("ArmbandScript.disconnect_after_s must hold times >= 0")
        object.__setattr__(self, "drop_notifications", frozenset(self.drop_notifications))


class ScriptedArmband:
    """The armband's state, shared by every client and scanner bound to it (module docstring).

    Args:
        script: what it does; default ``ArmbandScript()`` (well-behaved armband).
    """

    def __init__(self, script: ArmbandScript | None = None) -> None:
        self.script = ArmbandScript() if script is None else script
        self._lock = threading.Lock()
        self._log: deque[tuple[float, str, Any]] = deque(maxlen=200_000)
        self._created_s = time.monotonic()
        self._quiet_until_s = self._created_s + self.script.advertise_after_s
        self._rng = np.random.default_rng(self.script.seed)
        self._activation: float | None = None
        self._client: ScriptedMyoClient | None = None
        self._drop_times_s: list[float] | None = None
        self._powered_off = False
        self.connect_attempts = 0
        self.connections = 0
        #: EMG notifications generated (sent or dropped) / refused writes so far.
        self.generated = 0
        self.refused = 0
        self._sent: deque[bytes] = deque(maxlen=100_000)
        #: EMG notifications delivered to a subscriber so far.
        self.sent_count = 0
        self._reset_connection_state()
        #: pass these as ``backend=`` to BleakClient / BleakScanner (or as MyoConfig.ble_backend).
        self.client_class: type[ScriptedMyoClient] = type(
            "ScriptedMyoClient", (ScriptedMyoClient,), {"armband": self})
        self.scanner_class: type[ScriptedMyoScanner] = type(
            "ScriptedMyoScanner", (ScriptedMyoScanner,), {"armband": self})

    @property
    def backends(self) -> tuple[type[ScriptedMyoClient], type[ScriptedMyoScanner]]:
        """(client class, scanner class) bound to this armband."""
        return self.client_class, self.scanner_class

    # ------------------------------------------------------ test inspection
    def events(self, kind: str | None = None) -> list[tuple[str, Any]]:
        """(kind, detail) of everything that happened, in order; only ``kind`` when given.

        Kinds: connect-attempt, connect-refused, connected, read, subscribe, unsubscribe,
        command (accepted bytes), refused (bytes), invalid (bytes), disconnect
        ("local" / "remote" / "deep-sleep"), disconnected-callback (reason), dropped
        (notification index).
        """
        with self._lock:
            return [(k, d) for _, k, d in self._log if kind is None or k == kind]

    def event_times(self, kind: str) -> list[float]:
        """Monotonic times (s) of the events of ``kind``."""
        with self._lock:
            return [t for t, k, _ in self._log if k == kind]

    def commands(self) -> list[bytes]:
        """Command bytes accepted, in order."""
        return [d for _, d in self.events("command")]

    def sent_payloads(self) -> list[bytes]:
        """The latest EMG payloads delivered to a subscriber (at most 100 000), oldest first."""
        with self._lock:
            return list(self._sent)

    def set_activation(self, level: float | None) -> None:
        """Set the activation in [0, 1] from now on (None: back to the script). Any thread."""
        if level is not None and not 0.0 <= level <= 1.0:
            raise ValueError(f"activation must be in [0, 1], got {level!r}")
        self._activation = level

    @property
    def connected(self) -> bool:
        return self._client is not None

    def advertising(self, now_s: float | None = None) -> bool:
        """It advertises when powered, not connected and not in a silent window."""
        now_s = time.monotonic() if now_s is None else now_s
        return not self._powered_off and self._client is None and now_s >= self._quiet_until_s

    # --------------------------------------------------------- the device
    def _record(self, kind: str, detail: Any = None) -> None:
        with self._lock:
            self._log.append((time.monotonic(), kind, detail))

    def _reset_connection_state(self) -> None:
        # Subscriptions and modes do not survive a connection (streaming stops on disconnect).
        self.emg_mode = 0
        self.imu_mode = 0
        self.sleep_mode = 0
        self.vibrations = 0
        self._emg_start_s: float | None = None
        self._emg_next = 0
        self._imu_start_s: float | None = None
        self._imu_next = 0

    def _level(self, now_s: float) -> float:
        if self._activation is not None:
            return self._activation
        prof = self.script.activation_profile
        if not prof:
            return self.script.activation
        t = [p[0] for p in prof]
        v = [p[1] for p in prof]
        return float(np.interp(now_s - self._created_s, t, v))

    def _emg_payload(self, now_s: float) -> bytes:
        s = self.script
        noise = self._rng.standard_normal((2, 8))
        floor = self._rng.standard_normal((2, 8))
        raw = _OFFSETS_COUNTS + s.gain_counts * self._level(now_s) * noise + s.floor_counts * floor
        return np.clip(np.rint(raw), -128, 127).astype(np.int8).tobytes()

    def _dropped(self, index: int) -> bool:
        k = self.script.drop_every
        return index in self.script.drop_notifications or (k > 0 and (index + 1) % k == 0)

    async def _connect(self, client: ScriptedMyoClient) -> None:
        await asyncio.sleep(0.002)  # link-layer connection setup
        with self._lock:
            self.connect_attempts += 1
            attempt = self.connect_attempts
        self._record("connect-attempt", attempt)
        if not self.advertising():
            raise BleakDeviceNotFoundError(client.address, f"Device with address {client.address} was "
                                                           "not found.")
        if attempt <= self.script.refuse_connections:
            self._record("connect-refused", attempt)
            raise BleakDBusError("org.bluez.Error.Failed", ["Software caused connection abort"])
        self._client = client
        self.connections += 1
        self._reset_connection_state()
        now = time.monotonic()
        if self._drop_times_s is None:
            self._drop_times_s = sorted(now + t for t in self.script.disconnect_after_s)
        client._open_gatt(self.script.battery_pct is not None)
        self._record("connected", self.connections)
        client._task = asyncio.get_running_loop().create_task(self._connection(client))

    def _end(self, client: ScriptedMyoClient, reason: str) -> None:
        """End ``client``'s connection and fire its disconnected callback (as BlueZ does)."""
        if self._client is not client:
            return
        self._client = None
        task, client._task = client._task, None
        if task is not None and task is not asyncio.current_task():
            task.cancel()
        client._close_gatt()
        self._reset_connection_state()
        self._quiet_until_s = max(self._quiet_until_s, time.monotonic() + self.script.readvertise_after_s)
        self._record("disconnect", reason)
        if client._disconnected_callback is not None:
            self._record("disconnected-callback", reason)
            client._disconnected_callback()

    async def _connection(self, client: ScriptedMyoClient) -> None:
        """Connection events: scripted link drops, then the burst of notifications due."""
        interval = self.script.conn_interval_s
        next_s = time.monotonic() + interval
        while self._client is client:
            await asyncio.sleep(max(0.0, next_s - time.monotonic()))
            now = time.monotonic()
            next_s = max(next_s + interval, now)
            if self._drop_times_s and now >= self._drop_times_s[0]:
                self._drop_times_s.pop(0)
                self._end(client, "remote")
                return
            self._stream_emg(client, now)
            self._stream_imu(client, now)

    def _stream_emg(self, client: ScriptedMyoClient, now_s: float) -> None:
        if self._emg_start_s is None:
            return
        period = 2 * _SAMPLE_PERIOD_S / (1.0 + self.script.clock_ppm * 1e-6)
        while self._client is client and self._emg_start_s + (self._emg_next + 0.5) * period <= now_s:
            uuid = EMG_DATA_UUIDS[self._emg_next % len(EMG_DATA_UUIDS)]
            self._emg_next += 1
            index = self.generated
            self.generated += 1
            payload = self._emg_payload(now_s)  # generated whether sent or not: values are deterministic
            if self._dropped(index):
                self._record("dropped", index)
                continue
            callback = client._callbacks.get(uuid)
            if callback is not None:
                with self._lock:
                    self._sent.append(payload)
                    self.sent_count += 1
                callback(bytearray(payload))

    def _stream_imu(self, client: ScriptedMyoClient, now_s: float) -> None:
        callback = client._callbacks.get(IMU_DATA_UUID)
        if self._imu_start_s is None or callback is None:
            return
        while self._imu_start_s + (self._imu_next + 1) * _IMU_PERIOD_S <= now_s:
            self._imu_next += 1
            angle = 0.1 * self._imu_next * _IMU_PERIOD_S  # a slow turn about z, 0.1 rad/s
            quat = (math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2))
            raw = [round(q * 16384) for q in quat] + [0, 0, 2048] + [0, 0, round(math.degrees(0.1) * 16)]
            callback(bytearray(struct.pack("<10h", *raw)))

    def _read(self, uuid: str) -> bytes:
        s = self.script
        if uuid == FIRMWARE_VERSION_UUID:
            return struct.pack("<4H", *s.firmware)
        if uuid == FIRMWARE_INFO_UUID:
            serial = bytes(int(b, 16) for b in s.address.split(":"))[:6].ljust(6, b"\0")
            return serial + struct.pack("<H5B7x", 0x00FF, 0, 0, 0, 0, 1)
        if uuid == BATTERY_LEVEL_UUID and s.battery_pct is not None:
            return bytes([s.battery_pct])
        raise BleakGATTProtocolError(Att.READ_NOT_PERMITTED)

    def _command(self, client: ScriptedMyoClient, data: bytes) -> None:
        s = self.script
        targeted = s.refuse_command is None or data[:1] == bytes([s.refuse_command])
        if self.refused < s.refuse_writes and targeted:
            self.refused += 1
            self._record("refused", data)
            # What bleak 3 raises when BlueZ reports "Operation failed with ATT error: 0x0e".
            raise BleakGATTProtocolError(Att.UNLIKELY_ERROR)
        allowed = _COMMANDS.get(data[0]) if len(data) >= 2 else None
        if (allowed is None or data[1] != len(allowed) or len(data) != 2 + len(allowed)
                or any(v not in ok for v, ok in zip(data[2:], allowed, strict=True))):
            self._record("invalid", data)
            raise BleakGATTProtocolError(Att.INVALID_ATTRIBUTE_VALUE_LENGTH if allowed is None
                                         or len(data) != 2 + len(allowed) else Att.VALUE_NOT_ALLOWED)
        self._record("command", data)
        now = time.monotonic()
        if data[0] == 0x01:
            emg, imu = data[2], data[3]
            if emg and self._emg_start_s is None:
                self._emg_start_s, self._emg_next = now, 0
            elif not emg:
                self._emg_start_s = None
            if imu in (1, 3, 4) and self._imu_start_s is None:
                self._imu_start_s, self._imu_next = now, 0
            elif imu not in (1, 3, 4):
                self._imu_start_s = None
            self.emg_mode, self.imu_mode = emg, imu
        elif data[0] == 0x09:
            self.sleep_mode = data[2]
        elif data[0] == 0x03 and data[2]:
            self.vibrations += 1
        elif data[0] == 0x04:
            self._powered_off = True  # off until USB power: never advertises again
            self._end(client, "deep-sleep")


# -- the bleak backends: bleak's real client and scanner drive these, which answer
# from the armband they are bound to (ScriptedArmband.client_class / .scanner_class)
_GATT = (  # service, characteristics (uuid, properties)
    (CONTROL_SERVICE_UUID, ((FIRMWARE_INFO_UUID, ("read",)), (FIRMWARE_VERSION_UUID, ("read",)),
                            (COMMAND_UUID, ("write",)))),
    (IMU_SERVICE_UUID, ((IMU_DATA_UUID, ("notify",)), (MOTION_EVENT_UUID, ("indicate",)))),
    (CLASSIFIER_SERVICE_UUID, ((CLASSIFIER_EVENT_UUID, ("indicate",)),)),
    (EMG_SERVICE_UUID, tuple((u, ("notify",)) for u in EMG_DATA_UUIDS)),
)


class ScriptedMyoClient(BaseBleakClient):
    """bleak client backend talking to :attr:`armband` (use ``ScriptedArmband.client_class``)."""

    armband: ScriptedArmband

    def __init__(self, address_or_ble_device: Any, services: Any = None, *,
                 disconnected_callback: Callable[[], None] | None, timeout: float, **kwargs: Any) -> None:
        super().__init__(address_or_ble_device, disconnected_callback=disconnected_callback, timeout=timeout)
        if not isinstance(getattr(type(self), "armband", None), ScriptedArmband):
            raise BleakError("use ScriptedArmband(...).client_class, not ScriptedMyoClient itself")
        self._connected = False
        self._callbacks: dict[str, NotifyCallback] = {}
        self._task: asyncio.Task[None] | None = None

    @property
    def name(self) -> str:
        return self.armband.script.name

    @property
    def mtu_size(self) -> int:
        return 23

    @property
    def is_connected(self) -> bool:
        return self._connected

    def _open_gatt(self, battery: bool) -> None:
        services = BleakGATTServiceCollection()
        handle = 0
        battery_service = ((BATTERY_SERVICE_UUID, ((BATTERY_LEVEL_UUID, ("read", "notify")),)),)
        table = _GATT + (battery_service if battery else ())
        for service_uuid, chars in table:
            handle += 1
            service = BleakGATTService(None, handle, service_uuid)
            services.add_service(service)
            for uuid, props in chars:
                handle += 2  # declaration + value, as on a real GATT server
                services.add_characteristic(BleakGATTCharacteristic(None, handle, uuid, list(props),
                                                                    lambda: 20, service))
        self.services = services
        self._connected = True

    def _close_gatt(self) -> None:
        self._connected = False
        self._callbacks.clear()
        self.services = None

    async def connect(self, pair: bool, **kwargs: Any) -> None:
        if self._connected:
            raise BleakError("Client is already connected")
        await self.armband._connect(self)

    async def disconnect(self) -> None:
        if self._connected:
            await asyncio.sleep(0.001)
            self.armband._end(self, "local")

    async def pair(self, *args: Any, **kwargs: Any) -> None:
        return None

    async def unpair(self) -> None:
        return None

    def _check(self) -> None:
        if not self._connected:
            raise BleakError("Not connected")

    async def read_gatt_char(self, characteristic: BleakGATTCharacteristic, *, use_cached: bool = False,
                             **kwargs: Any) -> bytearray:
        self._check()
        await asyncio.sleep(0.001)
        self._check()
        self.armband._record("read", characteristic.uuid)
        return bytearray(self.armband._read(characteristic.uuid))

    async def read_gatt_descriptor(self, descriptor: Any, *, use_cached: bool = False,
                                   **kwargs: Any) -> bytearray:
        raise BleakGATTProtocolError(Att.READ_NOT_PERMITTED)

    async def write_gatt_char(self, characteristic: BleakGATTCharacteristic, data: Any,
                              response: bool) -> None:
        self._check()
        if characteristic.uuid != COMMAND_UUID:
            raise BleakGATTProtocolError(Att.WRITE_NOT_PERMITTED)
        if not response:
            # BlueZ rejects write-without-response on the MYO's command characteristic.
            self.armband._record("invalid", bytes(data))
            raise BleakGATTProtocolError(Att.REQUEST_NOT_SUPPORTED)
        await asyncio.sleep(0.001)
        self._check()
        self.armband._command(self, bytes(data))

    async def write_gatt_descriptor(self, descriptor: Any, data: Any) -> None:
        raise BleakGATTProtocolError(Att.WRITE_NOT_PERMITTED)

    async def start_notify(self, characteristic: BleakGATTCharacteristic, callback: NotifyCallback,
                           **kwargs: Any) -> None:
        self._check()
        if not {"notify", "indicate"} & set(characteristic.properties):
            raise BleakDBusError("org.bluez.Error.NotSupported", ["Operation is not supported"])
        await asyncio.sleep(0.001)
        self._check()
        self._callbacks[characteristic.uuid] = callback
        self.armband._record("subscribe", characteristic.uuid)

    async def stop_notify(self, characteristic: BleakGATTCharacteristic) -> None:
        self._check()
        self._callbacks.pop(characteristic.uuid, None)
        self.armband._record("unsubscribe", characteristic.uuid)


class ScriptedMyoScanner(BaseBleakScanner):
    """bleak scanner backend that hears :attr:`armband` (use ``ScriptedArmband.scanner_class``)."""

    armband: ScriptedArmband

    def __init__(self, detection_callback: Any, service_uuids: list[str] | None,
                 scanning_mode: str = "active", **kwargs: Any) -> None:
        super().__init__(detection_callback, service_uuids)
        if not isinstance(getattr(type(self), "armband", None), ScriptedArmband):
            raise BleakError("use ScriptedArmband(...).scanner_class, not ScriptedMyoScanner itself")
        self._task: asyncio.Task[None] | None = None

    async def start(self) -> None:
        self.seen_devices = {}
        self._task = asyncio.get_running_loop().create_task(self._hear())

    async def stop(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    async def _hear(self) -> None:
        armband = self.armband
        s = armband.script
        while True:
            await asyncio.sleep(s.adv_interval_s)
            if armband.advertising():
                self._heard(s.address, s.name, [CONTROL_SERVICE_UUID], -58)
            for address in s.decoys:
                self._heard(address, "HRM", ["0000180d-0000-1000-8000-00805f9b34fb"], -71)

    def _heard(self, address: str, name: str, uuids: list[str], rssi: int) -> None:
        if not self.is_allowed_uuid(uuids):
            return
        adv = AdvertisementData(local_name=name, manufacturer_data={}, service_data={},
                                service_uuids=uuids, tx_power=None, rssi=rssi, platform_data=())
        device = self.create_or_update_device(address, address, name, {"scripted": True}, adv)
        self.call_detection_callbacks(device, adv)

