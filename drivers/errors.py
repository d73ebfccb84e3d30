"""One exception tree for devices and control, by phase.

* :class:`DeviceNotFound`, :class:`PermissionDenied`, :class:`DeviceTimeout` —
  opening a device;
* :class:`ProtocolError` — bytes that do not decode;
* :class:`NotOpen` — using a device outside its lifecycle;
* :class:`CommandRejected` — a command refused at the boundary (non-finite or
  outside the limits); the backend has already commanded zero torque;
* :class:`BackendUnavailable` — a backend whose library is missing (chained to
  the ImportError).

Bad arguments stay ``ValueError``. Vendor errors are wrapped with ``raise ... from``.
"""

from __future__ import annotations

__all__ = [
    "ReflexdError",
    "DeviceError",
    "DeviceNotFound",
    "PermissionDenied",
    "DeviceTimeout",
    "Timeout",
    "ProtocolError",
    "NotOpen",
    "ControlError",
    "CommandRejected",
    "BackendUnavailable",
]


class ReflexdError(Exception):
    """Base of every reflexd error."""


class DeviceError(ReflexdError):
    """An error of one device; ``device`` names it (backend and address)."""

    def __init__(self, device: str, message: str) -> None:
        self.device = device
        super().__init__(f"{device}: {message}")


class DeviceNotFound(DeviceError):
    """The device is not attached, not powered or not advertising."""


class PermissionDenied(DeviceError):
    """The device is there but this user may not open it; ``hint`` says how to fix it."""

    def __init__(self, device: str, message: str, hint: str = "") -> None:
        self.hint = hint
        super().__init__(device, message + (f" ({hint})" if hint else ""))


class DeviceTimeout(DeviceError):
    """The device did not answer in time."""


#: The design's name for :class:`DeviceTimeout`.
Timeout = DeviceTimeout


class ProtocolError(DeviceError):
    """Bytes from or for the device that do not decode; the message says which."""


class NotOpen(DeviceError):
    """The device was used before ``open()`` or after ``close()``."""


class ControlError(ReflexdError):
    """An error of the control path."""


class CommandRejected(ControlError):
    """A command refused at the device boundary.

    Attributes:
        device: the device that refused it.
        reason: what was wrong ("non-finite", "above the limit", "shape").
        command: a copy of the refused command.
    """

    def __init__(self, device: str, reason: str, command: object) -> None:
        self.device = device
        self.reason = reason
        self.command = command
        super().__init__(f"{device}: command rejected: {reason}: {command!r}")


class BackendUnavailable(ReflexdError):
    """A backend that cannot be loaded here (its library is missing)."""
