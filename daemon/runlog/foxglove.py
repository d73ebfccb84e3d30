"""Foxglove's well-known 3D schemas, as JSON Schema, for the run log's scene channels.

Foxglove's 3D panel draws a channel whose schema is named ``foxglove.FrameTransforms``
or ``foxglove.SceneUpdate`` and whose messages have those schemas' fields: the names
(``frame_id``, ``frame_locked``, ``child_frame_id`` ...) are what it reads, so they
are spelled here exactly as Foxglove publishes them (its ``foxglove-schemas`` JSON
Schemas). The dicts are written out here rather than loaded from a package: the log
needs no plugin and the writer process no further dependency.

Three departures from the published files, none of which changes what Foxglove
reads: each object lists its fields in ``required`` (the writer always writes every
one of them, and a test validating the messages should notice one missing); the
primitives the scene does not use (triangle lists, text, models) are left out of
:data:`SCENE_UPDATE_SCHEMA` (Foxglove reads the primitive arrays it finds and treats
a missing one as empty); and the two enumerations (``LinePrimitive.type``,
``SceneEntityDeletion.type``) are integers bounded to their values, named in the
description, instead of the originals' ``oneOf`` of constants, so that every schema
of the log stays within the plain constructs the project's schemas keep to
(``tests/daemon/test_recordings.py``: one ``type`` per property, no ``oneOf``).
"""

from __future__ import annotations

from typing import Any

__all__ = ["FRAME_TRANSFORMS_NAME", "FRAME_TRANSFORMS_SCHEMA", "LINE_STRIP", "SCENE_UPDATE_NAME",
           "SCENE_UPDATE_SCHEMA"]

FRAME_TRANSFORMS_NAME = "foxglove.FrameTransforms"
SCENE_UPDATE_NAME = "foxglove.SceneUpdate"
#: ``foxglove.LineType`` values
LINE_STRIP = 0
LINE_LOOP = 1
LINE_LIST = 2


def _obj(title: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object", "properties": properties,
            "required": list(properties)}


