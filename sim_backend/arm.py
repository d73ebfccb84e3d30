"""The simulated Touch arm: PyBullet physics behind the :class:`~reflexd.drivers.arm.Arm` interface.

``SimArm`` (backend ``"sim"``) simulates the packaged URDF of
:mod:`reflexd.drivers.touch.model` in its own PyBullet client (``DIRECT``
mode; every call passes ``physicsClientId``, so several instances live in one
process without interfering). The simulation offers nothing the device does
not: :meth:`SimArm.read` returns the *measured* state (noise and encoder
quantisation applied to the measurement only) and :attr:`SimArm.model` is the
*nominal* model, whatever plant error the configuration injects. The two
sim-only diagnostics, :meth:`SimArm.contact_force_n` and
:meth:`SimArm.true_joint_state`, exist for tests and benchmarks and must never
feed a controller.

Lifecycle: construct (validates, no I/O) → :meth:`~Arm.open` (connect, load,
place the arm at ``q0_rad`` at rest) → alternate :meth:`~Arm.read` and
:meth:`~Arm.write` → :meth:`~Arm.close` (disconnect; safe twice; reopening
starts afresh at ``q0_rad``). Not thread-safe: one control loop drives one
instance.

Time: the simulation advances only in :meth:`~Arm.write`, by exactly one
period (one ``stepSimulation`` with time step ``1 / rate_hz``): the command
holds for one tick, as on the device. ``read`` is cheap and returns the sample
taken at the end of the last step (or at ``open``), stamped with the sim time
``k · period`` in ns; calling it twice between writes returns the same sample.

What ``write`` does, in order:

1. **Saturation.** The base class has refused non-finite and out-of-limit
   commands (and stepped with zero torque instead); the command is also
   clipped to the limits, as the device's amplifiers would, which cannot
   change an accepted command.
2. **Friction** in the device joints (the motors drive q1, q2 and the
   absolute q3 through capstans), from the *true* joint velocity:
   ``−s (b q̇ + F_c tanh(q̇ / w))``. The step is explicit (the torque is
   computed at the start of the step), so the smoothing width ``w`` must
   satisfy ``dt · λmax(M⁻¹) · s (b + F_c / w) < 1``: λmax(M⁻¹) reaches about
   9.1e3 kg⁻¹ m⁻² on this arm (yaw, arm folded), so at 1 kHz with
   F_c = 2e-3 N m the width must exceed about 0.02 rad/s. The default
   0.05 rad/s keeps the factor at 0.37 (0.73 at ``friction_scale=2``); a
   1e-3 rad/s width would turn the Coulomb term into a relay that chatters at
   rest by about ±F_c · dt / M.
3. **Push**: a constant force (board frame) at the tool tip, in world
   coordinates, while the sim time is inside its window.
   **Hand** (``config.hand``, a :class:`~reflexd.sim_backend.demonstrator.hand.SimHand`):
   the simulated operator's finger in the handle, a force at the tool tip
   from :meth:`SimHand.force_board_n` for the *true* tip position and
   velocity at the start of the step and the sim time at its end (where the
   hand aims when the next sample is taken); it adds to the push. The
   sample's ``buttons`` are the hand's at the sample time (0 without a
   hand). The hand is part of the plant: a controller or recorder sees it
   only through :meth:`~Arm.read`, as a person at the device.
4. Device torques → serial torques ``Tᵀ tau`` (touch_inertia), TORQUE_CONTROL,
   one ``stepSimulation``, then the new sample.

PyBullet conventions that matter here (each one checked by a test):
the URDF must be loaded with ``URDF_USE_INERTIA_FROM_FILE`` (otherwise the
inertias are recomputed from the collision shapes, about 1e-8 kg m² here);
PyBullet's default link damping (0.04 linear and angular) is set to 0, so a
step is exactly a semi-implicit Euler step of the model's forward dynamics;
the default velocity motors are disabled (VELOCITY_CONTROL, force 0) before
torque control; applied torques and forces last one step and are re-applied
on every write. The URDF keeps its joint limits, which PyBullet enforces as
hard stops (the device has mechanical stops; their exact angles are
unverified).

Environment: the board is a static 1 cm slab under the board frame's
z = 0 (placed with the configured :class:`BoardPlacement`); each obstacle is
one static 2 cm × 2 cm box from z = 0 to its height. They are static rigid
bodies (``useMaximalCoordinates``), which the dynamics world skips, rather than
zero-link multibodies, which it steps like the arm: about 1 us less a step
with the board and two cubes (of about 7 us), for contact results equal to
within 1e-16 m on ``benchmarks/control.py``'s contact run (the free runs are
unchanged bit for bit). Only the tip collides: a ball of
:data:`~reflexd.drivers.touch.inertia.TIP_RADIUS_M` (3 mm) centred on the tool
point, so the tool point stops 3 mm short of a surface. The arm's other links
have no collision shape and Bullet never pairs two static bodies, so the tip
against the board and against each box are the only collision pairs there
are: there is nothing to filter.

Cost (``benchmarks/simstep.py``): a write is the boundary check, the motor
command, one ``stepSimulation`` and the joint-state read (three PyBullet
calls, most of its time), plus the sensor model and the sample; the per-step
Python works in plain floats with the same IEEE operations as the array
expressions (samples equal bit for bit) and builds the sample with
:meth:`~reflexd.drivers.types.ArmState.trusted`. Where the extension
``reflexd.sim_backend._csim`` is built (``sim_backend/csim.c``; the Python code
otherwise, or with ``REFLEXD_KERNELS=python``), the saturation, the friction,
the three PyBullet calls (through the same Python functions, with the same
arguments) and the state read are one compiled call, the Python code's bits;
with an ideal sensor and no hand, so is the whole write outside a push: the
boundary check's acceptance test (check_torque's comparisons; a command it
does not accept goes to the Python check, which refuses it as for any arm),
the step and the sample (``SimArm.write``).
"""

