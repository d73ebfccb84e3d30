"""Simulated Dynamixel X-series servos on a pseudo-terminal, for the tests.

:class:`ServoLine` opens an ``os.openpty()`` pair, sets it raw and plays one
or more :class:`SimServo` on the master side in a thread; the code under test
opens :attr:`ServoLine.port` (the slave's path) with pyserial as it would a
``/dev/ttyUSB0``. The servos answer ping, read, write, sync read, sync write
and reboot with stuffed, CRC'd status packets (encoded by the library codec;
the codec itself is checked against hand-computed bytes in
test_dynamixel_protocol.py).

Modelled: a control table (EEPROM below address 64 writable only with torque
off, read-only areas, goal current bounded by the current limit), the jaw
moving toward the goal at a bounded speed with a current that saturates at the
goal current, an optional object that stops the jaw (it then presses with the
full current), a hardware error that drops torque until a reboot and sets the
alert bit in every status, and a reboot that is silent for ``boot_s``.

Faults to inject: :meth:`ServoLine.corrupt_next`, :meth:`ServoLine.silence_next`,
:meth:`ServoLine.garbage_before_next`, :meth:`ServoLine.hardware_error`.
"""

from __future__ import annotations

import logging
import os
import select
import threading
import time
import tty

from reflexd.drivers.dynamixel import protocol as p

log = logging.getLogger(__name__)

TABLE_BYTES = 256
ADDR = {"model": 0, "firmware": 6, "id": 7, "mode": 11, "current_limit": 38, "torque": 64,
        "hw_error": 70, "goal_current": 102, "goal_position": 116, "moving": 122,
        "present_current": 126, "present_velocity": 128, "present_position": 132}
_READ_ONLY = [(0, 7), (70, 71), (122, 147)]
_EEPROM_END = 64
_ALERT, _INSTRUCTION, _LIMIT, _ACCESS = 0x80, 2, 6, 7
#: present velocity unit: 0.229 rev/min in counts/s
_VELOCITY_LSB = 0.229 * 4096 / 60


class SimServo:
    """One servo's control table and jaw dynamics (all in device counts).

    Args:
        dxl_id: its id.
        position_counts: initial jaw position.
        object_counts: an object the jaw cannot pass going up, or None.
        speed_counts_s: top jaw speed.
        boot_s: how long a reboot keeps the servo silent.
        reject_torque_on_alert: answer "result fail" to torque on while a
            hardware error persists (otherwise the write is accepted and ignored).
    """

    def __init__(self, dxl_id: int, *, model_number: int = 1020, firmware: int = 48,
                 position_counts: int = 2048, object_counts: int | None = None,
                 speed_counts_s: float = 8000.0, boot_s: float = 0.05,
                 reject_torque_on_alert: bool = False) -> None:
        self.id = dxl_id
        self.table = bytearray(TABLE_BYTES)
        self._put("model", model_number, 2)
        self._put("firmware", firmware, 1)
        self._put("id", dxl_id, 1)
        self._put("mode", 3, 1)
        self._put("current_limit", 1193, 2)
        self.position = float(position_counts)
        self.velocity = 0.0
        self.object_counts = object_counts
        self.speed_counts_s = speed_counts_s
        self.boot_s = boot_s
        self.reject_torque_on_alert = reject_torque_on_alert
        self.booting_s = 0.0
        self.reboots = 0
        self._reset_ram()

    def _put(self, name: str, value: int, size: int, signed: bool = False) -> None:
        a = ADDR[name]
        self.table[a:a + size] = int(value).to_bytes(size, "little", signed=signed)

    def get(self, name: str, size: int, signed: bool = False) -> int:
        a = ADDR[name]
        return int.from_bytes(self.table[a:a + size], "little", signed=signed)

    def _reset_ram(self) -> None:
        self.table[_EEPROM_END:] = bytes(TABLE_BYTES - _EEPROM_END)
        self._put("goal_position", round(self.position), 4, True)
        self.velocity = 0.0
        self._publish(0.0)

    def _publish(self, current: float) -> None:
        self._put("present_position", round(self.position), 4, True)
        self._put("present_current", round(current), 2, True)
        self._put("present_velocity", round(self.velocity / _VELOCITY_LSB), 4, True)
        self._put("moving", 1 if abs(self.velocity) > 1.0 else 0, 1)

    @property
    def error_bits(self) -> int:
        return _ALERT if self.table[ADDR["hw_error"]] else 0

    def step(self, dt_s: float) -> None:
        """Advance the jaw by ``dt_s`` seconds."""
        if self.booting_s > 0:
            self.booting_s -= dt_s
            if self.booting_s <= 0:
                self.booting_s = 0.0
                self._reset_ram()
            return
        if not self.get("torque", 1) or dt_s <= 0:
            self.velocity = 0.0
            self._publish(0.0)
            return
        limit = min(abs(self.get("goal_current", 2, True)), self.get("current_limit", 2))
        err = self.get("goal_position", 4, True) - self.position
        blocked = (self.object_counts is not None and err > 0
                   and self.position >= self.object_counts)
        if blocked:
            self.velocity = 0.0
            current = float(limit)
        else:
            move = max(-self.speed_counts_s * dt_s, min(self.speed_counts_s * dt_s, err))
            new = self.position + move
            if self.object_counts is not None and self.position <= self.object_counts < new:
                new = float(self.object_counts)
            self.velocity = (new - self.position) / dt_s
            self.position = new
            current = max(-limit, min(limit, 0.5 * err))
        self._publish(current)

    def hardware_error(self, bits: int) -> None:
        """A hardware error: torque drops, the alert bit shows until a reboot."""
        self.table[ADDR["hw_error"]] = bits
        self.table[ADDR["torque"]] = 0

    def reply(self, error: int, params: bytes = b"") -> bytes:
        return p.status(self.id, error | self.error_bits, params)

    def read(self, addr: int, length: int) -> bytes:
        if addr + length > TABLE_BYTES:
            return self.reply(_ACCESS)
        return self.reply(0, bytes(self.table[addr:addr + length]))

    def write(self, addr: int, data: bytes) -> int:
        """Apply a write; returns the error code (0 = done)."""
        end = addr + len(data)
        if end > TABLE_BYTES or any(addr < hi and lo < end for lo, hi in _READ_ONLY):
            return _ACCESS
        if addr < _EEPROM_END and self.get("torque", 1):
            return _ACCESS
        new = bytearray(self.table)
        new[addr:end] = data
        gc, cl = ADDR["goal_current"], ADDR["current_limit"]
        goal_current = abs(int.from_bytes(new[gc:gc + 2], "little", signed=True))
        if addr < gc + 2 and gc < end and goal_current > int.from_bytes(new[cl:cl + 2], "little"):
            return _LIMIT
        if self.table[ADDR["hw_error"]] and new[ADDR["torque"]]:
            if self.reject_torque_on_alert:
                return 1
            new[ADDR["torque"]] = 0
        self.table[:] = new
        return 0


