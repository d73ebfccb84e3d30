"""Latched stops: a FAULT or ESTOP outlives the process, a new run refuses to move
until ``reflexd reset`` clears it, over the socket of a running daemon or in the
state directory when none runs."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from reflexd.daemon.cli.commands import main
from reflexd.daemon.config.root import Config
from reflexd.daemon.config.values import default_state_dir
from reflexd.daemon.control.client import request
from reflexd.daemon.control.protocol import RequestFailed
from reflexd.daemon.loop.runner import Runner
from reflexd.daemon.safety.latch import LATCH_FILE, StopLatch, StopLatched
from reflexd.daemon.safety.types import State
from reflexd.drivers.replay import ArmTrack, ReplayArm
from reflexd.drivers.touch.model import TouchModel
from reflexd.skills.skillfile import save_skill

START_CM, GOAL_CM = (4.0, 6.0, 0.5), (18.0, 4.0, 0.5)


@pytest.fixture(scope="module")
def skill_path(tmp_path_factory, learned_skill) -> Path:
    return save_skill(learned_skill, tmp_path_factory.mktemp("latch") / "skill.json")


def config(skill_path: Path, state_dir: Path, **over) -> Config:
    return Config().with_overrides(**{"run.skill": str(skill_path), "run.emg": "none",
                                      "run.state_dir": str(state_dir), "task.start_cm": START_CM,
                                      "task.goal_cm": GOAL_CM, **over})


def climbing_arm(ticks: int = 600) -> ReplayArm:
    """An arm whose tool climbs 1 mm per tick from the start, to 20 cm: it leaves the
    workspace (15 cm and a 2 cm margin; the supervisor faults on it) within 200 ticks."""
    model = TouchModel()
    p = np.array(START_CM) / 100 + np.outer(np.arange(ticks), [0.0, 0.0, 0.001])
    p[:, 2] = np.minimum(p[:, 2], 0.20)
    q = np.array([model.ik(x) for x in p])
    track = ArmTrack(stamp_ns=np.arange(ticks) * 1_000_000, q_rad=q, qd_rad_s=np.zeros((ticks, 3)),
                     gimbal_rad=np.zeros((ticks, 3)), buttons=np.zeros(ticks, dtype=np.int64),
                     p_board_tool_m=np.array([model.fk(x) for x in q]))
    return ReplayArm(track, model=model, limits=model.limits, period_s=0.001)


def test_the_latch_file_records_reads_and_clears(tmp_path: Path) -> None:
    latch = StopLatch(tmp_path / "state")
    assert latch.read() is None and latch.clear() is None
    stop = latch.record("ESTOP", "estop requested over the control socket", now_s=0.0)
    assert stop.since == "1970-01-01T00:00:00Z" and stop.pid == os.getpid()
    assert latch.read() == stop
    assert oct((tmp_path / "state").stat().st_mode & 0o777) == oct(0o700)
    assert latch.clear() == stop and latch.read() is None
    # a damaged record still counts as a stop: the safe reading
    latch.path.write_text("{not json")
    damaged = latch.read()
    assert damaged is not None and "damaged" in damaged.reason


def test_the_default_state_directory_follows_the_service_then_xdg_then_home() -> None:
    assert default_state_dir({"STATE_DIRECTORY": "/var/lib/reflexd:/other", "HOME": "/h"}) == \
        Path("/var/lib/reflexd")
    assert default_state_dir({"XDG_STATE_HOME": "/x", "HOME": "/h"}) == Path("/x/reflexd")
    assert default_state_dir({"HOME": "/h"}) == Path("/h/.local/state/reflexd")


def test_a_fault_stays_latched_until_reset_in_the_state_directory(skill_path, tmp_path, capsys):
    state = tmp_path / "state"
    result = Runner(config(skill_path, state), serve_socket=False, arm=climbing_arm()).run()
    assert result.state == State.FAULT and "workspace" in result.reason
    assert (state / LATCH_FILE).exists()

    # a restart refuses before anything opens: the arm is never opened, nothing written
    arm = climbing_arm()
    log = tmp_path / "refused.mcap"
    with pytest.raises(StopLatched, match="reflexd reset") as e:
        Runner(config(skill_path, state, **{"run.log": str(log)}), serve_socket=False, arm=arm).run()
    assert "FAULT" in str(e.value) and "workspace" in str(e.value)
    assert arm.commands.shape[0] == 0 and not arm.is_open and not log.exists()
    # and so does the command line, with the reason and the way out
    rc = main(["run", "--skill", str(skill_path), "--emg", "none", "--state-dir", str(state),
               "--no-socket", "--duration-s", "0.05"])
    assert rc == 2 and "reflexd reset" in capsys.readouterr().err

    # no daemon listens: reset clears the state directory, and the next run moves
    rc = main(["reset", "--socket", str(tmp_path / "nobody.sock"), "--state-dir", str(state)])
    assert rc == 0 and "cleared the stop latched" in capsys.readouterr().out
    assert not (state / LATCH_FILE).exists()
    rc = main(["run", "--skill", str(skill_path), "--emg", "none", "--state-dir", str(state),
               "--no-socket", "--duration-s", "0.05"])
    assert rc == 0


def state_is(sock: Path, want: str, limit_s: float = 30.0) -> bool:
    """Poll the daemon's status on ``sock`` until its state is ``want`` (True) or the
    time is up (False)."""
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        try:
            if request(sock, "status").get("state") == want:
                return True
        except Exception:  # not listening yet
            pass
        time.sleep(0.02)
    return False


def start_a_task_then_estop(sock: Path, state: Path) -> None:
    """A serving daemon on ``sock``: wait for its IDLE, send the task, wait for
    RUNNING, estop it and wait until the ESTOP is latched in ``state``."""
    assert state_is(sock, "IDLE")  # serving: IDLE until a task comes
    request(sock, "task", {"start": [v / 100 for v in START_CM], "goal": [v / 100 for v in GOAL_CM]})
    assert state_is(sock, "RUNNING")
    request(sock, "estop")
    assert state_is(sock, "ESTOP")
    deadline = time.monotonic() + 5.0
    while not (state / LATCH_FILE).exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    latched = StopLatch(state).read()
    assert latched is not None and latched.state == "ESTOP" and "estop" in latched.reason


def stop_and_join(sock: Path, th: threading.Thread) -> None:
    """Ask the daemon on ``sock`` to stop until its thread ends (a stop in ESTOP
    ends the daemon although the supervisor refuses to ramp)."""
    deadline = time.monotonic() + 30.0
    while th.is_alive() and time.monotonic() < deadline:
        if sock.exists():
            try:
                request(sock, "stop")
            except Exception:  # refused in ESTOP, or the run ended already
                pass
        th.join(0.5)
    assert not th.is_alive()


def test_an_estop_of_a_serving_daemon_is_latched_and_reset_over_its_socket(skill_path, tmp_path):
    state, sock = tmp_path / "state", tmp_path / "serve.sock"
    cfg = config(skill_path, state, **{"run.clock": "realtime", "run.socket": str(sock),
                                       "run.realtime_fifo_priority": None, "run.lock_memory": False,
                                       "supervisor.max_consecutive_overruns": 1000,
                                       "supervisor.max_overrun_fraction": 0.9})
    runner = Runner(cfg, serve=True)
    out: dict = {}
    th = threading.Thread(target=lambda: out.setdefault("r", runner.run()))
    th.start()
    try:
        start_a_task_then_estop(sock, state)
        # the reset is refused while the unpowered arm still falls; once it rests, it is taken
        deadline, reset = time.monotonic() + 20.0, None
        while reset is None and time.monotonic() < deadline:
            try:
                reset = request(sock, "reset")
            except RequestFailed as e:
                assert "still moving" in str(e)
                time.sleep(0.05)
        assert reset is not None and state_is(sock, "IDLE")
        assert StopLatch(state).read() is None  # the daemon cleared it with the reset
    finally:
        stop_and_join(sock, th)
    assert out["r"].state == State.IDLE


def test_a_restart_after_an_estop_refuses_with_2_until_reset_in_the_state_directory(
        skill_path, tmp_path, capsys):
    # the service's path: the daemon ends in the ESTOP (1), Restart=on-failure starts it
    # again, the restart refuses (2, RestartPreventExitStatus=2 keeps it down) naming the
    # stop and the reset; after reflexd reset --state-dir the next start serves
    state, sock = tmp_path / "state", tmp_path / "serve.sock"
    conf = tmp_path / "desk.toml"
    # the machine is shared: missed deadlines must not fault the run before the estop does
    conf.write_text('[run]\nrealtime_fifo_priority = "none"\nlock_memory = false\n'
                    '[supervisor]\nmax_consecutive_overruns = 1000\nmax_overrun_fraction = 0.9\n')
    argv = ["run", "--config", str(conf), "--skill", str(skill_path), "--emg", "none",
            "--state-dir", str(state), "--socket", str(sock), "--clock", "realtime", "--serve"]

    def serve() -> tuple[threading.Thread, dict]:
        out: dict = {}
        th = threading.Thread(target=lambda: out.setdefault("rc", main(argv)))
        th.start()
        return th, out

    th, out = serve()
    try:
        start_a_task_then_estop(sock, state)
    finally:
        stop_and_join(sock, th)
    assert out["rc"] == 1
    assert "the run ended in ESTOP" in capsys.readouterr().err

    assert main(argv) == 2  # the restart: refused before anything opens
    err = capsys.readouterr().err
    assert "a stop is latched: ESTOP" in err and "estop requested over the control socket" in err
    assert f"reflexd reset --state-dir {state}" in err
    assert not sock.exists()

    assert main(["reset", "--socket", str(tmp_path / "nobody.sock"), "--state-dir", str(state)]) == 0
    assert "cleared the stop latched" in capsys.readouterr().out
    th, out = serve()
    try:
        assert state_is(sock, "IDLE")
    finally:
        stop_and_join(sock, th)
    assert out["rc"] == 0
