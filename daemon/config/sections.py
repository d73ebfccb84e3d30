"""The configuration's sections: one frozen, self-validating dataclass per TOML table.

:class:`RunConfig` (``[run]``), :class:`TaskConfig` (``[task]``) and
:class:`ControllerConfig` (``[controller]``) hold what belongs to a run, and
:class:`ControlConfig` (``[control]``) the control socket's access and limits; their
fields are the keys, their defaults the defaults, and each checks its values on
construction with the checks of :mod:`reflexd.daemon.config.values`.
:class:`SupervisorSection` (``[supervisor]``) and :class:`SimSection`
(``[sim]``) are derived from the components' own settings
(:class:`~reflexd.daemon.safety.types.SupervisorConfig`,
:class:`~reflexd.sim_backend.arm_config.SimArmConfig`) by
:func:`reflexd.daemon.config.loader.derived_section`. The file's rules and
:class:`~reflexd.daemon.config.root.Config` are in :mod:`reflexd.daemon.config.root`.
"""

from __future__ import annotations

import numbers
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from reflexd.checks import Bounds
from reflexd.daemon.config.loader import Key, derived_section
from reflexd.daemon.config.values import (
    AUTO_CPU,
    NO_EMG,
    NONNEGATIVE,
    POSITIVE,
    ClockKind,
    ConfigError,
    LawKind,
    check_bool,
    check_choice,
    check_enum,
    check_integer,
    check_number,
    check_obstacle,
    check_path,
    check_vec3,
    default_socket_path,
    set_field,
    spell,
    toml_str,
)
from reflexd.daemon.loop.backends import ARM_BACKENDS, EMG_BACKENDS
from reflexd.daemon.loop.clock import Pacing
from reflexd.daemon.runlog.live import parse_address
from reflexd.daemon.safety.types import SupervisorConfig
from reflexd.sim_backend.arm_config import SimArmConfig
from reflexd.skills.impedance import ImpedanceGains

__all__ = [
    "DURATION_S",
    "OVERRUN_WINDOW_TICKS",
    "SERVED_LOG_LIMITS",
    "RATE_HZ",
    "ControlConfig",
    "ControllerConfig",
    "LogLimits",
    "RunConfig",
    "SimSection",
    "SupervisorSection",
    "TaskConfig",
]


#: ``run.rate_hz``, Hz. The Touch's servo loop runs at 1 kHz; 10 kHz is ten times
#: that and still leaves a 100 us period for a tick that costs tens of us (the
#: simulated arm is stepped at the control rate); below 1 Hz nothing is controlled.
#: The planned reference has one sample per tick, so its length follows from this bound.
RATE_HZ = Bounds(ge=1.0, le=10_000.0)
#: ``run.duration_s``, s: up to a day; a daemon that runs longer serves its tasks
#: (``--serve``) and is ended by a stop, not by a duration.
DURATION_S = Bounds(gt=0.0, le=86_400.0)
#: ``run.hold_s``, s: a hold of the goal after the task, bounded as a run is
HOLD_S = Bounds(ge=0.0, le=86_400.0)


def _in_range(key: str, v: float | None, bounds: Bounds) -> float | None:
    """``v`` (already a finite number > 0, or None) within ``bounds``.

    Raises:
        ConfigError: ``key: expected a number in [1, 10000], got 1e+09``.
    """
    return v if v is None else check_number(key, v, bounds)


@dataclass(frozen=True)
class LogLimits:
    """Where a run's log rotates, how much of it is kept and how much free space it
    leaves (:meth:`RunConfig.log_limits`); None: no limit.

    Attributes:
        rotate_bytes: a new part at the first chunk boundary past this size, bytes.
        rotate_s: a new part this long after the part's first message, s of log time.
        retain_bytes: the oldest parts are deleted while all parts exceed this, bytes.
        min_free_bytes: logging stops (the file finished) below this free space, bytes.
    """

    rotate_bytes: int | None = None
    rotate_s: float | None = None
    retain_bytes: int | None = None
    min_free_bytes: int | None = None


