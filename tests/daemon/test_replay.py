"""Replay: the replay backends, the run-log reader and ``reflexd replay``.

Two kinds of regression log. The logs that must replay bit-identically are
made where they are checked: a session fixture runs ``scripts/make_test_logs.py``
into a temporary folder, and replaying each of those with its own skill must
give the same bits. The logs committed in ``tests/data/*.mcap`` (made by the
same script on another machine) check compatibility: they must still load and
replay, with the same tick counts and skill, within :data:`COMPAT_TOLERANCE_NM`.
Every log records the machine facts that decide the bits; a replay on a
machine whose facts match demands bit-identity, elsewhere the tolerance (and
says why): a subprocess under another OpenBLAS core and numpy dispatch shows
it. Also: a one-ulp change of a logged command is reported, a changed skill
differs and is reported, a cut file replays up to its last chunk, a foreign
file is refused by name.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from reflexd.daemon.cli.replay import register
from reflexd.daemon.config.root import parse_config
from reflexd.daemon.loop.replay import (
    CROSS_MACHINE_TOLERANCE_NM,
    ReplayResult,
    _replay_config,
    arm_model_for,
    replay_run,
)
from reflexd.daemon.loop.runner import Runner
from reflexd.daemon.runlog.machine import DECIDING_KEYS, ENV_KEY, differences, machine_facts
from reflexd.daemon.runlog.read import ReplayLogError, RunLog, load_run_log
from reflexd.daemon.runlog.schemas import ARM_COMMAND_TOPIC
from reflexd.drivers.errors import CommandRejected, NotOpen
from reflexd.drivers.replay import ArmTrack, EmgTrack, ReplayArm, ReplayEmg, ReplayExhausted
from reflexd.drivers.touch.model import TouchModel

DATA = Path(__file__).parents[1] / "data"
LOGS = sorted(DATA.glob("*.mcap"))
NAMES = [p.name for p in LOGS]
RECIPE = Path(__file__).parents[2] / "scripts" / "make_test_logs.py"

#: How far a committed log's replayed commands may be from its logged ones, N m:
#: the replay's own cross-machine tolerance. numpy/OpenBLAS pick other kernels
#: on other CPUs, whose results differ in the last bits and grow through the
#: closed loop: measured between an Intel CPU with AVX-512 and an AMD EPYC, at
#: most 1.4e-13 N m on commands of up to 0.08 N m. A committed log records the
#: machine facts of where it was made (older ones record none); where they match
#: the replay's own, it is bit-identical.
COMPAT_TOLERANCE_NM = CROSS_MACHINE_TOLERANCE_NM
assert COMPAT_TOLERANCE_NM == 1e-9


def cli(argv: list[str]) -> int:
    """``reflexd replay ...`` through its own parser (as the CLI registers it)."""
    p = argparse.ArgumentParser(prog="reflexd")
    register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(argv)
    return args.func(args)


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


@pytest.fixture(scope="session")
def fresh_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The regression logs recorded on this machine: ``scripts/make_test_logs.py
    --out DIR`` in a subprocess (single-threaded OpenBLAS, as the logs are
    meant to be made); file name -> path. About 5 s."""
    out = tmp_path_factory.mktemp("fresh-logs")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(RECIPE), "--out", str(out)], env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"{RECIPE.name} failed:\n{proc.stdout}\n{proc.stderr}"
    return {p.name: p for p in sorted(out.glob("*.mcap"))}


def test_the_regression_logs_are_there_and_small() -> None:
    assert len(LOGS) >= 3
    for p in LOGS:
        assert p.stat().st_size < 300_000, p


#: The settings that act only on a realtime run (scheduling, pinning, idle CPUs,
#: pacing): in these lockstep logs they act on nothing, and their defaults may change
#: (``run.realtime_cpu`` became "auto") without the logs' meaning changing.
_REALTIME_ONLY = {"run.realtime_fifo_priority": None, "run.realtime_cpu": None, "run.lock_memory": False,
                  "run.idle_poll": False, "run.pacing": "sleep", "run.spin_margin_us": 0.0}


