"""Validation and decoding of the JSON messages of a recording (the reader's half).

The layout of a recording is described in :mod:`reflexd.daemon.recording.trials`,
which writes and reads the files; this module turns one topic's message
payloads into arrays. Every check names the topic, message index and field it
rejects. Also here, because writer and reader share them:
:class:`RecordingError`, the ``PathLike`` alias, the field names of an arm
sample (:data:`ARM_VECTORS`) and the one rounding of seconds to nanoseconds
(:func:`ns_offsets`).

* :func:`parse_arm` / :func:`parse_emg` / :func:`parse_demo` -- a topic's
  messages to arrays (or the trial's fields).
* ``_load`` / ``_get`` / ``_vec`` / ``_stamp`` / ``_array`` -- one JSON object,
  one field, with exact types (a JSON bool is not a number, NaN is refused).
* ``_rel_times`` -- sample times relative to ``t0``, from the stamps and the
  written ``t_s``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Union

import numpy as np

from reflexd.daemon.runlog.schemas import ARM_STATE_TOPIC, DEMO_TRIAL_TOPIC, EMG_RAW_TOPIC, stamp_from_json
from reflexd.drivers.types import EMG_CHANNELS, Obstacle, TrialLabel

__all__ = [
    "ARM_VECTORS",
    "PathLike",
    "RecordingError",
    "ns_offsets",
    "parse_arm",
    "parse_demo",
    "parse_emg",
]

#: The (T, 3) float fields of an arm sample, in the order the writer emits them.
ARM_VECTORS = ("q_rad", "qd_rad_s", "gimbal_rad", "p_board_tool_m")
_NUMBER = (float, int)  # exact types: a JSON bool is a Python bool, not a number here

#: A file path as the recording functions accept it.
PathLike = Union[str, "os.PathLike[str]"]


class RecordingError(ValueError):
    """A recording cannot be written or read; ``str()`` is ``"<path>: <reason>"``.

    Attributes:
        path: the file concerned, as given.
        reason: what is wrong, naming the field/message where it applies.
    """

    def __init__(self, path: PathLike, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{os.fspath(path)}: {reason}")

    def __reduce__(self) -> tuple[Any, ...]:  # keep it picklable (worker processes)
        return (type(self), (self.path, self.reason))


def ns_offsets(t_s: np.ndarray) -> np.ndarray:
    """(n,) float64 s -> (n,) int64 ns, rounded to nearest; the one rounding used by
    writer and reader (a written ``t_s`` must round to its stamp's offset)."""
    return np.rint(t_s * 1e9).astype(np.int64)


def _fail(p: Path, topic: str, i: int, key: str, why: str) -> RecordingError:
    return RecordingError(p, f"{topic} message {i}: field {key!r} {why}")


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name}")


_DECODE = json.JSONDecoder(parse_constant=_reject_constant).decode


def _load(p: Path, topic: str, i: int, raw: bytes) -> dict[str, Any]:
    try:
        d = _DECODE(raw.decode("utf-8"))
    except ValueError as e:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise RecordingError(p, f"{topic} message {i}: invalid JSON ({e})") from None
    if type(d) is not dict:
        raise RecordingError(p, f"{topic} message {i}: not a JSON object")
    return d


def _get(p: Path, topic: str, i: int, d: dict[str, Any], key: str, types: tuple[type, ...]) -> Any:
    if key not in d:
        raise _fail(p, topic, i, key, "is missing")
    v = d[key]
    if type(v) not in types:
        raise _fail(p, topic, i, key, f"must be {'/'.join(t.__name__ for t in types)}, "
                                      f"got {type(v).__name__}")
    return v


def _vec(p: Path, topic: str, i: int, d: dict[str, Any], key: str, n: int) -> list[float]:
    v = _get(p, topic, i, d, key, (list,))
    if len(v) != n or not all(type(x) in _NUMBER for x in v):
        raise _fail(p, topic, i, key, f"must be a list of {n} numbers")
    return v


def _stamp(p: Path, topic: str, i: int, d: Any, key: str) -> int:
    try:
        return stamp_from_json(d)
    except ValueError as e:
        raise _fail(p, topic, i, key, f"is not a time ({e})") from None


