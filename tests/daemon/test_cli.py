"""The command line end to end: synth -> learn -> generalize, the paper's
scenario checked from the CSV, errors reported without tracebacks."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import stat
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from reflexd.daemon.cli.commands import main, parse_strategy
from reflexd.daemon.config import values
from reflexd.daemon.control.server import ControlSocketServer
from reflexd.skills.generalize import generalize
from reflexd.skills.skillfile import load_skill, save_skill


@pytest.fixture(scope="module")
def skill_file(tmp_path_factory, learned_skill):
    p = tmp_path_factory.mktemp("skill") / "skill.json"
    save_skill(learned_skill, p)
    return p


def read_csv(path):
    header = path.read_text().splitlines()[0]
    return header, np.loadtxt(path, delimiter=",", skiprows=1)


def test_synth_learn_generalize(tmp_path, capsys):
    rec = tmp_path / "rec"
    assert main(["synth", "--out", str(rec), "--trials", "1", "--seed", "3"]) == 0
    files = sorted(rec.glob("*.mcap"))
    assert len(files) == 13
    skill = tmp_path / "skill.json"
    assert main(["learn", str(rec), "-o", str(skill)]) == 0
    out = capsys.readouterr().out
    assert "| groups | columns |" in out and "long/tall/left" in out
    s = load_skill(skill)
    assert len(s.class_names) == 12 and s.provenance["synthetic"] is True
    csv = tmp_path / "ref.csv"
    assert main(["generalize", str(skill), "--start", "4,6,0", "--goal", "18,4,0",
                 "--obstacle", "10,5,4", "--strategy", "left-forward", "--unit", "cm",
                 "--out", str(csv), "--plot", str(tmp_path / "ref.png")]) == 0
    assert csv.exists() and (tmp_path / "ref.png").stat().st_size > 10_000


def test_paper_scenario_from_the_csv(skill_file, tmp_path, learned_skill):
    csv = tmp_path / "ref.csv"
    rc = main(["generalize", str(skill_file), "--start", "4,6,0", "--goal", "18,4,0",
               "--obstacle", "10,5,4", "--strategy", "left-forward", "--unit", "cm",
               "--out", str(csv)])
    assert rc == 0
    header, data = read_csv(csv)
    assert header == "t_s,x_m,y_m,z_m,stiffness"
    t, x, k = data[:, 0], data[:, 1:4], data[:, 4]
    np.testing.assert_allclose(np.diff(t), 0.001, atol=1e-6)
    np.testing.assert_allclose(x[0], [0.04, 0.06, 0.0], atol=1e-6)
    assert np.linalg.norm(x[-1] - [0.18, 0.04, 0.0]) < 1e-3
    inside = ((x[:, 0] > 0.09) & (x[:, 0] < 0.11) & (x[:, 1] > 0.04) & (x[:, 1] < 0.06)
              & (x[:, 2] < 0.04))
    assert not inside.any()
    lf = parse_strategy("left-forward", learned_skill.strategy_map)
    low = generalize(learned_skill, [0.04, 0.06, 0], [0.18, 0.04, 0], [0.10, 0.05, 0.02], lf)
    tall = generalize(learned_skill, [0.04, 0.06, 0], [0.18, 0.04, 0], [0.10, 0.05, 0.08], lf)
    assert low.stiffness.max() < k.max() < tall.stiffness.max()


def test_strategy_names():
    m = {"right": 0.0, "forward": 0.8, "left": 1.0}
    assert parse_strategy("left-forward", m) == pytest.approx(0.9)
    assert parse_strategy("right", m) == 0.0
    assert parse_strategy("0.35", m) == 0.35


@pytest.mark.parametrize("args, message", [
    (["--start", "4,6", "--goal", "18,4,0"], "--start"),
    (["--start", "4,6,0", "--goal", "18,4,0", "--obstacle", "10,5,12", "--strategy", "left"],
     "height"),
    (["--start", "4,6,0", "--goal", "18,4,0", "--obstacle", "10,5,4"], "--strategy"),
    (["--start", "4,6,0", "--goal", "18,4,0", "--obstacle", "10,5,4", "--strategy", "up"],
     "--strategy"),
])
def test_generalize_errors_exit_2_with_a_message(skill_file, tmp_path, capsys, args, message):
    rc = main(["generalize", str(skill_file), "--unit", "cm", "--out", str(tmp_path / "r.csv"),
               *args])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("reflexd: error:") and message in err
    assert not (tmp_path / "r.csv").exists()


def test_learn_reports_bad_recordings(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    assert main(["learn", str(bad), "-o", str(tmp_path / "s.json")]) == 2
    err = capsys.readouterr().err
    assert "bad.mcap" in err
    assert not (tmp_path / "s.json").exists()
    assert main(["learn", str(tmp_path / "empty"), "-o", str(tmp_path / "s.json")]) == 2


def test_demo_runs_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--trials", "1"]) == 0
    for name in ("skill.json", "reference.csv", "generalization.png", "stiffness.png", "run.png", "run.mcap",
                 "pick_place.png", "pick_place.mcap"):
        assert (out / name).exists(), name
    # 13 demonstrations and the EMG calibration recorded before them, which the skill uses
    assert len(list((out / "recordings").glob("*.mcap"))) == 14
    assert (out / "recordings" / "calibration-000.mcap").exists()
    emg = json.loads((out / "skill.json").read_text())["emg"]
    assert emg["source"] == "trials" and emg["calibration_recordings"] == ["calibration-000"]
    text = capsys.readouterr().out
    assert "| generalised path: clearance |" in text
    # the pick and place: delivered, and the obstacle announced mid-motion cleared
    placed = re.search(r"\| pick and place: object placed from the goal \| ([0-9.]+) mm", text)
    clear = re.search(r"\| pick and place: tool's clearance from it \| ([0-9.]+) mm", text)
    assert placed and float(placed.group(1)) < 10.0 and clear and float(clear.group(1)) >= 5.0
    assert "ended in IDLE: task done" in text.split("[6/7]")[1]


def test_run_on_a_device_arm_defaults_to_the_realtime_clock(tmp_path):
    from reflexd.daemon.cli.commands import _run_config, build_parser

    def clock(*flags):
        return _run_config(build_parser().parse_args(["run", *flags])).run.clock.value

    assert clock("--arm", "touch") == "realtime"
    assert clock("--arm", "touch", "--clock", "device") == "device"
    assert clock("--arm", "sim") == "lockstep" and clock() == "lockstep"
    cfg = tmp_path / "lab.toml"
    cfg.write_text('[run]\nclock = "realtime"\n')
    assert clock("--config", str(cfg), "--arm", "touch") == "realtime"


def test_generalize_refuses_a_reference_that_leaves_the_workspace(skill_file, tmp_path, capsys):
    csv = tmp_path / "up.csv"
    # a goal 50 cm above the board: the reference climbs far out of the workspace (z <= 150 mm)
    args = ["generalize", str(skill_file), "--start", "4,6,0", "--goal", "18,4,50", "--unit", "cm",
            "--out", str(csv)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("reflexd: error:") and "leaves the workspace at tick" in err
    assert "z = " in err and "upper limit 150.0 mm" in err
    assert not csv.exists()
    # --extrapolate writes it, with a warning naming the same point
    assert main([*args, "--extrapolate"]) == 0
    assert "reflexd: warning:" in capsys.readouterr().err and csv.exists()
    _, data = read_csv(csv)
    assert data[:, 3].max() > 0.15


@pytest.mark.parametrize("flag, value", [("--dt-s", "1e-9"), ("--duration-s", "1e9"), ("--dt-s", "nan")])
def test_generalize_refuses_a_sampling_outside_its_range(skill_file, tmp_path, capsys, flag, value):
    csv = tmp_path / "r.csv"
    assert main(["generalize", str(skill_file), "--start", "4,6,0", "--goal", "18,4,0", "--unit", "cm",
                 "--out", str(csv), flag, value]) == 2
    assert f"{flag}: expected a number in [" in capsys.readouterr().err
    assert not csv.exists()


# ---------------------------------------------------------------------------
# the control socket off systemd

README = Path(__file__).resolve().parents[2] / "README.md"


@pytest.fixture
def short_dir():
    """A folder with a short path: a socket path is at most 107 bytes."""
    d = tempfile.mkdtemp(prefix="rfx")
    yield Path(d)
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def no_systemd(monkeypatch, short_dir):
    """No ``$RUNTIME_DIRECTORY``, ``$XDG_RUNTIME_DIR`` at ``short_dir/xdg``; the
    ``/tmp`` fallback and the service's folder moved under ``short_dir``."""
    xdg = short_dir / "xdg"
    xdg.mkdir(mode=0o700)
    (short_dir / "tmp").mkdir()
    monkeypatch.delenv("RUNTIME_DIRECTORY", raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(xdg))
    monkeypatch.setattr(values, "FALLBACK_RUNTIME_BASE", short_dir / "tmp")
    monkeypatch.setattr(values, "SYSTEM_RUNTIME_DIR", short_dir / "run-reflexd")
    return xdg


