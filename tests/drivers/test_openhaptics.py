"""The ctypes binding of libHD (reflexd.drivers.touch.openhaptics), against the compiled stub."""

from __future__ import annotations

import ctypes
import subprocess
import threading
from ctypes import c_double, c_uint, c_ulong, c_void_p
from pathlib import Path

import numpy as np
import pytest
from standins import hdstub

from reflexd.drivers.errors import BackendUnavailable, DeviceNotFound, PermissionDenied
from reflexd.drivers.touch import kinematics as tk
from reflexd.drivers.touch import openhaptics as hd

#: Every HD API function reflexd binds.
HD_FUNCTIONS = [
    "hdInitDevice", "hdDisableDevice", "hdMakeCurrentDevice", "hdGetCurrentDevice", "hdBeginFrame",
    "hdEndFrame", "hdGetError", "hdGetErrorString", "hdEnable", "hdDisable", "hdGetDoublev",
    "hdGetIntegerv", "hdGetLongv", "hdSetDoublev", "hdSetLongv", "hdGetString", "hdCheckCalibration",
    "hdUpdateCalibration", "hdStartScheduler", "hdStopScheduler", "hdSetSchedulerRate",
    "hdScheduleAsynchronous", "hdScheduleSynchronous", "hdUnschedule", "hdWaitForCompletion",
]


@pytest.fixture
def lib(stub_path: Path, stub: hdstub.StubHD) -> hd.HDLibrary:
    return hd.load_library(str(stub_path))


def frame_with_torque(lib: hd.HDLibrary, h: int, tau_mnm: list[float]) -> list[hd.HDErrorInfo]:
    lib.hdBeginFrame(h)
    lib.hdSetDoublev(hd.HD_CURRENT_JOINT_TORQUE, (c_double * 3)(*tau_mnm))
    lib.hdEndFrame(h)
    return lib.pop_errors()


# -- declarations --------------------------------------------------------------------

def test_every_spec_function_is_declared(lib: hd.HDLibrary) -> None:
    assert sorted(hd.SIGNATURES) == sorted(HD_FUNCTIONS)
    for name in HD_FUNCTIONS:
        fn = getattr(lib, name)
        restype, argtypes = hd.SIGNATURES[name]
        assert fn.argtypes == list(argtypes), name
        assert fn.restype is restype, name
    assert lib.hdGetError.restype is hd.HDErrorInfo
    assert lib.hdScheduleAsynchronous.restype is c_ulong
    assert lib.hdInitDevice.restype is c_uint
    assert hd.HDCallback._restype_ is c_uint and hd.HDCallback._argtypes_ == (c_void_p,)
    assert [f[0] for f in hd.HDErrorInfo._fields_] == ["errorCode", "internalErrorCode", "hHD"]


def test_constants_match_the_hd_headers() -> None:
    assert (hd.HD_CALLBACK_DONE, hd.HD_CALLBACK_CONTINUE) == (0, 1)
    assert (hd.HD_MAX_SCHEDULER_PRIORITY, hd.HD_DEFAULT_SCHEDULER_PRIORITY) == (0xFFFF, 0x7FFF)
    assert (hd.HD_INVALID_HANDLE, hd.HD_SUCCESS) == (0xFFFFFFFF, 0)
    assert (hd.HD_CURRENT_JOINT_ANGLES, hd.HD_CURRENT_GIMBAL_ANGLES) == (0x2100, 0x2150)
    assert (hd.HD_CURRENT_JOINT_TORQUE, hd.HD_LAST_JOINT_TORQUE) == (0x2703, 0x2802)
    assert (hd.HD_FORCE_OUTPUT, hd.HD_MAX_FORCE_CLAMPING) == (0x4000, 0x4001)
    assert (hd.HD_CALIBRATION_OK, hd.HD_CALIBRATION_NEEDS_UPDATE,
            hd.HD_CALIBRATION_NEEDS_MANUAL_INPUT) == (0x5000, 0x5001, 0x5002)
    assert hd.ERROR_NAMES[0x0302] == "HD_COMM_ERROR" and hd.ERROR_NAMES[0x0201] == "HD_EXCEEDED_MAX_FORCE"
    assert len(hd.ERROR_NAMES) == 21
    assert hd.FATAL_ERRORS == {0x0300, 0x0302, 0x0303, 0x0304}


