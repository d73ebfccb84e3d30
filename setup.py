"""Build of the C extension ``reflexd.drivers.touch._servo`` (the Touch's servo tick).

Everything else about the package is in pyproject.toml. The extension needs only
a C compiler and the Python headers (``python3-dev``); it links no vendor library.
"""

from setuptools import Extension, setup

setup(ext_modules=[
    Extension(
        "reflexd.drivers.touch._servo",
        sources=["drivers/touch/servo_shim.c"],
        extra_compile_args=["-O2", "-Wall", "-Wextra", "-std=gnu11"],
        libraries=["m"],
    ),
])
