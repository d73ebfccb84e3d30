"""Message schemas of reflexd's MCAP files: one registry, JSON Schema, JSON messages.

Every channel reflexd writes is declared here, as ``topic -> (schema name,
schema dict)`` in :data:`CHANNELS`. Schemas are JSON Schema (draft 2020-12)
with MCAP schema encoding ``"jsonschema"`` and message encoding ``"json"``, so
Foxglove decodes and plots them without plugins.

Times inside messages are ``{"sec": int, "nsec": int}`` objects rather than
int64 nanoseconds: JavaScript readers parse JSON numbers as doubles and would
round nanosecond stamps (2**53 ns is only ~104 days). ``nsec`` is always in
``[0, 1e9)``, so times before the epoch have a negative ``sec``.

Foxglove derives its datatypes from the schema and rejects some constructs
(see its ``parseJsonSchema``): every property needs one ``type`` string, every
object needs ``properties``, array items must be scalars or objects (no arrays
of arrays), and ``oneOf`` is only for numeric enums. Hence: EMG samples are a
flat sample-major list, and an absent obstacle is an omitted key, not ``null``.

The daemon's run-log channels (``/arm/command``, ``/reference``,
``/emg/stiffness``, ``/loop/timing``, ``/events``) are declared at the end of
this module with :func:`register`; ``/arm/state`` and ``/emg/raw`` are shared
with the recordings. In those run-log channels a non-finite float (a NaN the
supervisor is about to trip on) is written as JSON ``null``: JSON has no NaN,
and a bare ``NaN`` token would make JavaScript readers reject the whole message.
"""

from __future__ import annotations

import json
from typing import Any

from reflexd.daemon.runlog.foxglove import (
    FRAME_TRANSFORMS_NAME,
    FRAME_TRANSFORMS_SCHEMA,
    SCENE_UPDATE_NAME,
    SCENE_UPDATE_SCHEMA,
)

__all__ = [
    "ARM_COMMAND_TOPIC",
    "ARM_STATE_TOPIC",
    "CHANNELS",
    "DEMO_TRIAL_TOPIC",
    "EMG_RAW_TOPIC",
    "EMG_STIFFNESS_TOPIC",
    "EVENTS_TOPIC",
    "GRIPPER_STATE_TOPIC",
    "LOOP_TIMING_TOPIC",
    "MESSAGE_ENCODING",
    "REFERENCE_TOPIC",
    "SCENE_ARM_TOPIC",
    "SCENE_PATH_TOPIC",
    "SCENE_TASK_TOPIC",
    "SCHEMA_ENCODING",
    "SIM_OBJECT_TOPIC",
    "STIFFNESS_SOURCES",
    "TF_TOPIC",
    "TIME_SCHEMA",
    "known_schema_names",
    "register",
    "schema_data",
    "stamp_from_json",
    "stamp_to_json",
]

#: MCAP schema encoding of every schema here.
SCHEMA_ENCODING = "jsonschema"
#: MCAP message encoding of every channel here.
MESSAGE_ENCODING = "json"

_DRAFT = "https://json-schema.org/draft/2020-12/schema"
_NS_PER_S = 1_000_000_000

ARM_STATE_TOPIC = "/arm/state"
EMG_RAW_TOPIC = "/emg/raw"
DEMO_TRIAL_TOPIC = "/demo/trial"
ARM_COMMAND_TOPIC = "/arm/command"
REFERENCE_TOPIC = "/reference"
EMG_STIFFNESS_TOPIC = "/emg/stiffness"
LOOP_TIMING_TOPIC = "/loop/timing"
EVENTS_TOPIC = "/events"
GRIPPER_STATE_TOPIC = "/gripper/state"
SIM_OBJECT_TOPIC = "/sim/object"
# the 3D scene's channels (Foxglove's schemas; made by the writer, reflexd.daemon.runlog.scene)
TF_TOPIC = "/tf"
SCENE_ARM_TOPIC = "/scene/arm"
SCENE_TASK_TOPIC = "/scene/task"
SCENE_PATH_TOPIC = "/scene/path"

#: Where the stiffness of a tick came from (``/emg/stiffness`` field ``source``).
STIFFNESS_SOURCES = ("emg", "skill", "safe")

#: A time, as Foxglove recognises it (an object with exactly ``sec`` and ``nsec``).
TIME_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {
        "sec": {"type": "integer"},
        "nsec": {"type": "integer", "minimum": 0, "maximum": _NS_PER_S - 1},
    },
    "required": ["sec", "nsec"],
    "additionalProperties": False,
}


