"""The configuration's values: how one key's value is checked and how it is spelt.

Holds :class:`ConfigError`, the enums (:class:`Clock`, :class:`Pacing`,
:class:`Law`), the constants (``NO_EMG``, the socket's name and runtime
directory), :func:`default_socket_path`, the validators the sections of
:mod:`reflexd.daemon.config.sections` call (each names the key and what it
expected: ``_number``, ``_integer``, ``_bool``, ``_choice``, ``_enum``,
``_path``, ``_vec3``, ``_obstacle``) and the TOML spelling of a value
(``_got`` for messages, ``_toml_str`` and ``_toml_value`` for files). Every
public name is importable from :mod:`reflexd.daemon.config.root` too.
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

from reflexd.drivers.errors import ReflexdError

__all__ = [
    "Clock",
    "ConfigError",
    "Law",
    "Pacing",
    "default_socket_path",
    "NO_EMG",
    "SOCKET_NAME",
    "SYSTEM_RUNTIME_DIR",
]

#: The EMG backend name that means "no EMG": stiffness comes from the skill.
NO_EMG = "none"
#: File name of the control socket inside the runtime directory.
SOCKET_NAME = "reflexd.sock"
#: The service's runtime directory (``RuntimeDirectory=reflexd``).
SYSTEM_RUNTIME_DIR = Path("/run/reflexd")
#: The TOML spelling of "no value".
_NONE = "none"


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


class Clock(StrEnum):
    """``lockstep``: simulated time, one tick per step as fast as possible
    (deterministic); ``realtime``: the loop paces the wall clock; ``device``:
    the arm's own servo loop paces it (the Touch's 1 kHz servo callback)."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"
    DEVICE = "device"


class Pacing(StrEnum):
    """How a realtime tick waits for its deadline: ``sleep``, or ``spin``
    (sleep until shortly before the deadline, then busy-wait)."""

    SLEEP = "sleep"
    SPIN = "spin"


class Law(StrEnum):
    """K_imp switching law of :class:`~reflexd.skills.impedance.ImpedanceGains`."""

    BOUNDARY = "boundary"
    LITERAL = "literal"


# ---------------------------------------------------------------------------
# validators: each names the key and what it expected


def _set(obj: object, name: str, value: object) -> None:
    """Set a field of a frozen section dataclass from its ``__post_init__`` (the checked value)."""
    object.__setattr__(obj, name, value)


def _got(v: object) -> str:
    """``v`` as the user wrote it (TOML-like)."""
    if v is None:
        return _NONE
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, Enum):
        return _got(v.value)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, Path):
        return _toml_str(str(v))
    if isinstance(v, Mapping):
        return "a table"
    if hasattr(v, "tolist") and not isinstance(v, numbers.Number):
        return _got(v.tolist())  # numpy arrays from the CLI
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_got(x) for x in v) + "]"
    return repr(v) if isinstance(v, float) else str(v)


