"""The MYO armband as an :class:`~reflexd.drivers.emg.Emg` backend (``"myo"``, bleak over BLE).

``MyoEmg(MyoConfig(...))`` does no I/O. :meth:`MyoEmg.open` starts the link
thread (:mod:`reflexd.drivers.myo.link`) and blocks until the first session is
set up, for at most ``connect_timeout_s``; the link then keeps the armband
connected (reconnecting with back-off) until :meth:`MyoEmg.close`, which stops
and joins the thread. :meth:`MyoEmg.poll` never blocks: it takes what the link
buffered (a lock held for a swap) and returns it.

Stamps on the caller's timeline. The link stamps arrivals with
``time.monotonic_ns()`` and builds the nominal 200 Hz grid there
(:class:`~reflexd.drivers.myo.sample_clock.SampleClock`). ``poll(now_ns)``
reads ``time.monotonic_ns()`` too and maps the stamps with the offset
``now_ns - monotonic`` (:class:`~reflexd.drivers.myo.sample_clock.TimelineMap`:
the least-delayed recent measurement, so a thread switch between the caller's
clock read and ours does not jitter the stamps). Any caller clock that runs at
the rate of real time works (a real-time loop's clock on CLOCK_MONOTONIC has
offset 0); a simulated clock that does not follow real time makes no sense for
a real armband. A poll returns only samples stamped at or before ``now_ns``;
later ones (the grid can run up to a few ms ahead of an arrival) wait for the
next poll.

Loss: ``EmgBatch.lost`` is what the sample clock detected plus what the
hand-off buffer dropped when the control thread did not poll for
``buffer_samples`` samples. A reconnect is not counted as loss (the armband
stopped streaming); stamps continue on a re-anchored grid and stay increasing.

Errors of open(): no armband advertising -> DeviceNotFound; BlueZ unreachable
or access refused -> PermissionDenied with a hint; no or powered-off adapter
-> DeviceNotFound; found but not set up in time -> DeviceTimeout; an answer
that does not decode -> the protocol error.

Threads: ``poll``, ``status`` and ``close`` from one (the control) thread.
"""

from __future__ import annotations

import asyncio
import re
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from bleak import BleakClient, BleakScanner
from bleak.backends.client import BaseBleakClient
from bleak.backends.scanner import BaseBleakScanner
from bleak.exc import BleakBluetoothNotAvailableError, BleakBluetoothNotAvailableReason, BleakDBusError

from reflexd.checks import bounded, check_fields, config_or_default
from reflexd.drivers.emg import Emg, empty_batch
from reflexd.drivers.errors import DeviceError, DeviceNotFound, DeviceTimeout, PermissionDenied, ProtocolError
from reflexd.drivers.myo.link import MyoLink
from reflexd.drivers.myo.link_status import LinkStatus, Notification, Phase, is_myo_advertisement
from reflexd.drivers.myo.protocol import (
    BATTERY_LEVEL_UUID,
    CONTROL_SERVICE_UUID,
    EMG_SAMPLES_PER_PAYLOAD,
    FIRMWARE_VERSION_UUID,
    EmgMode,
    MyoProtocolError,
    decode_battery,
    decode_firmware_version,
)
from reflexd.drivers.myo.sample_clock import TimelineMap
from reflexd.drivers.probe import Finding
from reflexd.drivers.types import EMG_CHANNELS, EMG_RATE_HZ, EmgBatch, EmgStatus

__all__ = ["MyoConfig", "MyoEmg", "probe", "classify_error", "PERMISSION", "NO_ADAPTER"]

_PERIOD_NS = round(1e9 / EMG_RATE_HZ)
_SAMPLE_OFFSETS_NS = np.arange(EMG_SAMPLES_PER_PAYLOAD, dtype=np.int64) * _PERIOD_NS
_ADDRESS = re.compile(r"^([0-9A-Fa-f]{2}:){5}[0-9A-Fa-f]{2}$"  # MAC
                      r"|^[0-9A-Fa-f]{8}(-[0-9A-Fa-f]{4}){3}-[0-9A-Fa-f]{12}$")  # macOS device UUID
