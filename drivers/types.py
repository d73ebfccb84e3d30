"""Value types shared by every layer: arm state and its time base, EMG batch and
link status, trial label.

Frames and units are in the field names (``p_board_tool_m``: position of the
tool in the board frame, metres). The board frame is the paper's: origin at a
corner of the 21 cm x 13 cm board, x along its long side, y along its short
side, z up. Times are integer nanoseconds (``stamp_ns``) on the clock that the
producer was given; nothing here reads the system clock.

These types are small frozen dataclasses holding numpy arrays. The arrays are
not copied on construction (the tick path must not allocate); treat them as
read-only once a value has been handed on.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

__all__ = [
    "ARM_STATE_FIELDS",
    "ArmState",
    "TimeBase",
    "EmgBatch",
    "EmgStatus",
    "Direction",
    "TrialLabel",
    "Obstacle",
    "Trial",
    "EMG_CHANNELS",
    "EMG_RATE_HZ",
]

#: Channels of the MYO armband's raw EMG stream.
EMG_CHANNELS = 8
#: Nominal raw EMG sample rate of the MYO armband.
EMG_RATE_HZ = 200.0


@dataclass(frozen=True, slots=True)
class ArmState:
    """One sample of the arm.

    Attributes:
        stamp_ns: sample time, ns.
        q_rad: joint angles (3,), rad, device convention (joint 3 absolute).
        qd_rad_s: joint velocities (3,), rad/s.
        gimbal_rad: gimbal angles (3,), rad.
        buttons: stylus button bitmask (button 1 = bit 0, button 2 = bit 1).
        p_board_tool_m: tool position in the board frame (3,), m.
    """

    stamp_ns: int
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    gimbal_rad: np.ndarray
    buttons: int
    p_board_tool_m: np.ndarray

    def __post_init__(self) -> None:
        for name in ("q_rad", "qd_rad_s", "gimbal_rad", "p_board_tool_m"):
            arr = getattr(self, name)
            if np.shape(arr) != (3,):
                raise ValueError(f"ArmState.{name} must have shape (3,), got {np.shape(arr)}")
        if not isinstance(self.stamp_ns, (int, np.integer)):
            raise ValueError(f"ArmState.stamp_ns must be an integer, got {type(self.stamp_ns)}")

    @classmethod
    def trusted(cls, stamp_ns: int, q_rad: np.ndarray, qd_rad_s: np.ndarray, gimbal_rad: np.ndarray,
                buttons: int, p_board_tool_m: np.ndarray) -> ArmState:
        """An ArmState equal to ``ArmState(...)`` of the same arguments (the same
        objects in its fields), built without the checks of ``__post_init__``.

        For a producer whose values are well-formed by construction (a simulator
        building (3,) float arrays and an int stamp on every step), where the
        checks would cost several microseconds a sample. The caller guarantees
        what ``__post_init__`` checks; nothing is checked here.
        """
        s = _new_object(cls)
        _ARM_STATE_SET[0](s, stamp_ns)
        _ARM_STATE_SET[1](s, q_rad)
        _ARM_STATE_SET[2](s, qd_rad_s)
        _ARM_STATE_SET[3](s, gimbal_rad)
        _ARM_STATE_SET[4](s, buttons)
        _ARM_STATE_SET[5](s, p_board_tool_m)
        return s


_new_object = object.__new__
# The slots' own setters: they bypass the frozen dataclass's __setattr__ (which
# refuses every assignment) as dataclasses' generated __init__ does.
# In the order of ArmState.trusted's arguments (a test checks they are all the fields).
#: ArmState's fields in the order of ArmState.trusted's arguments
ARM_STATE_FIELDS = ("stamp_ns", "q_rad", "qd_rad_s", "gimbal_rad", "buttons", "p_board_tool_m")
_ARM_STATE_SET = tuple(ArmState.__dict__[name].__set__ for name in ARM_STATE_FIELDS)


class TimeBase(StrEnum):
    """The timeline an arm stamps its samples on (``Arm.time_base``), and so what a
    control loop may conclude from a sample's ``stamp_ns``."""

    MONOTONIC = "monotonic"
    """The device samples on its own thread and stamps each sample on CLOCK_MONOTONIC
    (``time.monotonic_ns()``) when it is taken: the timeline of a real-time loop's
    own clock. A stamp is comparable with the loop's now, and ``now - stamp_ns`` is
    the sample's real age (a stalled device shows as an old stamp). The latest
    sample may be up to a servo period old when it is read."""

    SIMULATED = "simulated"
    """The backend stamps on its own simulated time, which starts at 0 on ``open``
    and advances exactly one period per ``write``; ``read`` samples on demand, so a
    sample is current when it is read: the sample read right after the k-th write
    is stamped ``k * period`` (rounded to ns). The stamps are on no wall clock: a
    loop paced in real time must take a sample as taken when it reads it, never
    ``now - stamp_ns`` as its age (a skipped tick would make it look stale). In a
    loop that runs in lockstep from 0 and writes once per tick, the stamps equal
    the loop's now."""

    RECORDED = "recorded"
    """The stamps are those of a recorded run, delivered in their recorded order (one
    sample per write, non-decreasing stamps) and unchanged: they are the recorded
    run's timeline, neither the replaying loop's clock nor an age."""


