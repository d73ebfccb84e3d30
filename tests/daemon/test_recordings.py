"""Tests of reflexd.daemon.recording.trials and reflexd.daemon.runlog.schemas (MCAP demonstration files)."""

from __future__ import annotations

import io
import json
import logging
import pickle
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

import reflexd
from reflexd.daemon.recording.decode import RecordingError
from reflexd.daemon.recording.trials import (
    RECORDING_FORMAT,
    find_recordings,
    read_trial,
    read_trials,
    write_trial,
)
from reflexd.daemon.runlog import schemas
from reflexd.drivers.types import Direction, Obstacle, Trial, TrialLabel

ARRAYS = ("t_s", "p_board_tool_m", "q_rad", "qd_rad_s", "gimbal_rad", "buttons", "emg_t_s", "emg",
          "start_board_m", "goal_board_m")
T0_NS = 1_712_345_678_901_234_567  # beyond 2**53: JavaScript would round it as a number


def make_trial(seed: int = 7, n: int = 1500, n_emg: int = 300, reactive: bool = True) -> Trial:
    """A 1 kHz trial with smooth random arm data and int8 EMG covering the full range."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 1000.0

    def smooth() -> np.ndarray:
        return np.cumsum(rng.normal(scale=1e-3, size=(n, 3)), axis=0) + np.sin(t)[:, None]

    q = smooth()
    q[3, 0] = -0.0  # sign of zero must survive
    q[4, 1] = 5e-324  # subnormal
    emg = rng.integers(-128, 128, size=(n_emg, 8)).astype(np.int8)
    if n_emg >= 2:
        emg[0, 0], emg[1, 7] = -128, 127
    if reactive:
        label = TrialLabel("reactive", "long", "tall", Direction.LEFT, extra={"operator": "ab"})
        obstacle = Obstacle(np.array([0.105, 0.065]), 0.04, 0.02)
    else:
        label, obstacle = TrialLabel(), None
    return Trial(
        trial_id=f"t{seed:02d}", label=label, t_s=t, p_board_tool_m=smooth(), q_rad=q,
        qd_rad_s=smooth(), gimbal_rad=smooth(), buttons=rng.integers(0, 4, n),
        emg_t_s=np.arange(n_emg) / 200.0, emg=emg,
        start_board_m=np.array([0.02, 0.065, 0.01]), goal_board_m=np.array([0.19, 0.065, 0.01]),
        obstacle=obstacle, synthetic=True, t0_ns=T0_NS, meta={"seed": str(seed), "note": "ünï"})


def assert_same(a: Trial, b: Trial, n: int | None = None, n_emg: int | None = None) -> None:
    """b's arrays equal a's (or a's first n / n_emg samples), bit for bit."""
    for k in ARRAYS:
        x, y = getattr(a, k), getattr(b, k)
        if k in ("t_s", "p_board_tool_m", "q_rad", "qd_rad_s", "gimbal_rad", "buttons"):
            x = x[:n]
        elif k in ("emg_t_s", "emg"):
            x = x[:n_emg]
        np.testing.assert_array_equal(y, x, err_msg=k)
        if y.dtype.kind == "f":
            assert y.dtype == np.float64 and x.tobytes() == y.tobytes(), k
    assert b.emg.dtype == np.int8
    assert (b.trial_id, b.label, b.synthetic, b.t0_ns) == (a.trial_id, a.label, a.synthetic,
                                                           a.t0_ns)
    if a.obstacle is None:
        assert b.obstacle is None
    else:
        assert b.obstacle is not None
        np.testing.assert_array_equal(b.obstacle.p_board_m, a.obstacle.p_board_m)
        assert (b.obstacle.height_m, b.obstacle.size_m) == (a.obstacle.height_m,
                                                            a.obstacle.size_m)


@pytest.fixture
def trial() -> Trial:
    return make_trial()


@pytest.fixture
def rec(tmp_path: Path, trial: Trial) -> Path:
    return write_trial(tmp_path / "t07.mcap", trial)


# ------------------------------------------------------------- round trips

def test_round_trip_is_exact(rec: Path, trial: Trial) -> None:
    back = read_trial(rec)
    assert_same(trial, back)
    assert back.meta == trial.meta


def test_ordinary_trial_with_odd_emg_count_round_trips(tmp_path: Path) -> None:
    tr = make_trial(seed=3, n=40, n_emg=7, reactive=False)
    back = read_trial(write_trial(tmp_path / "o.mcap", tr))
    assert back.obstacle is None and back.label.kind == "ordinary"
    assert_same(tr, back)


def test_ordinary_trial_omits_the_obstacle_and_accepts_null(tmp_path: Path) -> None:
    p = write_trial(tmp_path / "o.mcap", make_trial(seed=3, n=20, n_emg=2, reactive=False))
    with open(p, "rb") as f:
        ((_, _, m),) = make_reader(f).iter_messages(topics=["/demo/trial"])
    assert "obstacle" not in json.loads(m.data)
    q = rewrite(p, tmp_path / "null.mcap",
                edit_json("/demo/trial", 0, lambda d: d.update(obstacle=None)))
    assert read_trial(q).obstacle is None


def test_trial_without_emg_round_trips(tmp_path: Path) -> None:
    tr = make_trial(seed=4, n=10, n_emg=0)
    back = read_trial(write_trial(tmp_path / "e.mcap", tr))
    assert back.emg.shape == (0, 8) and back.emg_t_s.shape == (0,)
    assert_same(tr, back)


def _with(tr: Trial, **changes: Any) -> Trial:
    return Trial(**{**{f: getattr(tr, f) for f in tr.__dataclass_fields__}, **changes})


def test_times_off_the_ns_grid_round_trip_exactly(tmp_path: Path) -> None:
    tr = make_trial(n=400, n_emg=80)
    # k * 0.001 is not always the double nearest k ms; jitter puts times between ns
    t = np.arange(400) * 0.001 + np.random.default_rng(0).uniform(0, 1e-9, 400)
    tr = _with(tr, t_s=t, emg_t_s=np.arange(80) * 0.005)
    assert np.any(np.rint(t * 1e9) / 1e9 != t)  # the stamps alone would not do
    p = write_trial(tmp_path / "g.mcap", tr)
    assert_same(tr, read_trial(p))
    with open(p, "rb") as f:
        stamps = [m.log_time for _, ch, m in make_reader(f).iter_messages(topics=["/arm/state"])]
    assert stamps == [T0_NS + int(x) for x in np.rint(t * 1e9)]


def test_messages_without_t_s_use_their_stamps(tmp_path: Path, rec: Path, trial: Trial) -> None:
    def drop(topic: str, i: int, data: bytes) -> bytes:
        d = json.loads(data)
        d.pop("t_s", None)
        return json.dumps(d).encode()
    back = read_trial(rewrite(rec, tmp_path / "old.mcap", drop))
    assert_same(trial, back)  # the fixture's times lie on the ns grid
    tr = make_trial(n=100, n_emg=0)
    t = np.arange(100) * 0.001
    back = read_trial(rewrite(write_trial(tmp_path / "m.mcap", _with(tr, t_s=t)),
                              tmp_path / "old2.mcap", drop))
    np.testing.assert_array_equal(back.t_s, np.rint(t * 1e9).astype(np.int64) / 1e9)
    assert np.max(np.abs(back.t_s - t)) < 1e-15


def test_t_s_disagreeing_with_its_stamp_raises(tmp_path: Path, rec: Path) -> None:
    p = rewrite(rec, tmp_path / "skew.mcap",
                edit_json("/emg/raw", 4, lambda d: d["t_s"].__setitem__(1, d["t_s"][1] + 2e-9)))
    with pytest.raises(RecordingError, match=r"skew\.mcap: /emg/raw message 4: field 't_s'"):
        read_trial(p)


def test_log_times_stamps_and_header(rec: Path, trial: Trial) -> None:
    per_topic: dict[str, list[Any]] = defaultdict(list)
    with open(rec, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        for _, ch, m in reader.iter_messages(log_time_order=False):
            per_topic[ch.topic].append(m)
    assert header.profile == "" and header.library == f"reflexd {reflexd.__version__}"
    (demo,) = per_topic["/demo/trial"]
    assert demo.log_time == demo.publish_time == T0_NS
    assert schemas.stamp_from_json(json.loads(demo.data)["t0"]) == T0_NS
    expect = [T0_NS + int(x) for x in np.rint(trial.t_s * 1e9)]
    arm = per_topic["/arm/state"]
    assert [m.log_time for m in arm] == expect
    assert [m.publish_time for m in arm] == expect
    assert [schemas.stamp_from_json(json.loads(m.data)["stamp"]) for m in arm] == expect
    emg = per_topic["/emg/raw"]
    assert len(emg) == 150  # batches of 2, as the armband delivers them
    stamps = [schemas.stamp_from_json(s) for m in emg for s in json.loads(m.data)["stamps"]]
    assert stamps == [T0_NS + int(x) for x in np.rint(trial.emg_t_s * 1e9)]
    assert [m.log_time for m in emg] == stamps[::2]


def test_metadata_record_holds_versions(rec: Path) -> None:
    with open(rec, "rb") as f:
        md = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    r = md["reflexd"]
    assert r["format"] == str(RECORDING_FORMAT) == "1"
    assert r["kind"] == "demonstration"
    assert r["reflexd"] == reflexd.__version__ and r["numpy"] == np.__version__
    assert r["python"].count(".") == 2 and r["mcap"][0].isdigit()


# ------------------------------------------------------------- schemas

_KEYWORDS = {"$schema", "title", "description", "type", "properties", "required", "items",
             "minItems", "maxItems", "minimum", "maximum", "exclusiveMinimum",
             "additionalProperties", "enum", "oneOf"}
_TYPES: dict[str, Callable[[Any], bool]] = {
    "object": lambda v: type(v) is dict, "array": lambda v: type(v) is list,
    "number": lambda v: type(v) in (int, float), "integer": lambda v: type(v) is int,
    "string": lambda v: type(v) is str, "boolean": lambda v: type(v) is bool,
    "null": lambda v: v is None}


def violations(schema: dict[str, Any], v: Any, at: str = "$") -> list[str]:
    """The subset of JSON Schema that reflexd's schemas use, checked by hand."""
    if "oneOf" in schema:
        ok = sum(not violations(s, v, at) for s in schema["oneOf"])
        return [] if ok == 1 else [f"{at}: matches {ok} of oneOf"]
    if "enum" in schema and v not in schema["enum"]:
        return [f"{at}: {v!r} not in enum"]
    t = schema.get("type")
    if t is not None and not _TYPES[t](v):
        return [f"{at}: not {t}"]
    out = []
    if t == "object":
        props = schema.get("properties", {})
        out += [f"{at}: missing {k}" for k in schema.get("required", []) if k not in v]
        extra = schema.get("additionalProperties", True)
        for k, x in v.items():
            if k in props:
                out += violations(props[k], x, f"{at}.{k}")
            elif extra is False:
                out.append(f"{at}: unexpected {k}")
            elif isinstance(extra, dict):
                out += violations(extra, x, f"{at}.{k}")
    elif t == "array":
        if not schema.get("minItems", 0) <= len(v) <= schema.get("maxItems", len(v)):
            out.append(f"{at}: length {len(v)}")
        for i, x in enumerate(v):
            out += violations(schema.get("items", {}), x, f"{at}[{i}]")
    elif t in ("number", "integer"):
        if v < schema.get("minimum", v) or v > schema.get("maximum", v):
            out.append(f"{at}: {v} out of range")
        if "exclusiveMinimum" in schema and not v > schema["exclusiveMinimum"]:
            out.append(f"{at}: {v} not > {schema['exclusiveMinimum']}")
    return out


def _keywords(schema: Any) -> set[str]:
    if not isinstance(schema, dict):
        return set()
    out = set(schema)
    for k, v in schema.items():
        if k == "properties":
            for s in v.values():
                out |= _keywords(s)
        elif k in ("items", "additionalProperties"):
            out |= _keywords(v)
        elif k == "oneOf":
            for s in v:
                out |= _keywords(s)
    return out


def test_schemas_are_json_schema_objects() -> None:
    for topic in ("/arm/state", "/emg/raw", "/demo/trial"):
        name, s = schemas.CHANNELS[topic]
        assert s["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        assert s["type"] == "object" and s["title"] == name and name.startswith("reflexd.")
        assert set(s["required"]) <= set(s["properties"])
        assert _keywords(s) <= _KEYWORDS, _keywords(s) - _KEYWORDS
        assert json.loads(schemas.schema_data(topic)) == s
    assert schemas.SCHEMA_ENCODING == "jsonschema" and schemas.MESSAGE_ENCODING == "json"


def test_every_written_message_validates_against_its_schema(rec: Path) -> None:
    counts: dict[str, int] = defaultdict(int)
    with open(rec, "rb") as f:
        for sch, ch, m in make_reader(f).iter_messages():
            assert (sch.encoding, ch.message_encoding) == ("jsonschema", "json")
            assert sch.name == schemas.CHANNELS[ch.topic][0]
            assert violations(json.loads(sch.data), json.loads(m.data)) == [], ch.topic
            counts[ch.topic] += 1
    assert counts == {"/demo/trial": 1, "/arm/state": 1500, "/emg/raw": 150}


def test_validator_catches_bad_messages() -> None:
    arm = schemas.CHANNELS["/arm/state"][1]
    good = {"stamp": {"sec": 1, "nsec": 2}, "q_rad": [0.0, 1, 2.0], "qd_rad_s": [0, 0, 0],
            "gimbal_rad": [0, 0, 0], "buttons": 1, "p_board_tool_m": [0, 0, 0]}
    assert violations(arm, good) == []
    assert violations(arm, {**good, "q_rad": [0.0, 1.0]})
    assert violations(arm, {k: v for k, v in good.items() if k != "buttons"})
    assert violations(arm, {**good, "stamp": {"sec": 1, "nsec": 10**9}})
    emg = schemas.CHANNELS["/emg/raw"][1]
    assert violations(emg, {"stamps": [{"sec": 0, "nsec": 0}], "samples": [128] * 8, "lost": 0})
    demo = schemas.CHANNELS["/demo/trial"][1]
    assert violations(demo["properties"]["obstacle"], {"p_board_m": [0, 0], "height_m": 0,
                                                       "size_m": 0.02})
    assert violations(demo["properties"]["label"], {"kind": "odd"})


def _foxglove_problems(schema: dict[str, Any], at: str) -> list[str]:
    """What Foxglove's JSON Schema -> datatypes conversion rejects (mcap-support parseJsonSchema):
    objects without ``properties``, properties without a single scalar/object/array ``type``,
    arrays of arrays, and ``oneOf`` other than numeric enums."""
    if schema.get("type") != "object" or not isinstance(schema.get("properties"), dict):
        return [f"{at}: object without properties"]
    out = []
    for name, f in schema["properties"].items():
        where = f"{at}.{name}"
        if "oneOf" in f:
            out.append(f"{where}: oneOf")
        elif f.get("type") == "object":
            out += _foxglove_problems(f, where)
        elif f.get("type") == "array":
            item = f.get("items", {})
            if item.get("type") == "object":
                out += _foxglove_problems(item, where + "[]")
            elif item.get("type") not in ("boolean", "string", "number", "integer"):
                out.append(f"{where}: array items of type {item.get('type')!r}")
        elif f.get("type") not in ("boolean", "string", "number", "integer"):
            out.append(f"{where}: type {f.get('type')!r}")
    return out


def test_schemas_are_displayable_by_foxglove() -> None:
    for topic, (name, s) in schemas.CHANNELS.items():
        assert _foxglove_problems(s, name) == [], topic
    bad = {"type": "object", "properties": {"a": {"type": "array", "items": {"type": "array"}},
                                            "b": {"enum": [1]}, "c": {"type": "object"}}}
    assert len(_foxglove_problems(bad, "x")) == 3


def test_stamps_split_exactly() -> None:
    for ns in (0, 1, 999_999_999, 10**9, T0_NS, -1, -(10**9) - 5, 2**63 - 1):
        d = schemas.stamp_to_json(ns)
        assert 0 <= d["nsec"] < 10**9 and schemas.stamp_from_json(d) == ns
    assert schemas.stamp_to_json(-1) == {"sec": -1, "nsec": 999_999_999}
    for bad in ({"sec": 1}, {"sec": 1, "nsec": 10**9}, {"sec": True, "nsec": 0},
                {"sec": 1.0, "nsec": 0}, [1, 2], None):
        with pytest.raises(ValueError):
            schemas.stamp_from_json(bad)


def test_registry_refuses_conflicts() -> None:
    s = {"type": "object", "properties": {}}
    schemas.register("/test/x", "test.X", s)
    try:
        schemas.register("/test/x", "test.X", s)  # idempotent
        assert "test.X" in schemas.known_schema_names()
        with pytest.raises(ValueError, match="/test/x"):
            schemas.register("/test/x", "test.Y", s)
        with pytest.raises(ValueError):
            schemas.register("/arm/state", "other.ArmState", s)
    finally:
        del schemas.CHANNELS["/test/x"]


# ------------------------------------------------------------- truncation

def _chunk_ends(path: Path) -> list[int]:
    """Byte offsets just after each Chunk record."""
    buf = io.BytesIO(path.read_bytes())
    return [buf.tell() for r in StreamReader(buf, emit_chunks=True).records
            if type(r).__name__ == "Chunk"]


@pytest.mark.parametrize("where", ["50%", "80%", "footer", "summary"])
def test_truncated_file_reads_up_to_last_complete_chunk(
        tmp_path: Path, rec: Path, trial: Trial, where: str,
        caplog: pytest.LogCaptureFixture) -> None:
    data = rec.read_bytes()
    cut = {"50%": len(data) // 2, "80%": len(data) * 4 // 5,
           "footer": len(data) - 8 - 29,  # trailing magic and footer record gone
           "summary": _chunk_ends(rec)[-1] + 3}[where]
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(data[:cut])
    with caplog.at_level(logging.WARNING, logger="reflexd.daemon.recording.trials"):
        back = read_trial(bad)
    n, m = len(back.t_s), len(back.emg_t_s)
    assert_same(trial, back, n=n, n_emg=m)
    assert back.meta == {**trial.meta, "truncated": "true"}
    assert any("cut.mcap" in r.getMessage() and "truncated" in r.getMessage()
               for r in caplog.records)
    if where in ("50%", "80%"):
        assert 2 <= n < len(trial.t_s) and m < len(trial.emg_t_s)
        assert n > (0.3 if where == "50%" else 0.6) * len(trial.t_s)  # little is lost
    else:
        assert (n, m) == (len(trial.t_s), len(trial.emg_t_s))


def test_truncation_before_the_trial_message_raises(tmp_path: Path, rec: Path) -> None:
    data = rec.read_bytes()
    first = _chunk_ends(rec)[0]
    for cut in (9, 40, first - 1):
        bad = tmp_path / "early.mcap"
        bad.write_bytes(data[:cut])
        with pytest.raises(RecordingError, match=r"early\.mcap: .*truncated.*/demo/trial"):
            read_trial(bad)


def test_truncation_before_two_arm_samples_raises(tmp_path: Path, rec: Path) -> None:
    ends = _chunk_ends(rec)
    bad = tmp_path / "short.mcap"
    bad.write_bytes(rec.read_bytes()[:ends[1] - 1])  # only the /demo/trial chunk survives
    with pytest.raises(RecordingError, match=r"short\.mcap: .*truncated.*/arm/state.*2"):
        read_trial(bad)


# ------------------------------------------------------------- errors

def rewrite(src: Path, dst: Path, edit: Callable[[str, int, bytes], bytes | None] | None = None,
            metadata: dict[str, dict[str, str]] | None = None, repeat: str = "") -> Path:
    """Copy a recording message by message, letting ``edit`` change or drop (None) payloads;
    messages on topic ``repeat`` are written twice."""
    with open(src, "rb") as f:
        r = make_reader(f)
        md = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        msgs = list(r.iter_messages())
    seen: dict[str, int] = defaultdict(int)
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start()
        for name, d in (md if metadata is None else metadata).items():
            w.add_metadata(name, d)
        ids: dict[str, int] = {}
        for sch, ch, m in msgs:
            if ch.topic not in ids:
                sid = w.register_schema(sch.name, sch.encoding, sch.data)
                ids[ch.topic] = w.register_channel(ch.topic, ch.message_encoding, sid)
            i = seen[ch.topic]
            seen[ch.topic] += 1
            data = m.data if edit is None else edit(ch.topic, i, m.data)
            for _ in range(2 if ch.topic == repeat else int(data is not None)):
                w.add_message(ids[ch.topic], m.log_time, data, m.publish_time)
        w.finish()
    return dst


def edit_json(topic: str, index: int, fn: Callable[[dict[str, Any]], Any]
              ) -> Callable[[str, int, bytes], bytes]:
    def edit(t: str, i: int, data: bytes) -> bytes:
        if (t, i) != (topic, index):
            return data
        d = json.loads(data)
        out = fn(d)
        return out if isinstance(out, bytes) else json.dumps(d).encode()
    return edit


def test_rewrite_helper_preserves_a_good_recording(tmp_path: Path, rec: Path,
                                                   trial: Trial) -> None:
    assert_same(trial, read_trial(rewrite(rec, tmp_path / "copy.mcap")))


@pytest.mark.parametrize("content,match", [(b"", "empty"), (b"hello, not an mcap file", "magic"),
                                           (b"\x89MCA", "magic")])
def test_non_mcap_files_raise(tmp_path: Path, content: bytes, match: str) -> None:
    p = tmp_path / "junk.mcap"
    p.write_bytes(content)
    with pytest.raises(RecordingError, match=rf"junk\.mcap: .*{match}") as e:
        read_trial(p)
    assert e.value.path == p and match in e.value.reason


def test_missing_file_and_directory_raise(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"nope\.mcap: no such file"):
        read_trial(tmp_path / "nope.mcap")
    with pytest.raises(RecordingError, match="cannot read"):
        read_trial(tmp_path)


@pytest.mark.parametrize("name,schema,topic,match", [
    ("foreign", "foo.Bar", "/camera/info", r"foreign\.mcap: no /demo/trial message \(not a"),
    ("wrong", "x.Y", "/demo/trial",
     r"wrong\.mcap: channel /demo/trial .*'x\.Y'.*expected 'reflexd\.DemoTrial'"),
])
def test_an_mcap_without_a_demo_trial_of_its_schema_raises(tmp_path: Path, name: str, schema: str,
                                                           topic: str, match: str) -> None:
    """One JSON message on ``topic`` under the schema ``schema``: not a recording."""
    p = tmp_path / f"{name}.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(schema, "jsonschema", b'{"type":"object"}')
        cid = w.register_channel(topic, "json", sid)
        w.add_message(cid, 1, b'{"a":1}', 1)
        w.finish()
    with pytest.raises(RecordingError, match=match):
        read_trial(p)


def test_unknown_channel_in_a_recording_raises(tmp_path: Path, rec: Path) -> None:
    p = tmp_path / "extra.mcap"
    with open(rec, "rb") as f:
        msgs = list(make_reader(f).iter_messages())
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("reflexd", {"format": "1"})
        ids = {}
        for sch, ch, m in msgs:
            if ch.topic not in ids:
                ids[ch.topic] = w.register_channel(
                    ch.topic, "json", w.register_schema(sch.name, sch.encoding, sch.data))
            w.add_message(ids[ch.topic], m.log_time, m.data, m.publish_time)
        cid = w.register_channel("/lidar", "json", w.register_schema("acme.Scan", "jsonschema",
                                                                      b"{}"))
        w.add_message(cid, T0_NS, b"{}", T0_NS)
        w.finish()
    with pytest.raises(RecordingError, match=r"extra\.mcap: .*/lidar.*unknown schema 'acme\.Scan'"):
        read_trial(p)


@pytest.mark.parametrize("field,fn", [
    ("goal_board_m", lambda d: d.pop("goal_board_m")),
    ("trial_id", lambda d: d.pop("trial_id")),
    ("synthetic", lambda d: d.update(synthetic="yes")),
    ("start_board_m", lambda d: d.update(start_board_m=[0.0, 1.0])),
    ("label", lambda d: d["label"].update(direction="up")),
    ("obstacle", lambda d: d["obstacle"].update(height_m=-1.0)),
    ("size_m", lambda d: d["obstacle"].pop("size_m")),
    ("meta", lambda d: d["meta"].update(seed=3)),
    ("t0", lambda d: d.update(t0=5)),
])
def test_malformed_demo_trial_raises_naming_the_field(tmp_path: Path, rec: Path, field: str,
                                                      fn: Callable[[dict[str, Any]], Any]) -> None:
    p = rewrite(rec, tmp_path / "bad_demo.mcap", edit_json("/demo/trial", 0, fn))
    with pytest.raises(RecordingError, match=rf"bad_demo\.mcap: /demo/trial.*'{field}'"):
        read_trial(p)


@pytest.mark.parametrize("field,fn", [
    ("q_rad", lambda d: d.update(q_rad=[0.0, 1.0])),
    ("gimbal_rad", lambda d: d.update(gimbal_rad=[0.0, "1", 2.0])),
    ("qd_rad_s", lambda d: d.update(qd_rad_s=[0.0, True, 2.0])),
    ("p_board_tool_m", lambda d: d.pop("p_board_tool_m")),
    ("buttons", lambda d: d.update(buttons=1.5)),
    ("buttons", lambda d: d.update(buttons=-1)),
    ("stamp", lambda d: d.update(stamp={"sec": 1})),
    # valid JSON whose number overflows to inf: must be caught after parsing
    ("gimbal_rad", lambda d: json.dumps({**d, "gimbal_rad": "X"}).replace(
        '"X"', "[0.0, 1e999, 0.0]").encode()),
])
def test_malformed_arm_state_raises_naming_field_and_index(
        tmp_path: Path, rec: Path, field: str, fn: Callable[[dict[str, Any]], Any]) -> None:
    p = rewrite(rec, tmp_path / "bad_arm.mcap", edit_json("/arm/state", 7, fn))
    with pytest.raises(RecordingError,
                       match=rf"bad_arm\.mcap: /arm/state message 7: field '{field}'"):
        read_trial(p)


def test_nan_token_in_arm_state_raises(tmp_path: Path, rec: Path) -> None:
    def edit(t: str, i: int, data: bytes) -> bytes:
        if (t, i) == ("/arm/state", 3):
            d = json.loads(data)
            d["q_rad"][1] = float("nan")
            return json.dumps(d).encode()  # writes the non-standard token NaN
        return data
    p = rewrite(rec, tmp_path / "nan.mcap", edit)
    with pytest.raises(RecordingError, match=r"nan\.mcap: /arm/state message 3: .*non-finite"):
        read_trial(p)


@pytest.mark.parametrize("value", [128, -129, 10**30])
def test_emg_outside_int8_raises(tmp_path: Path, rec: Path, value: int) -> None:
    p = rewrite(rec, tmp_path / "loud.mcap",
                edit_json("/emg/raw", 5, lambda d: d["samples"].__setitem__(11, value)))
    with pytest.raises(RecordingError, match=r"loud\.mcap: /emg/raw message 5: .*int8"):
        read_trial(p)


@pytest.mark.parametrize("field,fn", [
    ("samples", lambda d: d["samples"].pop()),
    ("samples", lambda d: d["samples"].__setitem__(0, 1.0)),
    ("stamps", lambda d: d["stamps"][0].pop("nsec")),
    ("t_s", lambda d: d.update(t_s=[0.0])),
    ("lost", lambda d: d.update(lost=-1)),
])
def test_malformed_emg_batch_raises_naming_the_field(tmp_path: Path, rec: Path, field: str,
                                                     fn: Callable[[dict[str, Any]], Any]) -> None:
    p = rewrite(rec, tmp_path / "bad_emg.mcap", edit_json("/emg/raw", 9, fn))
    with pytest.raises(RecordingError, match=rf"bad_emg\.mcap: /emg/raw message 9: field '{field}'"):
        read_trial(p)


def test_two_trial_messages_raise(tmp_path: Path, rec: Path) -> None:
    with pytest.raises(RecordingError, match=r"two\.mcap: 2 /demo/trial messages"):
        read_trial(rewrite(rec, tmp_path / "two.mcap", repeat="/demo/trial"))


def test_too_few_arm_samples_raises(tmp_path: Path, rec: Path) -> None:
    p = rewrite(rec, tmp_path / "one.mcap",
                lambda t, i, d: None if t == "/arm/state" and i > 0 else d)
    with pytest.raises(RecordingError, match=r"one\.mcap: 1 /arm/state message.*at least 2"):
        read_trial(p)


def test_newer_format_and_missing_metadata_raise(tmp_path: Path, rec: Path) -> None:
    md = {"reflexd": {"format": str(RECORDING_FORMAT + 1), "kind": "demonstration"}}
    with pytest.raises(RecordingError, match=r"new\.mcap: .*format 2 is newer"):
        read_trial(rewrite(rec, tmp_path / "new.mcap", metadata=md))
    with pytest.raises(RecordingError, match=r"nomd\.mcap: no 'reflexd' metadata"):
        read_trial(rewrite(rec, tmp_path / "nomd.mcap", metadata={}))


def test_unwritable_trials_raise_before_creating_a_file(tmp_path: Path, trial: Trial) -> None:
    fields = {f: getattr(trial, f) for f in trial.__dataclass_fields__}
    q = trial.q_rad.copy()
    q[10, 1] = np.inf
    emg = trial.emg.astype(np.int16)
    emg[2, 2] = 300
    for name, bad in (("q_rad", {"q_rad": q}), ("emg", {"emg": emg}),
                      ("buttons", {"buttons": trial.buttons.astype(float)})):
        p = tmp_path / f"w_{name}.mcap"
        with pytest.raises(RecordingError, match=rf"w_{name}\.mcap: cannot write: {name}"):
            write_trial(p, Trial(**{**fields, **bad}))
        assert not p.exists()


def test_recording_error_is_a_picklable_value_error() -> None:
    e = RecordingError("demos/t03.mcap", "no /demo/trial message")
    assert isinstance(e, ValueError)
    assert str(e) == "demos/t03.mcap: no /demo/trial message"
    e2 = pickle.loads(pickle.dumps(e))
    assert (str(e2), e2.path, e2.reason) == (str(e), e.path, e.reason)


# ------------------------------------------------------------- sets of files

def test_find_and_read_recordings(tmp_path: Path) -> None:
    d = tmp_path / "demos"
    d.mkdir()
    b = write_trial(d / "b.mcap", make_trial(seed=2, n=20, n_emg=4))
    a = write_trial(d / "a.mcap", make_trial(seed=1, n=20, n_emg=4))
    (d / "notes.txt").write_text("not a recording")
    (d / "sub.mcap").mkdir()  # a directory named like a recording is not one
    assert find_recordings(d) == [a, b]
    assert find_recordings(str(d)) == [a, b]
    assert find_recordings([b, a]) == [b, a]
    assert find_recordings([d, b]) == [a, b, b]
    assert [t.trial_id for t in read_trials(d)] == ["t01", "t02"]
    assert [t.trial_id for t in read_trials([b])] == ["t02"]
    with pytest.raises(RecordingError, match="missing"):
        find_recordings([a, d / "missing"])


