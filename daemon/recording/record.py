"""``reflexd record``: record demonstrations from a passive arm, one recording per trial
(:func:`record`), or an EMG calibration (:func:`record_calibration`, ``--calibrate``).

The recorder opens an arm and (optionally) an EMG backend, holds the arm
passive and lets the operator move it: at the arm's rate it commands gravity
compensation, ``tau = clip(G(q), ±tau_max)`` with ``G`` from ``arm.model``
(or zero torque), reads the arm, polls the EMG, and cuts the stream into
trials at the stylus button 1 (bit 0 of ``ArmState.buttons``):

* a press starts a trial, the next press ends it; the trial holds every arm
  sample from the first sample of the starting press to the last sample of
  the ending press (as the simulated demonstrator's trials, which hold button
  1 for their first and last 50 ms);
* presses shorter than ``min_press_s`` (20 ms) are ignored (contact bounce,
  a brushed button): one before a trial starts nothing, one inside a trial
  does not end it;
* a trial's EMG is every EMG sample stamped within the trial; since the
  armband delivers late (BLE), a trial is written ``emg_grace_s`` after its
  end press is released.

Each trial is written as it completes with
:func:`~reflexd.daemon.recording.trials.write_trial` to ``OUT/<condition>-NNN.mcap``
(e.g. ``long-tall-left-000.mcap``; numbering continues after the files of the
condition already in ``OUT``, and a name taken meanwhile is skipped: a recorder
never replaces a recording), with the label, the obstacle (from
``--obstacle`` or, for the standard conditions of Table I, the simulated
demonstrator's positions), the nominal start and goal (the demonstrator's
task with ``--arm sim``, else the trial's first and last tool positions) and
metadata naming the arm, the EMG, the clock and, with ``--arm sim``, the
simulated hand.

Time. All times are on the loop's clock: ``lockstep`` (simulated time, as fast
as the machine runs; the default with ``--arm sim``) or ``realtime``
(CLOCK_MONOTONIC; the default otherwise). Arm samples are placed on it as the
daemon's tick places them (:class:`~reflexd.daemon.loop.tick.SampleClock`: a
device's monotonic stamps as they are, the simulated arm's by the offset of its
first sample, or in realtime at the tick's time); the EMG is polled with the
time since the loop's start, so its stamps share that origin. A trial's
``t0_ns`` is its first sample on the loop's clock.

The simulated plant (``--arm sim``). :func:`build_sim_plant` builds the
simulated arm with a :class:`~reflexd.sim_backend.demonstrator.hand.SimHand` in its
configuration, playing ``--trials`` demonstrations of the condition by the
simulated demonstrator one after the other (with rests, returns and the
button presses), and, for ``--emg sim``, a simulated armband whose activation
is the same demonstrator's over the same script: both streams come from one
simulated person. The recorder itself (:func:`record`) is given only the
:class:`~reflexd.drivers.arm.Arm` and :class:`~reflexd.drivers.emg.Emg`
objects and sees only what ``arm.read()`` and ``emg.poll()`` return, as with a
person at a real Touch. (With the realtime clock the simulated arm steps once
per tick, so skipped ticks delay the hand against the armband's wall-clock
stream; use lockstep for simulated recordings.)

EMG calibration (:func:`record_calibration`). The same passive loop runs a
:class:`CalibrationProtocol` instead of cutting trials at the button: rest,
then maximal contractions with pauses, each phase announced through
``on_phase`` (the terminal prompt); the whole session is one recording with
label kind ``"calibration"`` and the phases in its metadata
(:mod:`reflexd.daemon.recording.calibration`), written once the protocol has
ended and nothing if it was cut short.

A gripper (``record(..., gripper=...)``, ``reflexd record --gripper``) is opened
after the arm and read every ``gripper_poll_ticks`` ticks (10: 100 Hz at 1 kHz)
through a :class:`~reflexd.daemon.loop.gripper_link.GripperLink` (a device's
serial I/O on its worker thread, never in the loop); the readings within a
trial travel with it (:attr:`~reflexd.drivers.types.Trial.gripper`, the
recording's ``/gripper/state`` channel). The recorder never commands the jaw:
the operator's demonstration is what is recorded.
"""

from __future__ import annotations

