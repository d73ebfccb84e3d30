"""The shared CAN bus of MIT-mode motors: one ``can.Bus``, one reader thread, a slot per motor.

:class:`MitCanBus` owns one python-can bus and one reader thread (started in
``open()``, joined in ``close()``; the interpreter waits for it at exit). The thread stamps every
frame on arrival with the bus's clock and demultiplexes replies by the motor
id in byte 0 into a latest-value slot per registered motor
(:class:`MotorSlot`). It counts replies, unexpected frames (an arbitration id
that is no registered host id, a motor id that is not registered, remote,
error or extended frames) and decode errors (a reply that is not 6 or 8
bytes), logs problems at most once a second, and never dies on a bad frame.

Several :class:`~.actuator.MitCanActuator` objects share one bus by being
given the same :class:`MitCanBus`; the bus belongs to whoever created it.
"""

from __future__ import annotations

import errno
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can

from reflexd.drivers.actuator import ActuatorState
from reflexd.drivers.errors import (
    BackendUnavailable,
    DeviceNotFound,
    DeviceTimeout,
    NotOpen,
    PermissionDenied,
)
from reflexd.drivers.mitcan.protocol import REPLY_LENGTHS, MitProtocolError, MotorRanges, unpack_reply

__all__ = [
    "ClockNs", "BusCounters", "MotorCounters", "MotorSlot", "MitCanBus",
    "up_hint", "socketcan_link_problem", "socketcan_unavailable",
]

_log = logging.getLogger(__name__)

_RECV_POLL_S = 0.05      # how often the reader checks for stop
_ERROR_BACKOFF_S = 0.1   # pause after a receive error (interface down) before retrying
_LOG_INTERVAL_S = 1.0
_SYSFS_NET = Path("/sys/class/net")
_IFF_UP = 0x1

ClockNs = Callable[[], int]


def up_hint(channel: str, bitrate: int) -> str:
    """The command that brings a SocketCAN interface up at ``bitrate`` bit/s."""
    return f"sudo ip link set {channel} up type can bitrate {bitrate}"