def _vector(n: int, description: str) -> dict[str, Any]:
    """Schema of a fixed-length list of ``n`` numbers."""
    return {
        "type": "array",
        "items": {"type": "number"},
        "minItems": n,
        "maxItems": n,
        "description": description,
    }


_STRING_MAP: dict[str, Any] = {"type": "object", "properties": {},
                               "additionalProperties": {"type": "string"}}

def _message(title: str, description: str, properties: dict[str, Any],
             optional: tuple[str, ...] = ()) -> dict[str, Any]:
    """The JSON Schema of one topic's messages: an object with ``properties``, each
    of them required but the ``optional`` ones."""
    return {"$schema": _DRAFT, "title": title, "description": description, "type": "object",
            "properties": properties, "required": [k for k in properties if k not in optional]}


def _field(kind: str, description: str, **extra: Any) -> dict[str, Any]:
    """A scalar field: ``kind`` is the JSON type; ``extra`` holds bounds or an enum."""
    return {"type": kind, **extra, "description": description}


ARM_STATE_SCHEMA = _message("reflexd.ArmState", "One sample of the arm (1 kHz).", {
    "stamp": {**TIME_SCHEMA, "description": "sample time"},
    "t_s": _field("number", "time since the recording's t0, s: the exact float64 that rounds to stamp "
                            "(optional; stamp is authoritative)"),
    "q_rad": _vector(3, "joint angles, rad (device convention, joint 3 absolute)"),
    "qd_rad_s": _vector(3, "joint velocities, rad/s"),
    "gimbal_rad": _vector(3, "gimbal angles, rad"),
    "buttons": _field("integer", "stylus button bitmask (button 1 = bit 0)", minimum=0),
    "p_board_tool_m": _vector(3, "tool position in the board frame, m"),
}, optional=("t_s",))

EMG_BATCH_SCHEMA = _message("reflexd.EmgBatch", "Raw EMG samples as the armband delivers them (usually 2 per "
                            "message).", {
    "stamps": _field("array", "nominal time of each sample", items=TIME_SCHEMA),
    "t_s": _field("array", "time of each sample since the recording's t0, s (optional)",
                  items={"type": "number"}),
    "samples": _field("array", "raw ADC counts (int8), 8 per sample, sample-major: "
                               "len(samples) == 8 * len(stamps)",
                      items={"type": "integer", "minimum": -128, "maximum": 127}),
    "lost": _field("integer", "samples known lost before this batch", minimum=0),
}, optional=("t_s",))

_OBSTACLE_SCHEMA: dict[str, Any] = {
    "type": "object",
    "description": "the obstacle; absent for an ordinary trial",
    "properties": {
        "p_board_m": _vector(2, "centre of the footprint on the board, m"),
        "height_m": {"type": "number", "exclusiveMinimum": 0, "description": "height, m"},
        "size_m": {"type": "number", "exclusiveMinimum": 0,
                   "description": "side of the square footprint, m"},
    },
    "required": ["p_board_m", "height_m", "size_m"],
}

DEMO_TRIAL_SCHEMA: dict[str, Any] = {
    "$schema": _DRAFT,
    "title": "reflexd.DemoTrial",
    "description": "Condition and task of one demonstration (once, at the recording's start).",
    "type": "object",
    "properties": {
        "trial_id": {"type": "string"},
        "t0": {**TIME_SCHEMA, "description": "absolute time of t_s == 0"},
        "label": {
            "type": "object",
            "properties": {
                "kind": {"type": "string", "enum": ["ordinary", "reactive"]},
                "distance": {"type": "string"},
                "height": {"type": "string"},
                "direction": {"type": "string"},
            },
            "required": ["kind"],
            "additionalProperties": {"type": "string"},
        },
        "start_board_m": _vector(3, "nominal start in the board frame, m"),
        "goal_board_m": _vector(3, "nominal goal in the board frame, m"),
        "obstacle": _OBSTACLE_SCHEMA,
        "synthetic": {"type": "boolean", "description": "made by the simulated demonstrator"},
        "meta": _STRING_MAP,
    },
    "required": ["trial_id", "t0", "label", "start_board_m", "goal_board_m", "synthetic",
                 "meta"],
}

#: topic -> (schema name, JSON Schema). Extend with :func:`register`, not by assignment.
CHANNELS: dict[str, tuple[str, dict[str, Any]]] = {
    ARM_STATE_TOPIC: ("reflexd.ArmState", ARM_STATE_SCHEMA),
    EMG_RAW_TOPIC: ("reflexd.EmgBatch", EMG_BATCH_SCHEMA),
    DEMO_TRIAL_TOPIC: ("reflexd.DemoTrial", DEMO_TRIAL_SCHEMA),
}


