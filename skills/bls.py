"""Broad-learning enhancement nodes and an exact incremental ridge solver.

Paper: eqs. (6)-(9) (broad learning system, Greville pseudo-inverse update) and
eq. (13) (enhancement nodes of the reactive skill). Spec: ``skills.md`` §2,
Holes 3 and 4.

What is here
------------
* :class:`EnhancementGroup` -- one group of ``p`` enhancement nodes,
  ``eta(Phi) = zeta(Phi @ W + beta)`` (eq. 13), with ``W`` of shape ``(n_in, p)``
  and ``beta`` of shape ``(p,)``; built by :func:`make_group` or
  :func:`make_group_from_seed`, serialised by ``to_dict`` / ``from_dict``.
* :func:`ridge_solve` -- batch solution of ``(A^T A + ridge I) W = A^T Y``.
* :class:`IncrementalRidge` -- the same solution, kept up to date when column
  blocks (enhancement groups) are appended, by extending a Cholesky factor
  (block Cholesky / Schur complement) instead of refactorising.
* :func:`greville_add` -- the paper's literal, *unregularised* update (9), for
  comparison only.

Decisions (and why)
-------------------
* **Hole 3 -- positive activations only.** In the paper-normalised design
  (eq. 14) the denominator is ``sum(phi) + sum(eta)``; with the BLS default
  ``tanh`` it can cross zero. Only ``"sigmoid"`` and ``"softplus"`` are
  accepted. Both are evaluated on ``z`` clipped at ``|z| <= 36`` (sigmoid) or
  ``z >= -36`` (softplus): float64 cannot represent ``sigmoid(z)`` strictly
  inside ``(0, 1)`` beyond that (``1 - sigmoid(37)`` is below half an ulp of
  1, ``sigmoid(-746)`` underflows to 0), so without the clip a large input
  would produce an exact 0 (a vanishing normaliser) or an exact 1. The clip
  changes a value by at most ``sigmoid(-36) = 2.3e-16`` in absolute terms, and
  every value is ``>= 2.3e-16`` (a normal number, far from subnormals).
* **Hole 4 -- regularised, exact, incremental.** For ``normalise="rbf"`` adding
  a group only appends columns, so the incremental solver must equal a batch
  fit on the same columns. Normalised-RBF design matrices are ill-conditioned
  (condition numbers 1e7-1e8 measured on a 50-kernel DMP basis; 2.9e8 for the
  test basis here), so the unregularised pseudo-inverse and its Greville update
  are not usable: both solvers here require ``ridge > 0`` and are exact for the
  *regularised* normal equations. ``ridge`` is absolute (added to the diagonal
  of ``A^T A``), not scaled by ``N``; the caller chooses it relative to its
  column norms.
* **Numerical dependence is an error, not garbage.** Every Cholesky pivot of
  ``G = A^T A + ridge I`` satisfies ``L_ii^2 >= ridge`` in exact arithmetic;
  the ratio ``L_ii^2 / G_ii`` is the fraction of column ``i``'s regularised
  squared norm not explained by the columns before it (the "tolerance" of
  stepwise regression). The pivot is computed by a subtraction whose rounding
  error is a few ``eps * G_ii``, so when that ratio falls below ``pivot_tol``
  (default ``1e-10``: at least ~5 significant digits left in the pivot) the
  new columns are numerically dependent on the old ones at this ridge and the
  weights would be dominated by rounding. :class:`NearlyDependentColumnsError`
  (a ``numpy.linalg.LinAlgError``, hence a ``ValueError``) is raised, the
  solver state is left unchanged, and the message says what to do (larger
  ridge, or drop the group). Mathematically the ratio is at least
  ``ridge / G_ii``, so a ridge above ``pivot_tol * max column norm^2`` can
  never trigger it.
* **Greville, paper-literal.** The ``c = 0`` branch of (9) is chosen by the
  relative threshold ``||c||_F <= tol * ||a||_F``, never by exact equality
  (public BLS ports test ``c == 0`` exactly). For a block ``a`` whose
  ``c = a - A d`` is nonzero but column-rank-deficient neither branch of (9)
  is the exact pseudo-inverse (that needs Cline's general formula); this is
  the paper's formula's limitation and is left as is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import lapack
from scipy.special import expit

__all__ = [
    "ACTIVATIONS",
    "DEFAULT_PIVOT_TOL",
    "EnhancementGroup",
    "IncrementalRidge",
    "NearlyDependentColumnsError",
    "activate",
    "greville_add",
    "make_group",
    "make_group_from_seed",
    "ridge_solve",
]

FloatArray = NDArray[np.float64]

#: Activations that keep every enhancement value strictly positive (Hole 3).
ACTIVATIONS: tuple[str, ...] = ("sigmoid", "softplus")

#: Smallest accepted Cholesky pivot ratio ``L_ii^2 / G_ii`` (see module docstring).
DEFAULT_PIVOT_TOL: float = 1e-10

# |z| beyond which float64 sigmoid leaves the open interval (0, 1): 1/(1+e^-36)
# is still < 1, 1/(1+e^-37) rounds to 1. The same floor is used for softplus.
_Z_SAT: float = 36.0


class NearlyDependentColumnsError(np.linalg.LinAlgError):
    """The regularised normal matrix is not numerically positive definite.

    Raised by :func:`ridge_solve` and :class:`IncrementalRidge` when a Cholesky
    factorisation fails or a pivot ratio ``L_ii^2 / G_ii`` falls below
    ``pivot_tol``. Subclass of ``numpy.linalg.LinAlgError`` and therefore of
    ``ValueError``.
    """


# --------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------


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
        ValueError (Hole 3: ``tanh`` could zero the eq. (14) normaliser).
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
        W = _as_matrix(self.W, "W").copy()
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
    n_in = _as_pos_int(n_in, "n_in")
    p = _as_pos_int(p, "p")
    ws = _as_positive_float(weight_scale, "weight_scale")
    bs = _as_nonneg_float(bias_scale, "bias_scale")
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


# --------------------------------------------------------------------------
# regularised least squares
# --------------------------------------------------------------------------


def _cholesky_checked(
    G: FloatArray, diag_ref: FloatArray, pivot_tol: float, where: str
) -> FloatArray:
    """Lower Cholesky factor of the SPD matrix ``G``; NearlyDependentColumnsError if unsafe.

    ``diag_ref`` is the diagonal of the (regularised) Gram block the pivots came
    from; the pivot ratios ``L_ii^2 / diag_ref_i`` must all be ``>= pivot_tol``.
    """
    # LAPACK dpotrf directly: scipy.linalg.cholesky's checks cost more than the
    # factorisation of a 10 x 10 Schur complement.
    L, info = lapack.dpotrf(G, lower=1, clean=1)
    if info > 0:
        raise NearlyDependentColumnsError(
            f"{where}: the regularised normal matrix is not numerically positive definite "
            f"(leading minor {info} is not positive); the columns are numerically dependent "
            f"at this ridge -- increase ridge or drop the offending columns"
        )
    if info < 0:  # an argument LAPACK rejected: a bug here, not a property of the data
        raise RuntimeError(f"dpotrf rejected argument {-info}")
    ratio = np.diag(L) ** 2 / diag_ref
    worst = int(np.argmin(ratio))
    if not np.isfinite(ratio).all() or ratio[worst] < pivot_tol:
        raise NearlyDependentColumnsError(
            f"{where}: column {worst} of the block is numerically dependent on the columns "
            f"before it (pivot ratio L_ii^2/G_ii = {ratio[worst]:.3g} < pivot_tol = "
            f"{pivot_tol:.3g}); its weight would be dominated by rounding -- increase "
            f"ridge or drop the offending columns"
        )
    return L


def _tri_solve(L: FloatArray, b: FloatArray, trans: int) -> FloatArray:
    """``L^{-1} b`` (trans=0) or ``L^{-T} b`` (trans=1) for lower-triangular ``L``."""
    x, info = lapack.dtrtrs(L, b, lower=1, trans=trans)
    if info != 0:  # info > 0: exact zero on the diagonal, excluded by _cholesky_checked
        raise RuntimeError(f"dtrtrs failed with info={info}")
    return x


def ridge_solve(
    A: ArrayLike, Y: ArrayLike, ridge: float, *, pivot_tol: float = DEFAULT_PIVOT_TOL
) -> FloatArray:
    """Batch ridge solution ``W = (A^T A + ridge I)^{-1} A^T Y`` by Cholesky.

    Shapes: ``A`` (N, c), ``Y`` (N, k) -> ``W`` (c, k). ``ridge`` must be > 0:
    normalised-RBF design matrices have condition numbers of 1e7-1e8, so
    ``A^T A`` (condition squared, ~1e16) is singular to working precision and
    the unregularised normal equations have no reliable solution.

    Raises ValueError for non-finite or mis-shaped inputs, ``ridge <= 0`` or a
    bad ``pivot_tol``; :class:`NearlyDependentColumnsError` (a ValueError) when
    the regularised system is numerically singular (see module docstring).
    """
    A_ = _as_matrix(A, "A")
    Y_ = _as_matrix(Y, "Y")
    if Y_.shape[0] != A_.shape[0]:
        raise ValueError(f"Y must have as many rows as A ({A_.shape[0]}), got {Y_.shape[0]}")
    lam = _as_positive_float(ridge, "ridge")
    tol = _as_nonneg_float(pivot_tol, "pivot_tol")
    G = A_.T @ A_
    G[np.diag_indices_from(G)] += lam
    L = _cholesky_checked(G, np.diag(G).copy(), tol, "ridge_solve")
    return sla.cho_solve((L, True), A_.T @ Y_, check_finite=False)


class IncrementalRidge:
    """Exact ridge solution kept up to date while column blocks are appended (Hole 4).

    Solves ``(A^T A + ridge I) W = A^T Y`` for ``A = [A0 | B1 | B2 | ...]``.
    Adding a block ``B`` (N, p) extends the lower Cholesky factor ``L`` of
    ``G = A^T A + ridge I`` without refactorising (block Cholesky / Schur
    complement)::

        L21 = (L^{-1} A^T B)^T                          (p, c)
        L22 = chol(B^T B + ridge I - L21 L21^T)         (p, p)
        L'  = [[L, 0], [L21, L22]]

    and the weights are recomputed from ``A'^T Y`` by two triangular solves on
    ``L'``. The result equals :func:`ridge_solve` on the concatenated matrix
    up to rounding (this is the ``normalise="rbf"`` case of the spec, where a
    group only appends columns; the paper normalisation changes old columns and
    needs a refit).

    Cost of ``add_columns``: ``O(N c p)`` for ``A^T B`` (the dominant term when
    ``N >> c``), ``O(c^2 p)`` for the triangular solve, ``O(c^2 k)`` for the
    weights and ``O(c^2)`` to copy the factor; a batch solve costs
    ``O(N c^2 + c^3)``.

    Memory: the columns of ``A`` are kept (``A^T B`` needs them; ``N x capacity``
    float64 in one Fortran-ordered buffer, so appending writes only the new
    columns; ``capacity`` starts at ``c0 + reserve_columns`` and grows by 1.5x,
    amortised), plus ``Y`` (N, k), ``L`` (c, c), ``A^T Y`` (c, k) and ``W``.
    ``G`` itself is not kept.

    Parameters
    ----------
    A0 : (N, c0) initial design matrix (e.g. the normalised RBF columns Psi).
    Y : (N, k) targets (fixed for the life of the solver).
    ridge : > 0, absolute, added to the diagonal of ``A^T A``.
    pivot_tol : minimum Cholesky pivot ratio (module docstring), default 1e-10.
    reserve_columns : extra column capacity to preallocate; default
        ``max(c0 // 2, 64)``.

    Raises ValueError (non-finite or mis-shaped input, ``ridge <= 0``) and
    :class:`NearlyDependentColumnsError` (a ValueError) if ``A0`` is
    numerically dependent at this ridge.
    """

    def __init__(
        self,
        A0: ArrayLike,
        Y: ArrayLike,
        ridge: float,
        *,
        pivot_tol: float = DEFAULT_PIVOT_TOL,
        reserve_columns: int | None = None,
    ) -> None:
        A0_ = _as_matrix(A0, "A0")
        Y_ = _as_matrix(Y, "Y")
        if Y_.shape[0] != A0_.shape[0]:
            raise ValueError(f"Y must have as many rows as A0 ({A0_.shape[0]}), got {Y_.shape[0]}")
        self._ridge = _as_positive_float(ridge, "ridge")
        self._pivot_tol = _as_nonneg_float(pivot_tol, "pivot_tol")
        n, c0 = A0_.shape
        if reserve_columns is None:
            extra = max(c0 // 2, 64)
        elif (
            isinstance(reserve_columns, (bool, np.bool_))
            or not isinstance(reserve_columns, (int, np.integer))
            or reserve_columns < 0
        ):
            raise ValueError(f"reserve_columns must be an integer >= 0, got {reserve_columns!r}")
        else:
            extra = int(reserve_columns)

        G = A0_.T @ A0_
        G[np.diag_indices_from(G)] += self._ridge
        self._L: FloatArray = _cholesky_checked(
            G, np.diag(G).copy(), self._pivot_tol, "IncrementalRidge(A0)"
        )

        # Fortran order: the first c columns are one contiguous slab, so A[:, :c]
        # is a BLAS-ready view and appending touches only the new columns.
        self._A: FloatArray = np.empty((n, c0 + extra), dtype=np.float64, order="F")
        self._A[:, :c0] = A0_
        self._c = c0
        self._Y: FloatArray = Y_.copy()
        self._AtY: FloatArray = A0_.T @ Y_
        self._blocks: list[int] = [c0]
        self._W: FloatArray = self._solve()
        self._resid: FloatArray | None = None  # residual cache, cleared on change

    # -- core ---------------------------------------------------------------

    def _solve(self) -> FloatArray:
        # Two triangular solves on the extended factor: L y = A^T Y, L^T W = y.
        return _tri_solve(self._L, _tri_solve(self._L, self._AtY, 0), 1)

    def add_columns(self, B: ArrayLike) -> None:
        """Append the block ``B`` (N, p) and update the weights exactly.

        Raises ValueError for non-finite ``B`` or a row count other than ``N``;
        :class:`NearlyDependentColumnsError` (a ValueError) when the Schur
        complement ``B^T B + ridge I - L21 L21^T`` is not numerically positive
        definite or has a pivot ratio below ``pivot_tol`` (``B`` nearly in the
        span of the existing columns at a tiny ridge). On any error the solver
        is left exactly as it was.
        """
        B_ = _as_matrix(B, "B")
        n = self._A.shape[0]
        if B_.shape[0] != n:
            raise ValueError(f"B must have {n} rows (as A0), got {B_.shape[0]}")
        c, p = self._c, B_.shape[1]
        A = self._A[:, :c]

        # (c, p): the O(N c p) term. Written as (B^T A)^T: with p << c OpenBLAS
        # runs this orientation ~1.6x faster than A^T B (memory-bound on A).
        AtB = (B_.T @ A).T
        L21T = _tri_solve(self._L, AtB, 0)  # (c, p) = L^{-1} A^T B
        BtB = B_.T @ B_
        S = BtB - L21T.T @ L21T
        S[np.diag_indices_from(S)] += self._ridge
        diag_ref = np.diag(BtB) + self._ridge
        L22 = _cholesky_checked(S, diag_ref, self._pivot_tol, "IncrementalRidge.add_columns")

        # Everything that can fail numerically has run; build the new state,
        # then commit it (buffer growth may raise MemoryError before any change).
        L_new = np.zeros((c + p, c + p), dtype=np.float64, order="F")  # LAPACK layout
        L_new[:c, :c] = self._L
        L_new[c:, :c] = L21T.T
        L_new[c:, c:] = L22
        AtY_new = np.vstack([self._AtY, B_.T @ self._Y])
        if c + p > self._A.shape[1]:
            grown = np.empty(
                (n, max(c + p, int(1.5 * self._A.shape[1]) + 1)), dtype=np.float64, order="F"
            )
            grown[:, :c] = A
            self._A = grown
        self._A[:, c : c + p] = B_
        self._c = c + p
        self._L = L_new
        self._AtY = AtY_new
        self._blocks.append(p)
        self._W = self._solve()
        self._resid = None

    # -- read-only views ----------------------------------------------------

    @property
    def weights(self) -> FloatArray:
        """(c, k) ridge weights for the current columns (a copy)."""
        return self._W.copy()

    @property
    def n_columns(self) -> int:
        """Current number of columns ``c``."""
        return self._c

    @property
    def n_rows(self) -> int:
        """Number of samples ``N``."""
        return int(self._A.shape[0])

    @property
    def n_outputs(self) -> int:
        """Number of target columns ``k``."""
        return int(self._Y.shape[1])

    @property
    def ridge(self) -> float:
        """The (absolute) ridge parameter."""
        return self._ridge

    @property
    def block_sizes(self) -> tuple[int, ...]:
        """Column counts: ``(c0, p1, p2, ...)``."""
        return tuple(self._blocks)

    @property
    def design_matrix(self) -> FloatArray:
        """(N, c) current design matrix, a read-only view (no copy)."""
        v = self._A[:, : self._c]
        v = v.view()
        v.setflags(write=False)
        return v

    @property
    def cholesky_factor(self) -> FloatArray:
        """(c, c) lower factor ``L`` with ``L L^T = A^T A + ridge I`` (a copy)."""
        return self._L.copy()

    def _residual(self) -> FloatArray:
        if self._resid is None:
            # Direct O(N c k) evaluation, cached until the next add_columns. The
            # "cheap" identity ||AW-Y||^2 = Y^T Y - W^T A^T Y - ridge ||W||^2 loses
            # all digits to cancellation exactly when the fit is good, which is
            # when a learning curve needs them.
            self._resid = self._A[:, : self._c] @ self._W - self._Y
        return self._resid

    @property
    def residual_rms(self) -> float:
        """RMS of ``A W - Y`` over all ``N k`` entries (direct, O(N c k), cached)."""
        r = self._residual()
        return float(np.sqrt(np.mean(r * r)))

    @property
    def residual_rms_per_output(self) -> FloatArray:
        """(k,) RMS of ``A W - Y`` per target column (direct, cached)."""
        r = self._residual()
        return np.sqrt(np.mean(r * r, axis=0))

    @property
    def condition_estimate(self) -> float:
        """Order-of-magnitude estimate of the 1-norm condition number of ``G``.

        ``cond_1(G) <= cond_1(L) cond_inf(L)`` for ``G = L L^T``; both factors are
        estimated by LAPACK ``dtrcon`` in ``O(c^2)``. An estimate (typically
        within a factor 10), not a bound.
        """
        L = np.asfortranarray(self._L)
        r1, info1 = lapack.dtrcon(L, norm="1", uplo="L", diag="N")
        ri, info2 = lapack.dtrcon(L, norm="I", uplo="L", diag="N")
        if info1 != 0 or info2 != 0 or r1 <= 0.0 or ri <= 0.0:
            return float("inf")
        return float(1.0 / (r1 * ri))


# --------------------------------------------------------------------------
# the paper's Greville update, eq. (9) -- comparison only
# --------------------------------------------------------------------------


def greville_add(
    A: ArrayLike,
    A_pinv: ArrayLike,
    W: ArrayLike,
    a: ArrayLike,
    Y: ArrayLike,
    tol: float = 1e-10,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Paper-literal pseudo-inverse update of eq. (9). Unregularised; comparison only.

    Shapes: ``A`` (N, c), ``A_pinv`` = ``A^+`` (c, N), ``W`` = ``A^+ Y`` (c, k),
    ``a`` (N, p) or (N,) (new columns), ``Y`` (N, k). With ``d = A^+ a`` and
    ``c = a - A d``::

        b^T = c^+                              if ||c||_F >  tol ||a||_F
        b^T = (I + d^T d)^{-1} d^T A^+          otherwise ("c = 0")
        [A | a]^+ = [A^+ - d b^T ; b^T]
        W'        = [W - d b^T Y ; b^T Y]

    Exact (up to rounding) for a single column and for blocks whose ``c`` has
    full column rank or is zero. On ill-conditioned designs it inherits the
    instability of the pseudo-inverse and drifts from a batch ``lstsq``
    (Hole 4); use :class:`IncrementalRidge` instead.

    Returns ``(A_new, A_pinv_new, W_new)``. Raises ValueError for non-finite or
    inconsistent shapes or ``tol < 0``.
    """
    A_ = _as_matrix(A, "A")
    P_ = _as_matrix(A_pinv, "A_pinv")
    W_ = _as_matrix(W, "W")
    a_in = np.asarray(a)
    a_ = _as_matrix(a_in[:, None] if a_in.ndim == 1 else a_in, "a")  # (N,) -> (N, 1)
    Y_ = _as_matrix(Y, "Y")
    n, c = A_.shape
    if P_.shape != (c, n):
        raise ValueError(f"A_pinv must have shape {(c, n)} (transpose of A's), got {P_.shape}")
    if a_.shape[0] != n:
        raise ValueError(f"a must have {n} rows (as A), got {a_.shape[0]}")
    if Y_.shape[0] != n:
        raise ValueError(f"Y must have {n} rows (as A), got {Y_.shape[0]}")
    if W_.shape != (c, Y_.shape[1]):
        raise ValueError(f"W must have shape {(c, Y_.shape[1])}, got {W_.shape}")
    tol_ = _as_nonneg_float(tol, "tol")

    d = P_ @ a_  # (c, p)
    cres = a_ - A_ @ d  # (N, p)
    if np.linalg.norm(cres) > tol_ * np.linalg.norm(a_):
        bT = np.linalg.pinv(cres)  # (p, N)
    else:
        # "c = 0": a lies in the range of A (to the relative tolerance).
        p = a_.shape[1]
        bT = np.linalg.solve(np.eye(p) + d.T @ d, d.T @ P_)
    bTY = bT @ Y_
    A_new = np.hstack([A_, a_])
    P_new = np.vstack([P_ - d @ bT, bT])
    W_new = np.vstack([W_ - d @ bTY, bTY])
    return A_new, P_new, W_new
