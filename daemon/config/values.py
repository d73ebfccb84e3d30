"""The configuration's values: how one key's value is checked and how it is spelt.

Holds :class:`ConfigError`, the enums (:class:`ClockKind`, :class:`LawKind`;
the realtime clock's pacing is :class:`reflexd.daemon.loop.clock.Pacing`), the
constants (``NO_EMG``, ``NONE``, the socket's name and runtime directories),
where the control socket is when not told (:func:`default_socket_path`,
:func:`user_runtime_dir`, :func:`client_socket_path`), the checks of one
key's value (each raises a :class:`ConfigError` naming the dotted key and
what it expected: :func:`check_number`, :func:`check_integer`, :func:`check_bool`,
:func:`check_text`, :func:`check_choice`, :func:`check_enum`,
:func:`check_path`, :func:`check_vec3`, :func:`check_obstacle`; ranges are
:class:`reflexd.checks.Bounds`) and the TOML spelling of a value
(:func:`spell` for messages, :func:`toml_str` and :func:`toml_value` for files).
"""

from __future__ import annotations

import difflib
import math
import numbers
import os
from collections.abc import Iterable, Mapping
from enum import Enum, StrEnum
from pathlib import Path
from typing import Any

from reflexd.checks import Bounds, vec3
from reflexd.drivers.errors import ReflexdError

__all__ = [
    "ClockKind",
    "ConfigError",
    "LawKind",
    "client_socket_path",
    "default_socket_path",
    "default_state_dir",
    "STATE_DIR_PREFIX",
    "expand_state_dir",
    "user_runtime_dir",
    "NO_EMG",
    "NONE",
    "NONNEGATIVE",
    "POSITIVE",
    "FALLBACK_RUNTIME_BASE",
    "RUNTIME_DIR_NAME",
    "SOCKET_NAME",
    "SYSTEM_RUNTIME_DIR",
    "check_bool",
    "check_choice",
    "check_enum",
    "check_integer",
    "check_number",
    "check_obstacle",
    "check_path",
    "check_text",
    "check_vec3",
    "set_field",
    "spell",
    "suggestion",
    "toml_str",
    "toml_value",
]

#: The EMG backend name that means "no EMG": stiffness comes from the skill.
NO_EMG = "none"
#: ``run.realtime_cpu``'s default: the loop pinned to the highest-numbered CPU the
#: daemon may use (:func:`~reflexd.daemon.loop.setup.loop_cpu`)
AUTO_CPU = "auto"
#: File name of the control socket inside the runtime directory.
SOCKET_NAME = "reflexd.sock"
#: The service's runtime directory (``RuntimeDirectory=reflexd``).
SYSTEM_RUNTIME_DIR = Path("/run/reflexd")
#: Name of the per-user runtime folder (``$XDG_RUNTIME_DIR/reflexd``, ``/tmp/reflexd-<uid>``).
RUNTIME_DIR_NAME = "reflexd"
#: Where the per-user runtime folder goes when ``$XDG_RUNTIME_DIR`` is unset or unusable.
FALLBACK_RUNTIME_BASE = Path("/tmp")
#: The TOML spelling of "no value".
NONE = "none"
#: The range of a number > 0 (the default of :func:`check_number`).
POSITIVE = Bounds(gt=0)
#: The range of a number >= 0.
NONNEGATIVE = Bounds(ge=0)


class ConfigError(ReflexdError, ValueError):
    """A configuration error.

    Attributes:
        key: the dotted key at fault (``"run.rate_hz"``), or None for a syntax error.
        message: what was expected and what was found.
        source: the file (or ``"<string>"``) it came from, or None for overrides.
        line, column: 1-based position of a TOML syntax error, else None.
    """

    def __init__(self, key: str | None, message: str, *, source: str | None = None,
                 line: int | None = None, column: int | None = None) -> None:
        super().__init__(key, message)
        self.key = key
        self.message = message
        self.source = source
        self.line = line
        self.column = column

    def __str__(self) -> str:
        where = self.source or ""
        if self.line is not None:
            where = f"{where}:{self.line}:{self.column}"
        parts = [p for p in (where, self.key, self.message) if p]
        return ": ".join(parts)


