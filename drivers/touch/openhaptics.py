"""ctypes binding of OpenHaptics' HD API (``libHD.so``) and its error mapping.

The functions, types and constants of the HD API that reflexd uses, with ``argtypes`` and
``restype`` declared for every function (:data:`SIGNATURES`): handles, enums
and error codes are ``unsigned int``, ``hdGetError`` returns
:class:`HDErrorInfo` by value, scheduler handles are ``unsigned long`` and a
scheduler callback is :data:`HDCallback` = ``CFUNCTYPE(c_uint, c_void_p)``.
Nothing is loaded at import: :func:`load_library` opens the library the
caller names (a soname searched by the dynamic loader, or a path).

Errors. ``hdGetError`` pops the MOST RECENT error first (HD/hdDevice.h, included
by HD/hd.h, OpenHaptics 3.x); :meth:`HDLibrary.pop_errors` keeps that order and
:func:`worst_error` picks the one that acts. An HD error code becomes an :class:`HDError` (a
:class:`~reflexd.drivers.errors.DeviceError`) carrying ``code``,
``internal_code`` and the library's own string; :func:`hd_error` picks the
subclass: :class:`HDCommError` (0x0302-0x0304) and :class:`HDDeviceFault`
(0x0300) are *fatal* (the servo loop cannot go on), :class:`HDForceError`
(0x0200-0x0204, the device's force safety) is not. A failed
``hdInitDevice`` is explained by :func:`init_failure`:

* no ``/dev/ttyACM*`` at all -> :class:`HDInitError` (a DeviceNotFound):
  the Touch is not plugged in or not powered;
* ttys present but none readable and writable by this user ->
  :class:`~reflexd.drivers.errors.PermissionDenied` (hint: the ``dialout``
  group and ``systemd/99-reflexd.rules``), chained to the HD error;
* otherwise -> :class:`HDInitError` with the HD code and string.

The tty access is checked only *after* init has failed: libHD reports a tty
it could not open as a plain init error, and a check before init would also
refuse a Touch that does not appear as a ttyACM. A library that cannot be
loaded (libHD itself, or its Touch driver ``libPhantomIOLib42.so``) raises
:class:`HDLibraryError`, a :class:`~reflexd.drivers.errors.BackendUnavailable`
chained to the OSError, naming ``GTDD_HOME``.

Frames (the library's rules, HD/hd.h and HD/hdDefines.h, OpenHaptics 3.x): one
frame per servo tick (``HD_ONE_FRAME_LIMIT``, on by default): an
``hdBeginFrame`` after the tick's frame has ended gives HD_ILLEGAL_BEGIN, and
the calls of that refused frame then give HD_FRAME_ERROR and HD_ILLEGAL_END;
frames may nest inside the open one. Setting a torque outside a frame gives
HD_FRAME_ERROR. ``HD_MAX_FORCE_CLAMPING`` does not clamp joint torques
(``HD_CURRENT_JOINT_TORQUE`` is forwarded as given, without
HD_EXCEEDED_MAX_FORCE): the caller's own check is the only limit.
``hdUnschedule`` of a callback that has finished gives HD_INVALID_OPERATION.

Threads: the functions are as thread-safe as libHD (the scheduler calls
callbacks in its own thread). ctypes releases the GIL during every call.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import glob
import logging
import os
from collections.abc import Callable
from ctypes import POINTER, c_char_p, c_double, c_int, c_long, c_ubyte, c_uint, c_ulong, c_ushort, c_void_p
from typing import Any

from reflexd.drivers.errors import BackendUnavailable, DeviceError, DeviceNotFound, PermissionDenied

__all__ = [
    "HDCallback", "HDErrorInfo", "HDLibrary", "SIGNATURES", "ERROR_NAMES",
    "HDError", "HDCommError", "HDDeviceFault", "HDForceError", "HDInitError", "HDLibraryError",
    "CalibrationRequired", "hd_error", "severity", "worst_error", "init_failure", "load_library",
    "find_ttys", "find_library_file",
    "PERMISSION_HINT",
]

_log = logging.getLogger(__name__)

# -- constants (the HD headers' values) --------------------------------------------
HD_CALLBACK_DONE = 0
HD_CALLBACK_CONTINUE = 1
HD_MAX_SCHEDULER_PRIORITY = 0xFFFF
HD_DEFAULT_SCHEDULER_PRIORITY = 0x7FFF
HD_INVALID_HANDLE = 0xFFFFFFFF
HD_SUCCESS = 0
#: hdWaitForCompletion wait codes
HD_WAIT_CHECK_STATUS = 0
HD_WAIT_INFINITE = 1

HD_INVALID_ENUM = 0x0100
HD_INVALID_VALUE = 0x0101
HD_INVALID_OPERATION = 0x0102
HD_INVALID_INPUT_TYPE = 0x0103
HD_BAD_HANDLE = 0x0104
HD_WARM_MOTORS = 0x0200
HD_EXCEEDED_MAX_FORCE = 0x0201
HD_EXCEEDED_MAX_FORCE_IMPULSE = 0x0202
HD_EXCEEDED_MAX_VELOCITY = 0x0203
HD_FORCE_ERROR = 0x0204
HD_DEVICE_FAULT = 0x0300
HD_DEVICE_ALREADY_INITIATED = 0x0301
HD_COMM_ERROR = 0x0302
HD_COMM_CONFIG_ERROR = 0x0303
HD_TIMER_ERROR = 0x0304
HD_ILLEGAL_BEGIN = 0x0400
HD_ILLEGAL_END = 0x0401
HD_FRAME_ERROR = 0x0402
HD_INVALID_PRIORITY = 0x0500
HD_SCHEDULER_FULL = 0x0501
HD_INVALID_LICENSE = 0x0600

#: code -> symbolic name, for messages
ERROR_NAMES: dict[int, str] = {v: k for k, v in dict(globals()).items()
                               if k.startswith("HD_") and isinstance(v, int) and 0x0100 <= v <= 0x0600}

HD_CURRENT_BUTTONS = 0x2000
HD_CURRENT_POSITION = 0x2050          # 3 double, mm
HD_CURRENT_VELOCITY = 0x2051          # 3 double, mm/s
HD_CURRENT_TRANSFORM = 0x2052         # 16 double, column-major
HD_CURRENT_JOINT_ANGLES = 0x2100      # 3 double, rad
HD_CURRENT_GIMBAL_ANGLES = 0x2150     # 3 double, rad
HD_DEVICE_MODEL_TYPE = 0x2501         # string
HD_DEVICE_SERIAL_NUMBER = 0x2504      # string
HD_CALIBRATION_STYLE = 0x2555         # int bitmask of supported styles
HD_UPDATE_RATE = 0x2600
HD_INSTANTANEOUS_UPDATE_RATE = 0x2601
HD_NOMINAL_MAX_FORCE = 0x2603         # N
HD_NOMINAL_MAX_CONTINUOUS_FORCE = 0x2604
HD_CURRENT_FORCE = 0x2700             # 3 double, N
HD_CURRENT_JOINT_TORQUE = 0x2703      # 3 double, mN m
HD_LAST_JOINT_TORQUE = 0x2802         # 3 double, mN m
HD_FORCE_OUTPUT = 0x4000
HD_MAX_FORCE_CLAMPING = 0x4001
HD_CALIBRATION_OK = 0x5000
HD_CALIBRATION_NEEDS_UPDATE = 0x5001
HD_CALIBRATION_NEEDS_MANUAL_INPUT = 0x5002
# Calibration style bits of HD_CALIBRATION_STYLE: the values of the HD header
# as commonly documented (unverified on a device).
HD_CALIBRATION_ENCODER_RESET = 1 << 0
HD_CALIBRATION_AUTO = 1 << 1
HD_CALIBRATION_INKWELL = 1 << 2

#: Errors after which the servo loop cannot go on (the device is gone or broken).
FATAL_ERRORS = frozenset({HD_DEVICE_FAULT, HD_COMM_ERROR, HD_COMM_CONFIG_ERROR, HD_TIMER_ERROR})

PERMISSION_HINT = ("add yourself to the dialout group (sudo usermod -aG dialout $USER, then log in "
                   "again) and install systemd/99-reflexd.rules as /etc/udev/rules.d/99-reflexd.rules")


class HDErrorInfo(ctypes.Structure):
    """``hdGetError``'s result, returned by value."""

    _fields_ = [("errorCode", c_uint), ("internalErrorCode", c_int), ("hHD", c_uint)]