def test_a_run_serves_under_xdg_runtime_dir_and_status_finds_it(no_systemd, skill_file, short_dir,
                                                                 capsys):
    conf = short_dir / "desk.toml"
    conf.write_text('[run]\nrealtime_fifo_priority = "none"\nlock_memory = false\n')
    sock = no_systemd / "reflexd" / "reflexd.sock"
    out = {}
    run = threading.Thread(target=lambda: out.setdefault("rc", main([
        "run", "--config", str(conf), "--skill", str(skill_file), "--start", "4,6,0.5",
        "--goal", "18,4,0.5", "--unit", "cm", "--clock", "realtime", "--serve"])))
    run.start()
    try:
        deadline = time.monotonic() + 60.0
        while not sock.exists() and time.monotonic() < deadline and run.is_alive():
            time.sleep(0.02)
        assert sock.exists(), capsys.readouterr().err
        folder = os.lstat(sock.parent)
        assert stat.S_IMODE(folder.st_mode) == 0o700 and folder.st_uid == os.geteuid()
        capsys.readouterr()
        assert main(["status"]) == 0  # no --socket: the same rule finds it
        assert '"state"' in capsys.readouterr().out
    finally:
        # stop the run wherever it serves (a non-daemon thread left running hangs pytest)
        deadline = time.monotonic() + 60.0
        while run.is_alive() and time.monotonic() < deadline:
            for p in no_systemd.rglob("*.sock"):
                main(["stop", "--socket", str(p)])
            run.join(0.5)
    assert not run.is_alive() and out["rc"] == 0
    assert not sock.exists()


