"""The configuration's sections: one frozen, self-validating dataclass per TOML table.

:class:`RunConfig` (``[run]``), :class:`TaskConfig` (``[task]``),
:class:`ControllerConfig` (``[controller]``), :class:`SupervisorConfig`
(``[supervisor]``) and :class:`SimConfig` (``[sim]``); their fields are the
keys, their defaults the defaults. Each checks its values on construction with
the validators of :mod:`reflexd.daemon.config.values`. The file's rules and
:class:`~reflexd.daemon.config.root.Config` are in :mod:`reflexd.daemon.config.root`,
from which every name here is importable too.
"""

from __future__ import annotations

import numbers
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from reflexd.daemon.loop.backends import ARM_BACKENDS, EMG_BACKENDS
from reflexd.sim_backend.arm_config import SimArmConfig
from reflexd.skills.impedance import ImpedanceGains
from reflexd.daemon.config.values import (
    NO_EMG,
    Clock,
    ConfigError,
    Law,
    Pacing,
    _bool,
    _choice,
    _enum,
    _got,
    _integer,
    _number,
    _obstacle,
    _path,
    _set,
    _vec3,
    default_socket_path,
)

__all__ = [
    "ControllerConfig",
    "RunConfig",
    "SimConfig",
    "SupervisorConfig",
    "TaskConfig",
]


# ---------------------------------------------------------------------------
# sections


@dataclass(frozen=True)
class RunConfig:
    """``[run]``: what runs, how fast, where it logs and listens.

    Attributes:
        arm: arm backend name (a key of the daemon's ``ARM_BACKENDS``, e.g. ``"sim"``).
        emg: EMG backend name, or ``"none"`` (stiffness from the skill).
        skill: skill file (JSON); required by ``reflexd run`` (:meth:`Config.check_for_run`).
        clock: :class:`Clock`, ``lockstep`` or ``realtime``.
        rate_hz: control rate, Hz (> 0).
        duration_s: run length, s (> 0), or None: until the task ends.
        pacing: :class:`Pacing` of a realtime tick, ``sleep`` or ``spin``.
        spin_margin_us: with ``spin`` pacing, how long before each deadline the
            sleep ends and the busy-wait begins, us (>= 0). A wider margin
            absorbs the scheduler's late wake-ups at the price of one busy CPU
            for that share of the period (benchmarks/loop.py shows both); a
            margin of a period or more busy-waits the whole period.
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
    spin_margin_us: float = 200.0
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
        _set(self, "spin_margin_us", _number("run.spin_margin_us", self.spin_margin_us, ">= 0"))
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
        max_overrun_fraction: largest share of missed deadlines over the last
            ``overrun_window_ticks`` ticks before the supervisor trips, in [0, 1].
        overrun_window_ticks: length of that window, ticks (>= 1).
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
    max_overrun_fraction: float = 0.05
    overrun_window_ticks: int = 1000
    stop_ramp_s: float = 0.2
    damping_nm_s_rad: float = 0.01

    def __post_init__(self) -> None:
        _set(self, "arm_stale_ms", _number("supervisor.arm_stale_ms", self.arm_stale_ms))
        _set(self, "emg_stale_ms", _number("supervisor.emg_stale_ms", self.emg_stale_ms))
        _set(self, "emg_required", _bool("supervisor.emg_required", self.emg_required))
        _set(self, "max_consecutive_overruns",
             _integer("supervisor.max_consecutive_overruns", self.max_consecutive_overruns, 1))
        _set(self, "max_overrun_fraction",
             _number("supervisor.max_overrun_fraction", self.max_overrun_fraction, ">= 0"))
        if self.max_overrun_fraction > 1:
            raise ConfigError("supervisor.max_overrun_fraction",
                              f"expected a number in [0, 1], got {self.max_overrun_fraction:g}")
        _set(self, "overrun_window_ticks",
             _integer("supervisor.overrun_window_ticks", self.overrun_window_ticks, 1))
        _set(self, "stop_ramp_s", _number("supervisor.stop_ramp_s", self.stop_ramp_s, ">= 0"))
        _set(self, "damping_nm_s_rad", _number("supervisor.damping_nm_s_rad", self.damping_nm_s_rad, ">= 0"))


_SIM = SimArmConfig()


@dataclass(frozen=True)
class SimConfig:
    """``[sim]``: the simulated arm (meaning and defaults:
    :class:`~reflexd.sim_backend.arm_config.SimArmConfig`, whose defaults these are).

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