import logging
import re
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from reflexd.daemon.loop.clock import Clock, LockstepClock, Pacer, RealtimeClock
from reflexd.daemon.loop.gripper_link import GripperLink
from reflexd.daemon.loop.tick import EmgInput, PassiveLaw, Tick, TickRecord
from reflexd.daemon.safety.supervisor import Supervisor
from reflexd.daemon.safety.types import State, SupervisorConfig
from reflexd.drivers.arm import Arm
from reflexd.drivers.emg import Emg
from reflexd.drivers.gripper import Gripper
from reflexd.drivers.types import EMG_CHANNELS, ArmState, EmgBatch, Obstacle, Trial, TrialLabel

__all__ = [
    "PASSIVE_SUPERVISOR",
    "CalibrationProtocol",
    "CalibrationRecordResult",
    "RecordError",
    "RecordResult",
    "RecordSettings",
    "TrialSegmenter",
    "calibration_path",
    "record",
    "record_calibration",
]

log = logging.getLogger(__name__)

#: Name of the recorder in the recordings' metadata.
RECORDER_NAME = "reflexd.daemon.recording.record"
#: Button 1 (bit 0 of ``ArmState.buttons``) starts and ends trials.
TRIAL_BUTTON_MASK = 1


class RecordError(ValueError):
    """A recording request that cannot be carried out; the message says why."""


# ---------------------------------------------------------------- trial cutting

class TrialSegmenter:
    """Cuts a stream of button samples into trials (module docstring).

    Feed every arm sample, in order, to :meth:`update`; it returns one of

    * ``"arm"``: a press began while idle; keep this sample and the ones after
      it tentatively (the trial may start here);
    * ``"cancel"``: that press was shorter than ``min_press_ns``: drop them;
    * ``"start"``: the press lasted ``min_press_ns``: the tentative samples are a trial;
    * ``"end"``: the ending press was released: the trial ends with the
      *previous* sample (this one, released, is not part of it);
    * ``None``: nothing happened (keep appending while recording).

    Attributes:
        ignored_presses: presses shorter than ``min_press_ns`` seen so far.
        state: ``"idle"``, ``"arming"``, ``"recording"`` or ``"ending"``.
    """

    def __init__(self, min_press_ns: int = 20_000_000, mask: int = TRIAL_BUTTON_MASK) -> None:
        if int(min_press_ns) < 0:
            raise ValueError(f"min_press_ns must be >= 0, got {min_press_ns}")
        self.min_press_ns = int(min_press_ns)
        self.mask = int(mask)
        self.state = "idle"
        self.ignored_presses = 0
        self._down = False
        self._press_ns = 0
        self._confirmed = False

    def _confirm(self) -> str | None:
        self._confirmed = True
        if self.state == "arming":
            self.state = "recording"
            return "start"
        if self.state == "recording":
            self.state = "ending"
        return None

    def update(self, stamp_ns: int, buttons: int) -> str | None:
        """Advance by one sample (stamp, ns; button bitmask); returns the event (class docstring)."""
        down = bool(int(buttons) & self.mask)
        event: str | None = None
        if down and not self._down:
            self._down, self._press_ns, self._confirmed = True, int(stamp_ns), False
            if self.state == "idle":
                self.state = "arming"
                event = "arm"
            if self.min_press_ns == 0:
                event = self._confirm() or event
            return event
        if down:
            if not self._confirmed and stamp_ns - self._press_ns >= self.min_press_ns:
                return self._confirm()
            return None
        if self._down:  # released
            self._down = False
            if not self._confirmed and stamp_ns - self._press_ns >= self.min_press_ns:
                event = self._confirm()  # exactly min_press_ns long: it counts
            if not self._confirmed:
                self.ignored_presses += 1
                if self.state == "arming":
                    self.state = "idle"
                    return "cancel"
                return None
            if self.state == "ending":
                self.state = "idle"
                return "end"
            return event
        return None


# ---------------------------------------------------------------- settings, result

