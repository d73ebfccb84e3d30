"""The package's optional compiled kernels, loaded in one place for every layer.

The control tick's arithmetic has C implementations beside its Python code
(``reflexd.skills._ckernels``: the joint reference, the law, the DMP stepper;
``reflexd.daemon.safety._cchecks``: the supervisor's healthy-tick test;
``reflexd.drivers.touch._cmodel``: the Touch model's sample arrays;
``reflexd.sim_backend._csim``: the simulated Touch's write), built by
``pip install`` (``setup.py``). Each gives the bits of the Python code it
replaces (their tests compare them), so the choice is one of speed only.

:func:`load` imports one of them, or returns None when it is not built or when
the environment sets ``REFLEXD_KERNELS=python`` (read at each call; the modules
call it once, at import), which runs every layer on its Python code: for tests,
and for a reader who wants to step through the arithmetic in a debugger.
Imports nothing of the package.
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

__all__ = ["ENV_VAR", "load", "wanted"]

#: the environment variable that forces the Python code (value ``python``)
ENV_VAR = "REFLEXD_KERNELS"


def wanted() -> bool:
    """False when ``REFLEXD_KERNELS=python`` asks for the Python code."""
    return os.environ.get(ENV_VAR, "").strip().lower() != "python"


def load(name: str) -> ModuleType | None:
    """The compiled module ``name`` (a full module name), or None (not built, or not wanted)."""
    if not wanted():
        return None
    try:
        return importlib.import_module(name)
    except ImportError:
        return None