_NOT_FOUND_HINT = ("is it awake (tap it / plug USB) and in range, and not connected to another host "
                   "(MYO Connect, a phone)?")
_PERMISSION_HINT = ("add the user to the 'bluetooth' group and log in again, or allow it org.bluez in the "
                    "D-Bus policy; in a container mount /run/dbus/system_bus_socket and run bluetoothd "
                    "on the host")
#: classify_error kinds: retrying does not help, open() fails at once.
PERMISSION = "permission"
NO_ADAPTER = "no-adapter"


def classify_error(exc: BaseException) -> tuple[str | None, str, str]:
    """(PERMISSION, NO_ADAPTER or None, words, hint) for an exception from bleak on BlueZ.

    Recognises no system D-Bus, refused access, bluetoothd not running, no or a
    powered-off adapter; anything else gives None and the exception in words.
    """
    text = f"{type(exc).__name__}: {exc}"
    if isinstance(exc, BleakBluetoothNotAvailableError):
        reason = exc.reason
        if reason in (BleakBluetoothNotAvailableReason.NO_BLUETOOTH,
                      BleakBluetoothNotAvailableReason.NO_BLE_CENTRAL_ROLE):
            return (NO_ADAPTER, f"no Bluetooth LE adapter ({exc.args[0]})",
                    "plug in a Bluetooth LE adapter; check 'bluetoothctl list' and 'rfkill list'")
        if reason == BleakBluetoothNotAvailableReason.POWERED_OFF:
            return (NO_ADAPTER, "the Bluetooth adapter is powered off",
                    "'bluetoothctl power on' (and 'rfkill unblock bluetooth' if it is blocked)")
        return PERMISSION, f"BlueZ refused access ({exc.args[0]})", _PERMISSION_HINT
    if isinstance(exc, PermissionError):
        return PERMISSION, f"access to the system D-Bus denied ({text})", _PERMISSION_HINT
    if isinstance(exc, (FileNotFoundError, ConnectionRefusedError)):
        return (PERMISSION, f"BlueZ is unreachable: no system D-Bus ({text})",
                "is bluetoothd running ('systemctl status bluetooth')? " + _PERMISSION_HINT)
    if isinstance(exc, BleakDBusError):
        name = exc.dbus_error
        if name.endswith(("AccessDenied", "NotAuthorized", "AuthFailed", "NotPermitted")):
            return PERMISSION, f"BlueZ refused access ({exc})", _PERMISSION_HINT
        if name.endswith(("ServiceUnknown", "NameHasNoOwner")):
            return (PERMISSION, f"BlueZ (bluetoothd) is not running ({exc})",
                    "start it: 'sudo systemctl start bluetooth'")
    return None, text, ""


_EMPTY = empty_batch(readonly=True)