#: A serving daemon's log limits when the keys leave them unset. A 1 kHz run logs about
#: 0.57 MB/s (about 570 bytes of zstd-compressed JSON per tick), 49 GB a day: a part
#: of 256 MB every 7 to 8 minutes (or every hour when less is logged), 10 GB of them
#: kept (about 5 hours at the full rate, the newest 40 parts), and logging stops,
#: finishing a valid file, before the filesystem has less than 500 MB free.
SERVED_LOG_LIMITS = LogLimits(rotate_bytes=256_000_000, rotate_s=3600.0,
                              retain_bytes=10_000_000_000, min_free_bytes=500_000_000)


# ---------------------------------------------------------------------------
# sections


@dataclass(frozen=True)
class RunConfig:
    """``[run]``: what runs, how fast, where it logs and listens.

    Attributes:
        arm: arm backend name (a key of the daemon's ``ARM_BACKENDS``, e.g. ``"sim"``).
        emg: EMG backend name, or ``"none"`` (stiffness from the skill).
        skill: skill file (JSON); required by ``reflexd run`` (:meth:`Config.check_for_run`).
        clock: :class:`ClockKind`, ``lockstep`` or ``realtime``.
        rate_hz: control rate, Hz, in [1, 10000] (:data:`RATE_HZ` says why).
        duration_s: the most the run lasts, s, in (0, 86400] (:data:`DURATION_S`), or None: no
            bound. An upper bound, never an extension: the run ends when its task ends
            (and ``hold_s`` has passed) or when the duration is reached, whichever is first.
        hold_s: how long the arm holds the task's end (the goal) once the task is done
            before the run stops, s, in [0, 86400] (default 0: the run ends with its task;
            a serving daemon holds after each task). A hold is asked for, never implied
            by a long ``duration_s``.
        pacing: :class:`~reflexd.daemon.loop.clock.Pacing` of a realtime tick, ``sleep`` or ``spin``.
        spin_margin_us: with ``spin`` pacing, how long before each deadline the
            sleep ends and the busy-wait begins, us (>= 0). A wider margin
            absorbs the scheduler's late wake-ups at the price of one busy CPU
            for that share of the period (benchmarks/loop.py shows both); a
            margin of a period or more busy-waits the whole period.
        log: MCAP log file, or None (no log).
        log_required: stop the task if the log stops (the writer dies, the disk is
            full, the free space falls below ``log_min_free_mb``).
        log_overwrite: replace an existing log (and its rotated parts); without it
            a run whose log exists is refused (``reflexd run --overwrite``).
        log_rotate_mb: start a new log file after this size, MB (10^6 bytes).
        log_rotate_s: start a new log file after this duration, s.
        log_retain_mb: delete the log's oldest parts (never the live one) while all
            of its parts together exceed this, MB.
        log_min_free_mb: stop logging (and finish a valid file) when the log's
            filesystem has less free space than this, MB.

        For the four limits, None (unset, ``"none"``) takes the default of
        :meth:`log_limits` (set for a serving daemon, off otherwise) and 0 turns the
        limit off even when serving.
        socket: control socket path (default, and ``"none"``: :func:`default_socket_path`).
        state_dir: where a FAULT or ESTOP is latched across restarts
            (:class:`~reflexd.daemon.safety.latch.StopLatch`), or None for
            :func:`~reflexd.daemon.config.values.default_state_dir`.
        realtime_fifo_priority: SCHED_FIFO priority 1-99 asked for, or None (default scheduling).
        realtime_cpu: CPU to pin the control thread to; ``"auto"`` (the default): the
            highest-numbered CPU the daemon may use, when it may use two or more
            (CPU 0 takes most of a machine's housekeeping; a CPU kept for the loop
            with ``isolcpus=`` is as a rule the last); None (``"none"``): no pinning.
            A pinned loop keeps its CPU to itself: the log writer runs on the
            others, and ``idle_poll`` keeps only that CPU polling. Two daemons on one
            machine each need a CPU of their own.
        lock_memory: ask for mlockall.
        idle_poll: keep the CPUs the loop runs on out of their idle state while it
            runs in real time (:mod:`~reflexd.daemon.loop.idle_poll`: the PM QoS
            latency request where a cpuidle driver is active, else a SCHED_IDLE
            poller per CPU; each polled CPU is busy, at a busy CPU's power).
    """

    SECTION: ClassVar[str] = "run"
    OPTIONAL_KEYS: ClassVar[frozenset[str]] = frozenset(
        {"skill", "duration_s", "log", "log_rotate_mb", "log_rotate_s", "log_retain_mb",
         "log_min_free_mb", "realtime_fifo_priority", "realtime_cpu", "state_dir", "socket"})
    PATH_KEYS: ClassVar[frozenset[str]] = frozenset({"skill", "log", "socket", "state_dir"})

    arm: str = "sim"
    emg: str = "sim"
    skill: Path | None = None
    clock: ClockKind = ClockKind.LOCKSTEP
    rate_hz: float = 1000.0
    duration_s: float | None = None
    hold_s: float = 0.0
    pacing: Pacing = Pacing.SLEEP
    spin_margin_us: float = 200.0
    log: Path | None = None
    log_required: bool = False
    log_overwrite: bool = False
    log_rotate_mb: float | None = None
    log_rotate_s: float | None = None
    log_retain_mb: float | None = None
    log_min_free_mb: float | None = None
    socket: Path = field(default_factory=default_socket_path)
    state_dir: Path | None = None
    realtime_fifo_priority: int | None = 80
    realtime_cpu: int | str | None = AUTO_CPU
    lock_memory: bool = True
    idle_poll: bool = True

    def __post_init__(self) -> None:
        set_field(self, "arm", check_choice("run.arm", self.arm, sorted(ARM_BACKENDS)))
        set_field(self, "emg", check_choice("run.emg", self.emg, [*sorted(EMG_BACKENDS), NO_EMG]))
        set_field(self, "skill", check_path("run.skill", self.skill, optional=True))
        set_field(self, "clock", check_enum("run.clock", self.clock, ClockKind))
        # the type and the sign first (their message says "> 0"), then the stated range
        set_field(self, "rate_hz",
                  _in_range("run.rate_hz", check_number("run.rate_hz", self.rate_hz), RATE_HZ))
        set_field(self, "duration_s", _in_range(
            "run.duration_s", check_number("run.duration_s", self.duration_s, optional=True), DURATION_S))
        set_field(self, "hold_s", _in_range(
            "run.hold_s", check_number("run.hold_s", self.hold_s, NONNEGATIVE), HOLD_S))
        set_field(self, "pacing", check_enum("run.pacing", self.pacing, Pacing))
        set_field(self, "spin_margin_us",
                  check_number("run.spin_margin_us", self.spin_margin_us, NONNEGATIVE))
        set_field(self, "log", check_path("run.log", self.log, optional=True))
        set_field(self, "log_required", check_bool("run.log_required", self.log_required))
        set_field(self, "log_overwrite", check_bool("run.log_overwrite", self.log_overwrite))
        for key in ("log_rotate_mb", "log_rotate_s", "log_retain_mb", "log_min_free_mb"):
            set_field(self, key, check_number(f"run.{key}", getattr(self, key), NONNEGATIVE, optional=True))
        # "none" (None): the default rule, so one configuration serves the service and a desk
        set_field(self, "socket", default_socket_path() if self.socket is None
                  else check_path("run.socket", self.socket))
        set_field(self, "state_dir", check_path("run.state_dir", self.state_dir, optional=True))
        set_field(self, "realtime_fifo_priority",
             check_integer("run.realtime_fifo_priority", self.realtime_fifo_priority, Bounds(ge=1, le=99),
                           optional=True))
        if self.realtime_cpu != AUTO_CPU:
            if isinstance(self.realtime_cpu, str):
                raise ConfigError("run.realtime_cpu", f"expected an integer >= 0, {toml_str(AUTO_CPU)} or "
                                  f"\"none\", got {spell(self.realtime_cpu)}")
            set_field(self, "realtime_cpu",
                      check_integer("run.realtime_cpu", self.realtime_cpu, NONNEGATIVE, optional=True))
        set_field(self, "lock_memory", check_bool("run.lock_memory", self.lock_memory))
        set_field(self, "idle_poll", check_bool("run.idle_poll", self.idle_poll))

    @property
    def period_s(self) -> float:
        """The control period 1 / rate_hz, s."""
        return 1.0 / self.rate_hz

    def log_limits(self, serving: bool) -> LogLimits:
        """The log's rotation, retention and free-space floor for this run, in bytes
        and seconds (None: no limit): the keys where set, else :data:`SERVED_LOG_LIMITS`
        for a serving daemon (``serving``) and no limit for a run of one task."""
        base = SERVED_LOG_LIMITS if serving else LogLimits()

        def pick(v: float | None, default: float | None, scale: float) -> float | None:
            if v is None:
                return default
            return None if v == 0 else v * scale

        rot_b = pick(self.log_rotate_mb, base.rotate_bytes, 1e6)
        ret_b = pick(self.log_retain_mb, base.retain_bytes, 1e6)
        free_b = pick(self.log_min_free_mb, base.min_free_bytes, 1e6)
        return LogLimits(rotate_bytes=None if rot_b is None else max(1, int(rot_b)),
                         rotate_s=pick(self.log_rotate_s, base.rotate_s, 1.0),
                         retain_bytes=None if ret_b is None else int(ret_b),
                         min_free_bytes=None if free_b is None else int(free_b))


