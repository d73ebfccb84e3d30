"""Tests of the daemon's TOML configuration (reflexd.daemon.config.root)."""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reflexd.daemon.config.root import Config, load_config, parse_config
from reflexd.daemon.config.sections import (
    RATE_HZ,
    ControllerConfig,
    RunConfig,
    SimSection,
    SupervisorSection,
    TaskConfig,
)
from reflexd.daemon.config.values import (
    ClockKind,
    ConfigError,
    LawKind,
    client_socket_path,
    default_socket_path,
)
from reflexd.daemon.loop.clock import Pacing
from reflexd.sim_backend.arm_config import SimArmConfig
from reflexd.skills.impedance import ImpedanceGains

EXAMPLE = Path(__file__).resolve().parents[2] / "systemd" / "reflexd.example.toml"


def error_of(text: str, source: str = "f.toml") -> ConfigError:
    with pytest.raises(ConfigError) as info:
        parse_config(text, source)
    return info.value


# ---------------------------------------------------------------------------
# the example and the defaults


def test_example_file_loads(monkeypatch):
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/reflexd")  # as the service
    cfg = load_config(EXAMPLE)
    assert cfg.run.arm == "sim"
    assert cfg.run.clock is ClockKind.REALTIME
    assert cfg.run.skill == Path("/var/lib/reflexd/skill.json")
    assert cfg.run.duration_s is None
    assert cfg.task.start_m == (0.04, 0.06, 0.0)
    assert cfg.task.obstacle_m == (0.1, 0.05, 0.04)
    assert cfg.task.strategy == "left-forward"
    assert cfg.sim.obstacles_m == ((0.1, 0.05, 0.04),)
    assert cfg.check_for_run() is cfg


def test_example_file_shows_every_key():
    data = tomllib.loads(EXAMPLE.read_text())
    cm = {"start_cm": "start_m", "goal_cm": "goal_m", "obstacle_cm": "obstacle_m"}
    for section, cls in (("run", RunConfig), ("task", TaskConfig), ("controller", ControllerConfig),
                         ("supervisor", SupervisorSection), ("sim", SimSection)):
        written = {cm.get(k, k) for k in data[section]}
        fields = {f.name for f in dataclasses.fields(cls)}
        assert written == fields, section


def test_empty_file_gives_the_defaults():
    cfg = parse_config("")
    assert cfg == Config()
    r = cfg.run
    assert (r.arm, r.emg, r.skill, r.clock, r.rate_hz, r.duration_s, r.pacing) == (
        "sim", "sim", None, ClockKind.LOCKSTEP, 1000.0, None, Pacing.SLEEP)
    assert (r.log, r.log_required, r.log_rotate_mb, r.log_rotate_s) == (None, False, None, None)
    assert (r.realtime_fifo_priority, r.realtime_cpu, r.lock_memory, r.idle_poll) == (80, "auto", True, True)
    assert r.period_s == pytest.approx(1e-3)
    assert cfg.task == TaskConfig(None, None, None, None)
    assert cfg.supervisor == SupervisorSection(5.0, 100.0, False, 10, 0.05, 1000, 0.2, 0.01)


def test_controller_defaults_are_the_laws():
    c, g = ControllerConfig(), ImpedanceGains()
    assert (c.k_per_s, c.ks_nm_s_rad, c.gamma, c.eps_nm, c.phi_rad_s, c.law, c.accel_cutoff_hz) == (
        g.k_per_s, g.ks_nm_s_rad, g.gamma, g.eps_nm, g.phi_rad_s, g.law, g.accel_cutoff_hz)
    assert c.gains() == g
    assert ControllerConfig(law="literal", ks_nm_s_rad=[0.1, 0.2, 0.3]).gains(tde=False) == ImpedanceGains(
        law="literal", ks_nm_s_rad=(0.1, 0.2, 0.3), tde=False)