def _recipe(log) -> object:
    """A log's config without the paths that depend on where and by whom it was written
    (the skill, the log, the state directory, the socket's default folder), and with
    the realtime-only settings of a lockstep log set alike (:data:`_REALTIME_ONLY`)."""
    cfg = parse_config(log.config_text)
    assert cfg.run.clock.value == "lockstep", "the regression logs are lockstep runs"
    return cfg.with_overrides(**{"run.skill": None, "run.log": None, "run.state_dir": None,
                                 "run.socket": "reflexd.sock", **_REALTIME_ONLY})


def test_the_recipe_makes_the_committed_kinds_of_log(fresh_logs: dict[str, Path]) -> None:
    # the same three runs: an ordinary one without EMG, a reactive one with EMG,
    # a fault from stale EMG, each as long as its committed counterpart
    assert sorted(fresh_logs) == NAMES
    for name in NAMES:
        fresh, old = load_run_log(fresh_logs[name]), load_run_log(DATA / name)
        assert fresh.ticks == old.ticks, name
        assert (len(fresh.emg) > 0) == (len(old.emg) > 0), name
        assert _recipe(fresh) == _recipe(old), name
    assert len(load_run_log(fresh_logs["ordinary_noemg.mcap"]).emg) == 0


def _replayed_in_full(path: Path) -> tuple[RunLog, ReplayResult]:
    """The log at ``path`` and its replay, asserting that the log is complete and
    without notes and that the replay ran and compared every logged tick with
    the logged skill."""
    log = load_run_log(path)
    assert log.complete and not log.notes
    r = replay_run(path)
    assert r.skill_matches and r.ticks_match and not r.ran_out
    assert r.ticks_replayed == r.ticks_logged == log.ticks
    assert r.commands_compared == r.commands_logged == log.ticks
    return log, r


# ------------------------------------------------------------ bit-identity, on logs made here

@pytest.mark.parametrize("name", NAMES)
def test_each_log_replays_bit_identically(name: str, fresh_logs: dict[str, Path], capsys) -> None:
    path = fresh_logs[name]
    log, r = _replayed_in_full(path)
    # equality of the bits, not closeness
    assert np.array_equal(bits(r.commands_nm), bits(log.command_tau_nm))
    assert r.max_diff_nm == 0.0 and r.max_diff_tick == (None, None, None)
    assert r.facts_match and r.default_tolerance_nm == 0.0 and r.recorded_on == r.replayed_on
    assert cli(["replay", str(path), "--compare"]) == 0
    out = capsys.readouterr().out
    assert "max |tau_new - tau_logged| = 0.0 N m" in out and "bit-identical" in out
    assert "the machine facts match, so bit-identity is demanded" in out


def test_a_one_ulp_change_of_one_logged_command_is_different(
        fresh_logs: dict[str, Path], tmp_path: Path, capsys) -> None:
    src = fresh_logs["reactive_emg.mcap"]
    log = load_run_log(src)
    k = int(np.argmax(np.abs(log.command_tau_nm[:, 1])))  # a tick where joint 2 works
    tau = log.command_tau_nm[k, 1]
    nudged = np.nextafter(tau, np.inf)

    def nudge(topic: str, log_time: int, data: bytes) -> bytes:
        if topic != ARM_COMMAND_TOPIC or log_time != log.command_stamp_ns[k]:
            return data
        d = json.loads(data)
        assert d["tau_nm"][1] == tau
        d["tau_nm"][1] = float(nudged)
        return json.dumps(d).encode()

    dst = _copy_log(src, tmp_path / "nudged.mcap", edit=nudge)
    assert np.array_equal(bits(load_run_log(dst).arm.q_rad), bits(log.arm.q_rad))
    r = replay_run(dst)
    assert r.skill_matches and r.ticks_match
    assert r.max_diff_nm == nudged - tau > 0.0 and r.max_diff_tick == (None, k, None)
    assert not r.identical() and r.identical(COMPAT_TOLERANCE_NM)
    # the report gives the difference and does not claim bit-identity ...
    assert cli(["replay", str(dst), "--compare"]) == 1  # the facts match: the bits must too
    out = capsys.readouterr().out
    assert f"= {r.max_diff_nm!r} N m" in out and "DIFFERENT" in out and "bit-identical" not in out
    assert "the machine facts match: bit-identity was due" in out
    # ... and passes a tolerance above it, saying which
    assert cli(["replay", str(dst), "--compare", "--tolerance", repr(COMPAT_TOLERANCE_NM)]) == 0
    out = capsys.readouterr().out
    assert f"within {COMPAT_TOLERANCE_NM!r} N m" in out and "bit-identical" not in out