@dataclass(frozen=True)
class TaskConfig:
    """``[task]``: where the generalised skill goes (board frame, m).

    Attributes:
        start_m, goal_m: (x, y, z), m, or None (not given; the caller decides).
        obstacle_m: (x, y, height) of the obstacle, m, or None (no obstacle).
        strategy: a number, or a name such as ``"left-forward"`` that the
            caller resolves against the skill's strategy map; required with an obstacle.
        pick_place: the task is a pick and place: grasp the object at the start,
            carry it along the path, place it at the goal (needs ``[gripper]``;
            :mod:`reflexd.daemon.loop.pickplace`).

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
    pick_place: bool = False

    def __post_init__(self) -> None:
        set_field(self, "pick_place", check_bool("task.pick_place", self.pick_place))
        set_field(self, "start_m", check_vec3("task.start_m", self.start_m, "m", optional=True))
        set_field(self, "goal_m", check_vec3("task.goal_m", self.goal_m, "m", optional=True))
        set_field(self, "obstacle_m", check_obstacle("task.obstacle_m", self.obstacle_m, "m", optional=True))
        s = self.strategy
        if isinstance(s, str):
            if not s.strip():
                raise ConfigError("task.strategy", 'expected a number or a name such as "left-forward", '
                                                   f"got {spell(s)}")
        elif s is not None:
            try:
                s = check_number("task.strategy", s, Bounds())
            except ConfigError:
                raise ConfigError("task.strategy", 'expected a number or a name such as "left-forward", '
                                                   f"got {spell(s)}") from None
        set_field(self, "strategy", s)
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
        law: :class:`LawKind`, ``boundary`` or ``literal``.
        accel_cutoff_hz: low-pass on the differentiated velocity, Hz, or None.
        inertia_gain: alpha of the estimate's inertia Mb = alpha M, in (0, 1].
        tde_bound_nm: k_c, N m (> 0), one number or three (per joint): the
            estimate is bounded to |tau_e_hat| <= k_c X^sf, so that contact
            yields in proportion to 1/X^sf; None (``"none"``): unbounded.
        tde_bound_cutoff_hz: low-pass that separates the slow external part
            the bound acts on, Hz (> 0).
        tde_track_bound_nm: k_t, N m (>= 0), one number or three: while the arm
            tracks, the bound is (k_c + k_t) X^sf, so a brief push is rejected;
            0: the bound is k_c X^sf at every error.
        tde_block_error_rad: [e_on, e_off], rad (0 <= e_on < e_off): the joint
            error norm over which k_t fades out (the arm is blocked beyond e_off).

    The paper's k_s = 10, eps = 1, Gamma = 100 are accepted: the law's output
    is clamped to the actuator limits, and the law logs a warning that
    Gamma eps then saturates every joint (:meth:`ImpedanceGains.warnings`).
    """

    SECTION: ClassVar[str] = "controller"
    OPTIONAL_KEYS: ClassVar[frozenset[str]] = frozenset({"accel_cutoff_hz", "tde_bound_nm"})
    PATH_KEYS: ClassVar[frozenset[str]] = frozenset()

    k_per_s: float = _GAINS.k_per_s
    ks_nm_s_rad: float | tuple[float, float, float] = _GAINS.ks_nm_s_rad
    gamma: float = _GAINS.gamma
    eps_nm: float = _GAINS.eps_nm
    phi_rad_s: float = _GAINS.phi_rad_s
    law: LawKind = LawKind(_GAINS.law)
    accel_cutoff_hz: float | None = _GAINS.accel_cutoff_hz
    inertia_gain: float = _GAINS.inertia_gain
    tde_bound_nm: float | tuple[float, float, float] | None = _GAINS.tde_bound_nm
    tde_bound_cutoff_hz: float = _GAINS.tde_bound_cutoff_hz
    tde_track_bound_nm: float | tuple[float, float, float] = _GAINS.tde_track_bound_nm
    tde_block_error_rad: tuple[float, float] = _GAINS.tde_block_error_rad

    def __post_init__(self) -> None:
        set_field(self, "k_per_s", check_number("controller.k_per_s", self.k_per_s, NONNEGATIVE))
        set_field(self, "ks_nm_s_rad", _per_joint("controller.ks_nm_s_rad", self.ks_nm_s_rad, "N m s/rad"))
        if self.tde_bound_nm is not None:
            set_field(self, "tde_bound_nm", _per_joint("controller.tde_bound_nm", self.tde_bound_nm, "N m",
                                                       or_none=True))
        set_field(self, "inertia_gain", check_number("controller.inertia_gain", self.inertia_gain,
                                                     Bounds(gt=0, le=1)))
        set_field(self, "tde_bound_cutoff_hz", check_number("controller.tde_bound_cutoff_hz",
                                                            self.tde_bound_cutoff_hz))
        set_field(self, "tde_track_bound_nm", _per_joint("controller.tde_track_bound_nm",
                                                         self.tde_track_bound_nm, "N m", bounds=NONNEGATIVE))
        set_field(self, "tde_block_error_rad", _error_band("controller.tde_block_error_rad",
                                                           self.tde_block_error_rad))
        for name in ("gamma", "eps_nm", "phi_rad_s"):
            set_field(self, name, check_number(f"controller.{name}", getattr(self, name), NONNEGATIVE))
        set_field(self, "law", check_enum("controller.law", self.law, LawKind))
        if self.law is LawKind.BOUNDARY and self.phi_rad_s <= 0:
            raise ConfigError("controller.phi_rad_s", 'expected a number > 0 with controller.law = '
                                                      f'"boundary", got {spell(self.phi_rad_s)}')
        set_field(self, "accel_cutoff_hz", check_number("controller.accel_cutoff_hz", self.accel_cutoff_hz,
                                              optional=True))
        try:
            self.gains()
        except ValueError as e:  # a rule of ImpedanceGains this module does not know yet
            raise ConfigError("controller", str(e)) from e

    def gains(self, *, tde: bool = True) -> ImpedanceGains:
        """These gains as the law's :class:`ImpedanceGains`."""
        return ImpedanceGains(k_per_s=self.k_per_s, ks_nm_s_rad=self.ks_nm_s_rad, gamma=self.gamma,
                              eps_nm=self.eps_nm, phi_rad_s=self.phi_rad_s, law=str(self.law),
                              accel_cutoff_hz=self.accel_cutoff_hz, tde=tde,
                              inertia_gain=self.inertia_gain, tde_bound_nm=self.tde_bound_nm,
                              tde_bound_cutoff_hz=self.tde_bound_cutoff_hz,
                              tde_track_bound_nm=self.tde_track_bound_nm,
                              tde_block_error_rad=self.tde_block_error_rad)


