"""The writer's common-tick fast path: the same messages and the same files as record by record."""

from __future__ import annotations

import math
import random
from pathlib import Path

import pytest

from reflexd.daemon.runlog import writer as writer_module
from reflexd.daemon.runlog.decode import TICK_TOPICS, Encoder
from reflexd.daemon.runlog.records import (
    ARM_STATE,
    COMMAND,
    EMG_HEAD,
    HEADER,
    K_ARM_STATE,
    K_COMMAND,
    K_EMG,
    K_REFERENCE,
    K_STIFFNESS,
    K_TIMING,
    REFERENCE,
    STIFFNESS,
    SUPERVISOR_STATE_NAMES,
    TICK,
    TIMING,
)
from reflexd.daemon.runlog.writer import WriterConfig

STATES = dict(enumerate(SUPERVISOR_STATE_NAMES))


def _float(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.05:
        return rng.choice([0.0, -0.0, 1.0, 1e-300, 5e-324, 1.7976931348623157e308, 1e16, 0.1])
    return rng.gauss(0.0, 10.0 ** rng.randrange(-8, 8))


def tick_values(rng: random.Random, stamp: int) -> list:
    """The values of a TICK for one stamp (finite floats, valid codes)."""
    f = [_float(rng) for _ in range(15)]
    return [K_ARM_STATE, ARM_STATE.size - HEADER.size, stamp, *f[:9], rng.randrange(-3, 1 << 40), *f[9:12],
            K_COMMAND, COMMAND.size - HEADER.size, stamp, *[_float(rng) for _ in range(15)],
            *[rng.random() < 0.5 for _ in range(3)], rng.randrange(len(STATES)),
            K_REFERENCE, REFERENCE.size - HEADER.size, stamp, *[_float(rng) for _ in range(13)],
            K_STIFFNESS, STIFFNESS.size - HEADER.size, stamp, _float(rng), _float(rng), rng.randrange(3),
            K_TIMING, TIMING.size - HEADER.size, stamp, *[rng.randrange(1 << 40) for _ in range(5)]]


def one_by_one(enc: Encoder, buf: bytes) -> list:
    """What Encoder.encode makes of the five records of a TICK, record by record."""
    out, off = [], 0
    while off < len(buf):
        kind, length = HEADER.unpack_from(buf, off)
        out.append(enc.encode(kind, bytearray(buf), off, length))
        off += HEADER.size + length
    return out


@pytest.mark.parametrize("seed", range(5))
def test_encode_tick_is_encode_five_times(seed: int) -> None:
    rng = random.Random(seed)
    enc = Encoder(STATES)
    fast = 0
    for k in range(200):
        buf = TICK.pack(*tick_values(rng, 1_712_345_678_901_234_567 + k * rng.randrange(1, 10 ** 9)))
        got = enc.encode_tick(bytearray(buf), 0)
        if got is None:  # the tick's values sum to inf (a float near the largest): left to encode
            continue
        fast += 1
        stamp, datas = got
        assert [(t, stamp, d) for t, d in zip(TICK_TOPICS, datas, strict=True)] == one_by_one(enc, buf)
    assert fast > 150


def _index(name: str) -> int:
    """Index in a TICK tuple of the first value of the named part."""
    return {"arm_len": 1, "cmd_kind": 16, "cmd_stamp": 18, "cmd_state": 37, "ref_float": 41,
            "stiff_source": 59, "timing_stamp": 62}[name]


@pytest.mark.parametrize(("where", "value"), [
    ("ref_float", math.inf), ("ref_float", math.nan), ("cmd_state", 200), ("stiff_source", 9),
    ("cmd_stamp", 5), ("timing_stamp", 7), ("cmd_kind", K_EMG), ("arm_len", 0),
])
def test_what_only_encode_writes_is_left_to_it(where: str, value) -> None:
    """A non-finite float, an unknown code, differing stamps, other records: None (the
    reader then goes record by record, which writes null, skips or raises)."""
    v = tick_values(random.Random(1), 10 ** 18)
    v[_index(where)] = value
    buf = bytearray(TICK.size)
    TICK.pack_into(buf, 0, *v)  # every case here packs: a case that did not would be no case
    assert Encoder(STATES).encode_tick(buf, 0) is None


def test_negative_stamp_is_left_to_encode() -> None:
    v = tick_values(random.Random(2), -5)
    assert Encoder(STATES).encode_tick(bytearray(TICK.pack(*v)), 0) is None


def _stream(seed: int, ticks: int) -> bytes:
    """Ticks with, now and then, an EMG batch before the tick and a tick with a non-finite value."""
    rng = random.Random(seed)
    out = bytearray()
    for k in range(ticks):
        stamp = 10 ** 18 + k * 1_000_000
        if rng.random() < 0.1:
            n = rng.randrange(1, 4)
            out += EMG_HEAD.pack(K_EMG, EMG_HEAD.size - HEADER.size + 16 * n, stamp - 7, n, 0)
            out += b"".join((stamp - 7 + i).to_bytes(8, "little") for i in range(n)) + bytes(8 * n)
        v = tick_values(rng, stamp)
        if rng.random() < 0.05:
            v[41] = math.inf
        out += TICK.pack(*v)
    return bytes(out)


def _write(tmp_path: Path, name: str, stream: bytes, fast: bool, **kw) -> writer_module._Sink:
    cfg = WriterConfig(path=str(tmp_path / name), metadata={"config": "x"}, state_names=STATES, **kw)
    sink = writer_module._Sink(cfg)
    enc = Encoder(STATES)
    if not fast:
        enc.encode_tick = lambda buf, off: None  # type: ignore[method-assign]
    reader = writer_module._Reader(enc, sink)
    rng = random.Random(7)
    off = 0
    while off < len(stream):  # pipe reads of any size, records split across them
        step = rng.randrange(1, 3000)
        reader.feed(stream[off:off + step])
        off += step
    sink.close("close")
    return sink


@pytest.mark.parametrize("kw", [{}, {"chunk_bytes": 1000}, {"chunk_bytes": 3000, "rotate_bytes": 20_000},
                                {"rotate_s": 0.05}])
def test_fast_path_writes_the_same_files(tmp_path: Path, kw: dict) -> None:
    """Chunk closes inside a tick, rotations: byte for byte the files of record by record."""
    stream = _stream(4, 300)
    fast = _write(tmp_path, "fast.mcap", stream, True, **kw)
    slow = _write(tmp_path, "slow.mcap", stream, False, **kw)
    assert (fast.messages, fast.invalid, len(fast.files)) == (slow.messages, slow.invalid, len(slow.files))
    assert fast.messages > 1500
    for f, s in zip(fast.files, slow.files, strict=True):
        a, b = Path(f).read_bytes(), Path(s).read_bytes()
        assert a.replace(b"fast", b"slow") == b  # the next_file name aside


def test_the_reference_carries_the_ticks_tracking_error():
    import json

    enc = Encoder(STATES)
    stamp = 1_712_345_678_901_234_567
    ref = REFERENCE.pack(K_REFERENCE, REFERENCE.size - HEADER.size, stamp, 0.10, 0.05, 0.02, *[0.0] * 9, 1.0)
    # before any arm state there is nothing to compare with: null
    assert json.loads(enc.encode(K_REFERENCE, bytearray(ref), 0, REFERENCE.size - HEADER.size)[2])[
        "tracking_error_m"] is None
    vals = tick_values(random.Random(3), stamp)
    vals[13:16] = [0.103, 0.046, 0.02]  # the arm state's tool point
    vals[41:44] = [0.10, 0.05, 0.02]  # the reference's
    buf = TICK.pack(*vals)
    want = math.sqrt(0.003 ** 2 + 0.004 ** 2)
    stamp_, datas = enc.encode_tick(bytearray(buf), 0)
    fast = json.loads(datas[2])["tracking_error_m"]
    slow = json.loads(one_by_one(Encoder(STATES), buf)[2][2])["tracking_error_m"]
    assert fast == slow and abs(fast - want) < 1e-15
    # points so far apart that the distance overflows: the fast path leaves the tick to encode, null
    vals[13] = 1.7976931348623157e308
    vals[41] = -1.7976931348623157e308
    assert enc.encode_tick(bytearray(TICK.pack(*vals)), 0) is None
    assert json.loads(one_by_one(enc, TICK.pack(*vals))[2][2])["tracking_error_m"] is None
