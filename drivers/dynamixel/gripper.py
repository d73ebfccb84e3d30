"""A gripper on one Dynamixel X-series servo in current-based position mode.

:class:`DynamixelGripper` (backend "dynamixel") implements
:class:`~reflexd.drivers.gripper.Gripper` over :class:`~.bus.DynamixelBus`:

* ``open()``: ping (optionally check the model number), torque off, operating
  mode 5 (current-based position), write the current limit (EEPROM, so only
  with torque off), set the goal to the present position (the jaw holds where
  it is), torque on.
* ``command(position_rad, current_limit_a)``: goal current (int16), then goal
  position (int32; 4096 counts per turn, ``zero_offset_counts`` = 0 rad).
* ``state()``: one read of the contiguous block moving (122) .. present
  position (132..135); the hardware error status (70) is read only when the
  reply carries the hardware-alert bit.
* ``recover()``: read the hardware error status, reboot, wait (bounded) until
  the servo answers a ping, then configure it again as ``open()`` does.
* ``close()``: torque off, then close the port; safe to call twice.

:func:`probe` checks the serial ports, their permissions, the USB latency timer
and whether the servo answers at the configured id and baud rate.
"""

from __future__ import annotations

import glob
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, fields

from reflexd.drivers.dynamixel.bus import DIALOUT_HINT, DynamixelBus, DynamixelError, latency_timer_ms
from reflexd.drivers.dynamixel.protocol import DynamixelProtocolError
from reflexd.drivers.errors import DeviceError, DeviceTimeout
from reflexd.drivers.gripper import Gripper, GripperLimits, GripperState
from reflexd.drivers.probe import Finding

__all__ = ["DynamixelGripper", "DynamixelGripperConfig", "HARDWARE_ERROR_BITS", "SERIAL_PORT_PATTERNS",
           "probe"]

log = logging.getLogger(__name__)

#: X-series hardware error status bits (address 70) by name (unverified: messages only)
HARDWARE_ERROR_BITS: dict[int, str] = {
    0x01: "input voltage", 0x04: "overheating", 0x08: "motor encoder", 0x10: "electrical shock",
    0x20: "overload",
}
#: where probe() looks for adapters when no port is given
SERIAL_PORT_PATTERNS: tuple[str, ...] = ("/dev/ttyUSB*", "/dev/ttyACM*")
_TWO_PI = 2.0 * math.pi
_INT_FIELDS = ("baudrate", "dxl_id", "zero_offset_counts", "counts_per_turn", "operating_mode")


def describe_hardware_error(bits: int) -> str:
    """Names of the set hardware error bits ("overload, overheating"), or "none"."""
    names = [n for b, n in HARDWARE_ERROR_BITS.items() if bits & b]
    rest = bits & ~sum(HARDWARE_ERROR_BITS)
    if rest:
        names.append(f"bits 0x{rest:02X}")
    return ", ".join(names) or "none"