def _per_joint(key: str, v: object, unit: str, *, or_none: bool = False,
               bounds: Bounds = POSITIVE) -> float | tuple[float, float, float]:
    """A gain within ``bounds`` (default > 0) given as one number or three (per
    joint); ``or_none``: the error also names ``"none"`` (the caller has let None through)."""
    if isinstance(v, numbers.Real) or isinstance(v, (str, Mapping)) or v is None:
        try:
            return check_number(key, v, bounds)  # type: ignore[return-value]
        except ConfigError:
            alt = ', or "none"' if or_none else ""
            raise ConfigError(key, f"expected a number {bounds} or 3 numbers {bounds} (per joint){alt}, "
                                   f"got {spell(v)}") from None
    out = check_vec3(key, v, unit, what="(per joint)")
    for i, x in enumerate(out):  # type: ignore[arg-type]
        check_number(f"{key}[{i}]", x, bounds)
    return out  # type: ignore[return-value]


def _error_band(key: str, v: object) -> tuple[float, float]:
    """``[e_on, e_off]``: two numbers with 0 <= e_on < e_off."""
    if isinstance(v, (str, bytes, Mapping)) or not isinstance(v, Iterable) or len(list(v)) != 2:
        raise ConfigError(key, f"expected [e_on, e_off], two numbers in rad with 0 <= e_on < e_off, "
                               f"got {spell(v)}")
    on, off = (check_number(f"{key}[{i}]", x, NONNEGATIVE) for i, x in enumerate(v))
    if not on < off:  # type: ignore[operator]
        raise ConfigError(key, f"expected e_on < e_off, got {spell(v)}")
    return (on, off)  # type: ignore[return-value]