@dataclass(frozen=True, slots=True)
class EmgBatch:
    """Raw EMG samples as the armband delivers them (two per notification).

    Attributes:
        stamp_ns: (n,) int64 nominal sample times, ns.
        samples: (n, 8) int8 ADC counts.
        lost: samples known lost before this batch (from the sample clock).
    """

    stamp_ns: np.ndarray
    samples: np.ndarray
    lost: int = 0

    def __post_init__(self) -> None:
        n = np.shape(self.stamp_ns)
        if len(n) != 1:
            raise ValueError(f"EmgBatch.stamp_ns must be 1-D, got shape {n}")
        if np.shape(self.samples) != (n[0], EMG_CHANNELS):
            raise ValueError(
                f"EmgBatch.samples must have shape ({n[0]}, {EMG_CHANNELS}), "
                f"got {np.shape(self.samples)}"
            )
        if np.asarray(self.samples).dtype != np.int8:
            raise ValueError(f"EmgBatch.samples must be int8, got {np.asarray(self.samples).dtype}")

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


@dataclass(frozen=True, slots=True)
class EmgStatus:
    """Link status of an EMG source (``Emg.status()``); counters since the latest ``open()``.

    Every backend fills every field; a count that does not apply to a backend
    (a source without a radio link never reconnects) is 0.

    Attributes:
        connected: the stream is up (False when closed).
        battery_pct: battery level, 0..100, or None when unknown.
        received_samples: samples delivered by ``poll``.
        lost_samples: samples known lost (the sum of the delivered batches' ``lost``).
        reconnects: times the link came back after it was lost.
        disconnects: times the link was lost without being asked to close.
        last_sample_ns: stamp of the newest delivered sample, or None before the first.
    """

    connected: bool
    battery_pct: int | None
    received_samples: int
    lost_samples: int
    reconnects: int
    disconnects: int
    last_sample_ns: int | None


class Direction(StrEnum):
    """How the demonstrator passes the obstacle (the paper's strategy t3)."""

    LEFT = "left"
    FORWARD = "forward"
    RIGHT = "right"


_DISTANCES = ("short", "long")
_HEIGHTS = ("low", "tall")