from __future__ import annotations

import math
from importlib.resources import as_file

import numpy as np
from scipy.spatial.transform import Rotation

from reflexd import compiled
from reflexd.checks import config_or_default
from reflexd.drivers.arm import TAU_TOLERANCE
from reflexd.drivers.errors import DeviceError, NotOpen
from reflexd.drivers.touch.inertia import urdf_resource
from reflexd.drivers.touch.model import GRAVITY_M_S2
from reflexd.drivers.touch.model_arm import TouchModelArm
from reflexd.drivers.types import ARM_STATE_FIELDS, ArmState, Obstacle, TimeBase
from reflexd.sim_backend.arm_config import SimArmConfig
from reflexd.sim_backend.pybullet_import import load as _load_pybullet

p = _load_pybullet()  # the pybullet module, without its build banner on stdout
#: the compiled write (``sim_backend/csim.c``), or None (then the Python float code)
_CSIM = compiled.load("reflexd.sim_backend._csim")

__all__ = ["SimArm"]

#: Side of the paper's obstacle cubes, m.
_CUBE_M = 0.02
#: Thickness of the simulated board, m.
_BOARD_THICKNESS_M = 0.01
#: Board size (the paper's 21 cm × 13 cm), m.
_BOARD_SIZE_M = (0.21, 0.13)

# Fields of PyBullet's result tuples used here (pybullet quickstart guide).
_JOINT_INFO_NAME = 1
_JOINT_STATE_POSITION = 0
_JOINT_STATE_VELOCITY = 1
_DYNAMICS_MASS = 0
_DYNAMICS_LOCAL_INERTIA = 2
_CONTACT_NORMAL_FORCE = 9

_ARM_JOINTS = ("yaw", "shoulder", "elbow")
_TIP_JOINT = "tip"


