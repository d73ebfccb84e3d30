"""Checks of plain values shared by every layer: finite numbers, ranges, 3-vectors, matrices, lists.

Each check returns the value in its normal form (a float, an int, a tuple of
floats, a float64 array) or raises ``ValueError`` whose message starts with
the value's name as the caller gave it (``"SupervisorConfig.stop_ramp_s must
be a finite number >= 0, got -1"``), so a caller passes the name a user knows.
Imports numpy only.

:class:`Bounds` describes an allowed range once; :func:`bounded` attaches one
to a dataclass field (``field.metadata[BOUNDS]``) and :func:`check_fields`
checks every such field of a dataclass instance, so a component's ranges are
written next to its fields and any reader of the dataclass (a configuration
loader) can check a value against the same range.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "BOUNDS",
    "Bounds",
    "FloatArray",
    "bounded",
    "bounds_of",
    "check_fields",
    "config_or_default",
    "finite_matrix",
    "finite_number",
    "flag",
    "float_array",
    "integer",
    "nonneg_float",
    "number_matrix",
    "positive_float",
    "positive_int",
    "str_list",
    "text",
    "vec3",
]

FloatArray = NDArray[np.float64]
_Config = TypeVar("_Config")

#: The ``dataclasses.field`` metadata key that holds a field's :class:`Bounds`.
BOUNDS = "reflexd.bounds"


@dataclass(frozen=True)
class Bounds:
    """An allowed range of a number: each of ``gt`` (>), ``ge`` (>=), ``lt`` (<), ``le`` (<=) or None.

    ``str(bounds)`` is how a message says it: ``"> 0"``, ``">= 0"``,
    ``"in [0, 1]"``, ``"> 0 and <= 10"``; :meth:`describe` names the kind of
    number too (``"a number > 0"``, ``"an integer from 1 to 99"``).
    """

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None

    def holds(self, x: float) -> bool:
        """Whether ``x`` lies within the range."""
        return ((self.gt is None or x > self.gt) and (self.ge is None or x >= self.ge)
                and (self.lt is None or x < self.lt) and (self.le is None or x <= self.le))

    def __str__(self) -> str:
        if self.ge is not None and self.le is not None and self.gt is None and self.lt is None:
            return f"in [{self.ge:g}, {self.le:g}]"
        parts = [f"{op} {v:g}" for op, v in ((">", self.gt), (">=", self.ge), ("<", self.lt), ("<=", self.le))
                 if v is not None]
        return " and ".join(parts)

    def describe(self, *, integral: bool = False) -> str:
        """How a message names the range with its kind of number: ``"a number > 0"``,
        ``"a number"`` (no bound), ``"an integer >= 1"``, ``"an integer from 1 to 99"``."""
        if integral:
            if self.ge is not None and self.le is not None and self.gt is None and self.lt is None:
                return f"an integer from {self.ge:g} to {self.le:g}"
            return f"an integer {self}".rstrip()
        return f"a number {self}".rstrip()


def bounded(default: Any, **bounds: float) -> Any:
    """A dataclass field with ``default`` and the :class:`Bounds` ``bounds`` (``gt=0``, ``ge=1, le=99``)."""
    return dataclasses.field(default=default, metadata={BOUNDS: Bounds(**bounds)})


def bounds_of(f: dataclasses.Field[Any]) -> Bounds | None:
    """The :class:`Bounds` a dataclass field was declared with (:func:`bounded`), or None."""
    return f.metadata.get(BOUNDS)


def _is_real(x: object) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, (bool, np.bool_))


def finite_number(x: object, name: str, bounds: Bounds | None = None) -> float:
    """``x`` as a finite float within ``bounds``; ValueError
    ``"<name> must be a finite number <bounds>, got <x>"`` otherwise (bools are not numbers)."""
    if not _is_real(x) or not math.isfinite(float(x)) or (bounds is not None and not bounds.holds(float(x))):
        raise ValueError(f"{name} must be a finite {(bounds or Bounds()).describe()[2:]}, got {x!r}")
    return float(x)


def integer(x: object, name: str, bounds: Bounds | None = None) -> int:
    """``x`` as an int within ``bounds``; ValueError ``"<name> must be an integer <bounds>, got <x>"``."""
    if (isinstance(x, (bool, np.bool_)) or not isinstance(x, numbers.Integral)
            or (bounds is not None and not bounds.holds(int(x)))):
        raise ValueError(f"{name} must be {(bounds or Bounds()).describe(integral=True)}, got {x!r}")
    return int(x)


def flag(x: object, name: str) -> bool:
    """``x`` as a bool (a numpy bool too); ValueError ``"<name> must be true or false, got <x>"``."""
    if not isinstance(x, (bool, np.bool_)):
        raise ValueError(f"{name} must be true or false, got {x!r}")
    return bool(x)


def text(x: object, name: str) -> str:
    """``x``, a non-empty string; ValueError ``"<name> must be a non-empty string, got <x>"``."""
    if not isinstance(x, str) or not x.strip():
        raise ValueError(f"{name} must be a non-empty string, got {x!r}")
    return x


def vec3(x: object, name: str, *, what: str = "", nonneg: bool = False) -> tuple[float, float, float]:
    """``x`` (any sequence or array of 3 finite numbers) as a tuple of 3 floats.

    Raises ValueError ``"<name> must be 3 finite numbers <what>, got <x>"``;
    with ``nonneg``, also ``"<name> must be >= 0, got <x>"`` for a negative entry.
    """
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        a = np.empty(0)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or isinstance(x, (str, bytes)):
        raise ValueError(f"{name} must be 3 finite numbers{' ' + what if what else ''}, got {x!r}")
    if nonneg and np.any(a < 0):
        raise ValueError(f"{name} must be >= 0, got {x!r}")
    return (float(a[0]), float(a[1]), float(a[2]))


def check_fields(obj: Any) -> None:
    """Check every field of the (frozen) dataclass instance ``obj`` declared with
    :func:`bounded`, replacing its value by the checked float (or int, when the
    default is an int); None passes where the default is None.

    Raises:
        ValueError: ``"<Class>.<field> must be ..."``.
    """
    cls = type(obj).__name__
    for f in dataclasses.fields(obj):
        b = bounds_of(f)
        if b is None:
            continue
        v = getattr(obj, f.name)
        if v is None and f.default is None:
            continue
        name = f"{cls}.{f.name}"
        checked = integer(v, name, b) if isinstance(f.default, int) else finite_number(v, name, b)
        object.__setattr__(obj, f.name, checked)


def config_or_default(config: _Config | None, cls: type[_Config], owner: str) -> _Config:
    """``config``, or ``cls()`` when it is None: how a device takes its optional configuration.

    Raises:
        ValueError: ``"<owner> config must be a <cls>, got <type>"`` for anything
            but None or a ``cls`` instance.
    """
    cfg = cls() if config is None else config
    if not isinstance(cfg, cls):
        raise ValueError(f"{owner} config must be a {cls.__name__}, got {type(cfg).__name__}")
    return cfg


# ---------------------------------------------------------------------------
# arrays and plain data


def float_array(x: object, name: str, what: str) -> FloatArray:
    """``x`` as a new float64 array of any shape (no check of its values).

    Raises:
        ValueError: ``"<name> must be <what>, got <x>"`` for a string or bytes
            (numpy would read their digits) or anything numpy cannot turn into floats.
    """
    if isinstance(x, (str, bytes)):
        raise ValueError(f"{name} must be {what}, got {x!r}")
    try:
        return np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be {what}, got {x!r}") from exc


def finite_matrix(x: ArrayLike, name: str) -> FloatArray:
    """``x`` as a finite float64 2-D array with no empty axis, else ValueError naming ``name``."""
    if np.iscomplexobj(x):
        raise ValueError(f"{name} must be real, got a complex array")
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real numeric array: {exc}") from exc
    if arr.ndim != 2:
        raise ValueError(f"{name} must be 2-D, got shape {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{name} must have at least one row and one column, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _float(x: Any, name: str, *, strictly_positive: bool) -> float:
    what = "a positive finite number" if strictly_positive else "a finite number >= 0"
    # bool is an int subclass: True would silently become 1.0.
    val = float("nan")
    if not isinstance(x, (bool, np.bool_)):
        try:
            val = float(x)
        except (TypeError, ValueError):
            pass
    ok = np.isfinite(val) and (val > 0.0 if strictly_positive else val >= 0.0)
    if not ok:
        raise ValueError(f"{name} must be {what}, got {x!r}")
    return val


def positive_float(x: Any, name: str) -> float:
    """``x`` as a finite float > 0 (anything ``float()`` takes but a bool); ValueError
    ``"<name> must be a positive finite number, got <x>"``."""
    return _float(x, name, strictly_positive=True)


def nonneg_float(x: Any, name: str) -> float:
    """``x`` as a finite float >= 0 (anything ``float()`` takes but a bool); ValueError
    ``"<name> must be a finite number >= 0, got <x>"``."""
    return _float(x, name, strictly_positive=False)


def positive_int(x: Any, name: str) -> int:
    """``x`` (an int or numpy integer, not a bool) as an int >= 1; ValueError
    ``"<name> must be an integer >= 1, got <x>"``."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)) or x < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {x!r}")
    return int(x)


def number_matrix(value: Any, key: str) -> list[list[float]]:
    """A JSON-style list of lists of numbers (no bools, no strings) as floats; ValueError naming ``key``."""
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{key!r} must be a list of lists of numbers, got {type(value).__name__}")
    rows: list[list[float]] = []
    for j, row in enumerate(value):
        if not isinstance(row, (list, tuple)):
            raise ValueError(f"{key!r}[{j}] must be a list of numbers, got {type(row).__name__}")
        out_row = []
        for i, v in enumerate(row):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{key!r}[{j}][{i}] must be a number, got {type(v).__name__}")
            out_row.append(float(v))
        rows.append(out_row)
    return rows


def str_list(value: Any, key: str) -> list[str]:
    """A list (or tuple) of strings as a list; ValueError ``"'<key>' must be a list of strings"``."""
    if not isinstance(value, (list, tuple)) or not all(isinstance(s, str) for s in value):
        raise ValueError(f"{key!r} must be a list of strings")
    return list(value)
