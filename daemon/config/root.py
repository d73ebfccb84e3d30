"""The daemon's configuration: one TOML file parsed into typed, frozen dataclasses.

Sections and keys (units in the names; defaults in the dataclasses of
:mod:`reflexd.daemon.config.sections` and :mod:`reflexd.daemon.config.devices`,
or of the component a section is derived from)::

    [run]         arm, emg, skill, clock, rate_hz, duration_s, hold_s, pacing, spin_margin_us,
                  log, log_required, log_rotate_mb, log_rotate_s, socket,
                  realtime_fifo_priority, realtime_cpu, lock_memory, idle_poll
    [task]        start_m | start_cm, goal_m | goal_cm, obstacle_m | obstacle_cm,
                  strategy, pick_place
    [controller]  k_per_s, ks_nm_s_rad, gamma, eps_nm, phi_rad_s, law,
                  accel_cutoff_hz, inertia_gain, tde_bound_nm,
                  tde_bound_cutoff_hz, tde_track_bound_nm,
                  tde_block_error_rad  (defaults: ImpedanceGains)
    [control]     allowed_users, allowed_groups, idle_timeout_s, requests_per_s, burst,
                  max_clients
    [supervisor]  arm_stale_ms, emg_stale_ms, emg_required, max_consecutive_overruns,
                  max_overrun_fraction, overrun_window_ticks, stop_ramp_s,
                  damping_nm_s_rad     (from: SupervisorConfig)
    [sim]         encoder_resolution_rad, velocity_filter_hz, obstacles_m,
                  mass_scale, inertia_scale, friction_scale   (from: SimArmConfig)
    [touch]       library, device_name, require_calibration, velocity_filter_hz,
                  stall_timeout_s, open_timeout_s, command_timeout_ms
                                                              (from: TouchConfig)
    [myo]         address, scan_timeout_s, connect_timeout_s, reconnect_backoff_initial_s,
                  reconnect_backoff_max_s, vibrate_on_connect (from: MyoConfig)
    [gripper]     backend, payload_kg, port, dxl_id, baudrate, current_limit_a, open_rad,
                  closed_rad, grip_current_a, grasp_min_gap_rad, grasp_current_fraction,
                  drop_margin_rad, grasp_timeout_s, release_timeout_s, settle_timeout_s,
                  settle_error_m, on_drop, on_gripper_error, poll_hz  (GripperSection)
    [live]        address                       (LiveConfig: the live view, needs run.log)

Rules:

* Every section and key is optional; a missing one takes its default. An
  unknown section or key is an error naming it, with the closest valid key.
* TOML has no null: an optional value is switched off with the string
  ``"none"`` (``duration_s = "none"``, ``realtime_fifo_priority = "none"``).
* Task coordinates carry their unit in the key, metres or centimetres
  (``start_cm = [4, 6, 0]``); the dataclass always holds metres (``start_m``).
  Giving both spellings of one coordinate is an error.
* Relative paths in a file are relative to the file's folder; relative paths
  given as overrides (CLI flags) are kept as given (relative to the caller's
  working directory).
* Every error is a :class:`ConfigError` (a ``ValueError``) whose text names
  the file, the dotted key and what was expected:
  ``reflexd.toml: run.rate_hz: expected a number > 0, got "fast"``; a TOML
  syntax error names the file, line and column.
* The dataclasses validate themselves on construction (also when built
  directly or through :func:`dataclasses.replace`), with the same messages.

Checks that flags may still complete (a skill file, a log for
``log_required``) are not made at load time but by :meth:`Config.check_for_run`.

This module holds :class:`Config`, its overrides and the TOML reading and
writing; the sections are in :mod:`reflexd.daemon.config.sections` and
:mod:`reflexd.daemon.config.devices`, the value checks, :class:`ConfigError`
and the enums in :mod:`reflexd.daemon.config.values`.
"""

from __future__ import annotations

