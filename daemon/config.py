"""The daemon's configuration: one TOML file parsed into typed, frozen dataclasses.

Sections and keys (units in the names; defaults in the dataclasses below)::

    [run]         arm, emg, skill, clock, rate_hz, duration_s, pacing, log,
                  log_required, log_rotate_mb, log_rotate_s, socket,
                  realtime_fifo_priority, realtime_cpu, lock_memory
    [task]        start_m | start_cm, goal_m | goal_cm, obstacle_m | obstacle_cm,
                  strategy
    [controller]  k_per_s, ks_nm_s_rad, gamma, eps_nm, phi_rad_s, law,
                  accel_cutoff_hz      (defaults: ImpedanceGains)
    [supervisor]  arm_stale_ms, emg_stale_ms, emg_required,
                  max_consecutive_overruns, stop_ramp_s, damping_nm_s_rad
    [sim]         encoder_resolution_rad, velocity_filter_hz, obstacles_m,
                  mass_scale, inertia_scale, friction_scale   (defaults: SimArmConfig)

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
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import os
import re
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import Enum, StrEnum
from pathlib import Path
from typing import Any, ClassVar

from ..drivers.errors import ReflexdError
from ..drivers.registry import ARM_BACKENDS, EMG_BACKENDS
from ..sim_backend.sim_arm_config import SimArmConfig
from ..skills.impedance import ImpedanceGains

__all__ = [
    "Clock",
    "Config",
    "ConfigError",
    "ControllerConfig",
    "Law",
    "Pacing",
    "RunConfig",
    "SimConfig",
    "SupervisorConfig",
    "TaskConfig",
    "default_socket_path",
    "load_config",
    "parse_config",
    "NO_EMG",
    "SOCKET_NAME",
    "SYSTEM_RUNTIME_DIR",
]

#: The EMG backend name that means "no EMG": stiffness comes from the skill.
NO_EMG = "none"
#: File name of the control socket inside the runtime directory.
SOCKET_NAME = "reflexd.sock"
#: The service's runtime directory (``RuntimeDirectory=reflexd``).
SYSTEM_RUNTIME_DIR = Path("/run/reflexd")
#: The TOML spelling of "no value".
_NONE = "none"
_CM_PER_M = 100.0


class ConfigError(ReflexdError, ValueError):
    """A configuration error.

    Attributes:
        key: the dotted key at fault (``"run.rate_hz"``), or None for a syntax error.
        message: what was expected and what was found.
        source: the file (or ``"<string>"``) it came from, or None for overrides.
        line, column: 1-based position of a TOML syntax error, else None.
    """

    def __init__(self, key: str | None, message: str, *, source: str | None = None,
                 line: int | None = None, column: int | None = None) -> None:
        super().__init__(key, message)
        self.key = key
        self.message = message
        self.source = source
        self.line = line
        self.column = column

    def __str__(self) -> str:
        where = self.source or ""
        if self.line is not None:
            where = f"{where}:{self.line}:{self.column}"
        parts = [p for p in (where, self.key, self.message) if p]
        return ": ".join(parts)


class Clock(StrEnum):
    """``lockstep``: simulated time, one tick per step as fast as possible
    (deterministic); ``realtime``: the loop paces the wall clock."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


class Pacing(StrEnum):
    """How a realtime tick waits for its deadline: ``sleep``, or ``spin``
    (sleep until shortly before the deadline, then busy-wait)."""

    SLEEP = "sleep"
    SPIN = "spin"


class Law(StrEnum):
    """K_imp switching law of :class:`~reflexd.skills.impedance.ImpedanceGains`."""

    BOUNDARY = "boundary"
    LITERAL = "literal"


# ---------------------------------------------------------------------------
# validators: each names the key and what it expected