# -- the stub is one image ---------------------------------------------------------------

def test_every_cdll_of_the_path_is_the_same_image(stub_path: Path, stub: hdstub.StubHD,
                                                  lib: hd.HDLibrary) -> None:
    assert ctypes.CDLL(str(stub_path))._handle == stub.cdll._handle == lib.cdll._handle
    stub.set_buttons(3)
    assert lib.get_int(hd.HD_CURRENT_BUTTONS) == 3
    h = lib.hdInitDevice(None)
    assert h != hd.HD_INVALID_HANDLE and stub.initialised


def test_stub_compiles_without_warnings(tmp_path: Path) -> None:
    _, stderr = hdstub.compile_stub(tmp_path, ("-Werror",))
    assert stderr.strip() == ""


# -- errors ------------------------------------------------------------------------------

def test_get_error_returns_the_struct_by_value(lib: hd.HDLibrary, stub: hdstub.StubHD) -> None:
    h = lib.hdInitDevice(None)
    assert lib.hdGetError().errorCode == hd.HD_SUCCESS
    stub.inject_error(hd.HD_COMM_ERROR, -5)
    lib.hdBeginFrame(h)
    lib.hdEndFrame(h)
    info = lib.hdGetError()
    assert isinstance(info, hd.HDErrorInfo)
    assert (info.errorCode, info.internalErrorCode, info.hHD) == (0x0302, -5, h)
    assert lib.hdGetError().errorCode == hd.HD_SUCCESS
    assert lib.error_string(0x0302) == "lost communication with the device"


def test_errors_pop_most_recent_first_and_the_worst_is_raised(lib: hd.HDLibrary) -> None:
    h = lib.hdInitDevice(None)
    lib.hdEndFrame(h)       # no frame: illegal end
    lib.hdEnable(0x1234)    # unknown capability
    assert [e.errorCode for e in lib.pop_errors()] == [hd.HD_INVALID_ENUM, hd.HD_ILLEGAL_END]
    lib.hdEndFrame(h)
    lib.hdEnable(0x1234)
    with pytest.raises(hd.HDError) as e:
        lib.raise_pending("testing")
    assert e.value.code == hd.HD_ILLEGAL_END and "testing" in str(e.value)  # equals: the oldest
    assert lib.pop_errors() == []  # the other one was logged and consumed


def test_the_worst_error_acts_whatever_its_place() -> None:
    def infos(*codes: int) -> list[hd.HDErrorInfo]:
        return [hd.HDErrorInfo(c, i, 1) for i, c in enumerate(codes)]

    # most recent first: a fatal error pushed before a non-fatal one comes last
    assert hd.worst_error(infos(hd.HD_EXCEEDED_MAX_VELOCITY, hd.HD_COMM_ERROR)).errorCode == hd.HD_COMM_ERROR
    assert hd.worst_error(infos(hd.HD_INVALID_ENUM, hd.HD_WARM_MOTORS)).errorCode == hd.HD_WARM_MOTORS
    assert hd.worst_error(infos(hd.HD_INVALID_ENUM, hd.HD_ILLEGAL_END)).internalErrorCode == 1  # the oldest
    assert [hd.severity(c) for c in (0, 0x0100, 0x0203, 0x0300)] == [0, 1, 2, 3]


@pytest.mark.parametrize("code, cls, fatal", [
    (0x0302, hd.HDCommError, True), (0x0303, hd.HDCommError, True), (0x0304, hd.HDCommError, True),
    (0x0300, hd.HDDeviceFault, True), (0x0200, hd.HDForceError, False), (0x0201, hd.HDForceError, False),
    (0x0204, hd.HDForceError, False), (0x0100, hd.HDError, False), (0x0600, hd.HDError, False),
])
def test_hd_error_maps_codes_to_the_tree(code: int, cls: type, fatal: bool) -> None:
    err = hd.hd_error("arm/touch", hd.HDErrorInfo(code, 42, 1), "the string", "a tick")
    assert type(err) is cls and err.fatal is fatal
    assert (err.code, err.internal_code, err.hd_string) == (code, 42, "the string")
    assert f"0x{code:04x}" in str(err) and "the string" in str(err) and "a tick" in str(err)
    assert err.device == "arm/touch"


