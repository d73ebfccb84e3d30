"""Build of the C extensions: ``reflexd.drivers.touch._servo`` (the Touch's servo
tick) and ``reflexd.skills._ckernels`` (the control tick's joint reference and law).

Everything else about the package is in pyproject.toml. The extensions need only
a C compiler and the Python headers (``python3-dev``); they link no vendor library.
``_ckernels`` is optional: where it does not build, the tick runs its Python float
kernels (``reflexd.skills.kernels``). It is built without floating-point
contraction and without gcc's built-in math functions, so that it computes
the Python kernels' bits (no fused multiply-add, every sin/cos/pow a libm call).
"""

from setuptools import Extension, setup

setup(ext_modules=[
    Extension(
        "reflexd.drivers.touch._servo",
        sources=["drivers/touch/servo_shim.c"],
        extra_compile_args=["-O2", "-Wall", "-Wextra", "-std=gnu11"],
        libraries=["m"],
    ),
    Extension(
        "reflexd.skills._ckernels",
        sources=["skills/ckernels.c"],
        extra_compile_args=["-O2", "-Wall", "-Wextra", "-std=gnu11", "-ffp-contract=off", "-fno-builtin"],
        libraries=["m"],
        optional=True,
    ),
])
