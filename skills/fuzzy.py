"""Fuzzy rule base: Gaussian sets, product inference, centre-average blending.

Paper equations (10)-(11) and (29)-(35); ``docs/method.md`` lists where this
module departs from them.

One rule per demonstrated class (eq. 29)::

    R^j: IF x_1 is A_1^j and ... and x_n is A_n^j THEN theta^j

with Gaussian sets (eq. 30; note the paper's form, *not* ``2 sigma^2``)::

    mu_ij(x_i) = exp(-((x_i - c_ij) / w_ij)^2)

A set may have a different width on each side of its centre (``widths`` for
``x_i <= c_ij``, ``widths_above`` for ``x_i > c_ij``): on each side it is
eq. (30) with that side's width, and it stays continuous and smooth (C1) at
the centre. A rule base without ``widths_above`` is eq. (30) literally.

product inference and centre-average defuzzification (eq. 11)::

    y(x) = sum_j y_j prod_i mu_ij(x_i) / sum_j prod_i mu_ij(x_i).

Because every rule's consequent lives on one shared basis, the library blends
*weights* (``theta_F = sum_j w_j theta_j / sum_j w_j``, eq. 31), not
trajectories: :meth:`RuleBase.blend_weights` returns the normalised weights and
:meth:`RuleBase.blend` applies them to any per-rule array.

Far outside every set ``sum_j w_j -> 0`` and eq. (11) becomes 0/0. The normalised weights are
computed in the log domain, ``log w_j = -d_j`` with
``d_j = sum_i ((x_i - c_ij) / w_ij)^2``, and ``exp(d_min - d_j)`` is
normalised. This is algebraically identical to eq. (11), equal to rounding
wherever the raw sum is representable, and it never produces NaN or inf: as
the inputs move away from every set the weights converge continuously to the
*nearest rule* in width-normalised distance ``d_j`` (rules tied to
floating-point resolution share equally). Even when every ``d_j`` overflows
to inf (inputs like 1e300) the nearest rule is found from ``log d_j``.
Whenever the largest raw strength ``exp(-d_min)`` is below
``fallback_floor`` (default 1e-9) the result says ``fallback="nearest_rule"``:
the rule base is being extrapolated and the caller must log it (and may
choose the ordinary skill instead). The weights are *not* forced to one-hot
below the floor, so they stay continuous and keep matching eq. (11) where
that is representable.

Rescaling (eq. 34, Remark 4). Each input has a kind, stored with the rules:

* ``"path_fraction"``: a metric input measured along the task (t1, the
  distance start -> obstacle). It is stored as a *fraction of the task's path
  length*, so the same sets serve a new start/goal: feed
  ``rescale_metric(distance_m, path_length_m)``. This is eq. (34) with
  ``C_ij = L c_ij`` and ``Delta_ij = L sigma_ij`` read the other way round;
  :meth:`RuleBase.rescaled` offers the literal form (scale centres and widths).
* ``"absolute"``: a metric input that must keep its sets (t2, the obstacle
  height in m: a 4 cm obstacle needs 4 cm at any path length).
* ``"strategy"``: a dimensionless demonstrator choice (t3, the direction, with
  the paper's example centres 0, 0.8, 1). Remark 4: held as demonstrated.

Sets from demonstrated levels (:func:`level_widths`). Eq. (30) leaves
``c_ij`` and ``sigma_ij`` to human choice, and eq. (34) only rescales them.
Here the centres are the demonstrated inputs of each class, and the widths
come from the spacing of the demonstrated levels of that input: the side of
set j that faces a neighbouring level gets ``w_f * gap`` (``gap`` the
distance to that neighbour), so the two sets of a pair of adjacent levels have
equal widths where they meet. Then, for one input:

* the crossover (equal membership) of two adjacent sets is at the midpoint
  of their levels, and between them the pair's normalised weight is exactly
  the logistic ``1 / (1 + exp((1 - 2 u) / w_f^2))`` of the fraction u of the
  gap, so the blend interpolates smoothly and monotonically from one level to
  the next however unevenly the levels are spaced (the paper's directions
  0, 0.8, 1);
* at a demonstrated level each neighbouring set has membership
  ``exp(-1 / w_f^2)`` (0.7 % with the default ``w_f = 0.45``), so the
  demonstrated class dominates its own condition and eq. (31) reproduces its
  reaction (with three inputs of two or three levels the matching rule keeps
  about 98 % of the weight);
* the outward side of an outermost set gets ``w_f`` times the largest gap of
  that input, at least as wide as any other set's side facing the same way,
  so beyond the demonstrated range the nearest level has the largest
  membership: far outside, the blend goes to the nearest rule in
  width-normalised distance (see above), never to whichever set is widest.

A single demonstrated level does not discriminate: its sets get width 1 on
both sides (in the input's unit).

Rules, sets and input kinds are data (:meth:`RuleBase.to_dict`,
:meth:`RuleBase.from_dict`), not code.

Hot path. :meth:`RuleBase.blend_into` is meant for the 1 kHz control tick;
the pure-Python kernel it runs for small bases, and why, are in
:mod:`reflexd.skills._fuzzy_kernels`. The internal buffers make a
``RuleBase`` unsafe to share between threads.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from reflexd.checks import number_matrix, str_list
from reflexd.skills._fuzzy_kernels import PY_KERNEL_MAX_CELLS, make_py_kernel

__all__ = [
    "INPUT_KINDS",
    "BlendInfo",
    "RuleBase",
    "level_widths",
    "rescale_metric",
]

#: Kinds of rule-base inputs (see the module docstring, Remark 4).
INPUT_KINDS: tuple[str, ...] = ("path_fraction", "absolute", "strategy")

_LOG2 = math.log(2.0)
_F64 = np.dtype(np.float64)
# Smallest width accepted: 1/width must stay finite (the kernels multiply by it).
_MIN_WIDTH = float(np.finfo(np.float64).tiny)


def _strings(value: Sequence[str], name: str, n: int) -> list[str]:
    """``value`` (a sequence, not a string) as ``n`` strings; ValueError naming ``name`` otherwise."""
    if isinstance(value, str):
        raise ValueError(f"{name} must be a sequence of strings")
    out = [str(s) for s in value]
    if len(out) != n:
        raise ValueError(f"{name} must have {n} entries, got {len(out)}")
    return out


@dataclass(frozen=True, slots=True, eq=False)
class BlendInfo:
    """Result of :meth:`RuleBase.blend_weights`.

    Attributes:
        weights: (R,) normalised rule weights, nonnegative, summing to 1.
        max_strength: the largest raw firing strength ``prod_i mu_ij(x_i)``
            (eq. 11 numerator factor), in [0, 1]; may be 0.0 far away.
        fallback: ``None`` inside the rule base, ``"nearest_rule"`` when
            ``max_strength < fallback_floor`` (far outside every set): the weights are then
            dominated by the nearest rule and the caller must say so.
        nearest: index of the largest weight (the nearest rule in
            width-normalised distance; the lowest index among exact ties).
    """

    weights: np.ndarray
    max_strength: float
    fallback: str | None
    nearest: int


def rescale_metric(distance_m: float, path_length_m: float) -> float:
    """Re-express a metric task input as a fraction of path length (eq. 34).

    Inputs of kind ``"path_fraction"`` (the distance start -> obstacle, t1) are
    stored as fractions of the demonstration's path length; for a new task
    the same fraction is obtained by dividing the new distance by the new
    path length. Absolute inputs (height) and strategy inputs (direction) are
    not rescaled (Remark 4).

    Args:
        distance_m: distance along the task, m.
        path_length_m: length of the task's path start -> goal, m (> 0).

    Returns:
        The dimensionless fraction ``distance_m / path_length_m``.

    Raises:
        ValueError: non-finite arguments or a non-positive path length.
    """
    d = float(distance_m)
    length = float(path_length_m)
    if not math.isfinite(d):
        raise ValueError(f"distance_m must be finite, got {distance_m!r}")
    if not (math.isfinite(length) and length > 0.0):
        raise ValueError(f"path_length_m must be finite and > 0, got {path_length_m!r}")
    return d / length


def level_widths(values: np.ndarray | Sequence[float], width_factor: float = 0.45,
                 same_level_frac: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Two-sided set widths of one input from the demonstrated levels (module docstring).

    Args:
        values: (R,) the input's value of each rule (its set centre).
        width_factor: ``w_f`` in (0, 1]: each side's width as a fraction of
            the gap to the neighbouring level on that side. It sets how much a
            neighbouring set keeps at a demonstrated level, ``exp(-1/w_f^2)``,
            and how steep the logistic crossover between two levels is.
        same_level_frac: values closer than this fraction of the input's range
            are one level (the trial-to-trial scatter of one demonstrated
            condition); a level is the mean of its values.

    Returns:
        ``(below, above)``: (R,) widths for ``x <= c`` and for ``x > c``, in the
        input's unit. A side facing a neighbouring level gets ``w_f`` times the
        gap to it; an outward side of an outermost level gets ``w_f`` times the
        largest gap; a single level gets 1.0 on both sides.

    Raises:
        ValueError: values not a non-empty finite 1-D array, or a factor out of range.
    """
    v = np.asarray(values, dtype=float)
    if v.ndim != 1 or v.size == 0 or not np.all(np.isfinite(v)):
        raise ValueError(f"values must be a non-empty finite 1-D array, got shape {v.shape}")
    wf = float(width_factor)
    if not (0.0 < wf <= 1.0):
        raise ValueError(f"width_factor must be in (0, 1], got {width_factor!r}")
    if not (0.0 <= float(same_level_frac) < 1.0):
        raise ValueError(f"same_level_frac must be in [0, 1), got {same_level_frac!r}")
    order = np.sort(v)
    rng = order[-1] - order[0]
    if rng <= 0:
        return np.ones_like(v), np.ones_like(v)
    splits = np.nonzero(np.diff(order) > same_level_frac * rng)[0]
    levels = np.array([g.mean() for g in np.split(order, splits + 1)])
    if levels.size == 1:
        return np.ones_like(v), np.ones_like(v)
    gaps = np.diff(levels)
    below_l = wf * np.r_[gaps.max(), gaps]
    above_l = wf * np.r_[gaps, gaps.max()]
    li = np.argmin(np.abs(v[:, None] - levels[None, :]), axis=1)
    return below_l[li], above_l[li]


