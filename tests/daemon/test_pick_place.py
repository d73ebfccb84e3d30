"""Pick and place on the simulated arm: the object delivered, a grasp that fails, a drop, the
Dynamixel gripper against the simulated servo, the gripper's log channels and keys."""

from __future__ import annotations

import dataclasses
import json
import math
from collections import Counter

import numpy as np
import pytest
from mcap.reader import make_reader
from standins.dxl_servo import ServoLine, SimServo

from reflexd.daemon.cli.commands import main
from reflexd.daemon.config.root import Config, parse_config
from reflexd.daemon.config.values import ConfigError
from reflexd.daemon.control.protocol import BadRequest, validate_args
from reflexd.daemon.loop import gripper_setup
from reflexd.daemon.loop.replay import replay_run
from reflexd.daemon.loop.runner import Runner
from reflexd.daemon.safety.types import State
from reflexd.skills.skillfile import save_skill

GOAL_XY = np.array([0.18, 0.04])


@pytest.fixture
def skill_path(tmp_path_factory, learned_skill):
    p = tmp_path_factory.mktemp("pick") / "skill.json"
    save_skill(learned_skill, p)
    return p


def config(skill_path, log=None, **over):
    base = {"run.skill": str(skill_path), "task.start_cm": (4.0, 6.0, 0.5),
            "task.goal_cm": (18.0, 4.0, 0.5), "task.obstacle_cm": (10.0, 5.0, 4.0),
            "task.strategy": "left-forward", "run.emg": "none", "gripper.backend": "sim",
            "task.pick_place": True}
    if log is not None:
        base["run.log"] = str(log)
    return Config().with_overrides(**(base | over))


def read(path):
    """topic counts, events, /gripper/state and /sim/object messages, /arm/command torques."""
    topics: Counter[str] = Counter()
    out: dict[str, list] = {"/events": [], "/gripper/state": [], "/sim/object": [], "/arm/command": []}
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages():
            topics[ch.topic] += 1
            if ch.topic in out:
                out[ch.topic].append(json.loads(m.data))
    return topics, out


def reasons(events):
    return [e["reason"] for e in events]


@pytest.mark.parametrize("payload_kg", [0.0, 0.02, 0.05])
def test_the_object_is_delivered_within_1_cm_of_the_goal(skill_path, tmp_path, payload_kg):
    log = tmp_path / "run.mcap"
    result = Runner(config(skill_path, log, **{"gripper.payload_kg": payload_kg}), serve_socket=False).run()
    assert result.state == State.IDLE and result.reason == "task done", result.reason
    topics, msgs = read(log)
    why = reasons(msgs["/events"])
    order = [why.index(r) for r in ("pick and place: grasp confirmed",
                                    "pick and place: at the goal, releasing",
                                    "pick and place: placed", "task done")]
    assert order == sorted(order)
    objects = msgs["/sim/object"]
    assert objects[0]["p_board_m"] == pytest.approx([0.04, 0.06, 0.0075], abs=1e-4)
    assert any(o["held"] for o in objects) and not objects[-1]["held"]
    end = np.array(objects[-1]["p_board_m"])
    assert np.linalg.norm(end[:2] - GOAL_XY) < 0.01, end  # delivered within 1 cm of the goal
    assert end[2] == pytest.approx(0.0075, abs=1e-3)  # standing on the board again
    phases = [m["phase"] for m in msgs["/gripper/state"]]
    assert [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]][:4] == [
        "grasp", "carry", "release", "done"]
    # about 100 Hz: one reading every 10 ticks
    assert topics["/gripper/state"] == pytest.approx(result.ticks / 10, abs=2)


def test_a_grasp_with_nothing_between_the_fingers_stops_with_the_reason(skill_path, tmp_path, monkeypatch):
    sim = gripper_setup.sim_gripper_config
    monkeypatch.setattr(gripper_setup, "sim_gripper_config",
                        lambda cfg: dataclasses.replace(sim(cfg), place_object=False))
    log = tmp_path / "run.mcap"
    result = Runner(config(skill_path, log), serve_socket=False).run()
    assert result.state == State.FAULT and result.failed
    assert result.reason.startswith("grasp failed: the jaw closed to 1.5 rad with 0")
    assert "no object between the fingers" in result.reason
    _, msgs = read(log)
    fault = [e for e in msgs["/events"] if e["to_state"] == "FAULT"]
    assert fault and fault[0]["detail"]["check"] == "gripper"
    # the arm held the start while the jaw closed, then the stop: it ends at zero torque
    assert msgs["/arm/command"][-1]["tau_nm"] == [0.0, 0.0, 0.0]
    assert "pick and place: grasp confirmed" not in reasons(msgs["/events"])
    # the stop stays stopped: the next run refuses to start
    with pytest.raises(Exception, match="grasp failed"):
        Runner(config(skill_path), serve_socket=False).run()