import dataclasses
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from reflexd.daemon.config.devices import MyoSection, TouchSection
from reflexd.daemon.config.gripper import GripperSection
from reflexd.daemon.config.sections import (
    ControlConfig,
    ControllerConfig,
    LiveConfig,
    RunConfig,
    SimSection,
    SupervisorSection,
    TaskConfig,
)
from reflexd.daemon.config.values import (
    NO_EMG,
    NONE,
    STATE_DIR_PREFIX,
    ClockKind,
    ConfigError,
    check_obstacle,
    check_vec3,
    expand_state_dir,
    spell,
    suggestion,
    toml_value,
)

__all__ = ["Config", "load_config", "parse_config"]

_CM_PER_M = 100.0


_Section = (RunConfig | TaskConfig | ControllerConfig | ControlConfig | SupervisorSection | SimSection
            | TouchSection | MyoSection | GripperSection | LiveConfig)
_SECTIONS: dict[str, type[Any]] = {
    "run": RunConfig,
    "task": TaskConfig,
    "controller": ControllerConfig,
    "control": ControlConfig,
    "supervisor": SupervisorSection,
    "sim": SimSection,
    "touch": TouchSection,
    "myo": MyoSection,
    "gripper": GripperSection,
    "live": LiveConfig,
}


def _keys(cls: type[Any]) -> list[str]:
    """The keys a section accepts: its fields, then its centimetre spellings."""
    return [f.name for f in dataclasses.fields(cls)] + list(getattr(cls, "CM_KEYS", {}))


def _all_keys() -> list[str]:
    return [f"{s}.{k}" for s, cls in _SECTIONS.items() for k in _keys(cls)]


def _prepare(cls: type[Any], table: Mapping[str, Any], base_dir: Path | None) -> dict[str, Any]:
    """A section's raw ``key -> value`` as constructor arguments: unknown keys
    refused, ``"none"`` to None, centimetres to metres, file-relative paths joined."""
    sec = cls.SECTION
    valid = _keys(cls)
    unknown = [k for k in table if k not in valid]
    if unknown:
        raise _unknown_keys([f"{sec}.{k}" for k in unknown], [f"{sec}.{k}" for k in valid])
    cm_keys: Mapping[str, str] = getattr(cls, "CM_KEYS", {})
    out: dict[str, Any] = {}
    given: dict[str, str] = {}
    for key, value in table.items():
        name = cm_keys.get(key, key)
        if name in given:
            raise ConfigError(f"{sec}.{key}", f"give either {sec}.{given[name]} or {sec}.{key}, not both")
        given[name] = key
        if isinstance(value, str) and value == NONE and name in cls.OPTIONAL_KEYS:
            value = None
        elif key in cm_keys:
            check = check_obstacle if name == "obstacle_m" else check_vec3
            v = check(f"{sec}.{key}", value, "cm")
            value = tuple(c / _CM_PER_M for c in v)  # type: ignore[union-attr]
        elif name in cls.PATH_KEYS and isinstance(value, str) and value.strip():
            if name != "state_dir":
                value = expand_state_dir(f"{sec}.{key}", value, _table_state_dir(table, base_dir))
            if base_dir is not None:
                value = base_dir / value  # an absolute value replaces base_dir
        out[name] = value
    return out


def _table_state_dir(table: Mapping[str, Any], base_dir: Path | None) -> Path | None:
    """The state directory a section's own ``state_dir`` names (None: the default one)."""
    v = table.get("state_dir")
    if not isinstance(v, str) or not v.strip() or v == NONE:
        return None
    if STATE_DIR_PREFIX in v:
        raise ConfigError("run.state_dir", f"cannot be given in terms of {STATE_DIR_PREFIX}")
    return Path(v) if base_dir is None else base_dir / v


def _unknown_keys(keys: list[str], valid: list[str]) -> ConfigError:
    """An error naming every unknown key, each with its closest valid key."""
    msg = "unknown key" + suggestion(keys[0], valid)
    others = []
    for k in keys[1:]:
        hint = suggestion(k, valid)
        others.append(f"{k} ({hint[2:]})" if hint else k)
    if others:
        msg += "; also unknown: " + ", ".join(others)
    return ConfigError(keys[0], msg)


