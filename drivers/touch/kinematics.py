"""Closed-form kinematics of the first three joints of the 3D Systems Touch.

Device convention (OpenHaptics' joint angles): joint 1 is the base yaw, joint 2 the
shoulder and joint 3 the *absolute* angle of the lower arm (the Touch drives
it through a parallelogram), so the serial elbow angle is ``q3 - q2``. The
device frame has +x to the right, +y up and +z toward the user; its origin is
the tool tip at ``q = 0`` (upper arm horizontal, lower arm hanging straight
down). Everything here is SI: metres and radians (OpenHaptics reports
millimetres; converting is the driver's business).

Forward kinematics, with ``r`` the horizontal reach of the tip from the
vertical base axis::

    r = l1 cos q2 + l2 sin q3
    x = -r sin q1
    y =  l1 sin q2 - l2 cos q3 + l2
    z =  r cos q1 - l1

The shoulder axis therefore sits at ``(0, l2, -l1)`` in the device frame.

Joint limits. The public URDF gives base ±0.98, shoulder 0…1.75 and elbow
−0.81…1.25 rad. The URDF's elbow is a serial joint, so its limit is applied
here to the **serial elbow angle q3 − q2**, not to the absolute q3. (At
``q = 0`` the serial elbow is 0 with the arms at a right angle; +1.25 opens it
to about 162°, −0.81 folds it to about 44°, a plausible range for the
hardware; unverified on a device.) All limits live in :class:`TouchGeometry` and are configurable; the
link lengths 0.134 m / 0.1325 m come from the same URDF and are not verified
on a device.

IK branch. For a point there are in general four solutions (base facing the
point or away, elbow up or down). :func:`ik` returns the one the Touch can
actually take: the base faces the point (``r > 0``) and the elbow is "up"
(the elbow lies above the line shoulder→tip), i.e. ``q3 − q2 − π/2 ∈ (−π, 0)``,
equivalently a serial elbow ``q3 − q2 ∈ (−π/2, π/2)``. The URDF elbow range
−0.81…1.25 rad lies wholly inside this branch, so within the limits the
solution is unique.

Board frame. The paper's board frame (origin at a corner, x along the long
21 cm side, y along the short 13 cm side, z up) is mapped to the device frame
by :class:`BoardPlacement`: board z → device +y (up), board x → device +x
(right) and hence board y → device −z (away from the user). The default
translation (see :class:`BoardPlacement`) makes the whole volume
0…0.21 × 0…0.13 × 0…0.12 m reachable within the joint limits, with little
margin to spare (a test checks it on a grid).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "DEFAULT_GEOMETRY",
    "DEFAULT_PLACEMENT",
    "BoardPlacement",
    "TouchGeometry",
    "board_to_device",
    "device_to_board",
    "fk",
    "ik",
    "jacobian",
    "limit_margin_rad",
    "serial_elbow_rad",
    "within_limits",
]


@dataclass(frozen=True)
class TouchGeometry:
    """Link lengths and joint limits of the Touch's first three joints.

    Attributes:
        l1_m: upper-arm length (shoulder axis to elbow axis), m.
        l2_m: lower-arm length (elbow axis to tool tip), m.
        base_limits_rad: (lower, upper) of joint 1, rad.
        shoulder_limits_rad: (lower, upper) of joint 2, rad.
        elbow_limits_rad: (lower, upper) of the *serial* elbow angle
            ``q3 - q2``, rad (the URDF's elbow joint; see the module docstring).
    """

    l1_m: float = 0.134
    l2_m: float = 0.1325
    base_limits_rad: tuple[float, float] = (-0.98, 0.98)
    shoulder_limits_rad: tuple[float, float] = (0.0, 1.75)
    elbow_limits_rad: tuple[float, float] = (-0.81, 1.25)

    def __post_init__(self) -> None:
        for name in ("l1_m", "l2_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"TouchGeometry.{name} must be > 0, got {v!r}")
        for name in ("base_limits_rad", "shoulder_limits_rad", "elbow_limits_rad"):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ValueError(f"TouchGeometry.{name} must be (lower, upper) with lower < upper, "
                                 f"got {(lo, hi)!r}")

    def limits_rad(self) -> np.ndarray:
        """(3, 2) limits on (q1, q2, q3 − q2), rad."""
        return np.array([self.base_limits_rad, self.shoulder_limits_rad, self.elbow_limits_rad],
                        dtype=float)


DEFAULT_GEOMETRY = TouchGeometry()


def _as_points(a: np.ndarray, name: str) -> tuple[np.ndarray, bool]:
    """Return ``a`` as a float (T, 3) array and whether the input was a single (3,) vector."""
    arr = np.asarray(a, dtype=float)
    if arr.shape == (3,):
        return arr[None, :], True
    if arr.ndim == 2 and arr.shape[1] == 3:
        return arr, False
    raise ValueError(f"{name} must have shape (3,) or (T, 3), got {arr.shape}")


def fk(q_rad: np.ndarray, geom: TouchGeometry = DEFAULT_GEOMETRY) -> np.ndarray:
    """Tool-tip position in the device frame.

    Args:
        q_rad: (3,) or (T, 3) joint angles (q1, q2, q3 absolute), rad.
        geom: link lengths.

    Returns:
        (3,) or (T, 3) ``p_device_tool_m``, m (same leading shape as ``q_rad``).
    """
    q, single = _as_points(q_rad, "q_rad")
    q1, q2, q3 = q[:, 0], q[:, 1], q[:, 2]
    r = geom.l1_m * np.cos(q2) + geom.l2_m * np.sin(q3)
    p = np.empty_like(q)
    p[:, 0] = -r * np.sin(q1)
    p[:, 1] = geom.l1_m * np.sin(q2) - geom.l2_m * np.cos(q3) + geom.l2_m
    p[:, 2] = r * np.cos(q1) - geom.l1_m
    return p[0] if single else p


def serial_elbow_rad(q_rad: np.ndarray) -> np.ndarray:
    """Serial elbow angle ``q3 - q2`` of (3,) or (T, 3) joint angles, rad."""
    q = np.asarray(q_rad, dtype=float)
    return q[..., 2] - q[..., 1]


def limit_margin_rad(q_rad: np.ndarray, geom: TouchGeometry = DEFAULT_GEOMETRY) -> np.ndarray:
    """Distance to the nearest limit of each limited quantity (q1, q2, q3 − q2).

    Args:
        q_rad: (3,) or (T, 3) joint angles, rad.

    Returns:
        Same shape as ``q_rad``: the signed margin ``min(v − lower, upper − v)``
        for q1, q2 and the serial elbow, rad; negative means outside.
    """
    q = np.asarray(q_rad, dtype=float)
    v = np.stack([q[..., 0], q[..., 1], serial_elbow_rad(q)], axis=-1)
    lim = geom.limits_rad()
    return np.minimum(v - lim[:, 0], lim[:, 1] - v)


def within_limits(q_rad: np.ndarray, geom: TouchGeometry = DEFAULT_GEOMETRY,
                  tol_rad: float = 0.0) -> np.ndarray | bool:
    """Whether joint angles respect every limit of ``geom`` (within ``tol_rad``).

    Returns a bool for a (3,) input and a (T,) bool array for (T, 3).
    """
    ok = np.all(limit_margin_rad(q_rad, geom) >= -tol_rad, axis=-1)
    return bool(ok) if np.ndim(ok) == 0 else ok


def ik(p_device_m: np.ndarray, geom: TouchGeometry = DEFAULT_GEOMETRY, *,
       check_limits: bool = True) -> np.ndarray:
    """Closed-form inverse kinematics (base facing the point, elbow up).

    Args:
        p_device_m: (3,) or (T, 3) tool-tip positions in the device frame, m.
        geom: link lengths and limits.
        check_limits: also reject solutions outside the joint limits.

    Returns:
        (3,) or (T, 3) joint angles (q1, q2, q3 absolute), rad.

    Raises:
        ValueError: naming the first offending point, if a point is outside the
            arm's reach, on the base axis (q1 undefined), or (with
            ``check_limits``) only reachable outside the joint limits.
    """
    p, single = _as_points(p_device_m, "p_device_m")
    if not np.all(np.isfinite(p)):
        raise ValueError("p_device_m must be finite")
    l1, l2 = geom.l1_m, geom.l2_m
    # Horizontal offset of the tip from the base axis, which passes through z = -l1.
    hx, hz = -p[:, 0], p[:, 2] + l1
    r = np.hypot(hx, hz)
    bad = r < 1e-9
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(f"point {p[i].tolist()} m lies on the base axis: q1 undefined")
    q1 = np.arctan2(hx, hz)
    # Planar two-link problem in the (r, vertical) plane, from the shoulder axis.
    # Upper arm direction q2; lower arm direction phi = q3 - pi/2.
    yv = p[:, 1] - l2
    c = (r * r + yv * yv - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    bad = np.abs(c) > 1.0 + 1e-12
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(f"point {p[i].tolist()} m is out of the arm's reach "
                         f"(distance from the shoulder {np.hypot(r[i], yv[i]):.4f} m, "
                         f"links {l1} + {l2} m)")
    # Elbow up: relative angle phi - q2 in (-pi, 0).
    delta = -np.arccos(np.clip(c, -1.0, 1.0))
    q2 = np.arctan2(yv, r) - np.arctan2(l2 * np.sin(delta), l1 + l2 * np.cos(delta))
    q3 = q2 + delta + np.pi / 2
    q = np.stack([q1, q2, q3], axis=1)
    if check_limits:
        ok = np.all(limit_margin_rad(q, geom) >= -1e-12, axis=-1)
        if not np.all(ok):
            i = int(np.argmin(ok))
            raise ValueError(f"point {p[i].tolist()} m needs q1={q1[i]:.4f}, q2={q2[i]:.4f}, "
                             f"q3-q2={q3[i] - q2[i]:.4f} rad, outside the joint limits "
                             f"{geom.limits_rad().tolist()}")
    return q[0] if single else q


def jacobian(q_rad: np.ndarray, geom: TouchGeometry = DEFAULT_GEOMETRY) -> np.ndarray:
    """Analytic Jacobian d p_device / d q of :func:`fk`.

    Args:
        q_rad: (3,) or (T, 3) joint angles, rad.

    Returns:
        (3, 3) or (T, 3, 3); row i is device axis i (m), column j joint j
        (per rad), with q3 the absolute lower-arm angle.
    """
    q, single = _as_points(q_rad, "q_rad")
    s1, c1 = np.sin(q[:, 0]), np.cos(q[:, 0])
    s2, c2 = np.sin(q[:, 1]), np.cos(q[:, 1])
    s3, c3 = np.sin(q[:, 2]), np.cos(q[:, 2])
    l1, l2 = geom.l1_m, geom.l2_m
    r = l1 * c2 + l2 * s3
    dr2, dr3 = -l1 * s2, l2 * c3
    j = np.zeros((q.shape[0], 3, 3))
    j[:, 0, 0] = -r * c1
    j[:, 0, 1] = -dr2 * s1
    j[:, 0, 2] = -dr3 * s1
    j[:, 1, 1] = l1 * c2
    j[:, 1, 2] = l2 * s3
    j[:, 2, 0] = -r * s1
    j[:, 2, 1] = dr2 * c1
    j[:, 2, 2] = dr3 * c1
    return j[0] if single else j


# Board axes expressed in the device frame (columns): board x -> device +x,
# board y -> device -z, board z -> device +y. A proper rotation (det = +1).
_R_DEVICE_BOARD = np.array([[1.0, 0.0, 0.0],
                            [0.0, 0.0, 1.0],
                            [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class BoardPlacement:
    """Where the paper's board sits in the device frame.

    ``p_device = R_device_board @ p_board + p_device_board_m`` with the fixed
    axis map of the module docstring. ``p_device_board_m`` is the position of
    the board's origin corner in the device frame, m.

    The default was chosen by a grid search over the vertical and depth
    offsets (1 mm steps; centred in x by symmetry) for the largest worst-case
    joint-limit margin over the volume 0…0.21 × 0…0.13 × 0…0.12 m (board
    frame). The board's long side is centred
    on the base axis (device x from −0.105 to +0.105 m), its near edge
    (board y = 0) lies 0.097 m toward the user from the home tip position and
    its surface 0.080 m above it. The volume only just fits the URDF limits:
    the worst margin is about 0.017 rad (≈ 1°), on the serial elbow near full
    extension (middle of the far long edge, board y = 0.13 m, mid height); the
    shoulder's worst margin is about 0.03 rad (its lower limit, at the near
    corners of the board surface). The demonstrator's paths stay well inside
    (their worst margin is about 0.29 rad).
    """

    p_device_board_m: tuple[float, float, float] = (-0.105, 0.080, 0.097)

    def __post_init__(self) -> None:
        t = np.asarray(self.p_device_board_m, dtype=float)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError("BoardPlacement.p_device_board_m must be 3 finite numbers, "
                             f"got {self.p_device_board_m!r}")

    @property
    def R_device_board(self) -> np.ndarray:
        """(3, 3) rotation taking board-frame vectors to device-frame vectors."""
        return _R_DEVICE_BOARD.copy()

    def board_to_device(self, p_board_m: np.ndarray) -> np.ndarray:
        """(3,) or (T, 3) board-frame points → device-frame points, m."""
        p = np.asarray(p_board_m, dtype=float)
        if p.shape[-1:] != (3,):
            raise ValueError(f"p_board_m must have shape (3,) or (T, 3), got {p.shape}")
        return p @ _R_DEVICE_BOARD.T + np.asarray(self.p_device_board_m)

    def device_to_board(self, p_device_m: np.ndarray) -> np.ndarray:
        """(3,) or (T, 3) device-frame points → board-frame points, m."""
        p = np.asarray(p_device_m, dtype=float)
        if p.shape[-1:] != (3,):
            raise ValueError(f"p_device_m must have shape (3,) or (T, 3), got {p.shape}")
        return (p - np.asarray(self.p_device_board_m)) @ _R_DEVICE_BOARD


DEFAULT_PLACEMENT = BoardPlacement()


def board_to_device(p_board_m: np.ndarray,
                    placement: BoardPlacement = DEFAULT_PLACEMENT) -> np.ndarray:
    """(3,) or (T, 3) board-frame points → device-frame points, m."""
    return placement.board_to_device(p_board_m)


def device_to_board(p_device_m: np.ndarray,
                    placement: BoardPlacement = DEFAULT_PLACEMENT) -> np.ndarray:
    """(3,) or (T, 3) device-frame points → board-frame points, m."""
    return placement.device_to_board(p_device_m)