#: A scheduler callback: ``HDCallbackCode (*)(void *user)``.
HDCallback = ctypes.CFUNCTYPE(c_uint, c_void_p)

_PD = POINTER(c_double)
#: name -> (restype, argtypes), every function reflexd uses.
SIGNATURES: dict[str, tuple[Any, tuple[Any, ...]]] = {
    "hdInitDevice": (c_uint, (c_char_p,)),
    "hdDisableDevice": (None, (c_uint,)),
    "hdMakeCurrentDevice": (None, (c_uint,)),
    "hdGetCurrentDevice": (c_uint, ()),
    "hdBeginFrame": (None, (c_uint,)),
    "hdEndFrame": (None, (c_uint,)),
    "hdGetError": (HDErrorInfo, ()),
    "hdGetErrorString": (c_char_p, (c_uint,)),
    "hdEnable": (None, (c_uint,)),
    "hdDisable": (None, (c_uint,)),
    "hdGetDoublev": (None, (c_uint, _PD)),
    "hdGetIntegerv": (None, (c_uint, POINTER(c_int))),
    "hdGetLongv": (None, (c_uint, POINTER(c_long))),
    "hdSetDoublev": (None, (c_uint, _PD)),
    "hdSetLongv": (None, (c_uint, POINTER(c_long))),
    "hdGetString": (c_char_p, (c_uint,)),
    "hdCheckCalibration": (c_uint, ()),
    "hdUpdateCalibration": (None, (c_uint,)),
    "hdStartScheduler": (None, ()),
    "hdStopScheduler": (None, ()),
    "hdSetSchedulerRate": (None, (c_ulong,)),
    "hdScheduleAsynchronous": (c_ulong, (HDCallback, c_void_p, c_ushort)),
    "hdScheduleSynchronous": (None, (HDCallback, c_void_p, c_ushort)),
    "hdUnschedule": (None, (c_ulong,)),
    "hdWaitForCompletion": (c_ubyte, (c_ulong, c_uint)),
}