def test_the_emg_input_is_replayed_at_the_ticks_that_received_it(fresh_logs: dict[str, Path]) -> None:
    # Delivering each batch one tick late changes the torque: the EMG path is exercised,
    # and delivery by the batches' own (earlier) sample stamps would not be bit-identical.
    path = fresh_logs["reactive_emg.mcap"]
    log = load_run_log(path)
    assert len(log.emg) > 50 and np.all(log.emg.due_ns >= 0)
    cfg = parse_config(log.config_text)
    model, limits = arm_model_for(cfg, path)
    with tempfile.TemporaryDirectory() as tmp:
        skill = Path(tmp) / "skill.json"
        skill.write_bytes(log.attachments["skill.json"])
        run_cfg = _replay_config(cfg, skill, Path(tmp) / "state")
        out = []
        for shift_ns in (0, int(cfg.run.period_s * 1e9)):
            arm = ReplayArm(log.arm, model=model, limits=limits, period_s=cfg.run.period_s)
            emg = ReplayEmg(dataclasses.replace(log.emg, due_ns=log.emg.due_ns + shift_ns))
            Runner(run_cfg, serve_socket=False, arm=arm, emg=emg).run()
            out.append(arm.commands.copy())
    assert np.array_equal(bits(out[0]), bits(log.command_tau_nm))
    assert np.max(np.abs(out[1] - log.command_tau_nm)) > 0.0


# ------------------------------------------------------------ compatibility, on the committed logs

@pytest.mark.parametrize("path", LOGS, ids=lambda p: p.name)
def test_each_committed_log_replays_within_the_tolerance(path: Path, capsys) -> None:
    log, r = _replayed_in_full(path)
    assert r.max_diff_nm <= COMPAT_TOLERANCE_NM and r.identical(COMPAT_TOLERANCE_NM)
    assert cli(["replay", str(path), "--compare", "--tolerance", repr(COMPAT_TOLERANCE_NM)]) == 0
    out = capsys.readouterr().out
    assert f"within {COMPAT_TOLERANCE_NM!r} N m" in out and "bit-identical" not in out
    # without --tolerance too, on any CPU
    assert cli(["replay", str(path), "--compare"]) == 0
    out = capsys.readouterr().out
    assert "DIFFERENT" not in out
    if r.facts_match:  # replayed where it was made: bit-identical
        assert r.max_diff_nm == 0.0
        return
    # elsewhere the replay cannot demand bit-identity; it compares within the tolerance and says why
    assert r.default_tolerance_nm == COMPAT_TOLERANCE_NM
    assert f"= {r.max_diff_nm!r} N m" in out and f"within {COMPAT_TOLERANCE_NM!r} N m" in out
    if not any(k in log.metadata for k in DECIDING_KEYS):
        assert "recorded on a machine the log does not describe, replayed on " in out
        assert "the log records no machine facts" in out


def test_each_log_records_the_machine_facts(fresh_logs: dict[str, Path]) -> None:
    here = machine_facts()
    for name, path in fresh_logs.items():
        md = load_run_log(path).metadata
        for key in DECIDING_KEYS:
            assert md.get(key), (name, key)
        # the recipe ran here, in a subprocess of the same environment
        assert {k: md[k] for k in here if k != ENV_KEY} == {k: v for k, v in here.items() if k != ENV_KEY}
        assert "OPENBLAS_NUM_THREADS=1" in md[ENV_KEY]
    assert here["machine.blas_core"] != "unknown" and here["machine.numpy_simd"] != "unknown"
    assert here["machine.cpu_model"] != "unknown"


