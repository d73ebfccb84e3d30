"""Which numeric kernels the control tick runs: compiled, or Python floats.

The joint reference (:class:`~reflexd.skills.joint_reference.JointReference`)
and the TDE impedance law (:class:`~reflexd.skills.impedance.TdeImpedanceLaw`)
each have two implementations of their per-tick arithmetic for the 3-joint
Touch model:

* ``c``: the C extension ``reflexd.skills._ckernels`` (``skills/ckernels.c``),
  built by ``pip install`` with the package's other extension. One call per
  kernel per tick, reading and writing the arrays' data directly (numpy's C API, no
  buffer export, so no allocation): about 1 us
  each against 13-16 us for the Python kernels on this project's machine
  (``benchmarks/loop.py --lockstep-only``).
* ``python``: the float kernels in those modules, plain Python on floats.

Both compute the same bits: the C code is the Python code expression for
expression, compiled without floating-point contraction and with every math
function a libm call (``setup.py``); ``tests/skills/test_ckernels.py`` checks
it on random inputs and in closed loop. So a log replays bit-identically
whichever ran it, and the choice is a matter of speed only.

Why a C extension and not a JIT (numba) or Cython: the kernels are two short
functions of scalar arithmetic; a plain C extension needs only the C compiler
and Python headers the package already builds its servo shim with, adds no
dependency, costs nothing at start-up (no compilation cache to warm on a fresh
machine: numba would compile both at the first tick of every new process, about
a second, or keep a cache beside the package) and is compiled once at install.

Which is used: ``c`` when the extension imports, unless the environment sets
``REFLEXD_KERNELS=python`` (read once, at import: for tests and for a reader
who wants to step through the arithmetic in a debugger). A model other than the
Touch's (:class:`~reflexd.drivers.touch.model.TouchModel`, recognised by its
``kernel_constants`` method) always uses the Python kernels. :data:`KIND` says
which is active; every run log records it (``machine.tick_kernels``), with the
revision of the formulas both compute (:data:`FORMULAS`, ``machine.tick_formulas``),
which decides the bits as the machine's own facts do.
"""

from __future__ import annotations

from types import ModuleType

from reflexd import compiled as _compiled_modules

__all__ = ["ENV_VAR", "FORMULAS", "KIND", "compiled"]

#: the environment variable that forces the Python kernels (value ``python``)
ENV_VAR = _compiled_modules.ENV_VAR

#: The revision of the tick's formulas, which both kernels compute. Raised when a
#: formula changes the bits (a replay then compares within a tolerance): "2" takes
#: the IK's distance from the yaw axis as the square root of the sum of squares
#: (logs that record no revision computed it with ``math.hypot``).
FORMULAS = "2"

_MODULE = _compiled_modules.load("reflexd.skills._ckernels")

#: ``"c"`` when the compiled kernels run, else ``"python"``
KIND = "c" if _MODULE is not None else "python"


def compiled() -> ModuleType | None:
    """The compiled kernels' module (functions ``joint_reference`` and ``law``), or None."""
    return _MODULE