# -- errors ----------------------------------------------------------------------
class HDError(DeviceError):
    """An error reported by libHD.

    Attributes:
        code: the HD error code (``HDErrorInfo.errorCode``).
        internal_code: the vendor's internal code (``internalErrorCode``).
        hd_string: ``hdGetErrorString(code)``.
        name_hd: the symbolic name (``HD_COMM_ERROR``) or ``"0x...."``.
        fatal: the servo loop cannot go on after it.
    """

    fatal = False

    def __init__(self, device: str, code: int, internal_code: int, hd_string: str, context: str = "") -> None:
        self.code = int(code)
        self.internal_code = int(internal_code)
        self.hd_string = hd_string
        self.name_hd = ERROR_NAMES.get(self.code, f"0x{self.code:04x}")
        where = f" during {context}" if context else ""
        super().__init__(device, f"{self.name_hd} (0x{self.code:04x}, internal {self.internal_code})"
                                 f"{where}: {hd_string}")


class HDCommError(HDError):
    """Communication with the device failed or is misconfigured (fatal)."""

    fatal = True


class HDDeviceFault(HDError):
    """The device reported a fault (fatal)."""

    fatal = True


class HDForceError(HDError):
    """The device's force safety tripped (warm motors, max force, impulse, velocity)."""


class HDInitError(HDError, DeviceNotFound):
    """``hdInitDevice`` failed: no usable device by that name."""


class HDLibraryError(BackendUnavailable):
    """libHD (or the Touch driver it needs) cannot be loaded; chained to the OSError."""


class CalibrationRequired(DeviceError):
    """The device needs a manual calibration step; ``status`` is hdCheckCalibration's result."""

    def __init__(self, device: str, message: str, status: int) -> None:
        self.status = status
        super().__init__(device, message)


