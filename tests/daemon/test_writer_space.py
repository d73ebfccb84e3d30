"""The log on a full disk, under a free-space floor and with retention: the writer
finishes a valid, indexed file of what it had, says so, and never fills the disk.

The full disk is real where the test may mount a 512 KiB tmpfs (root), and is
also injected into the writer's file (``ENOSPC`` from its writes) so that the path
is tested wherever the suite runs.
"""

from __future__ import annotations

import errno
import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.reader import make_reader

from reflexd.daemon.config.root import Config
from reflexd.daemon.config.sections import SERVED_LOG_LIMITS
from reflexd.daemon.runlog import writer as writer_module
from reflexd.daemon.runlog.logger import Logger
from reflexd.daemon.runlog.writer import WriterConfig, log_files, reserve_path

sys.path.insert(0, str(Path(__file__).parent))
from test_logger import CONFIG, SKILL, T0_NS, log_tick, make_ticks, start  # noqa: E402


def read_whole(path: Path) -> tuple[list[str], dict[str, dict[str, str]]]:
    """Every message's topic through the seeking reader (summary, indexes), and the
    metadata; raises if the file is not a whole, indexed MCAP file."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, f"{path}: no summary or no chunk index"
        topics = [ch.topic for _, ch, _ in reader.iter_messages()]
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        assert summary.statistics is not None and summary.statistics.message_count == len(topics)
    return topics, meta


def mounted_tmpfs(where: Path, size: str, covered_by: str) -> Iterator[Path]:
    """A tmpfs of ``size`` at ``where`` (made), lazily unmounted afterwards; the test is
    skipped, naming the test that covers the same path without a mount, where mounting
    is not permitted (the fixtures' body)."""
    where.mkdir()
    out = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                         capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({out.stderr.strip() or out.returncode}); "
                    f"{covered_by} covers the same path")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


@pytest.fixture
def tiny_fs(tmp_path: Path) -> Iterator[Path]:
    """A 512 KiB tmpfs."""
    yield from mounted_tmpfs(tmp_path / "tiny", "512k", "test_an_injected_enospc_*")


def test_a_full_tmpfs_leaves_a_whole_indexed_log_and_says_disk_full(tiny_fs: Path) -> None:
    path = tiny_fs / "run.mcap"
    log = start(path, chunk_bytes=16 * 1024, block_when_full=True)
    n = 0
    for t in make_ticks(20_000):  # far more than 512 KiB of messages
        log_tick(log, t)
        n += 1
        if n % 500 == 0 and log.problem() is not None:
            break
    problem = log.problem()
    summary = log.close(timeout_s=30)
    assert problem is not None and "No space left" in problem
    assert summary is not None and summary.disk_full and summary.end_reason == "disk_full"
    assert "No space left" in summary.error and summary.discarded >= 0
    topics, meta = read_whole(path)
    assert len(topics) == summary.messages > 1000
    assert meta["reflexd.end"]["reason"] == "disk_full" and "No space" in meta["reflexd.end"]["error"]
    assert not reserve_path(path).exists()
    assert log.problem() == summary.error  # after close too


class _FillingFile:
    """A file that takes ``room`` bytes, then raises ENOSPC until the reserve is released,
    then takes ``after`` more bytes (the reserve's worth)."""

    def __init__(self, f, reserve, room: int, after: int) -> None:
        self.f, self.reserve, self.left, self.after = f, reserve, room, after
        self.name = f.name

    def write(self, data) -> int:
        if self.left <= 0:
            if self.reserve.held:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            self.left, self.after = self.after, 0
        n = min(len(data), self.left)
        if n == 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.left -= n
        return self.f.write(data[:n])

    def fileno(self) -> int:
        return self.f.fileno()

    def close(self) -> None:
        self.f.close()


def _sink(tmp_path: Path, **kw) -> writer_module._Sink:
    cfg = WriterConfig(path=str(tmp_path / "inj.mcap"), metadata={"config": CONFIG},
                       attachments={"skill.json": SKILL}, t0_ns=T0_NS, chunk_bytes=8 * 1024, **kw)
    return writer_module._Sink(cfg)


def test_an_injected_enospc_mid_chunk_still_finishes_a_valid_file(tmp_path: Path) -> None:
    sink = _sink(tmp_path)
    guard = sink._f
    assert guard is not None
    # the next chunk is cut in the middle of its write (a partial write, then ENOSPC)
    guard._f = _FillingFile(guard._f, sink._reserve, room=3000, after=1 << 20)
    msg = json.dumps({"x": list(range(40))}).encode()
    n = 0
    while sink.stopped is None and n < 10_000:
        sink.add(0, T0_NS + n, msg)
        n += 1
    assert sink.stopped is not None and "No space left" in sink.stopped
    for k in range(10):  # what comes after is discarded, counted
        sink.add(0, T0_NS + n + k, msg)
    assert sink.discarded == 10
    sink.close("close")
    topics, meta = read_whole(tmp_path / "inj.mcap")
    assert len(topics) == sink.messages == n
    assert meta["reflexd.end"]["reason"] == "disk_full"
    assert not reserve_path(tmp_path / "inj.mcap").exists()


