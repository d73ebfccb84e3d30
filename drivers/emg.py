"""The EMG interface: raw armband samples, polled without blocking.

Lifecycle as for :class:`reflexd.drivers.arm.Arm`: construct (no I/O),
``open()``, ``poll(now_ns)`` every control tick, ``close()`` (safe twice, also
on ``with`` exit). ``poll`` returns the samples that arrived since the last call
(often none: the armband delivers 2 samples a notification, in bursts per BLE
connection interval) and never blocks. ``now_ns`` is the caller's clock, so
simulated and replayed time drop in unchanged.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass

import numpy as np

from reflexd.drivers.device import Device
from reflexd.drivers.types import EMG_CHANNELS, EmgBatch

__all__ = ["Emg", "EmgStatus", "empty_batch"]


@dataclass(frozen=True)
class EmgStatus:
    """Link status of an EMG source.

    Attributes:
        connected: the stream is up.
        battery_pct: battery level, or None when unknown.
        lost_samples: samples known lost since open (from the sample clock).
        received_samples: samples delivered since open.
        last_sample_ns: stamp of the newest sample, or None before the first.
    """

    connected: bool
    battery_pct: int | None
    lost_samples: int
    received_samples: int
    last_sample_ns: int | None
    reconnects: int = 0
    disconnects: int = 0


def empty_batch() -> EmgBatch:
    """A batch with no samples."""
    return EmgBatch(np.zeros(0, dtype=np.int64), np.zeros((0, EMG_CHANNELS), dtype=np.int8))


class Emg(Device):
    """An EMG backend (module docstring)."""

    kind = "emg"

    def poll(self, now_ns: int) -> EmgBatch:
        """Samples that arrived up to ``now_ns`` and were not returned before."""
        self._check_open("poll()")
        return self._poll(int(now_ns))

    @abstractmethod
    def status(self) -> EmgStatus:
        """Current link status."""

    @abstractmethod
    def _poll(self, now_ns: int) -> EmgBatch: ...
