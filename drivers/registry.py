"""Backends by name, imported lazily (as python-can chooses ``interface=``).

``arm_backend("sim")`` returns the class; nothing is imported until a backend
is asked for, so importing reflexd imports no PyBullet and no vendor SDK. An
unknown name lists the valid ones; a backend whose library is missing raises
:class:`~reflexd.drivers.errors.BackendUnavailable` chained to the ImportError.
"""

from __future__ import annotations

import importlib

from reflexd.drivers.errors import BackendUnavailable

__all__ = [
    "ACTUATOR_BACKENDS",
    "ARM_BACKENDS",
    "EMG_BACKENDS",
    "GRIPPER_BACKENDS",
    "actuator_backend",
    "arm_backend",
    "emg_backend",
    "gripper_backend",
]

#: name -> "module:Class"
ARM_BACKENDS: dict[str, str] = {
    "sim": "reflexd.sim_backend.arm:SimArm",
    "touch": "reflexd.drivers.touch.arm:TouchArm",
}
EMG_BACKENDS: dict[str, str] = {
    "sim": "reflexd.sim_backend.emg:SimEmg",
    "myo": "reflexd.drivers.myo.emg:MyoEmg",
}

#: the small actuators of a desk robot: a gripper servo and a joint actuator
GRIPPER_BACKENDS: dict[str, str] = {
    "dynamixel": "reflexd.drivers.dynamixel.gripper:DynamixelGripper",
}
ACTUATOR_BACKENDS: dict[str, str] = {
    "mitcan": "reflexd.drivers.mitcan.actuator:MitCanActuator",
}


def _load(kind: str, table: dict[str, str], name: str) -> type:
    if name not in table:
        raise ValueError(f"unknown {kind} backend {name!r}; valid: {', '.join(sorted(table))}")
    module, _, cls = table[name].partition(":")
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise BackendUnavailable(f"{kind} backend {name!r} is unavailable: {e}") from e
    return getattr(mod, cls)


def arm_backend(name: str) -> type:
    """The Arm class registered as ``name``."""
    return _load("arm", ARM_BACKENDS, name)


def emg_backend(name: str) -> type:
    """The Emg class registered as ``name``."""
    return _load("emg", EMG_BACKENDS, name)


def gripper_backend(name: str) -> type:
    """The Gripper class registered as ``name``."""
    return _load("gripper", GRIPPER_BACKENDS, name)


def actuator_backend(name: str) -> type:
    """The JointActuator class registered as ``name``."""
    return _load("actuator", ACTUATOR_BACKENDS, name)