@dataclass(frozen=True)
class RecordSettings:
    """What to record and where (validated on construction).

    Attributes:
        label: the condition of every trial of the session.
        out_dir: folder of the recordings (created if missing).
        trials: stop after this many trials are written (>= 1), or None to
            record until stopped (SIGINT/SIGTERM) or timed out.
        obstacle: the obstacle of a reactive label (required for one), None for ordinary.
        start_board_m, goal_board_m: (3,) nominal start and goal of the task, m,
            or None for each trial's first / last tool position.
        synthetic: mark the recordings as synthetic (simulated operator).
        meta: extra metadata of every recording (strings).
        clock: ``"lockstep"`` or ``"realtime"``.
        gravity_compensation: command G(q) (True) or zero torque (False).
        min_press_s: shortest press that counts, s.
        emg_grace_s: wait after a trial's end for late EMG, s.
        timeout_s: end the session after this long on the loop's clock, s, or None.
    """

    label: TrialLabel
    out_dir: Path
    trials: int | None = 1
    obstacle: Obstacle | None = None
    start_board_m: tuple[float, float, float] | None = None
    goal_board_m: tuple[float, float, float] | None = None
    synthetic: bool = False
    meta: dict[str, str] = field(default_factory=dict)
    clock: str = "realtime"
    gravity_compensation: bool = True
    min_press_s: float = 0.020
    emg_grace_s: float = 0.15
    timeout_s: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.label, TrialLabel):
            raise RecordError(f"label must be a TrialLabel, got {self.label!r}")
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        if self.trials is not None and (isinstance(self.trials, bool) or int(self.trials) < 1):
            raise RecordError(f"--trials: need at least 1 trial, got {self.trials}")
        if self.label.kind == "calibration":
            raise RecordError("--label: a calibration is not a demonstration: record it with --calibrate")
        if (self.label.kind == "reactive") != (self.obstacle is not None):
            raise RecordError(f"--label {self.label.key}: a reactive label needs an obstacle "
                              "and an ordinary one takes none")
        for name in ("start_board_m", "goal_board_m"):
            v = getattr(self, name)
            if v is not None:
                a = np.asarray(v, dtype=float)
                if a.shape != (3,) or not np.all(np.isfinite(a)):
                    raise RecordError(f"{name} must be 3 finite numbers, got {v!r}")
                object.__setattr__(self, name, tuple(float(x) for x in a))
        if self.clock not in ("lockstep", "realtime"):
            raise RecordError(f"--clock must be lockstep or realtime, got {self.clock!r}")
        for name in ("min_press_s", "emg_grace_s"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v >= 0):
                raise RecordError(f"{name} must be finite and >= 0, got {v!r}")
        if self.timeout_s is not None and not (np.isfinite(self.timeout_s) and self.timeout_s > 0):
            raise RecordError(f"--timeout-s must be > 0, got {self.timeout_s!r}")
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in self.meta.items()):
            raise RecordError("meta must map strings to strings")


@dataclass
class RecordResult:
    """How a session ended.

    Attributes:
        paths: the recordings written, in order.
        reason: ``"trials recorded"``, ``"stopped"`` or ``"timeout"``.
        ticks: loop ticks run; missed: deadlines missed (realtime).
        ignored_presses: presses shorter than the minimum.
        incomplete: a trial was started but not ended when the session ended (dropped).
    """

    paths: list[Path]
    reason: str
    ticks: int
    missed: int
    ignored_presses: int
    incomplete: bool


# ---------------------------------------------------------------- the loop

class _Buffer:
    """Arm samples and EMG batches of one trial, on the loop-relative time base (ns).

    A sample's vectors are kept as lists of Python floats (``tolist``: a copy, as the
    backend may reuse its arrays), which :func:`_make_trial` stacks into float64
    arrays: the same values as keeping a float64 copy of each array, for less than
    half the cost per sample."""

    __slots__ = ("stamps", "q", "qd", "gimbal", "buttons", "p", "emg", "gripper", "end_ns", "write_at_ns")

    def __init__(self) -> None:
        self.stamps: list[int] = []
        self.q: list[list[float]] = []
        self.qd: list[list[float]] = []
        self.gimbal: list[list[float]] = []
        self.buttons: list[int] = []
        self.p: list[list[float]] = []
        self.emg: list[EmgBatch] = []
        self.gripper: list[tuple[int, float, float, float, float]] = []  # (t_ns, position, current, ...)
        self.end_ns = 0
        self.write_at_ns = 0

    def add(self, t_ns: int, s: ArmState) -> None:
        self.stamps.append(t_ns)
        self.q.append(_floats(s.q_rad))
        self.qd.append(_floats(s.qd_rad_s))
        self.gimbal.append(_floats(s.gimbal_rad))
        self.buttons.append(int(s.buttons))
        self.p.append(_floats(s.p_board_tool_m))

    def drop_last(self) -> None:
        for a in (self.stamps, self.q, self.qd, self.gimbal, self.buttons, self.p):
            a.pop()


def _floats(v: np.ndarray) -> list[float]:
    """A sample's (3,) vector as a list of Python floats (a copy)."""
    if type(v) is np.ndarray and v.dtype == np.float64:
        return v.tolist()
    return np.asarray(v, dtype=float).tolist()


def _condition_prefix(label: TrialLabel) -> str:
    return label.key.replace("/", "-")


