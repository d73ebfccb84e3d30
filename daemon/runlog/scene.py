"""The run log's 3D scene: Foxglove transforms and scene entities, made in the writer process.

The writer process (:mod:`reflexd.daemon.runlog.writer`) feeds :class:`SceneBuilder`
the arm states it already decodes and the task descriptions the control side hands
over once per task; the builder returns the extra messages of four channels, all
JSON with Foxglove's own schemas (:mod:`reflexd.daemon.runlog.foxglove`), so that
Foxglove's 3D panel draws the run without a plugin:

==================  ============================  ==========================================
topic               schema                        content, rate
==================  ============================  ==========================================
``/tf``             ``foxglove.FrameTransforms``  board -> device -> base -> upper_arm ->
                                                  lower_arm -> tool, 50 Hz of log time
``/scene/arm``      ``foxglove.SceneUpdate``      the links, the tool tip and the device's
                                                  base, in their own frames (frame-locked),
                                                  once per file
``/scene/task``     ``foxglove.SceneUpdate``      the board (a thin box), the obstacle
                                                  box(es), the planned path (line strip),
                                                  start and goal, once per task and file
``/scene/path``     ``foxglove.SceneUpdate``      the tool's path so far (line strip), 4 Hz
==================  ============================  ==========================================

Frames. ``board`` is the root (z up, the board's surface at z = 0). The device frame
sits where :class:`~reflexd.drivers.touch.kinematics.BoardPlacement` puts it
(``p_device = R p_board + t``, so ``device`` in ``board`` is ``(R^T, -R^T t)``).
``base`` is the turret, on the shoulder axis at ``(0, l2, -l1)`` of the device frame,
yawed by ``-q1`` about the device's y; ``upper_arm`` pitches by ``-q2`` about its x,
so its +z runs along the upper arm; ``lower_arm``, at ``(0, 0, l1)`` of the upper
arm, is pitched by ``pi/2 - q3 + q2`` (q3 is the lower arm's absolute angle), its +z
along the lower arm; ``tool`` is at ``(0, 0, l2)`` of it. Composed, the tool frame's
origin in ``board`` is :meth:`~reflexd.drivers.touch.model.TouchModel.fk` of the
logged ``q_rad`` (``tests/daemon/test_scene.py``: within 1e-9 m). The kinematic
constants come from the arm's model (:meth:`SceneGeometry.from_model`), written into
the writer's configuration once: this module uses only the standard library and
``math``, as the writer process does.

Rates, and why. Every ``/tf`` message holds all five transforms (a reader that seeks
gets them from the last message alone). At the loop's 1 kHz they would be about
930 bytes of JSON a tick, more than the tick's five messages (about 800); Foxglove
draws at most at the display's rate, so ``/tf`` follows the arm state at 50 Hz
(:data:`TF_PERIOD_NS`), chosen on the records' stamps (deterministic in lockstep and
replay). The path so far is sampled at 20 Hz (every 2.5 mm at a typical 5 cm/s) and
republished whole at 4 Hz, so that a reader seeking anywhere sees the full path from
one message; it is cleared at each task and keeps the last :data:`PATH_POINTS`
points (a minute) while a serving daemon holds between tasks. What it costs is
measured in the README ("Running the controller", the 3D scene).

An obstacle announced during a task (the ``/events`` ``obstacle announced`` the
writer already decodes, :mod:`reflexd.daemon.loop.react`) is added to
``/scene/task`` as a box of its own colour (``announced_obstacles``), the scene
republished at once; the planned path stays the one the task started with (the
re-planned reference is in ``/reference``, the tool's path in ``/scene/path``).

The task scene: the control side attaches a JSON document named
:data:`TASK_ATTACHMENT` (:func:`task_document`) through the log's reliable path when
a task starts (planned on the worker thread of a serving daemon, so the control
thread only queues the bytes); the writer turns it into a ``/scene/task`` message
instead of an attachment. Each new file (a rotation) repeats ``/scene/arm`` and the
last ``/scene/task`` at its first tick, so each part draws on its own.
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from reflexd.daemon.runlog.foxglove import LINE_STRIP
from reflexd.daemon.runlog.records import ARM_STATE
from reflexd.daemon.runlog.schemas import SCENE_ARM_TOPIC, SCENE_PATH_TOPIC, SCENE_TASK_TOPIC, TF_TOPIC

__all__ = ["FRAMES", "PATH_POINTS", "PATH_PERIOD_NS", "SCENE_TOPICS", "TASK_ATTACHMENT", "TF_PERIOD_NS",
           "SceneBuilder", "SceneGeometry", "task_document"]

#: The scene's topics, in channel order after the run log's own.
SCENE_TOPICS = (TF_TOPIC, SCENE_ARM_TOPIC, SCENE_TASK_TOPIC, SCENE_PATH_TOPIC)
_TF, _ARM, _TASK, _PATH = range(4)

#: Frames from the root down, each the child of the one before.
FRAMES = ("board", "device", "base", "upper_arm", "lower_arm", "tool")
#: Name of the attachment record that carries a task's scene to the writer.
TASK_ATTACHMENT = "scene/task.json"
#: ``/tf`` period, ns of log time (50 Hz).
TF_PERIOD_NS = 20_000_000
#: Sampling period of the path so far, ns (20 Hz).
PATH_SAMPLE_NS = 50_000_000
#: Period of ``/scene/path``, ns (4 Hz).
PATH_PERIOD_NS = 250_000_000
#: Most points of the path so far (a minute at 20 Hz).
PATH_POINTS = 1200

_NS = 1_000_000_000
_HALF_PI = 0.5 * math.pi


@dataclass(frozen=True)
class SceneGeometry:
    """The Touch's kinematic constants the scene needs (picklable: it crosses into the
    writer process).

    Attributes:
        R_device_board: row-major 3x3, ``p_device = R p_board + t``.
        t_device_board_m: the board origin in the device frame, m.
        l1_m, l2_m: upper- and lower-arm lengths, m.
    """

    R_device_board: tuple[float, ...]
    t_device_board_m: tuple[float, float, float]
    l1_m: float
    l2_m: float

    @classmethod
    def from_model(cls, model: Any) -> SceneGeometry:
        """From a :class:`~reflexd.drivers.touch.model.TouchModel` (its
        ``kernel_constants()["kinematics"]``: R row-major, t, l1, l2, limits)."""
        k = model.kernel_constants()["kinematics"]
        return cls(tuple(float(v) for v in k[:9]), (float(k[9]), float(k[10]), float(k[11])),
                   float(k[12]), float(k[13]))


def _quat_of_matrix(m: Sequence[float]) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a row-major rotation matrix (Shepperd's method: the largest
    of the four squared components first, for accuracy)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return ((m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s)
    if m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        return (0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s)
    if m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        return ((m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s)
    s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
    return ((m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s)


def task_document(board_size_m: Sequence[float], obstacle_size_m: float, start_m: Sequence[float],
                  goal_m: Sequence[float], obstacle_m: Sequence[float] | None,
                  path_board_m: Sequence[Sequence[float]], *, path_step: int = 20,
                  other_obstacles_m: Sequence[Sequence[float]] = ()) -> bytes:
    """The task's scene as the control side hands it to the writer (UTF-8 JSON).

    ``path_board_m`` is the planned tool path (board frame, m, one row per tick); every
    ``path_step``-th row is kept (20: 50 Hz at 1 kHz, 501 points for a 10 s task, about
    30 KB once per task) and the last. ``obstacle_m`` is (x, y, height), m, or None;
    ``other_obstacles_m`` are further boxes of the same footprint (the simulation's
    ``[sim] obstacles_m``).
    """
    n = len(path_board_m)
    rows = [path_board_m[i] for i in range(0, n, max(1, int(path_step)))]
    if n and (n - 1) % max(1, int(path_step)):
        rows.append(path_board_m[n - 1])
    doc = {"board_size_m": [float(v) for v in board_size_m], "obstacle_size_m": float(obstacle_size_m),
           "start_m": [float(v) for v in start_m], "goal_m": [float(v) for v in goal_m],
           "obstacle_m": None if obstacle_m is None else [float(v) for v in obstacle_m],
           "other_obstacles_m": [[float(v) for v in o] for o in other_obstacles_m],
           "path_board_m": [[float(v) for v in p] for p in rows]}
    return json.dumps(doc, separators=(",", ":")).encode()


# ---------------------------------------------------------------- JSON pieces

def _t(stamp_ns: int) -> dict[str, int]:
    sec, nsec = divmod(stamp_ns, _NS)
    return {"sec": sec, "nsec": nsec}


def _v(x: float, y: float, z: float) -> dict[str, float]:
    return {"x": x, "y": y, "z": z}


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0,
          q: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)) -> dict[str, Any]:
    return {"position": _v(x, y, z), "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _entity(stamp_ns: int, frame: str, eid: str, *, locked: bool = True,
            **prims: list[Any]) -> dict[str, Any]:
    e: dict[str, Any] = {"timestamp": _t(stamp_ns), "frame_id": frame, "id": eid,
                         "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": locked, "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines"):
        e[kind] = prims.get(kind, [])
    return e


def _cube(x: float, y: float, z: float, sx: float, sy: float, sz: float, color: dict[str, float]
          ) -> dict[str, Any]:
    return {"pose": _pose(x, y, z), "size": _v(sx, sy, sz), "color": color}


def _sphere(x: float, y: float, z: float, d: float, color: dict[str, float]) -> dict[str, Any]:
    return {"pose": _pose(x, y, z), "size": _v(d, d, d), "color": color}


def _line(points: list[dict[str, float]], color: dict[str, float], thickness: float) -> dict[str, Any]:
    return {"type": LINE_STRIP, "pose": _pose(), "thickness": thickness, "scale_invariant": True,
            "points": points, "color": color, "colors": [], "indices": []}


def _update(entities: list[dict[str, Any]], deletions: list[dict[str, Any]] | None = None) -> bytes:
    return json.dumps({"deletions": deletions or [], "entities": entities}, separators=(",", ":")).encode()


def _delete_all(stamp_ns: int) -> dict[str, Any]:
    return {"timestamp": _t(stamp_ns), "type": 1, "id": ""}


# one transform of /tf, %-formatted: sec, nsec, parent, child, translation, rotation
_TF_ONE = ('{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"%s","child_frame_id":"%s",'
           '"translation":{"x":%r,"y":%r,"z":%r},"rotation":{"x":%r,"y":%r,"z":%r,"w":%r}}')
_LINK_DIAMETER_M = 0.012
_ARM_GREY = _rgba(0.62, 0.64, 0.68)
_TOOL_RED = _rgba(0.85, 0.15, 0.1)


# ---------------------------------------------------------------- the builder

class SceneBuilder:
    """Turns arm states and task documents into the scene's messages (module docstring).

    Each method returns ``[(scene topic index, stamp_ns, JSON bytes), ...]``, the index
    into :data:`SCENE_TOPICS`; the caller writes them with its own messages.
    """

    def __init__(self, geometry: SceneGeometry) -> None:
        self.geometry = g = geometry
        R, t = g.R_device_board, g.t_device_board_m
        rt = (R[0], R[3], R[6], R[1], R[4], R[7], R[2], R[5], R[8])  # R^T, row-major
        # device in board: rotation R^T, translation -R^T t
        self._device = (-(rt[0] * t[0] + rt[1] * t[1] + rt[2] * t[2]),
                        -(rt[3] * t[0] + rt[4] * t[1] + rt[5] * t[2]),
                        -(rt[6] * t[0] + rt[7] * t[1] + rt[8] * t[2]), *_quat_of_matrix(rt))
        #: the next stamp at or after which /tf is due (None: at the next arm state)
        self.next_ns: int | None = None
        self._next_sample: int | None = None
        self._next_path: int | None = None
        self._path: deque[tuple[float, float, float]] = deque(maxlen=PATH_POINTS)
        self._task: bytes | None = None  # the last /scene/task message, repeated in each file
        self._doc: dict[str, Any] | None = None  # the task's document
        self._announced: list[tuple[float, float, float]] = []  # obstacles announced during the task
        self._task_in_file = False  # the current file has it already
        self._new_file = True

    def new_file(self) -> None:
        """A new file begins: its first tick repeats the arm's entities and the task."""
        self._new_file = True
        self._task_in_file = False
        self.next_ns = None

    def transforms(self, stamp_ns: int, q1: float, q2: float, q3: float) -> bytes:
        """The ``/tf`` message of joint angles ``q`` (device convention), rad."""
        g = self.geometry
        sec, nsec = divmod(stamp_ns, _NS)
        h1, h2, h3 = -0.5 * q1, -0.5 * q2, 0.5 * (_HALF_PI - q3 + q2)
        parts = (
            ("board", "device", self._device),
            ("device", "base", (0.0, g.l2_m, -g.l1_m, 0.0, math.sin(h1), 0.0, math.cos(h1))),
            ("base", "upper_arm", (0.0, 0.0, 0.0, math.sin(h2), 0.0, 0.0, math.cos(h2))),
            ("upper_arm", "lower_arm", (0.0, 0.0, g.l1_m, math.sin(h3), 0.0, 0.0, math.cos(h3))),
            ("lower_arm", "tool", (0.0, 0.0, g.l2_m, 0.0, 0.0, 0.0, 1.0)),
        )
        body = ",".join(_TF_ONE % (sec, nsec, p, c, *v) for p, c, v in parts)
        return ('{"transforms":[' + body + "]}").encode()

    def arm_entities(self, stamp_ns: int) -> bytes:
        """``/scene/arm``: the base's turret, both links and the tool tip, frame-locked."""
        g = self.geometry
        d = _LINK_DIAMETER_M
        up = (-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))  # a cylinder's z turned onto the frame's y

        def cyl(z0: float, length: float, q: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
                y0: float = 0.0, dia: float = d) -> dict[str, Any]:
            return {"pose": _pose(0.0, y0, z0, q), "size": _v(dia, dia, length), "bottom_scale": 1.0,
                    "top_scale": 1.0, "color": _ARM_GREY}

        base_h = g.l2_m  # from the shoulder down to the level of the home tip
        return _update([
            _entity(stamp_ns, "base", "base", cylinders=[cyl(0.0, base_h, up, y0=-base_h / 2, dia=2.5 * d)]),
            _entity(stamp_ns, "upper_arm", "upper_arm", cylinders=[cyl(g.l1_m / 2, g.l1_m)],
                    spheres=[_sphere(0.0, 0.0, 0.0, 1.6 * d, _ARM_GREY)]),
            _entity(stamp_ns, "lower_arm", "lower_arm", cylinders=[cyl(g.l2_m / 2, g.l2_m)],
                    spheres=[_sphere(0.0, 0.0, 0.0, 1.4 * d, _ARM_GREY)]),
            _entity(stamp_ns, "tool", "tool", spheres=[_sphere(0.0, 0.0, 0.0, 0.008, _TOOL_RED)]),
        ])

    def task(self, stamp_ns: int, document: bytes) -> list[tuple[int, int, bytes]]:
        """A task's document (:func:`task_document`) -> its ``/scene/task`` message, and
        the path so far cleared (a ``/scene/path`` deletion).

        Raises:
            ValueError: the document is not such JSON (a bug: the control side wrote it).
        """
        try:
            doc = json.loads(document)
            msg = self._task_entities(stamp_ns, doc, [])
        except (ValueError, KeyError, TypeError, IndexError) as e:
            raise ValueError(f"{TASK_ATTACHMENT}: not a task scene ({e})") from None
        self._task, self._doc, self._announced = msg, doc, []
        self._task_in_file = True
        self._path.clear()
        self._next_sample = None
        return [(_TASK, stamp_ns, msg), (_PATH, stamp_ns, _update([], [_delete_all(stamp_ns)]))]

    def event(self, stamp_ns: int, data: bytes) -> list[tuple[int, int, bytes]]:
        """An ``/events`` message: an ``obstacle announced`` adds its box to the task's
        scene (republished); any other event, or one before a task, changes nothing."""
        if b'"obstacle announced"' not in data or self._doc is None:
            return []
        try:
            ev = json.loads(data)
            if ev.get("reason") != "obstacle announced":
                return []
            x, y, h = (float(v) for v in json.loads(ev["detail"]["obstacle_m"]))
        except (ValueError, KeyError, TypeError):
            return []  # not one the reactor wrote: nothing to draw
        self._announced.append((x, y, h))
        self._task = self._task_entities(stamp_ns, self._doc, self._announced)
        self._task_in_file = True
        return [(_TASK, stamp_ns, self._task)]

    @staticmethod
    def _task_entities(stamp_ns: int, doc: dict[str, Any], announced: list[tuple[float, float, float]]
                       ) -> bytes:
        bx, by = (float(v) for v in doc["board_size_m"])
        s = float(doc["obstacle_size_m"])
        task_box = [] if doc["obstacle_m"] is None else [doc["obstacle_m"]]
        boxes = task_box + list(doc["other_obstacles_m"])
        obstacles = [_cube(float(x), float(y), float(h) / 2, s, s, float(h), _rgba(0.2, 0.2, 0.22, 0.75))
                     for x, y, h in boxes]
        path = [_v(float(x), float(y), float(z)) for x, y, z in doc["path_board_m"]]
        start, goal = doc["start_m"], doc["goal_m"]
        ents = [
            _entity(stamp_ns, "board", "board", cubes=[_cube(bx / 2, by / 2, -0.0025, bx, by, 0.005,
                                                             _rgba(0.80, 0.70, 0.52))]),
            _entity(stamp_ns, "board", "obstacles", cubes=obstacles),
            _entity(stamp_ns, "board", "announced_obstacles", cubes=[
                _cube(x, y, h / 2, s, s, h, _rgba(0.9, 0.45, 0.05, 0.8)) for x, y, h in announced]),
            _entity(stamp_ns, "board", "planned_path", lines=[_line(path, _rgba(0.12, 0.47, 0.71), 2.5)]),
            _entity(stamp_ns, "board", "start_goal", spheres=[
                _sphere(*(float(v) for v in start), 0.006, _rgba(0.17, 0.63, 0.17)),
                _sphere(*(float(v) for v in goal), 0.006, _rgba(0.1, 0.1, 0.1))]),
        ]
        return _update(ents, [_delete_all(stamp_ns)])

    def arm_state(self, stamp_ns: int, q1: float, q2: float, q3: float,
                  p_board: tuple[float, float, float]) -> list[tuple[int, int, bytes]]:
        """The scene's messages due at an arm state (call only when ``stamp_ns >=
        next_ns``, or ``next_ns`` is None; the caller checks, so a tick costs one
        comparison): ``/tf``, and at their rates the path so far and, at a file's first
        tick, the arm's entities and the last task."""
        out: list[tuple[int, int, bytes]] = []
        if self._new_file:
            self._new_file = False
            out.append((_ARM, stamp_ns, self.arm_entities(stamp_ns)))
            if self._task is not None and not self._task_in_file:
                self._task_in_file = True
                out.append((_TASK, stamp_ns, self._task))
        out.append((_TF, stamp_ns, self.transforms(stamp_ns, q1, q2, q3)))
        self.next_ns = (stamp_ns // TF_PERIOD_NS + 1) * TF_PERIOD_NS
        if self._next_sample is None or stamp_ns >= self._next_sample:
            self._path.append(p_board)
            self._next_sample = (stamp_ns // PATH_SAMPLE_NS + 1) * PATH_SAMPLE_NS
        if self._next_path is None or stamp_ns >= self._next_path:
            self._next_path = (stamp_ns // PATH_PERIOD_NS + 1) * PATH_PERIOD_NS
            out.append((_PATH, stamp_ns, self._path_message(stamp_ns)))
        return out

    def _path_message(self, stamp_ns: int) -> bytes:
        """The path so far, whole (a reader that seeks needs only the last one); its
        points rounded to 10 um, which shortens the JSON by a third."""
        pts = [_v(round(x, 5), round(y, 5), round(z, 5)) for x, y, z in self._path]
        return _update([_entity(stamp_ns, "board", "path", locked=False,
                                lines=[_line(pts, _rgba(0.84, 0.15, 0.16), 3.0)])])

    def arm_record(self, buf: bytes | bytearray | memoryview, off: int) -> list[tuple[int, int, bytes]]:
        """:meth:`arm_state` of the ``K_ARM_STATE`` record at ``buf[off:]`` (header included)."""
        v = ARM_STATE.unpack_from(buf, off)
        return self.arm_state(v[2], v[3], v[4], v[5], (v[13], v[14], v[15]))
