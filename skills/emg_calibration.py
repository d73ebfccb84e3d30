"""EMG calibration and stiffness map: the data the EMG pipeline is configured with.

The filters that use them and :func:`~reflexd.skills.emg.estimate_calibration`,
which estimates a calibration from recordings, are in :mod:`reflexd.skills.emg`.
Both classes are plain data, stored in a skill file via ``to_dict`` /
``from_dict``:

* :class:`EmgCalibration` -- per-channel rest and MVC envelope levels and the
  channel weights of pipeline step 4, ``sum_c w_c (env_c - rest_c) / (mvc_c - rest_c)``.
* :class:`StiffnessMap` -- step 5, the monotone saturating map from activation
  ``a`` to the stiffness factor ``X^sf`` of eq. (37), and ``safe_x``, the factor
  to command when EMG is stale (see "Staleness" in :mod:`reflexd.skills.emg`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from reflexd.checks import float_array

__all__ = [
    "N_CHANNELS",
    "EmgCalibration",
    "StiffnessMap",
]

#: MYO armband channel count.
N_CHANNELS = 8


# ---------------------------------------------------------------- helpers
def _channel_vector(value: Any, name: str) -> np.ndarray:
    """(8,) finite float64 read-only copy, or ValueError naming the field/channel."""
    arr = float_array(value, name, f"{N_CHANNELS} numbers")
    if arr.shape != (N_CHANNELS,):
        raise ValueError(f"{name} must have shape ({N_CHANNELS},), got {arr.shape}")
    for c in range(N_CHANNELS):
        if not math.isfinite(arr[c]):
            raise ValueError(f"{name}[channel {c}] must be finite, got {arr[c]!r}")
    arr.setflags(write=False)
    return arr


def _number_list(value: Any, key: str) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) != N_CHANNELS:
        raise ValueError(f"{key!r} must be a list of {N_CHANNELS} numbers")
    for c, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{key!r}[{c}] must be a number, got {type(v).__name__}")
    return [float(v) for v in value]


def _check_keys(d: Any, what: str, required: Sequence[str], optional: Sequence[str]) -> None:
    if not isinstance(d, Mapping):
        raise ValueError(f"{what} must be a mapping, got {type(d).__name__}")
    allowed = set(required) | set(optional)
    for key in d:
        if key not in allowed:
            raise ValueError(f"unknown key {key!r} in {what} (allowed: {sorted(allowed)})")
    for key in required:
        if key not in d:
            raise ValueError(f"missing key {key!r} in {what}")


# ------------------------------------------------------------- calibration
@dataclass(frozen=True, eq=False)
class EmgCalibration:
    """Per-channel envelope levels used to normalise the EMG (pipeline step 4 of :mod:`reflexd.skills.emg`).

    Attributes:
        rest: (8,) envelope level at rest, raw EMG units (int8 counts).
        mvc: (8,) envelope level at maximum voluntary contraction, same units,
            ``mvc > rest`` per channel.
        channel_weights: (8,) nonnegative weights summing to 1 (tolerance
            1e-9) used to combine channels; default uniform.

    Raises:
        ValueError: naming the field and channel on bad data.
    """

    rest: np.ndarray
    mvc: np.ndarray
    channel_weights: np.ndarray = field(
        default_factory=lambda: np.full(N_CHANNELS, 1.0 / N_CHANNELS))

    def __post_init__(self) -> None:
        rest = _channel_vector(self.rest, "rest")
        mvc = _channel_vector(self.mvc, "mvc")
        w = _channel_vector(self.channel_weights, "channel_weights")
        for c in range(N_CHANNELS):
            if not mvc[c] > rest[c]:
                raise ValueError(
                    f"mvc[channel {c}] = {mvc[c]!r} must exceed rest[channel {c}] = {rest[c]!r}")
            if w[c] < 0.0:
                raise ValueError(f"channel_weights[channel {c}] must be >= 0, got {w[c]!r}")
        total = float(w.sum())
        if abs(total - 1.0) > 1e-9:
            raise ValueError(f"channel_weights must sum to 1, got {total!r}")
        object.__setattr__(self, "rest", rest)
        object.__setattr__(self, "mvc", mvc)
        object.__setattr__(self, "channel_weights", w)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, EmgCalibration):
            return NotImplemented
        return (np.array_equal(self.rest, other.rest) and np.array_equal(self.mvc, other.mvc)
                and np.array_equal(self.channel_weights, other.channel_weights))

    __hash__ = None  # type: ignore[assignment]  # arrays: equal but unhashable

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able representation (floats round-trip exactly)."""
        return {"rest": self.rest.tolist(), "mvc": self.mvc.tolist(),
                "channel_weights": self.channel_weights.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EmgCalibration:
        """Inverse of :meth:`to_dict`; ``channel_weights`` optional (uniform).

        Raises:
            ValueError: naming the missing, unknown or malformed key.
        """
        _check_keys(d, "EMG calibration", ("rest", "mvc"), ("channel_weights",))
        kwargs: dict[str, Any] = {"rest": _number_list(d["rest"], "rest"),
                                  "mvc": _number_list(d["mvc"], "mvc")}
        if "channel_weights" in d:
            kwargs["channel_weights"] = _number_list(d["channel_weights"], "channel_weights")
        return cls(**kwargs)


# ----------------------------------------------------------- stiffness map
@dataclass(frozen=True)
class StiffnessMap:
    """Monotone saturating map from activation to stiffness factor (eq. 37).

    ``X(a) = x_min + (x_max - x_min) (1 - exp(-a/a_sat)) / (1 - exp(-1/a_sat))``
    for ``a`` clipped to [0, 1]; ``X(0) = x_min`` and ``X(1) = x_max`` exactly.
    Smaller ``a_sat`` saturates earlier.

    Attributes:
        x_min: stiffness factor at rest (dimensionless, > 0).
        x_max: stiffness factor at MVC (> x_min).
        a_sat: saturation activation (> 0).
        safe_x: factor to use when EMG is stale or missing, in
            [x_min, x_max]; default 1.0 = the nominal rest stiffness (see the
            :mod:`reflexd.skills.emg` docstring for why low is safe).
    """

    x_min: float = 1.0
    x_max: float = 3.0
    a_sat: float = 0.4
    safe_x: float = 1.0

    def __post_init__(self) -> None:
        vals = {}
        for name in ("x_min", "x_max", "a_sat", "safe_x"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ValueError(f"{name} must be a number, got {type(v).__name__}")
            v = float(v)
            if not math.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v!r}")
            object.__setattr__(self, name, v)
            vals[name] = v
        if not vals["x_min"] > 0.0:
            raise ValueError(f"x_min must be > 0, got {vals['x_min']!r}")
        if not vals["x_max"] > vals["x_min"]:
            raise ValueError(f"x_max must exceed x_min, got {vals['x_max']!r}")
        if not vals["a_sat"] > 0.0:
            raise ValueError(f"a_sat must be > 0, got {vals['a_sat']!r}")
        if not vals["x_min"] <= vals["safe_x"] <= vals["x_max"]:
            raise ValueError(f"safe_x must be in [x_min, x_max], got {vals['safe_x']!r}")

    def __call__(self, a: np.ndarray | float) -> np.ndarray:
        """Stiffness factor for activations ``a`` (any shape; clipped to [0, 1]).

        Raises:
            ValueError: non-finite activation.
        """
        aa = np.asarray(a, dtype=np.float64)
        if not np.all(np.isfinite(aa)):
            raise ValueError("activation must be finite")
        aa = np.clip(aa, 0.0, 1.0)
        # expm1 keeps precision for small a; dividing the same expression at
        # a = 1 gives exactly 1, the clamp and the a >= 1 branch make the
        # endpoint exact after the lerp's rounding.
        g = np.expm1(-aa / self.a_sat) / math.expm1(-1.0 / self.a_sat)
        x = np.minimum(self.x_min + (self.x_max - self.x_min) * g, self.x_max)
        return np.where(aa >= 1.0, self.x_max, x)

    def scalar(self, a: float) -> float:
        """Scalar :meth:`__call__` for the hot path (same formula, math module).

        ``a`` must be finite (not checked here; the filter guarantees it).
        """
        if a <= 0.0:
            a = 0.0
        elif a >= 1.0:
            return self.x_max
        g = math.expm1(-a / self.a_sat) / math.expm1(-1.0 / self.a_sat)
        x = self.x_min + (self.x_max - self.x_min) * g
        return x if x < self.x_max else self.x_max

    def to_dict(self) -> dict[str, Any]:
        return {"x_min": self.x_min, "x_max": self.x_max, "a_sat": self.a_sat,
                "safe_x": self.safe_x}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StiffnessMap:
        """Inverse of :meth:`to_dict`; every key optional (defaults).

        Raises:
            ValueError: naming the unknown or malformed key.
        """
        keys = ("x_min", "x_max", "a_sat", "safe_x")
        _check_keys(d, "stiffness map", (), keys)
        for key in d:
            v = d[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{key!r} must be a number, got {type(v).__name__}")
        return cls(**{k: float(v) for k, v in d.items()})