def _num(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _time(title: str, description: str, signed: bool = False) -> dict[str, Any]:
    sec: dict[str, Any] = {"type": "integer"} if signed else {"type": "integer", "minimum": 0}
    return {"type": "object", "title": title, "description": description,
            "properties": {"sec": sec, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
            "required": ["sec", "nsec"]}


def _vector3(description: str) -> dict[str, Any]:
    return _obj("foxglove.Vector3", description, {k: _num(f"{k} coordinate length") for k in "xyz"})


def _point3() -> dict[str, Any]:
    return _obj("foxglove.Point3", "A point representing a position in 3D space",
                {k: _num(f"{k} coordinate position") for k in "xyz"})


def _quaternion(description: str) -> dict[str, Any]:
    return _obj("foxglove.Quaternion", description, {k: _num(f"{k} value") for k in "xyzw"})


def _color(description: str) -> dict[str, Any]:
    names = {"r": "Red", "g": "Green", "b": "Blue", "a": "Alpha"}
    return _obj("foxglove.Color", description,
                {k: _num(f"{v} value between 0 and 1") for k, v in names.items()})


def _pose(description: str) -> dict[str, Any]:
    return _obj("foxglove.Pose", description, {
        "position": _vector3("Point denoting position in 3D space"),
        "orientation": _quaternion("Quaternion denoting orientation in 3D space")})


def _array(items: dict[str, Any], description: str) -> dict[str, Any]:
    return {"type": "array", "items": items, "description": description}


def _enum(title: str, description: str, values: tuple[tuple[str, int, str], ...]) -> dict[str, Any]:
    names = "; ".join(f"{v} {name}: {d}" for name, v, d in values)
    return {"title": title, "type": "integer", "minimum": min(v for _, v, _ in values),
            "maximum": max(v for _, v, _ in values), "description": f"{description} ({names})"}


_FRAME_TRANSFORM = _obj("foxglove.FrameTransform", "A transform between two reference frames in 3D space", {
    "timestamp": _time("time", "Timestamp of transform"),
    "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
    "child_frame_id": {"type": "string", "description": "Name of the child frame"},
    "translation": _vector3("Translation component of the transform"),
    "rotation": _quaternion("Rotation component of the transform"),
})

#: ``foxglove.FrameTransforms``: several transforms in one message.
FRAME_TRANSFORMS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    **_obj(FRAME_TRANSFORMS_NAME, "An array of FrameTransform messages", {
        "transforms": _array(_FRAME_TRANSFORM, "Array of transforms")}),
}

_ARROW = _obj("foxglove.ArrowPrimitive", "A primitive representing an arrow", {
    "pose": _pose("Position of the arrow's tail and orientation of the arrow. Identity orientation means "
                  "the arrow points in the +x direction."),
    "shaft_length": _num("Length of the arrow shaft"),
    "shaft_diameter": _num("Diameter of the arrow shaft"),
    "head_length": _num("Length of the arrow head"),
    "head_diameter": _num("Diameter of the arrow head"),
    "color": _color("Color of the arrow"),
})
_CUBE = _obj("foxglove.CubePrimitive", "A primitive representing a cube or rectangular prism", {
    "pose": _pose("Position of the center of the cube and orientation of the cube"),
    "size": _vector3("Size of the cube along each axis"),
    "color": _color("Color of the cube"),
})
_SPHERE = _obj("foxglove.SpherePrimitive", "A primitive representing a sphere or ellipsoid", {
    "pose": _pose("Position of the center of the sphere and orientation of the sphere"),
    "size": _vector3("Size (diameter) of the sphere along each axis"),
    "color": _color("Color of the sphere"),
})
_CYLINDER = _obj("foxglove.CylinderPrimitive", "A primitive representing a cylinder, elliptic cylinder, "
                 "or truncated cone", {
    "pose": _pose("Position of the center of the cylinder and orientation of the cylinder. The flat face(s) "
                  "are perpendicular to the z-axis."),
    "size": _vector3("Size of the cylinder's bounding box"),
    "bottom_scale": _num("0-1, ratio of the diameter of the cylinder's bottom face (min z) to the bottom of "
                         "the bounding box"),
    "top_scale": _num("0-1, ratio of the diameter of the cylinder's top face (max z) to the top of the "
                      "bounding box"),
    "color": _color("Color of the cylinder"),
})
_LINE = _obj("foxglove.LinePrimitive", "A primitive representing a series of points connected by lines", {
    "type": _enum("foxglove.LineType", "Drawing primitive to use for lines", (
        ("LINE_STRIP", LINE_STRIP, "Connected line segments: 0-1, 1-2, ..., (n-1)-n"),
        ("LINE_LOOP", LINE_LOOP, "Closed polygon: 0-1, 1-2, ..., (n-1)-n, n-0"),
        ("LINE_LIST", LINE_LIST, "Individual line segments: 0-1, 2-3, 4-5, ..."))),
    "pose": _pose("Origin of lines relative to reference frame"),
    "thickness": _num("Line thickness"),
    "scale_invariant": {"type": "boolean", "description": "Indicates whether `thickness` is a fixed size in "
                        "screen pixels (true), or specified in world coordinates and scales with distance "
                        "from the camera (false)"},
    "points": _array(_point3(), "Points along the line"),
    "color": _color("Solid color to use for the whole line. One of `color` or `colors` must be provided."),
    "colors": _array(_color("A color in RGBA format"), "Per-point colors (if specified, must have the same "
                     "length as `points`). One of `color` or `colors` must be provided."),
    "indices": _array({"type": "integer", "minimum": 0}, "Indices into the `points` and `colors` attribute "
                      "arrays, which can be used to avoid duplicating attribute data."),
})
_KEY_VALUE = _obj("foxglove.KeyValuePair", "A key with its associated value", {
    "key": {"type": "string", "description": "Key"}, "value": {"type": "string", "description": "Value"}})

_ENTITY = _obj("foxglove.SceneEntity", "A visual element in a 3D scene. An entity may be composed of "
               "multiple primitives which all share the same frame of reference.", {
    "timestamp": _time("time", "Timestamp of the entity"),
    "frame_id": {"type": "string", "description": "Frame of reference"},
    "id": {"type": "string", "description": "Identifier for the entity. A entity will replace any prior "
           "entity on the same topic with the same `id`."},
    "lifetime": _time("duration", "Length of time (relative to `timestamp`) after which the entity should be "
                      "automatically removed. Zero value indicates the entity should remain visible until "
                      "it is replaced or deleted.", signed=True),
    "frame_locked": {"type": "boolean", "description": "Whether the entity should keep its location in the "
                     "fixed frame (false) or follow the frame specified in `frame_id` as it moves relative "
                     "to the fixed frame (true)"},
    "metadata": _array(_KEY_VALUE, "Additional user-provided metadata associated with the entity. Keys must "
                       "be unique."),
    "arrows": _array(_ARROW, "Arrow primitives"),
    "cubes": _array(_CUBE, "Cube primitives"),
    "spheres": _array(_SPHERE, "Sphere primitives"),
    "cylinders": _array(_CYLINDER, "Cylinder primitives"),
    "lines": _array(_LINE, "Line primitives"),
})
_DELETION = _obj("foxglove.SceneEntityDeletion", "Command to remove previously published entities", {
    "timestamp": _time("time", "Timestamp of the deletion. Only matching entities earlier than this "
                       "timestamp will be deleted."),
    "type": _enum("foxglove.SceneEntityDeletionType", "Type of deletion action to perform", (
        ("MATCHING_ID", 0, "Delete the existing entity on the same topic that has the provided `id`"),
        ("ALL", 1, "Delete all existing entities on the same topic"))),
    "id": {"type": "string", "description": "Identifier which must match if `type` is `MATCHING_ID`."},
})

#: ``foxglove.SceneUpdate``: entities to add or replace, and deletions.
SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    **_obj(SCENE_UPDATE_NAME, "An update to the entities displayed in a 3D scene", {
        "deletions": _array(_DELETION, "Scene entities to delete"),
        "entities": _array(_ENTITY, "Scene entities to add or replace"),
    }),
}
