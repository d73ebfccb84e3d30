"""Broad-learning enhancement nodes (eq. 13).

Paper: eqs. (6)-(9) (broad learning system, Greville pseudo-inverse update) and
eq. (13) (enhancement nodes of the reactive skill). ``docs/method.md`` lists
where reflexd departs from them.

What is here
------------
* :class:`EnhancementGroup` -- one group of ``p`` enhancement nodes,
  ``eta(Phi) = zeta(Phi @ W + beta)`` (eq. 13), with ``W`` of shape ``(n_in, p)``
  and ``beta`` of shape ``(p,)``; built by :func:`make_group` or
  :func:`make_group_from_seed`, serialised by ``to_dict`` / ``from_dict``.
* :func:`activate` -- the strictly positive activation zeta of eq. (13).

The rest of the broad learning system lives in two sibling modules (import
its names from there):

* :mod:`reflexd.skills.ridge` -- :func:`ridge_solve` (batch solution of
  ``(A^T A + ridge I) W = A^T Y``) and :class:`IncrementalRidge` (the same
  solution, kept up to date when enhancement groups are appended), with
  :class:`NearlyDependentColumnsError` and :data:`DEFAULT_PIVOT_TOL`; its module
  docstring says why learning uses a regularised, exact incremental update
  instead of eq. (9).
* :mod:`reflexd.skills.greville` -- :func:`greville_add`, the paper's literal,
  *unregularised* update (9), for comparison only.

Decisions (and why)
-------------------
* **Positive activations only.** In the paper-normalised design
  (eq. 14) the denominator is ``sum(phi) + sum(eta)``; with the BLS default
  ``tanh`` it can cross zero. Only ``"sigmoid"`` and ``"softplus"`` are
  accepted. Both are evaluated on ``z`` clipped at ``|z| <= 36`` (sigmoid) or
  ``z >= -36`` (softplus): float64 cannot represent ``sigmoid(z)`` strictly
  inside ``(0, 1)`` beyond that (``1 - sigmoid(37)`` is below half an ulp of
  1, ``sigmoid(-746)`` underflows to 0), so without the clip a large input
  would produce an exact 0 (a vanishing normaliser) or an exact 1. The clip
  changes a value by at most ``sigmoid(-36) = 2.3e-16`` in absolute terms, and
  every value is ``>= 2.3e-16`` (a normal number, far from subnormals).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.special import expit

from reflexd.checks import FloatArray, finite_matrix, nonneg_float, positive_float, positive_int

__all__ = ["ACTIVATIONS", "EnhancementGroup", "activate", "make_group", "make_group_from_seed"]

#: Activations that keep every enhancement value strictly positive (so eq. (14)'s normaliser cannot vanish).
ACTIVATIONS: tuple[str, ...] = ("sigmoid", "softplus")

# |z| beyond which float64 sigmoid leaves the open interval (0, 1): 1/(1+e^-36)
# is still < 1, 1/(1+e^-37) rounds to 1. The same floor is used for softplus.
_Z_SAT: float = 36.0


def _check_activation(name: Any) -> str:
    if not isinstance(name, str) or name not in ACTIVATIONS:
        raise ValueError(
            f"activation must be one of {ACTIVATIONS} (a positive activation keeps the "
            f"normaliser sum(phi)+sum(eta) of eq. (14) away from zero), got {name!r}"
        )
    return name


# --------------------------------------------------------------------------
# enhancement groups, eq. (13)
# --------------------------------------------------------------------------


def activate(z: ArrayLike, activation: str = "sigmoid") -> FloatArray:
    """Positive activation zeta of eq. (13), elementwise, never overflowing.

    ``"sigmoid"``: ``1 / (1 + exp(-z))`` on ``z`` clipped to ``[-36, 36]``, values in
    ``[2.3e-16, 1 - 2.2e-16]`` (strictly inside ``(0, 1)``).
    ``"softplus"``: ``log(1 + exp(z))`` (``= logaddexp(0, z)``), with ``z`` clipped
    below at ``-36`` and ``softplus(z) = z`` above 36 (exact to rounding), values
    ``>= 2.3e-16``; no floating-point flag is raised for any finite ``z``.
    Raises ValueError for another name or a non-finite ``z``.
    """
    act = _check_activation(activation)
    zz = np.asarray(z, dtype=np.float64)
    if not np.isfinite(zz).all():
        raise ValueError("z contains NaN or inf")
    if act == "sigmoid":
        # expit is the branch-wise stable logistic; the clip only keeps the result
        # strictly inside (0, 1) (see _Z_SAT).
        return expit(np.clip(zz, -_Z_SAT, _Z_SAT))
    # log1p(exp(z)) on z clipped to [-36, 36]: no overflow, and no underflow flag
    # (np.logaddexp(0, z) raises one for z > 745 under np.errstate(under="raise")).
    # Above 36, softplus(z) = z + log1p(exp(-z)) equals z to rounding (e^-z < eps/2).
    zc = np.clip(zz, -_Z_SAT, _Z_SAT)
    return np.where(zz > _Z_SAT, zz, np.log1p(np.exp(zc)))


@dataclass(frozen=True, eq=False)
class EnhancementGroup:
    """One group of ``p`` enhancement nodes, eq. (13): ``eta = zeta(Phi W + beta)``.

    Attributes
    ----------
    W : (n_in, p) float64, read-only copy.
    beta : (p,) float64, read-only copy.
    activation : ``"sigmoid"`` (default) or ``"softplus"``; anything else raises
        ValueError (``tanh`` could zero the eq. (14) normaliser).
    seed, weight_scale, bias_scale : provenance when the group was drawn by
        :func:`make_group_from_seed` (``None`` otherwise); they let
        ``to_dict(arrays=False)`` store only the seed.

    Raises ValueError for non-finite or mis-shaped ``W``/``beta``.
    """

    W: FloatArray
    beta: FloatArray
    activation: str = "sigmoid"
    seed: int | None = None
    weight_scale: float | None = None
    bias_scale: float | None = None

    def __post_init__(self) -> None:
        W = finite_matrix(self.W, "W").copy()
        if np.iscomplexobj(self.beta):
            raise ValueError("beta must be real, got a complex array")
        try:
            beta = np.array(self.beta, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"beta must be a real numeric array: {exc}") from exc
        if beta.shape != (W.shape[1],):
            raise ValueError(
                f"beta must have shape ({W.shape[1]},) to match W {W.shape}, got {beta.shape}"
            )
        if not np.isfinite(beta).all():
            raise ValueError("beta contains NaN or inf")
        _check_activation(self.activation)
        if self.seed is not None and (
            isinstance(self.seed, (bool, np.bool_))
            or not isinstance(self.seed, (int, np.integer))
            or self.seed < 0
        ):
            raise ValueError(f"seed must be a non-negative integer or None, got {self.seed!r}")
        W.setflags(write=False)
        beta.setflags(write=False)
        object.__setattr__(self, "W", W)
        object.__setattr__(self, "beta", beta)
        if self.seed is not None:
            object.__setattr__(self, "seed", int(self.seed))

    @property
    def n_in(self) -> int:
        """Number of inputs (Gaussian kernels) the group reads."""
        return int(self.W.shape[0])

    @property
    def p(self) -> int:
        """Number of enhancement nodes in the group."""
        return int(self.W.shape[1])

    def features(self, Phi: ArrayLike) -> FloatArray:
        """Enhancement values ``zeta(Phi @ W + beta)``, eq. (13).

        ``Phi``: ``(N, n_in)`` raw Gaussian kernel values (or ``(n_in,)`` for one
        sample). Returns ``(N, p)`` (or ``(p,)``), every value strictly positive
        (and strictly below 1 for the sigmoid). Raises ValueError for a wrong
        width or non-finite input.
        """
        if np.iscomplexobj(Phi):
            raise ValueError("Phi must be real, got a complex array")
        P = np.asarray(Phi, dtype=np.float64)
        if P.ndim not in (1, 2) or P.shape[-1] != self.n_in:
            raise ValueError(
                f"Phi must have shape (N, {self.n_in}) or ({self.n_in},), got {P.shape}"
            )
        if not np.isfinite(P).all():
            raise ValueError("Phi contains NaN or inf")
        return activate(P @ self.W + self.beta, self.activation)

    def to_dict(self, arrays: bool = True) -> dict[str, Any]:
        """Plain-data form for a skill file.

        ``arrays=True`` (default) stores ``W`` and ``beta`` as nested lists of
        Python floats -- an exact round trip through :meth:`from_dict` (and
        through JSON, whose float repr is exact). ``arrays=False`` stores only
        the seed, shape and scales (requires a group from
        :func:`make_group_from_seed`); :meth:`from_dict` then redraws it, which
        is exact only as long as numpy's ``default_rng`` streams for ``normal``
        and ``uniform`` stay unchanged across versions.
        """
        d: dict[str, Any] = {
            "activation": self.activation,
            "n_in": self.n_in,
            "p": self.p,
            "seed": self.seed,
            "weight_scale": self.weight_scale,
            "bias_scale": self.bias_scale,
        }
        if arrays:
            d["W"] = self.W.tolist()
            d["beta"] = self.beta.tolist()
        elif self.seed is None or self.weight_scale is None or self.bias_scale is None:
            raise ValueError(
                "arrays=False needs a group made by make_group_from_seed (seed and scales known)"
            )
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EnhancementGroup:
        """Inverse of :meth:`to_dict`.

        Raises TypeError if ``d`` is not a dict, ValueError on missing or bad fields.
        """
        if not isinstance(d, dict):
            raise TypeError(f"d must be a dict, got {type(d).__name__}")
        activation = d.get("activation", "sigmoid")
        if "W" in d or "beta" in d:
            if "W" not in d or "beta" not in d:
                raise ValueError("d must hold both 'W' and 'beta' (or neither, with a 'seed')")
            return cls(
                W=np.asarray(d["W"], dtype=np.float64),
                beta=np.asarray(d["beta"], dtype=np.float64),
                activation=activation,
                seed=d.get("seed"),
                weight_scale=d.get("weight_scale"),
                bias_scale=d.get("bias_scale"),
            )
        for key in ("seed", "n_in", "p", "weight_scale", "bias_scale"):
            if d.get(key) is None:
                raise ValueError(f"d without 'W'/'beta' must hold {key!r}")
        return make_group_from_seed(
            d["seed"], d["n_in"], d["p"], d["weight_scale"], d["bias_scale"], activation
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, EnhancementGroup):
            return NotImplemented
        return (
            self.activation == other.activation
            and self.seed == other.seed
            and self.weight_scale == other.weight_scale
            and self.bias_scale == other.bias_scale
            and self.W.shape == other.W.shape
            and bool(np.array_equal(self.W, other.W))
            and bool(np.array_equal(self.beta, other.beta))
        )

    __hash__ = None  # type: ignore[assignment]  # holds arrays; equality is by value


def make_group(
    rng: np.random.Generator,
    n_in: int,
    p: int,
    weight_scale: float = 1.0,
    bias_scale: float = 1.0,
    activation: str = "sigmoid",
) -> EnhancementGroup:
    """Draw a random enhancement group (eq. 13).

    ``W ~ Normal(0, weight_scale^2)`` of shape ``(n_in, p)`` is drawn first,
    then ``beta ~ Uniform(-bias_scale, bias_scale)`` of shape ``(p,)`` (the order
    is part of the contract: it fixes what a seed produces). With raw Gaussian
    kernels as inputs (values in ``[0, 1]``, a few active at any phase) the
    defaults put ``Phi W + beta`` in the responsive range of the sigmoid.

    Raises TypeError if ``rng`` is not a ``numpy.random.Generator``; ValueError
    for ``n_in``/``p`` < 1, ``weight_scale`` <= 0, ``bias_scale`` < 0 or an
    unknown activation.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    n_in = positive_int(n_in, "n_in")
    p = positive_int(p, "p")
    ws = positive_float(weight_scale, "weight_scale")
    bs = nonneg_float(bias_scale, "bias_scale")
    _check_activation(activation)
    W = rng.normal(0.0, ws, size=(n_in, p))
    beta = rng.uniform(-bs, bs, size=p)
    return EnhancementGroup(W=W, beta=beta, activation=activation)


def make_group_from_seed(
    seed: int,
    n_in: int,
    p: int,
    weight_scale: float = 1.0,
    bias_scale: float = 1.0,
    activation: str = "sigmoid",
) -> EnhancementGroup:
    """:func:`make_group` with ``numpy.random.default_rng(seed)``; records the seed.

    Deterministic for a given numpy version (see :meth:`EnhancementGroup.to_dict`
    for the cross-version caveat). Raises ValueError for a seed that is not a
    non-negative integer and as :func:`make_group`.
    """
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    g = make_group(np.random.default_rng(int(seed)), n_in, p, weight_scale, bias_scale, activation)
    return EnhancementGroup(
        W=g.W,
        beta=g.beta,
        activation=g.activation,
        seed=int(seed),
        weight_scale=float(weight_scale),
        bias_scale=float(bias_scale),
    )
