"""What the MYO link hands to the control side: its status snapshot, the
bounded sample buffer between the BLE thread and the control thread, the
reconnection back-off and the advertisement test. No bleak here, so the
backend's owner can read a status without the BLE session's module.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np

from reflexd.drivers.myo.protocol import (
    CONTROL_SERVICE_UUID,
    EMG_SAMPLES_PER_PAYLOAD,
    FirmwareInfo,
    FirmwareVersion,
)

__all__ = ["LinkStatus", "Notification", "Phase", "SampleBuffer", "backoff_s", "is_myo_advertisement"]



class Phase(StrEnum):
    """Where an attempt failed."""

    NOT_FOUND = "not-found"    # no MYO advertising within the scan
    DISCOVERY = "discovery"    # the scan itself failed (adapter, D-Bus, permission)
    CONNECT = "connect"
    REFUSED = "refused"        # the armband refused a setup write
    SETUP = "setup"            # a read or subscription of the setup failed


@dataclass(frozen=True)
class LinkStatus:
    """Snapshot of the link (replaced, never mutated).

    Attributes:
        connected: a session is set up and streaming.
        address: the armband of the current or last session.
        attempts / attempts_done: attempts started / ended (set up or failed) since start.
        sessions: completed setups; ``reconnects`` = those after the first.
        disconnects: unexpected disconnects.
        last_error / last_phase: the latest failed attempt, in words, and where it failed.
        step: the step the current (or last) attempt is in ("discovery", "connect", ...).
        refused_writes: setup writes the armband refused.
        battery_pct: battery level, or None where 2A19 is hidden.
        firmware / firmware_info: read at the latest setup, or None.
        backoffs_s: the latest back-off delays waited (at most 32), s.
        callback_errors / bad_payloads: exceptions caught in callbacks / payloads that did not decode.
        dropped_samples: samples dropped because the buffer was full (also reported as lost).
    """

    connected: bool = False
    address: str | None = None
    attempts: int = 0
    attempts_done: int = 0
    sessions: int = 0
    disconnects: int = 0
    last_error: str | None = None
    last_phase: Phase | None = None
    step: str | None = None
    refused_writes: int = 0
    battery_pct: int | None = None
    firmware: FirmwareVersion | None = None
    firmware_info: FirmwareInfo | None = None
    backoffs_s: tuple[float, ...] = ()
    callback_errors: int = 0
    bad_payloads: int = 0
    dropped_samples: int = 0

    @property
    def reconnects(self) -> int:
        return max(0, self.sessions - 1)


@dataclass(frozen=True, slots=True)
class Notification:
    """One EMG notification as stamped on arrival: ``samples`` (2, 8) int8; ``stamp_ns`` of the
    first sample on the monotonic clock (the second is 5 ms later); ``lost`` samples detected
    lost just before it."""

    stamp_ns: int
    samples: np.ndarray
    lost: int


class SampleBuffer:
    """Bounded hand-off from the link thread to the control thread.

    ``push`` (link thread) drops the oldest notification when full and counts
    its samples (and the loss it carried) as lost; ``drain`` (control thread)
    takes everything with one swap. The lock is held only for an append or the
    swap, so neither side ever waits on I/O.

    Args:
        capacity_samples: samples kept at most (rounded down to whole notifications, >= 1).
    """

    def __init__(self, capacity_samples: int) -> None:
        self.capacity = max(1, int(capacity_samples) // EMG_SAMPLES_PER_PAYLOAD)
        self._lock = threading.Lock()
        self._items: deque[Notification] = deque()
        self._overflow_lost = 0
        self.dropped_samples = 0

    def push(self, item: Notification) -> int:
        """Append; returns the samples dropped to make room (0 unless full)."""
        dropped = 0
        with self._lock:
            if len(self._items) >= self.capacity:
                old = self._items.popleft()
                dropped = int(old.samples.shape[0])
                self._overflow_lost += dropped + old.lost
                self.dropped_samples += dropped
            self._items.append(item)
        return dropped

    def drain(self) -> tuple[deque[Notification], int]:
        """Everything buffered, oldest first, and the samples lost to overflow since the last drain."""
        with self._lock:
            items, self._items = self._items, deque()
            lost, self._overflow_lost = self._overflow_lost, 0
        return items, lost


def backoff_s(failures: int, initial_s: float, max_s: float) -> float:
    """Delay before the next attempt after ``failures`` consecutive failures (0 -> none), s."""
    return 0.0 if failures <= 0 else min(initial_s * 2.0 ** min(failures - 1, 60), max_s)


def is_myo_advertisement(device: Any, adv: Any) -> bool:
    """The advertisement lists the MYO control service."""
    return CONTROL_SERVICE_UUID in (u.lower() for u in (adv.service_uuids or ()))

