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

import numpy as np

from reflexd.drivers.device import Device
from reflexd.drivers.types import EMG_CHANNELS, EmgBatch, EmgStatus

__all__ = ["Emg", "empty_batch"]


def empty_batch(*, readonly: bool = False) -> EmgBatch:
    """A batch with no samples; with ``readonly`` its arrays are frozen, so one
    batch can be returned again and again without a caller changing it."""
    batch = EmgBatch(np.zeros(0, dtype=np.int64), np.zeros((0, EMG_CHANNELS), dtype=np.int8))
    if readonly:
        batch.stamp_ns.setflags(write=False)
        batch.samples.setflags(write=False)
    return batch


class Emg(Device):
    """An EMG backend (module docstring)."""

    kind = "emg"

    def poll(self, now_ns: int) -> EmgBatch:
        """Samples that arrived up to ``now_ns`` and were not returned before."""
        self._check_open("poll()")
        return self._poll(int(now_ns))

    @abstractmethod
    def status(self) -> EmgStatus:
        """The link's status now, every field filled (0 for a count that does not
        apply); callable before ``open`` and after ``close`` (then not connected).
        Never raises."""

    @abstractmethod
    def _poll(self, now_ns: int) -> EmgBatch: ...