@dataclass(frozen=True)
class Config:
    """The whole configuration (:func:`load_config`, :func:`parse_config`).

    Attributes:
        run, task, controller, control, supervisor, sim, touch, myo, gripper, live: one
            frozen dataclass per section.
    """

    run: RunConfig = field(default_factory=RunConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    supervisor: SupervisorSection = field(default_factory=SupervisorSection)
    sim: SimSection = field(default_factory=SimSection)
    touch: TouchSection = field(default_factory=TouchSection)
    myo: MyoSection = field(default_factory=MyoSection)
    gripper: GripperSection = field(default_factory=GripperSection)
    live: LiveConfig = field(default_factory=LiveConfig)

    def __post_init__(self) -> None:
        for name, cls in _SECTIONS.items():
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(name, f"expected a {cls.__name__}, got {getattr(self, name)!r}")
        if self.supervisor.emg_required and self.run.emg == NO_EMG:
            raise ConfigError("supervisor.emg_required",
                              'true needs an EMG backend, but run.emg = "none"')
        if self.task.pick_place and not self.gripper.enabled:
            raise ConfigError("task.pick_place", 'true needs a gripper: set gripper.backend ("sim" or '
                                                 '"dynamixel"), or reflexd run --gripper')
        if self.gripper.backend == "sim" and self.run.arm != "sim":
            raise ConfigError("gripper.backend", f'"sim" is mounted on the simulated arm (run.arm = "sim"), '
                                                 f'but run.arm = "{self.run.arm}"')

    def with_overrides(self, **flat: Any) -> Config:
        """A copy with dotted keys replaced, e.g. from CLI flags::

            cfg.with_overrides(**{"run.rate_hz": 500.0, "task.start_m": (0.04, 0.06, 0.0)})

        Keys and values follow the file's rules (``"none"`` or None for an
        optional value; ``task.start_cm`` in centimetres); relative paths stay
        relative to the working directory. Raises :class:`ConfigError` naming
        the key. All overrides of a section apply at once, so
        ``task.obstacle_m`` and ``task.strategy`` may be given together.
        """
        by_section: dict[str, dict[str, Any]] = {}
        for key, value in flat.items():
            sec, dot, name = key.partition(".")
            if not dot or sec not in _SECTIONS or name not in _keys(_SECTIONS[sec]):
                raise _unknown_keys([key], _all_keys())
            by_section.setdefault(sec, {})[name] = value
        new: dict[str, _Section] = {}
        for sec, items in by_section.items():
            cls = _SECTIONS[sec]
            kwargs = _prepare(cls, items, base_dir=None)
            new[sec] = dataclasses.replace(getattr(self, sec), **kwargs)
        return dataclasses.replace(self, **new)

    def check_for_run(self) -> Config:
        """Raise :class:`ConfigError` unless ``reflexd run`` can start with this
        configuration (a skill file; a log when it is required or rotated). Returns self."""
        r = self.run
        self._check_clock_suits_the_arm()
        if r.skill is None:
            raise ConfigError("run.skill", "required to run: the skill file (JSON) to execute")
        if r.log is None:
            for key, value in (("log_required", r.log_required or None), ("log_rotate_mb", r.log_rotate_mb),
                               ("log_rotate_s", r.log_rotate_s)):
                if value is not None:
                    raise ConfigError(f"run.{key}", f"is {spell(value)} but run.log is none "
                                                    "(give a log file)")
            if self.live.address is not None:
                raise ConfigError("live.address", f"is {spell(self.live.address)} but run.log is none (the "
                                                  "live view is served by the log's writer: give a log file)")
        return self

    def _check_clock_suits_the_arm(self) -> None:
        """``run.clock`` against what the ``run.arm`` backend states of its time base:
        lockstep steps simulated time, which an arm sampling on its own thread (a
        device) does not follow; the device clock needs such an arm (whether it
        really has a servo loop is checked when the clock is made from it)."""
        from reflexd.daemon.loop.backends import arm_runs_in_real_time

        r = self.run
        if r.clock == ClockKind.REALTIME:
            return
        device = arm_runs_in_real_time(r.arm)
        if device and r.clock == ClockKind.LOCKSTEP:
            raise ConfigError("run.clock", f'"lockstep" steps simulated time, but the {r.arm} arm '
                                           'runs in real time: set "realtime" or "device"')
        if not device and r.clock == ClockKind.DEVICE:
            raise ConfigError("run.clock", f'"device" paces the loop by the arm\'s own servo loop, '
                                           f'which the {r.arm} arm does not have: '
                                           'set "realtime" or "lockstep"')

    def to_toml(self) -> str:
        """This configuration as TOML, every key written (None as ``"none"``,
        coordinates in metres). ``parse_config(cfg.to_toml()) == cfg``."""
        lines = ["# reflexd configuration"]
        for sec in _SECTIONS:
            obj = getattr(self, sec)
            lines.append("")
            lines.append(f"[{sec}]")
            for f in dataclasses.fields(obj):
                lines.append(f"{f.name} = {toml_value(getattr(obj, f.name))}")
        return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------
# TOML out and in



_AT = re.compile(r"\s*\(at line (\d+), column (\d+)\)\s*$")
_AT_END = re.compile(r"\s*\(at end of document\)\s*$")


def _syntax_error(e: tomllib.TOMLDecodeError, text: str, source: str) -> ConfigError:
    msg = str(e)
    m = _AT.search(msg)
    if m:
        line, col = int(m.group(1)), int(m.group(2))
        msg = msg[:m.start()]
    else:
        lines = text.split("\n")
        line, col = len(lines), len(lines[-1]) + 1
        msg = _AT_END.sub("", msg)
    return ConfigError(None, f"invalid TOML: {msg}", source=source, line=line, column=col)


def _from_tables(data: Mapping[str, Any], base_dir: Path | None) -> Config:
    unknown = [k for k in data if k not in _SECTIONS]
    if unknown:
        sections = list(_SECTIONS)
        noun = "unknown section" if len(unknown) == 1 else f"unknown sections {', '.join(unknown)}"
        raise ConfigError(unknown[0], f"{noun}{suggestion(unknown[0], sections)} "
                                      f"(valid: {', '.join(f'[{s}]' for s in sections)})")
    kwargs: dict[str, _Section] = {}
    for sec, cls in _SECTIONS.items():
        table = data.get(sec, {})
        if not isinstance(table, Mapping):
            raise ConfigError(sec, f"expected a table [{sec}], got {spell(table)}")
        kwargs[sec] = cls(**_prepare(cls, table, base_dir))
    return Config(**kwargs)  # type: ignore[arg-type]


def parse_config(text: str, source: str = "<string>", *, base_dir: str | os.PathLike[str] | None = None
                 ) -> Config:
    """Parse TOML ``text`` into a :class:`Config`.

    Args:
        text: the TOML document.
        source: its name in error messages.
        base_dir: folder that relative paths are relative to (None: kept as written).

    Raises:
        ConfigError: a syntax error (with line and column) or an invalid value
            (naming the key), prefixed with ``source``.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise _syntax_error(e, text, source) from None
    try:
        return _from_tables(data, None if base_dir is None else Path(base_dir))
    except ConfigError as e:
        e.source = source
        raise


def load_config(path: str | os.PathLike[str]) -> Config:
    """Read and parse the TOML file at ``path`` (relative paths in it are
    relative to its folder). Raises :class:`ConfigError` (also when the file
    cannot be read or is not UTF-8), naming the file."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError(None, f"cannot read the configuration: {e.strerror or e}", source=str(p)) from e
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[:e.start].count(b"\n") + 1
        col = e.start - (raw.rfind(b"\n", 0, e.start) + 1) + 1
        raise ConfigError(None, "invalid TOML: not UTF-8 text", source=str(p),
                          line=line, column=col) from None
    return parse_config(text, source=str(p), base_dir=p.parent)
