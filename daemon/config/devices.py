"""The device sections of the configuration: ``[touch]`` and ``[myo]``.

Each is derived from the driver's own settings
(:class:`~reflexd.drivers.touch.config.TouchConfig`,
:class:`~reflexd.drivers.myo.emg.MyoConfig`) by
:func:`reflexd.daemon.config.loader.derived_section`: its keys are the fields a
user sets for a real device, with the driver's defaults and ranges; the
driver's configuration is built on demand with the run's own values (the rate).
"""

from __future__ import annotations

from typing import Any

from reflexd.daemon.config.loader import derived_section
from reflexd.drivers.myo.emg import MyoConfig
from reflexd.drivers.touch.config import TouchConfig

__all__ = ["MyoSection", "TouchSection"]


class TouchSection(derived_section("touch", TouchConfig, [
        "library", "device_name", "require_calibration", "velocity_filter_hz", "stall_timeout_s",
        "open_timeout_s", "command_timeout_ms"])):
    """``[touch]``: the 3D Systems Touch through OpenHaptics (``run.arm = "touch"``),
    keys of :class:`~reflexd.drivers.touch.config.TouchConfig` (meaning, units,
    defaults and ranges there): ``library``, ``device_name``,
    ``require_calibration``, ``velocity_filter_hz``, ``stall_timeout_s``,
    ``open_timeout_s``, ``command_timeout_ms`` (the age after which the servo
    tick applies zero torque; unset: three servo periods). The bounds that
    depend on the rate (the velocity filter's, the command timeout's) are
    checked when :meth:`touch_config` builds the driver's configuration.
    """

    def touch_config(self, rate_hz: float = 1000.0) -> TouchConfig:
        """The driver's :class:`~reflexd.drivers.touch.config.TouchConfig` at ``rate_hz``.

        Raises:
            ConfigError: a value the driver refuses, naming the key.
        """
        return self.build(rate_hz=rate_hz)


class MyoSection(derived_section("myo", MyoConfig, [
        "address", "scan_timeout_s", "connect_timeout_s", "reconnect_backoff_initial_s",
        "reconnect_backoff_max_s", "vibrate_on_connect"], trial={"address": None})):
    """``[myo]``: the MYO armband over Bluetooth LE (``run.emg = "myo"``), keys of
    :class:`~reflexd.drivers.myo.emg.MyoConfig` (meaning, units, defaults and
    ranges there): ``address``, ``scan_timeout_s``, ``connect_timeout_s``,
    ``reconnect_backoff_initial_s``, ``reconnect_backoff_max_s``,
    ``vibrate_on_connect``. The address's form is checked when
    :meth:`myo_config` builds the driver's configuration; the back-off rule at load.
    """

    def myo_config(self, ble_backend: tuple[type, type | None] | None = None) -> Any:
        """The driver's :class:`~reflexd.drivers.myo.emg.MyoConfig`.

        ``ble_backend`` replaces BlueZ by another bleak backend (the scripted
        armband of :mod:`reflexd.drivers.myo.scripted`).

        Raises:
            ConfigError: a value the driver refuses (a malformed address), naming the key.
        """
        return self.build(ble_backend=ble_backend)
