"""The supervisor's value types: its states, events, checks, verdicts and settings.

:class:`SupervisorConfig` is the one definition of the supervisor's settings:
the ``[supervisor]`` section of the configuration
(:mod:`reflexd.daemon.config.sections`) is derived from its fields. The state
machine is :class:`~reflexd.daemon.safety.supervisor.Supervisor`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

from reflexd.checks import bounded, check_fields, flag, vec3

__all__ = [
    "State",
    "EventKind",
    "Check",
    "Event",
    "Verdict",
    "SupervisorConfig",
    "MONITORED",
    "NS_PER_MS",
]

_NS_PER_S = 1_000_000_000
#: Nanoseconds per millisecond: the settings are in ms, the supervisor's clock in ns.
NS_PER_MS = 1_000_000


class State(enum.Enum):
    """Supervisor states (module docstring for the transitions)."""

    IDLE = "IDLE"
    ARMED = "ARMED"
    RUNNING = "RUNNING"
    STOPPING = "STOPPING"
    FAULT = "FAULT"
    ESTOP = "ESTOP"


#: States in which a failed check drives FAULT.
MONITORED = frozenset({State.ARMED, State.RUNNING, State.STOPPING})


class EventKind(enum.StrEnum):
    """What an :class:`Event` records."""

    TRANSITION = "transition"
    WARNING = "warning"


class Check(enum.StrEnum):
    """Which check or request caused an event (``Event.detail["check"]``)."""

    NAN_STATE = "nan_state"
    NAN_COMMAND = "nan_command"
    COMMAND_SHAPE = "command_shape"
    ARM_STALE = "arm_stale"
    TORQUE = "torque"
    SPEED = "speed"
    WORKSPACE = "workspace"
    EMG_STALE = "emg_stale"
    EMG_RESTART = "emg_restart"
    OVERRUNS = "overruns"
    EXCEPTION = "exception"
    REQUEST = "request"
    RAMP_DONE = "ramp_done"
    GRIPPER = "gripper"


@dataclass(frozen=True)
class Event:
    """One entry of ``/events``.

    Attributes:
        stamp_ns: when it happened, ns (the ``now_ns`` of the call).
        kind: transition or warning.
        from_state, to_state: the state before and after (equal for a warning).
        reason: plain words naming what and the numbers.
        detail: JSON-ready facts; always has ``"check"`` (a :class:`Check` value).
    """

    stamp_ns: int
    kind: EventKind
    from_state: State
    to_state: State
    reason: str
    detail: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (states and kind as strings, the stamp in ns)."""
        return {"stamp_ns": int(self.stamp_ns), "kind": self.kind.value,
                "from_state": self.from_state.value, "to_state": self.to_state.value,
                "reason": self.reason, "detail": dict(self.detail)}


@dataclass(frozen=True)
class Verdict:
    """The answer to a request (arm, start, stop, estop, reset).

    Attributes:
        accepted: whether the request was carried out; a refused one changed nothing.
        state: the state after the request.
        reason: what happened, or why it was refused.
    """

    accepted: bool
    state: State
    reason: str

    def __bool__(self) -> bool:
        return self.accepted


