"""``reflexd record --arm touch`` on the stub libHD: the operator's stylus
presses (played on the stub's button) cut one trial, recorded through the
real Touch backend in real time, with the arm held against gravity."""

from __future__ import annotations

import threading

import numpy as np
from standins.hdstub import StubHD

from reflexd.daemon.cli.commands import main
from reflexd.daemon.recording.trials import read_trial


def record_once(tmp_path, stub: StubHD, lib, name: str, extra: list[str]):
    stub.reset()
    stub.touch_like()
    stub.set_state([0.0, 0.6, 0.6])
    cfg = tmp_path / "lab.toml"
    # a command timeout of 100 ms, not the default three servo periods: the test is about
    # the gravity compensation, and on a loaded machine the recording loop may stall past
    # 3 ms, when the servo tick rightly applies zero torque and the stylus sinks
    cfg.write_text(f'[touch]\nlibrary = "{lib}"\ncommand_timeout_ms = 100.0\n')
    stop = threading.Event()

    def operator():
        # once the recorder has the device running: press to start, hold the
        # stylus still for a while, press to end
        while stub.ticks() < 200:
            if stop.wait(0.01):
                return
        for down_s, up_s in ((0.15, 0.6), (0.15, 0.5)):
            stub.set_buttons(1)
            if stop.wait(down_s):
                return
            stub.set_buttons(0)
            if stop.wait(up_s):
                return

    hand = threading.Thread(target=operator)
    hand.start()
    out = tmp_path / name
    try:
        rc = main(["record", "--arm", "touch", "--emg", "none", "--config", str(cfg), "--label", "ordinary",
                   "--trials", "1", "--timeout-s", "10", "--out", str(out), *extra])
    finally:
        stop.set()
        hand.join()
    assert rc == 0
    (path,) = sorted(out.glob("*.mcap"))
    return read_trial(path)


def test_a_trial_is_recorded_from_the_touch_stub_with_gravity_compensation(tmp_path, stub_path, stub):
    lib = stub_path
    held = record_once(tmp_path, stub, lib, "held", [])
    # the trial spans press to press: about 0.9 s of 1 kHz samples
    assert 0.7 < held.t_s[-1] < 1.5
    assert 600 < held.t_s.shape[0] < 1600
    assert np.all(held.buttons[:50] == 1) and np.any(held.buttons == 0)
    # the stylus is held against gravity: with zero torque it sinks much further
    free = record_once(tmp_path, stub, lib, "free", ["--zero-torque"])
    sink_held = np.abs(held.q_rad - held.q_rad[0]).max()
    sink_free = np.abs(free.q_rad - free.q_rad[0]).max()
    assert sink_free > 0.1 and sink_held < 0.5 * sink_free, (sink_held, sink_free)