class RuleBase:
    """Gaussian fuzzy rule base with product inference (eqs. 10, 11, 29, 30).

    Args:
        input_names: (n,) unique input names, e.g. ``("distance", "height",
            "direction")``.
        centres: (R, n) set centres ``c_ij``, in each input's unit (path
            fraction, m, or dimensionless; see ``input_kinds``).
        widths: (R, n) set widths ``w_ij`` of eq. (30), same units, finite and
            >= the smallest normal float (so that ``1/w`` is finite); with
            ``widths_above`` these are the widths for ``x_i <= c_ij``.
        rule_names: optional (R,) unique rule names (default ``"rule0"``...).
        input_kinds: optional (n,) kinds from :data:`INPUT_KINDS` (default
            ``"absolute"`` for every input).
        fallback_floor: max raw strength below which a blend reports
            ``fallback="nearest_rule"`` (the inputs are far outside every set), in (0, 1).
        widths_above: optional (R, n) widths for ``x_i > c_ij`` (same checks as
            ``widths``); None means symmetric sets (eq. 30 literally).

    Raises:
        ValueError: wrong shapes, duplicate names, unknown kinds, non-finite
            centres, or non-positive / non-finite widths (naming the rule
            index and input name).
    """

    def __init__(
        self,
        input_names: Sequence[str],
        centres: np.ndarray | Sequence[Sequence[float]],
        widths: np.ndarray | Sequence[Sequence[float]],
        rule_names: Sequence[str] | None = None,
        input_kinds: Sequence[str] | None = None,
        fallback_floor: float = 1e-9,
        *,
        widths_above: np.ndarray | Sequence[Sequence[float]] | None = None,
    ) -> None:
        names = [str(s) for s in input_names] if not isinstance(input_names, str) else None
        if not names:
            raise ValueError("input_names must be a non-empty sequence of strings")
        if len(set(names)) != len(names):
            raise ValueError(f"input_names must be unique, got {names}")
        n_in = len(names)
        c = np.array(centres, dtype=np.float64)
        w = np.array(widths, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != n_in or c.shape[0] < 1:
            raise ValueError(f"centres must have shape (R>=1, {n_in}), got {c.shape}")
        if w.shape != c.shape:
            raise ValueError(f"widths must have the shape of centres {c.shape}, got {w.shape}")
        wa = None if widths_above is None else np.array(widths_above, dtype=np.float64)
        if wa is not None and wa.shape != c.shape:
            raise ValueError(f"widths_above must have the shape of centres {c.shape}, got {wa.shape}")
        n_rules = c.shape[0]
        for j in range(n_rules):
            for i in range(n_in):
                if not math.isfinite(c[j, i]):
                    raise ValueError(
                        f"centre of rule {j}, input {names[i]!r} must be finite, got {c[j, i]!r}"
                    )
                for label, mat in (("width", w), ("width above the centre", wa)):
                    if mat is None:
                        continue
                    wij = mat[j, i]
                    if not (math.isfinite(wij) and wij >= _MIN_WIDTH):
                        raise ValueError(
                            f"{label} of rule {j}, input {names[i]!r} must be finite and > 0 "
                            f"(>= {_MIN_WIDTH:.3g}), got {wij!r}"
                        )
        if rule_names is None:
            rnames = [f"rule{j}" for j in range(n_rules)]
        else:
            rnames = _strings(rule_names, "rule_names", n_rules)
            if len(set(rnames)) != n_rules:
                raise ValueError(f"rule_names must be unique, got {rnames}")
        if input_kinds is None:
            kinds = ["absolute"] * n_in
        else:
            kinds = _strings(input_kinds, "input_kinds", n_in)
            for name, kind in zip(names, kinds, strict=True):
                if kind not in INPUT_KINDS:
                    raise ValueError(
                        f"input_kinds for input {name!r} must be one of {INPUT_KINDS}, got {kind!r}"
                    )
        floor = float(fallback_floor)
        if not (0.0 < floor < 1.0):
            raise ValueError(f"fallback_floor must be in (0, 1), got {fallback_floor!r}")

        c.setflags(write=False)
        w.setflags(write=False)
        if wa is not None:
            wa.setflags(write=False)
        self._input_names: tuple[str, ...] = tuple(names)
        self._rule_names: tuple[str, ...] = tuple(rnames)
        self._input_kinds: tuple[str, ...] = tuple(kinds)
        self._centres = c
        self._widths = w
        self._fallback_floor = floor
        self._widths_above = wa
        self._inv_widths = 1.0 / w
        self._log_widths = np.log(w)
        # Two-sided sets: inverse and log widths above the centre (the same
        # arrays as below it for symmetric sets).
        self._inv_widths_above = self._inv_widths if wa is None else 1.0 / wa
        self._log_widths_above = self._log_widths if wa is None else np.log(wa)

        self._x_shape = (n_in,)
        self._w_shape = (n_rules,)
        # Preallocated scratch (the hot path allocates no numpy arrays).
        self._z = np.empty((n_rules, n_in))
        self._iw = np.empty((n_rules, n_in))
        self._above = np.empty((n_rules, n_in), dtype=bool)
        self._d = np.empty(n_rules)
        self._use_py = n_rules * n_in <= PY_KERNEL_MAX_CELLS
        if self._use_py:
            # One flat tuple per rule: (c_0, 1/w_0, c_1, 1/w_1, ...) for
            # symmetric sets, (c_0, 1/w_0, 1/wa_0, ...) for two-sided ones.
            cols = [c, self._inv_widths] + ([] if wa is None else [self._inv_widths_above])
            self._py_rules = tuple(
                tuple(float(m[j, i]) for i in range(n_in) for m in cols)
                for j in range(n_rules)
            )
            self._py_d = [0.0] * n_rules
            self._py_kernel = make_py_kernel(n_in, two_sided=wa is not None)

    # ------------------------------------------------------------------ data
    @property
    def input_names(self) -> tuple[str, ...]:
        """(n,) input names."""
        return self._input_names

    @property
    def rule_names(self) -> tuple[str, ...]:
        """(R,) rule names."""
        return self._rule_names

    @property
    def input_kinds(self) -> tuple[str, ...]:
        """(n,) input kinds (see :data:`INPUT_KINDS`)."""
        return self._input_kinds

    @property
    def centres(self) -> np.ndarray:
        """(R, n) set centres, read-only."""
        return self._centres

    @property
    def widths(self) -> np.ndarray:
        """(R, n) set widths of eq. (30) (below the centre for two-sided sets), read-only."""
        return self._widths

    @property
    def widths_above(self) -> np.ndarray:
        """(R, n) set widths above the centre, read-only (:attr:`widths` for symmetric sets)."""
        return self._widths if self._widths_above is None else self._widths_above

    @property
    def two_sided(self) -> bool:
        """Whether the sets have their own widths above the centre (``widths_above``)."""
        return self._widths_above is not None

    @property
    def fallback_floor(self) -> float:
        """Max raw strength below which blends report a fallback to the nearest rule."""
        return self._fallback_floor

    @property
    def n_rules(self) -> int:
        return self._centres.shape[0]

    @property
    def n_inputs(self) -> int:
        return self._centres.shape[1]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able representation (floats round-trip exactly); the key
        ``widths_above`` is present only for two-sided sets."""
        out = {
            "input_names": list(self._input_names),
            "input_kinds": list(self._input_kinds),
            "rule_names": list(self._rule_names),
            "centres": self._centres.tolist(),
            "widths": self._widths.tolist(),
            "fallback_floor": self._fallback_floor,
        }
        if self._widths_above is not None:
            out["widths_above"] = self._widths_above.tolist()
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RuleBase:
        """Inverse of :meth:`to_dict`.

        Required keys: ``input_names``, ``centres``, ``widths``; optional:
        ``rule_names``, ``input_kinds``, ``fallback_floor``, ``widths_above``.

        Raises:
            ValueError: naming the missing, unknown or malformed key.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"rule base must be a mapping, got {type(d).__name__}")
        allowed = {"input_names", "input_kinds", "rule_names", "centres", "widths",
                   "fallback_floor", "widths_above"}
        for key in d:
            if key not in allowed:
                raise ValueError(f"unknown key {key!r} in rule base (allowed: {sorted(allowed)})")
        for key in ("input_names", "centres", "widths"):
            if key not in d:
                raise ValueError(f"missing key {key!r} in rule base")
        input_names = str_list(d["input_names"], "input_names")
        centres = number_matrix(d["centres"], "centres")
        widths = number_matrix(d["widths"], "widths")
        above = number_matrix(d["widths_above"], "widths_above") if "widths_above" in d else None
        n_in = len(input_names)
        mats = [("centres", centres), ("widths", widths)]
        mats += [] if above is None else [("widths_above", above)]
        for key, mat in mats:
            if len(mat) == 0 or any(len(row) != n_in for row in mat):
                raise ValueError(f"{key!r} must be a non-empty (R, {n_in}) list of lists")
        for key, mat in mats[1:]:
            if len(mat) != len(centres):
                raise ValueError(f"{key!r} must have {len(centres)} rows like 'centres'")
        rule_names = str_list(d["rule_names"], "rule_names") if "rule_names" in d else None
        input_kinds = (str_list(d["input_kinds"], "input_kinds")
                       if "input_kinds" in d else None)
        floor = d.get("fallback_floor", 1e-9)
        if isinstance(floor, bool) or not isinstance(floor, (int, float)):
            raise ValueError(f"'fallback_floor' must be a number, got {type(floor).__name__}")
        try:
            return cls(input_names, centres, widths, rule_names=rule_names,
                       input_kinds=input_kinds, fallback_floor=floor, widths_above=above)
        except ValueError as exc:
            raise ValueError(f"invalid rule base: {exc}") from exc

    def rescaled(self, factors: Mapping[str, float]) -> RuleBase:
        """Literal eq. (34): new sets ``C_ij = k_i c_ij``, ``Delta_ij = k_i w_ij``.

        Args:
            factors: input name -> positive finite scale factor ``k_i``
                (inputs not named keep their sets).

        Returns:
            A new rule base; evaluating it at ``k_i x_i`` equals evaluating
            this one at ``x_i``.
        """
        k = np.ones(self.n_inputs)
        for name, f in factors.items():
            if name not in self._input_names:
                raise ValueError(f"unknown input {name!r}; inputs are {self._input_names}")
            fv = float(f)
            if not (math.isfinite(fv) and fv > 0.0):
                raise ValueError(
                    f"scale factor for input {name!r} must be finite and > 0, got {f!r}")
            k[self._input_names.index(name)] = fv
        return RuleBase(self._input_names, self._centres * k, self._widths * k,
                        rule_names=self._rule_names, input_kinds=self._input_kinds,
                        fallback_floor=self._fallback_floor,
                        widths_above=None if self._widths_above is None else self._widths_above * k)

    def task_inputs(self, values: Mapping[str, float], path_length_m: float) -> np.ndarray:
        """Assemble the input vector for a task (eq. 34 / Remark 4).

        Args:
            values: input name -> raw value in SI (``path_fraction`` inputs as
                a distance in m, ``absolute`` inputs in their unit,
                ``strategy`` inputs dimensionless).
            path_length_m: the task's path length start -> goal, m.

        Returns:
            (n,) inputs: ``path_fraction`` values divided by the path length
            (:func:`rescale_metric`), the others unchanged.
        """
        missing = [n for n in self._input_names if n not in values]
        if missing:
            raise ValueError(f"missing task inputs {missing}")
        out = np.empty(self.n_inputs)
        for i, (name, kind) in enumerate(zip(self._input_names, self._input_kinds, strict=True)):
            v = float(values[name])
            if kind == "path_fraction":
                out[i] = rescale_metric(v, path_length_m)
            else:
                if not math.isfinite(v):
                    raise ValueError(f"task input {name!r} must be finite, got {values[name]!r}")
                out[i] = v
        return out

    # ------------------------------------------------------------- inference
    def _check_x(self, x: Any) -> np.ndarray:
        xa = np.asarray(x, dtype=np.float64)
        if xa.shape != (self.n_inputs,):
            raise ValueError(f"x must have shape ({self.n_inputs},), got {xa.shape}")
        for i in range(self.n_inputs):
            if not math.isfinite(xa[i]):
                raise ValueError(f"input {self._input_names[i]!r} must be finite, got {xa[i]!r}")
        return xa

    def firing(self, x: np.ndarray | Sequence[float]) -> np.ndarray:
        """Raw firing strengths ``prod_i mu_ij(x_i)`` (eqs. 11, 30).

        Args:
            x: (n,) inputs.

        Returns:
            (R,) strengths in [0, 1]; they underflow to 0 far from every set
            (use :meth:`blend_weights` to normalise).
        """
        xa = self._check_x(x)
        with np.errstate(over="ignore"):
            z = xa - self._centres
            z *= np.where(z > 0.0, self._inv_widths_above, self._inv_widths)
            return np.exp(-np.einsum("ji,ji->j", z, z))

    def _kernel(self, xa: np.ndarray, xs: list[float], out: np.ndarray) -> float:
        """Normalised weights into ``out`` (R,); returns ``d_min`` (may be inf).

        ``xa`` and ``xs`` are the same finite inputs as an array and a list.
        """
        if self._use_py:
            m = self._py_kernel(xs, self._py_rules, self._py_d, out, math.exp, math.inf)
        else:
            z = self._z
            d = self._d
            with np.errstate(over="ignore", invalid="ignore"):
                np.subtract(xa, self._centres, out=z)
                if self._widths_above is None:
                    np.multiply(z, self._inv_widths, out=z)
                else:
                    np.greater(z, 0.0, out=self._above)
                    np.copyto(self._iw, self._inv_widths)
                    np.copyto(self._iw, self._inv_widths_above, where=self._above)
                    np.multiply(z, self._iw, out=z)
                np.multiply(z, z, out=z)
                np.add.reduce(z, axis=1, out=d)
                m = float(d.min())
                if m != math.inf:
                    np.subtract(m, d, out=d)
                    np.exp(d, out=d)
                    np.divide(d, d.sum(), out=out)
        if m == math.inf:
            self._nearest_log_domain(xa, out)
        return m

    def _nearest_log_domain(self, xa: np.ndarray, out: np.ndarray) -> None:
        """Weights when every ``d_j`` overflows: one-hot on the nearest rule.

        ``log d_j`` is computed without overflow from
        ``log|z_ij| = log|x_i/2 - c_ij/2| + log 2 - log w_ij`` and a
        log-sum-exp over inputs. Any representable difference of ``log d_j``
        means a difference of ``d_j`` above 1e290, so ``exp(d_min - d_j)`` is 0
        for every rule but the exact ties, which share equally.
        """
        log_w = np.where(xa > self._centres, self._log_widths_above, self._log_widths)
        with np.errstate(divide="ignore"):
            la = 2.0 * (np.log(np.abs(0.5 * xa - 0.5 * self._centres)) + _LOG2 - log_w)
        lmax = la.max(axis=1)
        log_d = lmax + np.log(np.exp(la - lmax[:, None]).sum(axis=1))
        ties = log_d == log_d.min()
        out[:] = 0.0
        out[ties] = 1.0 / float(np.count_nonzero(ties))

    def blend_into(self, x: np.ndarray | Sequence[float], out_weights: np.ndarray) -> float:
        """Hot-path blend: normalised weights into ``out_weights``; no array allocation.

        Same numbers as :meth:`blend_weights` (same kernel). Measured 4.3 us
        per call for 12 rules x 3 inputs (development machine, 2 cores,
        ``OPENBLAS_NUM_THREADS=1``, ``timeit`` best of 7 x 20000; simpful 2.12
        takes about 500 us for the same inference).

        Args:
            x: (n,) float64 inputs (a contiguous numpy array is fastest).
            out_weights: (R,) float64 array receiving weights summing to 1.

        Returns:
            The largest raw strength ``max_j prod_i mu_ij(x_i)`` (possibly 0.0).
            Compare it with :attr:`fallback_floor` to detect inputs far outside every set.

        Raises:
            ValueError: wrong shape or a non-finite input (named).
        """
        xa = x if type(x) is np.ndarray and x.dtype == _F64 else np.asarray(x, np.float64)
        if xa.shape != self._x_shape:
            raise ValueError(f"x must have shape ({self.n_inputs},), got {xa.shape}")
        if (type(out_weights) is not np.ndarray or out_weights.dtype != _F64
                or out_weights.shape != self._w_shape):
            raise ValueError(f"out_weights must be a float64 array of shape ({self.n_rules},)")
        xs = xa.tolist()
        if not all(map(math.isfinite, xs)):
            self._check_x(xa)
        return math.exp(-self._kernel(xa, xs, out_weights))

    def blend_weights(self, x: np.ndarray | Sequence[float],
                      out: np.ndarray | None = None) -> BlendInfo:
        """Normalised rule weights ``w_j / sum_k w_k`` (eq. 11), NaN-free far outside every set.

        Args:
            x: (n,) inputs in the rule base's units.
            out: optional (R,) float64 array to receive the weights (it is
                then the ``weights`` of the result).

        Returns:
            :class:`BlendInfo` with the (R,) weights, the largest raw strength,
            the fallback flag and the index of the dominant rule.

        Raises:
            ValueError: wrong shape or a non-finite input (named).
        """
        xa = self._check_x(x)
        if out is None:
            out = np.empty(self.n_rules)
        elif out.shape != (self.n_rules,) or out.dtype != np.float64:
            raise ValueError(f"out must be a float64 array of shape ({self.n_rules},)")
        d_min = self._kernel(xa, xa.tolist(), out)
        strength = math.exp(-d_min)
        fallback = "nearest_rule" if strength < self._fallback_floor else None
        return BlendInfo(weights=out, max_strength=strength, fallback=fallback,
                         nearest=int(np.argmax(out)))

    def blend(self, x: np.ndarray | Sequence[float], values: np.ndarray) -> np.ndarray:
        """Blend per-rule values: ``sum_j w_j values[j] / sum_j w_j`` (eqs. 11, 31).

        This is the weight blend ``theta_F = sum_j w_j theta_j / sum_j w_j``
        (fold the style coefficients ``lambda_j`` into ``values`` first). Use
        :meth:`blend_weights` when the fallback flag must be logged.

        Args:
            x: (n,) inputs.
            values: (R, ...) per-rule consequents (crisp outputs, weight
                vectors, stiffness parameters...).

        Returns:
            Array of shape ``values.shape[1:]``.
        """
        v = np.asarray(values, dtype=np.float64)
        if v.ndim < 1 or v.shape[0] != self.n_rules:
            raise ValueError(f"values must have shape ({self.n_rules}, ...), got {v.shape}")
        w = self.blend_weights(x).weights
        return np.tensordot(w, v, axes=(0, 0))

    def __repr__(self) -> str:
        return (f"RuleBase(inputs={self._input_names}, kinds={self._input_kinds}, "
                f"rules={self.n_rules})")
