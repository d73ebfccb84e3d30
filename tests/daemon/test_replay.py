"""Replay: the replay backends, the run-log reader and ``reflexd replay``.

The regression suite is ``tests/data/*.mcap`` (recorded from the simulation by
``scripts/make_test_logs.py``): replaying each with its own skill must give
bit-identical commands. Also: a changed skill differs and is reported, a cut
file replays up to its last chunk, a foreign file is refused by name.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from reflexd.daemon.config.root import parse_config
from reflexd.daemon.loop.replay import _replay_config, arm_model_for, register, replay_run
from reflexd.daemon.runlog.read import ReplayLogError, load_run_log
from reflexd.daemon.loop.runner import Runner
from reflexd.drivers.errors import CommandRejected, NotOpen
from reflexd.drivers.replay import ArmTrack, EmgTrack, ReplayArm, ReplayEmg, ReplayExhausted
from reflexd.drivers.touch.model import TouchModel

DATA = Path(__file__).parents[1] / "data"
LOGS = sorted(DATA.glob("*.mcap"))


def cli(argv: list[str]) -> int:
    """``reflexd replay ...`` through its own parser (as the CLI registers it)."""
    p = argparse.ArgumentParser(prog="reflexd")
    register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(argv)
    return args.func(args)


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


def test_the_regression_logs_are_there_and_small() -> None:
    assert len(LOGS) >= 3
    for p in LOGS:
        assert p.stat().st_size < 300_000, p


# ------------------------------------------------------------ the regression suite

@pytest.mark.parametrize("path", LOGS, ids=lambda p: p.name)
def test_each_log_replays_bit_identically(path: Path, capsys) -> None:
    log = load_run_log(path)
    assert log.complete and not log.notes
    r = replay_run(path)
    assert r.skill_matches and r.ticks_match and not r.ran_out
    assert r.ticks_replayed == r.ticks_logged == log.ticks
    assert r.commands_compared == r.commands_logged == log.ticks
    # equality of the bits, not closeness
    assert np.array_equal(bits(r.commands_nm), bits(log.command_tau_nm))
    assert r.max_diff_nm == 0.0 and r.max_diff_tick == (None, None, None)
    assert cli(["replay", str(path), "--compare"]) == 0
    out = capsys.readouterr().out
    assert "max |tau_new - tau_logged| = 0.0 N m" in out and "bit-identical" in out


def test_the_emg_input_is_replayed_at_the_ticks_that_received_it() -> None:
    # Delivering each batch one tick late changes the torque: the EMG path is exercised,
    # and delivery by the batches' own (earlier) sample stamps would not be bit-identical.
    path = DATA / "reactive_emg.mcap"
    log = load_run_log(path)
    assert len(log.emg) > 50 and np.all(log.emg.due_ns >= 0)
    cfg = parse_config(log.config_text)
    model, limits = arm_model_for(cfg, path)
    with tempfile.TemporaryDirectory() as tmp:
        skill = Path(tmp) / "skill.json"
        skill.write_bytes(log.attachments["skill.json"])
        run_cfg = _replay_config(cfg, skill)
        out = []
        for shift_ns in (0, int(cfg.run.period_s * 1e9)):
            arm = ReplayArm(log.arm, model=model, limits=limits, period_s=cfg.run.period_s)
            emg = ReplayEmg(dataclasses.replace(log.emg, due_ns=log.emg.due_ns + shift_ns))
            Runner(run_cfg, serve_socket=False, arm=arm, emg=emg).run()
            out.append(arm.commands.copy())
    assert np.array_equal(bits(out[0]), bits(log.command_tau_nm))
    assert np.max(np.abs(out[1] - log.command_tau_nm)) > 0.0


def test_a_changed_skill_differs_and_the_hash_mismatch_is_reported(tmp_path: Path, capsys) -> None:
    path = DATA / "reactive_emg.mcap"
    d = json.loads(load_run_log(path).attachments["skill.json"])
    d["ordinary"]["weights"][0][0] += 1.0  # one weight of the ordinary DMP
    changed = tmp_path / "changed.json"
    changed.write_text(json.dumps(d))
    assert cli(["replay", str(path), "--compare", "--skill", str(changed)]) == 1
    cap = capsys.readouterr()
    assert "skill hash mismatch" in cap.err and "skill mismatch" in cap.out
    assert "DIFFERENT" in cap.out
    r = replay_run(path, skill=changed)
    assert not r.skill_matches and r.max_diff_nm > 0.0 and not r.identical()
    assert any(k is not None for k in r.max_diff_tick)
    # a tolerance above the difference accepts it (the hash is still reported)
    assert cli(["replay", str(path), "--compare", "--skill", str(changed),
                "--tolerance", repr(r.max_diff_nm * 2)]) == 0
    assert "skill hash mismatch" in capsys.readouterr().err


def test_without_compare_it_reports_and_exits_zero(capsys) -> None:
    assert cli(["replay", str(DATA / "fault_emg_stale.mcap")]) == 0
    out = capsys.readouterr().out
    assert "206 of 206 logged ticks" in out and "FAULT" in out and "max |" not in out


def test_a_negative_tolerance_is_refused(capsys) -> None:
    with pytest.raises(SystemExit):
        cli(["replay", str(LOGS[0]), "--compare", "--tolerance", "-1"])
    assert "--tolerance" in capsys.readouterr().err


# ------------------------------------------------------------ cut and foreign files

def _chunk_ends(data: bytes) -> list[int]:
    buf = io.BytesIO(data)
    return [buf.tell() for r in StreamReader(buf, emit_chunks=True).records if isinstance(r, Chunk)]


def test_a_cut_log_replays_up_to_its_last_chunk(tmp_path: Path, capsys) -> None:
    src = DATA / "reactive_emg.mcap"
    data = src.read_bytes()
    ends = _chunk_ends(data)
    assert len(ends) >= 2
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:(ends[-2] + ends[-1]) // 2])  # inside the last chunk
    full, part = load_run_log(src), load_run_log(cut)
    assert not part.complete and 0 < part.ticks < full.ticks
    assert np.array_equal(bits(part.arm.q_rad), bits(full.arm.q_rad[:part.ticks]))
    assert cli(["replay", str(cut), "--compare"]) == 0
    out = capsys.readouterr().out
    assert "cut off" in out and "last complete chunk" in out and str(cut) in out
    assert f"{part.ticks} of {part.ticks} logged ticks" in out and "bit-identical" in out
    r = replay_run(cut)
    assert r.ran_out and r.ticks_replayed == part.ticks and r.identical()


def test_a_log_cut_before_its_metadata_is_refused(tmp_path: Path) -> None:
    cut = tmp_path / "stub.mcap"
    cut.write_bytes((DATA / "ordinary_noemg.mcap").read_bytes()[:20])
    with pytest.raises(ReplayLogError, match=r"stub\.mcap: cut off"):
        replay_run(cut)


def _foreign(path: Path, metadata: dict[str, str] | None) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="someone else")
        if metadata is not None:
            w.add_metadata("reflexd", metadata)
        sid = w.register_schema("other.Pose", "jsonschema", b'{"type":"object"}')
        cid = w.register_channel("/pose", "json", sid)
        w.add_message(cid, 1, b'{"x":1}', 1)
        w.finish()
    return path


def test_a_foreign_mcap_is_refused_naming_the_file(tmp_path: Path) -> None:
    with pytest.raises(ReplayLogError, match=r"someone_elses\.mcap: not a reflexd run log"):
        cli(["replay", str(_foreign(tmp_path / "someone_elses.mcap", None)), "--compare"])
    with pytest.raises(ReplayLogError, match=r"recording\.mcap: not a reflexd run log "
                                             r"\(a demonstration recording"):
        replay_run(_foreign(tmp_path / "recording.mcap", {"format": "1"}))
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    with pytest.raises(ReplayLogError, match=r"notes\.mcap: not an MCAP file"):
        replay_run(text)
    with pytest.raises(ReplayLogError, match=r"missing\.mcap: cannot read"):
        replay_run(tmp_path / "missing.mcap")


def test_a_later_part_of_a_rotated_log_is_refused(tmp_path: Path) -> None:
    p = _foreign(tmp_path / "run_0001.mcap", {"format": "1", "kind": "run", "config": "", "part": "1"})
    with pytest.raises(ReplayLogError, match=r"run_0001\.mcap: part 1 of a rotated log"):
        load_run_log(p)


def test_a_log_without_its_skill_needs_skill(tmp_path: Path) -> None:
    # copy the log's records minus the attachment through mcap's reader/writer
    from mcap.reader import make_reader

    src = DATA / "ordinary_noemg.mcap"
    dst = tmp_path / "noskill.mcap"
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start()
        for m in r.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        ids: dict[int, int] = {}
        for sch, ch, msg in r.iter_messages(log_time_order=False):
            if ch.id not in ids:
                sid = w.register_schema(sch.name, sch.encoding, sch.data)
                ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid)
            w.add_message(ids[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()
    with pytest.raises(ReplayLogError, match=r"noskill\.mcap: the log has no skill attachment"):
        replay_run(dst)
    skill = tmp_path / "skill.json"
    skill.write_bytes(load_run_log(src).attachments["skill.json"])
    assert replay_run(dst, skill=skill).identical()


# ------------------------------------------------------------ the backends

def _track(n: int = 4) -> ArmTrack:
    k = np.arange(n, dtype=float)
    q = np.column_stack([0.1 * k, 0.2 + 0.0 * k, -0.3 + 0.01 * k])
    return ArmTrack(np.arange(n) * 1_000_000, q, q * 0.5, np.zeros((n, 3)), np.arange(n) % 2, q + 1)


def _arm(n: int = 4) -> ReplayArm:
    model = TouchModel()
    return ReplayArm(_track(n), model=model, limits=model.limits, period_s=0.001)


def test_replay_arm_steps_on_write_and_records_the_commands() -> None:
    arm = _arm(3)
    with pytest.raises(NotOpen):
        arm.read()
    with arm:
        s0 = arm.read()
        assert s0.stamp_ns == 0 and np.array_equal(arm.read().q_rad, s0.q_rad)  # same tick
        arm.write(np.array([0.01, -0.02, 0.0]))
        s1 = arm.read()
        assert s1.stamp_ns == 1_000_000 and s1.buttons == 1 and s1.q_rad[0] == 0.1
        big = np.array([1e3, 0.0, 0.0])
        with pytest.raises(CommandRejected):
            arm.write(big)  # refused at the boundary: zero is recorded, as a device would get
        arm.read()
        arm.write(np.zeros(3))
        assert arm.exhausted and arm.ticks == 3
        assert np.array_equal(arm.commands, [[0.01, -0.02, 0.0], [0, 0, 0], [0, 0, 0]])
        with pytest.raises(ReplayExhausted, match="3 samples"):
            arm.read()
        arm.write(np.zeros(3))
        assert arm.extra_writes == 1 and arm.ticks == 3
    arm.open()  # rewinds
    assert arm.ticks == 0 and arm.read().stamp_ns == 0
    arm.close()


def test_replay_arm_state_arrays_are_read_only_copies() -> None:
    q = np.zeros((2, 3))
    tr = ArmTrack(np.arange(2), q, q, q, np.zeros(2), q)
    q[0, 0] = 5.0
    assert tr.q_rad[0, 0] == 0.0 and not tr.q_rad.flags.writeable
    with pytest.raises(ValueError, match=r"ArmTrack.q_rad must have shape \(2, 3\)"):
        ArmTrack(np.arange(2), np.zeros((3, 3)), q, q, np.zeros(2), q)
    with pytest.raises(ValueError, match="must not decrease"):
        ArmTrack(np.array([2, 1]), q, q, q, np.zeros(2), q)


def _emg_track() -> EmgTrack:
    # three batches of 2, 2 and 4 samples, delivered at 3, 3 and 10 ms
    stamps = np.arange(8) * 5_000_000
    samples = (np.arange(64) % 100).astype(np.int8).reshape(8, 8)
    return EmgTrack(np.array([3, 3, 10]) * 1_000_000, np.array([0, 2, 4, 8]), stamps, samples,
                    np.array([0, 1, 0]))


def test_replay_emg_delivers_what_is_due_without_blocking() -> None:
    emg = ReplayEmg(_emg_track())
    with emg:
        assert len(emg.poll(0)) == 0 and len(emg.poll(2_999_999)) == 0
        b = emg.poll(3_000_000)  # both batches due at 3 ms, as one
        assert len(b) == 4 and b.lost == 1 and np.array_equal(b.stamp_ns, np.arange(4) * 5_000_000)
        assert len(emg.poll(3_000_000)) == 0 and len(emg.poll(9_000_000)) == 0
        b = emg.poll(50_000_000)
        assert len(b) == 4 and b.samples.dtype == np.int8 and b.lost == 0
        assert len(emg.poll(10**12)) == 0
        st = emg.status()
        assert st.connected and st.received_samples == 8 and st.lost_samples == 1
        assert st.last_sample_ns == 35_000_000
    assert not emg.status().connected
    emg.open()  # rewinds
    assert len(emg.poll(10**12)) == 8
    emg.close()


def test_emg_track_checks_its_arrays() -> None:
    tr = _emg_track()
    with pytest.raises(ValueError, match="bounds must rise from 0 to 8"):
        dataclasses.replace(tr, bounds=np.array([0, 2, 4, 7]))
    with pytest.raises(ValueError, match="due_ns must not decrease"):
        dataclasses.replace(tr, due_ns=np.array([3, 2, 10]))
    with pytest.raises(ValueError, match="int8"):
        dataclasses.replace(tr, samples=tr.samples.astype(np.int16))
    assert len(EmgTrack.empty()) == 0


def test_runner_refuses_an_emg_backend_for_a_run_without_emg(tmp_path: Path) -> None:
    log = load_run_log(DATA / "ordinary_noemg.mcap")
    cfg = parse_config(log.config_text)
    skill = tmp_path / "skill.json"
    skill.write_bytes(log.attachments["skill.json"])
    with pytest.raises(ValueError, match='run.emg is "none"'):
        Runner(_replay_config(cfg, skill), serve_socket=False, emg=ReplayEmg(EmgTrack.empty()))