@pytest.mark.parametrize("policy", ["warn", "fault"])
def test_a_drop_during_the_carry_is_the_configured_warning_or_fault(skill_path, tmp_path, monkeypatch,
                                                                     policy):
    sim = gripper_setup.sim_gripper_config
    monkeypatch.setattr(gripper_setup, "sim_gripper_config",
                        lambda cfg: dataclasses.replace(sim(cfg), slip_at_s=1.0))
    log = tmp_path / "run.mcap"
    result = Runner(config(skill_path, log, **{"gripper.on_drop": policy}), serve_socket=False).run()
    _, msgs = read(log)
    drops = [e for e in msgs["/events"] if e["reason"].startswith("object dropped during the carry")]
    assert len(drops) == 1 and drops[0]["detail"]["check"] == "gripper"
    if policy == "warn":
        assert drops[0]["kind"] == "warning"
        assert result.state == State.IDLE and result.reason == "task done"
    else:
        assert drops[0]["kind"] == "transition" and drops[0]["to_state"] == "FAULT"
        assert result.state == State.FAULT and result.reason.startswith("object dropped during the carry")
    # the object fell near where it slipped (1 s into the run), not at the goal
    end = np.array(msgs["/sim/object"][-1]["p_board_m"])
    assert np.linalg.norm(end[:2] - GOAL_XY) > 0.03


def _dynamixel(skill_path, line, log, **over):
    # the servo stand-in moves in wall time: generous jaw timeouts keep a loaded machine from
    # failing a grasp or release the servo is still making; and it answers from a thread of
    # this process, which waits for the interpreter lock behind a lockstep loop running flat
    # out, so on a loaded machine a few replies in a row can miss the bus's 0.1 s (seen in
    # CI: the link failed for longer than the default io_error_s, 0.3 s). A link error that
    # lasts io_error_s is tested on its own (test_a_link_error_counts_only_once_it_has_lasted_io_error_s);
    # hardware error bits count at once, whatever io_error_s is.
    return config(skill_path, log, **{"gripper.backend": "dynamixel", "gripper.port": line.port,
                                      "gripper.grip_current_a": 0.3, "gripper.grasp_timeout_s": 20.0,
                                      "gripper.release_timeout_s": 20.0, "gripper.io_error_s": 5.0} | over)


def test_the_dynamixel_gripper_on_the_simulated_servo_closes_confirms_and_opens(skill_path, tmp_path):
    # the object stops the jaw at 0.75 rad (2048 counts = 0 rad, 4096 counts a turn)
    object_counts = 2048 + round(0.75 * 4096 / (2 * math.pi))
    log = tmp_path / "run.mcap"
    with ServoLine(SimServo(1, position_counts=2048, object_counts=object_counts)) as line:
        result = Runner(_dynamixel(skill_path, line, log), serve_socket=False).run()
        assert result.state == State.IDLE and result.reason == "task done", result.reason
        servo = line.servos[1]
        assert servo.get("goal_position", 4, True) == 2048  # opened again at the goal
    _, msgs = read(log)
    why = reasons(msgs["/events"])
    assert "pick and place: grasp confirmed" in why and "pick and place: placed" in why
    grasp = next(e for e in msgs["/events"] if e["reason"] == "pick and place: grasp confirmed")
    assert float(grasp["detail"]["position_rad"]) == pytest.approx(0.75, abs=0.01)
    assert float(grasp["detail"]["current_a"]) == pytest.approx(0.3, abs=0.01)
    assert not msgs["/sim/object"]  # a real gripper has no simulated object