def _array(p: Path, topic: str, key: str, rows: list[Any], dtype: Any) -> np.ndarray:
    """Stack per-message rows; name the first message holding a non-finite value."""
    try:
        arr = np.array(rows, dtype=dtype)
    except OverflowError:  # a JSON integer too large for a double
        arr = np.array([[float("inf")] * len(r) for r in rows])  # locate it below
    bad = ~np.isfinite(arr.reshape(len(rows), -1)).all(axis=1)
    if bad.any():
        raise _fail(p, topic, int(np.argmax(bad)), key, "holds a non-finite number")
    return arr


def _rel_times(p: Path, topic: str, t0: int, stamps: list[int], given: list[Any],
               owner: list[int]) -> np.ndarray:
    """(n,) s since ``t0``: the exact written ``t_s`` where present, else ``(ns - t0) / 1e9``.

    Raises:
        RecordingError: a written ``t_s`` does not round to its stamp (names the message).
    """
    try:  # integer subtraction first: exact; then one correctly rounded division
        rel = np.array([ns - t0 for ns in stamps], dtype=np.int64)
    except OverflowError:
        raise RecordingError(p, f"{topic}: a stamp is more than 292 years from t0") from None
    t = rel / 1e9
    has = np.array([g is not None for g in given], dtype=bool)
    if has.any():
        g = np.array([0.0 if x is None else x for x in given], dtype=np.float64)
        sane = np.isfinite(g) & (np.abs(g) < 9e9)
        bad = has & (~sane | (ns_offsets(np.where(sane, g, 0.0)) != rel))
        if bad.any():
            raise _fail(p, topic, owner[int(np.argmax(bad))], "t_s", "disagrees with the stamp")
        t[has] = g[has]
    return t


