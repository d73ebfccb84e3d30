"""``reflexd devices``: the report, the exit code, and the checks that touch nothing."""

from __future__ import annotations

import argparse

from reflexd.daemon.cli.commands import main
from reflexd.daemon.cli.devices import DeviceCheck, _can_interfaces, checks_for, render, run_checks
from reflexd.daemon.config.root import Config
from reflexd.drivers.probe import Finding


def _args(**kw):
    base = {"scan_s": 0.5, "gripper_port": None, "can": None}
    return argparse.Namespace(**(base | kw))


def test_nothing_configured_exits_zero_and_lists_every_device(capsys):
    assert main(["devices", "--scan-s", "0.5"]) == 0
    out = capsys.readouterr().out
    for device in ("touch", "dynamixel", "can"):
        assert f"| {device} | no |" in out
    assert "none configured" in out


def test_a_configured_device_that_is_missing_exits_one_and_says_why(capsys, tmp_path):
    # no Touch here: no tty, no libHD at this path
    cfg = tmp_path / "lab.toml"
    cfg.write_text(f'[run]\narm = "touch"\nclock = "realtime"\nemg = "none"\n'
                   f'[touch]\nlibrary = "{tmp_path / "libHD.so"}"\n')
    assert main(["devices", "--config", str(cfg), "--scan-s", "0.5"]) == 1
    out = capsys.readouterr().out
    assert "| touch | yes | MISSING |" in out and "unusable: touch" in out
    assert "cannot load" in out and str(tmp_path / "libHD.so") in out


def test_the_stub_library_loads_for_the_touch_probe(stub_path):
    lib = stub_path
    cfg = Config().with_overrides(**{"run.arm": "touch", "run.clock": "realtime",
                                     "touch.library": str(lib)})
    (check,) = [c for c in checks_for(cfg, _args()) if c.device == "touch"]
    assert check.required
    findings = check.probe()
    assert any(f.ok and "loads" in f.what for f in findings)


def test_a_probe_that_raises_becomes_a_failed_finding():
    def broken():
        raise RuntimeError("adapter on fire")

    results = run_checks([DeviceCheck("myo", True, broken),
                          DeviceCheck("can", False, lambda: [Finding("can", True, "can0 is up")])])
    (_, bad), (_, good) = results
    assert not bad[0].ok and "RuntimeError: adapter on fire" in bad[0].what
    table = render(results)
    assert "| myo | yes | MISSING |" in table and "| can | no | ok | can0 is up |" in table


def test_can_interfaces_are_read_from_sysfs_without_touching_the_bus(tmp_path):
    for name, kind, state in (("can0", "280", "up"), ("can1", "280", "down"), ("eth0", "1", "up")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "type").write_text(kind + "\n")
        (tmp_path / name / "operstate").write_text(state + "\n")
    found = _can_interfaces(tmp_path)
    assert [(f.ok, f.what) for f in found] == [(True, "CAN interface can0 is up"),
                                               (False, "CAN interface can1 is down")]
    assert "ip link set can1 up" in found[1].hint
    assert not _can_interfaces(tmp_path / "none")[0].ok


def test_the_can_bus_is_probed_only_when_named():
    cfg = Config()
    assert [c.required for c in checks_for(cfg, _args()) if c.device == "can"] == [False]
    assert [c.required for c in checks_for(cfg, _args(can="virtual:x")) if c.device == "can"] == [True]