#: ``control.max_clients``: the slots kept for stop, estop and status
#: (:data:`~reflexd.daemon.control.server.DEFAULT_RESERVED_CLIENTS`, 4) leave at least 4 ordinary ones.
MAX_CLIENTS = Bounds(ge=8, le=1024)
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]*\$?")


def _principals(key: str, v: object, what: str) -> tuple[str | int, ...]:
    """A list of user or group names (strings) or numeric ids (integers >= 0)."""
    if isinstance(v, (str, bytes, Mapping)) or not isinstance(v, Iterable):
        raise ConfigError(key, f"expected a list of {what} names or numeric ids, got {spell(v)}")
    out: list[str | int] = []
    for i, e in enumerate(v):
        if isinstance(e, str) and _NAME.fullmatch(e):
            out.append(e)
        elif isinstance(e, numbers.Integral) and not isinstance(e, bool) and int(e) >= 0:
            out.append(int(e))
        else:
            raise ConfigError(f"{key}[{i}]", f"expected a {what} name or a numeric id >= 0, got {spell(e)}")
    return tuple(out)


@dataclass(frozen=True)
class ControlConfig:
    """``[control]``: who may use the control socket, and how much.

    Attributes:
        allowed_users: users (names or uids) allowed besides root and the
            daemon's own user, who always are.
        allowed_groups: groups (names or gids) whose members are allowed (primary
            or supplementary group); empty: the daemon's own group. Names are
            resolved when the daemon starts, and an unknown one fails the start.
        idle_timeout_s: a client that sends no request for this long is closed, s (> 0).
        requests_per_s: each connection's sustained request rate, 1/s (> 0);
            stop and estop are never limited.
        burst: requests a connection may send at once beyond that rate (>= 1).
        max_clients: connections at once, in [8, 1024] (:data:`MAX_CLIENTS`),
            4 of them kept for stop, estop and status.
    """

    SECTION: ClassVar[str] = "control"
    OPTIONAL_KEYS: ClassVar[frozenset[str]] = frozenset()
    PATH_KEYS: ClassVar[frozenset[str]] = frozenset()

    allowed_users: tuple[str | int, ...] = ()
    allowed_groups: tuple[str | int, ...] = ()
    idle_timeout_s: float = 60.0
    requests_per_s: float = 20.0
    burst: int = 40
    max_clients: int = 32

    def __post_init__(self) -> None:
        set_field(self, "allowed_users", _principals("control.allowed_users", self.allowed_users, "user"))
        set_field(self, "allowed_groups",
                  _principals("control.allowed_groups", self.allowed_groups, "group"))
        set_field(self, "idle_timeout_s", check_number("control.idle_timeout_s", self.idle_timeout_s))
        set_field(self, "requests_per_s", check_number("control.requests_per_s", self.requests_per_s))
        set_field(self, "burst", check_integer("control.burst", self.burst, Bounds(ge=1)))
        set_field(self, "max_clients", check_integer("control.max_clients", self.max_clients, MAX_CLIENTS))


