"""The Protocol 2.0 codec, byte for byte against packets derived by hand.

Each expected packet below is written out with its derivation: header
``FF FF FD 00``, id, length = instruction (1) + parameters after stuffing + CRC
(2), little-endian, then the instruction and parameters, then the CRC low byte
first. The CRCs were computed with :func:`crc_bitwise` (a bit-at-a-time
CRC-16, polynomial 0x8005, init 0, no reflection, no final xor), which is
independent of the library's table-driven one and checked here on the ping
example of the Protocol 2.0 documentation.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reflexd.drivers.dynamixel import protocol as p
from reflexd.drivers.dynamixel.protocol import DynamixelProtocolError
from reflexd.drivers.errors import ProtocolError


def crc_bitwise(data: bytes) -> int:
    crc = 0
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def hx(s: str) -> bytes:
    return bytes.fromhex(s)


# ping id 1 (the protocol documentation's example): length 3 = inst + CRC
PING_1 = hx("FF FF FD 00 01 03 00 01 19 4E")
# read id 1, address 132 (84 00), 4 bytes (04 00): length 1 + 4 + 2 = 7
READ_1 = hx("FF FF FD 00 01 07 00 02 84 00 04 00 1D 15")
# write id 1, address 116 (74 00), 512 as int32 (00 02 00 00): length 1 + 6 + 2 = 9
WRITE_1 = hx("FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89")
# sync read, broadcast FE, address 132, 4 bytes, ids 1 and 2: length 1 + 6 + 2 = 9
SYNC_READ_12 = hx("FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA")
# sync write, broadcast, address 116, 4 bytes, id 1 <- 150 (96 00 00 00), id 2 <- 170 (AA 00 00 00):
# parameters 4 + 2 * 5 = 14, length 1 + 14 + 2 = 17 (11 00)
SYNC_WRITE_12 = hx("FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87")
# reboot id 1: length 3
REBOOT_1 = hx("FF FF FD 00 01 03 00 08 2F 4E")
# status of id 1 to a ping: error 00, model 1030 (06 04), firmware 38 (26): length 1 + 4 + 2 = 7
PING_STATUS_1 = hx("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D")
# write id 1, address 32 (20 00), data FF FF FD at the end of the parameters: stuffed to
# FF FF FD FD, so the length is 1 + 6 + 2 = 9 (not 8); CRC over the stuffed packet
WRITE_STUFFED = hx("FF FF FD 00 01 09 00 03 20 00 FF FF FD FD 97 65")
# status of id 1, error 00, data FF FF FD 00: the region 55 00 FF FF FD 00 is stuffed to
# 55 00 FF FF FD FD 00 (7 bytes; the error byte is inside the region), length 7 + 2 = 9
STATUS_STUFFED = hx("FF FF FD 00 01 09 00 55 00 FF FF FD FD 00 D8 9C")


def test_bitwise_crc_matches_the_spec_example():
    assert crc_bitwise(PING_1[:-2]) == 0x4E19


@pytest.mark.parametrize("packet", [PING_1, READ_1, WRITE_1, SYNC_READ_12, SYNC_WRITE_12, REBOOT_1,
                                    PING_STATUS_1, WRITE_STUFFED, STATUS_STUFFED])
def test_library_crc_agrees_with_the_bitwise_one(packet):
    assert p.crc16(packet[:-2]) == crc_bitwise(packet[:-2]) == int.from_bytes(packet[-2:], "little")


def test_builders_byte_for_byte():
    assert p.ping(1) == PING_1
    assert p.instruction(1, p.PING, b"") == PING_1
    assert p.read(1, 132, 4) == READ_1
    assert p.write(1, 116, (512).to_bytes(4, "little")) == WRITE_1
    assert p.sync_read(132, 4, [1, 2]) == SYNC_READ_12
    assert p.sync_write(116, 4, {1: (150).to_bytes(4, "little"), 2: (170).to_bytes(4, "little")}) \
        == SYNC_WRITE_12
    assert p.reboot(1) == REBOOT_1
    assert p.status(1, 0, hx("06 04 26")) == PING_STATUS_1


def test_stuffing_recomputes_length_and_crc():
    assert p.write(1, 32, hx("FF FF FD")) == WRITE_STUFFED
    assert p.status(1, 0, hx("FF FF FD 00")) == STATUS_STUFFED
    assert p.parse_packet(WRITE_STUFFED) == p.Packet(1, p.WRITE, hx("20 00 FF FF FD"))
    assert p.parse_status(STATUS_STUFFED).params == hx("FF FF FD 00")
    # twice in one packet: two FD inserted, length 1 + 2 + 8 + 2 = 13
    twice = p.write(1, 32, hx("FF FF FD FF FF FD"))
    assert twice[5:7] == hx("0D 00") and twice[7:-2] == hx("03 20 00 FF FF FD FD FF FF FD FD")
    assert crc_bitwise(twice[:-2]) == int.from_bytes(twice[-2:], "little")


@pytest.mark.parametrize("raw, stuffed", [
    ("FF FF FD", "FF FF FD FD"),                       # alone, at the boundary
    ("FF FF FD 00", "FF FF FD FD 00"),                 # a header pattern in the data
    ("01 FF FF FD", "01 FF FF FD FD"),                 # at the end
    ("FF FF FD FF FF FD", "FF FF FD FD FF FF FD FD"),  # twice, back to back
    ("FF FF FD FD", "FF FF FD FD FD"),                 # followed by a real FD
    ("FF FF FF FD", "FF FF FF FD FD"),                 # a third FF in front
    ("FF FF FC FF FD", "FF FF FC FF FD"),              # near misses stay
    ("", ""),
])
def test_stuff_and_unstuff(raw, stuffed):
    assert p.stuff(hx(raw)) == hx(stuffed)
    assert p.unstuff(hx(stuffed)) == hx(raw)


def test_unstuff_rejects_a_bare_header():
    with pytest.raises(DynamixelProtocolError, match="stuffing"):
        p.unstuff(hx("01 FF FF FD 00"))


def test_parse_the_ping_status():
    s = p.parse_status(PING_STATUS_1)
    assert (s.id, s.error, s.params) == (1, 0, hx("06 04 26"))
    assert not s.hardware_alert and s.error_code == 0 and s.error_name == "none"


def test_parse_unstuffs_params():
    s = p.parse_status(p.status(3, 0, hx("FF FF FD 00 FF FF FD")))
    assert s.params == hx("FF FF FD 00 FF FF FD")


@pytest.mark.parametrize("error, alert, code, name", [
    (0x80, True, 0, "none"), (0x01, False, 1, "result fail"), (0x82, True, 2, "instruction error"),
    (0x03, False, 3, "CRC error"), (0x04, False, 4, "data range error"),
    (0x05, False, 5, "data length error"),
    (0x06, False, 6, "data limit error"), (0x87, True, 7, "access error"),
])
def test_error_byte_decoding(error, alert, code, name):
    s = p.parse_status(p.status(1, error))
    assert (s.error, s.hardware_alert, s.error_code, s.error_name) == (error, alert, code, name)


@pytest.mark.parametrize("packet, reason, words", [
    (hx("FF FF FE 00 01 03 00 01 19 4E"), "header", "expected FF FF FD 00, got FF FF FE 00"),
    (PING_STATUS_1[:5], "truncated", "expected at least 7"),
    (PING_STATUS_1[:-1], "truncated", "says 14 bytes, got 13"),
    (PING_STATUS_1 + b"\x00", "length", "says 14 bytes, got 15"),
    (PING_STATUS_1[:-2] + b"\x00\x00", "crc", "expected 0x5D65, got 0x0000"),
    (PING_1, "not status", "got 0x01"),
])
def test_parse_errors_say_which(packet, reason, words):
    with pytest.raises(DynamixelProtocolError) as ei:
        p.parse_status(packet)
    assert ei.value.reason == reason and words in str(ei.value)
    assert isinstance(ei.value, ProtocolError)


def test_bad_length_field():
    body = hx("FF FF FD 00 01 02 00 55")
    with pytest.raises(DynamixelProtocolError, match="length"):
        p.parse_status(body + p.crc16(body).to_bytes(2, "little"))


@pytest.mark.parametrize("call", [
    lambda: p.ping(253), lambda: p.ping(-1), lambda: p.read(p.BROADCAST_ID, 0, 1),
    lambda: p.read(1, 70000, 1), lambda: p.read(1, 0, 0), lambda: p.write(1, 0, b""),
    lambda: p.instruction(1, 256, b""), lambda: p.instruction(1, 3, bytes(p.MAX_PACKET_BYTES)),
    lambda: p.sync_read(0, 1, []), lambda: p.sync_read(0, 1, [1, 1]), lambda: p.sync_read(0, 1, [254]),
    lambda: p.sync_write(0, 2, {1: b"\x00"}), lambda: p.status(254, 0),
])
def test_arguments_out_of_range_are_value_errors(call):
    with pytest.raises(ValueError):
        call()


def test_broadcast_ping_is_allowed():
    assert p.ping(p.BROADCAST_ID)[4] == 0xFE


# -- the framer ----------------------------------------------------------------------------------

def drain(reader: p.PacketReader) -> tuple[list, list]:
    got, errors = [], []
    for _ in range(10_000):
        try:
            pk = reader.next_packet()
        except DynamixelProtocolError as e:
            errors.append(e)
            continue
        if pk is None:
            return got, errors
        got.append(pk)
    raise AssertionError("the framer did not settle")


def test_framer_garbage_partial_and_several_packets():
    a, b = p.status(1, 0, hx("01 02")), p.status(2, 0x80, hx("FF FF FD 00"))
    stream = hx("00 FF 13 FF FF FD FD 07") + a + b
    r = p.StatusReader()
    got = []
    for i in range(len(stream)):  # one byte at a time
        r.feed(stream[i:i + 1])
        got += drain(r)[0]
    assert [(s.id, s.params, s.hardware_alert) for s in got] == [(1, hx("01 02"), False),
                                                                  (2, hx("FF FF FD 00"), True)]
    assert r.pending == 0


def test_framer_resyncs_after_bad_crc_and_bad_length():
    good = p.status(1, 0, hx("AA"))
    bad_crc = good[:-1] + bytes([good[-1] ^ 1])
    bad_len = hx("FF FF FD 00 01 FF 7F 55")  # length 32767: beyond any packet
    r = p.StatusReader()
    r.feed(bad_crc + bad_len + good)
    got, errors = drain(r)
    assert [s.params for s in got] == [hx("AA")]
    assert [e.reason for e in errors] == ["crc", "length"]


def test_framer_drops_a_cut_packet_when_the_next_header_arrives():
    good = p.status(1, 0, hx("01 02 03 04"))
    r = p.StatusReader()
    r.feed(good[:9] + good)  # the first reply cut short, then a whole one
    got, errors = drain(r)
    assert [s.params for s in got] == [hx("01 02 03 04")]
    assert [e.reason for e in errors] == ["truncated"]


def test_framer_not_status():
    r = p.StatusReader()
    r.feed(PING_1 + PING_STATUS_1)
    got, errors = drain(r)
    assert [e.reason for e in errors] == ["not status"] and got[0].params == hx("06 04 26")


# -- fuzz ------------------------------------------------------------------------------------------

_data = st.binary(max_size=40) | st.sampled_from([hx("FF FF FD"), hx("FF FF FD 00 FF FF FD FD")])
valid_status = st.builds(p.status, st.integers(0, p.MAX_ID), st.integers(0, 255), _data)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=80))
def test_fuzz_random_bytes(data):
    for call in (p.parse_status, p.parse_packet):
        try:
            call(data)
        except DynamixelProtocolError:
            pass
    r = p.StatusReader()
    r.feed(data)
    drain(r)


@settings(max_examples=300, deadline=None)
@given(valid_status, st.data())
def test_fuzz_truncations_and_corruptions(packet, data):
    cut = data.draw(st.integers(0, len(packet) - 1))
    with pytest.raises(DynamixelProtocolError):
        p.parse_status(packet[:cut])
    i = data.draw(st.integers(0, len(packet) - 1))
    flipped = packet[:i] + bytes([packet[i] ^ data.draw(st.integers(1, 255))]) + packet[i + 1:]
    try:
        p.parse_status(flipped)
    except DynamixelProtocolError:
        pass
    r = p.StatusReader()
    r.feed(packet[:cut] + flipped + packet)
    got, _ = drain(r)
    assert got and got[-1] == p.parse_status(packet)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=30).filter(lambda b: p.HEADER[:3] not in b), valid_status, st.binary(max_size=30))
def test_fuzz_packet_in_garbage_is_recovered(prefix, packet, suffix):
    r = p.StatusReader()
    r.feed(prefix + packet)
    got, _ = drain(r)
    assert got == [p.parse_status(packet)]
    r.feed(suffix)
    drain(r)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, p.MAX_ID), st.sampled_from([p.PING, p.READ, p.WRITE, p.REBOOT]), st.binary(max_size=60),
       st.integers(0, 255))
def test_round_trip_instruction_to_status(dxl_id, inst, params, error):
    packet = p.instruction(dxl_id, inst, params)
    assert p.parse_packet(packet) == p.Packet(dxl_id, inst, params)
    # the same packet in status form: instruction 0x55 with the error byte in front of the data
    region = p.unstuff(packet[7:-2])
    assert region == bytes([inst]) + params
    body = bytearray(p.HEADER + bytes([dxl_id]))
    stuffed = p.stuff(bytes([p.STATUS, error]) + region[1:])
    body += (len(stuffed) + 2).to_bytes(2, "little") + stuffed
    status = bytes(body) + crc_bitwise(bytes(body)).to_bytes(2, "little")
    assert status == p.status(dxl_id, error, params)
    s = p.parse_status(status)
    assert (s.id, s.error, s.params) == (dxl_id, error, params)