def test_sim_defaults_are_the_sim_arms():
    s, a = SimSection(), SimArmConfig()
    assert (s.encoder_resolution_rad, s.velocity_filter_hz, s.obstacles_m, s.mass_scale,
            s.inertia_scale, s.friction_scale) == (
        a.encoder_resolution_rad, a.velocity_filter_hz, a.obstacles_board_m, a.mass_scale,
        a.inertia_scale, a.friction_scale)
    arm = SimSection(obstacles_m=[[0.1, 0.05, 0.04]], mass_scale=1.2).arm_config(500.0)
    assert (arm.rate_hz, arm.obstacles_board_m, arm.mass_scale) == (500.0, ((0.1, 0.05, 0.04),), 1.2)


def test_default_socket_path(tmp_path):
    xdg = tmp_path / "xdg"
    xdg.mkdir()
    assert default_socket_path({"RUNTIME_DIRECTORY": "/run/a:/run/b", "XDG_RUNTIME_DIR": str(xdg)},
                               fallback_base=tmp_path) == Path("/run/a/reflexd.sock")
    assert default_socket_path({"XDG_RUNTIME_DIR": str(xdg)}, fallback_base=tmp_path) == (
        xdg / "reflexd" / "reflexd.sock")
    # unset, empty, relative, missing or not a folder: the private fallback
    own = tmp_path / f"reflexd-{os.geteuid()}" / "reflexd.sock"
    (tmp_path / "file").write_text("")
    for xdg_value in (None, "", "run/user/7", str(tmp_path / "missing"), str(tmp_path / "file")):
        env = {} if xdg_value is None else {"XDG_RUNTIME_DIR": xdg_value}
        assert default_socket_path(env, fallback_base=tmp_path) == own, xdg_value
    assert default_socket_path({}) == Path(f"/tmp/reflexd-{os.geteuid()}/reflexd.sock")
    assert not own.parent.exists()  # only a path: nothing is created


def test_a_client_finds_the_service_when_nothing_runs_by_hand(tmp_path):
    service = tmp_path / "run-reflexd"
    env = {"XDG_RUNTIME_DIR": str(tmp_path)}
    own = tmp_path / "reflexd" / "reflexd.sock"
    assert client_socket_path(env, system_dir=service) == own  # neither: the own path, for the error
    service.mkdir()
    (service / "reflexd.sock").write_text("")
    assert client_socket_path(env, system_dir=service) == service / "reflexd.sock"
    own.parent.mkdir()
    own.write_text("")
    assert client_socket_path(env, system_dir=service) == own  # a run by hand comes first
    assert client_socket_path({"RUNTIME_DIRECTORY": "/run/x"}, system_dir=service) == (
        Path("/run/x/reflexd.sock"))


def test_socket_default_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(tmp_path))
    assert parse_config("").run.socket == tmp_path / "reflexd.sock"


# ---------------------------------------------------------------------------
# errors name the key


def test_an_error_names_the_file_the_key_and_the_value():
    e = error_of('[run]\nrate_hz = "fast"')
    assert str(e) == 'f.toml: run.rate_hz: expected a number > 0, got "fast"'