@dataclass(frozen=True)
class MyoConfig:
    """Configuration of the ``myo`` backend (validated on construction; ValueError names the field).

    Attributes:
        address: MAC address (``AA:BB:CC:DD:EE:FF``; a UUID on macOS), or None for the first
            armband advertising the MYO control service.
        scan_timeout_s: one discovery scan, s.
        connect_timeout_s: bound of open() (discovery, connection and setup, retries included)
            and of each GATT step, s.
        reconnect_backoff_initial_s / reconnect_backoff_max_s: delay after the first failed
            attempt, doubled per further failure up to the max, s.
        vibrate_on_connect: a short vibration tells the wearer the armband is streaming.
        emg_mode: 3 raw or 2 filtered (set_mode's emg byte).
        buffer_samples: samples the hand-off buffer holds between polls (older are dropped, counted lost).
        ble_backend: (client backend class, scanner backend class) for bleak's ``backend=``, or None
            for the platform's (BlueZ). Tests and demos pass ``ScriptedArmband(...).backends``.
    """

    address: str | None = None
    scan_timeout_s: float = bounded(5.0, gt=0)
    connect_timeout_s: float = bounded(20.0, gt=0)
    reconnect_backoff_initial_s: float = bounded(0.5, gt=0)
    reconnect_backoff_max_s: float = bounded(10.0, gt=0)
    vibrate_on_connect: bool = True
    emg_mode: int = int(EmgMode.RAW)
    buffer_samples: int = 2000
    ble_backend: tuple[type, type | None] | None = None

    def __post_init__(self) -> None:
        if self.address is not None and not (isinstance(self.address, str) and _ADDRESS.match(self.address)):
            raise ValueError(f"MyoConfig.address must be a MAC address like 'AA:BB:CC:DD:EE:FF' (or a "
                             f"UUID) or None, got {self.address!r}")
        check_fields(self)
        if self.reconnect_backoff_max_s < self.reconnect_backoff_initial_s:
            raise ValueError("MyoConfig.reconnect_backoff_max_s must be at least "
                             f"reconnect_backoff_initial_s ({self.reconnect_backoff_initial_s:g}), "
                             f"got {self.reconnect_backoff_max_s:g}")
        if not isinstance(self.vibrate_on_connect, bool):
            raise ValueError(f"MyoConfig.vibrate_on_connect must be a bool, got {self.vibrate_on_connect!r}")
        if (isinstance(self.emg_mode, bool) or not isinstance(self.emg_mode, int)
                or self.emg_mode not in (EmgMode.FILTERED, EmgMode.RAW)):
            raise ValueError(f"MyoConfig.emg_mode must be 3 (raw) or 2 (filtered), got {self.emg_mode!r}")
        if isinstance(self.buffer_samples, bool) or not isinstance(self.buffer_samples, int) or \
                self.buffer_samples < EMG_SAMPLES_PER_PAYLOAD:
            raise ValueError(f"MyoConfig.buffer_samples must be an int >= 2, got {self.buffer_samples!r}")
        if self.ble_backend is not None:
            pair = self.ble_backend
            ok = (isinstance(pair, tuple) and len(pair) == 2
                  and isinstance(pair[0], type) and issubclass(pair[0], BaseBleakClient)
                  and (pair[1] is None
                       or (isinstance(pair[1], type) and issubclass(pair[1], BaseBleakScanner))))
            if not ok:
                raise ValueError("MyoConfig.ble_backend must be (BaseBleakClient subclass, BaseBleakScanner "
                                 f"subclass or None) or None, got {self.ble_backend!r}")


