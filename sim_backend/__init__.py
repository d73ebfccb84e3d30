"""Simulated devices: the Touch arm in PyBullet, the MYO armband, the human demonstrator.

The simulated devices implement the :mod:`reflexd.drivers` interfaces (backend
``"sim"``), so the daemon runs on them as on the hardware. Only ``arm`` and
``gripper`` import pybullet; importing this package does not (each name's module is
imported on first use).

Modules:

* ``arm`` -- the simulated Touch arm: PyBullet physics behind the
  :class:`~reflexd.drivers.arm.Arm` interface (:class:`SimArm`).
* ``arm_config`` -- its configuration (:class:`SimArmConfig`, :class:`SimPush`).
* ``gripper`` -- the simulated gripper on the arm's tip, with an object to
  pick (:class:`SimGripper`).
* ``gripper_config`` -- its configuration (:class:`SimGripperConfig`).
* ``pybullet_import`` -- the ``pybullet`` module for ``arm`` and ``gripper``,
  imported without the build banner it prints on stdout.
* ``emg`` -- the simulated armband: raw EMG as the host receives it over BLE
  (:class:`SimEmg`).
* ``emg_config`` -- its configuration (:class:`SimEmgConfig`).
* ``demonstrator`` -- the simulated human demonstrator: synthetic, seeded
  demonstrations and the hand that plays them.
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.sim_backend.arm": ("SimArm",),
    "reflexd.sim_backend.arm_config": ("DEFAULT_START_BOARD_M", "SimArmConfig", "SimPush"),
    "reflexd.sim_backend.gripper": ("SimGripper",),
    "reflexd.sim_backend.gripper_config": ("SimGripperConfig",),
    "reflexd.sim_backend.emg": ("SimEmg",),
    "reflexd.sim_backend.emg_config": ("SimEmgConfig",),
})
