"""The daemon end to end on the real device backends and their stand-ins:
``--arm touch`` on the stub libHD, ``--emg myo`` on the scripted armband.

The armband drops its link one second into the run and does not advertise
again for half a second. The log must show the disconnect, the reconnect,
and the stiffness on the safe value while the EMG was stale, then on live
EMG again; the run itself goes on (EMG is not required) and ends in IDLE.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from reflexd.daemon.config.root import Config
from reflexd.daemon.loop.runner import Runner
from reflexd.daemon.safety.types import State
from reflexd.drivers.myo.emg import MyoEmg
from reflexd.drivers.myo.scripted import ArmbandScript, ScriptedArmband
from reflexd.drivers.touch.model import TouchModel
from reflexd.skills.skillfile import save_skill

START_CM = (4.0, 6.0, 0.5)
GOAL_CM = (18.0, 4.0, 0.5)


def read(path):
    events, stiff = [], []
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=["/events", "/emg/stiffness"]):
            d = json.loads(m.data)
            if ch.topic == "/events":
                events.append((m.log_time, d))
            else:
                stiff.append((m.log_time, d["source"], d["stiffness"]))
    return events, stiff


@pytest.mark.parametrize("clock", ["device", "realtime"])
def test_touch_and_myo_stand_ins_run_the_daemon_through_a_link_loss(stub_path, stub, tmp_path,
                                                                     learned_skill, clock):
    skill_path = save_skill(learned_skill, tmp_path / "skill.json")
    stub.touch_like()
    # the stylus rests 1 cm off the configured start: the task starts where it is
    stub.set_state(TouchModel().ik(np.array(START_CM) / 100.0 + [0.0, 0.01, 0.0]))
    armband = ScriptedArmband(ArmbandScript(disconnect_after_s=(1.0,), readvertise_after_s=0.5,
                                            activation=0.3))
    log = tmp_path / "run.mcap"
    cfg = Config().with_overrides(**{
        "run.arm": "touch", "run.emg": "myo", "run.clock": clock, "run.skill": str(skill_path),
        # 3 s whatever the task: its goal held after it (run.hold_s), through the link loss
        "run.duration_s": 3.0, "run.hold_s": 3.0, "run.log": str(log), "run.realtime_fifo_priority": None,
        "run.lock_memory": False, "touch.library": str(stub_path),
        "task.start_cm": START_CM, "task.goal_cm": GOAL_CM,
        # the stub's sensors are ideal: the acceleration filter can be wide
        "controller.accel_cutoff_hz": 150.0,
        # the servo callback and the loop share the GIL on a busy test machine: a
        # stall of a few tens of ms (measured on a 2-core VM during the full suite)
        # is not what this test is about, the link loss is
        "supervisor.arm_stale_ms": 25.0, "supervisor.max_consecutive_overruns": 200,
        "supervisor.max_overrun_fraction": 0.6,
        # and a loop late by more than the command timeout gets zero torque from the
        # servo tick (tests/drivers/test_touch_servo.py holds that): inside a test
        # process that has run the rest of the suite the loop stalls for more than
        # 50 ms now and then (its heap's collections), so the arm would fall here;
        # this test is about the link loss, so its commands last the longest allowed
        "touch.command_timeout_ms": 1000.0,
        "myo.scan_timeout_s": 0.5, "myo.connect_timeout_s": 10.0,
        "myo.reconnect_backoff_initial_s": 0.02, "myo.reconnect_backoff_max_s": 0.1})
    emg = MyoEmg(cfg.myo.myo_config(ble_backend=armband.backends))
    result = Runner(cfg, serve_socket=False, emg=emg).run()

    assert result.state == State.IDLE and not result.failed, result.reason
    assert result.reason == "duration reached" and result.log_drops == 0
    events, stiff = read(log)
    reasons = [d["reason"] for _, d in events]
    lost = next(t for t, d in events if d["reason"] == "EMG link lost")
    back = next(t for t, d in events if d["reason"] == "EMG link back")
    stale = next(t for t, d in events if d["reason"].startswith("EMG stale"))
    assert lost < back and stale < back, reasons
    (back_detail,) = [d["detail"] for _, d in events if d["reason"] == "EMG link back"]
    assert back_detail["device"] == "emg/myo" and back_detail["reconnects"] == "1"
    sources = np.array([s for _, s, _ in stiff])
    times = np.array([t for t, _, _ in stiff])
    # live EMG before the loss, the safe value while stale, live EMG again after the reconnect
    assert sources[0] in ("emg", "safe") and "emg" in sources[times < lost]
    safe = times[sources == "safe"]
    assert len(safe) > 100 and np.any((safe > lost) & (safe < back + 200_000_000))
    safe_value = {k for _, s, k in stiff if s == "safe"}
    assert len(safe_value) == 1
    assert "emg" in sources[times > back + 200_000_000]
    # the armband saw the whole setup twice (the reconnect replays it)
    assert armband.connections == 2
    # and the controller tracked the task on the stand-in device
    with open(log, "rb") as f:
        arm = [json.loads(m.data)["p_board_tool_m"] for _, _, m in
               make_reader(f).iter_messages(topics=["/arm/state"])]
    with open(log, "rb") as f:
        ref = [json.loads(m.data)["p_board_m"] for _, _, m in
               make_reader(f).iter_messages(topics=["/reference"])]
    n = min(len(arm), len(ref), 2500)
    err = np.linalg.norm(np.array(arm[:n]) - np.array(ref[:n]), axis=1)
    assert np.sqrt(np.mean(err**2)) < 6e-3
    assert abs(ref[0][1] - (START_CM[1] / 100.0 + 0.01)) < 3e-3  # the reference began at the tool
