"""Handwriting-like demonstrations for the DMP benchmark and its test.

Pure numpy and scipy, deterministic: every shape is a closed-form curve or a
spline through fixed points, sampled at ``N_SAMPLES`` times over
``DURATION_S`` and starting and ending at rest (a pen moves from rest to
rest; a DMP starts at rest, so a shape that did not would measure that
instead of the fit). The seeded sensor noise is added by :func:`shape`.

``tests/skills/test_dmp_shapes.py`` loads this file by path and holds committed
reference errors of movement_primitives on these shapes, so a change of a shape
here must come with new reference numbers there.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

__all__ = ["N_SAMPLES", "DURATION_S", "NOISE_M", "SHAPES", "shape", "relative_rmse"]

N_SAMPLES = 1000
DURATION_S = 2.0
NOISE_M = 2e-5

SHAPES = ("reach", "loops", "lissajous", "sines", "word", "line")


def _min_jerk(u: np.ndarray) -> np.ndarray:
    return u**3 * (10.0 + u * (-15.0 + 6.0 * u))


def _reach(p: np.ndarray) -> np.ndarray:
    """The benchmark's simple reach: 19 cm with a 2 cm bow to the left and a 3 cm lift."""
    start = np.array([0.02, 0.03, 0.0])
    goal = np.array([0.20, 0.09, 0.0])
    along = goal - start
    left = np.array([-along[1], along[0], 0.0]) / np.linalg.norm(along)
    bump = np.sin(np.pi * p)
    return (start + p[:, None] * along + 0.02 * bump[:, None] * left
            + 0.03 * (bump**2)[:, None] * np.array([0.0, 0.0, 1.0]))


def _loops(p: np.ndarray) -> np.ndarray:
    """Eleven cursive 'e' loops (a prolate cycloid), 15 cm long and 3 cm tall."""
    ph = 2.0 * np.pi * 11.0 * p
    x = 0.03 + 0.15 * p - 0.012 * np.sin(ph)
    y = 0.04 + 0.015 * (1.0 - np.cos(ph))
    return np.column_stack([x, y, np.zeros_like(p)])


def _lissajous(p: np.ndarray) -> np.ndarray:
    """A 5:4 Lissajous figure drifting 6 cm to the right, under a sine envelope,
    with a 5 mm pen-pressure wobble in z."""
    env = np.sin(np.pi * p)
    x = 0.06 + 0.06 * p + 0.03 * env * np.sin(2.0 * np.pi * 5.0 * p)
    y = 0.05 + 0.03 * env * np.sin(2.0 * np.pi * 4.0 * p + 0.5)
    z = 0.005 * env * np.sin(2.0 * np.pi * 6.0 * p)
    return np.column_stack([x, y, z])


def _sines(p: np.ndarray) -> np.ndarray:
    """A 12 cm stroke carrying a sum of five sinusoids (2 to 11 cycles) across it."""
    env = np.sin(np.pi * p) ** 2
    x = 0.04 + 0.12 * p + env * (0.010 * np.sin(2 * np.pi * 3 * p) + 0.004 * np.sin(2 * np.pi * 8 * p + 1.0))
    y = 0.06 + env * (0.012 * np.sin(2 * np.pi * 2 * p + 0.3) + 0.006 * np.sin(2 * np.pi * 6 * p)
                      + 0.003 * np.sin(2 * np.pi * 11 * p + 2.0))
    return np.column_stack([x, y, np.zeros_like(p)])


# A cursive word: control points (cm) of the pen on the board, lifts in z (cm).
_WORD_CM = np.array([
    [0.0, 0.0, 0.0], [1.0, 1.5, 0.0], [1.6, 3.5, 0.0], [1.0, 4.2, 0.0], [0.6, 3.0, 0.0],
    [1.4, 0.2, 0.0], [2.4, 1.2, 0.0], [2.6, 2.0, 0.0], [2.2, 1.6, 0.0], [2.8, 0.2, 0.0],
    [3.8, 1.5, 0.0], [4.4, 3.8, 0.0], [3.8, 4.4, 0.0], [3.4, 3.0, 0.0], [4.2, 0.1, 0.0],
    [5.2, 1.4, 0.0], [5.0, 2.0, 0.0], [4.6, 1.2, 0.0], [5.4, 0.0, 0.0], [6.4, 1.6, 0.0],
    [6.8, 1.8, 0.4], [6.6, 2.6, 0.6], [6.6, 2.4, 0.0], [7.0, 0.2, 0.0], [8.0, 1.0, 0.0],
])


def _word(p: np.ndarray) -> np.ndarray:
    """A cursive word with a dotted letter: a C2 spline through 25 points, about 8 cm
    long, 4 cm tall, 14 turns and one pen lift."""
    pts = _WORD_CM * 0.01 + np.array([0.05, 0.03, 0.0])
    knots = np.linspace(0.0, 1.0, len(pts))
    return CubicSpline(knots, pts, axis=0, bc_type="clamped")(p)


def _line(p: np.ndarray) -> np.ndarray:
    """The word written twice in one stroke: 49 points, about 16 cm, 28 turns."""
    word = _WORD_CM * 0.01
    pts = np.vstack([word, word[1:] + np.array([word[-1, 0], 0.0, 0.0])]) + np.array([0.03, 0.03, 0.0])
    knots = np.linspace(0.0, 1.0, len(pts))
    return CubicSpline(knots, pts, axis=0, bc_type="clamped")(p)


_CURVES = {"reach": _reach, "loops": _loops, "lissajous": _lissajous, "sines": _sines, "word": _word,
           "line": _line}


def shape(name: str, noise_m: float = NOISE_M, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Times (N_SAMPLES,) in s and positions (N_SAMPLES, 3) in m of shape ``name``.

    The pen follows the curve with a minimum-jerk progress 0 -> 1 (at rest at
    both ends); Gaussian noise of ``noise_m`` m per coordinate from
    ``numpy.random.default_rng(seed)`` is added. Raises KeyError for an unknown name.
    """
    t_s = np.linspace(0.0, DURATION_S, N_SAMPLES)
    x = _CURVES[name](_min_jerk(t_s / DURATION_S))
    if noise_m:
        x = x + np.random.default_rng(seed).normal(0.0, noise_m, x.shape)
    return t_s, x


def relative_rmse(reproduction: np.ndarray, demo: np.ndarray) -> float:
    """3-D RMSE of ``reproduction`` against ``demo`` (both (T, 3)) over the
    diagonal of the demonstration's bounding box (dimensionless)."""
    rmse = np.sqrt(np.mean(np.sum((reproduction - demo) ** 2, axis=1)))
    return float(rmse / np.linalg.norm(demo.max(axis=0) - demo.min(axis=0)))