def test_the_dynamixel_gripper_with_no_object_fails_the_grasp(skill_path, tmp_path):
    with ServoLine(SimServo(1, position_counts=2048)) as line:
        result = Runner(_dynamixel(skill_path, line, tmp_path / "run.mcap"), serve_socket=False).run()
    assert result.state == State.FAULT
    assert result.reason.startswith("grasp failed: the jaw closed to 1.5 rad")


def test_cli_pick_place_flags(skill_path, tmp_path, capsys):
    log = tmp_path / "run.mcap"
    rc = main(["run", "--skill", str(skill_path), "--start", "4,6,0.5", "--goal", "18,4,0.5", "--unit", "cm",
               "--emg", "none", "--gripper", "sim", "--pick-place", "--payload-kg", "0.03", "--no-socket",
               "--log", str(log)])
    assert rc == 0, capsys.readouterr().err
    assert "task done" in capsys.readouterr().out
    _, msgs = read(log)
    assert msgs["/sim/object"] and not msgs["/sim/object"][-1]["held"]
    # --pick-place without a gripper is refused, naming the key
    rc = main(["run", "--skill", str(skill_path), "--pick-place", "--no-socket"])
    assert rc == 2 and "task.pick_place" in capsys.readouterr().err


def test_a_pick_and_place_log_replays_with_its_gripper_from_the_log(skill_path, tmp_path):
    # more in test_pick_place_replay.py (obstacle, failed grasp, Dynamixel, older and tampered logs)
    log = tmp_path / "run.mcap"
    Runner(config(skill_path, log), serve_socket=False).run()
    rep = replay_run(log)
    assert rep.identical(rep.default_tolerance_nm), (rep.end, rep.notes)
    assert rep.end == "IDLE: task done"


def test_a_run_with_a_gripper_but_no_pick_place_replays_identically(skill_path, tmp_path):
    log = tmp_path / "run.mcap"
    result = Runner(config(skill_path, log, **{"task.pick_place": False}), serve_socket=False).run()
    assert result.reason == "task done"
    topics, _ = read(log)
    assert topics["/gripper/state"] > 0  # the gripper is logged between (and without) pick and place tasks
    rep = replay_run(log)
    assert rep.identical(rep.default_tolerance_nm)


