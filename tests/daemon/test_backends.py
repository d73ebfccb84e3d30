"""The daemon's backend tables: every name loads a class of its kind, unknown names
list the valid ones, a missing library is BackendUnavailable, importing reflexd
pulls in no device library, and the drivers know nothing of what composes them."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from reflexd.daemon.loop import backends
from reflexd.drivers.actuator import JointActuator
from reflexd.drivers.arm import Arm
from reflexd.drivers.emg import Emg
from reflexd.drivers.errors import BackendUnavailable
from reflexd.drivers.gripper import Gripper

ROOT = Path(__file__).resolve().parents[2]

TABLES = [
    (backends.ARM_BACKENDS, backends.arm_backend, Arm),
    (backends.EMG_BACKENDS, backends.emg_backend, Emg),
    (backends.GRIPPER_BACKENDS, backends.gripper_backend, Gripper),
    (backends.ACTUATOR_BACKENDS, backends.actuator_backend, JointActuator),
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
    monkeypatch.setitem(backends.ARM_BACKENDS, "ghost", "reflexd.drivers.no_such_module:Ghost")
    with pytest.raises(BackendUnavailable, match="arm backend 'ghost' is unavailable") as e:
        backends.arm_backend("ghost")
    assert isinstance(e.value.__cause__, ImportError)


def test_an_entry_of_the_wrong_kind_is_refused(monkeypatch):
    monkeypatch.setitem(backends.ARM_BACKENDS, "armband", backends.EMG_BACKENDS["sim"])
    with pytest.raises(TypeError, match="arm backend 'armband'.* is not a subclass of Arm"):
        backends.arm_backend("armband")


def test_the_configuration_accepts_exactly_the_table_names():
    from reflexd.daemon.config.sections import RunConfig
    from reflexd.daemon.config.values import ConfigError

    for arm in backends.ARM_BACKENDS:
        assert RunConfig(arm=arm).arm == arm
    for emg in [*backends.EMG_BACKENDS, "none"]:
        assert RunConfig(emg=emg).emg == emg
    with pytest.raises(ConfigError, match="run.arm"):
        RunConfig(arm="nonesuch")


@pytest.mark.parametrize("modules", [
    "reflexd, reflexd.daemon.loop.backends, reflexd.daemon.cli.commands",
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


def test_the_drivers_name_neither_the_simulation_nor_the_daemon():
    # a thread's ``daemon=`` flag is threading's word, not the package
    word = re.compile(r"sim_backend|\bdaemon\b(?!=)")
    found = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}"
             for p in sorted((ROOT / "drivers").rglob("*.py"))
             for i, line in enumerate(p.read_text().splitlines(), 1) if word.search(line)]
    assert not found, found


# -- composition: what the daemon builds from a name, and what it asks of the backend ----------

def test_each_arm_backend_states_its_time_base_on_the_class():
    from reflexd.daemon.loop.backends import arm_runs_in_real_time
    from reflexd.drivers.types import TimeBase

    bases = {name: backends.arm_backend(name).time_base for name in backends.ARM_BACKENDS}
    assert bases == {"sim": TimeBase.SIMULATED, "touch": TimeBase.MONOTONIC}
    # `reflexd devices --arm X` moves a lockstep clock to realtime for a device arm only
    assert arm_runs_in_real_time("touch") and not arm_runs_in_real_time("sim")
    assert not arm_runs_in_real_time("nonesuch")  # left for the configuration to refuse


def test_the_device_clock_is_the_arms_servo_clock():
    import numpy as np

    from reflexd.daemon.config.sections import RunConfig
    from reflexd.daemon.loop.setup import make_clock
    from reflexd.drivers.touch.model import TouchModel
    from reflexd.drivers.types import TimeBase

    class ServoArm(Arm):
        backend = "servo"
        time_base = TimeBase.MONOTONIC
        clock = object()
        limits = property(lambda self: TouchModel().limits)
        model = property(lambda self: TouchModel())
        period_s = property(lambda self: 1e-3)

        def servo_clock(self):
            return self.clock

        def _open(self): ...
        def _close(self): ...
        def _read(self): ...
        def _write(self, tau_nm: np.ndarray): ...

    run = RunConfig(arm="touch", clock="device")
    arm = ServoArm()
    assert make_clock(run, arm) is ServoArm.clock
    sim = backends.arm_backend("sim")()
    assert sim.servo_clock() is None
    with pytest.raises(ValueError, match='"device" needs an arm with a servo loop of its own'):
        make_clock(run, sim)
    with pytest.raises(ValueError, match='"device" needs an arm with a servo loop of its own'):
        make_clock(run, None)


def test_build_arm_configures_each_backend_from_its_section():
    import numpy as np

    from reflexd.daemon.config.root import Config
    from reflexd.daemon.loop.setup import build_arm
    from reflexd.drivers.touch.model import TouchModel

    p0 = np.array([0.05, 0.06, 0.005])
    cfg = Config().with_overrides(**{"run.rate_hz": 500.0})
    sim = build_arm(cfg, p0, np.array([0.1, 0.05, 0.02]))
    assert sim.backend == "sim" and sim.period_s == pytest.approx(2e-3)
    np.testing.assert_allclose(sim.config.initial_q_rad(), TouchModel().ik(p0))
    assert sim.config.obstacles_board_m == ((0.1, 0.05, 0.02),)
    touch = build_arm(cfg.with_overrides(**{"run.arm": "touch", "run.clock": "realtime"}), p0, None)
    assert touch.backend == "touch" and touch.config.rate_hz == 500.0 and not touch.is_open
