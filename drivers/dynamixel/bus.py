"""A Protocol 2.0 bus on one serial line: request, wait for the status, decode.

The port is opened with pyserial's ``serial_for_url``, so a device path
(``/dev/ttyUSB0``), a pseudo-terminal or a URL (``loop://``) all work.

Every request is one transaction under a lock: flush the input, write the
instruction packet, read status packets until the expected ones have arrived
or the timeout passes (:class:`~reflexd.drivers.errors.DeviceTimeout` naming
the id and the instruction), check the id, and raise :class:`DynamixelError`
when the servo reports an error in the low bits of its error byte. The
hardware-alert bit (bit 7) is *not* an error of the request: a servo sets it on
every reply while a hardware error persists (until a reboot), so it is kept
per id (:meth:`DynamixelBus.hardware_alert`) and logged when it changes.

USB latency: FTDI-based adapters (the U2D2 among them) hold received bytes for
up to their latency timer, 16 ms by default, before passing them on, so each
transaction takes at least that long. Lower it to 1 ms with
``echo 1 | sudo tee /sys/bus/usb-serial/devices/ttyUSB0/latency_timer`` or
``setserial /dev/ttyUSB0 low_latency``; a udev rule makes it stick::

    ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", ATTR{latency_timer}="1"

:func:`latency_timer_ms` reads the current value (probes report it).
"""

from __future__ import annotations

import errno
import logging
import os
import threading
import time
from collections.abc import Mapping, Sequence

import serial

from reflexd.drivers.device import Device
from reflexd.drivers.dynamixel import protocol as p
from reflexd.drivers.errors import DeviceError, DeviceNotFound, DeviceTimeout, NotOpen, PermissionDenied

__all__ = ["DynamixelBus", "DynamixelError", "latency_timer_ms", "USB_SERIAL_SYSFS", "DIALOUT_HINT"]

log = logging.getLogger(__name__)

#: where Linux exposes the usb-serial adapters and their latency timers
USB_SERIAL_SYSFS = "/sys/bus/usb-serial/devices"
DIALOUT_HINT = ("add the user to the dialout group (sudo usermod -aG dialout $USER, then log in "
                "again) or install a udev rule giving the port to that group")
#: granularity of the wait for status bytes, s (the port's read timeout)
_POLL_S = 0.005


class DynamixelError(DeviceError):
    """A servo answered with an error in the low bits of its error byte.

    Attributes:
        dxl_id: the servo.
        instruction: the instruction that failed (``protocol.READ`` ...).
        error: the raw error byte.
        error_code: its low seven bits; error_name: their name.
        hardware_alert: bit 7 (a hardware error persists).
    """

    def __init__(self, device: str, dxl_id: int, instruction: int, error: int) -> None:
        self.dxl_id = dxl_id
        self.instruction = instruction
        self.error = error
        self.hardware_alert, self.error_code, self.error_name = p.decode_error(error)
        alert = " (hardware alert)" if self.hardware_alert else ""
        super().__init__(device, f"id {dxl_id} {_inst_name(instruction)}: {self.error_name}"
                                 f" (error byte 0x{error:02X}){alert}")


def _inst_name(inst: int) -> str:
    return p.INSTRUCTION_NAMES.get(inst, f"instruction 0x{inst:02X}")


def latency_timer_ms(port: str) -> int | None:
    """The USB adapter's latency timer for ``port``, ms, or None when the port
    is not a usb-serial device (no such file). Does not open the port."""
    name = os.path.basename(os.path.realpath(port))
    try:
        with open(os.path.join(USB_SERIAL_SYSFS, name, "latency_timer")) as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return None