@dataclass(frozen=True)
class DynamixelGripperConfig:
    """Configuration of a Dynamixel gripper; validated on construction
    (ValueError naming the field).

    Attributes:
        port: serial device or pyserial URL.
        baudrate: bits per second.
        dxl_id: servo id, 0..252.
        current_limit_a: the largest current a command may ask for, A; written
            to the servo's current limit on open.
        position_min_rad, position_max_rad: accepted goal positions, rad.
        zero_offset_counts: position counts at 0 rad (2048 = the centre of a turn).
        counts_per_turn: position counts per revolution.
        current_a_per_lsb: current unit, A per count (X-series 2.69 mA; unverified,
            models differ).
        model_number: expected model number; None skips the check.
        timeout_s: status timeout of one request, s.
        reboot_timeout_s: how long recover() waits for the servo after a reboot, s.
        operating_mode: value written to the operating mode (5 = current-based position).
        addr_*: control table addresses (X-series defaults; current limit 38 and
            moving 122 are unverified).
    """

    port: str
    baudrate: int = 57600
    dxl_id: int = 1
    current_limit_a: float = 1.0
    position_min_rad: float = -math.pi
    position_max_rad: float = math.pi
    zero_offset_counts: int = 2048
    counts_per_turn: int = 4096
    current_a_per_lsb: float = 0.00269
    model_number: int | None = None
    timeout_s: float = 0.1
    reboot_timeout_s: float = 3.0
    operating_mode: int = 5
    addr_operating_mode: int = 11
    addr_current_limit: int = 38
    addr_torque_enable: int = 64
    addr_hardware_error: int = 70
    addr_goal_current: int = 102
    addr_goal_position: int = 116
    addr_moving: int = 122
    addr_present_current: int = 126
    addr_present_position: int = 132

    def __post_init__(self) -> None:
        def bad(name: str, what: str) -> ValueError:
            return ValueError(f"DynamixelGripperConfig.{name} {what}, got {getattr(self, name)!r}")

        if not isinstance(self.port, str) or not self.port:
            raise bad("port", "must be a non-empty string")
        for f in fields(self):
            v = getattr(self, f.name)
            if (f.name in _INT_FIELDS or f.name.startswith("addr_")) and (
                    not isinstance(v, int) or isinstance(v, bool)):
                raise bad(f.name, "must be an int")
            if f.name.startswith("addr_") and not 0 <= v <= 0xFFFF:
                raise bad(f.name, "must be an address in 0..65535")
        if self.baudrate <= 0:
            raise bad("baudrate", "must be > 0")
        if not 0 <= self.dxl_id <= 252:
            raise bad("dxl_id", "must be in 0..252")
        for name in ("current_limit_a", "position_min_rad", "position_max_rad", "current_a_per_lsb",
                     "timeout_s", "reboot_timeout_s"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise bad(name, "must be a finite number")
        for name in ("current_limit_a", "current_a_per_lsb", "timeout_s", "reboot_timeout_s"):
            if getattr(self, name) <= 0:
                raise bad(name, "must be > 0")
        if self.current_limit_a / self.current_a_per_lsb > 32767:
            raise bad("current_limit_a", "exceeds the int16 current register")
        if self.position_min_rad >= self.position_max_rad:
            raise bad("position_min_rad", "must be below position_max_rad")
        if self.counts_per_turn <= 0:
            raise bad("counts_per_turn", "must be > 0")
        if self.model_number is not None and (not isinstance(self.model_number, int)
                                              or not 0 <= self.model_number <= 0xFFFF):
            raise bad("model_number", "must be None or an int in 0..65535")
        if not 0 <= self.operating_mode <= 255:
            raise bad("operating_mode", "must be in 0..255")


class DynamixelGripper(Gripper):
    """A gripper on one Dynamixel servo (module docstring).

    Args:
        config: the configuration.
        clock_ns: the clock stamping :class:`GripperState`, ns (the caller's
            clock, so simulated time drops in).
    """

    backend = "dynamixel"

    def __init__(self, config: DynamixelGripperConfig,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        super().__init__()
        self.config = config
        self._clock_ns = clock_ns
        self._bus = DynamixelBus(config.port, config.baudrate, config.timeout_s)
        self._limits = GripperLimits(config.position_min_rad, config.position_max_rad,
                                     config.current_limit_a)
        c = config
        self._block = (min(c.addr_moving, c.addr_present_current, c.addr_present_position),
                       max(c.addr_moving + 1, c.addr_present_current + 2, c.addr_present_position + 4))
        #: hardware error bits found by the last recover() (0 = none)
        self.last_hardware_error = 0

    @property
    def name(self) -> str:
        return f"gripper/dynamixel@{self.config.port}#{self.config.dxl_id}"

    @property
    def limits(self) -> GripperLimits:
        return self._limits

    @property
    def bus(self) -> DynamixelBus:
        """The serial line (for diagnostics; its lifecycle follows the gripper)."""
        return self._bus

    # -- conversions -----------------------------------------------------------
    def _counts(self, position_rad: float) -> int:
        c = self.config
        return round(c.zero_offset_counts + position_rad * c.counts_per_turn / _TWO_PI)

    def _rad(self, counts: int) -> float:
        c = self.config
        return (counts - c.zero_offset_counts) * _TWO_PI / c.counts_per_turn

    def _current_counts(self, current_a: float) -> int:
        return min(32767, round(current_a / self.config.current_a_per_lsb))

    # -- lifecycle ---------------------------------------------------------------
    def _open(self) -> None:
        c = self.config
        self._bus.open()
        try:
            model, firmware = self._bus.ping(c.dxl_id)
            log.info("%s: model %d, firmware %d", self.name, model, firmware)
            if c.model_number is not None and model != c.model_number:
                raise DeviceError(self.name, f"id {c.dxl_id} is model {model}, configured {c.model_number}")
            self._configure()
        except BaseException:
            self._bus.close()
            raise

    def _configure(self) -> None:
        """Torque off, mode, current limit, goal = present position, torque on."""
        c, bus = self.config, self._bus
        bus.write_u8(c.dxl_id, c.addr_torque_enable, 0)
        bus.write_u8(c.dxl_id, c.addr_operating_mode, c.operating_mode)
        limit = self._current_counts(c.current_limit_a)
        bus.write_u16(c.dxl_id, c.addr_current_limit, limit)
        present = bus.read_i32(c.dxl_id, c.addr_present_position)
        bus.write_i16(c.dxl_id, c.addr_goal_current, limit)
        bus.write_i32(c.dxl_id, c.addr_goal_position, present)
        try:
            bus.write_u8(c.dxl_id, c.addr_torque_enable, 1)
        except DynamixelError as e:
            # a servo holding a hardware error may refuse torque; stay open so recover() can run
            if not e.hardware_alert:
                raise
        if bus.hardware_alert(c.dxl_id):
            log.warning("%s: the servo reports a hardware error, torque stays off; recover() reboots it",
                        self.name)

    def _close(self) -> None:
        try:
            self._bus.write_u8(self.config.dxl_id, self.config.addr_torque_enable, 0)
        except DeviceError as e:
            log.warning("%s: torque off on close failed: %s", self.name, e)
        finally:
            self._bus.close()

    # -- gripper ---------------------------------------------------------------------
    def _command(self, position_rad: float, current_limit_a: float) -> None:
        c = self.config
        # the current first, so the new limit holds before the jaw moves
        self._bus.write_i16(c.dxl_id, c.addr_goal_current, self._current_counts(current_limit_a))
        self._bus.write_i32(c.dxl_id, c.addr_goal_position, self._counts(position_rad))

    def _state(self) -> GripperState:
        c, bus = self.config, self._bus
        start, end = self._block
        if end - start <= 32:
            block = bus.read(c.dxl_id, start, end - start)

            def field(addr: int, size: int) -> bytes:
                return block[addr - start:addr - start + size]
        else:
            def field(addr: int, size: int) -> bytes:
                return bus.read(c.dxl_id, addr, size)
        stamp = self._clock_ns()
        moving = bool(field(c.addr_moving, 1)[0] & 1)
        current = int.from_bytes(field(c.addr_present_current, 2), "little", signed=True)
        position = int.from_bytes(field(c.addr_present_position, 4), "little", signed=True)
        hw = bus.read_u8(c.dxl_id, c.addr_hardware_error) if bus.hardware_alert(c.dxl_id) else 0
        return GripperState(stamp, self._rad(position), current * c.current_a_per_lsb, moving, hw)

    def _recover(self) -> None:
        c, bus = self.config, self._bus
        hw = bus.read_u8(c.dxl_id, c.addr_hardware_error)
        self.last_hardware_error = hw
        log.warning("%s: recovering from hardware error 0x%02X (%s) by reboot", self.name, hw,
                    describe_hardware_error(hw))
        bus.reboot(c.dxl_id)
        deadline = time.monotonic() + c.reboot_timeout_s
        while True:
            # each failed ping waits one status timeout, which paces the loop
            try:
                bus.ping(c.dxl_id)
                break
            except (DeviceTimeout, DynamixelProtocolError) as e:
                if time.monotonic() >= deadline:
                    raise DeviceTimeout(self.name, f"no answer within {c.reboot_timeout_s:g} s "
                                                   f"after the reboot") from e
        self._configure()


def probe(port: str | None = None, *, baudrate: int = 57600, dxl_id: int = 1,
          timeout_s: float = 0.1) -> list[Finding]:
    """What ``reflexd devices`` reports about the Dynamixel gripper.

    Without ``port`` it lists the adapters matching :data:`SERIAL_PORT_PATTERNS`
    and checks each one's permissions and latency timer, but sends nothing
    (opening an unknown port can reset the board behind it). With ``port`` it
    checks that port and pings ``dxl_id`` at ``baudrate`` (no torque, no
    writes). Blocks up to about ``timeout_s``; raises nothing for a missing device.
    """
    dev = "dynamixel"
    out: list[Finding] = []
    if port is None:
        ports = sorted(p for pattern in SERIAL_PORT_PATTERNS for p in glob.glob(pattern))
        if not ports:
            return [Finding(dev, False, f"no serial adapter ({', '.join(SERIAL_PORT_PATTERNS)})",
                            "plug in the USB adapter (U2D2 or similar) and check dmesg")]
    else:
        ports = [port]
    for name in ports:
        if "://" not in name:
            if not os.path.exists(name):
                out.append(Finding(dev, False, f"{name} does not exist",
                                   "check the configured port and the cable; see dmesg"))
                continue
            if not os.access(name, os.R_OK | os.W_OK):
                out.append(Finding(dev, False, f"{name} is not readable and writable by this user",
                                   DIALOUT_HINT))
                continue
            out.append(Finding(dev, True, f"{name} present and accessible"))
            lat = latency_timer_ms(name)
            if lat is not None:
                ok = lat <= 2
                out.append(Finding(dev, ok, f"{name} USB latency timer {lat} ms",
                                   "" if ok else "lower it to 1 ms: echo 1 | sudo tee "
                                   f"/sys/bus/usb-serial/devices/{os.path.basename(os.path.realpath(name))}"
                                   "/latency_timer (or a udev rule)"))
        if port is None:
            continue
        bus = DynamixelBus(name, baudrate, timeout_s)
        try:
            with bus:
                model, firmware = bus.ping(dxl_id)
            out.append(Finding(dev, True, f"servo id {dxl_id} at {baudrate} baud on {name}: "
                                          f"model {model}, firmware {firmware}"))
        except DeviceError as e:
            out.append(Finding(dev, False,
                               f"no servo answering id {dxl_id} at {baudrate} baud on {name}: {e}",
                               "check the servo's power supply (the USB adapter does not power it), "
                               "its id and baud rate (Dynamixel Wizard scans for them)"))
    return out
