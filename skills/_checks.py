"""Argument and plain-data validation helpers shared by the skills modules.

Private. The array and scalar checks serve :mod:`reflexd.skills.bls`,
:mod:`reflexd.skills.ridge` and :mod:`reflexd.skills.greville`; the list checks
serve :meth:`reflexd.skills.fuzzy.RuleBase.from_dict`. Every helper raises
ValueError naming the offending argument or key.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def _as_matrix(x: ArrayLike, name: str) -> FloatArray:
    """``x`` as a finite float64 2-D array with no empty axis, else ValueError."""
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


def _as_float(x: Any, name: str, *, strictly_positive: bool) -> float:
    """``x`` as a finite float, ``> 0`` or ``>= 0``; ValueError naming ``name`` otherwise."""
    what = "a positive finite number" if strictly_positive else "a finite number >= 0"
    # bool is an int subclass: True would silently become ridge = 1.0.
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


def _as_positive_float(x: Any, name: str) -> float:
    return _as_float(x, name, strictly_positive=True)


def _as_nonneg_float(x: Any, name: str) -> float:
    return _as_float(x, name, strictly_positive=False)


def _as_pos_int(x: Any, name: str) -> int:
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)) or x < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {x!r}")
    return int(x)


def _check_number_matrix(value: Any, key: str) -> list[list[float]]:
    """Validate a JSON-style list of lists of numbers (no bools, no strings)."""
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


def _check_str_list(value: Any, key: str) -> list[str]:
    if not isinstance(value, (list, tuple)) or not all(isinstance(s, str) for s in value):
        raise ValueError(f"{key!r} must be a list of strings")
    return list(value)