def test_the_free_space_floor_stops_the_log_at_a_chunk_boundary(tmp_path: Path, monkeypatch) -> None:
    free = [10**9]
    monkeypatch.setattr(writer_module, "free_bytes", lambda folder: free[0])
    sink = _sink(tmp_path, min_free_bytes=500_000_000)
    msg = b'{"v": 1}'
    for k in range(2000):
        sink.add(0, T0_NS + k, msg)
    assert sink.stopped is None
    free[0] = 400_000_000
    k = 2000
    while sink.stopped is None and k < 10_000:
        sink.add(0, T0_NS + k, msg)
        k += 1
    assert sink.stopped is not None and "run.log_min_free_mb" in sink.stopped
    sink.close("close")
    topics, meta = read_whole(tmp_path / "inj.mcap")
    assert len(topics) == sink.messages and meta["reflexd.end"]["reason"] == "disk_full"


def test_a_log_below_the_floor_is_refused_at_start_and_creates_nothing(tmp_path: Path) -> None:
    path = tmp_path / "floor.mcap"
    with pytest.raises(OSError, match="run.log_min_free_mb") as e:
        Logger.start(path, CONFIG, {}, {}, min_free_bytes=1 << 62)
    assert e.value.errno == errno.ENOSPC
    assert list(tmp_path.iterdir()) == []


def test_retention_deletes_the_oldest_parts_never_the_live_one(tmp_path: Path) -> None:
    path = tmp_path / "ret.mcap"
    ticks = make_ticks(3000)
    log = start(path, rotate_bytes=40_000, chunk_bytes=8 * 1024, retain_bytes=130_000,
                block_when_full=True)
    for t in ticks:
        log_tick(log, t)
    summary = log.close(timeout_s=30)
    assert summary is not None and summary.deleted
    kept = log_files(path)
    assert str(path) in summary.deleted and not path.exists()  # the first part went first
    assert [str(q) for q in kept] == [f for f in summary.files if f not in summary.deleted]
    assert kept[-1] == Path(summary.files[-1])  # the live part is kept
    sizes = [q.stat().st_size for q in kept]
    assert sum(sizes[:-1]) <= 130_000  # what was kept when the live part began
    for q in kept:
        read_whole(q)


def test_a_served_run_rotates_retains_and_keeps_a_floor_by_default() -> None:
    run = Config().run
    served, single = run.log_limits(True), run.log_limits(False)
    assert served == SERVED_LOG_LIMITS
    assert (served.rotate_bytes, served.rotate_s, served.retain_bytes, served.min_free_bytes) == \
        (256_000_000, 3600.0, 10_000_000_000, 500_000_000)
    assert (single.rotate_bytes, single.rotate_s, single.retain_bytes, single.min_free_bytes) == \
        (None, None, None, None)
    # a key set wins; 0 turns a limit off even when serving
    cfg = Config().with_overrides(**{"run.log_rotate_mb": 0, "run.log_retain_mb": 50.0})
    got = cfg.run.log_limits(True)
    assert got.rotate_bytes is None and got.retain_bytes == 50_000_000 and got.rotate_s == 3600.0


@pytest.fixture
def small_fs(tmp_path: Path) -> Iterator[Path]:
    """A 1 MiB tmpfs (a run's log also carries its skill file)."""
    yield from mounted_tmpfs(tmp_path / "small", "1m", "test_a_required_log_that_stops_*")


@pytest.fixture(scope="module")
def skill_file(tmp_path_factory, learned_skill) -> Path:
    from reflexd.skills.skillfile import save_skill

    return save_skill(learned_skill, tmp_path_factory.mktemp("space") / "skill.json")


RUN = ["--start", "4,6,0.5", "--goal", "18,4,0.5", "--unit", "cm", "--emg", "none", "--no-socket"]


def test_a_run_whose_disk_fills_stops_its_task_and_exits_3(small_fs, skill_file, tmp_path, capsys):
    from reflexd.daemon.cli.commands import EXIT_LOG_INCOMPLETE, main

    conf = tmp_path / "req.toml"
    conf.write_text("[run]\nlog_required = true\n")
    log = small_fs / "run.mcap"
    rc = main(["run", "--config", str(conf), "--skill", str(skill_file), *RUN, "--log", str(log),
               "--duration-s", "60"])
    captured = capsys.readouterr()
    assert rc == EXIT_LOG_INCOMPLETE == 3, captured.err
    assert "the log stopped" in captured.out and "No space left" in captured.out
    assert "reflexd: error: the log stopped before the run's end" in captured.err
    topics, meta = read_whole(log)
    assert meta["reflexd.end"]["reason"] == "disk_full" and "/arm/state" in topics
    m = re.search(r"\((\d+) ticks", captured.out)
    assert m is not None and int(m.group(1)) < 60_000  # stopped long before the duration


def test_a_required_log_that_stops_stops_the_task(skill_file, tmp_path, monkeypatch, capsys):
    """The run's policy, without a full disk: the logger reports a problem mid-run."""
    from reflexd.daemon.cli.commands import main

    calls = [0]
    real = Logger.problem

    def problem(self):
        calls[0] += 1
        return "No space left on device (injected)" if calls[0] > 3 else real(self)

    monkeypatch.setattr(Logger, "problem", problem)
    conf = tmp_path / "req.toml"
    conf.write_text("[run]\nlog_required = true\n")
    log = tmp_path / "run.mcap"
    rc = main(["run", "--config", str(conf), "--skill", str(skill_file), *RUN, "--log", str(log)])
    out = capsys.readouterr().out
    assert rc == 3
    # stopped within the check interval (100 ticks) of the 4th check, long before the task's end
    assert "run ended in IDLE: the log stopped: No space left on device (injected)" in out
    m = re.search(r"\((\d+) ticks", out)
    assert m is not None and int(m.group(1)) < 1000
