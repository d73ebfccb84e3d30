"""What ``reflexd devices`` reports: one finding per thing checked.

Each real backend offers a ``probe(...)`` function that looks for its device
without taking it over (no torque, no streaming) and returns findings in
plain words: what was found or what is missing, and how to fix it.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Finding"]


@dataclass(frozen=True)
class Finding:
    """One check of ``reflexd devices``.

    Attributes:
        device: the device or facility checked ("touch", "myo", "dynamixel", "can").
        ok: the check passed.
        what: what was found or what is missing, in plain words.
        hint: how to fix it (empty when ``ok``).
    """

    device: str
    ok: bool
    what: str
    hint: str = ""
