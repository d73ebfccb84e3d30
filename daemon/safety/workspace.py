"""Whether a whole planned reference stays inside the supervisor's workspace.

The supervisor checks the tool's position tick by tick while the arm moves
(:class:`~reflexd.daemon.safety.supervisor.Supervisor`); a task whose
reference leaves the workspace would only be caught there, with the arm
already on its way out. :func:`check_reference_inside` checks every point of
the reference before the task is accepted, so such a task is refused while
nothing moves.
"""

from __future__ import annotations

import numpy as np

from reflexd.daemon.safety.types import SupervisorConfig
from reflexd.skills.generalize import EDGE_TOLERANCE_M

__all__ = ["OutsideWorkspace", "check_reference_inside"]

_AXES = ("x", "y", "z")


class OutsideWorkspace(ValueError):
    """A reference that leaves the workspace; the message names the first point out.

    Attributes:
        tick: index of the first sample outside.
        t_s: its time, s.
        point_m: the sample (x, y, z), board frame, m.
        axis: ``"x"``, ``"y"`` or ``"z"``, the first axis out at that sample.
        limit_m: the limit it crosses on that axis, m.
    """

    def __init__(self, message: str, *, tick: int, t_s: float, point_m: tuple[float, float, float],
                 axis: str, limit_m: float) -> None:
        super().__init__(message)
        self.tick, self.t_s, self.point_m, self.axis, self.limit_m = tick, t_s, point_m, axis, limit_m


def check_reference_inside(t_s: np.ndarray, x_m: np.ndarray, settings: SupervisorConfig) -> None:
    """Refuse a reference any sample of which leaves the workspace box.

    The box is ``settings.workspace_min_board_m`` .. ``workspace_max_board_m``
    (board frame, m, bounds included; by default the 21 cm x 13 cm board from
    z = -5 mm to z = 150 mm), on all three axes, *without* the supervisor's
    ``workspace_margin_m``: the margin is what the tool may lag or sag off its
    reference (tracking error, the stop ramp) before the supervisor faults, so a
    reference that used it up would fault at the first millimetre of error.

    Args:
        t_s: (T,) the samples' times, s.
        x_m: (T, 3) the reference positions, board frame, m.
        settings: the supervisor's settings (its workspace box).

    Raises:
        OutsideWorkspace: the first sample outside: its tick index and time, the
            point in mm, the axis and the limit it crosses.
        ValueError: ``x_m`` is not (T, 3) with ``t_s`` of length T.
    """
    x = np.asarray(x_m, dtype=float)
    t = np.asarray(t_s, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3 or t.shape != (x.shape[0],):
        raise ValueError(f"reference: expected (T,) times and (T, 3) positions, got {t.shape} and {x.shape}")
    lo = np.asarray(settings.workspace_min_board_m, dtype=float)
    hi = np.asarray(settings.workspace_max_board_m, dtype=float)
    # NaN is outside too: a comparison with NaN is False on both sides
    out = ~((x >= lo - EDGE_TOLERANCE_M) & (x <= hi + EDGE_TOLERANCE_M))
    rows = np.flatnonzero(out.any(axis=1))
    if rows.size == 0:
        return
    k = int(rows[0])
    j = int(np.argmax(out[k]))
    p = x[k]
    above = bool(p[j] > hi[j])
    limit = float(hi[j] if above else lo[j])
    box = ", ".join(f"{a} [{lo[i] * 1e3:.1f}, {hi[i] * 1e3:.1f}]" for i, a in enumerate(_AXES))
    raise OutsideWorkspace(
        f"the task's reference leaves the workspace at tick {k} (t = {t[k]:.3f} s): point "
        f"({p[0] * 1e3:.1f}, {p[1] * 1e3:.1f}, {p[2] * 1e3:.1f}) mm, {_AXES[j]} = {p[j] * 1e3:.1f} mm "
        f"{'above the upper' if above else 'below the lower'} limit {limit * 1e3:.1f} mm "
        f"(workspace {box} mm, the supervisor's margin not counted)",
        tick=k, t_s=float(t[k]), point_m=(float(p[0]), float(p[1]), float(p[2])), axis=_AXES[j],
        limit_m=limit)
