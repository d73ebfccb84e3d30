"""The device backends a run is composed of, by the names the configuration uses.

One table per kind maps a name (``run.arm = "sim"``) to ``"module:Class"``;
:func:`arm_backend`, :func:`emg_backend`, :func:`gripper_backend` and
:func:`actuator_backend` return the class. Nothing is imported until a backend
is asked for, so importing reflexd imports no PyBullet, bleak, python-can,
pyserial nor vendor library; what a backend can do is asked of the backend
itself (its interface's capabilities), never of its name.

Errors: an unknown name raises ValueError listing the valid ones; a backend
whose library is missing raises
:class:`~reflexd.drivers.errors.BackendUnavailable` chained to the
ImportError.

The replay backends (:mod:`reflexd.drivers.replay`) are not named here: they
are built from a run log's tracks, not chosen by a configured name.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping

from reflexd.drivers.actuator import JointActuator
from reflexd.drivers.arm import Arm
from reflexd.drivers.emg import Emg
from reflexd.drivers.errors import BackendUnavailable
from reflexd.drivers.gripper import Gripper
from reflexd.drivers.types import TimeBase

__all__ = [
    "ACTUATOR_BACKENDS",
    "ARM_BACKENDS",
    "EMG_BACKENDS",
    "GRIPPER_BACKENDS",
    "actuator_backend",
    "arm_backend",
    "arm_runs_in_real_time",
    "backend_names",
    "emg_backend",
    "gripper_backend",
]

#: arm backends: name -> "module:Class" of an Arm
ARM_BACKENDS: dict[str, str] = {
    "sim": "reflexd.sim_backend.arm:SimArm",
    "touch": "reflexd.drivers.touch.arm:TouchArm",
}
#: EMG backends: name -> "module:Class" of an Emg
EMG_BACKENDS: dict[str, str] = {
    "sim": "reflexd.sim_backend.emg:SimEmg",
    "myo": "reflexd.drivers.myo.emg:MyoEmg",
}
#: the small actuators of a desk robot: a gripper servo and a joint actuator
GRIPPER_BACKENDS: dict[str, str] = {
    "sim": "reflexd.sim_backend.gripper:SimGripper",
    "dynamixel": "reflexd.drivers.dynamixel.gripper:DynamixelGripper",
}
ACTUATOR_BACKENDS: dict[str, str] = {
    "mitcan": "reflexd.drivers.mitcan.actuator:MitCanActuator",
}


def _load(kind: str, table: Mapping[str, str], name: str, base: type) -> type:
    """The class ``table`` names ``name``, imported now; it must subclass ``base``.

    Raises:
        ValueError: ``name`` is not in ``table`` (the valid names listed).
        BackendUnavailable: its module (or a library it needs) cannot be imported.
        TypeError: the entry names something that is not a ``base`` subclass.
    """
    if name not in table:
        raise ValueError(f"unknown {kind} backend {name!r}; valid: {', '.join(sorted(table))}")
    module, _, attr = table[name].partition(":")
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise BackendUnavailable(f"{kind} backend {name!r} is unavailable: {e}") from e
    cls = getattr(mod, attr)
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise TypeError(f"{kind} backend {name!r}: {table[name]} is not a subclass of {base.__name__}")
    return cls


def arm_backend(name: str) -> type[Arm]:
    """The Arm class named ``name`` in :data:`ARM_BACKENDS` (errors: module docstring)."""
    return _load("arm", ARM_BACKENDS, name, Arm)


def arm_runs_in_real_time(name: str) -> bool:
    """Whether the arm backend ``name`` samples on its own thread and stamps on the
    real clock (a device: :attr:`TimeBase.MONOTONIC`), so lockstep cannot drive it;
    False for a simulated arm and for a name no backend has (the configuration
    refuses that one with the valid names). Imports the backend's module."""
    return name in ARM_BACKENDS and arm_backend(name).time_base is TimeBase.MONOTONIC


def backend_names(kind: str) -> str:
    """``"sim, touch"``: the names of the ``kind`` (``"arm"``, ``"emg"``) backends, for
    the command line's ``--arm`` and ``--emg`` helps (so they list every backend there is)."""
    return ", ".join(sorted({"arm": ARM_BACKENDS, "emg": EMG_BACKENDS}[kind]))


def emg_backend(name: str) -> type[Emg]:
    """The Emg class named ``name`` in :data:`EMG_BACKENDS` (errors: module docstring)."""
    return _load("emg", EMG_BACKENDS, name, Emg)


def gripper_backend(name: str) -> type[Gripper]:
    """The Gripper class named ``name`` in :data:`GRIPPER_BACKENDS` (errors: module docstring)."""
    return _load("gripper", GRIPPER_BACKENDS, name, Gripper)


def actuator_backend(name: str) -> type[JointActuator]:
    """The JointActuator class named ``name`` in :data:`ACTUATOR_BACKENDS` (errors: module docstring)."""
    return _load("actuator", ACTUATOR_BACKENDS, name, JointActuator)
