"""Exact ridge solvers: batch, and incremental over appended column blocks.

Paper: eqs. (6)-(9) (broad learning system: the output weights of the
enhanced design). The enhancement groups whose columns are appended are in
:mod:`reflexd.skills.bls`; the paper's literal update (9) is in
:mod:`reflexd.skills.greville`, for comparison.

What is here
------------
* :func:`ridge_solve` -- batch solution of ``(A^T A + ridge I) W = A^T Y``.
* :class:`IncrementalRidge` -- the same solution, kept up to date when column
  blocks (enhancement groups) are appended, by extending a Cholesky factor
  (block Cholesky / Schur complement) instead of refactorising.

Decisions (and why)
-------------------
* **Regularised, exact, incremental (instead of eq. 9).** For ``normalise="rbf"`` adding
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
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike
from scipy.linalg import lapack

from reflexd.checks import FloatArray, finite_matrix, nonneg_float, positive_float

__all__ = [
    "DEFAULT_PIVOT_TOL",
    "IncrementalRidge",
    "NearlyDependentColumnsError",
    "ridge_solve",
]

#: Smallest accepted Cholesky pivot ratio ``L_ii^2 / G_ii`` (see module docstring).
DEFAULT_PIVOT_TOL: float = 1e-10


class NearlyDependentColumnsError(np.linalg.LinAlgError):
    """The regularised normal matrix is not numerically positive definite.

    Raised by :func:`ridge_solve` and :class:`IncrementalRidge` when a Cholesky
    factorisation fails or a pivot ratio ``L_ii^2 / G_ii`` falls below
    ``pivot_tol``. Subclass of ``numpy.linalg.LinAlgError`` and therefore of
    ``ValueError``.
    """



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
    A_ = finite_matrix(A, "A")
    Y_ = finite_matrix(Y, "Y")
    if Y_.shape[0] != A_.shape[0]:
        raise ValueError(f"Y must have as many rows as A ({A_.shape[0]}), got {Y_.shape[0]}")
    lam = positive_float(ridge, "ridge")
    tol = nonneg_float(pivot_tol, "pivot_tol")
    G = A_.T @ A_
    G[np.diag_indices_from(G)] += lam
    L = _cholesky_checked(G, np.diag(G).copy(), tol, "ridge_solve")
    return sla.cho_solve((L, True), A_.T @ Y_, check_finite=False)


class IncrementalRidge:
    """Exact ridge solution kept up to date while column blocks are appended.

    Solves ``(A^T A + ridge I) W = A^T Y`` for ``A = [A0 | B1 | B2 | ...]``.
    Adding a block ``B`` (N, p) extends the lower Cholesky factor ``L`` of
    ``G = A^T A + ridge I`` without refactorising (block Cholesky / Schur
    complement)::

        L21 = (L^{-1} A^T B)^T                          (p, c)
        L22 = chol(B^T B + ridge I - L21 L21^T)         (p, p)
        L'  = [[L, 0], [L21, L22]]

    and the weights are recomputed from ``A'^T Y`` by two triangular solves on
    ``L'``. The result equals :func:`ridge_solve` on the concatenated matrix
    up to rounding (this is the ``normalise="rbf"`` case of :mod:`reflexd.skills.reactive`, where a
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
        A0_ = finite_matrix(A0, "A0")
        Y_ = finite_matrix(Y, "Y")
        if Y_.shape[0] != A0_.shape[0]:
            raise ValueError(f"Y must have as many rows as A0 ({A0_.shape[0]}), got {Y_.shape[0]}")
        self._ridge = positive_float(ridge, "ridge")
        self._pivot_tol = nonneg_float(pivot_tol, "pivot_tol")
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
        B_ = finite_matrix(B, "B")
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

    def prefix_weights(self, n_blocks: int) -> FloatArray:
        """(c_n, k) ridge weights of the first ``n_blocks`` blocks alone (a new array).

        The leading ``c_n x c_n`` block of ``L`` is the Cholesky factor of the
        prefix's regularised Gram matrix (block Cholesky appends rows and
        columns and never changes earlier ones), so this is two triangular
        solves, ``O(c_n^2 k)``, and equals :func:`ridge_solve` on the prefix's
        columns up to rounding. ``n_blocks`` counts ``A0`` as block 1.

        Raises ValueError unless ``1 <= n_blocks <= len(block_sizes)``.
        """
        c = self._prefix_columns(n_blocks)
        if c == self._c:
            return self._W.copy()
        L = np.asfortranarray(self._L[:c, :c])
        return _tri_solve(L, _tri_solve(L, self._AtY[:c], 0), 1)

    def truncate(self, n_blocks: int) -> None:
        """Keep the first ``n_blocks`` blocks and drop the rest, exactly.

        The state becomes the one the solver had after those blocks were added
        (the factor's leading block, the leading rows of ``A^T Y``), so later
        :meth:`add_columns` calls continue from there.

        Raises ValueError unless ``1 <= n_blocks <= len(block_sizes)``.
        """
        c = self._prefix_columns(n_blocks)
        if c == self._c:
            return
        self._L = np.asfortranarray(self._L[:c, :c])
        self._AtY = self._AtY[:c].copy()
        self._blocks = self._blocks[:n_blocks]
        self._c = c
        self._W = self._solve()
        self._resid = None

    def _prefix_columns(self, n_blocks: int) -> int:
        if (isinstance(n_blocks, (bool, np.bool_)) or not isinstance(n_blocks, (int, np.integer))
                or not 1 <= n_blocks <= len(self._blocks)):
            raise ValueError(f"n_blocks must be an integer in [1, {len(self._blocks)}], "
                             f"got {n_blocks!r}")
        return int(sum(self._blocks[:n_blocks]))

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
