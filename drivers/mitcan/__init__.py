"""MIT-mode CAN joint actuators (python-can): codec, bus and the actuator backend.

``protocol`` is pure; ``bus`` and ``actuator`` import python-can, which
importing this package does not (each name's module is imported on first use).

Modules:

* ``protocol`` -- the MIT-mode frame codec: numbers to bytes and back.
* ``bus`` -- the shared CAN bus: one ``can.Bus``, one reader thread, a slot per
  motor (:class:`MitCanBus`).
* ``actuator`` -- one motor as a :class:`~reflexd.drivers.actuator.JointActuator`
  (backend ``"mitcan"``), its configuration and its probe.
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.drivers.mitcan.protocol": ("PRESETS", "MitCommand", "MitProtocolError", "MitReply",
                                        "MotorRanges", "motor_ranges", "pack_command", "pack_reply",
                                        "unpack_command", "unpack_reply"),
    "reflexd.drivers.mitcan.bus": ("BusCounters", "MitCanBus", "MotorCounters"),
    "reflexd.drivers.mitcan.actuator": ("MitCanActuator", "MitCanConfig", "probe"),
})
