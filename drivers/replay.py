"""Replay backends: an :class:`~reflexd.drivers.arm.Arm` and an
:class:`~reflexd.drivers.emg.Emg` that feed recorded inputs back to a controller.

Both are built from in-memory arrays (:class:`ArmTrack`, :class:`EmgTrack`)
and know no file format: whoever reads a run log fills them, a test can fill
them by hand. Nothing here reads a clock or does
I/O, so a replay is as deterministic as the controller that consumes it.

:class:`ReplayArm` (backend ``"replay"``) works in lockstep with the loop, the
way the simulated arm does: :meth:`~ReplayArm.read` returns sample ``k`` of the
track, where ``k`` is the number of commands written since :meth:`open` (so
tick ``k`` of a lockstep run reads the ``k``-th recorded sample, and two reads
between writes return the same sample), with the recorded stamp.
:meth:`~ReplayArm.write` checks the command through the :class:`Arm` base
class as every backend does, stores it in :attr:`ReplayArm.commands` and
moves on to the next sample; it moves nothing. A read after the last sample
raises :class:`ReplayExhausted` (the loop's end of input).

:class:`ReplayEmg` (backend ``"replay"``): :meth:`~ReplayEmg.poll` returns,
without blocking, every recorded batch whose delivery time ``due_ns`` is at or
before ``now_ns`` and that it has not returned before, as one batch (the
batches' samples concatenated, their ``lost`` counts summed). Times are
relative to the start of the recorded run, as a control loop that polls with
``poll(now - t0)`` passes them.

Lifecycle of both: construct (validates the arrays, no I/O) -> ``open()``
(rewinds to the first sample and clears the recorded commands, so a backend
can be replayed again) -> read/write or poll -> ``close()`` (safe twice).
Not thread-safe: one control loop drives one instance.

Capabilities: :class:`ReplayArm` stamps on the recorded timeline
(``time_base`` RECORDED), has no servo clock, and states the command delay the
recorded arm had (``command_delay_ticks``, given at construction, 0 by
default). :meth:`ReplayEmg.status` counts no reconnects or disconnects (a
replayed link never drops). Unlike the other backends, both need their track
(and the arm its model and limits) to be constructed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reflexd.drivers.arm import Arm, ArmLimits, ArmModel
from reflexd.drivers.emg import Emg, empty_batch
from reflexd.drivers.errors import DeviceError
from reflexd.drivers.types import EMG_CHANNELS, ArmState, EmgBatch, EmgStatus, TimeBase

__all__ = ["ArmTrack", "EmgTrack", "ReplayArm", "ReplayEmg", "ReplayExhausted"]


class ReplayExhausted(DeviceError):
    """The replay arm was read past its last recorded sample.

    Attributes:
        samples: how many samples the track has (all were read).
    """

    def __init__(self, device: str, samples: int) -> None:
        super().__init__(device, f"the recorded input ends after {samples} samples")
        self.samples = samples


def _frozen(name: str, a: object, dtype: type, tail: tuple[int, ...], n: int | None) -> np.ndarray:
    """``a`` as a read-only C-contiguous array of ``dtype`` and shape ``(n, *tail)``."""
    arr = np.ascontiguousarray(a, dtype=dtype)
    if arr.ndim != 1 + len(tail) or arr.shape[1:] != tail or (n is not None and arr.shape[0] != n):
        want = ("N" if n is None else str(n),) + tuple(str(t) for t in tail)
        raise ValueError(f"{name} must have shape ({', '.join(want)}), got {arr.shape}")
    if arr is a and isinstance(a, np.ndarray) and a.flags.writeable:
        arr = arr.copy()  # never freeze the caller's array
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class ArmTrack:
    """Recorded arm samples, one per control tick, in tick order (read-only arrays).

    Attributes:
        stamp_ns: (N,) int64 sample times, ns, non-decreasing.
        q_rad: (N, 3) joint angles, rad (device convention).
        qd_rad_s: (N, 3) joint velocities, rad/s.
        gimbal_rad: (N, 3) gimbal angles, rad.
        buttons: (N,) int64 stylus button bitmasks.
        p_board_tool_m: (N, 3) tool position in the board frame, m.

    The arrays are copied (unless already read-only C-contiguous arrays of the
    right type) and frozen; floats are kept bit for bit.
    """

    stamp_ns: np.ndarray
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    gimbal_rad: np.ndarray
    buttons: np.ndarray
    p_board_tool_m: np.ndarray

    def __post_init__(self) -> None:
        stamps = _frozen("ArmTrack.stamp_ns", self.stamp_ns, np.int64, (), None)
        n = stamps.shape[0]
        if n and np.any(np.diff(stamps) < 0):
            raise ValueError("ArmTrack.stamp_ns must not decrease")
        object.__setattr__(self, "stamp_ns", stamps)
        for name in ("q_rad", "qd_rad_s", "gimbal_rad", "p_board_tool_m"):
            object.__setattr__(self, name, _frozen(f"ArmTrack.{name}", getattr(self, name),
                                                   np.float64, (3,), n))
        object.__setattr__(self, "buttons", _frozen("ArmTrack.buttons", self.buttons, np.int64, (), n))

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


@dataclass(frozen=True)
class EmgTrack:
    """Recorded EMG batches in delivery order, flattened (read-only arrays).

    Attributes:
        due_ns: (M,) int64 delivery time of each batch: when the control loop
            received it, ns relative to the start of the recorded run;
            non-decreasing.
        bounds: (M + 1,) int64 sample offsets: batch ``i`` holds samples
            ``bounds[i]:bounds[i + 1]``; ``bounds[0] == 0``, ``bounds[-1] == S``,
            non-decreasing.
        stamp_ns: (S,) int64 nominal sample times as the armband's driver
            stamped them, ns (its own clock, passed through unchanged).
        samples: (S, 8) int8 raw counts.
        lost: (M,) int64 samples known lost before each batch.
    """

    due_ns: np.ndarray
    bounds: np.ndarray
    stamp_ns: np.ndarray
    samples: np.ndarray
    lost: np.ndarray

    def __post_init__(self) -> None:
        due = _frozen("EmgTrack.due_ns", self.due_ns, np.int64, (), None)
        m = due.shape[0]
        if m and np.any(np.diff(due) < 0):
            raise ValueError("EmgTrack.due_ns must not decrease")
        bounds = _frozen("EmgTrack.bounds", self.bounds, np.int64, (), m + 1)
        stamps = _frozen("EmgTrack.stamp_ns", self.stamp_ns, np.int64, (), None)
        s = stamps.shape[0]
        if bounds[0] != 0 or bounds[-1] != s or np.any(np.diff(bounds) < 0):
            raise ValueError(f"EmgTrack.bounds must rise from 0 to {s} (the number of samples)")
        samples = np.asarray(self.samples)
        if samples.dtype != np.int8:
            raise ValueError(f"EmgTrack.samples must be int8, got {samples.dtype}")
        object.__setattr__(self, "due_ns", due)
        object.__setattr__(self, "bounds", bounds)
        object.__setattr__(self, "stamp_ns", stamps)
        object.__setattr__(self, "samples", _frozen("EmgTrack.samples", samples, np.int8,
                                                    (EMG_CHANNELS,), s))
        lost = _frozen("EmgTrack.lost", self.lost, np.int64, (), m)
        if np.any(lost < 0):
            raise ValueError("EmgTrack.lost must be >= 0")
        object.__setattr__(self, "lost", lost)

    @classmethod
    def empty(cls) -> EmgTrack:
        """A track with no batches."""
        return cls(np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int64),
                   np.zeros((0, EMG_CHANNELS), np.int8), np.zeros(0, np.int64))

    def __len__(self) -> int:
        """Number of batches."""
        return int(self.due_ns.shape[0])


class ReplayArm(Arm):
    """An arm that replays an :class:`ArmTrack` (module docstring).

    Args:
        track: the samples to return, one per tick.
        model: the kinematics and dynamics the recorded run's controller used
            (the arm's nominal model).
        limits: the arm's limits (commands are checked against them).
        period_s: the recorded run's control period, s (> 0).
        command_delay_ticks: the recorded arm's :attr:`~Arm.command_delay_ticks`
            (an int >= 0; 0 when the log does not say), so a controller replays
            with the pairing of torques and motion it had.

    Raises:
        ValueError: a bad argument (named).
    """

    backend = "replay"
    #: the recorded stamps, unchanged, one sample per write
    time_base = TimeBase.RECORDED

    def __init__(self, track: ArmTrack, *, model: ArmModel, limits: ArmLimits,
                 period_s: float, command_delay_ticks: int = 0) -> None:
        super().__init__()
        if isinstance(command_delay_ticks, bool) or not isinstance(command_delay_ticks, (int, np.integer)) \
                or command_delay_ticks < 0:
            raise ValueError(f"command_delay_ticks must be an int >= 0, got {command_delay_ticks!r}")
        self.command_delay_ticks = int(command_delay_ticks)
        if not isinstance(track, ArmTrack):
            raise ValueError(f"track must be an ArmTrack, got {type(track).__name__}")
        if not isinstance(limits, ArmLimits):
            raise ValueError(f"limits must be ArmLimits, got {type(limits).__name__}")
        if not (isinstance(period_s, (int, float)) and np.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be a number > 0, got {period_s!r}")
        self.track = track
        self._model = model
        self._limits = limits
        self._period_s = float(period_s)
        self._commands = np.zeros((len(track), 3))
        self._k = 0
        self._extra_writes = 0

    # -- Arm properties ------------------------------------------------------
    @property
    def limits(self) -> ArmLimits:
        return self._limits

    @property
    def model(self) -> ArmModel:
        return self._model

    @property
    def period_s(self) -> float:
        return self._period_s

    # -- what the replay saw ---------------------------------------------------
    @property
    def ticks(self) -> int:
        """Commands written (and samples consumed) since :meth:`open`."""
        return self._k

    @property
    def commands(self) -> np.ndarray:
        """(ticks, 3) commands written since :meth:`open`, N m, as accepted by the
        base class (zero for a refused one); row ``k`` answers sample ``k``."""
        return self._commands[:self._k]

    @property
    def exhausted(self) -> bool:
        """True once every sample has been answered by a command."""
        return self._k >= len(self.track)

    @property
    def extra_writes(self) -> int:
        """Commands written after the last sample (not stored)."""
        return self._extra_writes

    # -- hooks -----------------------------------------------------------------
    def _open(self) -> None:
        self._k = 0
        self._extra_writes = 0
        self._commands.fill(0.0)

    def _close(self) -> None:
        return

    def _read(self) -> ArmState:
        k = self._k
        tr = self.track
        if k >= len(tr):
            raise ReplayExhausted(self.name, len(tr))
        return ArmState(int(tr.stamp_ns[k]), tr.q_rad[k], tr.qd_rad_s[k], tr.gimbal_rad[k],
                        int(tr.buttons[k]), tr.p_board_tool_m[k])

    def _write(self, tau_nm: np.ndarray) -> None:
        k = self._k
        if k >= len(self.track):
            self._extra_writes += 1
            return
        self._commands[k] = tau_nm
        self._k = k + 1


_EMPTY = empty_batch(readonly=True)


class ReplayEmg(Emg):
    """An armband that replays an :class:`EmgTrack` (module docstring).

    Args:
        track: the batches to deliver.
        battery_pct: what :meth:`status` reports as the battery level (None: unknown).
    """

    backend = "replay"

    def __init__(self, track: EmgTrack, *, battery_pct: int | None = None) -> None:
        super().__init__()
        if not isinstance(track, EmgTrack):
            raise ValueError(f"track must be an EmgTrack, got {type(track).__name__}")
        self.track = track
        self._battery = battery_pct
        self._cursor = 0
        self._received = 0
        self._lost = 0
        self._last_stamp: int | None = None

    @property
    def delivered(self) -> int:
        """Batches delivered since :meth:`open`."""
        return self._cursor

    def _open(self) -> None:
        self._cursor = 0
        self._received = 0
        self._lost = 0
        self._last_stamp = None

    def _close(self) -> None:
        return

    def _poll(self, now_ns: int) -> EmgBatch:
        """Batches due at or before ``now_ns`` (ns from the run's start) not returned
        before, as one batch (read-only views); a shared empty batch when none."""
        tr = self.track
        i = self._cursor
        if i >= tr.due_ns.shape[0] or tr.due_ns[i] > now_ns:
            return _EMPTY
        end = int(np.searchsorted(tr.due_ns, now_ns, side="right"))
        self._cursor = end
        a, b = int(tr.bounds[i]), int(tr.bounds[end])
        lost = int(tr.lost[i:end].sum())
        self._received += b - a
        self._lost += lost
        if b == a:
            # batches without samples only carry a lost count (none are logged so)
            return EmgBatch(_EMPTY.stamp_ns, _EMPTY.samples, lost)
        self._last_stamp = int(tr.stamp_ns[b - 1])
        return EmgBatch(tr.stamp_ns[a:b], tr.samples[a:b], lost)

    def status(self) -> EmgStatus:
        """Connected while open; counts since :meth:`open` (no reconnects or
        disconnects: a replayed link never drops). Never raises."""
        return EmgStatus(connected=self.is_open, battery_pct=self._battery,
                         received_samples=self._received, lost_samples=self._lost,
                         reconnects=0, disconnects=0, last_sample_ns=self._last_stamp)