class ServoLine:
    """Servos sharing one pseudo-terminal line, played in a thread.

    Use as a context manager (or call :meth:`stop`): the thread ends and the
    pty closes. :attr:`requests` counts the instructions received.
    """

    def __init__(self, *servos: SimServo) -> None:
        self.servos = {s.id: s for s in servos}
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reader = p.PacketReader()
        self._corrupt = 0
        self._silent = 0
        self._garbage = b""
        self.requests: list[p.Packet] = []
        self._thread = threading.Thread(target=self._run, name="dxl-servo-sim")
        self._thread.start()

    def __enter__(self) -> ServoLine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        if self._thread.is_alive():
            self._stop.set()
            self._thread.join(timeout=5.0)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = -1

    # -- fault injection -----------------------------------------------------------
    def corrupt_next(self, n: int = 1) -> None:
        """Flip the CRC of the next ``n`` replies."""
        with self._lock:
            self._corrupt += n

    def silence_next(self, n: int = 1) -> None:
        """Drop the next ``n`` replies (the request is still carried out)."""
        with self._lock:
            self._silent += n

    def garbage_before_next(self, data: bytes) -> None:
        """Send ``data`` just before the next reply."""
        with self._lock:
            self._garbage += data

    def hardware_error(self, dxl_id: int, bits: int = 0x20) -> None:
        """Give servo ``dxl_id`` a hardware error (0x20 = overload)."""
        with self._lock:
            self.servos[dxl_id].hardware_error(bits)

    def with_servo(self, dxl_id: int, fn):
        """Call ``fn(servo)`` under the line's lock (for inspection in tests)."""
        with self._lock:
            return fn(self.servos[dxl_id])

    # -- the line ------------------------------------------------------------------
    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.002)
            now = time.monotonic()
            with self._lock:
                for s in self.servos.values():
                    s.step(now - last)
            last = now
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return
            self._reader.feed(data)
            while True:
                try:
                    packet = self._reader.next_packet()
                except p.DynamixelProtocolError as e:
                    log.debug("sim servo line: dropping bad bytes: %s", e)
                    continue
                if packet is None:
                    break
                with self._lock:
                    self.requests.append(packet)
                    replies = self._handle(packet)
                for r in replies:
                    self._send(r)

    def _send(self, reply: bytes) -> None:
        with self._lock:
            if self._silent:
                self._silent -= 1
                return
            if self._corrupt:
                self._corrupt -= 1
                reply = reply[:-1] + bytes([reply[-1] ^ 0xFF])
            reply, self._garbage = self._garbage + reply, b""
        while reply:
            reply = reply[os.write(self._master, reply):]

    def _handle(self, pk: p.Packet) -> list[bytes]:
        awake = {i: s for i, s in self.servos.items() if s.booting_s <= 0}
        prm = pk.params
        if pk.instruction == p.SYNC_READ and len(prm) >= 5:
            addr, length = int.from_bytes(prm[0:2], "little"), int.from_bytes(prm[2:4], "little")
            return [awake[i].read(addr, length) for i in prm[4:] if i in awake]
        if pk.instruction == p.SYNC_WRITE and len(prm) >= 4:
            addr, length = int.from_bytes(prm[0:2], "little"), int.from_bytes(prm[2:4], "little")
            for k in range(4, len(prm) - length, length + 1):
                if prm[k] in awake:
                    awake[prm[k]].write(addr, prm[k + 1:k + 1 + length])
            return []
        targets = list(awake.values()) if pk.id == p.BROADCAST_ID else (
            [awake[pk.id]] if pk.id in awake else [])
        out = []
        for s in targets:
            r = self._one(s, pk)
            if r is not None and pk.id != p.BROADCAST_ID or pk.instruction == p.PING:
                out.append(r)
        return out

    def _one(self, s: SimServo, pk: p.Packet) -> bytes | None:
        prm = pk.params
        if pk.instruction == p.PING:
            return s.reply(0, s.table[0:2] + s.table[6:7])
        if pk.instruction == p.READ and len(prm) == 4:
            return s.read(int.from_bytes(prm[0:2], "little"), int.from_bytes(prm[2:4], "little"))
        if pk.instruction == p.WRITE and len(prm) >= 3:
            return s.reply(s.write(int.from_bytes(prm[0:2], "little"), prm[2:]))
        if pk.instruction == p.REBOOT:
            r = s.reply(0)
            s.table[ADDR["torque"]] = 0
            s.booting_s = s.boot_s
            s.reboots += 1
            return r
        return s.reply(_INSTRUCTION)
