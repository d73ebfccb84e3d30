"""The supervisor's value types: its states, events, checks, verdicts and settings.

Split from :mod:`reflexd.daemon.safety.supervisor` (which re-exports every name here)
so the state machine's module holds the machine only.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "State",
    "EventKind",
    "Check",
    "Event",
    "Verdict",
    "SupervisorConfig",
]

_NS_PER_S = 1_000_000_000
_NS_PER_MS = 1_000_000
#: Relative slack on the torque limit, as in :func:`reflexd.drivers.arm.check_torque`:
#: a command clamped exactly to the limit must pass.
_TORQUE_TOLERANCE = 1e-12
_STATE_FIELDS = ("q_rad", "qd_rad_s", "gimbal_rad", "p_board_tool_m")
_AXES = ("x", "y", "z")


class State(enum.Enum):
    """Supervisor states (module docstring for the transitions)."""

    IDLE = "IDLE"
    ARMED = "ARMED"
    RUNNING = "RUNNING"
    STOPPING = "STOPPING"
    FAULT = "FAULT"
    ESTOP = "ESTOP"


#: States in which a failed check drives FAULT.
_MONITORED = frozenset({State.ARMED, State.RUNNING, State.STOPPING})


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
    OVERRUNS = "overruns"
    EXCEPTION = "exception"
    REQUEST = "request"
    RAMP_DONE = "ramp_done"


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


class _Trip(NamedTuple):
    check: Check
    reason: str
    detail: dict[str, Any]


def _g(x: float) -> str:
    """A number for a reason: three significant digits, no trailing zeros."""
    return f"{float(x):.3g}"


def _nonfinite_word(x: float) -> str:
    return "NaN" if math.isnan(x) else "infinity"


def _check_int(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"SupervisorConfig.{name} must be an integer >= {minimum}, got {value!r}")


def _check_float(name: str, value: object, *, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"SupervisorConfig.{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < 0 or (positive and v == 0):
        raise ValueError(f"SupervisorConfig.{name} must be a finite number "
                         f"{'> 0' if positive else '>= 0'}, got {value!r}")
    return v


def _check_vec3(name: str, value: object) -> tuple[float, float, float]:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        a = np.empty(0)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"SupervisorConfig.{name} must be 3 finite numbers, got {value!r}")
    return (float(a[0]), float(a[1]), float(a[2]))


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
        arm_stale_ns: largest age ``now - ArmState.stamp_ns`` of the arm state, ns.
        emg_stale_ns: largest age of the newest EMG sample, ns.
        emg_required: stale EMG is a fault (True) or a warning with the safe
            stiffness fallback (False).
        max_consecutive_overruns: most deadlines missed in a row before a fault.
        max_overrun_fraction: most missed deadlines per tick over the window, in [0, 1].
        overrun_window_ticks: length of that window, ticks.
        stop_ramp_s: the stop ramp's duration, s; the stop is over within it.
        damping_nm_s_rad: damping D of the ramp's torque ``-D qd``, N m s/rad.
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
    workspace_margin_m: float = 0.02
    arm_stale_ns: int = 5 * _NS_PER_MS
    emg_stale_ns: int = 100 * _NS_PER_MS
    emg_required: bool = False
    max_consecutive_overruns: int = 10
    max_overrun_fraction: float = 0.05
    overrun_window_ticks: int = 1000
    stop_ramp_s: float = 0.2
    damping_nm_s_rad: float = 0.02
    estop_damping: bool = False
    reset_qd_max_rad_s: float = 0.2
    history_len: int = 200
    max_events: int = 1000

    def __post_init__(self) -> None:
        if self.qd_max_rad_s is not None:
            qd = _check_vec3("qd_max_rad_s", self.qd_max_rad_s)
            if min(qd) <= 0:
                raise ValueError(f"SupervisorConfig.qd_max_rad_s must be > 0, got {self.qd_max_rad_s!r}")
            object.__setattr__(self, "qd_max_rad_s", qd)
        lo = _check_vec3("workspace_min_board_m", self.workspace_min_board_m)
        hi = _check_vec3("workspace_max_board_m", self.workspace_max_board_m)
        if any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise ValueError("SupervisorConfig.workspace_max_board_m must be above workspace_min_board_m "
                             f"on every axis, got {hi!r} and {lo!r}")
        object.__setattr__(self, "workspace_min_board_m", lo)
        object.__setattr__(self, "workspace_max_board_m", hi)
        for name in ("workspace_margin_m", "damping_nm_s_rad", "reset_qd_max_rad_s"):
            object.__setattr__(self, name, _check_float(name, getattr(self, name), positive=False))
        object.__setattr__(self, "stop_ramp_s", _check_float("stop_ramp_s", self.stop_ramp_s, positive=True))
        frac = _check_float("max_overrun_fraction", self.max_overrun_fraction, positive=False)
        if frac > 1:
            raise ValueError(f"SupervisorConfig.max_overrun_fraction must be in [0, 1], got {frac!r}")
        object.__setattr__(self, "max_overrun_fraction", frac)
        for name in ("arm_stale_ns", "emg_stale_ns", "overrun_window_ticks", "history_len", "max_events"):
            _check_int(name, getattr(self, name), 1)
        _check_int("max_consecutive_overruns", self.max_consecutive_overruns, 0)
        for name in ("emg_required", "estop_damping"):
            flag = getattr(self, name)
            if not isinstance(flag, bool):
                raise ValueError(f"SupervisorConfig.{name} must be true or false, got {flag!r}")

    @property
    def stop_ramp_ns(self) -> int:
        """``stop_ramp_s`` in ns."""
        return int(round(self.stop_ramp_s * _NS_PER_S))