def _got(v: object) -> str:
    """``v`` as the user wrote it (TOML-like)."""
    if v is None:
        return _NONE
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, Enum):
        return _got(v.value)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, Path):
        return _toml_str(str(v))
    if isinstance(v, Mapping):
        return "a table"
    if hasattr(v, "tolist") and not isinstance(v, numbers.Number):
        return _got(v.tolist())  # numpy arrays from the CLI
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_got(x) for x in v) + "]"
    return repr(v) if isinstance(v, float) else str(v)


def _suggest(word: str, candidates: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return f'; did you mean "{close[0]}"?' if close else ""


def _or_none(what: str, optional: bool) -> str:
    return f'{what} or "none"' if optional else what


_BOUNDS = {"> 0": lambda x: x > 0, ">= 0": lambda x: x >= 0, None: lambda x: True}


def _number(key: str, v: object, bound: str | None = "> 0", *, optional: bool = False) -> float | None:
    if v is None and optional:
        return None
    what = _or_none(f"a number {bound}" if bound else "a number", optional)
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise ConfigError(key, f"expected {what}, got {_got(v)}")
    x = float(v)
    if not math.isfinite(x):
        raise ConfigError(key, f"expected a finite {what[2:]}, got {_got(v)}")
    if not _BOUNDS[bound](x):
        raise ConfigError(key, f"expected {what}, got {_got(v)}")
    return x


def _integer(key: str, v: object, low: int, high: int | None = None, *,
             optional: bool = False) -> int | None:
    if v is None and optional:
        return None
    what = f"an integer from {low} to {high}" if high is not None else f"an integer >= {low}"
    what = _or_none(what, optional)
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise ConfigError(key, f"expected {what}, got {_got(v)}")
    n = int(v)
    if n < low or (high is not None and n > high):
        raise ConfigError(key, f"expected {what}, got {_got(v)}")
    return n


def _bool(key: str, v: object) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(key, f"expected true or false, got {_got(v)}")
    return v


def _choice(key: str, v: object, valid: Iterable[str]) -> str:
    valid = list(valid)
    listed = ", ".join(_toml_str(c) for c in valid)
    if not isinstance(v, str) or v not in valid:
        hint = _suggest(v, valid) if isinstance(v, str) else ""
        raise ConfigError(key, f"expected one of {listed}, got {_got(v)}{hint}")
    return v


def _enum(key: str, v: object, enum_cls: type[StrEnum]) -> Any:
    return enum_cls(_choice(key, v, [m.value for m in enum_cls]))


def _path(key: str, v: object, *, optional: bool = False) -> Path | None:
    if v is None and optional:
        return None
    if isinstance(v, os.PathLike):
        v = os.fspath(v)
    if not isinstance(v, str) or not v.strip():
        raise ConfigError(key, f"expected {_or_none('a path (a non-empty string)', optional)}, got {_got(v)}")
    return Path(v)


def _vec3(key: str, v: object, unit: str, *, optional: bool = False,
          what: str = "[x, y, z]") -> tuple[float, float, float] | None:
    if v is None and optional:
        return None
    expected = _or_none(f"3 numbers {what} in {unit}", optional)
    if isinstance(v, (str, bytes, Mapping)) or not isinstance(v, Iterable):
        raise ConfigError(key, f"expected {expected}, got {_got(v)}")
    items = list(v)
    if len(items) != 3:
        raise ConfigError(key, f"expected {expected}, got {len(items)} values {_got(v)}")
    x, y, z = (_number(f"{key}[{i}]", c, None) for i, c in enumerate(items))
    return (x, y, z)  # type: ignore[return-value]


def _obstacle(key: str, v: object, unit: str, *, optional: bool = False) -> tuple[float, float, float] | None:
    o = _vec3(key, v, unit, optional=optional, what="[x, y, height]")
    if o is not None and o[2] <= 0:
        raise ConfigError(f"{key}[2]", f"expected an obstacle height > 0 {unit}, got {_got(o[2])}")
    return o


def default_socket_path(environ: Mapping[str, str] | None = None, *,
                        system_dir: Path = SYSTEM_RUNTIME_DIR) -> Path:
    """Where the control socket is when the config does not say.

    In order: ``$RUNTIME_DIRECTORY`` (set by systemd for ``RuntimeDirectory=``;
    its first entry), the service's ``/run/reflexd`` if that folder exists (so
    a client finds a running service), ``$XDG_RUNTIME_DIR`` (a user's own
    daemon), else ``/run/reflexd``. Reads ``environ`` (default ``os.environ``).
    """
    env = os.environ if environ is None else environ
    runtime = env.get("RUNTIME_DIRECTORY", "").split(":")[0]
    if runtime:
        return Path(runtime) / SOCKET_NAME
    if system_dir.is_dir():
        return system_dir / SOCKET_NAME
    xdg = env.get("XDG_RUNTIME_DIR", "")
    if xdg:
        return Path(xdg) / SOCKET_NAME
    return system_dir / SOCKET_NAME


def _set(obj: object, name: str, value: object) -> None:
    object.__setattr__(obj, name, value)


# ---------------------------------------------------------------------------
# sections


@dataclass(frozen=True)
class RunConfig:
    """``[run]``: what runs, how fast, where it logs and listens.

    Attributes:
        arm: arm backend name (one of the registry's, e.g. ``"sim"``).
        emg: EMG backend name, or ``"none"`` (stiffness from the skill).
        skill: skill file (JSON); required by ``reflexd run`` (:meth:`Config.check_for_run`).
        clock: :class:`Clock`, ``lockstep`` or ``realtime``.
        rate_hz: control rate, Hz (> 0).
        duration_s: run length, s (> 0), or None: until the task ends.
        pacing: :class:`Pacing` of a realtime tick, ``sleep`` or ``spin``.
        log: MCAP log file, or None (no log).
        log_required: stop the run if the log writer dies.
        log_rotate_mb: start a new log file after this size, MB (10^6 bytes), or None.
        log_rotate_s: start a new log file after this duration, s, or None.
        socket: control socket path (default :func:`default_socket_path`).
        realtime_fifo_priority: SCHED_FIFO priority 1-99 asked for, or None (default scheduling).
        realtime_cpu: CPU to pin the control thread to, or None.
        lock_memory: ask for mlockall.
    """

    SECTION: ClassVar[str] = "run"
    OPTIONAL_KEYS: ClassVar[frozenset[str]] = frozenset(
        {"skill", "duration_s", "log", "log_rotate_mb", "log_rotate_s",
         "realtime_fifo_priority", "realtime_cpu"})
    PATH_KEYS: ClassVar[frozenset[str]] = frozenset({"skill", "log", "socket"})

    arm: str = "sim"
    emg: str = "sim"
    skill: Path | None = None
    clock: Clock = Clock.LOCKSTEP
    rate_hz: float = 1000.0
    duration_s: float | None = None
    pacing: Pacing = Pacing.SLEEP
    log: Path | None = None
    log_required: bool = False
    log_rotate_mb: float | None = None
    log_rotate_s: float | None = None
    socket: Path = field(default_factory=default_socket_path)
    realtime_fifo_priority: int | None = 80
    realtime_cpu: int | None = None
    lock_memory: bool = True

    def __post_init__(self) -> None:
        _set(self, "arm", _choice("run.arm", self.arm, sorted(ARM_BACKENDS)))
        _set(self, "emg", _choice("run.emg", self.emg, [*sorted(EMG_BACKENDS), NO_EMG]))
        _set(self, "skill", _path("run.skill", self.skill, optional=True))
        _set(self, "clock", _enum("run.clock", self.clock, Clock))
        _set(self, "rate_hz", _number("run.rate_hz", self.rate_hz))
        _set(self, "duration_s", _number("run.duration_s", self.duration_s, optional=True))
        _set(self, "pacing", _enum("run.pacing", self.pacing, Pacing))
        _set(self, "log", _path("run.log", self.log, optional=True))
        _set(self, "log_required", _bool("run.log_required", self.log_required))
        _set(self, "log_rotate_mb", _number("run.log_rotate_mb", self.log_rotate_mb, optional=True))
        _set(self, "log_rotate_s", _number("run.log_rotate_s", self.log_rotate_s, optional=True))
        _set(self, "socket", _path("run.socket", self.socket))
        _set(self, "realtime_fifo_priority",
             _integer("run.realtime_fifo_priority", self.realtime_fifo_priority, 1, 99, optional=True))
        _set(self, "realtime_cpu", _integer("run.realtime_cpu", self.realtime_cpu, 0, optional=True))
        _set(self, "lock_memory", _bool("run.lock_memory", self.lock_memory))

    @property
    def period_s(self) -> float:
        """The control period 1 / rate_hz, s."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class TaskConfig:
    """``[task]``: where the generalised skill goes (board frame, m).

    Attributes:
        start_m, goal_m: (x, y, z), m, or None (not given; the caller decides).
        obstacle_m: (x, y, height) of the obstacle, m, or None (no obstacle).
        strategy: a number, or a name such as ``"left-forward"`` that the
            caller resolves against the skill's strategy map; required with an obstacle.

    In a file, each coordinate may be written in centimetres instead, under
    ``start_cm``, ``goal_cm`` or ``obstacle_cm``.
    """

    SECTION: ClassVar[str] = "task"
    OPTIONAL_KEYS: ClassVar[frozenset[str]] = frozenset({"start_m", "goal_m", "obstacle_m", "strategy"})
    PATH_KEYS: ClassVar[frozenset[str]] = frozenset()
    #: key in centimetres -> field in metres
    CM_KEYS: ClassVar[Mapping[str, str]] = {
        "start_cm": "start_m", "goal_cm": "goal_m", "obstacle_cm": "obstacle_m"}

    start_m: tuple[float, float, float] | None = None
    goal_m: tuple[float, float, float] | None = None
    obstacle_m: tuple[float, float, float] | None = None
    strategy: str | float | None = None

    def __post_init__(self) -> None:
        _set(self, "start_m", _vec3("task.start_m", self.start_m, "m", optional=True))
        _set(self, "goal_m", _vec3("task.goal_m", self.goal_m, "m", optional=True))
        _set(self, "obstacle_m", _obstacle("task.obstacle_m", self.obstacle_m, "m", optional=True))
        s = self.strategy
        if isinstance(s, str):
            if not s.strip():
                raise ConfigError("task.strategy", 'expected a number or a name such as "left-forward", '
                                                   f"got {_got(s)}")
        elif s is not None:
            try:
                s = _number("task.strategy", s, None)
            except ConfigError:
                raise ConfigError("task.strategy", 'expected a number or a name such as "left-forward", '
                                                   f"got {_got(s)}") from None
        _set(self, "strategy", s)
        if self.obstacle_m is not None and self.strategy is None:
            raise ConfigError("task.strategy", "required with an obstacle (task.obstacle_m): a number "
                                               'or a name such as "left-forward"')


_GAINS = ImpedanceGains()


@dataclass(frozen=True)
class ControllerConfig:
    """``[controller]``: gains of the TDE impedance law (defaults and units:
    :class:`~reflexd.skills.impedance.ImpedanceGains`, whose defaults these are).

    Attributes:
        k_per_s: k of r = e_dot + k e, 1/s (>= 0).
        ks_nm_s_rad: k_s, N m s/rad (> 0), one number or three (per joint).
        gamma: Gamma, dimensionless (>= 0).
        eps_nm: eps, N m (>= 0).
        phi_rad_s: boundary-layer width, rad/s (> 0 with law "boundary").
        law: :class:`Law`, ``boundary`` or ``literal``.
        accel_cutoff_hz: low-pass on the differentiated velocity, Hz, or None.
    """

    SECTION: ClassVar[str] = "controller"
    OPTIONAL_KEYS: ClassVar[frozenset[str]] = frozenset({"accel_cutoff_hz"})
    PATH_KEYS: ClassVar[frozenset[str]] = frozenset()

    k_per_s: float = _GAINS.k_per_s
    ks_nm_s_rad: float | tuple[float, float, float] = _GAINS.ks_nm_s_rad
    gamma: float = _GAINS.gamma
    eps_nm: float = _GAINS.eps_nm
    phi_rad_s: float = _GAINS.phi_rad_s
    law: Law = Law(_GAINS.law)
    accel_cutoff_hz: float | None = _GAINS.accel_cutoff_hz

    def __post_init__(self) -> None:
        _set(self, "k_per_s", _number("controller.k_per_s", self.k_per_s, ">= 0"))
        ks = self.ks_nm_s_rad
        if isinstance(ks, numbers.Real) or isinstance(ks, (str, Mapping)) or ks is None:
            try:
                ks = _number("controller.ks_nm_s_rad", ks)
            except ConfigError:
                raise ConfigError("controller.ks_nm_s_rad", "expected a number > 0 or 3 numbers > 0 "
                                                            f"(per joint), got {_got(ks)}") from None
        else:
            ks = _vec3("controller.ks_nm_s_rad", ks, "N m s/rad", what="(per joint)")
            for i, x in enumerate(ks):  # type: ignore[arg-type]
                _number(f"controller.ks_nm_s_rad[{i}]", x)
        _set(self, "ks_nm_s_rad", ks)
        for name in ("gamma", "eps_nm", "phi_rad_s"):
            _set(self, name, _number(f"controller.{name}", getattr(self, name), ">= 0"))
        _set(self, "law", _enum("controller.law", self.law, Law))
        if self.law is Law.BOUNDARY and self.phi_rad_s <= 0:
            raise ConfigError("controller.phi_rad_s", 'expected a number > 0 with controller.law = '
                                                      f'"boundary", got {_got(self.phi_rad_s)}')
        _set(self, "accel_cutoff_hz", _number("controller.accel_cutoff_hz", self.accel_cutoff_hz,
                                              optional=True))
        try:
            self.gains()
        except ValueError as e:  # a rule of ImpedanceGains this module does not know yet
            raise ConfigError("controller", str(e)) from e

    def gains(self, *, tde: bool = True) -> ImpedanceGains:
        """These gains as the law's :class:`ImpedanceGains`."""
        return ImpedanceGains(k_per_s=self.k_per_s, ks_nm_s_rad=self.ks_nm_s_rad, gamma=self.gamma,
                              eps_nm=self.eps_nm, phi_rad_s=self.phi_rad_s, law=str(self.law),
                              accel_cutoff_hz=self.accel_cutoff_hz, tde=tde)


@dataclass(frozen=True)
class SupervisorConfig:
    """``[supervisor]``: the safety supervisor's limits.

    Attributes:
        arm_stale_ms: largest age of the arm's state, ms (> 0).
        emg_stale_ms: largest age of the newest EMG sample, ms (> 0).
        emg_required: a stale or lost EMG stops the run (else: stiffness falls
            back to the skill's and the run goes on).
        max_consecutive_overruns: missed deadlines in a row that trip the supervisor (>= 1).
        stop_ramp_s: time a stop takes to ramp to zero torque, s (>= 0).
        damping_nm_s_rad: joint damping of the safe command during the ramp, N m s/rad (>= 0).
    """

    SECTION: ClassVar[str] = "supervisor"
    OPTIONAL_KEYS: ClassVar[frozenset[str]] = frozenset()
    PATH_KEYS: ClassVar[frozenset[str]] = frozenset()

    arm_stale_ms: float = 5.0
    emg_stale_ms: float = 100.0
    emg_required: bool = False
    max_consecutive_overruns: int = 10
    stop_ramp_s: float = 0.2
    damping_nm_s_rad: float = 0.01

    def __post_init__(self) -> None:
        _set(self, "arm_stale_ms", _number("supervisor.arm_stale_ms", self.arm_stale_ms))
        _set(self, "emg_stale_ms", _number("supervisor.emg_stale_ms", self.emg_stale_ms))
        _set(self, "emg_required", _bool("supervisor.emg_required", self.emg_required))
        _set(self, "max_consecutive_overruns",
             _integer("supervisor.max_consecutive_overruns", self.max_consecutive_overruns, 1))
        _set(self, "stop_ramp_s", _number("supervisor.stop_ramp_s", self.stop_ramp_s, ">= 0"))
        _set(self, "damping_nm_s_rad", _number("supervisor.damping_nm_s_rad", self.damping_nm_s_rad, ">= 0"))


_SIM = SimArmConfig()


@dataclass(frozen=True)
class SimConfig:
    """``[sim]``: the simulated arm (meaning and defaults:
    :class:`~reflexd.sim_backend.sim_arm_config.SimArmConfig`, whose defaults these are).

    Attributes:
        encoder_resolution_rad: quantisation of the measured angles, rad (>= 0; 0 = off).
        velocity_filter_hz: low-pass on the measured velocity, Hz, or None.
        obstacles_m: physical obstacles on the board, each (x, y, height), m.
        mass_scale, inertia_scale: plant error factors (> 0).
        friction_scale: friction factor (>= 0).
    """

    SECTION: ClassVar[str] = "sim"
    OPTIONAL_KEYS: ClassVar[frozenset[str]] = frozenset({"velocity_filter_hz"})
    PATH_KEYS: ClassVar[frozenset[str]] = frozenset()

    encoder_resolution_rad: float = _SIM.encoder_resolution_rad
    velocity_filter_hz: float | None = _SIM.velocity_filter_hz
    obstacles_m: tuple[tuple[float, float, float], ...] = _SIM.obstacles_board_m
    mass_scale: float = _SIM.mass_scale
    inertia_scale: float = _SIM.inertia_scale
    friction_scale: float = _SIM.friction_scale

    def __post_init__(self) -> None:
        _set(self, "encoder_resolution_rad",
             _number("sim.encoder_resolution_rad", self.encoder_resolution_rad, ">= 0"))
        _set(self, "velocity_filter_hz", _number("sim.velocity_filter_hz", self.velocity_filter_hz,
                                                 optional=True))
        obs = self.obstacles_m
        if isinstance(obs, (str, bytes, Mapping)) or not isinstance(obs, Iterable):
            raise ConfigError("sim.obstacles_m", "expected a list of [x, y, height] in m, "
                                                 f"got {_got(obs)}")
        _set(self, "obstacles_m", tuple(_obstacle(f"sim.obstacles_m[{i}]", o, "m")  # type: ignore[misc]
                                        for i, o in enumerate(obs)))
        _set(self, "mass_scale", _number("sim.mass_scale", self.mass_scale))
        _set(self, "inertia_scale", _number("sim.inertia_scale", self.inertia_scale))
        _set(self, "friction_scale", _number("sim.friction_scale", self.friction_scale, ">= 0"))

    def arm_config(self, rate_hz: float, **extra: Any) -> SimArmConfig:
        """The simulated arm's :class:`SimArmConfig` at ``rate_hz`` (Hz); ``extra``
        sets the SimArmConfig fields this section does not have (tests, benchmarks)."""
        return SimArmConfig(rate_hz=rate_hz, encoder_resolution_rad=self.encoder_resolution_rad,
                            velocity_filter_hz=self.velocity_filter_hz,
                            obstacles_board_m=self.obstacles_m, mass_scale=self.mass_scale,
                            inertia_scale=self.inertia_scale, friction_scale=self.friction_scale,
                            **extra)


_Section = RunConfig | TaskConfig | ControllerConfig | SupervisorConfig | SimConfig
_SECTIONS: dict[str, type[Any]] = {
    "run": RunConfig,
    "task": TaskConfig,
    "controller": ControllerConfig,
    "supervisor": SupervisorConfig,
    "sim": SimConfig,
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
        if isinstance(value, str) and value == _NONE and name in cls.OPTIONAL_KEYS:
            value = None
        elif key in cm_keys:
            check = _obstacle if name == "obstacle_m" else _vec3
            v = check(f"{sec}.{key}", value, "cm")
            value = tuple(c / _CM_PER_M for c in v)  # type: ignore[union-attr]
        elif name in cls.PATH_KEYS and base_dir is not None and isinstance(value, str) and value.strip():
            value = base_dir / value  # an absolute value replaces base_dir
        out[name] = value
    return out


def _unknown_keys(keys: list[str], valid: list[str]) -> ConfigError:
    """An error naming every unknown key, each with its closest valid key."""
    msg = "unknown key" + _suggest(keys[0], valid)
    others = []
    for k in keys[1:]:
        hint = _suggest(k, valid)
        others.append(f"{k} ({hint[2:]})" if hint else k)
    if others:
        msg += "; also unknown: " + ", ".join(others)
    return ConfigError(keys[0], msg)


@dataclass(frozen=True)
class Config:
    """The whole configuration (:func:`load_config`, :func:`parse_config`).

    Attributes:
        run, task, controller, supervisor, sim: one frozen dataclass per section.
    """

    run: RunConfig = field(default_factory=RunConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    sim: SimConfig = field(default_factory=SimConfig)

    def __post_init__(self) -> None:
        for name, cls in _SECTIONS.items():
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(name, f"expected a {cls.__name__}, got {getattr(self, name)!r}")
        if self.supervisor.emg_required and self.run.emg == NO_EMG:
            raise ConfigError("supervisor.emg_required",
                              'true needs an EMG backend, but run.emg = "none"')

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
        if r.skill is None:
            raise ConfigError("run.skill", "required to run: the skill file (JSON) to execute")
        if r.log is None:
            for key, value in (("log_required", r.log_required or None), ("log_rotate_mb", r.log_rotate_mb),
                               ("log_rotate_s", r.log_rotate_s)):
                if value is not None:
                    raise ConfigError(f"run.{key}", f"is {_got(value)} but run.log is none "
                                                    "(give a log file)")
        return self

    def to_toml(self) -> str:
        """This configuration as TOML, every key written (None as ``"none"``,
        coordinates in metres). ``parse_config(cfg.to_toml()) == cfg``."""
        lines = ["# reflexd configuration"]
        for sec in _SECTIONS:
            obj = getattr(self, sec)
            lines.append("")
            lines.append(f"[{sec}]")
            for f in dataclasses.fields(obj):
                lines.append(f"{f.name} = {_toml_value(getattr(obj, f.name))}")
        return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------
# TOML out and in


def _toml_str(s: str) -> str:
    out = ['"']
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _toml_value(v: object) -> str:
    if v is None:
        return _toml_str(_NONE)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, Enum):
        return _toml_str(str(v.value))
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, Path):
        return _toml_str(str(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)  # shortest repr: parses back to the same float
    if isinstance(v, tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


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
        raise ConfigError(unknown[0], f"{noun}{_suggest(unknown[0], sections)} "
                                      f"(valid: {', '.join(f'[{s}]' for s in sections)})")
    kwargs: dict[str, _Section] = {}
    for sec, cls in _SECTIONS.items():
        table = data.get(sec, {})
        if not isinstance(table, Mapping):
            raise ConfigError(sec, f"expected a table [{sec}], got {_got(table)}")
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