def severity(code: int) -> int:
    """How bad an HD error is: 3 fatal (:data:`FATAL_ERRORS`), 2 a force error
    (0x0200-0x02ff), 1 any other, 0 HD_SUCCESS."""
    if code == HD_SUCCESS:
        return 0
    if code in FATAL_ERRORS:
        return 3
    return 2 if 0x0200 <= code <= 0x02FF else 1


def worst_error(errors: list[HDErrorInfo]) -> HDErrorInfo:
    """The error that acts among ``errors`` (as :meth:`HDLibrary.pop_errors` returns
    them, most recent first): the most severe; between equals the oldest, the
    likely cause. The servo tick in C applies the same rule. ``errors`` is not empty."""
    worst = errors[0]
    for info in errors[1:]:
        if severity(info.errorCode) >= severity(worst.errorCode):
            worst = info
    return worst


def hd_error(device: str, info: HDErrorInfo, hd_string: str, context: str = "") -> HDError:
    """The :class:`HDError` subclass for an error (module docstring)."""
    code = int(info.errorCode)
    if code in (HD_COMM_ERROR, HD_COMM_CONFIG_ERROR, HD_TIMER_ERROR):
        cls: type[HDError] = HDCommError
    elif code == HD_DEVICE_FAULT:
        cls = HDDeviceFault
    elif HD_WARM_MOTORS <= code <= HD_FORCE_ERROR:
        cls = HDForceError
    else:
        cls = HDError
    return cls(device, code, int(info.internalErrorCode), hd_string, context)


# -- ttys ------------------------------------------------------------------------
def _tty_usable(path: str) -> bool:
    """Whether this process may open ``path`` for reading and writing."""
    return os.access(path, os.R_OK | os.W_OK)


def find_ttys(pattern: str = "/dev/ttyACM*") -> tuple[list[str], list[str]]:
    """(present, usable): the ttys matching ``pattern`` and those this user may open read-write."""
    present = sorted(glob.glob(pattern))
    return present, [p for p in present if _tty_usable(p)]


def find_library_file(name: str) -> str | None:
    """Where the dynamic loader would find the library ``name`` (a path is checked as is), or None.

    Looks in LD_LIBRARY_PATH, the usual library directories, then asks
    ``ctypes.util.find_library`` (the ldconfig cache). Loads nothing.
    """
    if os.sep in name:
        return name if os.path.exists(name) else None
    dirs = [d for d in os.environ.get("LD_LIBRARY_PATH", "").split(os.pathsep) if d]
    dirs += ["/usr/lib", "/usr/lib64", "/usr/local/lib", "/usr/lib/x86_64-linux-gnu"]
    for d in dirs:
        path = os.path.join(d, name)
        if os.path.exists(path):
            return path
    stem = name[3:] if name.startswith("lib") else name
    return ctypes.util.find_library(stem.split(".so")[0])


def init_failure(device: str, err: HDError, tty_glob: str) -> DeviceError:
    """The error to raise for a failed ``hdInitDevice`` (module docstring). Reads the tty list."""
    present, usable = find_ttys(tty_glob)
    gtdd = os.environ.get("GTDD_HOME")
    env = "" if gtdd else "; GTDD_HOME is not set (libHD needs it to find the Touch driver's configuration)"
    if present and not usable:
        perm = PermissionDenied(device, f"cannot open {', '.join(present)} for reading and writing "
                                        f"(hdInitDevice: {err.name_hd}: {err.hd_string})", PERMISSION_HINT)
        perm.__cause__ = err
        return perm
    if not present:
        what = f"no {tty_glob}: is the Touch plugged in and powered?"
    else:
        what = f"{', '.join(usable)} present but the device did not initialise"
    out = HDInitError(device, err.code, err.internal_code, f"{err.hd_string} ({what}{env})", "hdInitDevice")
    out.__cause__ = err
    return out


