"""The lifecycle every device backend shares (Arm, Emg and the small actuators).

Construct (no I/O) -> :meth:`Device.open` (idempotent) -> use ->
:meth:`Device.close` (safe to call twice; also on ``with`` exit). Subclasses
implement ``_open`` and ``_close``; :meth:`Device._check_open` guards the
calls that need an open device.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from reflexd.drivers.errors import NotOpen

__all__ = ["Device"]


class Device(ABC):
    """Base of every device backend (module docstring)."""

    #: the device kind ("arm", "emg", ...) and the backend's name (as a configuration names it)
    kind: str = "device"
    backend: str = "?"

    def __init__(self) -> None:
        self._open_flag = False

    @property
    def is_open(self) -> bool:
        return self._open_flag

    @property
    def name(self) -> str:
        """Kind and backend, for messages (``arm/sim``)."""
        return f"{self.kind}/{self.backend}"

    def open(self) -> None:
        """Connect (and power up); idempotent. Raises DeviceError subclasses."""
        if not self._open_flag:
            self._open()
            self._open_flag = True

    def close(self) -> None:
        """Stop and disconnect; safe to call twice."""
        if self._open_flag:
            self._open_flag = False
            self._close()

    def _check_open(self, call: str) -> None:
        if not self._open_flag:
            raise NotOpen(self.name, f"{call} before open() or after close()")

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...
