"""Configuration of the Touch backend and the probe of ``reflexd devices``.

:class:`TouchConfig` is what :class:`~reflexd.drivers.touch.arm.TouchArm` is
built from; :func:`probe` looks for the device (tty, GTDD_HOME, libHD, the
Touch driver) without initialising it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from reflexd.checks import bounded, check_fields
from reflexd.drivers.probe import Finding
from reflexd.drivers.touch import openhaptics as hd
from reflexd.drivers.touch.kinematics import DEFAULT_PLACEMENT, BoardPlacement

__all__ = ["TouchConfig", "probe"]


@dataclass(frozen=True)
class TouchConfig:
    """Configuration of :class:`TouchArm` (validated on construction; errors name the field).

    Attributes:
        library: libHD to load: a soname searched by the loader or a path.
        device_name: the HD device name (None = the default device).
        rate_hz: servo scheduler rate, Hz (100 to 2000); the run's rate, not a ``[touch]`` key.
        require_calibration: refuse to open a device that needs manual calibration.
        velocity_filter_hz: low-pass cut-off of the joint velocity estimate, Hz.
            Default None (the raw backward difference): the TDE law filters the
            acceleration it takes from this velocity, and a second filter's
            lag is a delay the estimate cannot tell from the plant's (on the
            stub device, 100 Hz here left 60 % of the ticks saturated and
            2 mm of tracking error against 0.2 % and 1 mm without it).
            A value is > 0 and below rate_hz / 2.
        stall_timeout_s: no servo tick for this long is a stalled device, s (> 0 and <= 10).
        command_timeout_ms: a command older than this is not applied: the servo tick
            commands zero torque until a fresh one is written, ms. Default None =
            three servo periods (3 ms at the default 1 kHz): a loop that is late
            by up to two ticks keeps its torque, a loop (or an interpreter) that
            stops leaves the arm unpowered within ``timeout + 1 period``. The
            default follows the rate so that a slower servo is not left always
            expired; a value is at least two servo periods (a command is at most
            one period old at the tick that applies it, plus jitter) and at most
            1000 ms. Each expired tick is counted (``TouchArm.servo_counters``),
            not raised: a loop may be late once.
        open_timeout_s: how long open() waits for the first servo tick, s (> 0 and <= 60).
        tty_glob: where the Touch's tty appears (checked when init fails, and by probe).
        driver_library: the Touch driver libHD needs (a name or a path; probe only).
        board_placement: where the board sits in the device frame (for p_board_tool_m).
        gripper: the model includes the gripper mass.
    """

    library: str = "libHD.so"
    device_name: str | None = None
    rate_hz: float = bounded(1000.0, ge=100, le=2000)
    require_calibration: bool = True
    velocity_filter_hz: float | None = bounded(None, gt=0)
    stall_timeout_s: float = bounded(0.05, gt=0, le=10)
    command_timeout_ms: float | None = bounded(None, gt=0, le=1000)
    open_timeout_s: float = bounded(1.0, gt=0, le=60)
    tty_glob: str = "/dev/ttyACM*"
    driver_library: str = "libPhantomIOLib42.so"
    board_placement: BoardPlacement = DEFAULT_PLACEMENT
    gripper: bool = False

    @property
    def command_timeout_ns(self) -> int:
        """The command timeout in force, ns (``command_timeout_ms``, or three servo periods)."""
        ms = 3000.0 / self.rate_hz if self.command_timeout_ms is None else self.command_timeout_ms
        return int(round(ms * 1e6))

    def __post_init__(self) -> None:
        for name in ("library", "tty_glob", "driver_library"):
            v = getattr(self, name)
            if not isinstance(v, str) or not v:
                raise ValueError(f"TouchConfig.{name} must be a non-empty string, got {v!r}")
        if self.device_name is not None and (not isinstance(self.device_name, str) or not self.device_name):
            raise ValueError(f"TouchConfig.device_name must be None or a non-empty string, "
                             f"got {self.device_name!r}")
        check_fields(self)
        if self.velocity_filter_hz is not None and not self.velocity_filter_hz < self.rate_hz / 2.0:
            raise ValueError(f"TouchConfig.velocity_filter_hz must be None or a number in "
                             f"(0, rate_hz / 2 = {self.rate_hz / 2:g}) Hz, got {self.velocity_filter_hz!r}")
        min_ms = 2000.0 / self.rate_hz
        if self.command_timeout_ms is not None and not self.command_timeout_ms >= min_ms:
            raise ValueError(f"TouchConfig.command_timeout_ms must be None (three servo periods) or a number "
                             f"in [2 servo periods = {min_ms:g}, 1000] ms, got {self.command_timeout_ms!r}")
        for name in ("require_calibration", "gripper"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"TouchConfig.{name} must be a bool, got {getattr(self, name)!r}")
        if not isinstance(self.board_placement, BoardPlacement):
            raise ValueError(f"TouchConfig.board_placement must be a BoardPlacement, "
                             f"got {self.board_placement!r}")


def probe(config: TouchConfig | None = None) -> list[Finding]:
    """What ``reflexd devices`` reports for the Touch. Does not initialise the device.

    Checks the tty (present, readable and writable), GTDD_HOME, that libHD
    loads (it is loaded into this process, not initialised) and that the
    Touch driver is findable. Blocks for the library load only.
    """
    cfg = TouchConfig() if config is None else config
    out = []
    present, usable = hd.find_ttys(cfg.tty_glob)
    if not present:
        out.append(Finding("touch", False, f"no {cfg.tty_glob}",
                           "plug the Touch in (USB) and power it; it appears as /dev/ttyACM*"))
    elif not usable:
        out.append(Finding("touch", False, f"{', '.join(present)} present but not readable and writable "
                                           f"by this user", hd.PERMISSION_HINT))
    else:
        out.append(Finding("touch", True, f"{', '.join(usable)} present, readable and writable"))
    gtdd = os.environ.get("GTDD_HOME")
    if gtdd:
        out.append(Finding("touch", True, f"GTDD_HOME={gtdd}"))
    else:
        out.append(Finding("touch", False, "GTDD_HOME is not set",
                           "export GTDD_HOME=<the Touch Device Driver's install directory>"))
    try:
        hd.load_library(cfg.library)
        out.append(Finding("touch", True, f"{cfg.library} loads"))
    except hd.HDLibraryError as e:
        out.append(Finding("touch", False, str(e), "install OpenHaptics 3.4 for Linux, or give libHD.so's "
                                                   "path (touch.library in the configuration)"))
    found = hd.find_library_file(cfg.driver_library)
    if found:
        out.append(Finding("touch", True, f"Touch driver found: {found}"))
    else:
        out.append(Finding("touch", False, f"Touch driver {cfg.driver_library} not found",
                           "install the Touch Device Driver and put its lib directory on "
                           "LD_LIBRARY_PATH (or in /etc/ld.so.conf.d)"))
    return out