def register(topic: str, name: str, schema: dict[str, Any]) -> None:
    """Declare the schema of a channel.

    Registering the same (name, schema) again is a no-op, so modules may
    register at import time.

    Raises:
        ValueError: ``topic`` is already registered with a different schema, or
            ``schema`` is not a JSON object schema.
    """
    if not isinstance(schema, dict) or schema.get("type") != "object":
        raise ValueError(f"schema of {topic} must be a JSON Schema dict of type 'object'")
    old = CHANNELS.get(topic)
    if old is not None and old != (name, schema):
        raise ValueError(f"topic {topic} is already registered with schema {old[0]!r}")
    CHANNELS[topic] = (name, schema)


def schema_data(topic: str) -> bytes:
    """The bytes stored in the MCAP Schema record of ``topic`` (UTF-8 JSON).

    Raises:
        KeyError: ``topic`` is not registered.
    """
    return json.dumps(CHANNELS[topic][1], separators=(",", ":"), sort_keys=True).encode()


def known_schema_names() -> set[str]:
    """Names of every registered schema."""
    return {name for name, _ in CHANNELS.values()}


def stamp_to_json(ns: int) -> dict[str, int]:
    """Integer nanoseconds -> ``{"sec": s, "nsec": n}`` with ``0 <= n < 1e9`` (exact)."""
    sec, nsec = divmod(int(ns), _NS_PER_S)
    return {"sec": sec, "nsec": nsec}


def stamp_from_json(d: Any) -> int:
    """``{"sec": s, "nsec": n}`` -> integer nanoseconds (exact inverse of :func:`stamp_to_json`).

    Raises:
        ValueError: ``d`` is not such an object, the values are not integers
            (booleans are not), or ``nsec`` is outside ``[0, 1e9)``.
    """
    if type(d) is not dict:
        raise ValueError(f"a time must be an object {{sec, nsec}}, got {type(d).__name__}")
    try:
        sec, nsec = d["sec"], d["nsec"]
    except KeyError as e:
        raise ValueError(f"a time needs key {e.args[0]!r}") from None
    if type(sec) is not int or type(nsec) is not int:
        raise ValueError("a time's sec and nsec must be integers")
    if not 0 <= nsec < _NS_PER_S:
        raise ValueError(f"a time's nsec must be in [0, 1e9), got {nsec}")
    return sec * _NS_PER_S + nsec


# ------------------------------------------------ the daemon's run-log channels

def _bools(n: int, description: str) -> dict[str, Any]:
    """Schema of a fixed-length list of ``n`` booleans."""
    return {"type": "array", "items": {"type": "boolean"}, "minItems": n, "maxItems": n,
            "description": description}


ARM_COMMAND_SCHEMA = _message("reflexd.ArmCommand",
                              "What the control law computed and the arm was sent, once per tick.", {
    "stamp": {**TIME_SCHEMA, "description": "tick time (the arm sample it acted on)"},
    "tau_nm": _vector(3, "joint torque sent to the arm after the clamp, N m"),
    "tau_unclamped_nm": _vector(3, "the law's torque before the clamp, N m"),
    "tau_e_hat_nm": _vector(3, "time-delay estimate of the unknown dynamics, N m"),
    "k_imp_nm_s_rad": _vector(3, "effective impedance gain per joint, N m s/rad"),
    "r_rad_s": _vector(3, "sliding variable r = e_dot + k e, rad/s"),
    "saturated": _bools(3, "joint torque at the clamp"),
    "supervisor_state": _field("string", "safety supervisor state"),
})

REFERENCE_SCHEMA = _message("reflexd.Reference", "The reference of one tick: tool path (board frame), "
                            "joint reference, stiffness.", {
    "stamp": {**TIME_SCHEMA, "description": "tick time"},
    "p_board_m": _vector(3, "reference tool position, board frame, m"),
    "v_board_m_s": _vector(3, "reference tool velocity, board frame, m/s"),
    "a_board_m_s2": _vector(3, "reference tool acceleration, board frame, m/s^2"),
    "q_rad": _vector(3, "joint reference, rad"),
    "stiffness": _field("number", "stiffness factor X^sf (dimensionless)"),
    "tracking_error_m": _field("number", "|p_board_tool_m - p_board_m|: the tick's arm state's tool "
                                         "point against this reference, m (derived by the log writer)"),
})