def _next_index(out_dir: Path, prefix: str) -> int:
    pat = re.compile(re.escape(prefix) + r"-(\d+)\.mcap$")
    used = [int(m.group(1)) for f in out_dir.glob(f"{prefix}-*.mcap") if (m := pat.match(f.name))]
    return max(used, default=-1) + 1


@dataclass(frozen=True)
class _TrialFacts:
    """What :func:`_make_trial` takes from :class:`RecordSettings`, for a calibration."""

    label: TrialLabel
    synthetic: bool
    obstacle: Obstacle | None = None
    start_board_m: tuple[float, float, float] | None = None
    goal_board_m: tuple[float, float, float] | None = None


def _make_trial(buf: _Buffer, settings: RecordSettings | _TrialFacts, trial_id: str, origin_ns: int,
                meta: dict[str, str]) -> Trial:
    """The trial of ``buf``: its arm samples, the EMG stamped within them, ``settings``'
    label, obstacle, task and ``synthetic``."""
    stamps = np.array(buf.stamps, dtype=np.int64)
    t0 = int(stamps[0])
    t_s = (stamps - t0) / 1e9
    p = np.array(buf.p, dtype=float)
    if buf.emg:
        e_stamps = np.concatenate([b.stamp_ns for b in buf.emg]).astype(np.int64)
        e_samples = np.concatenate([b.samples for b in buf.emg]).astype(np.int8)
        keep = (e_stamps >= t0) & (e_stamps <= int(stamps[-1]))
        lost = sum(int(b.lost) for b in buf.emg if len(b) and t0 <= int(b.stamp_ns[0]) <= stamps[-1])
        emg_t = (e_stamps[keep] - t0) / 1e9
        emg = e_samples[keep]
    else:
        emg_t, emg, lost = np.zeros(0), np.zeros((0, EMG_CHANNELS), dtype=np.int8), 0
    if lost:
        meta = {**meta, "emg_lost_samples": str(lost)}
    gripper_t = gripper = None
    rows = [r for r in buf.gripper if t0 <= r[0] <= int(stamps[-1])]
    if buf.gripper:  # a gripper was attached: the trial carries its readings (maybe none)
        gripper_t = np.array([(r[0] - t0) / 1e9 for r in rows], dtype=float)
        gripper = np.array([r[1:] for r in rows], dtype=float).reshape(-1, 4)
    start = np.array(settings.start_board_m) if settings.start_board_m is not None else p[0].copy()
    goal = np.array(settings.goal_board_m) if settings.goal_board_m is not None else p[-1].copy()
    return Trial(trial_id=trial_id, label=settings.label, t_s=t_s, p_board_tool_m=p,
                 q_rad=np.array(buf.q, dtype=float), qd_rad_s=np.array(buf.qd, dtype=float),
                 gimbal_rad=np.array(buf.gimbal, dtype=float),
                 buttons=np.array(buf.buttons, dtype=np.int64), emg_t_s=emg_t, emg=emg,
                 start_board_m=start, goal_board_m=goal, obstacle=settings.obstacle,
                 synthetic=bool(settings.synthetic), t0_ns=origin_ns + t0, meta=meta,
                 gripper_t_s=gripper_t, gripper=gripper)


#: The supervisor of a passive recording. The operator guides the arm, so the
#: workspace is theirs (a box of +-10 m: no limit); a late tick repeats a gravity
#: torque the device already holds, so missed deadlines alone end nothing; a
#: sample older than 50 ms (a stalled device thread) or a non-finite value, a
#: torque over the limits or a joint over its speed limit still end the session
#: on the supervisor's stop ramp.
PASSIVE_SUPERVISOR = SupervisorConfig(
    workspace_min_board_m=(-10.0, -10.0, -10.0), workspace_max_board_m=(10.0, 10.0, 10.0),
    arm_stale_ms=50.0, max_consecutive_overruns=1_000_000, max_overrun_fraction=1.0)


