"""bleak backends of the scripted armband: the client and scanner classes
that bleak's real ``BleakClient(..., backend=...)`` and ``BleakScanner``
drive, answering from a :class:`~reflexd.drivers.myo.scripted.ScriptedArmband`.

Use ``ScriptedArmband(...).client_class`` / ``.scanner_class`` (bound to
that armband), not these classes themselves.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from bleak.backends.characteristic import BleakGATTCharacteristic
from bleak.backends.client import BaseBleakClient, NotifyCallback
from bleak.backends.scanner import AdvertisementData, BaseBleakScanner
from bleak.backends.service import BleakGATTService, BleakGATTServiceCollection
from bleak.exc import BleakDBusError, BleakError, BleakGATTProtocolError
from bleak.exc import BleakGATTProtocolErrorCode as Att

from reflexd.drivers.myo.protocol import (
    BATTERY_LEVEL_UUID, BATTERY_SERVICE_UUID, CLASSIFIER_EVENT_UUID, CLASSIFIER_SERVICE_UUID, COMMAND_UUID,
    CONTROL_SERVICE_UUID, EMG_DATA_UUIDS, EMG_SERVICE_UUID, FIRMWARE_INFO_UUID, FIRMWARE_VERSION_UUID,
    IMU_DATA_UUID, IMU_SERVICE_UUID, MOTION_EVENT_UUID,
)

if TYPE_CHECKING:
    from reflexd.drivers.myo.scripted import ScriptedArmband

__all__ = ["ScriptedMyoClient", "ScriptedMyoScanner"]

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
        if not isinstance(getattr(type(self), "armband", None), _armband_type()):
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
        if not isinstance(getattr(type(self), "armband", None), _armband_type()):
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


def _armband_type() -> type:
    from reflexd.drivers.myo.scripted import ScriptedArmband  # the armband module imports this one

    return ScriptedArmband