def test_machine_fact_differences_name_what_differs() -> None:
    here = {k: "x" for k in DECIDING_KEYS}
    assert differences(here, dict(here)) == []
    assert differences(here | {"machine.blas_core": "Haswell"}, here | {"machine.blas_core": "Zen"}) == [
        "blas_core: Haswell -> Zen"]
    # unknown on both sides is no match, nor is a fact one side lacks
    assert differences(here | {"machine.cpu_model": "unknown"}, here | {"machine.cpu_model": "unknown"})
    missing = dict(here)
    del missing["machine.numpy_simd"]
    assert differences(missing, here) == ["numpy_simd: (not recorded) -> x"]


def _other_kernels() -> dict[str, str]:
    """Environment that makes a fresh interpreter run other kernels than this one:
    another OpenBLAS core and numpy without the SIMD targets it dispatches to here
    (only targets this CPU has can be turned off)."""
    import platform

    if platform.machine() not in ("x86_64", "AMD64"):
        pytest.skip("the OpenBLAS core names forced here are x86's")
    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:  # numpy 1.x
        from numpy.core import _multiarray_umath as umath
    core = machine_facts()["machine.blas_core"]
    env = {"OPENBLAS_CORETYPE": "Prescott" if core == "Sandybridge" else "Sandybridge"}
    enabled = [d for d in umath.__cpu_dispatch__ if umath.__cpu_features__.get(d)]
    if enabled:
        env["NPY_DISABLE_CPU_FEATURES"] = " ".join(enabled)
    return env


@pytest.mark.parametrize("kind", ["fresh", "committed"])
def test_a_replay_under_other_kernels_passes_within_the_tolerance_and_says_why(
        kind: str, fresh_logs: dict[str, Path]) -> None:
    path = fresh_logs["reactive_emg.mcap"] if kind == "fresh" else DATA / "reactive_emg.mcap"
    here = machine_facts()
    other = _other_kernels()
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", **other}
    proc = subprocess.run([sys.executable, "-m", "reflexd.daemon.cli.commands", "replay", str(path),
                           "--compare"], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert f"within {COMPAT_TOLERANCE_NM!r} N m" in out and "DIFFERENT" not in out
    assert "bit-identical" not in out.split("max |tau_new")[-1]
    if kind == "committed":
        if not any(k in load_run_log(path).metadata for k in DECIDING_KEYS):
            assert "the log records no machine facts" in out
        return
    # the report names both machines and each fact that differs
    assert f"recorded on {here['machine.cpu_model']} ({here['machine.cpu_vendor']}; OpenBLAS core " \
           f"{here['machine.blas_core']}," in out
    assert f"blas_core: {here['machine.blas_core']} -> " in out
    if "NPY_DISABLE_CPU_FEATURES" in other:
        assert f"numpy_simd: {here['machine.numpy_simd']} -> " in out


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


def test_a_cut_log_replays_up_to_its_last_chunk(fresh_logs: dict[str, Path], tmp_path: Path,
                                               capsys) -> None:
    src = fresh_logs["reactive_emg.mcap"]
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


def _copy_log(src: Path, dst: Path, *, attachments: bool = True,
              edit: Callable[[str, int, bytes], bytes] | None = None) -> Path:
    """Copy the run log ``src`` to ``dst`` through mcap's reader and writer: its
    metadata, its attachments (unless ``attachments`` is False) and its messages
    in file order, each message's data passed through ``edit(topic, log_time_ns,
    data)`` when given. Returns ``dst``."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start()
        for m in r.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        if attachments:
            for a in r.iter_attachments():
                w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        ids: dict[int, int] = {}
        for sch, ch, msg in r.iter_messages(log_time_order=False):
            if ch.id not in ids:
                sid = w.register_schema(sch.name, sch.encoding, sch.data)
                ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid)
            data = msg.data if edit is None else edit(ch.topic, msg.log_time, msg.data)
            w.add_message(ids[ch.id], msg.log_time, data, msg.publish_time, msg.sequence)
        w.finish()
    return dst


def test_a_log_without_its_skill_needs_skill(fresh_logs: dict[str, Path], tmp_path: Path) -> None:
    src = fresh_logs["ordinary_noemg.mcap"]
    dst = _copy_log(src, tmp_path / "noskill.mcap", attachments=False)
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
        Runner(_replay_config(cfg, skill, tmp_path / "state"), serve_socket=False,
               emg=ReplayEmg(EmgTrack.empty()))
