"""The control socket's protocol: what a request line may say and what a reply says.

Holds the protocol's constants, its error types (also those of the server and
the client in :mod:`reflexd.daemon.control.server` and
:mod:`reflexd.daemon.control.client`), the validation of requests and their
arguments, and the JSON decoding of request lines and encoding of replies.
Pure: no sockets, no threads, no I/O.

Protocol (one request and one reply per line, UTF-8, ``\\n`` terminated)::

    -> {"id": 7, "command": "task", "args": {"start": [4, 6, 0], "goal": [18, 4, 0],
        "obstacle": [10, 5, 4], "strategy": "left-forward", "unit": "cm"}}
    <- {"ok": true, "id": 7, "result": {...}}
    <- {"ok": false, "id": 7, "error": {"code": "bad_args", "message": "args.start[1]: ..."}}

Every non-blank line gets exactly one reply, in order. ``id`` (a string, an
integer or null) is echoed; a reply always carries ``"id"`` (null when the
request gave none or gave an invalid one). Error codes: ``bad_json`` (not
UTF-8, not JSON, not an object, duplicate keys), ``too_long`` (a line over the
limit; the rest of it up to the next newline is discarded), ``unknown_command``,
``bad_args``, ``refused`` (the daemon will not do it now, the peer is not
allowed, a slot kept for stops, planning over its time limit),
``rate_limited`` (more requests than the connection's token bucket allows;
``stop`` and ``estop`` are never limited), ``internal`` (a bug in the handler;
logged). Blank lines are ignored. A partial line at end of file is not a
request and is dropped.

Who asks: the server reads every connection's peer credentials
(``SO_PEERCRED``) into a :class:`Peer` and hands it to the handler with each
request; the state-changing commands (:data:`STATE_COMMANDS`) are audited with
it.

Commands and their arguments (:func:`validate_request` checks them all; the
handler receives the normalised form on the right, so it never parses):

* ``status``, ``stop``, ``estop``, ``reset`` — no arguments -> ``{}``;
* ``load`` ``{"path": "/abs/skill.json"}`` -> ``{"path": str}`` (absolute:
  the daemon's working directory is not the client's);
* ``task`` ``{"start": [x, y, z], "goal": [x, y, z], "obstacle": [x, y, h] | null,
  "strategy": number | name, "unit": "m" | "cm", "pick_place": bool}`` ->
  ``{"start_m": (3 floats), "goal_m": ..., "obstacle_m": ... | None,
  "strategy": float | str | None}`` in metres, with ``"pick_place": True`` when
  asked for (a pick and place needs the daemon's gripper); ``obstacle`` needs ``strategy``
  (as ``reflexd generalize`` does). Strategy names are resolved by the handler,
  which knows the skill; it raises :class:`InvalidArguments` for an unknown one.
* ``obstacle`` ``{"obstacle": [x, y, h], "strategy": number | name | null,
  "unit": "m" | "cm"}`` -> ``{"obstacle_m": (3 floats), "strategy": ...}``: an
  obstacle that has appeared in front of the running task (board frame, the
  height > 0); ``strategy`` is optional (default the task's).

Bad input is answered and changes nothing: the handler only ever sees valid
requests.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from reflexd.checks import vec3
from reflexd.drivers.errors import ReflexdError

__all__ = [
    "COMMANDS",
    "ERROR_CODES",
    "PLAN_TIME_LIMIT_S",
    "STATE_COMMANDS",
    "URGENT_COMMANDS",
    "Peer",
    "MAX_ID_CHARS",
    "MAX_ID_INT",
    "MAX_PATH_BYTES",
    "MAX_STRATEGY_CHARS",
    "BadRequest",
    "CommandError",
    "CommandRefused",
    "InvalidArguments",
    "ControlSocketError",
    "SocketInUse",
    "DaemonNotRunning",
    "ControlSocketTimeout",
    "RequestFailed",
    "validate_request",
    "validate_args",
    "decode_line",
    "encode_reply",
    "error_reply",
    "truncated_repr",
]

#: The commands of the protocol.
COMMANDS = ("status", "stop", "estop", "reset", "load", "task", "obstacle")
#: The error codes a reply can carry.
ERROR_CODES = ("bad_json", "too_long", "unknown_command", "bad_args", "refused", "rate_limited",
               "internal")
#: The commands that change the daemon's state: each one is audited (who, what, the outcome).
STATE_COMMANDS = ("stop", "estop", "reset", "load", "task", "obstacle")
#: The commands that always get through: never rate limited, served on the slots kept
#: for them when the socket is full, and applied by the control loop ahead of the others.
URGENT_COMMANDS = ("stop", "estop")
#: ``load`` and ``task`` are read, checked and planned off the control loop within this
#: many seconds, or refused (the late result is discarded). The client waits a little
#: longer than this for their replies.
PLAN_TIME_LIMIT_S = 5.0

MAX_ID_CHARS = 128
MAX_ID_INT = 2**53  # what a JavaScript client can echo exactly
MAX_PATH_BYTES = 4096
MAX_STRATEGY_CHARS = 64
_CM_TO_M = 0.01

_REQUEST_KEYS = ("command", "args", "id")
_TASK_KEYS = ("start", "goal", "obstacle", "strategy", "unit", "pick_place")
_OBSTACLE_KEYS = ("obstacle", "strategy", "unit")


@dataclass(frozen=True)
class Peer:
    """Who is at the other end of a connection: the kernel's ``SO_PEERCRED`` of the
    process that connected (its pid, effective uid and gid at ``connect`` time)."""

    pid: int
    uid: int
    gid: int


# --------------------------------------------------------------------------- errors

class BadRequest(ValueError):
    """A request line that is not a valid request; becomes an error reply.

    Attributes:
        code: one of :data:`ERROR_CODES` (``bad_json``, ``unknown_command``, ``bad_args``).
        message: what is wrong, naming the field.
        request_id: the request's id to echo (None when absent or invalid).
    """

    def __init__(self, code: str, message: str, request_id: str | int | None = None) -> None:
        self.code = code
        self.message = message
        self.request_id = request_id
        super().__init__(f"{code}: {message}")


class CommandError(ReflexdError):
    """Raised by a handler to answer with an error reply of :attr:`code`."""

    code = "refused"

    def __init__(self, message: str) -> None:
        self.message = message
        super().__init__(message)


class CommandRefused(CommandError):
    """The daemon will not do this now (e.g. ``task`` while in FAULT); -> ``refused``."""

    code = "refused"


class InvalidArguments(CommandError):
    """Arguments only the daemon can judge (an unknown strategy name, an unreadable
    skill file); -> ``bad_args``. The message should name the field."""

    code = "bad_args"


class ControlSocketError(ReflexdError):
    """An error of the control socket itself (binding, connecting, a failed request)."""


class SocketInUse(ControlSocketError):
    """Another live server answers on the path; it is left alone."""


class DaemonNotRunning(ControlSocketError):
    """Nothing listens on the path (no file, or a stale one)."""


class ControlSocketTimeout(ControlSocketError, TimeoutError):
    """The daemon did not answer in time."""


class RequestFailed(ControlSocketError):
    """The daemon answered with an error reply.

    Attributes:
        code: one of :data:`ERROR_CODES`.
        message: the daemon's message.
    """

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        self.message = message
        super().__init__(f"{code}: {message}")


# ----------------------------------------------------------------------- validation

def _json_type(v: object) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, int | float):
        return "number"
    if isinstance(v, str):
        return "string"
    if isinstance(v, list):
        return "array"
    if isinstance(v, dict):
        return "object"
    return type(v).__name__


def truncated_repr(v: object, n: int = 40) -> str:
    """``repr(v)``, cut to at most ``n`` characters (the last three ``...`` when cut).

    For quoting a client's value in a message without echoing all of it.
    """
    r = repr(v)
    return r if len(r) <= n else r[: n - 3] + "..."


def _bad(message: str, request_id: str | int | None = None) -> BadRequest:
    return BadRequest("bad_args", message, request_id)


def _number(v: object, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _bad(f"{name}: expected a number, got {_json_type(v)}")
    try:
        x = float(v)
    except OverflowError:
        raise _bad(f"{name}: expected a finite number, got an integer too large") from None
    if not math.isfinite(x):
        raise _bad(f"{name}: expected a finite number, got {x!r}")
    return x


def _vec3(v: object, name: str, what: str) -> tuple[float, float, float]:
    if not isinstance(v, list):
        raise _bad(f"{name}: expected {what} (an array of 3 numbers), got {_json_type(v)}")
    if len(v) != 3:
        raise _bad(f"{name}: expected {what} (an array of 3 numbers), got {len(v)} elements")
    for i, e in enumerate(v):
        _number(e, f"{name}[{i}]")
    return vec3(v, name)


def _text(v: object, name: str) -> str:
    if not isinstance(v, str):
        raise _bad(f"{name}: expected a string, got {_json_type(v)}")
    try:
        v.encode("utf-8")
    except UnicodeEncodeError:
        raise _bad(f"{name}: not valid Unicode (a lone surrogate escape)") from None
    return v


def _check_keys(args: dict[str, Any], allowed: tuple[str, ...], command: str) -> None:
    for k in args:
        if k not in allowed:
            expected = ", ".join(allowed) if allowed else "no arguments"
            raise _bad(f"args.{truncated_repr(k)}: unknown key for {command} (expected {expected})")


def _strategy(v: object) -> float | str | None:
    if v is None:
        return None
    if isinstance(v, str):
        s = _text(v, "args.strategy").strip()
        if not s or len(s) > MAX_STRATEGY_CHARS or not s.isprintable():
            raise _bad(f"args.strategy: expected a number or a name of 1 to {MAX_STRATEGY_CHARS} "
                       f"printable characters, got {truncated_repr(v)}")
        return s
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _bad(f"args.strategy: expected a number or a name, got {_json_type(v)}")
    return _number(v, "args.strategy")


def validate_args(command: str, args: object) -> dict[str, Any]:
    """Check ``args`` of ``command`` and return them in the handler's normalised form.

    ``args`` is what JSON decoding produced (None is the same as ``{}``). Pure;
    does not block.

    Raises:
        BadRequest: ``unknown_command`` or ``bad_args``, the message naming the field.
    """
    if command not in COMMANDS:
        raise BadRequest("unknown_command",
                         f"unknown command {truncated_repr(command)} (expected one of {', '.join(COMMANDS)})")
    if args is None:
        args = {}
    if not isinstance(args, dict):
        raise _bad(f"args: expected an object, got {_json_type(args)}")
    if command in ("status", "stop", "estop", "reset"):
        _check_keys(args, (), command)
        return {}
    if command == "load":
        _check_keys(args, ("path",), command)
        if "path" not in args:
            raise _bad("args.path: missing (expected the absolute path of a skill file)")
        path = _text(args["path"], "args.path")
        if not path or "\0" in path or len(path.encode("utf-8")) > MAX_PATH_BYTES:
            raise _bad(f"args.path: expected a non-empty path of at most {MAX_PATH_BYTES} bytes "
                       "without NUL characters")
        if not os.path.isabs(path):
            raise _bad(f"args.path: expected an absolute path (the daemon's working directory "
                       f"is not yours), got {truncated_repr(path)}")
        return {"path": path}
    _check_keys(args, _OBSTACLE_KEYS if command == "obstacle" else _TASK_KEYS, command)
    unit = args.get("unit", "m")
    if not isinstance(unit, str) or unit not in ("m", "cm"):
        raise _bad(f"args.unit: expected \"m\" or \"cm\", got {truncated_repr(unit)}")
    scale = _CM_TO_M if unit == "cm" else 1.0
    if command == "obstacle":
        return _obstacle_args(args, scale)
    # task
    out: dict[str, Any] = {}
    for key, what in (("start", "[x, y, z]"), ("goal", "[x, y, z]")):
        if key not in args:
            raise _bad(f"args.{key}: missing (expected {what})")
        out[f"{key}_m"] = tuple(x * scale for x in _vec3(args[key], f"args.{key}", what))
    obstacle = args.get("obstacle")
    out["obstacle_m"] = (None if obstacle is None else
                         tuple(x * scale for x in _vec3(obstacle, "args.obstacle", "[x, y, height]")))
    out["strategy"] = _strategy(args.get("strategy"))
    if out["obstacle_m"] is not None and out["strategy"] is None:
        raise _bad("args.strategy: required when args.obstacle is given "
                   "(a number, or a name such as left-forward)")
    pick_place = args.get("pick_place", False)
    if not isinstance(pick_place, bool):
        raise _bad(f"args.pick_place: expected true or false, got {_json_type(pick_place)}")
    if pick_place:  # absent when false: the normal form of a plain task is unchanged
        out["pick_place"] = True
    return out


def _obstacle_args(args: dict[str, Any], scale: float) -> dict[str, Any]:
    """``obstacle``'s arguments (keys and unit already checked)."""
    if "obstacle" not in args:
        raise _bad("args.obstacle: missing (expected [x, y, height])")
    obstacle = tuple(x * scale for x in _vec3(args["obstacle"], "args.obstacle", "[x, y, height]"))
    if not obstacle[2] > 0.0:
        raise _bad(f"args.obstacle[2]: the height must be > 0, got {args['obstacle'][2]!r}")
    return {"obstacle_m": obstacle, "strategy": _strategy(args.get("strategy"))}