@pytest.mark.parametrize("text, key, fragment", [
    # wrong type
    ('[run]\nrate_hz = "fast"', "run.rate_hz", 'got "fast"'),
    ("[run]\nrate_hz = true", "run.rate_hz", "got true"),
    ("[run]\nlock_memory = 1", "run.lock_memory", "expected true or false, got 1"),
    ("[run]\nrealtime_fifo_priority = 80.5", "run.realtime_fifo_priority", "an integer from 1 to 99"),
    ("[run]\nskill = 3", "run.skill", "a path"),
    ('[run]\nlog = ""', "run.log", "a path"),
    ("[task]\nstrategy = true", "task.strategy", 'a name such as "left-forward"'),
    ("[sim]\nobstacles_m = 3", "sim.obstacles_m", "a list of [x, y, height]"),
    ("run = 3", "run", "expected a table [run], got 3"),
    ("[controller]\nks_nm_s_rad = \"soft\"", "controller.ks_nm_s_rad", "3 numbers > 0"),
    # out of range
    ("[run]\nrate_hz = 0", "run.rate_hz", "expected a number > 0, got 0"),
    ("[run]\nrate_hz = -1000.0", "run.rate_hz", "got -1000.0"),
    ("[run]\nrate_hz = inf", "run.rate_hz", "a finite number > 0, got inf"),
    ("[run]\nduration_s = nan", "run.duration_s", "finite"),
    ("[run]\nrealtime_fifo_priority = 100", "run.realtime_fifo_priority", "from 1 to 99"),
    ("[run]\nrealtime_cpu = -1", "run.realtime_cpu", "an integer >= 0"),
    ('[run]\nrealtime_cpu = "last"', "run.realtime_cpu",
     'expected an integer >= 0, "auto" or "none", got "last"'),
    ("[run]\nidle_poll = 1", "run.idle_poll", "expected true or false, got 1"),
    ("[supervisor]\nmax_consecutive_overruns = 0", "supervisor.max_consecutive_overruns", ">= 1"),
    ("[supervisor]\nstop_ramp_s = -0.1", "supervisor.stop_ramp_s", ">= 0"),
    ("[supervisor]\nmax_overrun_fraction = 1.5", "supervisor.max_overrun_fraction", "in [0, 1], got 1.5"),
    ("[supervisor]\noverrun_window_ticks = 0", "supervisor.overrun_window_ticks", ">= 1"),
    ("[run]\nspin_margin_us = -5", "run.spin_margin_us", ">= 0"),
    ('[touch]\nlibrary = ""', "touch.library", "a non-empty string"),
    ("[touch]\nstall_timeout_s = 0", "touch.stall_timeout_s", "> 0"),
    ("[myo]\nreconnect_backoff_max_s = 0.1", "myo.reconnect_backoff_max_s", "at least"),
    ("[controller]\ngamma = -1", "controller.gamma", ">= 0"),
    ("[controller]\nks_nm_s_rad = [0.1, 0.0, 0.1]", "controller.ks_nm_s_rad[1]", "> 0"),
    ("[controller]\nphi_rad_s = 0", "controller.phi_rad_s", 'law = "boundary"'),
    ("[sim]\nmass_scale = 0", "sim.mass_scale", "> 0"),
    ("[sim]\nobstacles_m = [[0.1, 0.05, 0.0]]", "sim.obstacles_m[0][2]", "height > 0"),
    ("[task]\nobstacle_cm = [10, 5, -4]", "task.obstacle_cm[2]", "height > 0 cm"),
    # bad enum, with a suggestion
    ('[run]\nclock = "real-time"', "run.clock",
     'expected one of "lockstep", "realtime", "device", got "real-time"; did you mean "realtime"?'),
    ('[run]\npacing = "busy"', "run.pacing", '"sleep", "spin"'),
    ('[controller]\nlaw = "literall"', "controller.law", 'did you mean "literal"?'),
    ('[run]\narm = "simm"', "run.arm", 'did you mean "sim"?'),
    ('[run]\nemg = "nope"', "run.emg", '"none"'),
    # wrong array length
    ("[task]\nstart_m = [0.1, 0.2]", "task.start_m", "expected 3 numbers [x, y, z] in m"),
    ("[task]\ngoal_cm = [1, 2, 3, 4]", "task.goal_cm", "in cm"),
    ('[task]\nstart_m = [0.1, "a", 0.2]', "task.start_m[1]", 'got "a"'),
    ("[controller]\nks_nm_s_rad = [1.0, 2.0]", "controller.ks_nm_s_rad", "got 2 values"),
    # cross-field
    ("[task]\nobstacle_m = [0.1, 0.05, 0.04]", "task.strategy", "required with an obstacle"),
    ("[task]\nstart_m = [0.1, 0.2, 0.0]\nstart_cm = [1, 2, 0]", "task.start_cm", "not both"),
    ('[run]\nemg = "none"\n[supervisor]\nemg_required = true', "supervisor.emg_required", 'run.emg = "none"'),
    # "none" only where a value is optional
    ('[run]\nrate_hz = "none"', "run.rate_hz", 'got "none"'),
    # unknown keys and sections, with a suggestion
    ("[run]\nrate = 500", "run.rate", 'unknown key; did you mean "run.rate_hz"?'),
    ("[supervisor]\narm_stale_s = 5", "supervisor.arm_stale_s",
     'unknown key; did you mean "supervisor.arm_stale_ms"?'),
    ("[task]\nstart = [1, 2, 3]", "task.start", 'unknown key; did you mean "task.start_m"?'),
    ("[sim]\nobstacles = []", "sim.obstacles", 'unknown key; did you mean "sim.obstacles_m"?'),
    ("[runn]\nrate_hz = 5", "runn", 'unknown section; did you mean "run"?'),
])
def test_every_error_names_the_key(text, key, fragment):
    e = error_of(text)
    assert e.key == key
    assert e.source == "f.toml"
    assert str(e).startswith(f"f.toml: {key}: ")
    assert fragment in str(e)


