"""Benchmark: adding one enhancement group incrementally vs a batch ridge re-solve.

An incremental update is only worth its complexity if it is cheaper than
re-solving from scratch with equal weights. Two cases, k = 4
target columns, one group of 10 columns added:

* ``paper_scale``: N = 2000 rows; 50 normalised Gaussian RBF columns
  (sigma = 2 x centre spacing) plus 5 existing sigmoid groups of 10 (100
  columns); ridge 1e-6.
* ``large``: N = 10000 rows, 500 existing columns (standard normal), ridge 1e-3.

Timed: :meth:`IncrementalRidge.add_columns` on a freshly built solver (the
construction is not timed) vs :func:`ridge_solve` on the full matrix. Median
of several repeats, ``time.perf_counter_ns``. ``max_rel_diff`` is
``max|W_inc - W_batch| / max|W_batch|``. Single BLAS thread: run with
``OPENBLAS_NUM_THREADS=1`` (set below if the caller has not set it, before
numpy is imported).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import time

import numpy as np

from reflexd.skills.bls import make_group
from reflexd.skills.ridge import IncrementalRidge, ridge_solve


def _paper_scale_case(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    N, n = 2000, 50
    s = np.linspace(0.0, 1.0, N)
    centres = np.linspace(0.0, 1.0, n)
    sigma = 2.0 * (centres[1] - centres[0])
    Phi = np.exp(-((s[:, None] - centres[None, :]) ** 2) / (2.0 * sigma**2))
    norm = Phi.sum(axis=1, keepdims=True)
    cols = [Phi * s[:, None] / norm]
    for _ in range(6):  # 5 existing groups + the one to add
        cols.append(make_group(rng, n, 10).features(Phi) * s[:, None] / norm)
    Y = np.column_stack(
        [np.sin(2 * np.pi * s) * s, np.exp(-30 * (s - 0.6) ** 2), s**2, np.cos(3 * s) * s]
    )
    return np.hstack(cols[:-1]), cols[-1], Y, 1e-6


def _large_case(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    N = 10000
    A = rng.normal(size=(N, 500))
    B = rng.normal(size=(N, 10))
    Y = rng.normal(size=(N, 4))
    return A, B, Y, 1e-3


def _median_ns(samples: list[int]) -> float:
    return float(np.median(np.asarray(samples, dtype=np.float64)))


def bench_bls(repeats: int = 15, seed: int = 0) -> list[dict]:
    """Run both cases; return one dict per case.

    Keys: ``case``, ``incremental_us``, ``batch_us`` (medians, microseconds),
    ``max_rel_diff`` (incremental vs batch weights), plus ``rows``,
    ``columns_before``, ``columns_added``.
    """
    rng = np.random.default_rng(seed)
    results: list[dict] = []
    for case, build in (("paper_scale", _paper_scale_case), ("large", _large_case)):
        A, B, Y, ridge = build(rng)
        A_full = np.hstack([A, B])
        ridge_solve(A_full, Y, ridge)  # warm-up (BLAS/LAPACK initialisation, page faults)
        inc_ns: list[int] = []
        batch_ns: list[int] = []
        W_inc = W_batch = None
        for _ in range(repeats):
            inc = IncrementalRidge(A, Y, ridge)
            t0 = time.perf_counter_ns()
            inc.add_columns(B)
            W_inc = inc.weights
            inc_ns.append(time.perf_counter_ns() - t0)

            t0 = time.perf_counter_ns()
            W_batch = ridge_solve(A_full, Y, ridge)
            batch_ns.append(time.perf_counter_ns() - t0)
        assert W_inc is not None and W_batch is not None
        results.append(
            {
                "case": case,
                "incremental_us": _median_ns(inc_ns) / 1e3,
                "batch_us": _median_ns(batch_ns) / 1e3,
                "max_rel_diff": float(np.abs(W_inc - W_batch).max() / np.abs(W_batch).max()),
                "rows": int(A.shape[0]),
                "columns_before": int(A.shape[1]),
                "columns_added": int(B.shape[1]),
            }
        )
    return results


if __name__ == "__main__":
    for r in bench_bls():
        speedup = r["batch_us"] / r["incremental_us"]
        print(
            f"{r['case']:>12}: N={r['rows']:>6} c={r['columns_before']:>4}+{r['columns_added']:<3} "
            f"incremental {r['incremental_us']:>10.1f} us  batch {r['batch_us']:>10.1f} us  "
            f"speed-up {speedup:6.1f}x  max_rel_diff {r['max_rel_diff']:.2e}"
        )