class _Session:
    """One recording session's trials: the segmenter's events turned into
    buffers, and buffers into files once their EMG grace has passed."""

    def __init__(self, settings: RecordSettings, base_meta: dict[str, str],
                 on_trial: Callable[[Path, Trial], None] | None) -> None:
        self.settings = settings
        self.base_meta = base_meta
        self.on_trial = on_trial
        self.prefix = _condition_prefix(settings.label)
        self.index = _next_index(settings.out_dir, self.prefix)
        self.segmenter = TrialSegmenter(int(round(settings.min_press_s * 1e9)))
        self.grace_ns = int(round(settings.emg_grace_s * 1e9))
        self.paths: list[Path] = []
        self.current: _Buffer | None = None
        self.closing: list[_Buffer] = []

    def add(self, t_ns: int, rel_ns: int, s: ArmState, batch: EmgBatch | None, origin_ns: int) -> None:
        """One tick's sample (``t_ns`` on the session's time base) and EMG batch."""
        event = self.segmenter.update(t_ns, s.buttons)
        if event == "arm":
            self.current = _Buffer()
        fresh = batch is not None and len(batch)
        if self.current is not None:
            self.current.add(t_ns, s)
            if fresh:
                self.current.emg.append(batch)
        if fresh:
            for b in self.closing:
                b.emg.append(batch)
        if event == "cancel":
            self.current = None
        elif event == "end" and self.current is not None:
            self.current.drop_last()  # released: not part of the trial
            self.current.end_ns = self.current.stamps[-1]
            self.current.write_at_ns = rel_ns + self.grace_ns
            self.closing.append(self.current)
            self.current = None
        while self.closing and rel_ns >= self.closing[0].write_at_ns:
            self.finish(self.closing.pop(0), origin_ns)

    def add_gripper(self, t_ns: int, st: Any) -> None:
        """A gripper reading (``t_ns`` on the session's time base) for the trial under way."""
        if self.current is not None:
            self.current.gripper.append((t_ns, float(st.position_rad), float(st.current_a),
                                         1.0 if st.moving else 0.0, float(st.hardware_error)))

    def finish(self, buf: _Buffer, origin_ns: int) -> None:
        from reflexd.daemon.recording.trials import write_trial

        meta = {**self.base_meta, "session_trial_index": str(len(self.paths))}
        while True:  # numbered free names: a file that appeared since the last one is skipped, never replaced
            trial_id = f"{self.prefix}-{self.index:03d}"
            trial = _make_trial(buf, self.settings, trial_id, origin_ns, meta)
            try:
                path = write_trial(self.settings.out_dir / f"{trial_id}.mcap", trial, overwrite=False)
                break
            except FileExistsError:
                self.index += 1
        self.index += 1
        self.paths.append(path)
        log.info("recorded %s: %.3f s, %d arm and %d EMG samples", path, float(trial.t_s[-1]),
                 trial.t_s.shape[0], trial.emg_t_s.shape[0])
        if self.on_trial is not None:
            self.on_trial(path, trial)

    @property
    def incomplete(self) -> bool:
        return self.current is not None and self.segmenter.state in ("recording", "ending")


def _base_meta(arm: Arm, emg: Emg | None, settings: RecordSettings) -> dict[str, str]:
    meta = {"recorder": RECORDER_NAME, "arm": arm.name, "emg": "none" if emg is None else emg.name,
            "clock": settings.clock, "condition": settings.label.key,
            "passive": "gravity compensation" if settings.gravity_compensation else "zero torque",
            **settings.meta}
    if settings.synthetic:
        meta.setdefault("synthetic", "true")
    return meta


def _stop_on_signals(stop: threading.Event) -> list[tuple[int, Any]]:
    """SIGINT and SIGTERM set ``stop`` (on the main thread only); returns the
    handlers they replaced."""
    if threading.current_thread() is not threading.main_thread():
        return []
    return [(sig, signal.signal(sig, lambda signum, frame: stop.set()))
            for sig in (signal.SIGINT, signal.SIGTERM)]


def _end_of_session(session: _Session, settings: RecordSettings, sup: Supervisor, stopped: bool,
                    timed_out: bool) -> str | None:
    """Why the session ends after this tick, or None to go on."""
    if settings.trials is not None and len(session.paths) >= settings.trials:
        return "trials recorded"
    if stopped:
        return "stopped"
    if timed_out:
        return "timeout"
    if sup.state is not State.RUNNING:
        log.error("recording ended by the supervisor: %s", sup.fault_reason)
        return f"fault: {sup.fault_reason}"
    return None


#: a gripper is read every this many ticks while recording
GRIPPER_POLL_TICKS = 10