def test_all_unknown_keys_are_named():
    e = error_of("[run]\nrat_hz = 1\nqwertyuiop = 2\nsoket = 3")
    assert e.key == "run.rat_hz"
    assert "run.qwertyuiop" in str(e) and "run.soket" in str(e) and '"run.socket"' in str(e)


@pytest.mark.parametrize("text, line, column", [
    ("[run]\nrate_hz = 1000.0\narm = sim\n", 3, 7),
    ("[run]\nrate_hz = 1000.0\n[run]\n", 3, 5),
    ('[run]\narm = "sim', 2, 11),  # at the end of the document
    ("[run]\nrate_hz =", 2, 10),
])
def test_toml_syntax_errors_give_file_line_and_column(text, line, column):
    e = error_of(text, "lab.toml")
    assert (e.source, e.line, e.column, e.key) == ("lab.toml", line, column, None)
    assert str(e).startswith(f"lab.toml:{line}:{column}: invalid TOML: ")


def test_load_config_names_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[run]\n\nrate_hz = 1000.0\nclock = lockstep\n")
    with pytest.raises(ConfigError, match=r"bad\.toml:4:9: invalid TOML"):
        load_config(p)
    p.write_text('[run]\nclock = "fast"\n')
    with pytest.raises(ConfigError, match=r"bad\.toml: run\.clock: expected one of"):
        load_config(p)
    p.write_bytes(b'[run]\narm = "\xff"\n')
    with pytest.raises(ConfigError, match=r"bad\.toml:2:8: invalid TOML: not UTF-8"):
        load_config(p)
    with pytest.raises(ConfigError, match=r"missing\.toml: cannot read"):
        load_config(tmp_path / "missing.toml")


def test_config_errors_are_value_errors():
    assert isinstance(error_of('[run]\nrate_hz = "x"'), ValueError)


# ---------------------------------------------------------------------------
# values


def test_none_switches_optional_values_off():
    cfg = parse_config('[run]\nrealtime_fifo_priority = "none"\nduration_s = "none"\n'
                       '[controller]\naccel_cutoff_hz = "none"\n[sim]\nvelocity_filter_hz = "none"')
    assert cfg.run.realtime_fifo_priority is None and cfg.run.duration_s is None
    assert cfg.controller.accel_cutoff_hz is None and cfg.sim.velocity_filter_hz is None


def test_numbers_become_floats_and_centimetres_metres():
    cfg = parse_config("[run]\nrate_hz = 500\n[task]\nstart_cm = [4, 6, 0]\ngoal_m = [0.18, 0.04, 0]\n"
                       "obstacle_cm = [10, 5, 4]\nstrategy = 0.5")
    assert cfg.run.rate_hz == 500.0 and isinstance(cfg.run.rate_hz, float)
    assert cfg.task.start_m == (0.04, 0.06, 0.0)
    assert cfg.task.goal_m == (0.18, 0.04, 0.0)
    assert cfg.task.obstacle_m == (0.1, 0.05, 0.04)
    assert cfg.task.strategy == 0.5


