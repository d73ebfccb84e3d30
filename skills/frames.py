"""Task frames: the frame a DMP integrates a task in (see :mod:`reflexd.skills.dmp`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TaskFrame", "task_frame"]


@dataclass(frozen=True)
class TaskFrame:
    """Frame of a task: ``origin`` (d,), rotation ``R`` (d, d) whose columns are the
    task axes in the world frame, and path ``length``. World = origin + R @ task."""

    origin: np.ndarray
    R: np.ndarray
    length: float

    def to_task(self, x_world: np.ndarray) -> np.ndarray:
        """(..., d) world points -> task-frame points."""
        return (np.asarray(x_world) - self.origin) @ self.R

    def to_world(self, x_task: np.ndarray) -> np.ndarray:
        """(..., d) task-frame points -> world points."""
        return np.asarray(x_task) @ self.R.T + self.origin


def task_frame(start: np.ndarray, goal: np.ndarray) -> TaskFrame:
    """Task frame of start -> goal (module docstring): x' along, z' up, y' = z' x x'.

    For d = 2 the frame is x' along and y' rotated +90 degrees; for other d the
    identity. ``start``/``goal`` of shape (d,).
    """
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    d = start.shape[0]
    delta = goal - start
    length = float(np.linalg.norm(delta))
    if length < 1e-12 or d not in (2, 3):
        return TaskFrame(start.copy(), np.eye(d), length)
    ex = delta / length
    if d == 2:
        R = np.array([[ex[0], -ex[1]], [ex[1], ex[0]]])
        return TaskFrame(start.copy(), R, length)
    a, b, c = float(ex[0]), float(ex[1]), float(ex[2])
    n = (a * a + b * b) ** 0.5  # |z x ex|; scalar algebra: np.cross costs 20 us a call
    if n < 1e-9:  # vertical task: take y' from the board's y axis
        ey = np.array([0.0, 1.0, 0.0]) - ex * b
        ey /= np.linalg.norm(ey)
    else:
        ey = np.array([-b / n, a / n, 0.0])
    ez = np.array([b * ey[2] - c * ey[1], c * ey[0] - a * ey[2], a * ey[1] - b * ey[0]])
    return TaskFrame(start.copy(), np.column_stack([ex, ey, ez]), length)
