"""The 3D Systems Touch: its model (kinematics, dynamics, URDFs) and the OpenHaptics backend.

The model modules are pure numpy; the backend loads ``libHD.so`` only when a
:class:`TouchArm` is opened, so importing any of these names loads no vendor
library.

Modules:

* ``kinematics`` -- closed-form kinematics of the first three joints, board
  and device frames.
* ``inertia`` -- the arm's parameters: mass properties, URDFs, joint
  conventions, limits.
* ``model`` -- the closed-form rigid-body model (kinematics and M, C, G) the
  controller uses (:class:`TouchModel`).
* ``openhaptics`` -- the ctypes binding of OpenHaptics' HD API and its error
  mapping.
* ``arm`` -- the Touch as an :class:`~reflexd.drivers.arm.Arm` (backend ``"touch"``).
* ``servo`` -- the ctypes side of the servo tick in C (``servo_shim.c``, built with
  the package as the extension ``_servo``).
* ``model_arm`` -- the base of every arm with the Touch's nominal model (the
  device's and its simulations').
* ``config`` -- the backend's configuration and the probe of ``reflexd devices``.
* ``data/`` -- the URDFs (see :func:`urdf_resource`).
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.drivers.touch.kinematics": ("DEFAULT_GEOMETRY", "DEFAULT_PLACEMENT", "BoardPlacement",
                                         "TouchGeometry", "board_to_device", "device_to_board", "fk",
                                         "ik", "jacobian", "within_limits"),
    "reflexd.drivers.touch.inertia": ("DEFAULT_INERTIA", "TIP_RADIUS_M", "TOUCH_LIMITS", "TouchInertia",
                                      "touch_limits", "urdf_resource"),
    "reflexd.drivers.touch.model": ("GRAVITY_M_S2", "TouchModel"),
    "reflexd.drivers.touch.openhaptics": ("CalibrationRequired", "HDCommError", "HDDeviceFault", "HDError",
                                          "HDForceError", "HDInitError", "HDLibraryError"),
    "reflexd.drivers.touch.arm": ("TOUCH_NOMINAL_MAX_FORCE_N", "ServoCallbackError", "TouchArm",
                                  "torque_limits_nm"),
    "reflexd.drivers.touch.config": ("TouchConfig", "probe"),
})