EMG_STIFFNESS_SCHEMA = _message("reflexd.Stiffness",
                                "The stiffness factor used this tick and where it came from.", {
    "stamp": {**TIME_SCHEMA, "description": "tick time"},
    "stiffness": _field("number", "stiffness factor X^sf (dimensionless)"),
    "activation": _field("number", "EMG activation a in [0, 1] (dimensionless; the last value when the "
                                   "source is not emg)"),
    "source": _field("string", "live EMG, the skill's stiffness profile, or the safe value",
                     enum=list(STIFFNESS_SOURCES)),
})

LOOP_TIMING_SCHEMA = _message("reflexd.LoopTiming", "Timing of one control tick.", {
    "stamp": {**TIME_SCHEMA, "description": "the tick's deadline"},
    "k": _field("integer", "tick index since start", minimum=0),
    "lateness_ns": _field("integer", "wake-up time minus deadline, ns"),
    "tick_cost_ns": _field("integer", "time spent in the tick's work, ns", minimum=0),
    "overruns": _field("integer", "missed deadlines so far", minimum=0),
    "log_drops": _field("integer", "log records dropped so far (full hand-off)", minimum=0),
})

EVENT_SCHEMA = _message("reflexd.Event",
                        "A discrete event: a supervisor transition, a trip, a command, a warning.", {
    "stamp": {**TIME_SCHEMA, "description": "time of the event"},
    "kind": _field("string", "what happened, e.g. transition, trip"),
    "from_state": _field("string", "supervisor state before ('' if n/a)"),
    "to_state": _field("string", "supervisor state after ('' if n/a)"),
    "reason": _field("string", "why, in words"),
    "detail": {**_STRING_MAP, "description": "further fields, as strings"},
})

GRIPPER_STATE_SCHEMA = _message("reflexd.GripperState",
                                 "The gripper's reading and the pick-and-place phase (about 100 Hz).", {
    "stamp": {**TIME_SCHEMA, "description": "tick time when the reading was taken over"},
    "position_rad": _field("number", "jaw (shaft) position, rad"),
    "current_a": _field("number", "motor current, A (positive closes the simulated jaw)"),
    "moving": _field("boolean", "the jaw is moving"),
    "hardware_error": _field("integer", "the device's hardware error bits (0 = none)", minimum=0),
    "phase": _field("string", "the pick-and-place phase (none outside a pick-and-place task)",
                    enum=["none", "grasp", "carry", "release", "done", "failed"]),
    # what a replay feeds the pick-and-place machine back (absent from older logs and recordings)
    "tick": _field("integer", "ticks run when the reading was taken over (the tick's index + 1)", minimum=0),
    "applied": _field("integer", "sequence number of the last gripper command sent before the reading "
                                 "(0: none yet)", minimum=0),
    "command_rad": _field("number", "that command's jaw position, rad (null before the first)"),
    "command_a": _field("number", "that command's current limit, A (null before the first)"),
    "link_error": _field("boolean", "the gripper's link reported an error at this reading"),
}, optional=("tick", "applied", "command_rad", "command_a", "link_error"))

SIM_OBJECT_SCHEMA = _message("reflexd.SimObject",
                             "SIMULATION ONLY: the pose of the object the simulated gripper picks.", {
    "stamp": {**TIME_SCHEMA, "description": "tick time"},
    "p_board_m": _vector(3, "the object's centre in the board frame, m"),
    "quat_board_xyzw": _vector(4, "the object's orientation in the board frame, quaternion (x, y, z, w)"),
    "held": _field("boolean", "attached to the tool tip"),
})

register(ARM_COMMAND_TOPIC, "reflexd.ArmCommand", ARM_COMMAND_SCHEMA)
register(GRIPPER_STATE_TOPIC, "reflexd.GripperState", GRIPPER_STATE_SCHEMA)
register(SIM_OBJECT_TOPIC, "reflexd.SimObject", SIM_OBJECT_SCHEMA)
register(REFERENCE_TOPIC, "reflexd.Reference", REFERENCE_SCHEMA)
register(EMG_STIFFNESS_TOPIC, "reflexd.Stiffness", EMG_STIFFNESS_SCHEMA)
register(LOOP_TIMING_TOPIC, "reflexd.LoopTiming", LOOP_TIMING_SCHEMA)
register(EVENTS_TOPIC, "reflexd.Event", EVENT_SCHEMA)
register(TF_TOPIC, FRAME_TRANSFORMS_NAME, FRAME_TRANSFORMS_SCHEMA)
register(SCENE_ARM_TOPIC, SCENE_UPDATE_NAME, SCENE_UPDATE_SCHEMA)
register(SCENE_TASK_TOPIC, SCENE_UPDATE_NAME, SCENE_UPDATE_SCHEMA)
register(SCENE_PATH_TOPIC, SCENE_UPDATE_NAME, SCENE_UPDATE_SCHEMA)