class MyoEmg(Emg):
    """MYO armband over BLE (module docstring), registered as ``"myo"``.

    Args:
        config: default ``MyoConfig()`` (first armband advertising, raw EMG, BlueZ).

    Raises:
        ValueError: ``config`` is not a :class:`MyoConfig`.
    """

    backend = "myo"

    def __init__(self, config: MyoConfig | None = None) -> None:
        super().__init__()
        cfg = config_or_default(config, MyoConfig, "MyoEmg")
        self.config = cfg
        self._link: MyoLink | None = None
        self._last_link_status: LinkStatus | None = None
        self._reset_session()

    def _reset_session(self) -> None:
        self._timeline = TimelineMap()
        self._pending: deque[Notification] = deque()
        self._received = 0
        self._lost = 0
        self._last_stamp_ns: int | None = None

    @property
    def _who(self) -> str:
        return f"{self.name} {self.config.address or '(first advertising)'}"

    @property
    def link_status(self) -> LinkStatus | None:
        """Link details (reconnects, firmware, attempts, last error, ...), or None before open()."""
        return self._link.status if self._link is not None else self._last_link_status

    # ------------------------------------------------------------ lifecycle
    def _open(self) -> None:
        """Start the link thread and block until the first setup completes (<= connect_timeout_s).

        Raises:
            DeviceNotFound, PermissionDenied, DeviceTimeout, ProtocolError: see the module docstring.
        """
        self._reset_session()
        link = MyoLink(self.config)
        link.start()
        deadline = time.monotonic() + self.config.connect_timeout_s
        done = 0
        while link.status.sessions == 0 and link.alive:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            done = link.wait_attempt(done, remaining)
            exc = link.last_exception
            if link.status.sessions == 0 and exc is not None and classify_error(exc)[0] is not None:
                break  # permission or adapter: retrying inside open() cannot help
        if link.status.sessions > 0:
            self._link = link
            return
        link.stop()
        link.join()
        self._last_link_status = link.status
        raise self._open_error(link.status, link.last_exception) from link.last_exception

    def _open_error(self, st: LinkStatus, exc: BaseException | None) -> DeviceError:
        t = self.config.connect_timeout_s
        kind, words, hint = classify_error(exc) if exc is not None else (None, "", "")
        if kind == PERMISSION:
            return PermissionDenied(self._who, f"cannot use Bluetooth: {words}", hint=hint)
        if kind == NO_ADAPTER:
            return DeviceNotFound(self._who, f"{words} ({hint})")
        if isinstance(exc, MyoProtocolError):
            return ProtocolError(self._who, f"the armband's answer did not decode: {st.last_error}")
        if st.last_phase is None and st.step not in (None, "discovery"):
            return DeviceTimeout(self._who, f"MYO found but its setup did not complete within {t:g} s "
                                            f"(stuck in {st.step})")
        if st.last_phase in (Phase.NOT_FOUND, None):
            target = (f"with address {self.config.address}" if self.config.address
                      else f"advertising the control service {CONTROL_SERVICE_UUID}")
            return DeviceNotFound(self._who, f"no MYO {target} within {t:g} s ({st.attempts} scans); "
                                             f"{_NOT_FOUND_HINT}")
        return DeviceTimeout(self._who, f"MYO found but not set up within {t:g} s after {st.attempts} "
                                        f"attempts; last error: {st.last_error}")

    def _close(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            link.stop()
            link.join()
            self._last_link_status = link.status

    # ----------------------------------------------------------------- poll
    def _poll(self, now_ns: int) -> EmgBatch:
        """Samples stamped at or before ``now_ns`` that were not returned before. Never blocks.

        Returns a shared read-only empty batch when there is nothing; otherwise (n,) int64
        stamps on the caller's timeline, (n, 8) int8 counts and ``lost`` since the previous batch.
        """
        assert self._link is not None
        offset = self._timeline.update(now_ns, time.monotonic_ns())
        items, overflow_lost = self._link.buffer.drain()
        pending = self._pending
        if items:
            pending.extend(items)
        last_ns = now_ns - offset - (EMG_SAMPLES_PER_PAYLOAD - 1) * _PERIOD_NS
        ready = 0
        for item in pending:
            if item.stamp_ns > last_ns:
                break
            ready += 1
        if ready == 0:
            if overflow_lost == 0:
                return _EMPTY
            self._lost += overflow_lost
            return EmgBatch(_EMPTY.stamp_ns, _EMPTY.samples, overflow_lost)
        taken = [pending.popleft() for _ in range(ready)]
        firsts = np.fromiter((it.stamp_ns for it in taken), dtype=np.int64, count=ready) + offset
        stamps = (firsts[:, None] + _SAMPLE_OFFSETS_NS).ravel()
        samples = np.concatenate([it.samples for it in taken]).reshape(-1, EMG_CHANNELS)
        lost = overflow_lost + sum(it.lost for it in taken)
        self._received += int(stamps.shape[0])
        self._lost += lost
        self._last_stamp_ns = int(stamps[-1])
        return EmgBatch(stamps, samples, lost)

    def status(self) -> EmgStatus:
        """Link status now; counters since the latest open(): samples as returned by
        poll(), ``reconnects`` and ``disconnects`` (unexpected ones) of the link
        (:attr:`link_status`; 0 before the first open). Never raises."""
        st = self._link.status if self._link is not None else None
        counts = self.link_status
        return EmgStatus(connected=self.is_open and st is not None and st.connected,
                         battery_pct=st.battery_pct if st is not None else None,
                         received_samples=self._received, lost_samples=self._lost,
                         reconnects=counts.reconnects if counts is not None else 0,
                         disconnects=counts.disconnects if counts is not None else 0,
                         last_sample_ns=self._last_stamp_ns)


# ----------------------------------------------------------------- probe
def probe(address: str | None = None, timeout_s: float = 5.0, *,
          ble_backend: tuple[type, type | None] | None = None, read_battery: bool = True) -> list[Finding]:
    """What ``reflexd devices`` reports about Bluetooth and MYO armbands nearby.

    Scans for ``timeout_s`` (blocks the calling thread; not from inside a running
    event loop): one finding for the adapter (present, powered, BlueZ reachable),
    then one per MYO advertising the control service (or with ``address``) with its
    address and signal, plus firmware and battery when ``read_battery`` (a short
    connection that reads them and disconnects: no streaming, no mode change).
    Never raises for a missing device; ValueError for a bad address.
    """
    MyoConfig(address=address, scan_timeout_s=timeout_s, ble_backend=ble_backend)  # validates
    return asyncio.run(_probe(address, timeout_s, ble_backend, read_battery))


async def _probe(address: str | None, timeout_s: float, ble_backend: tuple[type, type | None] | None,
                 read_battery: bool) -> list[Finding]:
    client_cls, scanner_cls = ble_backend if ble_backend else (None, None)
    scan_kw = {} if scanner_cls is None else {"backend": scanner_cls}
    try:
        seen = await BleakScanner.discover(timeout=timeout_s, return_adv=True, **scan_kw)
    except Exception as e:  # a probe reports, never raises: the error becomes the finding
        _, words, hint = classify_error(e)
        return [Finding("bluetooth", False, f"Bluetooth unusable: {words}",
                        hint or "check 'bluetoothctl show' and 'systemctl status bluetooth'")]
    findings = [Finding("bluetooth", True, "Bluetooth adapter present and powered (BlueZ reachable)")]
    myos = [(d, adv) for d, adv in seen.values()
            if (d.address.lower() == address.lower() if address else is_myo_advertisement(d, adv))]
    if not myos:
        target = f"with address {address}" if address else "advertising the control service"
        findings.append(Finding("myo", False, f"no MYO {target} within {timeout_s:g} s", _NOT_FOUND_HINT))
        return findings
    for device, adv in myos:
        what = f"MYO {device.address} ({adv.local_name or device.name or 'no name'}, RSSI {adv.rssi} dBm)"
        if read_battery:
            what += await _read_details(device, client_cls, timeout_s)
        findings.append(Finding("myo", True, what))
    return findings


async def _read_details(device: object, client_cls: type | None, timeout_s: float) -> str:
    kw = {} if client_cls is None else {"backend": client_cls}
    try:
        async with asyncio.timeout(timeout_s):
            async with BleakClient(device, timeout=timeout_s, **kw) as client:  # type: ignore[arg-type]
                fw = decode_firmware_version(await client.read_gatt_char(FIRMWARE_VERSION_UUID))
                words = f", firmware {fw}"
                if client.services.get_characteristic(BATTERY_LEVEL_UUID) is not None:
                    level = decode_battery(await client.read_gatt_char(BATTERY_LEVEL_UUID))
                    words += f", battery {level} %"
                else:
                    words += ", battery not exposed"
                return words
    except Exception as e:  # optional detail of a probe: say why it is missing
        return f", details not readable ({type(e).__name__}: {e})"
