"""Where a run's log may go: an existing log is refused without --overwrite, an
input never replaced, a second run on one state directory stops before it touches
a file, and a run refused at start-up writes no log at all."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from reflexd.daemon.cli.commands import main
from reflexd.daemon.control.client import request
from reflexd.daemon.safety.instance import AlreadyRunning, InstanceLock
from reflexd.skills.skillfile import save_skill

TASK = ["--start", "4,6,0.5", "--goal", "18,4,0.5", "--unit", "cm"]


@pytest.fixture(scope="module")
def skill_path(tmp_path_factory, learned_skill) -> Path:
    return save_skill(learned_skill, tmp_path_factory.mktemp("targets") / "skill.json")


def run(skill_path: Path, *extra: str) -> int:
    return main(["run", "--skill", str(skill_path), *TASK, "--emg", "none", "--no-socket",
                 "--duration-s", "0.05", *extra])


def test_an_existing_log_is_refused_without_overwrite_and_left_intact(skill_path, tmp_path, capsys):
    log = tmp_path / "run.mcap"
    log.write_bytes(b"an earlier run's log")
    assert run(skill_path, "--log", str(log)) == 2
    err = capsys.readouterr().err
    assert str(log) in err and "--overwrite" in err
    assert log.read_bytes() == b"an earlier run's log"
    # --overwrite replaces it with this run's log
    assert run(skill_path, "--log", str(log), "--overwrite") == 0
    with open(log, "rb") as f:
        assert make_reader(f).get_summary() is not None


def test_a_rotated_part_of_an_earlier_log_is_refused_too(skill_path, tmp_path, capsys):
    log = tmp_path / "run.mcap"
    part = tmp_path / "run_0002.mcap"
    part.write_bytes(b"part two")
    assert run(skill_path, "--log", str(log)) == 2
    err = capsys.readouterr().err
    assert str(part) in err and "--overwrite" in err
    assert part.read_bytes() == b"part two" and not log.exists()


def test_the_skill_or_the_configuration_is_never_the_log_even_with_overwrite(skill_path, tmp_path, capsys):
    skill = tmp_path / "skill.json"
    skill.write_bytes(skill_path.read_bytes())
    before = skill.read_bytes()
    assert run(skill, "--log", str(skill), "--overwrite") == 2
    assert "input" in capsys.readouterr().err and skill.read_bytes() == before
    # the same file by another name (a symlink) is the same input
    link = tmp_path / "link.json"
    link.symlink_to(skill)
    assert run(skill, "--log", str(link), "--overwrite") == 2
    assert skill.read_bytes() == before
    conf = tmp_path / "run.toml"
    conf.write_text("[run]\nlock_memory = false\n")
    assert run(skill_path, "--config", str(conf), "--log", str(conf), "--overwrite") == 2
    assert "input" in capsys.readouterr().err
    assert conf.read_text() == "[run]\nlock_memory = false\n"


def test_the_instance_lock_excludes_a_second_holder_and_names_the_first(tmp_path):
    state = tmp_path / "state"
    with InstanceLock(state):
        with pytest.raises(AlreadyRunning, match=f"pid {os.getpid()}") as e:
            InstanceLock(state).acquire()
        assert str(state) in str(e.value) and "--state-dir" in str(e.value)
    with InstanceLock(state) as again:  # released: free again
        assert again.held
    # held by another process: named by its pid; released when it dies
    code = ("import sys, time; from reflexd.daemon.safety.instance import InstanceLock; "
            f"InstanceLock({str(state)!r}).acquire(); print('held', flush=True); time.sleep(60)")
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "held"
        with pytest.raises(AlreadyRunning, match=f"pid {child.pid}"):
            InstanceLock(state).acquire()
    finally:
        child.kill()
        child.wait()
    with InstanceLock(state):
        pass


def test_a_second_run_on_a_state_directory_stops_before_touching_the_live_log(skill_path, tmp_path,
                                                                             capsys):
    state, sock, log = tmp_path / "state", tmp_path / "serve.sock", tmp_path / "live.mcap"
    common = ["run", "--skill", str(skill_path), *TASK, "--emg", "none", "--clock", "realtime",
              "--state-dir", str(state), "--socket", str(sock), "--log", str(log)]
    conf = tmp_path / "rt.toml"
    conf.write_text('[run]\nrealtime_fifo_priority = "none"\nlock_memory = false\n')
    out: dict = {}
    th = threading.Thread(target=lambda: out.setdefault("rc", main([*common, "--config", str(conf),
                                                                    "--serve"])))
    th.start()
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and th.is_alive():
            try:
                if request(sock, "status").get("state") in ("RUNNING", "IDLE"):
                    break
            except Exception:  # not listening yet
                pass
            time.sleep(0.02)
        ino = log.stat().st_ino
        capsys.readouterr()
        assert main([*common, "--config", str(conf)]) == 2
        err = capsys.readouterr().err
        assert f"pid {os.getpid()}" in err and str(state) in err
        assert log.stat().st_ino == ino  # the live log is the first run's, untouched
    finally:
        deadline = time.monotonic() + 60
        while th.is_alive() and time.monotonic() < deadline:
            try:
                request(sock, "stop")
            except Exception:  # ended already
                pass
            th.join(0.5)
    assert not th.is_alive() and out["rc"] == 0
    with open(log, "rb") as f:
        reader = make_reader(f)
        states = [m for _, ch, m in reader.iter_messages(topics=["/arm/state"])]
        summary = reader.get_summary()
    # the first run's whole log, finished (indexed): a serving daemon held IDLE all along
    assert states and summary is not None and summary.statistics.message_count >= len(states)


def test_a_run_refused_at_start_up_writes_no_log(skill_path, tmp_path, capsys):
    log = tmp_path / "logs" / "refused.mcap"
    # the control socket cannot be made (its folder is a file): refused after the devices
    # were built, before the first tick
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    rc = main(["run", "--skill", str(skill_path), *TASK, "--emg", "none", "--duration-s", "0.05",
               "--socket", str(not_a_dir / "reflexd.sock"), "--log", str(log)])
    assert rc == 2 and "reflexd: error" in capsys.readouterr().err
    assert not log.exists() and not log.parent.exists()
    # a bad configuration, a missing skill: refused before anything
    assert run(skill_path, "--rate-hz", "-5", "--log", str(log)) == 2
    assert run(tmp_path / "missing.json", "--log", str(log)) == 2
    assert not log.exists() and not log.parent.exists()
    # another run holding the state directory
    state = tmp_path / "state"
    with InstanceLock(state):
        assert run(skill_path, "--state-dir", str(state), "--log", str(log)) == 2
    assert not log.exists() and not log.parent.exists()
    capsys.readouterr()