def socketcan_link_problem(channel: str, bitrate: int) -> tuple[str, str] | None:
    """(what, hint) when the SocketCAN interface is missing or down, else None (sysfs only)."""
    if not _SYSFS_NET.is_dir():
        return "SocketCAN is unavailable here (no /sys/class/net: not Linux)", \
            "use a Linux host, or another python-can interface"
    dev = _SYSFS_NET / channel
    if not dev.exists():
        return f"no network interface {channel!r}", \
            f"plug in the CAN adapter and check `ip link show`, then {up_hint(channel, bitrate)}"
    try:
        operstate = (dev / "operstate").read_text().strip() or "unknown"
        flags = int((dev / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return None  # unreadable attributes: let opening the bus decide
    if operstate not in ("up", "unknown") or not flags & _IFF_UP:
        return f"CAN interface {channel} is down (operstate {operstate})", up_hint(channel, bitrate)
    return None


def socketcan_unavailable() -> str | None:
    """Why raw CAN sockets cannot be created here, or None when they can."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return "SocketCAN is unavailable: this Python has no AF_CAN (not Linux)"
    try:
        socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as e:
        return f"SocketCAN is unavailable in this kernel ({e.strerror or e})"
    return None


class _Throttle:
    """At most one message per interval; counts what it held back."""

    def __init__(self, interval_s: float) -> None:
        self._interval_s = interval_s
        self._next = 0.0
        self.suppressed = 0

    def ready(self) -> bool:
        now = time.monotonic()
        if now < self._next:
            self.suppressed += 1
            return False
        self._next = now + self._interval_s
        return True


@dataclass(frozen=True)
class BusCounters:
    """Frames the reader saw since the bus opened (all bus-wide)."""

    frames: int
    replies: int
    unexpected_frames: int
    decode_errors: int
    receive_errors: int


@dataclass(frozen=True)
class MotorCounters:
    """Replies decoded for one motor, and frames with its id in byte 0 that did not decode."""

    replies: int
    decode_errors: int


class MotorSlot:
    """The latest-value slot of one motor: written by the reader thread, read from any thread.

    ``replies`` counts decoded replies since registration; :meth:`wait_replies` blocks on it.
    """

    def __init__(self, motor_id: int, host_id: int, ranges: MotorRanges) -> None:
        self.motor_id = motor_id
        self.host_id = host_id
        self.ranges = ranges
        self._cond = threading.Condition()
        self._state: ActuatorState | None = None
        self._replies = 0
        self._decode_errors = 0

    def publish(self, state: ActuatorState) -> None:
        with self._cond:
            self._state = state
            self._replies += 1
            self._cond.notify_all()

    def count_decode_error(self) -> None:
        with self._cond:
            self._decode_errors += 1

    @property
    def latest(self) -> ActuatorState | None:
        with self._cond:
            return self._state

    @property
    def replies(self) -> int:
        with self._cond:
            return self._replies

    def counters(self) -> MotorCounters:
        with self._cond:
            return MotorCounters(self._replies, self._decode_errors)

    def wait_replies(self, count: int, timeout_s: float) -> bool:
        """Block until ``count`` replies in all have arrived, at most ``timeout_s``; True if they did."""
        with self._cond:
            return self._cond.wait_for(lambda: self._replies >= count, timeout_s)


class MitCanBus:
    """One CAN bus with its reader thread and a reply slot per registered motor (module docstring).

    ``clock_ns`` stamps arrivals (default ``time.monotonic_ns``). ``open()``
    blocks until the bus is up (raises DeviceNotFound, PermissionDenied or
    BackendUnavailable); ``close()`` stops and joins the reader and shuts the
    bus down, safe twice. ``send`` and the counters may be used from any thread.
    """

    def __init__(self, interface: str = "socketcan", channel: str = "can0", bitrate: int = 1_000_000,
                 *, clock_ns: ClockNs | None = None) -> None:
        if not isinstance(interface, str) or not interface or not isinstance(channel, str) or not channel:
            raise ValueError(f"MitCanBus needs a non-empty interface and channel, got {interface!r}, "
                             f"{channel!r}")
        self.interface = interface
        self.channel = channel
        self.bitrate = int(bitrate)
        self._clock_ns: ClockNs = clock_ns or time.monotonic_ns
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._slots: dict[int, MotorSlot] = {}
        self._frames = self._replies = self._unexpected = self._decode_errors = self._rx_errors = 0
        self._throttle = _Throttle(_LOG_INTERVAL_S)

    @property
    def name(self) -> str:
        return f"mitcan({self.interface}:{self.channel})"

    @property
    def is_open(self) -> bool:
        return self._bus is not None

    def open(self) -> None:
        """Open the bus and start the reader; idempotent (class docstring for errors)."""
        if self._bus is not None:
            return
        if self.interface == "socketcan":
            problem = socketcan_link_problem(self.channel, self.bitrate)
            if problem is not None:
                raise DeviceNotFound(self.name, f"{problem[0]} ({problem[1]})")
        try:
            bus = can.Bus(interface=self.interface, channel=self.channel, bitrate=self.bitrate)
        except can.CanInterfaceNotImplementedError as e:
            raise BackendUnavailable(f"python-can interface {self.interface!r} is unavailable: {e}") from e
        except (OSError, can.CanError) as e:
            code = e.errno if isinstance(e, OSError) else e.error_code
            if code in (errno.EPERM, errno.EACCES):
                raise PermissionDenied(self.name, f"cannot open {self.channel}: {e}",
                                       hint="run with CAP_NET_RAW or check the adapter's permissions") from e
            if code == errno.EAFNOSUPPORT:
                raise DeviceNotFound(self.name, f"SocketCAN is unavailable in this kernel ({e}); "
                                                "load it with: sudo modprobe can_raw") from e
            raise DeviceNotFound(self.name, f"cannot open {self.interface} channel {self.channel}: {e} "
                                            f"(is it up? {up_hint(self.channel, self.bitrate)})") from e
        self._stop.clear()
        self._bus = bus
        self._thread = threading.Thread(target=self._run, args=(bus,), name=f"{self.name}-rx")
        self._thread.start()
        _log.debug("%s: open", self.name)

    def close(self) -> None:
        """Stop and join the reader, shut the bus down; safe twice. Blocks up to ~0.1 s."""
        bus, thread = self._bus, self._thread
        if bus is None:
            return
        self._stop.set()
        if thread is not None:
            thread.join()
        self._bus = self._thread = None
        bus.shutdown()
        _log.debug("%s: closed", self.name)

    def __enter__(self) -> MitCanBus:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def register(self, motor_id: int, host_id: int, ranges: MotorRanges) -> MotorSlot:
        """A reply slot for ``motor_id`` (replies addressed to ``host_id``). ValueError if taken."""
        with self._lock:
            if motor_id in self._slots:
                raise ValueError(f"{self.name}: motor id {motor_id} is already registered")
            slot = MotorSlot(motor_id, host_id, ranges)
            self._slots[motor_id] = slot
            return slot

    def unregister(self, motor_id: int) -> None:
        """Drop the slot of ``motor_id`` (no-op when absent)."""
        with self._lock:
            self._slots.pop(motor_id, None)

    def send(self, arbitration_id: int, data: bytes, timeout_s: float) -> None:
        """Send one standard frame; blocks at most ``timeout_s`` for room in the transmit queue.

        Raises NotOpen when the bus is closed, DeviceNotFound when the
        interface went down, DeviceTimeout when the frame could not be queued.
        """
        bus = self._bus
        if bus is None:
            raise NotOpen(self.name, "send() on a closed bus")
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        try:
            with self._send_lock:
                bus.send(msg, timeout=timeout_s)
        except can.CanError as e:
            if getattr(e, "error_code", None) in (errno.ENETDOWN, errno.ENODEV, errno.ENXIO):
                raise DeviceNotFound(self.name, f"send failed, interface down: {e} "
                                                f"({up_hint(self.channel, self.bitrate)})") from e
            raise DeviceTimeout(self.name, f"could not send frame {arbitration_id:#x}: {e}") from e

    def counters(self) -> BusCounters:
        with self._lock:
            return BusCounters(self._frames, self._replies, self._unexpected, self._decode_errors,
                               self._rx_errors)

    # -- reader thread ---------------------------------------------------------
    def _warn(self, message: str, *args: object, exc_info: bool = False) -> None:
        if self._throttle.ready():
            held, self._throttle.suppressed = self._throttle.suppressed, 0
            _log.warning("%s: " + message + " (%d similar messages held back)", self.name, *args, held,
                         exc_info=exc_info)

    def _run(self, bus: can.BusABC) -> None:
        while not self._stop.is_set():
            try:
                msg = bus.recv(timeout=_RECV_POLL_S)
            except (can.CanError, OSError) as e:
                with self._lock:
                    self._rx_errors += 1
                self._warn("receive failed: %s", e)
                self._stop.wait(_ERROR_BACKOFF_S)
                continue
            if msg is None:
                continue
            stamp_ns = self._clock_ns()
            try:
                self._handle(msg, stamp_ns)
            except Exception:  # a bug must not end the reader: count, log, keep reading
                with self._lock:
                    self._decode_errors += 1
                self._warn("frame %r could not be handled", msg, exc_info=True)

    def _handle(self, msg: can.Message, stamp_ns: int) -> None:
        data = bytes(msg.data)
        with self._lock:
            self._frames += 1
            hosts = {s.host_id for s in self._slots.values()}
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id \
                    or msg.arbitration_id not in hosts:
                self._unexpected += 1
                return
            slot = self._slots.get(data[0]) if data else None
            if slot is not None and slot.host_id != msg.arbitration_id:
                slot = None
            if len(data) not in REPLY_LENGTHS:
                self._decode_errors += 1
                if slot is not None:
                    slot.count_decode_error()
                bad = f"reply of {len(data)} bytes ({data.hex()}), expected 6 or 8"
            elif slot is None:
                self._unexpected += 1
                return
            else:
                bad = ""
        if bad:
            self._warn("%s", bad)
            return
        try:
            reply = unpack_reply(data, slot.ranges)
        except MitProtocolError as e:
            with self._lock:
                self._decode_errors += 1
            slot.count_decode_error()
            self._warn("%s", e)
            return
        slot.publish(ActuatorState(stamp_ns, reply.p_rad, reply.v_rad_s, reply.t_nm,
                                   reply.temperature_c, reply.error_code))
        with self._lock:
            self._replies += 1

