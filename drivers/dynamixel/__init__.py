"""Dynamixel Protocol 2.0 servos on a serial line: codec, bus and the gripper.

``protocol`` is pure; ``bus`` and ``gripper`` import pyserial, which importing
this package does not (each name's module is imported on first use).

Modules:

* ``protocol`` -- the Protocol 2.0 codec: packets to bytes and back, no I/O.
* ``bus`` -- one serial line: request, wait for the status, decode
  (:class:`DynamixelBus`).
* ``gripper`` -- a gripper on one X-series servo in current-based position
  mode (:class:`DynamixelGripper`), its configuration and its probe.
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.drivers.dynamixel.protocol": ("DynamixelProtocolError", "Packet", "PacketReader",
                                           "StatusPacket", "StatusReader"),
    "reflexd.drivers.dynamixel.bus": ("DynamixelBus", "DynamixelError", "latency_timer_ms"),
    "reflexd.drivers.dynamixel.gripper": ("DynamixelGripper", "DynamixelGripperConfig", "probe"),
})
