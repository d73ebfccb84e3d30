"""Build of the C extensions: ``reflexd.drivers.touch._servo`` (the Touch's servo
tick), ``reflexd.skills._ckernels`` (the control tick's joint reference, law and
DMP stepper), ``reflexd.drivers.touch._cmodel`` (the Touch model's sample arrays),
``reflexd.daemon.safety._cchecks`` (the supervisor's healthy-tick test),
``reflexd.sim_backend._csim`` (the simulated Touch's write around its PyBullet
calls) and ``reflexd.daemon.loop._idlepoll`` (the SCHED_IDLE pollers that keep the loop's
CPUs out of their idle state, ``run.idle_poll``).

Everything else about the package is in pyproject.toml. The extensions need only
a C compiler, the Python headers (``python3-dev``) and, for the tick's four,
numpy's headers (a build requirement: they read and make arrays through numpy's
C API, without the buffer protocol's per-array record); they link no vendor
library. All but the first are optional: where the tick's do not build, it runs
its Python float code (``reflexd.compiled``); without ``_idlepoll`` the realtime
report says the step is unsupported. ``_ckernels``, ``_cmodel`` and ``_csim`` are built
without floating-point contraction and without gcc's built-in math functions, so
that they compute the Python code's bits (no fused multiply-add, every
sin/cos/pow a libm call); ``_cchecks`` only compares, and is built the same way.
"""

import numpy
from setuptools import Extension, setup

_WARNINGS = ["-O2", "-Wall", "-Wextra", "-std=gnu11"]
#: the Python code's bits: no fused multiply-add, every math function a libm call
_EXACT_MATH = ["-ffp-contract=off", "-fno-builtin"]


def _tick_extension(name: str, source: str) -> Extension:
    """One of the control tick's optional extensions (numpy's C API, the shared header)."""
    return Extension(name, sources=[source], include_dirs=[numpy.get_include(), "reflexd/csrc"],
                     depends=["reflexd/csrc/rx_kernels.h"], extra_compile_args=_WARNINGS + _EXACT_MATH,
                     libraries=["m"], optional=True)


setup(ext_modules=[
    Extension("reflexd.drivers.touch._servo", sources=["drivers/touch/servo_shim.c"],
              extra_compile_args=_WARNINGS, libraries=["m"]),
    _tick_extension("reflexd.skills._ckernels", "skills/ckernels.c"),
    _tick_extension("reflexd.drivers.touch._cmodel", "drivers/touch/cmodel.c"),
    _tick_extension("reflexd.daemon.safety._cchecks", "daemon/safety/checks.c"),
    _tick_extension("reflexd.sim_backend._csim", "sim_backend/csim.c"),
    Extension("reflexd.daemon.loop._idlepoll", sources=["daemon/loop/idlepoll.c"],
              extra_compile_args=_WARNINGS, optional=True),
])