def validate_request(obj: object) -> tuple[str, dict[str, Any], str | int | None]:
    """Check one decoded request; return ``(command, normalised args, id)``.

    Pure; does not block.

    Raises:
        BadRequest: ``bad_json`` (not an object), ``bad_args`` (bad id, unknown or
            missing keys, bad arguments) or ``unknown_command``; its ``request_id``
            is the request's id when that one was valid.
    """
    if not isinstance(obj, dict):
        raise BadRequest("bad_json", f"a request is a JSON object, got {_json_type(obj)}")
    rid = obj.get("id")
    if rid is not None:
        if isinstance(rid, bool) or not isinstance(rid, str | int):
            raise _bad(f"id: expected a string, an integer or null, got {_json_type(rid)}")
        if isinstance(rid, int) and abs(rid) > MAX_ID_INT:
            raise _bad(f"id: expected an integer of magnitude at most 2**53, got {truncated_repr(rid)}")
        if isinstance(rid, str):
            _text(rid, "id")
            if len(rid) > MAX_ID_CHARS:
                raise _bad(f"id: expected at most {MAX_ID_CHARS} characters, got {len(rid)}")
    try:
        for k in obj:
            if k not in _REQUEST_KEYS:
                raise _bad(f"{truncated_repr(k)}: unknown key (expected {', '.join(_REQUEST_KEYS)})")
        if "command" not in obj:
            raise _bad(f"command: missing (expected one of {', '.join(COMMANDS)})")
        command = obj["command"]
        if not isinstance(command, str):
            raise _bad(f"command: expected a string, got {_json_type(command)}")
        return command, validate_args(command, obj.get("args")), rid
    except BadRequest as e:
        e.request_id = rid
        raise