def test_missing_library_is_a_clear_error_chained_to_oserror(tmp_path: Path) -> None:
    with pytest.raises(hd.HDLibraryError) as e:
        hd.load_library(str(tmp_path / "libHD.so"))
    assert isinstance(e.value, BackendUnavailable)
    assert isinstance(e.value.__cause__, OSError)
    msg = str(e.value)
    assert "libHD.so" in msg and "libPhantomIOLib42.so" in msg and "GTDD_HOME" in msg


def test_missing_touch_driver_is_named(tmp_path: Path) -> None:
    # A libHD-like library that needs libPhantomIOLib42.so, which is then gone.
    (tmp_path / "empty.c").write_text("int phantom_dummy(void) { return 0; }\n")
    (tmp_path / "uses.c").write_text("int phantom_dummy(void);\nint uses(void) { return phantom_dummy(); }\n")
    cc = ["gcc", "-shared", "-fPIC", "-o"]
    subprocess.run([*cc, str(tmp_path / "libPhantomIOLib42.so"), str(tmp_path / "empty.c")], check=True)
    subprocess.run([*cc, str(tmp_path / "libHDneeds.so"), str(tmp_path / "uses.c"),
                    f"-L{tmp_path}", "-lPhantomIOLib42"], check=True)
    (tmp_path / "libPhantomIOLib42.so").unlink()
    with pytest.raises(hd.HDLibraryError, match="Touch driver libPhantomIOLib42.so cannot be loaded") as e:
        hd.load_library(str(tmp_path / "libHDneeds.so"))
    assert isinstance(e.value.__cause__, OSError)


def _init_error(code: int = 0x0300) -> hd.HDError:
    return hd.hd_error("arm/touch", hd.HDErrorInfo(code, 3, 0), "the device reported a fault", "hdInitDevice")


def test_init_failure_without_a_tty_is_device_not_found(tmp_path: Path) -> None:
    err = hd.init_failure("arm/touch", _init_error(), str(tmp_path / "ttyACM*"))
    assert isinstance(err, hd.HDInitError) and isinstance(err, DeviceNotFound)
    assert err.code == 0x0300 and "plugged in" in str(err) and "ttyACM*" in str(err)


def test_init_failure_with_an_unusable_tty_is_permission_denied(tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "ttyACM0").touch()
    monkeypatch.setattr(hd, "_tty_usable", lambda path: False)
    err = hd.init_failure("arm/touch", _init_error(), str(tmp_path / "ttyACM*"))
    assert isinstance(err, PermissionDenied)
    assert "dialout" in err.hint and "systemd/99-reflexd.rules" in err.hint
    assert isinstance(err.__cause__, hd.HDError) and err.__cause__.code == 0x0300
    assert "ttyACM0" in str(err)


def test_init_failure_with_a_usable_tty_keeps_the_hd_code(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "ttyACM0").touch()
    monkeypatch.setattr(hd, "_tty_usable", lambda path: True)
    monkeypatch.delenv("GTDD_HOME", raising=False)
    err = hd.init_failure("arm/touch", _init_error(0x0303), str(tmp_path / "ttyACM*"))
    assert isinstance(err, hd.HDInitError) and err.code == 0x0303
    assert "did not initialise" in str(err) and "GTDD_HOME is not set" in str(err)


# -- device and frames -----------------------------------------------------------------------

def test_init_twice_and_bad_handles(lib: hd.HDLibrary, stub: hdstub.StubHD) -> None:
    h = lib.hdInitDevice(None)
    assert lib.hdGetCurrentDevice() == h
    assert lib.hdInitDevice(None) == hd.HD_INVALID_HANDLE
    assert [e.errorCode for e in lib.pop_errors()] == [hd.HD_DEVICE_ALREADY_INITIATED]
    assert lib.hdInitDevice(b"No Such Device") == hd.HD_INVALID_HANDLE
    assert lib.pop_errors()[0].errorCode == hd.HD_COMM_CONFIG_ERROR
    lib.hdDisableDevice(h)
    assert not stub.initialised and lib.hdGetCurrentDevice() == hd.HD_INVALID_HANDLE
    lib.hdDisableDevice(h)
    assert lib.pop_errors()[0].errorCode == hd.HD_BAD_HANDLE
    stub.fail_init(0x0300, 9)
    assert lib.hdInitDevice(None) == hd.HD_INVALID_HANDLE
    info = lib.pop_errors()[0]
    assert (info.errorCode, info.internalErrorCode) == (0x0300, 9)