def test_relative_paths_are_relative_to_the_file(tmp_path):
    p = tmp_path / "conf" / "reflexd.toml"
    p.parent.mkdir()
    p.write_text('[run]\nskill = "skills/s.json"\nlog = "/abs/run.mcap"\nsocket = "r.sock"\n')
    r = load_config(p).run
    assert r.skill == tmp_path / "conf" / "skills" / "s.json"
    assert r.log == Path("/abs/run.mcap")
    assert r.socket == tmp_path / "conf" / "r.sock"
    assert parse_config('[run]\nskill = "s.json"').run.skill == Path("s.json")


def test_direct_construction_validates_with_the_same_messages():
    with pytest.raises(ConfigError, match=r"^run\.rate_hz: expected a number > 0, got -1$"):
        RunConfig(rate_hz=-1)
    with pytest.raises(ConfigError, match=r"^task\.goal_m: expected 3 numbers"):
        TaskConfig(goal_m=(1.0, 2.0))
    with pytest.raises(ConfigError, match=r"^controller\.law: "):
        dataclasses.replace(ControllerConfig(), law="fuzzy")


def test_check_for_run():
    with pytest.raises(ConfigError, match=r"^run\.skill: required"):
        Config().check_for_run()
    ok = Config().with_overrides(**{"run.skill": "s.json"})
    # run.realtime_cpu: "auto" (the default), a CPU, or "none"
    assert parse_config('[run]\nrealtime_cpu = "auto"').run.realtime_cpu == "auto"
    assert parse_config("[run]\nrealtime_cpu = 1").run.realtime_cpu == 1
    assert parse_config('[run]\nrealtime_cpu = "none"').run.realtime_cpu is None
    assert ok.check_for_run() is ok
    with pytest.raises(ConfigError, match=r"^run\.log_required: .* run\.log is none"):
        ok.with_overrides(**{"run.log_required": True}).check_for_run()
    with pytest.raises(ConfigError, match=r"^run\.log_rotate_s: "):
        ok.with_overrides(**{"run.log_rotate_s": 60}).check_for_run()
    assert ok.with_overrides(**{"run.log_required": True, "run.log": "a.mcap"}).check_for_run()


@pytest.mark.parametrize(("arm", "clock", "message"), [
    ("touch", "lockstep", 'the touch arm runs in real time: set "realtime" or "device"'),
    ("sim", "device", 'which the sim arm does not have: set "realtime" or "lockstep"'),
])
def test_a_run_needs_a_clock_the_arm_can_follow(arm, clock, message):
    # the arm backend's own time base decides (a device samples on its own thread)
    cfg = Config().with_overrides(**{"run.skill": "s.json", "run.arm": arm, "run.clock": clock})
    with pytest.raises(ConfigError, match=r"^run\.clock: ") as e:
        cfg.check_for_run()
    assert message in str(e.value)
    for fine in {"touch": ("realtime", "device"), "sim": ("realtime", "lockstep")}[arm]:
        assert cfg.with_overrides(**{"run.clock": fine}).check_for_run()


# ---------------------------------------------------------------------------
# overrides


def test_overrides_replace_values_and_leave_the_original():
    base = load_config(EXAMPLE)
    new = base.with_overrides(**{"run.rate_hz": 500.0, "run.clock": "lockstep",
                                 "task.start_m": (0.05, 0.06, 0.0), "run.log": None,
                                 "run.realtime_fifo_priority": "none",
                                 "supervisor.emg_stale_ms": 50})
    assert new.run.rate_hz == 500.0 and new.run.clock is ClockKind.LOCKSTEP
    assert new.task.start_m == (0.05, 0.06, 0.0)
    assert new.run.log is None and new.run.realtime_fifo_priority is None
    assert new.supervisor.emg_stale_ms == 50.0
    assert new.task.goal_m == base.task.goal_m and new.controller == base.controller
    assert base.run.rate_hz == 1000.0 and base.run.clock is ClockKind.REALTIME