def test_without_xdg_runtime_dir_the_socket_folder_is_private_in_tmp(no_systemd, skill_file,
                                                                     short_dir, monkeypatch):
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    folder = short_dir / "tmp" / f"reflexd-{os.geteuid()}"
    assert values.default_socket_path() == folder / "reflexd.sock"
    assert main(["run", "--skill", str(skill_file), "--start", "4,6,0.5", "--goal", "18,4,0.5",
                 "--unit", "cm", "--duration-s", "0.2"]) == 0
    st = os.lstat(folder)
    assert stat.S_ISDIR(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o700
    assert st.st_uid == os.geteuid()


def test_a_shared_socket_folder_is_refused_naming_the_flags(no_systemd, skill_file, capsys):
    folder = no_systemd / "reflexd"
    folder.mkdir()
    folder.chmod(0o777)
    assert main(["run", "--skill", str(skill_file), "--duration-s", "0.2"]) == 2
    err = capsys.readouterr().err
    assert f"refusing the control socket's folder {folder}" in err and "mode 0777" in err
    assert "--socket PATH" in err and "--no-socket" in err
    assert main(["run", "--skill", str(skill_file), "--duration-s", "0.2", "--no-socket"]) == 0


def test_socket_errors_name_the_flags(no_systemd, skill_file, capsys):
    # (reset with no daemon listening clears the state directory's latch instead: test_latch)
    for command in ("status", "stop", "estop"):
        assert main([command]) == 2
        err = capsys.readouterr().err
        assert f"no reflexd is listening on {no_systemd / 'reflexd' / 'reflexd.sock'}" in err
        assert "--socket PATH" in err and "--no-socket" not in err
    (no_systemd / "reflexd").mkdir(mode=0o700)
    with ControlSocketServer(no_systemd / "reflexd" / "reflexd.sock", lambda c, a, p: {"state": "IDLE"}):
        assert main(["run", "--skill", str(skill_file), "--duration-s", "0.2"]) == 2
        err = capsys.readouterr().err
        assert "another reflexd is running" in err
        assert "--socket PATH" in err and "--no-socket" in err
        assert main(["status"]) == 0


def test_a_client_reaches_the_service_when_nothing_runs_by_hand(no_systemd, short_dir, capsys):
    service = short_dir / "run-reflexd"
    service.mkdir()
    with ControlSocketServer(service / "reflexd.sock", lambda c, a, p: {"state": "SERVICE"}):
        assert main(["status"]) == 0
    assert '"SERVICE"' in capsys.readouterr().out


def test_the_readme_run_example_exits_zero(no_systemd, skill_file, short_dir, monkeypatch, capsys):
    section = README.read_text().split("## Running the controller", 1)[1]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    words = shlex.split(block.replace("\\\n", " "))
    assert words[:2] == ["reflexd", "run"]
    skill = Path(words[words.index("--skill") + 1])
    work = short_dir / "work"
    (work / skill.parent).mkdir(parents=True)
    shutil.copy(skill_file, work / skill)  # where ``reflexd demo`` puts its skill
    monkeypatch.chdir(work)
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert main(words[1:]) == 0, capsys.readouterr().err
    assert "run ended in IDLE" in capsys.readouterr().out