# -- the library -------------------------------------------------------------------
class HDLibrary:
    """A loaded libHD with every function of :data:`SIGNATURES` declared.

    The functions are attributes of the same names (``lib.hdBeginFrame(h)``);
    the methods below wrap the common patterns. ``device`` names the device in
    errors. Methods that read parameters do not check the error stack; call
    :meth:`raise_pending` after a step that may fail.
    """

    def __init__(self, cdll: ctypes.CDLL, device: str = "touch") -> None:
        self.cdll = cdll
        self.device = device
        for name, (restype, argtypes) in SIGNATURES.items():
            fn = getattr(cdll, name)
            fn.restype = restype
            fn.argtypes = list(argtypes)
            setattr(self, name, fn)

    def error_string(self, code: int) -> str:
        """``hdGetErrorString(code)`` as text (``""`` if the library returns NULL)."""
        raw = self.hdGetErrorString(code)
        return raw.decode(errors="replace") if raw else ""

    def pop_errors(self, limit: int = 32) -> list[HDErrorInfo]:
        """Pop every pending error (at most ``limit``), MOST RECENT FIRST as libHD
        returns them (HD/hdDevice.h, included by HD/hd.h, OpenHaptics 3.x)."""
        out = []
        for _ in range(limit):
            info = self.hdGetError()
            if info.errorCode == HD_SUCCESS:
                break
            out.append(info)
        return out

    def raise_pending(self, context: str) -> None:
        """Raise the worst pending error (:func:`worst_error`) as an :class:`HDError`;
        the others are logged. Returns if none is pending."""
        errors = self.pop_errors()
        if not errors:
            return
        worst = worst_error(errors)
        for extra in errors:
            if extra is not worst:
                _log.warning("%s: further HD error 0x%04x during %s", self.device, extra.errorCode, context)
        raise hd_error(self.device, worst, self.error_string(worst.errorCode), context)

    def get_doubles(self, param: int, n: int) -> tuple[float, ...]:
        buf = (c_double * n)()
        self.hdGetDoublev(param, buf)
        return tuple(buf)

    def get_int(self, param: int) -> int:
        v = c_int(0)
        self.hdGetIntegerv(param, ctypes.byref(v))
        return int(v.value)

    def get_string(self, param: int) -> str:
        raw = self.hdGetString(param)
        return raw.decode(errors="replace") if raw else ""

    def run_synchronous(self, func: Callable[[], Any],
                        priority: int = HD_DEFAULT_SCHEDULER_PRIORITY) -> Any:
        """Run ``func()`` once through ``hdScheduleSynchronous`` and return its result.

        Blocks until the scheduler has run it (in the scheduler thread when it
        runs). An exception inside ``func`` is caught in the callback (nothing
        may propagate into C) and re-raised here.
        """
        box: dict[str, Any] = {}

        def trampoline(_user: object) -> int:
            try:
                box["result"] = func()
            except BaseException as e:  # noqa: BLE001 - re-raised in the caller's thread
                box["error"] = e
            return HD_CALLBACK_DONE

        cb = HDCallback(trampoline)
        self.hdScheduleSynchronous(cb, None, priority)
        if "error" in box:
            raise box["error"]
        if "result" not in box:
            raise DeviceError(self.device, "hdScheduleSynchronous returned without running the callback")
        return box["result"]


def load_library(library: str, device: str = "touch") -> HDLibrary:
    """Load libHD from ``library`` (a soname like ``"libHD.so"`` or a path).

    Raises :class:`HDLibraryError` chained to the OSError when it cannot be
    loaded (the message says whether the Touch driver was the missing piece).
    """
    try:
        cdll = ctypes.CDLL(library)
    except OSError as e:
        gtdd = os.environ.get("GTDD_HOME")
        gtdd_s = f"GTDD_HOME={gtdd}" if gtdd else "GTDD_HOME is not set"
        if "PhantomIOLib42" in str(e):
            what = ("libHD was found but its Touch driver libPhantomIOLib42.so cannot be loaded: install "
                    "the Touch Device Driver and put its lib directory on the loader path")
        else:
            what = ("install OpenHaptics 3.4 (libHD.so) and the Touch Device Driver (libPhantomIOLib42.so), "
                    "or give the library's path")
        raise HDLibraryError(f"{device}: cannot load {library!r}: {e}; {what}; {gtdd_s} "
                             "(libHD needs it to find the driver's configuration)") from e
    try:
        return HDLibrary(cdll, device)
    except AttributeError as e:
        raise HDLibraryError(f"{device}: {library!r} lacks an HD function: {e}") from e
