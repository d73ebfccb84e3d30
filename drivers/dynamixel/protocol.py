"""Dynamixel Protocol 2.0 codec: packets to bytes and back, no I/O.

Packet layout (little-endian fields)::

    FF FF FD 00 | id | len_l len_h | inst | params ... | crc_l crc_h

``len`` counts everything after itself: instruction, parameters (after byte
stuffing) and the two CRC bytes. A status packet is a packet with instruction
0x55 whose first parameter is the error byte. Byte stuffing: inside the
instruction..parameters region every ``FF FF FD`` is followed by an extra
``FD``, so a header (``FF FF FD`` not followed by ``FD``) never appears inside
a packet. The CRC-16 (polynomial 0x8005, init 0, no reflection, no final xor)
covers the whole stuffed packet from the first ``FF`` and is sent low byte
first.

Everything here is pure: builders return ``bytes``; :func:`parse_status` and
:class:`StatusReader` decode. Bytes that do not decode raise
:class:`DynamixelProtocolError`; arguments out of range raise ``ValueError``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from typing import NamedTuple

from reflexd.drivers.errors import ProtocolError

__all__ = [
    "HEADER", "BROADCAST_ID", "MAX_ID", "MAX_PACKET_BYTES",
    "PING", "READ", "WRITE", "REBOOT", "SYNC_READ", "SYNC_WRITE", "STATUS", "INSTRUCTION_NAMES",
    "ERROR_ALERT_BIT", "ERROR_NAMES",
    "DynamixelProtocolError", "Packet", "StatusPacket",
    "crc16", "stuff", "unstuff", "check_id", "instruction", "status",
    "ping", "read", "write", "sync_read", "sync_write", "reboot",
    "parse_packet", "parse_status", "decode_error", "PacketReader", "StatusReader",
]

HEADER = b"\xff\xff\xfd\x00"
_MARK = b"\xff\xff\xfd"
_STUFF = 0xFD
_PREFIX = 7  # header 4 + id 1 + length 2

BROADCAST_ID = 0xFE
#: highest id a single servo can have
MAX_ID = 252
#: largest whole packet (stuffed, header to CRC) built or accepted, bytes; the
#: servos' receive buffers are of this order, and it bounds how long the framer
#: waits on a corrupted length field.
MAX_PACKET_BYTES = 1024

PING = 0x01
READ = 0x02
WRITE = 0x03
REBOOT = 0x08
SYNC_READ = 0x82
SYNC_WRITE = 0x83
STATUS = 0x55
INSTRUCTION_NAMES: dict[int, str] = {
    PING: "ping", READ: "read", WRITE: "write", REBOOT: "reboot",
    SYNC_READ: "sync read", SYNC_WRITE: "sync write", STATUS: "status",
}

#: bit 7 of the error byte: the servo has a hardware error (details at address 70)
ERROR_ALERT_BIT = 0x80
#: the low seven bits of the error byte
ERROR_NAMES: dict[int, str] = {
    0: "none", 1: "result fail", 2: "instruction error", 3: "CRC error", 4: "data range error",
    5: "data length error", 6: "data limit error", 7: "access error",
}


class DynamixelProtocolError(ProtocolError):
    """Bytes that are not a valid Protocol 2.0 packet.

    Attributes:
        device: the line or codec that saw them.
        reason: short tag of what is wrong: "header", "truncated", "length",
            "crc", "stuffing", "id" or "not status".
        detail: the message without the device prefix (expected vs got).
    """

    def __init__(self, device: str, reason: str, detail: str) -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(device, f"{reason}: {detail}")


def _error(reason: str, detail: str) -> DynamixelProtocolError:
    return DynamixelProtocolError("dynamixel", reason, detail)


class Packet(NamedTuple):
    """A decoded packet: ``params`` unstuffed (for a status, the error byte first)."""

    id: int
    instruction: int
    params: bytes


class StatusPacket(NamedTuple):
    """A decoded status packet.

    Attributes:
        id: the servo that answered.
        error: the raw error byte.
        params: the returned data, unstuffed (error byte removed).
        hardware_alert: bit 7 of ``error``: a hardware error persists (read
            address 70); set on every reply until a reboot clears it.
        error_code: the low seven bits of ``error`` (0 = the instruction succeeded).
        error_name: the name of ``error_code`` ("none", "result fail", ... ).
    """

    id: int
    error: int
    params: bytes
    hardware_alert: bool
    error_code: int
    error_name: str


def decode_error(error: int) -> tuple[bool, int, str]:
    """Split an error byte into (hardware alert, low-bits code, code name)."""
    code = error & 0x7F
    return bool(error & ERROR_ALERT_BIT), code, ERROR_NAMES.get(code, f"unknown error {code}")


def _make_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x8005) if c & 0x8000 else (c << 1)
        table.append(c & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _make_table()


def crc16(data: bytes) -> int:
    """CRC-16 of ``data`` (polynomial 0x8005, init 0, no reflection, no final xor)."""
    crc = 0
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]
    return crc


def stuff(region: bytes) -> bytes:
    """Insert ``FD`` after every ``FF FF FD`` of an instruction..parameters region."""
    if _MARK not in region:
        return bytes(region)
    return bytes(region).replace(_MARK, _MARK + bytes([_STUFF]))


def unstuff(region: bytes) -> bytes:
    """Undo :func:`stuff`. A ``FF FF FD`` not followed by ``FD`` (a header where
    none may be) raises DynamixelProtocolError."""
    region = bytes(region)
    if _MARK not in region:
        return region
    out = bytearray()
    i = 0
    while True:
        j = region.find(_MARK, i)
        if j < 0:
            out += region[i:]
            return bytes(out)
        if j + 3 >= len(region) or region[j + 3] != _STUFF:
            raise _error("stuffing", f"FF FF FD at offset {j} of the region is not followed by FD")
        out += region[i:j + 3]
        i = j + 4


def check_id(dxl_id: int, *, broadcast: bool) -> int:
    """``dxl_id`` if it is 0..252 (or 254 when ``broadcast``); ValueError otherwise."""
    if not isinstance(dxl_id, int) or isinstance(dxl_id, bool):
        raise ValueError(f"id must be an int, got {dxl_id!r}")
    if 0 <= dxl_id <= MAX_ID or (broadcast and dxl_id == BROADCAST_ID):
        return dxl_id
    allowed = f"0..{MAX_ID}" + (f" or {BROADCAST_ID} (broadcast)" if broadcast else "")
    raise ValueError(f"id {dxl_id} out of range ({allowed})")


def _u16(name: str, value: int, low: int = 0) -> bytes:
    if not isinstance(value, int) or not low <= value <= 0xFFFF:
        raise ValueError(f"{name} must be an int in {low}..65535, got {value!r}")
    return value.to_bytes(2, "little")


def instruction(dxl_id: int, inst: int, params: bytes) -> bytes:
    """A whole packet: header, ``dxl_id``, length, ``inst``, stuffed ``params``, CRC.

    ``dxl_id`` 0..252 or 254 (broadcast); ``inst`` 0..255. Raises ValueError
    when an argument is out of range or the packet would exceed
    :data:`MAX_PACKET_BYTES`.
    """
    check_id(dxl_id, broadcast=True)
    if not isinstance(inst, int) or not 0 <= inst <= 0xFF:
        raise ValueError(f"instruction must be an int in 0..255, got {inst!r}")
    region = stuff(bytes([inst]) + bytes(params))
    total = _PREFIX + len(region) + 2
    if total > MAX_PACKET_BYTES:
        raise ValueError(f"packet of {total} bytes (after stuffing) exceeds {MAX_PACKET_BYTES} bytes")
    body = HEADER + bytes([dxl_id]) + (len(region) + 2).to_bytes(2, "little") + region
    return body + crc16(body).to_bytes(2, "little")


def status(dxl_id: int, error: int, params: bytes = b"") -> bytes:
    """A status packet as a servo sends it (for simulated servos and tests)."""
    check_id(dxl_id, broadcast=False)
    if not isinstance(error, int) or not 0 <= error <= 0xFF:
        raise ValueError(f"error byte must be an int in 0..255, got {error!r}")
    return instruction(dxl_id, STATUS, bytes([error]) + bytes(params))


def ping(dxl_id: int) -> bytes:
    """Ping ``dxl_id`` (or broadcast: every servo answers, in id order)."""
    return instruction(dxl_id, PING, b"")


def read(dxl_id: int, addr: int, length: int) -> bytes:
    """Read ``length`` bytes (1..65535) from control table address ``addr``."""
    check_id(dxl_id, broadcast=False)
    return instruction(dxl_id, READ, _u16("address", addr) + _u16("length", length, 1))


def write(dxl_id: int, addr: int, data: bytes) -> bytes:
    """Write ``data`` (at least one byte) at control table address ``addr``."""
    data = bytes(data)
    if not data:
        raise ValueError("write needs at least one data byte")
    return instruction(dxl_id, WRITE, _u16("address", addr) + data)


def _check_ids(ids: Sequence[int]) -> list[int]:
    ids = list(ids)
    if not ids:
        raise ValueError("at least one id is needed")
    for i in ids:
        check_id(i, broadcast=False)
    if len(set(ids)) != len(ids):
        raise ValueError(f"ids repeat: {ids}")
    return ids


def sync_read(addr: int, length: int, ids: Sequence[int]) -> bytes:
    """Read the same ``length`` bytes at ``addr`` from each of ``ids`` (they answer in that order)."""
    ids = _check_ids(ids)
    params = _u16("address", addr) + _u16("length", length, 1) + bytes(ids)
    return instruction(BROADCAST_ID, SYNC_READ, params)


def sync_write(addr: int, length: int, data_by_id: Mapping[int, bytes]) -> bytes:
    """Write ``length`` bytes at ``addr`` to several servos; every value must be ``length`` bytes."""
    ids = _check_ids(list(data_by_id))
    params = bytearray(_u16("address", addr) + _u16("length", length, 1))
    for i in ids:
        data = bytes(data_by_id[i])
        if len(data) != length:
            raise ValueError(f"id {i}: {len(data)} data bytes, expected {length}")
        params += bytes([i]) + data
    return instruction(BROADCAST_ID, SYNC_WRITE, bytes(params))


def reboot(dxl_id: int) -> bytes:
    """Reboot ``dxl_id`` (it answers, then restarts; RAM and hardware errors are cleared)."""
    return instruction(dxl_id, REBOOT, b"")


def _decode(packet: bytes) -> Packet:
    """Check the prefix, length, CRC and stuffing of one whole packet."""
    if len(packet) < _PREFIX:
        raise _error("truncated",
                     f"expected at least {_PREFIX} bytes (header, id, length), got {len(packet)}")
    if packet[:4] != HEADER:
        raise _error("header", f"expected FF FF FD 00, got {packet[:4].hex(' ').upper()}")
    length = int.from_bytes(packet[5:7], "little")
    if length < 3:
        raise _error("length", f"length field {length} is below 3 (instruction and CRC)")
    expected = _PREFIX + length
    if len(packet) < expected:
        raise _error("truncated", f"length field says {expected} bytes, got {len(packet)}")
    if len(packet) > expected:
        raise _error("length", f"length field says {expected} bytes, got {len(packet)}")
    want = crc16(packet[:-2])
    got = int.from_bytes(packet[-2:], "little")
    if want != got:
        raise _error("crc", f"expected 0x{want:04X}, got 0x{got:04X}")
    region = unstuff(packet[_PREFIX:-2])
    return Packet(packet[4], region[0], region[1:])


def parse_packet(packet: bytes) -> Packet:
    """Decode exactly one packet of any instruction; raises DynamixelProtocolError."""
    return _decode(bytes(packet))


def _to_status(p: Packet) -> StatusPacket:
    if p.instruction != STATUS:
        raise _error("not status", f"expected instruction 0x55, got 0x{p.instruction:02X}")
    if not p.params:
        raise _error("length", "status packet without an error byte")
    if p.id > MAX_ID:
        raise _error("id", f"status from id {p.id}, expected 0..{MAX_ID}")
    alert, code, name = decode_error(p.params[0])
    return StatusPacket(p.id, p.params[0], p.params[1:], alert, code, name)


def parse_status(packet: bytes) -> StatusPacket:
    """Decode exactly one status packet; raises DynamixelProtocolError naming what is wrong."""
    return _to_status(_decode(bytes(packet)))


class PacketReader:
    """Incremental framer: feed it bytes as they arrive, take whole packets out.

    Bytes before a header are dropped (counted in ``discarded``). A frame with a
    bad length, a bad CRC or an unstuffed header inside it makes
    :meth:`next_packet` raise DynamixelProtocolError after dropping the first
    byte of that frame, so the next call resynchronises on the following header.

    Args:
        max_bytes: largest plausible whole packet, bytes (a longer length field
            is a corrupted one).
    """

    def __init__(self, *, max_bytes: int = MAX_PACKET_BYTES) -> None:
        self._buf = bytearray()
        self._max_bytes = max_bytes
        #: bytes dropped before a header or at a bad frame since construction
        self.discarded = 0

    @property
    def pending(self) -> int:
        """Bytes held waiting for the rest of a packet."""
        return len(self._buf)

    def clear(self) -> None:
        """Drop everything buffered."""
        self._buf.clear()

    def feed(self, data: bytes) -> None:
        """Append received bytes."""
        self._buf += data

    def _drop(self, n: int) -> None:
        del self._buf[:n]
        self.discarded += n

    def _frame(self) -> bytes | None:
        buf = self._buf
        start = buf.find(HEADER)
        if start < 0:
            # keep a tail that may be the start of a header
            keep = next((k for k in (3, 2, 1) if buf.endswith(HEADER[:k])), 0)
            self._drop(len(buf) - keep)
            return None
        self._drop(start)
        if len(buf) < _PREFIX:
            return None
        length = int.from_bytes(buf[5:7], "little")
        total = _PREFIX + length
        if length < 3 or total > self._max_bytes:
            self._drop(1)
            raise _error("length", f"length field {length} outside 3..{self._max_bytes - _PREFIX}")
        # an unstuffed header inside the region means this frame was cut short
        end = min(len(buf), total - 2)
        j = buf.find(_MARK, _PREFIX, end)
        while j >= 0:
            if j + 3 < len(buf) and (j + 3 >= total - 2 or buf[j + 3] != _STUFF):
                self._drop(1)
                raise _error("truncated", f"a new header at byte {j} of a {total}-byte frame "
                                          "(the frame was cut short)")
            j = buf.find(_MARK, j + 4, end)
        if len(buf) < total:
            return None
        frame = bytes(buf[:total])
        want, got = crc16(frame[:-2]), int.from_bytes(frame[-2:], "little")
        if want != got:
            self._drop(1)
            raise _error("crc", f"expected 0x{want:04X}, got 0x{got:04X}")
        del buf[:total]
        return frame

    def next_packet(self) -> Packet | None:
        """The next whole packet, or None until more bytes arrive. Never blocks."""
        frame = self._frame()
        return None if frame is None else _decode(frame)

    def packets(self) -> Iterator[Packet]:
        """Yield the whole packets (for a StatusReader, status packets) buffered
        now; an error ends the iteration (the reader has resynchronised: iterate
        again to continue)."""
        while (p := self.next_packet()) is not None:
            yield p


class StatusReader(PacketReader):
    """:class:`PacketReader` for the host side: yields :class:`StatusPacket`.

    A well-framed packet that is not a status (an echoed instruction on a
    half-duplex line) raises DynamixelProtocolError with reason "not status"
    after it has been consumed.
    """

    def next_packet(self) -> StatusPacket | None:  # type: ignore[override]
        """The next whole status packet, or None until more bytes arrive. Never blocks."""
        frame = self._frame()
        return None if frame is None else _to_status(_decode(frame))
