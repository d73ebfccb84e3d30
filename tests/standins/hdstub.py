"""Build and drive the libHD stub (``tests/standins/stub_hd/stub_hd.c``) for the Touch tests.

:func:`build_stub` compiles the stub once per process into a directory
(tests pass one from ``tmp_path_factory``) and returns the path of the
``libHD.so``; a missing C compiler is an error with a clear message, not a
skip. :class:`StubHD` is a ctypes handle on the stub's ``stubhd_*`` control
functions.

One image. The stub keeps the "device" in its globals, so the TouchArm under
test and the test's handle must talk to the same loaded image. ``ctypes.CDLL``
calls ``dlopen``, and ``dlopen`` of a path that is already loaded returns the
same handle (the loader matches the file, not the Python object), so every
``CDLL`` of the one path built here shares the globals; tests check it
(``CDLL(path)._handle`` is the same and a control call through one handle is
seen through the other). That is also why the build happens once per process:
a second copy at another path would be a second, independent device.

A stalled interpreter. :meth:`StubHD.busy_wait_ms` calls the stub's spin
through ``ctypes.PyDLL`` of the same path, which keeps the GIL for the whole
call (``CDLL`` would release it): nothing written in Python runs meanwhile,
while the stub's servo thread and any callback in C go on. What reached the
motors is read afterwards from :meth:`StubHD.torque_history`, stamped in C.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from ctypes import POINTER, c_double, c_int, c_longlong, c_uint, c_ulonglong, c_ushort
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SOURCE", "StubHD", "TorqueChange", "build_stub", "compile_stub", "touch_arms", "wait_until"]

SOURCE = Path(__file__).parent / "stub_hd" / "stub_hd.c"
CFLAGS = ["-shared", "-fPIC", "-O2", "-pthread", "-Wall", "-Wextra"]

_built: Path | None = None


class _Change(ctypes.Structure):
    _fields_ = [("frame", c_ulonglong), ("tick", c_ulonglong), ("begin_ns", c_longlong),
                ("end_ns", c_longlong), ("prev_begin_ns", c_longlong), ("prev_end_ns", c_longlong),
                ("tau", c_double * 3)]


@dataclass(frozen=True)
class TorqueChange:
    """One change of the applied torque (the stub's history), times CLOCK_MONOTONIC ns.

    Attributes:
        frame: the frame that applied it (count of ended frames, 1-based; an
            ``hdDisable(HD_FORCE_OUTPUT)`` carries the last frame's number).
        tick: the servo tick it happened in.
        begin_ns, end_ns: that frame's hdBeginFrame and hdEndFrame.
        prev_begin_ns, prev_end_ns: the frame before it (0: none).
        tau_mnm: the torque applied from then on (3,), mN m.
    """

    frame: int
    tick: int
    begin_ns: int
    end_ns: int
    prev_begin_ns: int
    prev_end_ns: int
    tau_mnm: tuple[float, float, float]

#: name -> (restype, argtypes) of the stub's control functions
_CONTROL = {
    "stubhd_reset": (None, ()),
    "stubhd_inject_error": (None, (c_uint, c_int)),
    "stubhd_inject_read_error": (None, (c_uint, c_int)),
    "stubhd_injected_frame": (c_ulonglong, ()),
    "stubhd_frames": (c_ulonglong, ()),
    "stubhd_torque_history": (c_int, (POINTER(_Change), c_int)),
    "stubhd_busy_span": (None, (POINTER(c_longlong), POINTER(c_longlong))),
    "stubhd_fail_init": (None, (c_uint, c_int)),
    "stubhd_set_buttons": (None, (c_int,)),
    "stubhd_set_gimbal": (None, (POINTER(c_double),)),
    "stubhd_set_state": (None, (POINTER(c_double), POINTER(c_double))),
    "stubhd_get_state": (None, (POINTER(c_double), POINTER(c_double))),
    "stubhd_set_dynamics": (None, (POINTER(c_double), POINTER(c_double), c_double, c_double)),
    "stubhd_get_applied_torque": (None, (POINTER(c_double),)),
    "stubhd_pause_servo": (None, (c_int,)),
    "stubhd_set_calibration": (None, (c_uint,)),
    "stubhd_set_calibration_styles": (None, (c_int,)),
    "stubhd_last_calibration_style": (c_int, ()),
    "stubhd_set_max_force": (None, (c_double, c_double)),
    "stubhd_ticks": (c_ulonglong, ()),
    "stubhd_callbacks": (c_int, (POINTER(c_ushort), c_int)),
    "stubhd_status": (c_int, ()),
}


def compile_stub(out_dir: Path, extra_flags: tuple[str, ...] = ()) -> tuple[Path, str]:
    """Compile the stub into ``out_dir/libHD.so``; returns (path, compiler stderr).

    Raises RuntimeError if no C compiler is found or the build fails.
    """
    cc = shutil.which(os.environ.get("CC", "gcc"))
    if cc is None:
        raise RuntimeError("no C compiler (gcc) found: the Touch tests build a libHD stub from "
                           f"{SOURCE}; install gcc (apt-get install gcc) or set CC")
    out_dir.mkdir(parents=True, exist_ok=True)
    lib = out_dir / "libHD.so"
    cmd = [cc, *CFLAGS, *extra_flags, "-o", str(lib), str(SOURCE), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"building the libHD stub failed ({' '.join(cmd)}):\n{proc.stderr}")
    return lib, proc.stderr


def build_stub(out_dir: Path) -> Path:
    """The stub's path, compiled into ``out_dir`` on the first call of the process (module docstring)."""
    global _built
    if _built is None or not _built.exists():
        _built, _ = compile_stub(out_dir)
    return _built


def _vec(values: object) -> ctypes.Array:
    a = np.asarray(values, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"expected 3 numbers, got {values!r}")
    return (c_double * 3)(*a.tolist())


def _status_flag(bit: int, doc: str) -> property:
    """A read-only bool property: bit ``bit`` of the stub's ``stubhd_status()``."""
    return property(lambda self: bool(self.cdll.stubhd_status() & bit), doc=doc)


def wait_until(cond: Callable[[], object], timeout_s: float = 2.0) -> bool:
    """Poll ``cond()`` every millisecond until true or ``timeout_s`` has passed; returns its last value.

    For what the stub's servo thread does at its next ticks (the applied torque,
    the scheduled callbacks), which a test cannot wait for otherwise.
    """
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return bool(cond())
        time.sleep(0.001)
    return True


class StubHD:
    """The stub's control functions, through ``ctypes.CDLL(path)`` (the same image as libHD's users)."""

    def __init__(self, path: Path | str) -> None:
        self.path = str(path)
        self.cdll = ctypes.CDLL(self.path)
        for name, (restype, argtypes) in _CONTROL.items():
            fn = getattr(self.cdll, name)
            fn.restype, fn.argtypes = restype, list(argtypes)
        # The same image again, its calls holding the GIL (a stalled interpreter).
        self._gil_holder = ctypes.PyDLL(self.path)
        self._gil_holder.stubhd_busy_wait_ms.restype = None
        self._gil_holder.stubhd_busy_wait_ms.argtypes = [c_int]

    def reset(self) -> None:
        """Stop the scheduler and restore every default (no device initialised)."""
        self.cdll.stubhd_reset()

    def inject_error(self, code: int, internal: int = 0) -> None:
        """The next hdEndFrame pushes ``code`` (several calls before it: pushed in order,
        so ``hdGetError`` pops the last one given first)."""
        self.cdll.stubhd_inject_error(code, internal)

    def inject_read_error(self, code: int, internal: int = 0) -> None:
        """The next state read inside a frame pushes ``code`` (before the torque is set)."""
        self.cdll.stubhd_inject_read_error(code, internal)

    def injected_frame(self) -> int:
        """The frame in which the last injected error was pushed (0: none yet)."""
        return int(self.cdll.stubhd_injected_frame())

    def frames(self) -> int:
        """Frames ended so far."""
        return int(self.cdll.stubhd_frames())

    def torque_history(self) -> list[TorqueChange]:
        """The changes of the applied torque since the reset, oldest first (the last 1024)."""
        buf = (_Change * 1024)()
        n = self.cdll.stubhd_torque_history(buf, 1024)
        return [TorqueChange(c.frame, c.tick, c.begin_ns, c.end_ns, c.prev_begin_ns, c.prev_end_ns,
                             (c.tau[0], c.tau[1], c.tau[2])) for c in buf[:n]]

    def busy_wait_ms(self, ms: int) -> tuple[int, int]:
        """Spin ``ms`` milliseconds in this thread HOLDING THE GIL (ctypes.PyDLL);
        returns the span (start_ns, end_ns) on CLOCK_MONOTONIC."""
        self._gil_holder.stubhd_busy_wait_ms(ms)
        start, end = c_longlong(0), c_longlong(0)
        self.cdll.stubhd_busy_span(ctypes.byref(start), ctypes.byref(end))
        return int(start.value), int(end.value)

    def fail_init(self, code: int, internal: int = 0) -> None:
        """hdInitDevice fails with ``code`` until ``fail_init(0)``."""
        self.cdll.stubhd_fail_init(code, internal)

    def set_buttons(self, mask: int) -> None:
        self.cdll.stubhd_set_buttons(mask)

    def set_gimbal(self, rad: object) -> None:
        self.cdll.stubhd_set_gimbal(_vec(rad))

    def set_state(self, q_rad: object, qd_rad_s: object = (0.0, 0.0, 0.0)) -> None:
        self.cdll.stubhd_set_state(_vec(q_rad), _vec(qd_rad_s))

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """The true (q_rad, qd_rad_s) (3,) each."""
        q, qd = (c_double * 3)(), (c_double * 3)()
        self.cdll.stubhd_get_state(q, qd)
        return np.array(q), np.array(qd)

    def set_dynamics(self, inertia: object = (3e-4,) * 3, damping: object = (2e-3,) * 3,
                     a_nm: float = 0.02, b_nm: float = 0.01) -> None:
        self.cdll.stubhd_set_dynamics(_vec(inertia), _vec(damping), a_nm, b_nm)

    def touch_like(self) -> None:
        """The joint inertias (kg m^2) and gravity amplitudes (N m) of reflexd's
        Touch model, so the controllers that use that model meet a plant like it."""
        self.set_dynamics(inertia=(1.3e-3, 1.0e-3, 2.9e-4), damping=(2e-3,) * 3, a_nm=0.0854, b_nm=0.0294)

    def free_motion(self) -> None:
        """No gravity and no damping: the arm keeps its velocity until a stop."""
        self.set_dynamics(damping=(0.0, 0.0, 0.0), a_nm=0.0, b_nm=0.0)

    def applied_torque_mnm(self) -> np.ndarray:
        """The joint torque the last frame applied (3,), mN m."""
        out = (c_double * 3)()
        self.cdll.stubhd_get_applied_torque(out)
        return np.array(out)

    def pause_servo(self, paused: bool) -> None:
        self.cdll.stubhd_pause_servo(int(paused))

    def set_calibration(self, status: int) -> None:
        self.cdll.stubhd_set_calibration(status)

    def set_calibration_styles(self, styles: int) -> None:
        self.cdll.stubhd_set_calibration_styles(styles)

    def last_calibration_style(self) -> int:
        return int(self.cdll.stubhd_last_calibration_style())

    def set_max_force(self, nominal_n: float, continuous_n: float = 0.88) -> None:
        self.cdll.stubhd_set_max_force(nominal_n, continuous_n)

    def ticks(self) -> int:
        return int(self.cdll.stubhd_ticks())

    def callback_priorities(self) -> list[int]:
        """Priorities of the scheduled callbacks."""
        buf = (c_ushort * 32)()
        n = self.cdll.stubhd_callbacks(buf, 32)
        return list(buf[:n])

    initialised = _status_flag(1, "A device is initialised (hdInitDevice succeeded, not disabled since).")
    scheduler_running = _status_flag(2, "The servo scheduler runs.")
    force_output = _status_flag(4, "HD_FORCE_OUTPUT is enabled.")
    clamping = _status_flag(8, "HD_MAX_FORCE_CLAMPING is enabled.")


def touch_arms(stub_path: Path, tmp_path: Path, **defaults: object) -> Iterator[Callable[..., Any]]:
    """A TouchArm factory on the stub libHD with a fake, usable tty in ``tmp_path``:
    ``make(**config)`` (``defaults`` first, then the call's); yields the factory and
    closes every arm it made afterwards (the body of a fixture)."""
    from reflexd.drivers.touch.arm import TouchArm
    from reflexd.drivers.touch.config import TouchConfig

    (tmp_path / "ttyACM0").touch()
    arms: list[TouchArm] = []

    def make(**kw: object) -> TouchArm:
        cfg: dict[str, Any] = {"library": str(stub_path), "tty_glob": str(tmp_path / "ttyACM*"),
                               **defaults, **kw}
        arm = TouchArm(TouchConfig(**cfg))
        arms.append(arm)
        return arm

    yield make
    for arm in arms:
        arm.close()