class DynamixelBus(Device):
    """Servos on one serial line (module docstring).

    Args:
        port: device path or pyserial URL.
        baudrate: bits per second (57600 is the servos' factory setting).
        timeout_s: how long to wait for a status after the request is sent, s.
        status_return_level: the servos' setting (address 68): 2 answers every
            instruction, 1 only ping and read, 0 only ping. Writes and reboots
            wait for a status only at level 2.

    Construction does no I/O. Every request method blocks for at most about
    ``timeout_s`` (plus the time to send the packet) and is thread-safe.
    """

    kind = "dynamixel"
    backend = "bus"

    def __init__(self, port: str, baudrate: int = 57600, timeout_s: float = 0.1,
                 status_return_level: int = 2) -> None:
        super().__init__()
        if not isinstance(port, str) or not port:
            raise ValueError(f"port must be a non-empty string, got {port!r}")
        if not isinstance(baudrate, int) or baudrate <= 0:
            raise ValueError(f"baudrate must be a positive int, got {baudrate!r}")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        if status_return_level not in (0, 1, 2):
            raise ValueError(f"status_return_level must be 0, 1 or 2, got {status_return_level!r}")
        self.port = port
        self.baudrate = baudrate
        self.timeout_s = float(timeout_s)
        self.status_return_level = status_return_level
        self._serial: serial.SerialBase | None = None
        self._reader = p.StatusReader()
        self._lock = threading.Lock()
        self._last: dict[int, p.StatusPacket] = {}

    @property
    def name(self) -> str:
        return f"dynamixel@{self.port}"

    # -- lifecycle -------------------------------------------------------------
    def _open(self) -> None:
        try:
            self._serial = serial.serial_for_url(self.port, self.baudrate, timeout=_POLL_S,
                                                 write_timeout=max(1.0, self.timeout_s))
        except serial.SerialException as e:
            code = e.errno
            if code is None and isinstance(e.__context__, OSError):
                code = e.__context__.errno
            if code in (errno.EACCES, errno.EPERM):
                raise PermissionDenied(self.name, f"cannot open {self.port}: {e}", DIALOUT_HINT) from e
            if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO, None):
                raise DeviceNotFound(self.name, f"no serial port {self.port} (is the adapter plugged in? "
                                                f"see dmesg): {e}") from e
            if code == errno.EBUSY:
                raise DeviceError(self.name, f"{self.port} is in use by another process: {e}") from e
            raise DeviceError(self.name, f"cannot open {self.port}: {e}") from e
        lat = latency_timer_ms(self.port)
        if lat is not None and lat > 2:
            log.info("%s: USB latency timer is %d ms; every transaction waits that long "
                     "(lower it to 1 ms, see reflexd.drivers.dynamixel.bus)", self.name, lat)

    def _close(self) -> None:
        ser, self._serial = self._serial, None
        if ser is not None:
            with self._lock:
                ser.close()

    # -- transactions ------------------------------------------------------------
    def _transact(self, packet: bytes, inst: int, ids: Sequence[int]) -> dict[int, p.StatusPacket]:
        """Send ``packet`` and collect one status from each of ``ids`` (none when
        empty). Raises DeviceTimeout, DynamixelProtocolError, DynamixelError."""
        self._check_open(f"{_inst_name(inst)}()")
        with self._lock:
            ser = self._serial
            if ser is None:
                raise NotOpen(self.name, f"{_inst_name(inst)}() after close()")
            try:
                ser.reset_input_buffer()
                self._reader.clear()
                ser.write(packet)
            except serial.SerialException as e:
                raise DeviceError(self.name, f"writing {_inst_name(inst)}: {e}") from e
            if not ids:
                return {}
            deadline = time.monotonic() + self.timeout_s + len(packet) * 10.0 / self.baudrate
            got: dict[int, p.StatusPacket] = {}
            while True:
                for st in self._statuses(inst):
                    if st.id not in ids or st.id in got:
                        raise p.DynamixelProtocolError(
                            self.name, "id", f"{_inst_name(inst)}: status from id {st.id}, "
                                             f"expected {', '.join(map(str, ids))}")
                    got[st.id] = st
                    self._note(st)
                if len(got) == len(ids):
                    break
                if time.monotonic() >= deadline:
                    missing = [i for i in ids if i not in got]
                    pending = self._reader.pending
                    partial = f" ({pending} bytes of a partial packet)" if pending else ""
                    raise DeviceTimeout(self.name, f"no status from id {', '.join(map(str, missing))} to "
                                                   f"{_inst_name(inst)} within {self.timeout_s:g} s{partial}")
                try:
                    chunk = ser.read(max(1, ser.in_waiting))
                except serial.SerialException as e:
                    raise DeviceError(self.name, f"reading the status to {_inst_name(inst)}: {e}") from e
                self._reader.feed(chunk)
        failed = [got[i] for i in ids if got[i].error_code]
        if failed:
            raise DynamixelError(self.name, failed[0].id, inst, failed[0].error)
        return got

    def _statuses(self, inst: int) -> list[p.StatusPacket]:
        """Whole status packets buffered now; an echoed instruction is skipped."""
        out = []
        while True:
            try:
                st = self._reader.next_packet()
            except p.DynamixelProtocolError as e:
                if e.reason == "not status":
                    log.debug("%s: skipping a non-status packet: %s", self.name, e.detail)
                    continue
                raise p.DynamixelProtocolError(self.name, e.reason,
                                               f"{_inst_name(inst)} reply: {e.detail}") from e
            if st is None:
                return out
            out.append(st)

    def _note(self, st: p.StatusPacket) -> None:
        before = self._last.get(st.id)
        if before is None or before.hardware_alert != st.hardware_alert:
            if st.hardware_alert:
                log.warning("%s: id %d reports a hardware error (read address 70; a reboot clears it)",
                            self.name, st.id)
            elif before is not None:
                log.info("%s: id %d hardware alert cleared", self.name, st.id)
        self._last[st.id] = st

    def _expects_reply(self, dxl_id: int, level: int) -> list[int]:
        return [] if dxl_id == p.BROADCAST_ID or self.status_return_level < level else [dxl_id]

    # -- instructions ------------------------------------------------------------
    def hardware_alert(self, dxl_id: int) -> bool | None:
        """The alert bit of the last status from ``dxl_id``; None before any. No I/O."""
        st = self._last.get(dxl_id)
        return None if st is None else st.hardware_alert

    def last_status(self, dxl_id: int) -> p.StatusPacket | None:
        """The last status received from ``dxl_id``, or None. No I/O."""
        return self._last.get(dxl_id)

    def ping(self, dxl_id: int) -> tuple[int, int]:
        """Ping one servo (0..252). Returns (model number, firmware version)."""
        p.check_id(dxl_id, broadcast=False)
        st = self._transact(p.ping(dxl_id), p.PING, [dxl_id])[dxl_id]
        if len(st.params) != 3:
            raise p.DynamixelProtocolError(self.name, "length", f"ping reply of id {dxl_id}: expected 3 "
                                                                f"parameter bytes, got {len(st.params)}")
        return int.from_bytes(st.params[:2], "little"), st.params[2]

    def read(self, dxl_id: int, addr: int, length: int) -> bytes:
        """Read ``length`` bytes at control table address ``addr`` of one servo."""
        st = self._transact(p.read(dxl_id, addr, length), p.READ, [dxl_id])[dxl_id]
        self._check_length(st, length, p.READ)
        return st.params

    def write(self, dxl_id: int, addr: int, data: bytes) -> None:
        """Write ``data`` at ``addr`` of one servo (or broadcast: no status awaited)."""
        self._transact(p.write(dxl_id, addr, data), p.WRITE, self._expects_reply(dxl_id, 2))

    def sync_read(self, addr: int, length: int, ids: Sequence[int]) -> dict[int, bytes]:
        """Read ``length`` bytes at ``addr`` from each of ``ids`` in one request: {id: bytes}."""
        ids = list(ids)
        got = self._transact(p.sync_read(addr, length, ids), p.SYNC_READ, ids)
        for st in got.values():
            self._check_length(st, length, p.SYNC_READ)
        return {i: got[i].params for i in ids}

    def sync_write(self, addr: int, length: int, data_by_id: Mapping[int, bytes]) -> None:
        """Write ``length`` bytes at ``addr`` to several servos in one request (no status)."""
        self._transact(p.sync_write(addr, length, data_by_id), p.SYNC_WRITE, [])

    def reboot(self, dxl_id: int) -> None:
        """Reboot one servo (it answers first, then restarts and is silent for a while)."""
        self._transact(p.reboot(dxl_id), p.REBOOT, self._expects_reply(dxl_id, 2))

    def _check_length(self, st: p.StatusPacket, length: int, inst: int) -> None:
        if len(st.params) != length:
            raise p.DynamixelProtocolError(self.name, "length",
                                           f"{_inst_name(inst)} reply of id {st.id}: "
                                           f"expected {length} bytes, got {len(st.params)}")

    # -- typed accessors (little-endian) ---------------------------------------------
    def _read_int(self, dxl_id: int, addr: int, size: int, signed: bool) -> int:
        return int.from_bytes(self.read(dxl_id, addr, size), "little", signed=signed)

    def _write_int(self, dxl_id: int, addr: int, value: int, size: int, signed: bool) -> None:
        try:
            data = int(value).to_bytes(size, "little", signed=signed)
        except OverflowError as e:
            kind = ("i" if signed else "u") + str(8 * size)
            raise ValueError(f"{value} does not fit {kind}") from e
        self.write(dxl_id, addr, data)

    def read_u8(self, dxl_id: int, addr: int) -> int:
        """One unsigned byte at ``addr``."""
        return self._read_int(dxl_id, addr, 1, False)

    def read_u16(self, dxl_id: int, addr: int) -> int:
        """Unsigned 16-bit value at ``addr``."""
        return self._read_int(dxl_id, addr, 2, False)

    def read_u32(self, dxl_id: int, addr: int) -> int:
        """Unsigned 32-bit value at ``addr``."""
        return self._read_int(dxl_id, addr, 4, False)

    def read_i16(self, dxl_id: int, addr: int) -> int:
        """Signed 16-bit value at ``addr``."""
        return self._read_int(dxl_id, addr, 2, True)

    def read_i32(self, dxl_id: int, addr: int) -> int:
        """Signed 32-bit value at ``addr``."""
        return self._read_int(dxl_id, addr, 4, True)

    def write_u8(self, dxl_id: int, addr: int, value: int) -> None:
        """Write one unsigned byte; ValueError when it does not fit."""
        self._write_int(dxl_id, addr, value, 1, False)

    def write_u16(self, dxl_id: int, addr: int, value: int) -> None:
        """Write an unsigned 16-bit value; ValueError when it does not fit."""
        self._write_int(dxl_id, addr, value, 2, False)

    def write_u32(self, dxl_id: int, addr: int, value: int) -> None:
        """Write an unsigned 32-bit value; ValueError when it does not fit."""
        self._write_int(dxl_id, addr, value, 4, False)

    def write_i16(self, dxl_id: int, addr: int, value: int) -> None:
        """Write a signed 16-bit value; ValueError when it does not fit."""
        self._write_int(dxl_id, addr, value, 2, True)

    def write_i32(self, dxl_id: int, addr: int, value: int) -> None:
        """Write a signed 32-bit value; ValueError when it does not fit."""
        self._write_int(dxl_id, addr, value, 4, True)