def parse_arm(p: Path, raws: list[bytes], t0: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Decode the ``/arm/state`` payloads ``raws`` of the recording at ``p``.

    Returns ``(t_s, fields)``: ``t_s`` (T,) float64 seconds since ``t0`` (ns), and
    the :data:`ARM_VECTORS` as (T, 3) float64 plus ``buttons`` (T,) int64.

    Raises:
        RecordingError: a message is not JSON, lacks a field or has one of the
            wrong type, shape or sign, or a non-finite number (names the message).
    """
    t = ARM_STATE_TOPIC
    stamps: list[int] = []
    given: list[Any] = []
    cols: dict[str, list[Any]] = {k: [] for k in (*ARM_VECTORS, "buttons")}
    for i, raw in enumerate(raws):
        d = _load(p, t, i, raw)
        stamps.append(_stamp(p, t, i, _get(p, t, i, d, "stamp", (dict,)), "stamp"))
        given.append(_get(p, t, i, d, "t_s", _NUMBER) if "t_s" in d else None)
        for k in ARM_VECTORS:
            cols[k].append(_vec(p, t, i, d, k, 3))
        b = _get(p, t, i, d, "buttons", (int,))
        if b < 0:
            raise _fail(p, t, i, "buttons", "must be >= 0")
        cols["buttons"].append(b)
    arrays = {k: _array(p, t, k, cols[k], np.float64) for k in ARM_VECTORS}
    arrays["buttons"] = np.array(cols["buttons"], dtype=np.int64).reshape(-1)
    return _rel_times(p, t, t0, stamps, given, list(range(len(raws)))), arrays


def parse_gripper(p: Path, raws: list[bytes], t0: int) -> tuple[np.ndarray, np.ndarray] | tuple[None, None]:
    """Decode the ``/gripper/state`` payloads of the recording at ``p``: ``(t_s, readings)``,
    (G,) s since ``t0`` and (G, 4) position (rad), current (A), moving (0/1), hardware
    error bits; ``(None, None)`` when there are none (no gripper was attached).

    Raises:
        RecordingError: a message is malformed (names the message and field).
    """
    if not raws:
        return None, None
    t = "/gripper/state"
    times, rows = [], []
    for i, raw in enumerate(raws):
        d = _load(p, t, i, raw)
        times.append((_stamp(p, t, i, _get(p, t, i, d, "stamp", (dict,)), "stamp") - t0) / 1e9)
        pos = _get(p, t, i, d, "position_rad", (int, float))
        cur = _get(p, t, i, d, "current_a", (int, float))
        moving = _get(p, t, i, d, "moving", (bool,))
        hw = _get(p, t, i, d, "hardware_error", (int,))
        rows.append((float(pos), float(cur), 1.0 if moving else 0.0, float(hw)))
    return np.array(times, dtype=float), np.array(rows, dtype=float).reshape(-1, 4)


def parse_emg(p: Path, raws: list[bytes], t0: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Decode the ``/emg/raw`` payloads ``raws`` of the recording at ``p``.

    Returns ``(t_s, emg, lost)``: ``t_s`` (N,) float64 seconds since ``t0`` (ns),
    ``emg`` (N, 8) int8 counts, and the number of samples the recorder reported lost.

    Raises:
        RecordingError: a message is malformed, its samples do not match its
            stamps, or a count is outside int8 (names the message).
    """
    t = EMG_RAW_TOPIC
    stamps: list[int] = []
    given: list[Any] = []
    counts: list[int] = []  # flat, sample-major
    owner: list[int] = []  # message index of each sample, for error messages
    lost = 0
    for i, raw in enumerate(raws):
        d = _load(p, t, i, raw)
        st = _get(p, t, i, d, "stamps", (list,))
        sm = _get(p, t, i, d, "samples", (list,))
        n_lost = _get(p, t, i, d, "lost", (int,))
        if n_lost < 0:
            raise _fail(p, t, i, "lost", "must be >= 0")
        lost += n_lost
        if len(sm) != EMG_CHANNELS * len(st) or not all(type(x) is int for x in sm):
            raise _fail(p, t, i, "samples", f"must be {EMG_CHANNELS} integers per stamp "
                                            f"({EMG_CHANNELS * len(st)}), got {len(sm)} values")
        if sm and (min(sm) < -128 or max(sm) > 127):
            raise _fail(p, t, i, "samples", "holds a value outside int8")
        stamps.extend(_stamp(p, t, i, s, "stamps") for s in st)
        if "t_s" in d:
            ts = _get(p, t, i, d, "t_s", (list,))
            if len(ts) != len(st) or not all(type(x) in _NUMBER for x in ts):
                raise _fail(p, t, i, "t_s", f"must be a list of {len(st)} numbers")
            given.extend(ts)
        else:
            given.extend([None] * len(st))
        counts.extend(sm)
        owner.extend([i] * len(st))
    emg = np.array(counts, dtype=np.int8).reshape(-1, EMG_CHANNELS)  # range checked above
    return _rel_times(p, t, t0, stamps, given, owner), emg, lost


def _str_map(p: Path, i: int, d: dict[str, Any], key: str) -> dict[str, str]:
    m = _get(p, DEMO_TRIAL_TOPIC, i, d, key, (dict,))
    if not all(type(v) is str for v in m.values()):
        raise _fail(p, DEMO_TRIAL_TOPIC, i, key, "must map strings to strings")
    return m


def parse_demo(p: Path, raw: bytes) -> dict[str, Any]:
    """Decode the ``/demo/trial`` payload ``raw`` of the recording at ``p``.

    Returns the trial's fields: ``trial_id``, ``t0_ns`` (int), ``label``
    (:class:`TrialLabel`), ``start_board_m`` / ``goal_board_m`` ((3,) float64),
    ``obstacle`` (:class:`Obstacle` or None), ``synthetic`` and ``meta``.

    Raises:
        RecordingError: a field is missing, of the wrong type or invalid (names it).
    """
    t = DEMO_TRIAL_TOPIC
    d = _load(p, t, 0, raw)
    out: dict[str, Any] = {"trial_id": _get(p, t, 0, d, "trial_id", (str,)),
                           "t0_ns": _stamp(p, t, 0, _get(p, t, 0, d, "t0", (dict,)), "t0")}
    label = _str_map(p, 0, d, "label")
    try:
        out["label"] = TrialLabel.from_dict(label)
    except ValueError as e:
        raise _fail(p, t, 0, "label", f"is invalid ({e})") from None
    for k in ("start_board_m", "goal_board_m"):
        out[k] = _array(p, t, k, [_vec(p, t, 0, d, k, 3)], np.float64)[0]
    o = _get(p, t, 0, d, "obstacle", (dict, type(None))) if "obstacle" in d else None
    if o is not None:
        pb = _array(p, t, "obstacle.p_board_m", [_vec(p, t, 0, o, "p_board_m", 2)], np.float64)
        h = _get(p, t, 0, o, "height_m", _NUMBER)
        s = _get(p, t, 0, o, "size_m", _NUMBER)
        try:
            o = Obstacle(p_board_m=pb[0], height_m=float(h), size_m=float(s))
        except (ValueError, OverflowError) as e:
            raise _fail(p, t, 0, "obstacle", f"is invalid ({e})") from None
    out["obstacle"] = o
    out["synthetic"] = _get(p, t, 0, d, "synthetic", (bool,))
    out["meta"] = _str_map(p, 0, d, "meta")
    return out