@dataclass(frozen=True)
class SupervisorConfig:
    """Limits and timings of the supervisor; validated on construction.

    The torque limits are the arm's (:class:`~reflexd.drivers.arm.ArmLimits`),
    given to :class:`Supervisor` next to this config.

    Attributes:
        qd_max_rad_s: per-joint speed limit (3,), rad/s, or None for the arm's
            ``ArmLimits.qd_max_rad_s``; a value can only tighten the arm's limit.
        workspace_min_board_m, workspace_max_board_m: corners of the allowed box
            for ``ArmState.p_board_tool_m`` in the board frame, m. Default: the
            21 cm x 13 cm board, from z = -0.005 m to 0.15 m.
        workspace_margin_m: the box is grown by this much on every side, m.
        arm_stale_ms: largest age ``now - ArmState.stamp_ns`` of the arm state, ms (> 0;
            :attr:`arm_stale_ns` in ns).
        emg_stale_ms: largest age of the newest EMG sample, ms (> 0; :attr:`emg_stale_ns` in ns).
        emg_required: stale EMG is a fault (True) or a warning with the safe
            stiffness fallback (False).
        max_consecutive_overruns: most deadlines missed in a row before a fault (>= 1).
        max_overrun_fraction: most missed deadlines per tick over the window, in [0, 1].
        overrun_window_ticks: length of that window, ticks (>= 1).
        stop_ramp_s: the stop ramp's duration, s (> 0); the stop is over within it.
        damping_nm_s_rad: damping D of the ramp's torque ``-D qd``, N m s/rad (>= 0).
        estop_damping: ESTOP holds ``-D qd`` instead of zero torque.
        reset_qd_max_rad_s: reset() is refused while any joint is faster, rad/s.
        history_len: arm states kept for post-mortem (:meth:`Supervisor.recent_states`).
        max_events: events kept until drained; older ones are dropped and counted.

    Raises:
        ValueError: naming the field and what it expected.
    """

    qd_max_rad_s: tuple[float, float, float] | None = None
    workspace_min_board_m: tuple[float, float, float] = (0.0, 0.0, -0.005)
    workspace_max_board_m: tuple[float, float, float] = (0.21, 0.13, 0.15)
    workspace_margin_m: float = bounded(0.02, ge=0)
    arm_stale_ms: float = bounded(5.0, gt=0)
    emg_stale_ms: float = bounded(100.0, gt=0)
    emg_required: bool = False
    max_consecutive_overruns: int = bounded(10, ge=1)
    max_overrun_fraction: float = bounded(0.05, ge=0, le=1)
    overrun_window_ticks: int = bounded(1000, ge=1)
    stop_ramp_s: float = bounded(0.2, ge=0)
    damping_nm_s_rad: float = bounded(0.01, ge=0)
    estop_damping: bool = False
    reset_qd_max_rad_s: float = bounded(0.2, ge=0)
    history_len: int = bounded(200, ge=1)
    max_events: int = bounded(1000, ge=1)

    def __post_init__(self) -> None:
        check_fields(self)
        # A configuration may hold stop_ramp_s = 0 (its key's range is >= 0), but
        # a supervisor needs a stop that takes time to ramp down.
        if self.stop_ramp_s == 0:
            raise ValueError("SupervisorConfig.stop_ramp_s must be a finite number > 0, "
                             f"got {self.stop_ramp_s!r}")
        if self.qd_max_rad_s is not None:
            qd = vec3(self.qd_max_rad_s, "SupervisorConfig.qd_max_rad_s")
            if min(qd) <= 0:
                raise ValueError(f"SupervisorConfig.qd_max_rad_s must be > 0, got {self.qd_max_rad_s!r}")
            object.__setattr__(self, "qd_max_rad_s", qd)
        lo = vec3(self.workspace_min_board_m, "SupervisorConfig.workspace_min_board_m")
        hi = vec3(self.workspace_max_board_m, "SupervisorConfig.workspace_max_board_m")
        if any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise ValueError("SupervisorConfig.workspace_max_board_m must be above workspace_min_board_m "
                             f"on every axis, got {hi!r} and {lo!r}")
        object.__setattr__(self, "workspace_min_board_m", lo)
        object.__setattr__(self, "workspace_max_board_m", hi)
        for name in ("emg_required", "estop_damping"):
            object.__setattr__(self, name, flag(getattr(self, name), f"SupervisorConfig.{name}"))

    @property
    def arm_stale_ns(self) -> int:
        """``arm_stale_ms`` in ns."""
        return int(round(self.arm_stale_ms * NS_PER_MS))

    @property
    def emg_stale_ns(self) -> int:
        """``emg_stale_ms`` in ns."""
        return int(round(self.emg_stale_ms * NS_PER_MS))

    @property
    def stop_ramp_ns(self) -> int:
        """``stop_ramp_s`` in ns."""
        return int(round(self.stop_ramp_s * _NS_PER_S))
