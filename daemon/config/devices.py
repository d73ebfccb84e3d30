"""The device sections of the configuration: ``[touch]`` and ``[myo]``.

Each section holds what a user sets for a real device, with the driver's
defaults, and builds the driver's own configuration
(:class:`~reflexd.drivers.touch.arm.TouchConfig`,
:class:`~reflexd.drivers.myo.emg.MyoConfig`) on demand, so reading a
configuration imports no driver.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from reflexd.daemon.config.values import ConfigError, _bool, _number, _set

__all__ = ["MyoSection", "TouchSection"]


def _text(key: str, v: object, *, optional: bool = False) -> str | None:
    if v is None and optional:
        return None
    if not isinstance(v, str) or not v.strip():
        raise ConfigError(key, "expected a non-empty string" + (' or "none"' if optional else "")
                          + f", got {v!r}")
    return v


@dataclass(frozen=True)
class TouchSection:
    """``[touch]``: the 3D Systems Touch through OpenHaptics (``run.arm = "touch"``).

    Attributes:
        library: the OpenHaptics HD library, a soname the loader searches
            (``libHD.so``) or a path.
        device_name: the HD device name, or None for the default device.
        require_calibration: refuse a device that needs manual calibration.
        velocity_filter_hz: low-pass cut-off of the joint velocity estimate, Hz,
            or None for the raw backward difference (the default: the
            controller filters the acceleration itself).
        stall_timeout_s: no servo tick for this long is a stalled device, s.
        open_timeout_s: how long opening waits for the first servo tick, s.
    """

    SECTION: ClassVar[str] = "touch"
    OPTIONAL_KEYS: ClassVar[frozenset[str]] = frozenset({"device_name", "velocity_filter_hz"})
    PATH_KEYS: ClassVar[frozenset[str]] = frozenset()

    library: str = "libHD.so"
    device_name: str | None = None
    require_calibration: bool = True
    velocity_filter_hz: float | None = None
    stall_timeout_s: float = 0.05
    open_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        _set(self, "library", _text("touch.library", self.library))
        _set(self, "device_name", _text("touch.device_name", self.device_name, optional=True))
        _set(self, "require_calibration", _bool("touch.require_calibration", self.require_calibration))
        _set(self, "velocity_filter_hz",
             _number("touch.velocity_filter_hz", self.velocity_filter_hz, optional=True))
        _set(self, "stall_timeout_s", _number("touch.stall_timeout_s", self.stall_timeout_s))
        _set(self, "open_timeout_s", _number("touch.open_timeout_s", self.open_timeout_s))

    def touch_config(self, rate_hz: float = 1000.0) -> Any:
        """The driver's :class:`~reflexd.drivers.touch.arm.TouchConfig` at ``rate_hz``.

        Raises:
            ConfigError: a value the driver refuses, naming the key.
        """
        from reflexd.drivers.touch.config import TouchConfig

        try:
            return TouchConfig(library=self.library, device_name=self.device_name, rate_hz=rate_hz,
                               require_calibration=self.require_calibration,
                               velocity_filter_hz=self.velocity_filter_hz,
                               stall_timeout_s=self.stall_timeout_s, open_timeout_s=self.open_timeout_s)
        except ValueError as e:
            raise ConfigError("touch", str(e)) from None


@dataclass(frozen=True)
class MyoSection:
    """``[myo]``: the MYO armband over Bluetooth LE (``run.emg = "myo"``).

    Attributes:
        address: the armband's MAC address, or None for the first one
            advertising the MYO control service.
        scan_timeout_s: one discovery scan, s.
        connect_timeout_s: how long opening may take (discovery, connection,
            setup, retries), s.
        reconnect_backoff_initial_s, reconnect_backoff_max_s: the delay after a
            failed reconnection attempt, doubled per failure up to the max, s.
        vibrate_on_connect: a short vibration tells the wearer it streams.
    """

    SECTION: ClassVar[str] = "myo"
    OPTIONAL_KEYS: ClassVar[frozenset[str]] = frozenset({"address"})
    PATH_KEYS: ClassVar[frozenset[str]] = frozenset()

    address: str | None = None
    scan_timeout_s: float = 5.0
    connect_timeout_s: float = 20.0
    reconnect_backoff_initial_s: float = 0.5
    reconnect_backoff_max_s: float = 10.0
    vibrate_on_connect: bool = True

    def __post_init__(self) -> None:
        _set(self, "address", _text("myo.address", self.address, optional=True))
        for name in ("scan_timeout_s", "connect_timeout_s", "reconnect_backoff_initial_s",
                     "reconnect_backoff_max_s"):
            _set(self, name, _number(f"myo.{name}", getattr(self, name)))
        if self.reconnect_backoff_max_s < self.reconnect_backoff_initial_s:
            raise ConfigError("myo.reconnect_backoff_max_s",
                              f"expected at least myo.reconnect_backoff_initial_s "
                              f"({self.reconnect_backoff_initial_s:g}), got {self.reconnect_backoff_max_s:g}")
        _set(self, "vibrate_on_connect", _bool("myo.vibrate_on_connect", self.vibrate_on_connect))

    def myo_config(self, ble_backend: tuple[type, type | None] | None = None) -> Any:
        """The driver's :class:`~reflexd.drivers.myo.emg.MyoConfig`.

        ``ble_backend`` replaces BlueZ by another bleak backend (the scripted
        armband of :mod:`reflexd.drivers.myo.scripted`).

        Raises:
            ConfigError: a value the driver refuses (a malformed address), naming the key.
        """
        from reflexd.drivers.myo.emg import MyoConfig

        try:
            return MyoConfig(address=self.address, scan_timeout_s=self.scan_timeout_s,
                             connect_timeout_s=self.connect_timeout_s,
                             reconnect_backoff_initial_s=self.reconnect_backoff_initial_s,
                             reconnect_backoff_max_s=self.reconnect_backoff_max_s,
                             vibrate_on_connect=self.vibrate_on_connect, ble_backend=ble_backend)
        except ValueError as e:
            key = "myo.address" if "address" in str(e) else "myo"
            raise ConfigError(key, str(e)) from None
