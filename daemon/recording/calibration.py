"""EMG calibration from explicit calibration recordings (``reflexd record --calibrate``).

A calibration recording is an ordinary recording (:mod:`reflexd.daemon.recording.trials`:
one :class:`~reflexd.drivers.types.Trial`, ``/demo/trial``, ``/arm/state``,
``/emg/raw``) whose label has ``kind = "calibration"`` (key ``"calibration"``)
and whose metadata ``calibration_segments`` lists the protocol's prompted
phases as JSON, on the trial's time base (s from its first arm sample)::

    [{"phase": "rest", "start_s": 0.0, "end_s": 5.0},
     {"phase": "mvc", "rep": 1, "start_s": 5.0, "end_s": 8.0},
     {"phase": "relax", "rep": 1, "start_s": 8.0, "end_s": 18.0}, ...]

``rest`` is the relaxed baseline, ``mvc`` a maximal voluntary contraction (one
per repetition), ``relax`` the pause after one (recovery from the effort, used
for neither level). :func:`~reflexd.daemon.recording.trials.read_trials` leaves
such recordings out unless asked for them, so nothing offers them to the
learner as demonstrations; :func:`~reflexd.daemon.recording.learn.learn_from_trials`
separates them from the demonstrations it is given.

The levels are estimated by :func:`reflexd.skills.emg.calibration_from_segments`
(rest: mean envelope of the settled rest; MVC: mean over the repetitions of
each contraction's highest 1 s window; flat and saturated channels refused).

Which calibration a learned skill uses (:func:`choose_calibration`): the one
the caller gives; else the calibration recordings among the trials (all of
them pooled); only when there are none, the 5th / 99.5th percentiles of all
demonstrations' envelopes pooled (:func:`~reflexd.skills.emg.estimate_calibration`),
with a warning, since every relearn then rescales every stiffness.
``skill.emg["source"]`` says which: ``"given"``, ``"trials"`` (with
``"calibration_recordings"``, the trial ids, which ``reflexd record --calibrate``
sets to the file's name) or ``"pooled-percentile"``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from reflexd.daemon.recording.decode import PathLike
from reflexd.daemon.recording.trials import find_recordings, read_trial
from reflexd.drivers.types import EMG_RATE_HZ, Trial
from reflexd.skills.emg import calibration_from_segments, estimate_calibration
from reflexd.skills.emg_calibration import EmgCalibration

__all__ = [
    "CALIBRATION_KIND",
    "PHASES",
    "SEGMENTS_META_KEY",
    "CalibrationError",
    "Segment",
    "calibration_from_recordings",
    "calibration_from_trials",
    "choose_calibration",
    "decode_segments",
    "encode_segments",
    "is_calibration",
]

log = logging.getLogger(__name__)

#: ``TrialLabel.kind`` of a calibration recording.
CALIBRATION_KIND = "calibration"
#: The trial metadata key holding the protocol's segments (JSON).
SEGMENTS_META_KEY = "calibration_segments"
#: Phases of a calibration protocol, in the segments' ``phase`` field.
PHASES = ("rest", "mvc", "relax")
#: Fewest EMG samples a demonstration needs to take part in the pooled estimate.
_MIN_EMG_SAMPLES = 16


class CalibrationError(ValueError):
    """A calibration recording that cannot give a calibration; the message names it and why."""


@dataclass(frozen=True)
class Segment:
    """One prompted phase of a calibration protocol.

    Attributes:
        phase: ``"rest"``, ``"mvc"`` or ``"relax"``.
        start_s, end_s: the phase on the trial's time base, s (``end_s > start_s``).
        rep: the contraction's repetition (1-based) for ``mvc`` and ``relax``, else 0.
    """

    phase: str
    start_s: float
    end_s: float
    rep: int = 0

    def __post_init__(self) -> None:
        if self.phase not in PHASES:
            raise ValueError(f"phase must be one of {PHASES}, got {self.phase!r}")
        if not (np.isfinite(self.start_s) and np.isfinite(self.end_s) and self.end_s > self.start_s):
            raise ValueError(f"{self.phase} segment: need finite start_s < end_s, got "
                             f"{self.start_s!r}, {self.end_s!r}")

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"phase": self.phase}
        if self.phase != "rest":
            d["rep"] = self.rep
        d.update(start_s=self.start_s, end_s=self.end_s)
        return d


def encode_segments(segments: Sequence[Segment]) -> str:
    """The ``calibration_segments`` metadata value (one line of JSON)."""
    return json.dumps([s.to_dict() for s in segments], separators=(",", ":"))


def decode_segments(text: str) -> list[Segment]:
    """Inverse of :func:`encode_segments`.

    Raises:
        ValueError: not JSON, not a list of segment objects, or a bad field (names it).
    """
    try:
        items = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{SEGMENTS_META_KEY} is not JSON ({e})") from None
    if not isinstance(items, list):
        raise ValueError(f"{SEGMENTS_META_KEY} must be a JSON list of segments")
    out = []
    for i, d in enumerate(items):
        if not isinstance(d, dict) or set(d) - {"phase", "rep", "start_s", "end_s"}:
            raise ValueError(f"{SEGMENTS_META_KEY}[{i}] must be an object with phase, rep, start_s, end_s")
        try:
            num = [d[k] for k in ("start_s", "end_s")]
            if not all(type(v) in (int, float) for v in num) or type(d.get("rep", 0)) is not int:
                raise ValueError("start_s and end_s must be numbers and rep an integer")
            out.append(Segment(str(d["phase"]), float(num[0]), float(num[1]), int(d.get("rep", 0))))
        except (KeyError, ValueError) as e:
            raise ValueError(f"{SEGMENTS_META_KEY}[{i}]: {e}") from None
    return out


def is_calibration(trial: Trial) -> bool:
    """Whether ``trial`` is a calibration recording (not a demonstration)."""
    return trial.label.kind == CALIBRATION_KIND


def _index_ranges(trial: Trial, segments: list[Segment], phase: str) -> list[tuple[int, int]]:
    """The EMG sample index ranges ``[i0, i1)`` of the ``phase`` segments (empty ones dropped)."""
    t = trial.emg_t_s
    out = []
    for s in segments:
        if s.phase == phase:
            i0, i1 = (int(v) for v in np.searchsorted(t, [s.start_s, s.end_s], side="left"))
            if i1 > i0:
                out.append((i0, i1))
    return out


def _segments(trial: Trial) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """(rest ranges, contraction ranges) of a calibration trial; ValueError saying what is missing."""
    if not is_calibration(trial):
        raise ValueError(f"label {trial.label.key!r}: a demonstration, not a calibration recording "
                         "(record one with: reflexd record --calibrate)")
    if trial.emg.shape[0] == 0:
        raise ValueError("no EMG (record the calibration with an armband: --emg)")
    text = trial.meta.get(SEGMENTS_META_KEY)
    if text is None:
        raise ValueError(f"no {SEGMENTS_META_KEY} in its metadata "
                         "(which phase was rest, which a contraction?)")
    segments = decode_segments(text)
    rest, mvc = _index_ranges(trial, segments, "rest"), _index_ranges(trial, segments, "mvc")
    if not rest:
        raise ValueError("no EMG inside a rest segment: the calibration lacks its rest")
    if not mvc:
        raise ValueError("no EMG inside a contraction (mvc) segment: the calibration lacks its contractions")
    return rest, mvc


def calibration_from_trials(trials: Sequence[Trial], names: Sequence[str] | None = None) -> EmgCalibration:
    """The calibration from one or more calibration trials (their segments pooled).

    Args:
        trials: calibration trials (:func:`is_calibration`).
        names: how to name each trial in an error (default its ``trial_id``).

    Raises:
        CalibrationError: no trials; a trial that is not a calibration
            recording, has no EMG, no segments, no rest or no contraction; or
            the estimate's refusals (:func:`~reflexd.skills.emg.calibration_from_segments`:
            too little settled rest, flat or saturated channels), naming the recording(s).
    """
    if not trials:
        raise CalibrationError("no calibration recordings")
    names = [t.trial_id for t in trials] if names is None else list(names)
    recs = []
    for t, name in zip(trials, names, strict=True):
        try:
            rest, mvc = _segments(t)
        except ValueError as e:
            raise CalibrationError(f"{name}: {e}") from None
        recs.append((t.emg, rest, mvc))
    try:
        return calibration_from_segments(recs, EMG_RATE_HZ)
    except ValueError as e:
        msg = str(e)
        if msg.startswith("recording "):  # "recording k: ..." -> the k-th name
            k, _, why = msg[len("recording "):].partition(": ")
            if k.isdigit() and int(k) < len(names):
                raise CalibrationError(f"{names[int(k)]}: {why}") from None
        raise CalibrationError(f"{', '.join(names)}: {msg}; record the calibration again (armband "
                               "snug on the skin, relax fully, squeeze as hard as you can)") from None


def calibration_from_recordings(paths: PathLike | Iterable[PathLike]) -> tuple[EmgCalibration, list[Trial]]:
    """The calibration from calibration recording files (or folders of them).

    Returns:
        (calibration, the calibration trials read).

    Raises:
        RecordingError: a file cannot be read.
        CalibrationError: no file given or found, a file that is a
            demonstration, or any refusal of :func:`calibration_from_trials`.
    """
    files = find_recordings(paths)
    if not files:
        raise CalibrationError("no calibration recordings (*.mcap) found")
    trials = [read_trial(p) for p in files]
    for p, t in zip(files, trials, strict=True):
        if not is_calibration(t):
            raise CalibrationError(f"{p}: label {t.label.key!r}: a demonstration, not a calibration "
                                   "recording (record one with: reflexd record --calibrate)")
    return calibration_from_trials(trials, [str(p) for p in files]), trials


def choose_calibration(trials: Sequence[Trial],
                       calibration: EmgCalibration | None = None) -> tuple[EmgCalibration, dict[str, Any]]:
    """The calibration a skill learned from ``trials`` uses, and how it was chosen (module docstring).

    Returns:
        (calibration, the ``skill.emg`` entries naming its source).

    Raises:
        CalibrationError: calibration trials that give no calibration.
        ValueError: no calibration, no calibration trial and no demonstration with EMG.
    """
    if calibration is not None:
        return calibration, {"source": "given"}
    calib = [t for t in trials if is_calibration(t)]
    if calib:
        names = [t.trial_id for t in calib]
        log.info("EMG calibration from the calibration recording(s) %s", ", ".join(names))
        return calibration_from_trials(calib), {"source": "trials", "calibration_recordings": names}
    emgs = [t.emg for t in trials if t.emg.shape[0] >= _MIN_EMG_SAMPLES]
    if not emgs:
        raise ValueError("no trial carries EMG: give a calibration or record with EMG")
    log.warning("no calibration recording among the trials: the EMG calibration is the 5th/99.5th "
                "percentile of the demonstrations' EMG pooled, so relearning rescales every stiffness; "
                "record one with 'reflexd record --calibrate' and pass it with 'reflexd learn --calibration'")
    return estimate_calibration(emgs, EMG_RATE_HZ), {"source": "pooled-percentile"}