@dataclass(frozen=True)
class LiveConfig:
    """``[live]``: the live view, the run log's channels served to Foxglove over its
    WebSocket protocol by the log's writer process (:mod:`reflexd.daemon.runlog.live`).

    Attributes:
        address: ``"[HOST:]PORT"`` to listen on (host 127.0.0.1 when only a port is
            given; port 0 picks a free one), stored as ``HOST:PORT``; None: no live
            view. It needs ``run.log``: the server is the writer's.
    """

    SECTION: ClassVar[str] = "live"
    OPTIONAL_KEYS: ClassVar[frozenset[str]] = frozenset({"address"})
    PATH_KEYS: ClassVar[frozenset[str]] = frozenset()

    address: str | None = None

    def __post_init__(self) -> None:
        if self.address is None:
            return
        try:
            host, port = parse_address(self.address)  # type: ignore[arg-type]
        except ValueError as e:
            raise ConfigError("live.address", str(e)) from None
        set_field(self, "address", f"[{host}]:{port}" if ":" in host else f"{host}:{port}")

    @property
    def host_port(self) -> tuple[str, int] | None:
        """(host, port), or None without a live view."""
        return None if self.address is None else parse_address(self.address)


#: ``supervisor.overrun_window_ticks``: the supervisor keeps one entry per tick of
#: the window, so it is bounded; 10^6 ticks is over 16 min at 1 kHz.
OVERRUN_WINDOW_TICKS = Bounds(ge=1, le=1_000_000)


