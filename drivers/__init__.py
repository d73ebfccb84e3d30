"""The devices: the interfaces every backend implements, their value types and errors.

Imports nothing of reflexd's other layers. Importing this package (or any of
the interface modules below) imports no device library: the backends, which
need pybullet, bleak, python-can, pyserial or a vendor SDK, are found by name
through :mod:`reflexd.drivers.registry` and imported only when asked for.

Modules:

* ``device`` -- the lifecycle every backend shares (:class:`Device`).
* ``arm`` -- the arm interface (:class:`Arm`) and its limits and model.
* ``emg`` -- the EMG interface (:class:`Emg`): raw armband samples, polled.
* ``gripper`` -- the gripper interface (:class:`Gripper`).
* ``actuator`` -- the joint-actuator interface (:class:`JointActuator`).
* ``types`` -- value types shared by every layer: arm state, EMG batch, trial.
* ``errors`` -- one exception tree for devices and control.
* ``probe`` -- what ``reflexd devices`` reports (:class:`Finding`).
* ``registry`` -- the backends by name, imported lazily.
* ``replay`` -- an arm and an EMG that feed recorded inputs back.

Backends, one package each: ``touch`` (3D Systems Touch, OpenHaptics),
``myo`` (MYO armband over BLE), ``dynamixel`` (Dynamixel gripper on a serial
line), ``mitcan`` (MIT-mode CAN joint actuators).
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.drivers.device": ("Device",),
    "reflexd.drivers.arm": ("Arm", "ArmLimits", "ArmModel", "check_torque"),
    "reflexd.drivers.emg": ("Emg", "EmgStatus", "empty_batch"),
    "reflexd.drivers.gripper": ("Gripper", "GripperLimits", "GripperState", "check_gripper_command"),
    "reflexd.drivers.actuator": ("ActuatorLimits", "ActuatorState", "JointActuator", "JointCommand",
                                 "check_command"),
    "reflexd.drivers.types": ("EMG_CHANNELS", "EMG_RATE_HZ", "ArmState", "Direction", "EmgBatch",
                              "Obstacle", "Trial", "TrialLabel"),
    "reflexd.drivers.errors": ("BackendUnavailable", "CommandRejected", "ControlError", "DeviceError",
                               "DeviceNotFound", "DeviceTimeout", "NotOpen", "PermissionDenied",
                               "ProtocolError", "ReflexdError", "Timeout"),
    "reflexd.drivers.probe": ("Finding",),
    "reflexd.drivers.registry": ("ACTUATOR_BACKENDS", "ARM_BACKENDS", "EMG_BACKENDS", "GRIPPER_BACKENDS",
                                 "actuator_backend", "arm_backend", "emg_backend", "gripper_backend"),
    "reflexd.drivers.replay": ("ArmTrack", "EmgTrack", "ReplayArm", "ReplayEmg", "ReplayExhausted"),
})