@pytest.mark.parametrize("text, key", [
    ('[gripper]\nbackend = "robotiq"', "gripper.backend"),
    ('[gripper]\nbackend = "sim"\non_drop = "explode"', "gripper.on_drop"),
    ('[gripper]\npayload_kg = -1', "gripper.payload_kg"),
    ('[gripper]\npayload = 0.1', "gripper.payload"),
    ('[gripper]\nbackend = "dynamixel"', "gripper.port"),
    ('[gripper]\ngrip_current_a = 2.0', "gripper.grip_current_a"),
    ('[gripper]\nopen_rad = 1.5', "gripper.closed_rad"),
    ('[gripper]\ngrasp_current_fraction = 1.5', "gripper.grasp_current_fraction"),
    ('[task]\npick_place = true', "task.pick_place"),
    ('[task]\npick_place = "yes"', "task.pick_place"),
    ('[run]\narm = "touch"\nclock = "realtime"\n[gripper]\nbackend = "sim"', "gripper.backend"),
])
def test_bad_gripper_keys_and_values_are_named(text, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        parse_config(text)


def test_an_unknown_key_gets_the_closest_one():
    with pytest.raises(ConfigError, match="payload_kg"):
        parse_config('[gripper]\npayload = 0.1')


def test_the_task_request_takes_pick_place():
    task = {"start": [0.04, 0.06, 0.005], "goal": [0.18, 0.04, 0.005]}
    assert "pick_place" not in validate_args("task", task)
    assert validate_args("task", task | {"pick_place": True})["pick_place"] is True
    with pytest.raises(BadRequest, match="args.pick_place: expected true or false"):
        validate_args("task", task | {"pick_place": "yes"})


def test_a_serving_daemon_runs_a_pick_and_place_task_then_a_plain_one(skill_path, tmp_path, learned_skill):
    """Two tasks of a serving daemon (as the socket's ``task`` would queue them): a pick and
    place from the start, then a plain move back; the gripper's machine hands over."""
    from reflexd.daemon.loop.runner import ScriptedRequest, ScriptedTask, TaskScript

    log = tmp_path / "serve.mcap"
    start, goal = (0.04, 0.06, 0.005), (0.18, 0.04, 0.005)
    script = TaskScript([ScriptedTask(10, learned_skill, start, goal, None, None, pick_place=True),
                         ScriptedTask(20, learned_skill, goal, start, None, None),
                         ScriptedRequest(12000, "stop")])
    # a stop ramp of 205 ticks: the next task starts off the gripper's 10-tick reading cycle
    cfg = config(skill_path, log, **{"task.pick_place": False, "run.clock": "lockstep",
                                     "supervisor.stop_ramp_s": 0.205})
    result = Runner(cfg, serve=True, serve_socket=False, script=script).run()
    assert result.state == State.IDLE and result.reason == "stop requested"
    _, msgs = read(log)
    started = [e for e in msgs["/events"] if e["reason"] == "task started"]
    ended = [e for e in msgs["/events"] if e["reason"] == "task ended"]
    assert [e["detail"]["pick_place"] for e in started] == ["true", "false"]
    assert [e["detail"]["why"] for e in ended] == ["task done", "task done"]
    # the plain task ran its whole reference (the pick and place's "done" did not end it)
    assert int(ended[1]["detail"]["ticks_run"]) >= int(started[1]["detail"]["ticks_planned"])
    assert "pick and place: placed" in reasons(msgs["/events"])
    end = np.array(msgs["/sim/object"][-1]["p_board_m"])
    assert np.linalg.norm(end[:2] - GOAL_XY) < 0.01  # left at the goal; the arm went back without it
    assert not msgs["/sim/object"][-1]["held"]


def test_the_link_never_waits_on_a_slow_device():
    """A device answering in 30 ms: command() and poll() return at once; the worker sends
    the command and the readings that follow it carry its sequence number."""
    import threading
    import time

    from reflexd.daemon.loop.gripper_link import GripperLink
    from reflexd.drivers.errors import DeviceTimeout
    from reflexd.drivers.gripper import Gripper, GripperLimits, GripperState

    class Slow(Gripper):
        backend = "slow"

        def __init__(self):
            super().__init__()
            self.goal, self.fail = 0.0, False
            self.thread = None

        @property
        def limits(self):
            return GripperLimits(0.0, 2.0, 1.0)

        def _open(self):
            pass

        def _close(self):
            pass

        def _command(self, q, i):
            time.sleep(0.03)
            self.goal, self.thread = q, threading.current_thread()

        def _state(self):
            time.sleep(0.03)
            if self.fail:
                raise DeviceTimeout(self.name, "no status packet")
            return GripperState(time.monotonic_ns(), self.goal, 0.0, False, 0)

        def _recover(self):
            pass

    dev = Slow()
    link = GripperLink(dev, period_s=0.005)
    assert link.threaded
    link.open()
    try:
        t0 = time.perf_counter()
        seq = link.command(1.2, 0.5)
        snap = link.poll()
        assert time.perf_counter() - t0 < 0.005  # neither call waited on the 30 ms device
        deadline = time.monotonic() + 2.0
        while (snap.applied < seq or snap.state is None or snap.state.position_rad != 1.2) \
                and time.monotonic() < deadline:
            time.sleep(0.01)
            snap = link.poll()
        assert snap.applied == seq and snap.state.position_rad == 1.2 and snap.error == ""
        assert dev.thread is not threading.current_thread()  # the device's I/O ran on the worker
        dev.fail = True
        deadline = time.monotonic() + 2.0
        while not link.poll().error and time.monotonic() < deadline:
            time.sleep(0.01)
        assert "no status packet" in link.poll().error  # kept for the loop, never raised into it
        assert link.poll().state.position_rad == 1.2  # the last good reading stays
        # a refused command is an error too, not an exception
        link.command(5.0, 0.5)
        deadline = time.monotonic() + 2.0
        while "outside" not in link.poll().error and time.monotonic() < deadline:
            time.sleep(0.01)
        assert "position 5 rad outside" in link.poll().error
    finally:
        link.close()
    assert not dev.is_open


def test_reflexd_record_keeps_the_grippers_state_with_the_trial(tmp_path):
    from reflexd.daemon.cli.record import build_sim_plant
    from reflexd.daemon.recording.record import RecordSettings, record
    from reflexd.daemon.recording.trials import read_trial
    from reflexd.drivers.types import TrialLabel
    from reflexd.sim_backend.gripper import SimGripper

    plant = build_sim_plant(TrialLabel(), 1, seed=2, emg=False, gripper=True,
                            hand_options=dict(lead_in_s=0.1, tail_s=0.3))
    settings = RecordSettings(label=TrialLabel(), out_dir=tmp_path, trials=1, clock="lockstep",
                              synthetic=True, timeout_s=plant.duration_s + 1)
    result = record(plant.arm, None, settings, gripper=SimGripper(arm=plant.arm))
    assert len(result.paths) == 1
    trial = read_trial(result.paths[0])
    assert trial.gripper is not None and trial.gripper.shape[1] == 4
    n_expected = trial.t_s[-1] * 100  # 100 Hz
    assert abs(trial.gripper.shape[0] - n_expected) <= 2
    assert np.all(trial.gripper[:, 0] == 0.0) and np.all(trial.gripper[:, 3] == 0)  # open, no error
    assert 0.0 <= trial.gripper_t_s[0] <= 0.011 and trial.gripper_t_s[-1] <= trial.t_s[-1]
    assert trial.meta["gripper"] == "gripper/sim"
    # and without a gripper a recording has no such channel (older readers still read it)
    with open(result.paths[0], "rb") as f:
        assert "/gripper/state" in {ch.topic for ch in make_reader(f).get_summary().channels.values()}
    bare = build_sim_plant(TrialLabel(), 1, seed=2, emg=False, hand_options=dict(lead_in_s=0.1, tail_s=0.3))
    out = tmp_path / "bare"
    r2 = record(bare.arm, None, dataclasses.replace(settings, out_dir=out))
    assert read_trial(r2.paths[0]).gripper is None
    with open(r2.paths[0], "rb") as f:
        assert "/gripper/state" not in {ch.topic for ch in make_reader(f).get_summary().channels.values()}


def test_the_readme_pick_and_place_example_exits_zero(skill_path, tmp_path, monkeypatch, capsys):
    import re
    import shlex
    import shutil
    from pathlib import Path

    readme = Path(__file__).resolve().parents[2] / "README.md"
    section = readme.read_text().split("## Pick and place with a gripper", 1)[1]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    words = shlex.split(block.replace("\\\n", " "))
    assert words[:2] == ["reflexd", "run"] and "--pick-place" in words
    shutil.copy(skill_path, tmp_path / words[words.index("--skill") + 1])
    monkeypatch.chdir(tmp_path)
    assert main([*words[1:], "--no-socket"]) == 0, capsys.readouterr().err
    assert "run ended in IDLE: task done" in capsys.readouterr().out
    _, msgs = read(tmp_path / words[words.index("--log") + 1])
    assert np.linalg.norm(np.array(msgs["/sim/object"][-1]["p_board_m"][:2]) - GOAL_XY) < 0.01


class _ScriptedLink:
    """A gripper link whose readings a test sets (the machine's logic alone)."""

    name = "gripper/scripted"

    def __init__(self):
        from reflexd.daemon.loop.gripper_link import GripperSnapshot

        self._snap = GripperSnapshot
        self.commands = []
        self.reading = None
        self.error = ""

    def command(self, q, i):
        self.commands.append((q, i))
        return len(self.commands)

        self.error = ""

    def poll(self):
        return self._snap(self.reading, len(self.commands), self.error)


def test_the_grasp_is_judged_by_the_jaws_feedback_only_once_it_has_closed_on_something():
    from types import SimpleNamespace

    from reflexd.daemon.loop.pickplace import Phase, PickPlace, PickPlaceSettings
    from reflexd.daemon.safety.supervisor import Supervisor
    from reflexd.daemon.safety.types import SupervisorConfig
    from reflexd.drivers.gripper import GripperState
    from reflexd.drivers.touch.inertia import TOUCH_LIMITS

    sup = Supervisor(SupervisorConfig(), TOUCH_LIMITS)
    sup.arm(0)
    sup.start(0)
    followed = []
    tick = SimpleNamespace(follow=followed.append)
    link = _ScriptedLink()
    pp = PickPlace(link, PickPlaceSettings(poll_ticks=1), sup, tick)  # type: ignore[arg-type]
    carry = object()
    pp.begin(carry, np.zeros(3), np.ones(3))  # type: ignore[arg-type]
    assert link.commands == [(1.5, 0.3)] and pp.phase == Phase.GRASP and followed[-1] is not carry
    rec = SimpleNamespace()

    def reading(t_ms, q, i, moving):
        link.reading = GripperState(t_ms * 1_000_000, q, i, moving, 0)
        pp.service(t_ms * 1_000_000, rec, None)  # type: ignore[arg-type]

    reading(1, 0.0, 0.3, False)  # as the jaw sets off: at rest, open, the current at the limit
    assert pp.phase == Phase.GRASP
    reading(50, 0.4, 0.3, True)  # closing
    assert pp.phase == Phase.GRASP
    reading(100, 0.75, 0.1, False)  # stopped short, the current still rising
    assert pp.phase == Phase.GRASP
    reading(110, 0.75, 0.29, False)  # pressing on something: a grasp
    assert pp.phase == Phase.CARRY and followed[-1] is carry and sup.state == State.RUNNING


def test_a_link_error_counts_only_once_it_has_lasted_io_error_s():
    """One lost status packet (a failed reading, then a good one) is no error; a
    link that keeps failing for io_error_s is the configured fault."""
    from types import SimpleNamespace

    from reflexd.daemon.loop.pickplace import Phase, PickPlace, PickPlaceSettings
    from reflexd.daemon.safety.supervisor import Supervisor
    from reflexd.daemon.safety.types import SupervisorConfig
    from reflexd.drivers.gripper import GripperState
    from reflexd.drivers.touch.inertia import TOUCH_LIMITS

    sup = Supervisor(SupervisorConfig(), TOUCH_LIMITS)
    sup.arm(0)
    sup.start(0)
    link = _ScriptedLink()
    pp = PickPlace(link, PickPlaceSettings(poll_ticks=1, io_error_s=0.3), sup,  # type: ignore[arg-type]
                   SimpleNamespace(follow=lambda r: None))
    pp.begin(object(), np.zeros(3), np.ones(3))  # type: ignore[arg-type]

    def at(t_ms, error=""):
        link.error = error
        link.reading = GripperState(t_ms * 1_000_000, 0.4, 0.1, True, 0)
        pp.service(t_ms * 1_000_000, SimpleNamespace(), None)  # type: ignore[arg-type]

    at(10, "no status from id 1 within 0.1 s")
    at(200, "no status from id 1 within 0.1 s")  # 190 ms of failures
    at(210)  # a good reading: the failure is over
    at(400, "no status from id 1 within 0.1 s")
    at(690, "no status from id 1 within 0.1 s")  # 290 ms: not yet
    assert sup.state == State.RUNNING and pp.phase == Phase.GRASP
    at(700, "no status from id 1 within 0.1 s")  # 300 ms without a good reading
    assert sup.state == State.FAULT and pp.phase == Phase.FAILED
    assert pp.failure == "gripper error: no status from id 1 within 0.1 s"


def test_io_error_s_is_a_checked_key():
    with pytest.raises(ConfigError, match="gripper.io_error_s"):
        parse_config("[gripper]\nio_error_s = -1.0\n")
    assert Config().with_overrides(**{"gripper.io_error_s": 0.5}).gripper.io_error_s == 0.5


def test_reflexd_devices_reports_the_gripper(capsys, tmp_path):
    assert main(["devices", "--gripper", "sim", "--scan-s", "0.1"]) == 0
    out = capsys.readouterr().out
    assert "| gripper | yes | ok | simulated gripper on the simulated arm (payload 20 g) |" in out
    # a configured Dynamixel on a port that is not there is required and missing
    cfg = tmp_path / "grip.toml"
    cfg.write_text(f'[gripper]\nbackend = "dynamixel"\nport = "{tmp_path / "ttyUSB9"}"\n')
    assert main(["devices", "--config", str(cfg), "--scan-s", "0.1"]) == 1
    out = capsys.readouterr().out
    assert "| dynamixel | yes | MISSING |" in out and "ttyUSB9 does not exist" in out
    # and one answering on the simulated servo's pty is usable
    with ServoLine(SimServo(1)) as line:
        assert main(["devices", "--gripper", "dynamixel", "--gripper-port", line.port,
                     "--scan-s", "0.1"]) == 0
    assert "servo id 1 at 57600 baud" in capsys.readouterr().out


@pytest.mark.parametrize("policy", ["fault", "warn"])
def test_a_hardware_error_of_the_servo_is_the_configured_fault_or_warning(skill_path, tmp_path, policy):
    """The servo overloads as the jaw starts to close (its torque drops, the alert bit shows)."""
    import threading
    import time

    object_counts = 2048 + round(0.75 * 4096 / (2 * math.pi))
    log = tmp_path / "run.mcap"
    with ServoLine(SimServo(1, position_counts=2048, object_counts=object_counts)) as line:
        done = threading.Event()

        def overload_when_told_to_close():
            while not done.is_set():
                if line.with_servo(1, lambda s: s.get("goal_position", 4, True)) > 2500:
                    line.hardware_error(1, 0x20)
                    return
                time.sleep(0.001)

        t = threading.Thread(target=overload_when_told_to_close)
        t.start()
        try:
            result = Runner(_dynamixel(skill_path, line, log, **{"gripper.on_gripper_error": policy}),
                            serve_socket=False).run()
        finally:
            done.set()
            t.join()
    _, msgs = read(log)
    hw = [e for e in msgs["/events"] if e["reason"] == "gripper error: hardware error bits 0x20"]
    assert len(hw) == 1 and hw[0]["detail"]["check"] == "gripper" and hw[0]["detail"]["kind"] == "hardware"
    assert result.state == State.FAULT  # either way the grasp cannot be made
    if policy == "fault":
        assert hw[0]["kind"] == "transition" and result.reason == "gripper error: hardware error bits 0x20"
    else:
        assert hw[0]["kind"] == "warning" and result.reason.startswith("grasp failed")


def test_an_obstacle_announced_during_the_carry_is_cleared_and_the_object_delivered(skill_path, tmp_path,
                                                                                    learned_skill):
    """Pick and place with 20 g and no obstacle known at the start; one is announced
    when the carry has run 20 % of its path (a point of the motion, whatever the grasp
    took): the reaction is swapped in, the tool clears the box by 5 mm, the reference
    stays continuous and the object arrives."""
    from reflexd.daemon.loop.react import ScriptedObstacle
    from reflexd.daemon.loop.runner import TaskScript
    from reflexd.skills.generalize import box_clearance, generalize, obstacle_box

    cube = (0.13, 0.046, 0.04)
    s, g = np.array([0.04, 0.06, 0.005]), np.array([0.18, 0.04, 0.005])
    plain = generalize(learned_skill, s, g, dt_s=1e-3)
    k = int(np.argmax((plain.x - s) @ (g - s) / float(np.sum((g - s) ** 2)) >= 0.2))
    log = tmp_path / "run.mcap"
    cfg = config(skill_path, log, **{"gripper.payload_kg": 0.02, "sim.obstacles_m": [list(cube)]})
    cfg = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, obstacle_m=None))  # none known
    result = Runner(cfg, serve_socket=False,
                    script=TaskScript([ScriptedObstacle(k, cube, None, None, on_reference=True)])).run()
    assert result.state == State.IDLE and result.reason == "task done", result.reason
    _, msgs = read(log)
    why = reasons(msgs["/events"])
    assert why.index("pick and place: grasp confirmed") < why.index("obstacle announced") \
        < why.index("obstacle reaction") < why.index("pick and place: at the goal, releasing")
    ann = next(e for e in msgs["/events"] if e["reason"] == "obstacle announced")["detail"]
    assert int(ann["k_request"]) == k and int(ann["k_swap"]) == k + 100
    lo, hi = obstacle_box(learned_skill, np.array(cube))
    tip = []
    refs = []
    with open(log, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=["/arm/state", "/reference"]):
            d = json.loads(m.data)
            (tip if ch.topic == "/arm/state" else refs).append(
                d["p_board_tool_m"] if ch.topic == "/arm/state" else d["p_board_m"])
    tip, refs = np.array(tip), np.array(refs)
    assert box_clearance(tip, lo, hi).min() >= 0.005
    assert box_clearance(plain.x, lo, hi).min() < 0.005  # it was in the way
    v_max = 2.0  # m/s, far above the task's speed: no step a tick could not have made
    assert np.abs(np.diff(refs, axis=0)).max() < v_max * 1e-3
    end = np.array(msgs["/sim/object"][-1]["p_board_m"])
    assert np.linalg.norm(end[:2] - GOAL_XY) < 0.01