def record(arm: Arm, emg: Emg | None, settings: RecordSettings, *, clock: Clock | None = None,
           on_trial: Callable[[Path, Trial], None] | None = None,
           gripper: Gripper | None = None) -> RecordResult:
    """Record trials from ``arm`` (and ``emg``) until ``settings.trials`` are written.

    Opens both devices (and closes them on return, also on error), runs the
    daemon's control tick at the arm's rate on ``clock`` (default: a
    :class:`~reflexd.daemon.loop.clock.LockstepClock` or
    :class:`~reflexd.daemon.loop.clock.RealtimeClock` as ``settings.clock`` says)
    with a :class:`~reflexd.daemon.loop.tick.PassiveLaw` and the
    :data:`PASSIVE_SUPERVISOR`, cuts trials at button 1 and writes each with
    :func:`~reflexd.daemon.recording.trials.write_trial` as it completes
    (``on_trial(path, trial)`` is called after each). SIGINT/SIGTERM (when
    called on the main thread) end the session after the current tick;
    completed trials are kept, an unfinished one is dropped. A supervisor
    fault ends the session the same way (reason ``"fault: ..."``). A ``gripper``
    (constructed, not opened) is opened after the arm, read every
    :data:`GRIPPER_POLL_TICKS` ticks and closed after the arm; its readings go
    with the trials (module docstring).

    Only the :class:`Arm`, :class:`Emg` and :class:`Gripper` interfaces are used.

    Raises:
        RecordError: the output folder cannot be created.
        DeviceError and its subclasses, CommandRejected: from the devices
            (the supervisor's safe torque is commanded and the arm closed first).
        OSError: a recording cannot be written.
    """
    out = settings.out_dir
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RecordError(f"--out {out}: cannot create the folder ({e.strerror or e})") from None
    realtime = settings.clock == "realtime"
    if clock is None:
        clock = RealtimeClock() if realtime else LockstepClock(0)
    timeout_ns = None if settings.timeout_s is None else int(round(settings.timeout_s * 1e9))
    session = _Session(settings, _base_meta(arm, emg, settings), on_trial)
    link = None if gripper is None else GripperLink(gripper)
    if gripper is not None:
        session.base_meta["gripper"] = gripper.name
    count = [0]

    def step(rec: TickRecord, rel: int, origin: int, sup: Supervisor, stopped: bool) -> str | None:
        if link is not None:
            count[0] += 1
            if count[0] % GRIPPER_POLL_TICKS == 0 and (st := link.poll().state) is not None:
                session.add_gripper(rec.sample_ns - origin, st)
        session.add(rec.sample_ns - origin, rel, rec.state, rec.emg, origin)
        return _end_of_session(session, settings, sup, stopped, timeout_ns is not None and rel >= timeout_ns)

    def finish(origin: int) -> None:
        while session.closing:  # ended early: write what completed, with the EMG that came
            session.finish(session.closing.pop(0), origin)

    ticks, reason, missed = _passive_loop(arm, emg, clock, realtime, settings.gravity_compensation,
                                          step, finish, link)
    if session.incomplete:
        log.warning("a trial was started but not ended when the session ended: dropped")
    return RecordResult(session.paths, reason, ticks, missed, session.segmenter.ignored_presses,
                        session.incomplete)


def _passive_loop(arm: Arm, emg: Emg | None, clock: Clock, realtime: bool, gravity_compensation: bool,
                  step: Callable[[TickRecord, int, int, Supervisor, bool], str | None],
                  finish: Callable[[int], None], gripper: GripperLink | None = None) -> tuple[int, str, int]:
    """Open both devices, run the passive tick at the arm's rate on ``clock`` until
    ``step(record, t since the start (ns), origin (ns), supervisor, stop signalled)``
    names a reason, call ``finish(origin)``, and close the devices (also on error).

    Returns:
        (ticks run, the reason, deadlines missed).
    """
    pacer = Pacer(clock, int(round(arm.period_s * 1e9)))
    stop = threading.Event()
    old_handlers = _stop_on_signals(stop)
    ticks, reason = 0, "stopped"
    try:
        arm.open()
        if gripper is not None:
            gripper.open()  # after the arm: a simulated gripper lives in the arm's world
        if emg is not None:
            emg.open()
        sup = Supervisor(PASSIVE_SUPERVISOR, arm.limits)
        law = PassiveLaw(arm.model, arm.limits.tau_max_nm, gravity_compensation=gravity_compensation)
        tick = Tick(arm, law, sup, emg=None if emg is None else EmgInput(emg, None), realtime=realtime)
        pacer.start()
        origin = clock.now_ns()
        tick.start(origin)
        while True:
            timing = pacer.wait()
            rec = tick.step(timing.now_ns, timing.k, timing.lateness_ns, pacer.missed_ticks)
            ticks += 1
            why = step(rec, timing.now_ns - origin, origin, sup, stop.is_set())
            if why is not None:
                reason = why
                break
        finish(origin)
    finally:
        pacer.flush_overrun_log()
        arm.close()
        if gripper is not None:
            gripper.close()
        if emg is not None:
            emg.close()
        for sig, h in old_handlers:
            signal.signal(sig, h)
    return ticks, reason, pacer.missed_ticks