# ------------------------------------------------------------------- lines

def _pairs_no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    d = dict(pairs)
    if len(d) != len(pairs):
        seen: set[str] = set()
        for k, _ in pairs:
            if k in seen:
                raise ValueError(f"duplicate key {truncated_repr(k)}")
            seen.add(k)
    return d


def decode_line(line: bytes) -> object:
    """Decode one request line (without its newline) to the JSON value it holds.

    Pure. The value is not yet checked: :func:`validate_request` does that.

    Raises:
        BadRequest: ``bad_json``: not UTF-8, not JSON, nested too deeply, or an
            object with a duplicate key.
    """
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as e:
        raise BadRequest("bad_json", f"not UTF-8 text (byte {e.start})") from None
    try:
        return json.loads(text, object_pairs_hook=_pairs_no_duplicates)
    except RecursionError:
        raise BadRequest("bad_json", "not valid JSON: nested too deeply") from None
    except ValueError as e:
        raise BadRequest("bad_json", f"not valid JSON: {e}") from None


def error_reply(code: str, message: str, rid: str | int | None = None) -> dict[str, Any]:
    """The error reply ``{"ok": false, "id": rid, "error": {"code", "message"}}``.

    ``code`` is one of :data:`ERROR_CODES`; ``rid`` the request's id to echo.
    """
    return {"ok": False, "id": rid, "error": {"code": code, "message": message}}


def encode_reply(reply: Mapping[str, Any]) -> bytes:
    """One reply as its line: compact JSON, ASCII, ``\\n`` terminated.

    Raises:
        ValueError: ``reply`` holds a non-finite float (not strict JSON).
        TypeError: ``reply`` holds a value JSON cannot represent.
    """
    return (json.dumps(reply, allow_nan=False, separators=(",", ":")) + "\n").encode("ascii")
