"""The run log's own MCAP writer against mcap's: the same bytes, readable by mcap's readers."""

from __future__ import annotations

import io
import json
import random

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from reflexd.daemon.runlog.mcapfile import ChunkedWriter


def _script(seed: int) -> list[tuple]:
    """Calls to make on both writers: schemas, channels, messages (some out of time order,
    some channels silent in some chunks), chunk closes, metadata and attachments between."""
    rng = random.Random(seed)
    calls: list[tuple] = [("add_metadata", "reflexd", {"format": "1", "part": "0"}),
                          ("add_attachment", 5, 5, "skill.json", "application/json", b'{"a": 1}')]
    for i in range(3):
        calls.append(("register_schema", f"s{i}", "jsonschema", b'{"type": "object"}'))
    for i in range(4):
        calls.append(("register_channel", f"/t{i}", "json", 1 + i % 3))
    t = 1_000_000_000
    seq = [0] * 5
    for _ in range(rng.randrange(200, 400)):
        t += rng.randrange(0, 2_000_000)
        cid = rng.randrange(1, 4) if rng.random() < 0.9 else 4
        stamp = t - rng.randrange(0, 50_000_000) if rng.random() < 0.1 else t
        data = json.dumps({"x": rng.random(), "n": rng.randrange(10 ** rng.randrange(1, 6))}).encode()
        calls.append(("add_message", cid, stamp, data, stamp, seq[cid]))
        seq[cid] += 1
        r = rng.random()
        if r < 0.03:
            calls.append(("flush",))
        elif r < 0.035:
            calls.append(("add_attachment", t, t, "late.bin", "application/octet-stream", bytes(100)))
    calls.append(("add_metadata", "reflexd.end", {"reason": "close"}))
    return calls


def _run(writer, calls: list[tuple]) -> None:
    writer.start(profile="", library="reflexd test")
    for name, *args in calls:
        getattr(writer, name)(*args)
    writer.finish()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_same_bytes_as_mcap_writer(seed: int) -> None:
    calls = _script(seed)
    theirs, ours = io.BytesIO(), io.BytesIO()
    _run(Writer(theirs, chunk_size=1 << 62, compression=CompressionType.ZSTD), calls)
    _run(ChunkedWriter(ours, level=3), calls)
    assert ours.getvalue() == theirs.getvalue()


def test_no_messages_same_bytes() -> None:
    calls = [("register_schema", "s", "jsonschema", b"{}"), ("register_channel", "/t", "json", 1),
             ("add_metadata", "m", {"k": "v"}), ("flush",)]
    theirs, ours = io.BytesIO(), io.BytesIO()
    _run(Writer(theirs, chunk_size=1 << 62, compression=CompressionType.ZSTD), calls)
    _run(ChunkedWriter(ours), calls)
    assert ours.getvalue() == theirs.getvalue()


def test_other_level_reads_back() -> None:
    """At zstd level 1 (the run log's) the bytes differ, the content does not."""
    calls = _script(3)
    buf = io.BytesIO()
    _run(ChunkedWriter(buf, level=1), calls)
    sent = [(c[1], c[2], c[3], c[5]) for c in calls if c[0] == "add_message"]
    buf.seek(0)
    got = [(ch.id, m.log_time, m.data, m.sequence)
           for _, ch, m in make_reader(buf).iter_messages(log_time_order=False)]
    assert got == sent
    stats = make_reader(io.BytesIO(buf.getvalue())).get_summary().statistics
    assert stats.message_count == len(sent)
    assert stats.message_start_time == min(s[1] for s in sent)
    records = list(StreamReader(io.BytesIO(buf.getvalue()), validate_crcs=True).records)
    assert sum(type(r).__name__ == "Message" for r in records) == len(sent)


class _FailingOnce(io.BytesIO):
    """A stream whose first write of more than ``limit`` bytes raises, writing nothing."""

    def __init__(self, limit: int) -> None:
        super().__init__()
        self.limit, self.failed = limit, False

    def write(self, data) -> int:  # type: ignore[override]
        if not self.failed and len(data) > self.limit:
            self.failed = True
            raise OSError("injected")
        return super().write(data)


def test_a_chunk_whose_write_raises_stays_open() -> None:
    """Nothing counts a chunk before it is written: written on the next flush, the file
    holds every message once and its summary agrees."""
    buf = _FailingOnce(limit=500)
    w = ChunkedWriter(buf)
    w.start()
    cid = w.register_channel("/t", "json", w.register_schema("s", "jsonschema", b"{}"))
    for i in range(50):
        w.add_message(cid, i, b'{"i":%d}' % i, i, i)
    with pytest.raises(OSError):
        w.flush()
    w.flush()
    w.finish()
    data = buf.getvalue()
    got = [m.sequence for _, _, m in make_reader(io.BytesIO(data)).iter_messages()]
    assert got == list(range(50))
    stats = make_reader(io.BytesIO(data)).get_summary().statistics
    assert (stats.message_count, stats.chunk_count) == (50, 1)


def test_a_recording_is_written_as_mcaps_writer_writes_it(tmp_path, monkeypatch):
    # recordings go through ChunkedWriter, flushed when the open chunk passes the chunk
    # size: the bytes of mcap's Writer with its own chunking
    import mcap.writer as mcap_writer

    from reflexd.daemon.recording import trials as trials_module
    from reflexd.sim_backend.demonstrator.trials import synthesize

    trial = next(iter(synthesize(trials_per_condition=1, seed=3)))
    ours = trials_module.write_trial(tmp_path / "ours.mcap", trial, chunk_size=50_000)

    def with_mcaps_writer(p, trial_id, t0, demo, msgs, chunk_size, kind):
        with open(p, "wb") as f:
            w = mcap_writer.Writer(f, chunk_size=chunk_size, compression=mcap_writer.CompressionType.ZSTD)
            w.start(profile="", library=f"reflexd {trials_module.__version__}")
            w.add_metadata(trials_module.METADATA_NAME, {
                "format": str(trials_module.RECORDING_FORMAT), "kind": kind, "trial_id": trial_id,
                **trials_module._versions()})
            ids = {}
            present = {topic for _, topic, _, _ in msgs}
            optional = tuple(t for t in trials_module._OPTIONAL_TOPICS if t in present)
            for topic in trials_module._TOPICS + optional:
                sid = w.register_schema(trials_module.CHANNELS[topic][0], trials_module.SCHEMA_ENCODING,
                                        trials_module.schema_data(topic))
                ids[topic] = w.register_channel(topic, trials_module.MESSAGE_ENCODING, sid)
            w.add_message(ids[trials_module.DEMO_TRIAL_TOPIC], t0, demo, t0, 0)
            w.flush()
            for ns, topic, seq, data in msgs:
                w.add_message(ids[topic], ns, data, ns, seq)
            w.finish()

    monkeypatch.setattr(trials_module, "_write_mcap", with_mcaps_writer)
    theirs = trials_module.write_trial(tmp_path / "theirs.mcap", trial, chunk_size=50_000)
    a, b = ours.read_bytes(), theirs.read_bytes()
    assert len(a) > 100_000 and a.count(b"\x06") > 5  # several chunks (opcode 0x06)
    assert a == b