def _round_half_even(x: float) -> float:
    """``np.round(x)`` of one float: to the nearest integer, halves to even, the sign
    kept (``-0.3`` gives ``-0.0``, as numpy's, where ``round`` alone gives ``0``); an
    infinity or NaN is returned unchanged, as numpy returns it."""
    if not math.isfinite(x):
        return x
    return math.copysign(round(x), x)


def _signed_permutation(R: list[list[float]]) -> tuple[tuple[int, float], ...] | None:
    """``((column, sign), ...)`` of each row of a rotation whose rows each hold one ±1 and
    two zeros (an axis map), or None for any other rotation."""
    out = []
    for row in R:
        nz = [(j, v) for j, v in enumerate(row) if v != 0.0]
        if len(nz) != 1 or abs(nz[0][1]) != 1.0:
            return None
        out.append(nz[0])
    return tuple(out)


class SimArm(TouchModelArm):
    """The simulated Touch (module docstring).

    Args:
        config: the simulation's configuration (default :class:`SimArmConfig()`).

    Raises (from ``open``): :class:`~reflexd.drivers.errors.DeviceError` if
    PyBullet cannot connect or load the URDF. ``read``/``write`` outside the
    lifecycle raise :class:`~reflexd.drivers.errors.NotOpen`; a refused
    command raises :class:`~reflexd.drivers.errors.CommandRejected` after a
    step with zero torque.
    """

    backend = "sim"
    #: stamps on the simulated time, one period a write; read samples on demand
    time_base = TimeBase.SIMULATED
    #: a write steps the physics at once: its effect is in the next sample read
    command_delay_ticks = 0

    def __init__(self, config: SimArmConfig | None = None) -> None:
        cfg = config_or_default(config, SimArmConfig, "SimArm")
        # The model is the nominal one: the controller must not see the plant error.
        super().__init__(cfg.board_placement, cfg.gripper, cfg.rate_hz)
        self.config = cfg
        self._q0 = cfg.initial_q_rad()
        self._tau_max = self._model.limits.tau_max_nm.tolist()
        s = cfg.friction_scale
        self._fric_b = [s * b for b in cfg.friction_viscous_nm_s_rad]
        self._fric_c = [s * c for c in cfg.friction_coulomb_nm]
        self._fric_w = cfg.friction_tanh_width_rad_s
        self._vel_alpha = (1.0 if cfg.velocity_filter_hz is None else
                           1.0 - math.exp(-2.0 * math.pi * cfg.velocity_filter_hz / cfg.rate_hz))
        self._qd_meas = [0.0, 0.0, 0.0]
        self._rate_hz = cfg.rate_hz
        self._ideal_sensor = cfg.sensor_noise_rad == 0.0 and cfg.encoder_resolution_rad == 0.0
        self._push_dev_n = (None if cfg.push is None else
                            (cfg.board_placement.R_device_board @ np.array(cfg.push.force_board_n)).tolist())
        self._push_steps = (0, 0) if cfg.push is None else cfg.push.window_steps(cfg.rate_hz)
        self._hand = cfg.hand
        self._R_device_board = cfg.board_placement.R_device_board
        self._R_db = self._R_device_board.tolist()
        self._R_perm = _signed_permutation(self._R_db)
        self._t_db = [float(x) for x in cfg.board_placement.p_device_board_m]
        self._cid: int | None = None
        self._body = -1
        self._joints: list[int] = []
        self._tip = -1
        self._step = 0
        self._rng = np.random.default_rng(cfg.seed)
        self._q_true = [0.0, 0.0, 0.0]
        self._qd_true = [0.0, 0.0, 0.0]
        self._q_meas = [0.0, 0.0, 0.0]
        self._p_true: list[float] | None = None  # the true tool point of the sample, if known
        self._state: ArmState | None = None
        self._cstep = None  # the compiled write of the open simulation (None: the Python code)
        # ... and its whole write with the sample, for an ideal sensor and no hand (else None)
        self._cwrite = None

    # -- lifecycle hooks -------------------------------------------------------
    def _open(self) -> None:
        cid = p.connect(p.DIRECT)
        if cid < 0:
            raise DeviceError(self.name, "PyBullet could not connect (DIRECT)")
        try:
            self._setup(cid)
        except p.error as e:
            p.disconnect(physicsClientId=cid)
            raise DeviceError(self.name, f"PyBullet setup failed: {e}") from e
        except BaseException:
            p.disconnect(physicsClientId=cid)
            raise
        self._cid = cid
        self._arm_compiled_write(cid)

    def _arm_compiled_write(self, cid: int) -> None:
        """The compiled write of the simulation just opened (``sim_backend/csim.c``), armed
        only once the open has succeeded: :meth:`write` takes it without the lifecycle
        check, so a failed open must leave none behind (:meth:`_close` drops it too)."""
        if _CSIM is None:
            return
        self._cstep = _CSIM.Stepper(
            p.setJointMotorControlArray, p.stepSimulation, p.getJointStates, self._body, self._joints,
            p.TORQUE_CONTROL, cid, self._tau_max, self._fric_b, self._fric_c, self._fric_w)
        if self._ideal_sensor and self._hand is None:
            # the sample as ArmState.trusted makes it: a bare instance, its slots set
            self._cstep.enable_sample(ArmState, [ArmState.__dict__[n] for n in ARM_STATE_FIELDS],
                                      self._model.sample_constants(), TAU_TOLERANCE, self._rate_hz)
            self._cwrite = self._cstep.write

    def _setup(self, cid: int) -> None:
        cfg = self.config
        p.setPhysicsEngineParameter(fixedTimeStep=self._period_s, numSubSteps=0, physicsClientId=cid)
        p.setGravity(0.0, -GRAVITY_M_S2, 0.0, physicsClientId=cid)
        with as_file(urdf_resource(cfg.gripper)) as path:
            body = p.loadURDF(str(path), basePosition=(0.0, 0.0, 0.0), useFixedBase=True,
                              flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        names = {p.getJointInfo(body, j, physicsClientId=cid)[_JOINT_INFO_NAME].decode(): j
                 for j in range(p.getNumJoints(body, physicsClientId=cid))}
        missing = [n for n in (*_ARM_JOINTS, _TIP_JOINT) if n not in names]
        if missing:
            raise DeviceError(self.name, f"the URDF lacks the joints {missing}")
        joints = [names[n] for n in _ARM_JOINTS]
        tip = names[_TIP_JOINT]
        # No hidden damping: a step is then exactly the rigid-body model's.
        p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=cid)
        for link in range(p.getNumJoints(body, physicsClientId=cid)):
            info = p.getDynamicsInfo(body, link, physicsClientId=cid)
            mass = info[_DYNAMICS_MASS]
            kw = {}
            if mass > 0:
                # The plant error lives here only; the reported model stays nominal.
                kw = dict(mass=mass * cfg.mass_scale,
                          localInertiaDiagonal=[i * cfg.inertia_scale
                                                for i in info[_DYNAMICS_LOCAL_INERTIA]])
            p.changeDynamics(body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                             physicsClientId=cid, **kw)
        # Free the joints from PyBullet's default velocity motors.
        p.setJointMotorControlArray(body, joints, p.VELOCITY_CONTROL, forces=[0.0, 0.0, 0.0],
                                    physicsClientId=cid)
        q0s = self._q0.tolist()
        q0s[2] -= q0s[1]  # serial elbow
        for j, q in zip(joints, q0s, strict=True):
            p.resetJointState(body, j, q, 0.0, physicsClientId=cid)
        self._add_environment(cid)
        self._body, self._joints, self._tip = body, joints, tip
        self._step = 0
        self._rng = np.random.default_rng(cfg.seed)
        self._sample(cid, first=True)

    def _add_environment(self, cid: int) -> None:
        """The board slab and the obstacle boxes, static, in the device (= world) frame."""
        pl = self.config.board_placement
        quat = Rotation.from_matrix(pl.R_device_board).as_quat().tolist()  # (x, y, z, w) as PyBullet

        def box(center_board_m: np.ndarray, half_board_m: tuple[float, float, float]) -> None:
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half_board_m, physicsClientId=cid)
            p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape,
                              basePosition=pl.board_to_device(center_board_m).tolist(),
                              baseOrientation=quat, useMaximalCoordinates=True, physicsClientId=cid)

        w, d = _BOARD_SIZE_M
        box(np.array([w / 2, d / 2, -_BOARD_THICKNESS_M / 2]), (w / 2, d / 2, _BOARD_THICKNESS_M / 2))
        for x, y, h in self.config.obstacles_board_m:
            ob = Obstacle(np.array([x, y]), h, _CUBE_M)
            box(0.5 * (ob.box_min_m + ob.box_max_m), (_CUBE_M / 2, _CUBE_M / 2, h / 2))

    def _close(self) -> None:
        cid, self._cid = self._cid, None
        self._state = None
        self._cstep = self._cwrite = None
        if cid is not None and p.isConnected(physicsClientId=cid):
            p.disconnect(physicsClientId=cid)

    def _read(self) -> ArmState:
        assert self._state is not None
        return self._state

    def write(self, tau_nm: np.ndarray) -> None:
        """Command joint torques (3,), N m, for the next period (:meth:`Arm.write`).

        With the compiled write armed (an ideal sensor, no hand) and no push acting,
        one compiled call does the boundary check's acceptance test, the step and
        the sample (``sim_backend/csim.c``: the same comparisons and the same bits).
        A command it does not accept goes through :meth:`Arm.write` untouched, which
        refuses it as for every arm (zero torque, CommandRejected) or takes it.
        """
        cwrite = self._cwrite
        if cwrite is not None and not self._push_steps[0] <= self._step < self._push_steps[1]:
            out = cwrite(tau_nm, self._qd_true, self._step + 1)
            if out is not None:
                self._state, self._q_true, self._qd_true, self._p_true = out
                self._step += 1
                return
        super().write(tau_nm)

    def _write(self, tau_nm: np.ndarray) -> None:
        cid = self._cid
        assert cid is not None
        if self._hand is not None or self._push_steps[0] <= self._step < self._push_steps[1]:
            # an external force set before the step, like the motor command: their order is the
            # step's business, not the arm's (both act during it)
            self._apply_tip_force(cid)
        cstep = self._cstep
        if cstep is not None:
            # the same saturation, friction, calls and state read in one compiled call (csim.c)
            q_true, qd_true = cstep.step(tau_nm, self._qd_true)
        else:
            q_true, qd_true = self._step_python(cid, tau_nm)
        self._step += 1
        self._take_sample(q_true, qd_true)

    def _step_python(self, cid: int, tau_nm: np.ndarray) -> tuple[list[float], list[float]]:
        """Saturation, friction, the motor command, one step and the joint-state read:
        the true (q, qd) after the step, device joints, three floats each."""
        t1, t2, t3 = tau_nm.tolist()
        m1, m2, m3 = self._tau_max
        # The amplifiers saturate. An accepted command is within the limits up to
        # the boundary check's 1e-12 relative tolerance, which the clamp removes.
        if not (-m1 <= t1 <= m1 and -m2 <= t2 <= m2 and -m3 <= t3 <= m3):
            t1, t2, t3 = min(max(t1, -m1), m1), min(max(t2, -m2), m2), min(max(t3, -m3), m3)
        w1, w2, w3 = self._qd_true
        b, c, w = self._fric_b, self._fric_c, self._fric_w
        t1 -= b[0] * w1 + c[0] * math.tanh(w1 / w)
        t2 -= b[1] * w2 + c[1] * math.tanh(w2 / w)
        t3 -= b[2] * w3 + c[2] * math.tanh(w3 / w)
        # Device torques -> serial (URDF) joint torques: tau_serial = T^T tau_dev.
        p.setJointMotorControlArray(self._body, self._joints, p.TORQUE_CONTROL,
                                    forces=[t1, t2 + t3, t3], physicsClientId=cid)
        p.stepSimulation(cid)
        return self._joint_states(cid)

    def _apply_tip_force(self, cid: int) -> None:
        """The push (inside its window) plus the hand's force, at the true tip, for this step.

        Called only when one of them acts: an external force costs a PyBullet
        call and the kinematics of the tip, and lasts one step.
        """
        q_true = np.array(self._q_true)
        # with an ideal sensor the sample's tool point is the true one (fk of the same array)
        p_board = self._p_true if self._p_true is not None else self._model.fk(q_true).tolist()
        force = (self._push_dev_n if self._push_steps[0] <= self._step < self._push_steps[1]
                 else [0.0, 0.0, 0.0])
        if self._hand is not None:
            # J @ qd stays numpy's (its BLAS may fuse the multiply-adds); the rest in floats
            v_board = (self._model.jacobian(q_true) @ np.array(self._qd_true)).tolist()
            f_hand = self._board_to_device_vector(self._hand.force_board_n(
                (self._step + 1) * self._period_s, p_board, v_board).tolist())
            force = [force[0] + f_hand[0], force[1] + f_hand[1], force[2] + f_hand[2]]
        p.applyExternalForce(self._body, self._tip, force, self._tip_device(p_board),
                             p.WORLD_FRAME, cid)

    def _board_to_device_vector(self, v_board: list[float]) -> list[float]:
        """``R_device_board @ v`` of one vector, in plain floats, when R is a signed
        permutation (the fixed axis map): each component is ``±v_j``, the one product
        of the row that is not with a zero, so it equals the array product (whose other
        two terms add zeros) for finite vectors, up to the sign of a zero component,
        which no force on the tip can tell. numpy's product for any other rotation."""
        if self._R_perm is None:
            return (self._R_device_board @ np.array(v_board)).tolist()
        return [s * v_board[j] for j, s in self._R_perm]

    def _tip_device(self, p_board: list[float]) -> list[float]:
        """``BoardPlacement.board_to_device`` of one point, in plain floats.

        The rotation is the fixed axis map (a signed permutation): every product
        is exact and two of each row's three are zero, so in any order of
        summation the result is the array expression's bit for bit.
        """
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._R_db
        t0, t1, t2 = self._t_db
        b0, b1, b2 = p_board
        return [r00 * b0 + r01 * b1 + r02 * b2 + t0,
                r10 * b0 + r11 * b1 + r12 * b2 + t1,
                r20 * b0 + r21 * b1 + r22 * b2 + t2]

    def _sample(self, cid: int, first: bool = False) -> None:
        """Read the true joint state after a step and take the measurement.

        Plain floats throughout (the same IEEE operations, in the same order, as
        the equivalent numpy expressions, so the samples are those of the array
        arithmetic bit for bit), and the sample built with
        :meth:`ArmState.trusted`: its arrays are (3,) float64 and its stamp an
        int by construction.
        """
        q_true, qd_true = self._joint_states(cid)
        self._take_sample(q_true, qd_true, first)

    def _joint_states(self, cid: int) -> tuple[list[float], list[float]]:
        """The true (q, qd) of the device joints (the serial elbow made absolute)."""
        s1, s2, s3 = p.getJointStates(self._body, self._joints, cid)
        q2, v2 = s2[_JOINT_STATE_POSITION], s2[_JOINT_STATE_VELOCITY]
        return ([s1[_JOINT_STATE_POSITION], q2, q2 + s3[_JOINT_STATE_POSITION]],
                [s1[_JOINT_STATE_VELOCITY], v2, v2 + s3[_JOINT_STATE_VELOCITY]])

    def _take_sample(self, q_true: list[float], qd_true: list[float], first: bool = False) -> None:
        """The measurement of the true state (q_true, qd_true) and the sample made of it."""
        self._q_true, self._qd_true = q_true, qd_true
        if self._ideal_sensor:
            q_meas, qd_meas = q_true, qd_true
        else:
            q_meas, qd_meas = self._measure(q_true, first)
        step = self._step
        stamp_ns = int(round(step * 1e9 / self._rate_hz))
        buttons = 0 if self._hand is None else self._hand.buttons(step * self._period_s)
        # the sample's four arrays and its tool point fk(q) in one call (TouchModel.sample_arrays)
        q, qd, gimbal, p_board = self._model.sample_arrays(q_meas, qd_meas)
        self._p_true = p_board.tolist() if self._ideal_sensor else None
        self._state = ArmState.trusted(stamp_ns, q, qd, gimbal, buttons, p_board)

    def _measure(self, q_true: list[float], first: bool) -> tuple[list[float], list[float]]:
        """The non-ideal sensor: noise, encoder quantisation, differentiated velocity.

        Returns the measured (q, qd), three floats each. Per element, the same
        operations as ``q + noise · n``, ``np.round(q / res) · res``,
        ``(q − q_prev) / dt`` and the filter, so the values equal the array
        arithmetic's bit for bit (the rounding keeps numpy's signed zero).
        """
        cfg = self.config
        q = q_true
        if cfg.sensor_noise_rad > 0:
            sd = cfg.sensor_noise_rad
            n1, n2, n3 = self._rng.standard_normal(3).tolist()
            q = [q[0] + sd * n1, q[1] + sd * n2, q[2] + sd * n3]
        res = cfg.encoder_resolution_rad
        if res > 0:
            q = [_round_half_even(x / res) * res for x in q]
        # The arm starts at rest; afterwards the driver differentiates its
        # encoders, optionally through the device's velocity filter.
        if first:
            qd = [0.0, 0.0, 0.0]
        else:
            dt, prev = self._period_s, self._q_meas
            qd = [(q[0] - prev[0]) / dt, (q[1] - prev[1]) / dt, (q[2] - prev[2]) / dt]
            a = self._vel_alpha
            if a < 1.0:
                f = self._qd_meas
                qd = [f[0] + a * (qd[0] - f[0]), f[1] + a * (qd[1] - f[1]), f[2] + a * (qd[2] - f[2])]
        self._q_meas, self._qd_meas = q, qd
        return q, qd

    # -- sim-only diagnostics (never for a controller) ---------------------------
    def contact_force_n(self) -> float:
        """SIM-ONLY DIAGNOSTIC: sum of the contact normal forces on the tip in the last step, N.

        Covers the board and the obstacles. Raises NotOpen outside the lifecycle.
        """
        cid = self._require_open()
        points = p.getContactPoints(bodyA=self._body, linkIndexA=self._tip, physicsClientId=cid)
        return float(sum(pt[_CONTACT_NORMAL_FORCE] for pt in points))

    def true_joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """SIM-ONLY DIAGNOSTIC: the exact (q_rad, qd_rad_s) (3,) each, device convention,
        without measurement noise or quantisation. Raises NotOpen outside the lifecycle."""
        self._require_open()
        return np.array(self._q_true), np.array(self._qd_true)

    def physics_handles(self) -> tuple[int, int, int]:
        """SIM-ONLY: ``(physics client id, arm body id, tip link index)`` of the open
        simulation, for a simulated device mounted on the arm
        (:class:`~reflexd.sim_backend.gripper.SimGripper`). Raises NotOpen outside
        the lifecycle."""
        return self._require_open(), self._body, self._tip

    def _require_open(self) -> int:
        if self._cid is None or not self.is_open:
            raise NotOpen(self.name, "diagnostic used before open() or after close()")
        return self._cid