def test_overrides_accept_cli_shapes():
    import numpy as np

    cfg = Config().with_overrides(**{"task.start_cm": np.array([4.0, 6.0, 0.0]),
                                     "task.obstacle_m": np.array([0.1, 0.05, 0.04]),
                                     "task.strategy": "left-forward", "run.skill": Path("rel/s.json")})
    assert cfg.task.start_m == (0.04, 0.06, 0.0)
    assert cfg.task.obstacle_m == (0.1, 0.05, 0.04)
    assert cfg.run.skill == Path("rel/s.json")


@pytest.mark.parametrize("key, value, named, fragment", [
    ("run.rate_hz", "fast", "run.rate_hz", 'expected a number > 0, got "fast"'),
    ("run.rate_hz", -5.0, "run.rate_hz", "got -5.0"),
    ("task.start_m", (1.0, 2.0), "task.start_m", "got 2 values"),
    ("task.obstacle_m", (0.1, 0.05, 0.04), "task.strategy", "required with an obstacle"),
    ("run.rate", 500.0, "run.rate", 'did you mean "run.rate_hz"?'),
    ("rate_hz", 500.0, "rate_hz", 'did you mean "run.rate_hz"?'),
    ("runn.rate_hz", 500.0, "runn.rate_hz", 'did you mean "run.rate_hz"?'),
    ("run.emg", "none", "supervisor.emg_required", 'run.emg = "none"'),
])
def test_override_errors_name_the_flags_key(key, value, named, fragment):
    base = Config().with_overrides(**{"supervisor.emg_required": True})
    with pytest.raises(ConfigError) as info:
        base.with_overrides(**{key: value})
    assert info.value.key == named and info.value.source is None
    assert str(info.value).startswith(f"{named}: ")
    assert fragment in str(info.value)


# ---------------------------------------------------------------------------
# to_toml


def test_to_toml_round_trip_of_the_example():
    cfg = load_config(EXAMPLE)
    text = cfg.to_toml()
    assert parse_config(text) == cfg
    assert tomllib.loads(text)["run"]["duration_s"] == "none"


def test_to_toml_round_trip_of_unusual_values():
    cfg = Config().with_overrides(**{
        "run.skill": 'we"ird \\ dir/ß kill\t.json', "run.log": "rel/run.mcap", "run.duration_s": 12.5,
        "run.realtime_fifo_priority": None, "run.realtime_cpu": 3, "run.pacing": "spin",
        "run.log_rotate_mb": 1e-3, "run.socket": "/tmp/x.sock",
        "task.start_m": (1e-17, -0.0, 123456.789), "task.obstacle_m": (0.1, 0.05, 0.04),
        "task.strategy": -0.25,
        "controller.ks_nm_s_rad": (0.1, 0.2, 0.3), "controller.law": "literal", "controller.phi_rad_s": 0.0,
        "controller.accel_cutoff_hz": None,
        "supervisor.max_consecutive_overruns": 3, "supervisor.emg_required": True,
        "sim.obstacles_m": [(0.1, 0.05, 0.04), (0.12, 0.02, 0.01)], "sim.velocity_filter_hz": 100,
    })
    again = parse_config(cfg.to_toml())
    assert again == cfg
    assert again.controller.law is LawKind.LITERAL and again.task.strategy == -0.25


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=60, deadline=None)
@given(rate=st.floats(min_value=RATE_HZ.ge, max_value=RATE_HZ.le), start=st.tuples(finite, finite, finite),
       strategy=st.one_of(finite, st.text(min_size=1)), ramp=st.floats(min_value=0.0, max_value=1e6))
