"""Savitzky-Golay derivatives of sampled paths, with cached coefficients."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import correlate1d
from scipy.signal import savgol_coeffs

__all__ = ["smooth_derivatives"]


def smooth_derivatives(x: np.ndarray, dt: float, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Savitzky-Golay (cubic) smoothed position, velocity and acceleration of
    ``x`` (T, d) sampled every ``dt`` seconds; ``window`` odd number of samples.

    Interior samples use the central filter; the first and last ``window // 2``
    samples use the one-sided fits of the same polynomial (the 'interp' edge
    mode of scipy's savgol_filter, done once with cached coefficients).
    """
    T = x.shape[0]
    window = min(window, T if T % 2 else T - 1)
    if window < 5:
        raise ValueError(f"a demonstration needs at least 5 samples, got {T}")
    half = window // 2
    out = []
    for deriv in (0, 1, 2):
        c = _sg_coeffs(window, deriv) / dt**deriv
        # correlate: y[k] = sum_j c[j] x[k - half + j]; edges replaced below
        y = correlate1d(x, c, axis=0, mode="nearest")
        edge = _sg_edge(window, deriv) / dt**deriv  # (half, window)
        y[:half] = edge @ x[:window]
        # the last samples: the same fit on the time-reversed tail
        y[T - half:] = (edge[::-1] * _edge_sign(deriv)) @ x[T - window:][::-1]
        out.append(y)
    return out[0], out[1], out[2]


_SG_CACHE: dict[tuple[int, int], np.ndarray] = {}
_SG_EDGE_CACHE: dict[tuple[int, int], np.ndarray] = {}


def _sg_coeffs(window: int, deriv: int) -> np.ndarray:
    key = (window, deriv)
    if key not in _SG_CACHE:
        # use="dot" gives coefficients to apply as a correlation (y = c . window)
        _SG_CACHE[key] = savgol_coeffs(window, 3, deriv=deriv, use="dot")
    return _SG_CACHE[key]


def _sg_edge(window: int, deriv: int) -> np.ndarray:
    """(half, window) matrix giving the polynomial fit's value/derivative at the
    first ``half`` samples from the first ``window`` samples."""
    key = (window, deriv)
    if key not in _SG_EDGE_CACHE:
        half = window // 2
        n = np.arange(window, dtype=float)
        V = np.vander(n, 4, increasing=True)  # cubic fit
        P = np.linalg.pinv(V)  # (4, window): polynomial coefficients
        rows = []
        for k in range(half):
            if deriv == 0:
                e = np.array([1.0, k, k**2, k**3])
            elif deriv == 1:
                e = np.array([0.0, 1.0, 2 * k, 3 * k**2])
            else:
                e = np.array([0.0, 0.0, 2.0, 6.0 * k])
            rows.append(e @ P)
        _SG_EDGE_CACHE[key] = np.array(rows)
    return _SG_EDGE_CACHE[key]


def _edge_sign(deriv: int) -> float:
    # Mirroring time flips the sign of odd derivatives.
    return -1.0 if deriv % 2 else 1.0
