"""The devices: the interfaces every backend implements, their value types and errors.

Imports nothing of reflexd's other layers. Importing this package (or any of
the interface modules below) imports no device library: the backends, which
need bleak, python-can, pyserial or a vendor SDK, live in their own packages
and are imported only by whoever composes a system from them.

Modules:

* ``device`` -- the lifecycle every backend shares (:class:`Device`).
* ``arm`` -- the arm interface (:class:`Arm`), its limits and model, and the
  servo clock a device arm may offer (:class:`ServoClock`).
* ``emg`` -- the EMG interface (:class:`Emg`): raw armband samples, polled.
* ``gripper`` -- the gripper interface (:class:`Gripper`).
* ``actuator`` -- the joint-actuator interface (:class:`JointActuator`).
* ``types`` -- value types shared by every layer: arm state and its time base,
  EMG batch and link status, trial.
* ``errors`` -- one exception tree for devices and control.
* ``probe`` -- what ``reflexd devices`` reports (:class:`Finding`).
* ``replay`` -- an arm and an EMG that feed recorded inputs back.

Backends, one package each: ``touch`` (3D Systems Touch, OpenHaptics),
``myo`` (MYO armband over BLE), ``dynamixel`` (Dynamixel gripper on a serial
line), ``mitcan`` (MIT-mode CAN joint actuators).
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.drivers.device": ("Device",),
    "reflexd.drivers.arm": ("Arm", "ArmLimits", "ArmModel", "ServoClock", "check_torque"),
    "reflexd.drivers.emg": ("Emg", "empty_batch"),
    "reflexd.drivers.gripper": ("Gripper", "GripperLimits", "GripperState", "check_gripper_command"),
    "reflexd.drivers.actuator": ("ActuatorLimits", "ActuatorState", "JointActuator", "JointCommand",
                                 "check_command"),
    "reflexd.drivers.types": ("EMG_CHANNELS", "EMG_RATE_HZ", "ArmState", "Direction", "EmgBatch",
                              "EmgStatus", "Obstacle", "TimeBase", "Trial", "TrialLabel"),
    "reflexd.drivers.errors": ("BackendUnavailable", "CommandRejected", "ControlError", "DeviceError",
                               "DeviceNotFound", "DeviceTimeout", "NotOpen", "PermissionDenied",
                               "ProtocolError", "ReflexdError", "Timeout"),
    "reflexd.drivers.probe": ("Finding",),
    "reflexd.drivers.replay": ("ArmTrack", "EmgTrack", "ReplayArm", "ReplayEmg", "ReplayExhausted"),
})