def test_joint_torques_are_not_clamped_whatever_max_force_clamping_says(lib: hd.HDLibrary,
                                                                         stub: hdstub.StubHD) -> None:
    h = lib.hdInitDevice(None)
    lib.hdEnable(hd.HD_FORCE_OUTPUT)
    assert frame_with_torque(lib, h, [10.0, -20.0, 30.0]) == []
    np.testing.assert_array_equal(stub.applied_torque_mnm(), [10.0, -20.0, 30.0])
    np.testing.assert_array_equal(lib.get_doubles(hd.HD_LAST_JOINT_TORQUE, 3), [10.0, -20.0, 30.0])
    for clamping in (False, True):
        (lib.hdEnable if clamping else lib.hdDisable)(hd.HD_MAX_FORCE_CLAMPING)
        assert stub.clamping is clamping
        # forwarded as given, no HD_EXCEEDED_MAX_FORCE: the caller's check is the only limit
        assert frame_with_torque(lib, h, [5000.0, -400.0, 10.0]) == []
        np.testing.assert_array_equal(stub.applied_torque_mnm(), [5000.0, -400.0, 10.0])
        assert frame_with_torque(lib, h, [0.0, 0.0, 0.0]) == []
    lib.hdDisable(hd.HD_FORCE_OUTPUT)
    np.testing.assert_array_equal(stub.applied_torque_mnm(), 0.0)


def test_torque_outside_a_frame_is_a_frame_error(lib: hd.HDLibrary, stub: hdstub.StubHD) -> None:
    h = lib.hdInitDevice(None)
    lib.hdEnable(hd.HD_FORCE_OUTPUT)
    lib.hdSetDoublev(hd.HD_CURRENT_JOINT_TORQUE, (c_double * 3)(1.0, 2.0, 3.0))
    assert [e.errorCode for e in lib.pop_errors()] == [hd.HD_FRAME_ERROR]
    np.testing.assert_array_equal(stub.applied_torque_mnm(), 0.0)
    lib.hdBeginFrame(h)
    lib.hdEndFrame(h)
    np.testing.assert_array_equal(stub.applied_torque_mnm(), 0.0)  # the refused torque never applies


def test_one_frame_per_servo_tick_and_nesting(lib: hd.HDLibrary, stub: hdstub.StubHD) -> None:
    h = lib.hdInitDevice(None)
    lib.hdEnable(hd.HD_FORCE_OUTPUT)
    seen: dict[str, list[int]] = {}
    done = threading.Event()

    def cb(_user: object) -> int:
        lib.pop_errors()
        # nested frames inside the open one: fine, the outermost end applies
        lib.hdBeginFrame(h)
        lib.hdBeginFrame(h)
        lib.hdSetDoublev(hd.HD_CURRENT_JOINT_TORQUE, (c_double * 3)(10.0, 0.0, 0.0))
        lib.hdEndFrame(h)
        lib.hdEndFrame(h)
        seen["nested"] = [e.errorCode for e in lib.pop_errors()]
        # a second frame in the same tick, as a zero-torque frame after an error would be
        lib.hdBeginFrame(h)
        lib.hdSetDoublev(hd.HD_CURRENT_JOINT_TORQUE, (c_double * 3)(0.0, 0.0, 0.0))
        lib.hdEndFrame(h)
        seen["second"] = [e.errorCode for e in lib.pop_errors()]
        done.set()
        return hd.HD_CALLBACK_DONE

    fn = hd.HDCallback(cb)
    lib.hdStartScheduler()
    try:
        lib.hdScheduleAsynchronous(fn, None, hd.HD_MAX_SCHEDULER_PRIORITY)
        assert done.wait(2.0)
    finally:
        lib.hdStopScheduler()
    assert seen["nested"] == []
    assert seen["second"] == [hd.HD_ILLEGAL_END, hd.HD_FRAME_ERROR, hd.HD_ILLEGAL_BEGIN]  # most recent first
    np.testing.assert_array_equal(stub.applied_torque_mnm(), [10.0, 0.0, 0.0])  # the zero never applied