# ---------------------------------------------------------------- calibration

@dataclass(frozen=True)
class CalibrationProtocol:
    """The EMG calibration protocol of ``reflexd record --calibrate`` (validated on construction).

    Phases, in order: ``rest`` for ``rest_s`` (relax completely); then
    ``reps`` times ``mvc`` for ``hold_s`` (squeeze as hard as you can) and
    ``relax`` for ``pause_s``; the last relax lasts ``tail_s`` (it only records
    the relaxation, no recovery is needed after it).

    Defaults, and why: a 5 s rest leaves 4 s (800 samples) of baseline after
    the estimator's 1 s of settling; three maximal contractions, the usual
    count for MVC normalisation, averaged so that one weak attempt or one spike
    moves the level by a third at most; 3 s holds: about 0.7 s to react and
    reach the maximal grip, a plateau of about 2 s for the estimator's 1 s
    peak window, and a short effort keeps fatigue low; 10 s pauses keep the duty cycle of the
    maximal efforts under a quarter, and the whole protocol at 36 s.

    Attributes:
        rest_s, hold_s, pause_s, tail_s: phase durations, s (rest_s >= 2,
            hold_s >= 2, the pauses > 0; each at most 600).
        reps: number of contractions, 1..10.
    """

    rest_s: float = 5.0
    reps: int = 3
    hold_s: float = 3.0
    pause_s: float = 10.0
    tail_s: float = 2.0

    def __post_init__(self) -> None:
        for name, low in (("rest_s", 2.0), ("hold_s", 2.0), ("pause_s", 0.0), ("tail_s", 0.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < low \
                    or (low == 0.0 and v <= 0.0) or v > 600.0:
                bound = f">= {low:g}" if low else "> 0"
                raise RecordError(f"--{name.replace('_', '-')}: must be {bound} and <= 600 s, got {v!r}")
        if isinstance(self.reps, bool) or not isinstance(self.reps, int) or not 1 <= self.reps <= 10:
            raise RecordError(f"--reps: need 1 to 10 contractions, got {self.reps!r}")

    def phases(self) -> list[tuple[str, int, float, float]]:
        """``(phase, rep, start_s, end_s)`` of every phase from the start of the session."""
        out = [("rest", 0, 0.0, float(self.rest_s))]
        t = float(self.rest_s)
        for rep in range(1, self.reps + 1):
            out.append(("mvc", rep, t, t + self.hold_s))
            t += self.hold_s
            pause = self.pause_s if rep < self.reps else self.tail_s
            out.append(("relax", rep, t, t + pause))
            t += pause
        return out

    @property
    def duration_s(self) -> float:
        """Length of the whole protocol, s."""
        return self.phases()[-1][3]

    def describe(self) -> str:
        return (f"rest {self.rest_s:g} s, then {self.reps} x (squeeze {self.hold_s:g} s, "
                f"relax {self.pause_s:g} s)")


def calibration_path(out: Path) -> Path:
    """Where ``--out`` puts a calibration: the file itself when it ends in ``.mcap``, else
    ``OUT/calibration-NNN.mcap`` (numbering continues after the calibrations in ``OUT``)."""
    out = Path(out)
    if out.suffix == ".mcap":
        return out
    return out / f"calibration-{_next_index(out, 'calibration') if out.is_dir() else 0:03d}.mcap"


@dataclass
class CalibrationRecordResult:
    """How a calibration session ended.

    Attributes:
        path: the recording written, or None (stopped or ended by a fault before the end).
        trial: the recorded trial, or None.
        reason: ``"calibration recorded"``, ``"stopped"`` or ``"fault: ..."``.
        ticks, missed: loop ticks run and deadlines missed.
    """

    path: Path | None
    trial: Trial | None
    reason: str
    ticks: int
    missed: int


def record_calibration(arm: Arm, emg: Emg | None, protocol: CalibrationProtocol, path: Path, *,
                       clock_kind: str = "realtime", clock: Clock | None = None,
                       meta: dict[str, str] | None = None, synthetic: bool = False,
                       gravity_compensation: bool = True,
                       on_phase: Callable[[str, int, float], None] | None = None) -> CalibrationRecordResult:
    """Record one EMG calibration following ``protocol`` and write it to ``path``.

    The arm is held passive as in :func:`record` (the operator holds the
    stylus as when demonstrating: the grip changes the forearm's EMG) and the
    whole session is one trial with label kind ``"calibration"``, its phases
    in the metadata ``calibration_segments``
    (:mod:`reflexd.daemon.recording.calibration`), its ``trial_id`` the file's
    stem. ``on_phase(phase, rep, duration_s)`` is called at the tick each phase
    begins (the terminal prompt). The session ends ``emg_grace`` (0.15 s) after
    the protocol's end; SIGINT/SIGTERM or a supervisor fault end it early and
    nothing is written (a calibration cut short is incomplete).

    Raises:
        RecordError: no EMG backend, a bad clock name, or the folder of ``path``
            cannot be created.
        DeviceError and its subclasses: from the devices (the arm closed first).
        OSError: the recording cannot be written.
    """
    if emg is None:
        raise RecordError("--calibrate: a calibration records EMG: give an armband with --emg")
    if clock_kind not in ("lockstep", "realtime"):
        raise RecordError(f"--clock must be lockstep or realtime, got {clock_kind!r}")
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RecordError(f"--out {path}: cannot create its folder ({e.strerror or e})") from None
    realtime = clock_kind == "realtime"
    clock = clock or (RealtimeClock() if realtime else LockstepClock(0))
    meta = {"recorder": RECORDER_NAME, "arm": arm.name, "emg": emg.name, "clock": clock_kind,
            "condition": "calibration", "calibration_protocol": protocol.describe(),
            "passive": "gravity compensation" if gravity_compensation else "zero torque", **(meta or {})}
    if synthetic:
        meta.setdefault("synthetic", "true")
    session = _CalibrationSession(protocol, path, meta, bool(synthetic), on_phase)
    ticks, reason, missed = _passive_loop(arm, emg, clock, realtime, gravity_compensation,
                                          session.step, session.finish)
    if session.trial is None:
        log.warning("the calibration ended before the protocol did (%s): nothing written", reason)
        return CalibrationRecordResult(None, None, reason, ticks, missed)
    return CalibrationRecordResult(path, session.trial, reason, ticks, missed)


class _CalibrationSession:
    """One calibration session: the prompts at the phases' starts, every sample in one
    buffer, the trial written once the protocol (and the EMG grace) has passed."""

    def __init__(self, protocol: CalibrationProtocol, path: Path, meta: dict[str, str], synthetic: bool,
                 on_phase: Callable[[str, int, float], None] | None) -> None:
        self.phases = protocol.phases()
        self.end_ns = int(round((protocol.duration_s + 0.15) * 1e9))
        self.path, self.meta, self.synthetic, self.on_phase = path, meta, synthetic, on_phase
        self.buf = _Buffer()
        self.phase = -1
        self.done = False
        self.trial: Trial | None = None

    def step(self, rec: TickRecord, rel: int, origin: int, sup: Supervisor, stopped: bool) -> str | None:
        """One tick (:func:`_passive_loop`): prompt, keep the samples, say when to end."""
        while self.phase + 1 < len(self.phases) and rel >= self.phases[self.phase + 1][2] * 1e9:
            self.phase += 1
            name, rep, a, b = self.phases[self.phase]
            if self.on_phase is not None:
                self.on_phase(name, rep, b - a)
        self.buf.add(rec.sample_ns - origin, rec.state)
        if rec.emg is not None and len(rec.emg):
            self.buf.emg.append(rec.emg)
        if stopped:
            return "stopped"
        if sup.state is not State.RUNNING:
            log.error("calibration ended by the supervisor: %s", sup.fault_reason)
            return f"fault: {sup.fault_reason}"
        if rel < self.end_ns:
            return None
        self.done = True
        return "calibration recorded"

    def finish(self, origin: int) -> None:
        """Write the calibration trial, if the protocol completed."""
        from reflexd.daemon.recording.calibration import (
            CALIBRATION_KIND,
            SEGMENTS_META_KEY,
            Segment,
            encode_segments,
        )
        from reflexd.daemon.recording.trials import write_trial

        if not self.done:
            return
        t0 = self.buf.stamps[0] / 1e9
        segments = [Segment(ph, max(a - t0, 0.0), b - t0, rep) for ph, rep, a, b in self.phases if b - t0 > 0]
        facts = _TrialFacts(label=TrialLabel(kind=CALIBRATION_KIND), synthetic=self.synthetic)
        trial = _make_trial(self.buf, facts, self.path.stem, origin,
                            {**self.meta, SEGMENTS_META_KEY: encode_segments(segments)})
        write_trial(self.path, trial)
        self.trial = trial
