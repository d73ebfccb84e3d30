"""The paper's Greville pseudo-inverse update, eq. (9) -- for comparison only.

The regularised solvers used for learning are in :mod:`reflexd.skills.ridge`
(:func:`~reflexd.skills.ridge.ridge_solve`,
:class:`~reflexd.skills.ridge.IncrementalRidge`); its docstring says why
eq. (9) is not used to learn.

**Greville, paper-literal.** The ``c = 0`` branch of (9) is chosen by the
relative threshold ``||c||_F <= tol * ||a||_F``, never by exact equality
(public BLS ports test ``c == 0`` exactly). For a block ``a`` whose
``c = a - A d`` is nonzero but column-rank-deficient neither branch of (9)
is the exact pseudo-inverse (that needs Cline's general formula); this is
the paper's formula's limitation and is left as is.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from reflexd.checks import finite_matrix, nonneg_float

__all__ = [
    "greville_add",
]

FloatArray = NDArray[np.float64]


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
    (unregularised, it amplifies the rounding of an ill-conditioned design); use
    :class:`~reflexd.skills.ridge.IncrementalRidge` instead.

    Returns ``(A_new, A_pinv_new, W_new)``. Raises ValueError for non-finite or
    inconsistent shapes or ``tol < 0``.
    """
    A_ = finite_matrix(A, "A")
    P_ = finite_matrix(A_pinv, "A_pinv")
    W_ = finite_matrix(W, "W")
    a_in = np.asarray(a)
    a_ = finite_matrix(a_in[:, None] if a_in.ndim == 1 else a_in, "a")  # (N,) -> (N, 1)
    Y_ = finite_matrix(Y, "Y")
    n, c = A_.shape
    if P_.shape != (c, n):
        raise ValueError(f"A_pinv must have shape {(c, n)} (transpose of A's), got {P_.shape}")
    if a_.shape[0] != n:
        raise ValueError(f"a must have {n} rows (as A), got {a_.shape[0]}")
    if Y_.shape[0] != n:
        raise ValueError(f"Y must have {n} rows (as A), got {Y_.shape[0]}")
    if W_.shape != (c, Y_.shape[1]):
        raise ValueError(f"W must have shape {(c, Y_.shape[1])}, got {W_.shape}")
    tol_ = nonneg_float(tol, "tol")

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