def _suggest(word: str, candidates: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return f'; did you mean "{close[0]}"?' if close else ""


def _or_none(what: str, optional: bool) -> str:
    return f'{what} or "none"' if optional else what


_BOUNDS = {"> 0": lambda x: x > 0, ">= 0": lambda x: x >= 0, None: lambda x: True}


def _number(key: str, v: object, bound: str | None = "> 0", *, optional: bool = False) -> float | None:
    if v is None and optional:
        return None
    what = _or_none(f"a number {bound}" if bound else "a number", optional)
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise ConfigError(key, f"expected {what}, got {_got(v)}")
    x = float(v)
    if not math.isfinite(x):
        raise ConfigError(key, f"expected a finite {what[2:]}, got {_got(v)}")
    if not _BOUNDS[bound](x):
        raise ConfigError(key, f"expected {what}, got {_got(v)}")
    return x


def _integer(key: str, v: object, low: int, high: int | None = None, *,
             optional: bool = False) -> int | None:
    if v is None and optional:
        return None
    what = f"an integer from {low} to {high}" if high is not None else f"an integer >= {low}"
    what = _or_none(what, optional)
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise ConfigError(key, f"expected {what}, got {_got(v)}")
    n = int(v)
    if n < low or (high is not None and n > high):
        raise ConfigError(key, f"expected {what}, got {_got(v)}")
    return n


def _bool(key: str, v: object) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(key, f"expected true or false, got {_got(v)}")
    return v


def _choice(key: str, v: object, valid: Iterable[str]) -> str:
    valid = list(valid)
    listed = ", ".join(_toml_str(c) for c in valid)
    if not isinstance(v, str) or v not in valid:
        hint = _suggest(v, valid) if isinstance(v, str) else ""
        raise ConfigError(key, f"expected one of {listed}, got {_got(v)}{hint}")
    return v


def _enum(key: str, v: object, enum_cls: type[StrEnum]) -> Any:
    return enum_cls(_choice(key, v, [m.value for m in enum_cls]))


def _path(key: str, v: object, *, optional: bool = False) -> Path | None:
    if v is None and optional:
        return None
    if isinstance(v, os.PathLike):
        v = os.fspath(v)
    if not isinstance(v, str) or not v.strip():
        raise ConfigError(key, f"expected {_or_none('a path (a non-empty string)', optional)}, got {_got(v)}")
    return Path(v)


def _vec3(key: str, v: object, unit: str, *, optional: bool = False,
          what: str = "[x, y, z]") -> tuple[float, float, float] | None:
    if v is None and optional:
        return None
    expected = _or_none(f"3 numbers {what} in {unit}", optional)
    if isinstance(v, (str, bytes, Mapping)) or not isinstance(v, Iterable):
        raise ConfigError(key, f"expected {expected}, got {_got(v)}")
    items = list(v)
    if len(items) != 3:
        raise ConfigError(key, f"expected {expected}, got {len(items)} values {_got(v)}")
    x, y, z = (_number(f"{key}[{i}]", c, None) for i, c in enumerate(items))
    return (x, y, z)  # type: ignore[return-value]


def _obstacle(key: str, v: object, unit: str, *, optional: bool = False) -> tuple[float, float, float] | None:
    o = _vec3(key, v, unit, optional=optional, what="[x, y, height]")
    if o is not None and o[2] <= 0:
        raise ConfigError(f"{key}[2]", f"expected an obstacle height > 0 {unit}, got {_got(o[2])}")
    return o


def default_socket_path(environ: Mapping[str, str] | None = None, *,
                        system_dir: Path = SYSTEM_RUNTIME_DIR) -> Path:
    """Where the control socket is when the config does not say.

    In order: ``$RUNTIME_DIRECTORY`` (set by systemd for ``RuntimeDirectory=``;
    its first entry), the service's ``/run/reflexd`` if that folder exists (so
    a client finds a running service), ``$XDG_RUNTIME_DIR`` (a user's own
    daemon), else ``/run/reflexd``. Reads ``environ`` (default ``os.environ``).
    """
    env = os.environ if environ is None else environ
    runtime = env.get("RUNTIME_DIRECTORY", "").split(":")[0]
    if runtime:
        return Path(runtime) / SOCKET_NAME
    if system_dir.is_dir():
        return system_dir / SOCKET_NAME
    xdg = env.get("XDG_RUNTIME_DIR", "")
    if xdg:
        return Path(xdg) / SOCKET_NAME
    return system_dir / SOCKET_NAME


# ---------------------------------------------------------------------------
# TOML spelling of values


def _toml_str(s: str) -> str:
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


def _toml_value(v: object) -> str:
    if v is None:
        return _toml_str(_NONE)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, Enum):
        return _toml_str(str(v.value))
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, Path):
        return _toml_str(str(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)  # shortest repr: parses back to the same float
    if isinstance(v, tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")