@dataclass(frozen=True, slots=True)
class TrialLabel:
    """Condition of one demonstration trial (the paper's Table I).

    ``kind`` is ``"ordinary"`` (no obstacle) or ``"reactive"``. For reactive
    trials ``distance`` is ``"short"``/``"long"``, ``height`` ``"low"``/``"tall"``
    and ``direction`` a :class:`Direction`; the metric facts of the obstacle
    (its position and height in metres) travel with the trial, not the label.
    ``"calibration"`` marks an EMG calibration recording (rest and maximal
    contractions, no movement to learn, no obstacle): it is not a demonstration.
    """

    kind: str = "ordinary"
    distance: str | None = None
    height: str | None = None
    direction: Direction | None = None
    extra: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in ("ordinary", "reactive", "calibration"):
            raise ValueError(f"TrialLabel.kind must be 'ordinary', 'reactive' or 'calibration', "
                             f"got {self.kind!r}")
        if self.kind != "reactive":
            if self.distance or self.height or self.direction:
                raise ValueError(f"a{'n' if self.kind == 'ordinary' else ''} {self.kind} TrialLabel "
                                 "carries no distance, height or direction")
            return
        if self.distance not in _DISTANCES:
            raise ValueError(f"TrialLabel.distance must be one of {_DISTANCES}, got {self.distance!r}")
        if self.height not in _HEIGHTS:
            raise ValueError(f"TrialLabel.height must be one of {_HEIGHTS}, got {self.height!r}")
        if not isinstance(self.direction, Direction):
            object.__setattr__(self, "direction", Direction(self.direction))

    @property
    def key(self) -> str:
        """A stable name of the condition, e.g. ``"long/tall/left"``, ``"ordinary"`` or ``"calibration"``."""
        if self.kind != "reactive":
            return self.kind
        assert self.direction is not None
        return f"{self.distance}/{self.height}/{self.direction.value}"

    def to_dict(self) -> dict[str, str]:
        d: dict[str, str] = {"kind": self.kind}
        if self.kind == "reactive":
            assert self.direction is not None
            d.update(distance=str(self.distance), height=str(self.height),
                     direction=self.direction.value)
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, str]) -> TrialLabel:
        d = dict(d)
        kind = d.pop("kind", "reactive" if "direction" in d else "ordinary")
        distance = d.pop("distance", None)
        height = d.pop("height", None)
        direction = d.pop("direction", None)
        return cls(kind=kind, distance=distance, height=height,
                   direction=Direction(direction) if direction is not None else None,
                   extra={str(k): str(v) for k, v in d.items()})

    @classmethod
    def parse(cls, text: str) -> TrialLabel:
        """Parse ``"distance=long,height=tall,direction=left"`` or ``"ordinary"``."""
        text = text.strip()
        if text in ("", "ordinary", "kind=ordinary"):
            return cls()
        d: dict[str, str] = {}
        for part in text.split(","):
            if "=" not in part:
                raise ValueError(f"label part {part!r} is not key=value")
            k, v = part.split("=", 1)
            d[k.strip()] = v.strip()
        return cls.from_dict(d)


@dataclass(frozen=True, slots=True)
class Obstacle:
    """An obstacle on the board: a box standing on the board (z from 0 to height).

    Attributes:
        p_board_m: (2,) centre of its footprint on the board, m.
        height_m: height, m.
        size_m: side of its square footprint, m (the paper's cubes: 0.02).
    """

    p_board_m: np.ndarray
    height_m: float
    size_m: float = 0.02

    def __post_init__(self) -> None:
        p = np.asarray(self.p_board_m, dtype=float)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise ValueError(f"Obstacle.p_board_m must be 2 finite numbers, got {self.p_board_m!r}")
        object.__setattr__(self, "p_board_m", p)
        if not (np.isfinite(self.height_m) and self.height_m > 0):
            raise ValueError(f"Obstacle.height_m must be > 0, got {self.height_m!r}")
        if not (np.isfinite(self.size_m) and self.size_m > 0):
            raise ValueError(f"Obstacle.size_m must be > 0, got {self.size_m!r}")

    @property
    def box_min_m(self) -> np.ndarray:
        """(3,) lower corner of the obstacle's box in the board frame, m."""
        h = self.size_m / 2
        return np.array([self.p_board_m[0] - h, self.p_board_m[1] - h, 0.0])

    @property
    def box_max_m(self) -> np.ndarray:
        """(3,) upper corner of the obstacle's box in the board frame, m."""
        h = self.size_m / 2
        return np.array([self.p_board_m[0] + h, self.p_board_m[1] + h, float(self.height_m)])