def _window_ticks(key: str, v: object) -> int:
    """The overrun window, an integer >= 1 (that message first), then within
    :data:`OVERRUN_WINDOW_TICKS`. Raises ConfigError naming ``key`` and the range."""
    n = check_integer(key, v, Bounds(ge=1))
    return int(check_integer(key, n, OVERRUN_WINDOW_TICKS))  # type: ignore[arg-type]


class SupervisorSection(derived_section("supervisor", SupervisorConfig, [
        "arm_stale_ms", "emg_stale_ms", "emg_required", "max_consecutive_overruns", "max_overrun_fraction",
        ("overrun_window_ticks", Key("overrun_window_ticks", _window_ticks)), "stop_ramp_s",
        "damping_nm_s_rad"])):
    """``[supervisor]``: the safety supervisor's limits, keys of
    :class:`~reflexd.daemon.safety.types.SupervisorConfig` (meaning, units,
    defaults and ranges there): ``arm_stale_ms``, ``emg_stale_ms``,
    ``emg_required``, ``max_consecutive_overruns``, ``max_overrun_fraction``,
    ``overrun_window_ticks``, ``stop_ramp_s``, ``damping_nm_s_rad``.
    :meth:`build` gives the supervisor's settings.
    """


def _obstacles(key: str, obs: object) -> tuple[tuple[float, float, float], ...]:
    if isinstance(obs, (str, bytes, Mapping)) or not isinstance(obs, Iterable):
        raise ConfigError(key, f"expected a list of [x, y, height] in m, got {spell(obs)}")
    return tuple(check_obstacle(f"{key}[{i}]", o, "m") for i, o in enumerate(obs))  # type: ignore[misc]


class SimSection(derived_section("sim", SimArmConfig, [
        "encoder_resolution_rad", "velocity_filter_hz", ("obstacles_m", Key("obstacles_board_m", _obstacles)),
        "mass_scale", "inertia_scale", "friction_scale"])):
    """``[sim]``: the simulated arm, keys of
    :class:`~reflexd.sim_backend.arm_config.SimArmConfig` (meaning, units,
    defaults and ranges there): ``encoder_resolution_rad``,
    ``velocity_filter_hz``, ``obstacles_m`` (its ``obstacles_board_m``: each
    ``[x, y, height]``, m), ``mass_scale``, ``inertia_scale``, ``friction_scale``.
    """

    def arm_config(self, rate_hz: float, **extra: Any) -> SimArmConfig:
        """The simulated arm's :class:`SimArmConfig` at ``rate_hz`` (Hz); ``extra``
        sets the SimArmConfig fields this section does not have (tests, benchmarks)."""
        return self.build(rate_hz=rate_hz, **extra)
