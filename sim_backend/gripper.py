"""The simulated gripper on the simulated Touch's tip: a jaw, an object to pick, a grasp that holds.

:class:`SimGripper` (backend ``"sim"``) implements
:class:`~reflexd.drivers.gripper.Gripper` in the PyBullet world of an open
:class:`~reflexd.sim_backend.arm.SimArm`, which it is given on construction
(``SimGripper(config, arm=arm)``): the gripper is mounted on that arm's tip and
has no world of its own. Open the arm first; :meth:`~Gripper.open` then places
the object, and closing the arm ends the gripper's world too (close the gripper
first). The arm should simulate its gripper variant
(``SimArmConfig(gripper=True)``, ``touch_gripper.urdf``: the jaw's own 30 g are
in the arm's model); the object's mass is not in any model.

**The jaw** is a position servo with a current limit, as the Dynamixel one in
current-based position mode, on one shaft position q (rad): 0 is fully open and
``closed_rad`` closes the fingers, whose gap is ``jaw_m_per_rad (closed_rad - q)``.
Each simulated period dt it moves first-order toward the goal, rate limited:
``q̇ = clip(gain (goal - q), ±speed)``. Its current is
``clip(current_gain (goal - q), ±limit)`` (positive closes): near zero at the
goal, at the limit while the fingers press on something short of it. When the
object is between the fingers (its centre within ``capture_m`` of the tool
point, and the jaw open wider than it), a closing jaw stops at the object's
width, ``q_obj = closed_rad - side / jaw_m_per_rad``, and presses with the
current limit: the jaw force is ``force_n_per_a * current``.

**Grasp.** A jaw stopped on the object pressing with a positive current attaches
it rigidly to the tip: a PyBullet fixed constraint at the pose it has relative
to the tip then, so its mass and inertia act on the arm's joints through the
physics, while the controller's model knows only the jaw. While held, the
object collides with nothing (its pairs with the board, the obstacles and the
tool tip are filtered out): carried with its centre at the tool point, a
15 mm object would touch the board on a path at z = 0 and drag on it; the
skill's clearance from an obstacle is the tool tip's, which the planner knows,
not the object's. It collides again once let go.

**Slip** (Coulomb, two fingers): the grip holds while the force it must transmit,
``m |a - g|`` (the object's weight and its inertial force, a its acceleration),
stays within ``2 mu F`` (F the jaw force); beyond, the object slips out. A jaw
that opens past the object's width lets it go. A slipped object leaves the
fingers: the jaw then closes through (a grasp needs the jaw opened wider than
the object again). Released, the object falls onto the board. ``slip_at_s``
injects a slip at a sim time (tests).

**Cost.** An object at rest is a static body: the world does not step it and
Bullet pairs no two static bodies, so an object standing on the board (before
the grasp, and again once it has come to rest after a release: below 1 mm/s
and 0.01 rad/s for 0.2 s) costs the arm's write nothing. At the grasp, and while
it is held or falling, it is a dynamic body at the same pose (a one-link
multibody: a fixed constraint from the arm's link to a maximal-coordinates
rigid body gave NaN joint states in this PyBullet), which costs the write a few
microseconds more (``benchmarks/gripper.py`` measures it).

**Time.** The gripper keeps no thread and costs the arm's write nothing: it
advances itself to the arm's simulated time (the stamp of the arm's latest
sample) whenever it is called (:meth:`~Gripper.command`, :meth:`~Gripper.state`,
:meth:`object_pose`), integrating the jaw period by period since the last call
and checking the grasp and the slip there, with the object's acceleration
differenced between calls. Called at 100 Hz, a grasp or a slip is seen within
10 ms; the object itself is a PyBullet body the arm's step moves (standing on the
board, held, or falling). :attr:`io_blocks` is False: the daemon may call it on
its loop thread.

The sim-only diagnostics :meth:`object_pose` and :attr:`holding` (the ``/sim/object``
channel) must never feed a controller or the pick-and-place decisions, which use
:meth:`~Gripper.state` only, as on the device.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from reflexd.checks import config_or_default
from reflexd.drivers.errors import DeviceError
from reflexd.drivers.gripper import Gripper, GripperLimits, GripperState
from reflexd.drivers.touch.model import GRAVITY_M_S2
from reflexd.sim_backend.arm import SimArm
from reflexd.sim_backend.gripper_config import SimGripperConfig
from reflexd.sim_backend.pybullet_import import load as _load_pybullet

p = _load_pybullet()  # the pybullet module, without its build banner on stdout

__all__ = ["MIN_BODY_KG", "SimGripper"]

#: The least mass of the object's body, kg: PyBullet makes a body of mass 0
#: static, so a payload below this is simulated with it (0.5 % of 20 g).
MIN_BODY_KG = 1e-4
#: A jaw slower than this is not moving, rad/s.
_MOVING_RAD_S = 0.02
#: A released object slower than these for this long is at rest again (made static).
_REST_M_S, _REST_RAD_S, _REST_NS = 1e-3, 1e-2, 200_000_000
# Fields of PyBullet's result tuples (pybullet quickstart guide).
_LINK_WORLD_POSITION = 0
_LINK_WORLD_ORIENTATION = 1


class SimGripper(Gripper):
    """The simulated gripper (module docstring).

    Args:
        config: the gripper's configuration (default :class:`SimGripperConfig()`).
        arm: the simulated arm it is mounted on (opened before this gripper).

    Raises (from ``open``): DeviceError if the arm is not open.
    """

    backend = "sim"
    io_blocks = False

    def __init__(self, config: SimGripperConfig | None = None, *, arm: SimArm) -> None:
        super().__init__()
        if not isinstance(arm, SimArm):
            raise ValueError(f"SimGripper: arm must be a SimArm, got {type(arm).__name__}")
        self.config = config_or_default(config, SimGripperConfig, "SimGripper")
        self._arm = arm
        c = self.config
        self._limits = GripperLimits(0.0, c.closed_rad, c.current_max_a)
        self._dt = 1.0 / arm.config.rate_hz
        self._period_ns = int(round(1e9 / arm.config.rate_hz))
        self._q_obj = c.object_position_rad
        self._mass = max(c.payload_kg, MIN_BODY_KG)
        self._R_bd = arm.config.board_placement.R_device_board.T
        self._t_db = np.asarray(arm.config.board_placement.p_device_board_m, dtype=float)
        self._reset_state()

    def _reset_state(self) -> None:
        self._q, self._v, self._goal, self._limit, self._current = 0.0, 0.0, 0.0, 0.0, 0.0
        self._t_ns = 0
        self._cid = -1
        self._body = self._tip = self._obj = -1
        self._constraint: int | None = None
        self._excluded = False  # slipped out: not between the fingers until the jaw opens past it
        self._v_obj: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._v_obj_ns = 0
        self._dynamic = False
        self._still_since: int | None = None
        #: why the object was last let go ("released", "slipped", ""), sim-only
        self.last_release = ""

    @property
    def limits(self) -> GripperLimits:
        return self._limits

    @property
    def holding(self) -> bool:
        """SIM-ONLY DIAGNOSTIC: the object is attached to the tip (advances the gripper to
        the arm's time first, when open)."""
        if self.is_open:
            self._advance()
        return self._constraint is not None

    # -- lifecycle ---------------------------------------------------------------
    def _open(self) -> None:
        if not self._arm.is_open:
            raise DeviceError(self.name, "the simulated arm it is mounted on is not open "
                                         "(open the arm first)")
        self._reset_state()
        self._cid, self._body, self._tip = self._arm.physics_handles()
        self._t_ns = self._arm.read().stamp_ns
        if self.config.place_object:
            self._place_object()

    def _place_object(self) -> None:
        """The object on the board, centred under the tool point, square to the board (static)."""
        c = self.config
        pl = self._arm.config.board_placement
        tool_board = self._board(self._tool_device())
        centre = np.array([tool_board[0], tool_board[1], c.object_side_m / 2])
        quat = Rotation.from_matrix(pl.R_device_board).as_quat().tolist()
        self._make_body(pl.board_to_device(centre).tolist(), quat, dynamic=False)

    def _make_body(self, pos: list[float], orn: list[float], *, dynamic: bool) -> None:
        """(Re)create the object's body at a pose: dynamic (its mass and inertia) or static."""
        cid, c = self._cid, self.config
        if self._obj >= 0:
            p.removeBody(self._obj, physicsClientId=cid)
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[c.object_side_m / 2] * 3, physicsClientId=cid)
        self._obj = p.createMultiBody(baseMass=self._mass if dynamic else 0.0, baseCollisionShapeIndex=shape,
                                      basePosition=list(pos), baseOrientation=list(orn),
                                      useMaximalCoordinates=not dynamic, physicsClientId=cid)
        if dynamic:
            inertia = self._mass * c.object_side_m ** 2 / 6.0
            p.changeDynamics(self._obj, -1, localInertiaDiagonal=[inertia] * 3, physicsClientId=cid)
        # the tip's ball lies inside the object it holds: that pair never collides
        p.setCollisionFilterPair(self._obj, self._body, -1, self._tip, 0, physicsClientId=cid)
        self._dynamic, self._still_since = dynamic, None

    def _close(self) -> None:
        if self._arm.is_open and self._cid >= 0:
            if self._constraint is not None:
                p.removeConstraint(self._constraint, physicsClientId=self._cid)
            if self._obj >= 0:
                p.removeBody(self._obj, physicsClientId=self._cid)
        self._reset_state()

    # -- gripper -----------------------------------------------------------------
    def _command(self, position_rad: float, current_limit_a: float) -> None:
        self._advance()
        self._goal, self._limit = position_rad, current_limit_a

    def _state(self) -> GripperState:
        self._advance()
        return GripperState(self._t_ns, self._q, self._current, abs(self._v) > _MOVING_RAD_S, 0)

    def _recover(self) -> None:
        """Nothing to recover: the simulated servo has no hardware errors."""

    # -- the simulation ----------------------------------------------------------
    def _advance(self) -> None:
        """The jaw integrated period by period up to the arm's sim time, then the grasp
        and the slip checked (module docstring)."""
        now = self._arm.read().stamp_ns
        n = (now - self._t_ns) // self._period_ns
        if n <= 0:
            return
        self._t_ns += n * self._period_ns
        c, dt = self.config, self._dt
        blocked = self._between_fingers()
        q, v = self._q, 0.0
        for _ in range(n):
            v = min(max(c.gain_per_s * (self._goal - q), -c.speed_rad_s), c.speed_rad_s)
            q_new = q + v * dt
            if blocked and q_new > self._q_obj:
                q_new = max(q, self._q_obj)
            v = (q_new - q) / dt
            if q_new == q:  # at rest: nothing changes in the periods left
                break
            q = q_new
        self._q, self._v = q, v
        self._current = min(max(c.current_gain_a_per_rad * (self._goal - q), -self._limit), self._limit)
        if self._obj < 0:
            return
        if self._constraint is None:
            if (blocked and q >= self._q_obj and self._current > 0.0):
                self._attach()
            elif self._dynamic:
                self._settle()
        else:
            self._check_grip()
        if self._excluded and q < self._q_obj - 0.05:
            self._excluded = False

    def _between_fingers(self) -> bool:
        """The object is in the jaw: held, or not slipped out, with its centre within
        ``capture_m`` of the tool point and the jaw open wider than it."""
        if self._obj < 0 or self._excluded:
            return False
        if self._constraint is not None:
            return True
        if self._q > self._q_obj + 1e-9:
            return False
        pos, _ = p.getBasePositionAndOrientation(self._obj, physicsClientId=self._cid)
        return math.dist(pos, self._tool_device()) <= self.config.capture_m

    def _settle(self) -> None:
        """A let-go object at rest for long enough becomes static again (module docstring)."""
        v, w = p.getBaseVelocity(self._obj, physicsClientId=self._cid)
        if math.hypot(*v) > _REST_M_S or math.hypot(*w) > _REST_RAD_S:
            self._still_since = None
        elif self._still_since is None:
            self._still_since = self._t_ns
        elif self._t_ns - self._still_since >= _REST_NS:
            pos, orn = p.getBasePositionAndOrientation(self._obj, physicsClientId=self._cid)
            self._make_body(list(pos), list(orn), dynamic=False)

    def _attach(self) -> None:
        cid = self._cid
        if not self._dynamic:
            pos, orn = p.getBasePositionAndOrientation(self._obj, physicsClientId=cid)
            self._make_body(list(pos), list(orn), dynamic=True)
        tip = p.getLinkState(self._body, self._tip, computeForwardKinematics=1, physicsClientId=cid)
        tip_pos, tip_orn = tip[_LINK_WORLD_POSITION], tip[_LINK_WORLD_ORIENTATION]
        obj_pos, obj_orn = p.getBasePositionAndOrientation(self._obj, physicsClientId=cid)
        inv_pos, inv_orn = p.invertTransform(tip_pos, tip_orn)
        rel_pos, rel_orn = p.multiplyTransforms(inv_pos, inv_orn, obj_pos, obj_orn)
        self._constraint = p.createConstraint(
            self._body, self._tip, self._obj, -1, p.JOINT_FIXED, [0.0, 0.0, 0.0], rel_pos, [0.0, 0.0, 0.0],
            parentFrameOrientation=rel_orn, physicsClientId=cid)
        p.changeConstraint(self._constraint, maxForce=100.0, physicsClientId=cid)
        self._collide(False)
        self._v_obj = tuple(p.getBaseVelocity(self._obj, physicsClientId=cid)[0])  # type: ignore[assignment]
        self._v_obj_ns = self._t_ns

    def _check_grip(self) -> None:
        """Let go when the jaw opened past the object, the grip cannot carry the load, or
        the injected slip's time has come."""
        c = self.config
        if self._q < self._q_obj - 1e-6:
            self._detach("released")
            return
        if c.slip_at_s is not None and self._t_ns >= c.slip_at_s * 1e9:
            self._detach("slipped")
            return
        v = p.getBaseVelocity(self._obj, physicsClientId=self._cid)[0]
        dt = (self._t_ns - self._v_obj_ns) * 1e-9
        if dt <= 0.0:
            return
        a = [(v[i] - self._v_obj[i]) / dt for i in range(3)]
        self._v_obj, self._v_obj_ns = tuple(v), self._t_ns  # type: ignore[assignment]
        a[1] += GRAVITY_M_S2  # a - g, with g = (0, -9.81, 0) in the device frame (y up)
        load = self._mass * math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        grip = c.force_n_per_a * max(self._current, 0.0)
        if load > 2.0 * c.friction_mu * grip:
            self._detach("slipped")

    def _detach(self, why: str) -> None:
        assert self._constraint is not None
        p.removeConstraint(self._constraint, physicsClientId=self._cid)
        self._constraint = None
        self._collide(True)
        self.last_release = why
        if why == "slipped":
            self._excluded = True

    def _collide(self, on: bool) -> None:
        """The object's collision pairs with every other body (the arm's tip pair stays off)."""
        cid = self._cid
        for i in range(p.getNumBodies(physicsClientId=cid)):
            uid = p.getBodyUniqueId(i, physicsClientId=cid)
            if uid not in (self._obj, self._body):
                p.setCollisionFilterPair(self._obj, uid, -1, -1, int(on), physicsClientId=cid)

    def _tool_device(self) -> tuple[float, float, float]:
        """The true tool point in the device (world) frame, m."""
        s = p.getLinkState(self._body, self._tip, computeForwardKinematics=1, physicsClientId=self._cid)
        return tuple(s[_LINK_WORLD_POSITION])  # type: ignore[return-value]

    def _board(self, p_device: tuple[float, float, float] | np.ndarray) -> np.ndarray:
        return self._R_bd @ (np.asarray(p_device, dtype=float) - self._t_db)

    # -- sim-only diagnostics ----------------------------------------------------
    def object_pose(self) -> tuple[np.ndarray, np.ndarray] | None:
        """SIM-ONLY DIAGNOSTIC: the object's centre in the board frame (3,), m, and its
        orientation in the board frame as a quaternion (x, y, z, w); None without an
        object. Advances the gripper to the arm's time first."""
        self._check_open("object_pose()")
        if self._obj < 0:
            return None
        self._advance()
        pos, orn = p.getBasePositionAndOrientation(self._obj, physicsClientId=self._cid)
        r = Rotation.from_matrix(self._R_bd) * Rotation.from_quat(orn)
        return self._board(pos), r.as_quat()