class ClockKind(StrEnum):
    """``lockstep``: simulated time, one tick per step as fast as possible
    (deterministic); ``realtime``: the loop paces the wall clock; ``device``:
    the arm's own servo loop paces it (the Touch's 1 kHz servo callback)."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"
    DEVICE = "device"


class LawKind(StrEnum):
    """K_imp switching law of :class:`~reflexd.skills.impedance.ImpedanceGains`."""

    BOUNDARY = "boundary"
    LITERAL = "literal"


# ---------------------------------------------------------------------------
# validators: each names the key and what it expected


def set_field(obj: object, name: str, value: object) -> None:
    """Set a field of a frozen section dataclass from its ``__post_init__`` (the checked value)."""
    object.__setattr__(obj, name, value)


def spell(v: object) -> str:
    """``v`` as the user wrote it (TOML-like), for messages."""
    if v is None:
        return NONE
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, Enum):
        return spell(v.value)
    if isinstance(v, str):
        return toml_str(v)
    if isinstance(v, Path):
        return toml_str(str(v))
    if isinstance(v, Mapping):
        return "a table"
    if hasattr(v, "tolist") and not isinstance(v, numbers.Number):
        return spell(v.tolist())  # numpy arrays from the CLI
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(spell(x) for x in v) + "]"
    return repr(v) if isinstance(v, float) else str(v)


def suggestion(word: str, candidates: Iterable[str]) -> str:
    """``'; did you mean "<closest>"?'`` for the candidate closest to ``word``, or ``""``."""
    close = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return f'; did you mean "{close[0]}"?' if close else ""


def _or_none(what: str, optional: bool) -> str:
    return f'{what} or "none"' if optional else what


def check_number(key: str, v: object, bounds: Bounds = POSITIVE, *, optional: bool = False) -> float | None:
    """``v`` as a finite float within ``bounds`` (None passes when ``optional``).

    Raises:
        ConfigError: ``key: expected a number > 0, got "fast"``.
    """
    if v is None and optional:
        return None
    what = _or_none(bounds.describe(), optional)
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise ConfigError(key, f"expected {what}, got {spell(v)}")
    x = float(v)
    if not math.isfinite(x):
        raise ConfigError(key, f"expected a finite {what[2:]}, got {spell(v)}")
    if not bounds.holds(x):
        raise ConfigError(key, f"expected {what}, got {spell(v)}")
    return x


def check_integer(key: str, v: object, bounds: Bounds, *, optional: bool = False) -> int | None:
    """``v`` as an int within ``bounds`` (None passes when ``optional``).

    Raises:
        ConfigError: ``key: expected an integer from 1 to 99, got 100``.
    """
    if v is None and optional:
        return None
    what = _or_none(bounds.describe(integral=True), optional)
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not bounds.holds(int(v)):
        raise ConfigError(key, f"expected {what}, got {spell(v)}")
    return int(v)


def check_bool(key: str, v: object) -> bool:
    """``v``, a bool. Raises ConfigError ``key: expected true or false, got 1``."""
    if not isinstance(v, bool):
        raise ConfigError(key, f"expected true or false, got {spell(v)}")
    return v


def check_text(key: str, v: object, *, optional: bool = False) -> str | None:
    """``v``, a non-empty string (None passes when ``optional``). Raises ConfigError."""
    if v is None and optional:
        return None
    if not isinstance(v, str) or not v.strip():
        raise ConfigError(key, "expected a non-empty string" + (' or "none"' if optional else "")
                          + f", got {spell(v)}")
    return v


def check_choice(key: str, v: object, valid: Iterable[str]) -> str:
    """``v``, one of ``valid``. Raises ConfigError listing them, with the closest one."""
    valid = list(valid)
    listed = ", ".join(toml_str(c) for c in valid)
    if not isinstance(v, str) or v not in valid:
        hint = suggestion(v, valid) if isinstance(v, str) else ""
        raise ConfigError(key, f"expected one of {listed}, got {spell(v)}{hint}")
    return v


def check_enum(key: str, v: object, enum_cls: type[StrEnum]) -> Any:
    """``v`` (a member or its value) as a member of ``enum_cls``. Raises ConfigError."""
    return enum_cls(check_choice(key, v, [m.value for m in enum_cls]))


def check_path(key: str, v: object, *, optional: bool = False) -> Path | None:
    """``v`` (a non-empty string or path-like) as a Path (None passes when
    ``optional``). Raises ConfigError."""
    if v is None and optional:
        return None
    if isinstance(v, os.PathLike):
        v = os.fspath(v)
    if not isinstance(v, str) or not v.strip():
        what = _or_none("a path (a non-empty string)", optional)
        raise ConfigError(key, f"expected {what}, got {spell(v)}")
    return Path(v)


def check_vec3(key: str, v: object, unit: str, *, optional: bool = False,
               what: str = "[x, y, z]") -> tuple[float, float, float] | None:
    """``v`` (3 numbers, a list or an array) as a tuple of 3 floats (None passes when ``optional``).

    Raises:
        ConfigError: naming ``key`` for a wrong length, ``key[i]`` for an entry that is no finite number.
    """
    if v is None and optional:
        return None
    expected = _or_none(f"3 numbers {what} in {unit}", optional)
    if isinstance(v, (str, bytes, Mapping)) or not isinstance(v, Iterable):
        raise ConfigError(key, f"expected {expected}, got {spell(v)}")
    items = list(v)
    if len(items) != 3:
        raise ConfigError(key, f"expected {expected}, got {len(items)} values {spell(v)}")
    for i, c in enumerate(items):
        check_number(f"{key}[{i}]", c, Bounds())
    return vec3(items, key)


def check_obstacle(key: str, v: object, unit: str, *, optional: bool = False
                   ) -> tuple[float, float, float] | None:
    """``v`` as an obstacle ``(x, y, height)``, height > 0, in ``unit``. Raises ConfigError."""
    o = check_vec3(key, v, unit, optional=optional, what="[x, y, height]")
    if o is not None and o[2] <= 0:
        raise ConfigError(f"{key}[2]", f"expected an obstacle height > 0 {unit}, got {spell(o[2])}")
    return o


def default_state_dir(environ: Mapping[str, str] | None = None) -> Path:
    """The state directory when ``run.state_dir`` does not name one: ``$STATE_DIRECTORY``
    (its first entry: the service's ``StateDirectory=``), else ``$XDG_STATE_HOME/reflexd``,
    else ``~/.local/state/reflexd``. Reads ``environ`` (default ``os.environ``)."""
    env = os.environ if environ is None else environ
    if env.get("STATE_DIRECTORY"):
        return Path(env["STATE_DIRECTORY"].split(":")[0])
    if env.get("XDG_STATE_HOME"):
        return Path(env["XDG_STATE_HOME"]) / "reflexd"
    return Path(env.get("HOME") or Path.home()) / ".local" / "state" / "reflexd"


#: A path value that starts with this names a place in the state directory
#: (``run.state_dir``, else :func:`default_state_dir`): ``"{state_dir}/logs/run.mcap"``.
STATE_DIR_PREFIX = "{state_dir}"


def expand_state_dir(key: str, value: str, state_dir: Path | None) -> str:
    """``value`` with a leading :data:`STATE_DIR_PREFIX` replaced by ``state_dir``
    (None: :func:`default_state_dir`), so one configuration writes under
    ``/var/lib/reflexd`` as the service and under the user's own state directory at
    a desk; any other value unchanged.

    Raises:
        ConfigError: the prefix stands elsewhere than at the start, or is not followed
            by ``/`` or the end (naming ``key``).
    """
    if STATE_DIR_PREFIX not in value:
        return value
    rest = value[len(STATE_DIR_PREFIX):] if value.startswith(STATE_DIR_PREFIX) else None
    if rest is None or (rest and not rest.startswith("/")) or STATE_DIR_PREFIX in rest:
        raise ConfigError(key, f"{STATE_DIR_PREFIX} may only begin a path, as in "
                               f"\"{STATE_DIR_PREFIX}/logs/run.mcap\"; got {value!r}")
    base = default_state_dir() if state_dir is None else state_dir
    return str(base) + rest


def user_runtime_dir(environ: Mapping[str, str] | None = None, *,
                     fallback_base: Path | None = None) -> Path:
    """The runtime folder of a daemon run by hand (no service manager).

    ``$XDG_RUNTIME_DIR/reflexd`` when ``$XDG_RUNTIME_DIR`` is an absolute path
    to a directory this user may write, else ``<fallback_base>/reflexd-<uid>``
    (``fallback_base`` defaults to :data:`FALLBACK_RUNTIME_BASE`, read at call
    time). Only computes the path: the control socket's server creates the
    folder and checks it. Reads ``environ`` (default ``os.environ``).
    """
    env = os.environ if environ is None else environ
    xdg = env.get("XDG_RUNTIME_DIR", "")
    if xdg and os.path.isabs(xdg) and os.path.isdir(xdg) and os.access(xdg, os.W_OK | os.X_OK):
        return Path(xdg) / RUNTIME_DIR_NAME
    base = FALLBACK_RUNTIME_BASE if fallback_base is None else fallback_base
    return base / f"{RUNTIME_DIR_NAME}-{os.geteuid()}"


def default_socket_path(environ: Mapping[str, str] | None = None, *,
                        fallback_base: Path | None = None) -> Path:
    """Where the control socket is when the config does not say.

    Under the service manager (``$RUNTIME_DIRECTORY`` set by systemd for
    ``RuntimeDirectory=``) its first entry; else :func:`user_runtime_dir`
    (``$XDG_RUNTIME_DIR/reflexd`` or ``/tmp/reflexd-<uid>``). The daemon and
    every client compute it by this one rule. Reads ``environ`` (default
    ``os.environ``); creates nothing.
    """
    env = os.environ if environ is None else environ
    runtime = env.get("RUNTIME_DIRECTORY", "").split(":")[0]
    if runtime:
        return Path(runtime) / SOCKET_NAME
    return user_runtime_dir(env, fallback_base=fallback_base) / SOCKET_NAME


def client_socket_path(environ: Mapping[str, str] | None = None, *,
                       fallback_base: Path | None = None,
                       system_dir: Path | None = None) -> Path:
    """The socket a client talks to when not told: :func:`default_socket_path`,
    unless ``$RUNTIME_DIRECTORY`` is unset, nothing is at that path and the
    service's socket (``system_dir/reflexd.sock``, by default in
    :data:`SYSTEM_RUNTIME_DIR`, read at call time) exists, so that a user's
    ``reflexd status`` reaches the system service too. Creates nothing."""
    env = os.environ if environ is None else environ
    own = default_socket_path(env, fallback_base=fallback_base)
    service = (SYSTEM_RUNTIME_DIR if system_dir is None else system_dir) / SOCKET_NAME
    if (not env.get("RUNTIME_DIRECTORY") and not os.path.lexists(own)
            and os.path.lexists(service)):
        return service
    return own


# ---------------------------------------------------------------------------
# TOML spelling of values


def toml_str(s: str) -> str:
    """``s`` as a TOML basic string, quoted and escaped."""
    out = ['"']
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def toml_value(v: object) -> str:
    """A configuration value as TOML (None as ``"none"``, enums and paths as strings,
    tuples as arrays). Raises TypeError for anything else."""
    if v is None:
        return toml_str(NONE)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, Enum):
        return toml_str(str(v.value))
    if isinstance(v, str):
        return toml_str(v)
    if isinstance(v, Path):
        return toml_str(str(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)  # shortest repr: parses back to the same float
    if isinstance(v, tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")
