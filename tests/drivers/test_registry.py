"""The backend registry: every name loads a class of its kind, unknown names
list the valid ones, and importing reflexd pulls in no device library."""

from __future__ import annotations

import subprocess
import sys

import pytest
from reflexd.drivers import registry
from reflexd.drivers.actuator import JointActuator
from reflexd.drivers.arm import Arm
from reflexd.drivers.emg import Emg
from reflexd.drivers.gripper import Gripper

TABLES = [
    (registry.ARM_BACKENDS, registry.arm_backend, Arm),
    (registry.EMG_BACKENDS, registry.emg_backend, Emg),
    (registry.GRIPPER_BACKENDS, registry.gripper_backend, Gripper),
    (registry.ACTUATOR_BACKENDS, registry.actuator_backend, JointActuator),
]


@pytest.mark.parametrize("table, load, base", TABLES, ids=["arm", "emg", "gripper", "actuator"])
def test_every_registered_name_is_a_backend_of_its_kind(table, load, base):
    for name in table:
        cls = load(name)
        assert issubclass(cls, base) and cls.backend == name, name


@pytest.mark.parametrize("table, load, base", TABLES, ids=["arm", "emg", "gripper", "actuator"])
def test_an_unknown_name_lists_the_valid_ones(table, load, base):
    with pytest.raises(ValueError, match="valid: " + ", ".join(sorted(table))):
        load("nonesuch")


def test_a_missing_library_is_backend_unavailable(monkeypatch):
    monkeypatch.setitem(registry.ARM_BACKENDS, "ghost", "reflexd.drivers.no_such_module:Ghost")
    with pytest.raises(registry.BackendUnavailable, match="arm backend 'ghost' is unavailable") as e:
        registry.arm_backend("ghost")
    assert isinstance(e.value.__cause__, ImportError)


@pytest.mark.parametrize("modules", [
    "reflexd, reflexd.drivers.registry, reflexd.daemon.cli.commands",
    "reflexd.drivers, reflexd.drivers.touch, reflexd.drivers.myo, reflexd.drivers.dynamixel, "
    "reflexd.drivers.mitcan",
    "reflexd.skills",
    "reflexd.sim_backend, reflexd.sim_backend.demonstrator",
    "reflexd.daemon, reflexd.daemon.cli, reflexd.daemon.runlog, reflexd.daemon.loop, "
    "reflexd.daemon.recording, reflexd.daemon.control, reflexd.daemon.config, reflexd.daemon.safety",
])
def test_importing_reflexd_imports_no_device_library(modules):
    code = (f"import sys, {modules}\n"
            "bad = [m for m in ('pybullet', 'bleak', 'can', 'serial', 'dbus_fast', 'matplotlib')"
            " if m in sys.modules]\n"
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