def test_state_queries_follow_the_device_convention(lib: hd.HDLibrary, stub: hdstub.StubHD) -> None:
    lib.hdInitDevice(None)
    q, qd = np.array([0.2, 0.7, 1.1]), np.array([0.3, -0.1, 0.2])
    stub.set_state(q, qd)
    np.testing.assert_array_equal(lib.get_doubles(hd.HD_CURRENT_JOINT_ANGLES, 3), q)
    pos_mm = np.array(lib.get_doubles(hd.HD_CURRENT_POSITION, 3))
    np.testing.assert_allclose(pos_mm, tk.fk(q) * 1e3, atol=1e-9)
    vel_mm_s = np.array(lib.get_doubles(hd.HD_CURRENT_VELOCITY, 3))
    np.testing.assert_allclose(vel_mm_s, tk.jacobian(q) @ qd * 1e3, atol=1e-9)
    transform = lib.get_doubles(hd.HD_CURRENT_TRANSFORM, 16)
    np.testing.assert_allclose(transform[12:15], pos_mm)
    assert lib.get_doubles(hd.HD_NOMINAL_MAX_FORCE, 1) == (3.3,)
    assert lib.get_string(hd.HD_DEVICE_MODEL_TYPE) == "Stub Touch"
    assert lib.pop_errors() == []


# -- scheduler ---------------------------------------------------------------------------

def test_async_callback_runs_until_done(lib: hd.HDLibrary) -> None:
    calls: list[int] = []

    def cb(_user: object) -> int:
        calls.append(threading.get_ident())
        return hd.HD_CALLBACK_DONE if len(calls) >= 10 else hd.HD_CALLBACK_CONTINUE

    fn = hd.HDCallback(cb)
    lib.hdSetSchedulerRate(1000)
    lib.hdStartScheduler()
    try:
        handle = lib.hdScheduleAsynchronous(fn, None, hd.HD_MAX_SCHEDULER_PRIORITY)
        assert handle != hd.HD_INVALID_HANDLE
        assert lib.hdWaitForCompletion(handle, hd.HD_WAIT_INFINITE) == 0
        assert lib.hdWaitForCompletion(handle, hd.HD_WAIT_CHECK_STATUS) == 0
    finally:
        lib.hdStopScheduler()
    assert len(calls) == 10 and threading.get_ident() not in calls
    lib.hdUnschedule(handle)  # already finished: the library says invalid operation
    assert [e.errorCode for e in lib.pop_errors()] == [hd.HD_INVALID_OPERATION]


def test_callbacks_run_highest_priority_first(lib: hd.HDLibrary) -> None:
    order: list[str] = []
    done = threading.Event()

    def make(tag: str):
        def cb(_user: object) -> int:
            order.append(tag)
            if len(order) >= 2:
                done.set()
            return hd.HD_CALLBACK_DONE
        return hd.HDCallback(cb)

    low, high = make("low"), make("high")
    lib.hdScheduleAsynchronous(low, None, 10)
    lib.hdScheduleAsynchronous(high, None, hd.HD_MAX_SCHEDULER_PRIORITY)
    lib.hdStartScheduler()
    try:
        assert done.wait(2.0)
    finally:
        lib.hdStopScheduler()
    assert order == ["high", "low"]


def test_synchronous_call_runs_in_the_scheduler_thread(lib: hd.HDLibrary) -> None:
    me = threading.get_ident()
    assert lib.run_synchronous(threading.get_ident) == me  # scheduler stopped: runs right here
    lib.hdStartScheduler()
    try:
        assert lib.run_synchronous(threading.get_ident) != me
        with pytest.raises(ZeroDivisionError):
            lib.run_synchronous(lambda: 1 / 0)
    finally:
        lib.hdStopScheduler()


def test_scheduler_rate_is_validated(lib: hd.HDLibrary) -> None:
    lib.hdSetSchedulerRate(0)
    with pytest.raises(hd.HDError) as e:
        lib.raise_pending("hdSetSchedulerRate")
    assert e.value.code == hd.HD_INVALID_VALUE
    lib.hdSetSchedulerRate(500)
    assert lib.get_int(hd.HD_UPDATE_RATE) == 500