def test_to_toml_round_trip_property(rate, start, strategy, ramp):
    if isinstance(strategy, str) and not strategy.strip():
        strategy = "x" + strategy
    cfg = Config().with_overrides(**{"run.rate_hz": rate, "task.start_m": start, "task.strategy": strategy,
                                     "supervisor.stop_ramp_s": ramp})
    again = parse_config(cfg.to_toml())
    assert again == cfg
    pairs = zip(again.task.start_m, start, strict=True)
    signs = [math.copysign(1, a) == math.copysign(1, b) for a, b in pairs]
    assert all(signs)


# ---------------------------------------------------------------------------
# frozen


@pytest.mark.parametrize("obj, name, value", [
    (Config(), "run", RunConfig()),
    (RunConfig(), "rate_hz", 1.0),
    (TaskConfig(), "start_m", (0.0, 0.0, 0.0)),
    (ControllerConfig(), "k_per_s", 1.0),
    (SupervisorSection(), "arm_stale_ms", 1.0),
    (SimSection(), "mass_scale", 2.0),
])
def test_frozen(obj, name, value):
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(obj, name, value)


def test_sequences_are_stored_as_tuples():
    cfg = parse_config("[sim]\nobstacles_m = [[0.1, 0.05, 0.04]]\n[controller]\nks_nm_s_rad = [1, 2, 3]")
    assert cfg.sim.obstacles_m == ((0.1, 0.05, 0.04),)
    assert isinstance(cfg.sim.obstacles_m[0], tuple) and cfg.controller.ks_nm_s_rad == (1.0, 2.0, 3.0)
    hash(cfg)


def test_device_sections_build_the_drivers_configurations():
    cfg = parse_config('[run]\narm = "touch"\nclock = "device"\nemg = "myo"\n'
                       '[touch]\nlibrary = "/opt/openhaptics/lib/libHD.so"\nvelocity_filter_hz = "none"\n'
                       '[myo]\naddress = "AA:BB:CC:DD:EE:FF"\nvibrate_on_connect = false\n')
    touch = cfg.touch.touch_config(500.0)
    assert (touch.library, touch.velocity_filter_hz, touch.rate_hz) == ("/opt/openhaptics/lib/libHD.so",
                                                                        None, 500.0)
    myo = cfg.myo.myo_config()
    assert (myo.address, myo.vibrate_on_connect) == ("AA:BB:CC:DD:EE:FF", False)
    assert parse_config(cfg.to_toml()) == cfg


def test_a_malformed_myo_address_is_named_when_the_driver_config_is_built():
    cfg = parse_config('[myo]\naddress = "not-a-mac"\n')
    with pytest.raises(ConfigError) as e:
        cfg.myo.myo_config()
    assert e.value.key == "myo.address" and "not-a-mac" in str(e.value)


# ---------------------------------------------------------------------------
# stated bounds


@pytest.mark.parametrize("key, value, message", [
    ("run.rate_hz", 1e9, "expected a number in [1, 10000], got 1000000000.0"),
    ("run.rate_hz", 0.5, "expected a number in [1, 10000], got 0.5"),
    ("run.duration_s", 1e7, "expected a number > 0 and <= 86400, got 10000000.0"),
    ("supervisor.overrun_window_ticks", 10**9, "expected an integer from 1 to 1e+06, got 1000000000"),
])
def test_values_outside_their_stated_range_are_refused_naming_key_and_range(key, value, message):
    with pytest.raises(ConfigError) as e:
        Config().with_overrides(**{key: value})
    assert e.value.key == key and str(e.value) == f"{key}: {message}"


def test_the_ends_of_the_stated_ranges_are_accepted():
    cfg = Config().with_overrides(**{"run.rate_hz": 10_000.0, "run.duration_s": 86_400.0,
                                     "supervisor.overrun_window_ticks": 1_000_000})
    assert (cfg.run.rate_hz, cfg.run.duration_s) == (10_000.0, 86_400.0)
    assert Config().with_overrides(**{"run.rate_hz": 1.0}).run.rate_hz == 1.0