@dataclass(frozen=True, slots=True)
class Trial:
    """One demonstration trial, as recorded (the content of one recording).

    Attributes:
        trial_id: unique name of the trial within its set.
        label: the condition (Table I of the paper).
        t_s: (T,) arm sample times from the start of the recording, s.
        p_board_tool_m: (T, 3) tool position in the board frame, m.
        q_rad: (T, 3) joint angles, rad.
        qd_rad_s: (T, 3) joint velocities, rad/s.
        gimbal_rad: (T, 3) gimbal angles, rad.
        buttons: (T,) stylus button bitmasks.
        emg_t_s: (N,) EMG sample times on the same time base, s.
        emg: (N, 8) int8 raw EMG samples.
        start_board_m: (3,) the task's nominal start, m.
        goal_board_m: (3,) the task's nominal goal, m.
        obstacle: the obstacle, or None for an ordinary trial.
        synthetic: True when produced by the simulated demonstrator.
        t0_ns: absolute time of ``t_s == 0``, ns (on the recorder's clock).
        meta: free-form string metadata (versions, operator, seed, ...).
        gripper_t_s: (G,) gripper reading times on the same time base, s, or None
            (no gripper was attached).
        gripper: (G, 4) the readings: jaw position (rad), current (A), moving (0 or
            1), hardware error bits; None with ``gripper_t_s``.
    """

    trial_id: str
    label: TrialLabel
    t_s: np.ndarray
    p_board_tool_m: np.ndarray
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    gimbal_rad: np.ndarray
    buttons: np.ndarray
    emg_t_s: np.ndarray
    emg: np.ndarray
    start_board_m: np.ndarray
    goal_board_m: np.ndarray
    obstacle: Obstacle | None = None
    synthetic: bool = False
    t0_ns: int = 0
    meta: dict[str, str] = field(default_factory=dict)
    gripper_t_s: np.ndarray | None = None
    gripper: np.ndarray | None = None

    def __post_init__(self) -> None:
        if (self.gripper_t_s is None) != (self.gripper is None):
            raise ValueError(f"Trial {self.trial_id!r}: gripper and gripper_t_s go together")
        if self.gripper_t_s is not None:
            g = np.shape(self.gripper_t_s)
            if len(g) != 1 or np.shape(self.gripper) != (g[0], 4):
                raise ValueError(f"Trial {self.trial_id!r}: gripper must have shape (G, 4) matching "
                                 f"gripper_t_s, got {np.shape(self.gripper)} and {g}")
        n = np.shape(self.t_s)
        if len(n) != 1 or n[0] < 2:
            raise ValueError(f"Trial {self.trial_id!r}: t_s must be 1-D with >= 2 samples, got {n}")
        for name in ("p_board_tool_m", "q_rad", "qd_rad_s", "gimbal_rad"):
            if np.shape(getattr(self, name)) != (n[0], 3):
                raise ValueError(f"Trial {self.trial_id!r}: {name} must have shape ({n[0]}, 3), "
                                 f"got {np.shape(getattr(self, name))}")
        if np.shape(self.buttons) != (n[0],):
            raise ValueError(f"Trial {self.trial_id!r}: buttons must have shape ({n[0]},)")
        m = np.shape(self.emg_t_s)
        if len(m) != 1 or np.shape(self.emg) != (m[0], EMG_CHANNELS):
            raise ValueError(f"Trial {self.trial_id!r}: emg must have shape (N, {EMG_CHANNELS}) "
                             f"matching emg_t_s, got {np.shape(self.emg)} and {m}")
        if (self.label.kind == "reactive") != (self.obstacle is not None):
            raise ValueError(f"Trial {self.trial_id!r}: a reactive trial needs an obstacle and "
                             "an ordinary one has none")
