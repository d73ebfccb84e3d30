"""The machine facts that decide whether a replay can be bit-identical, as a run
log records them in its metadata.

The controller's numbers are computed by numpy (its SIMD loops, chosen at import
from the CPU's features: ``numpy._core._multiarray_umath.__cpu_features__``,
``NPY_DISABLE_CPU_FEATURES`` turns some off), by OpenBLAS (its kernels, chosen
at load for a "core": ``openblas_get_corename()``, ``OPENBLAS_CORETYPE``
forces one), by scipy and by the C library's libm (whose ``exp``, ``sin`` ...
also pick FMA or AVX2 variants by the CPU). Two processes whose facts here
agree run the same kernels and give the same bits; when any differs, the last
bits may differ (and grow through the closed loop), so a replay is compared
within a tolerance instead.

:func:`machine_facts` returns them as metadata (``str -> str``), every key
under ``machine.``:

* ``machine.arch``: ``platform.machine()``.
* ``machine.cpu_vendor``, ``machine.cpu_model``: from ``/proc/cpuinfo``
  (``vendor_id`` and ``model name`` on x86, ``CPU implementer`` and ``CPU
  part`` on Arm), else ``platform.processor()``, else ``unknown``.
* ``machine.cpu_simd``: the CPU's SIMD flags from ``/proc/cpuinfo`` (x86:
  the ``sse*``, ``ssse3``, ``avx*``, ``fma*``, ``f16c``, ``amx*`` flags; Arm:
  ``Features``), sorted, space-separated.
* ``machine.libc``: ``platform.libc_ver()``, e.g. ``glibc 2.36``.
* ``machine.blas``: numpy's BLAS as built (``numpy.__config__``), name and version.
* ``machine.blas_core``: the core numpy's OpenBLAS runs, ``openblas_get_corename()``
  of the library found in ``/proc/self/maps`` (whatever prefix and suffix the
  build gives the symbol, e.g. ``scipy_openblas_get_corename64_``); ``unknown``
  when it is not OpenBLAS or cannot be asked.
* ``machine.numpy_simd``: the SIMD targets numpy's loops use: its baseline plus
  the dispatch targets enabled on this CPU.
* ``machine.scipy``: scipy's version (its kernels are part of the skill's path).
* ``machine.tick_formulas``: the revision of the control tick's formulas
  (:data:`reflexd.skills.kernels.FORMULAS`): code, not machine, but it decides
  the bits as the machine does, so it is compared with the machine's facts.
* ``machine.tick_kernels``: which implementation of them ran, ``c`` or
  ``python`` (:data:`reflexd.skills.kernels.KIND`). Recorded to explain, not
  compared: both give the same bits.
* ``machine.env``: the environment variables that steer those choices
  (``NPY_*CPU*``, ``OPENBLAS_*``, ``GOTO*``), ``NAME=value`` joined by ``; ``
  (empty when none is set). Recorded to explain, not compared: their effect
  shows in ``blas_core`` and ``numpy_simd``.

:data:`DECIDING_KEYS` names the facts :func:`differences` compares (with the
logger's ``numpy`` and ``python`` versions). Every function here reads, never
raises: a fact that cannot be found is ``unknown`` (and two ``unknown``\\ s
do not count as a match).
"""

from __future__ import annotations

import ctypes
import importlib.metadata
import os
import platform
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from reflexd.skills import kernels

__all__ = ["DECIDING_KEYS", "ENV_KEY", "PREFIX", "UNKNOWN", "describe", "differences", "machine_facts"]

PREFIX = "machine."
UNKNOWN = "unknown"
ENV_KEY = PREFIX + "env"
#: the metadata keys whose equality lets a replay demand bit-identity
DECIDING_KEYS = tuple(PREFIX + k for k in (
    "arch", "cpu_vendor", "cpu_model", "cpu_simd", "libc", "blas", "blas_core", "numpy_simd",
    "scipy", "tick_formulas")) + ("numpy", "python")

_X86_SIMD = ("sse", "ssse3", "avx", "fma", "f16c", "amx")
_CORENAME_SYMBOLS = tuple(f"{pre}openblas_get_corename{suf}" for pre in ("", "scipy_")
                          for suf in ("", "64_", "_64"))


def _cpuinfo(path: Path = Path("/proc/cpuinfo")) -> dict[str, str]:
    """The first processor's ``key: value`` lines of ``/proc/cpuinfo`` ({} when unreadable)."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return {}
    out: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if out:
                break  # the end of the first processor's block
            continue
        key, sep, value = line.partition(":")
        if sep:
            out.setdefault(key.strip(), value.strip())
    return out


def _cpu(info: Mapping[str, str]) -> dict[str, str]:
    vendor = info.get("vendor_id") or info.get("CPU implementer") or UNKNOWN
    model = info.get("model name") or (f"part {info['CPU part']}" if "CPU part" in info else "")
    if not model:
        model = platform.processor() or UNKNOWN
    if "flags" in info:
        simd = sorted(f for f in info["flags"].split() if f.startswith(_X86_SIMD))
    else:
        simd = sorted(info.get("Features", "").split())
    return {"cpu_vendor": vendor, "cpu_model": model, "cpu_simd": " ".join(simd) or UNKNOWN}


def _blas_build() -> str:
    cfg = getattr(getattr(np, "__config__", None), "CONFIG", None)
    try:
        blas = cfg["Build Dependencies"]["blas"]
        return f"{blas['name']} {blas.get('version', '')}".strip()
    except (TypeError, KeyError):
        return UNKNOWN


def _openblas_path(maps: Path = Path("/proc/self/maps")) -> str | None:
    """The loaded OpenBLAS that numpy uses: the one in numpy's folders, else the first."""
    try:
        lines = maps.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return None
    found = []
    for line in lines:
        parts = line.split(maxsplit=5)
        path = parts[5] if len(parts) == 6 else ""
        if "openblas" in os.path.basename(path).lower() and path not in found:
            found.append(path)
    numpy_dir = os.path.dirname(os.path.dirname(np.__file__))
    ours = [p for p in found if p.startswith(numpy_dir) and "numpy" in p]
    return (ours or found or [None])[0]


def _blas_core() -> str:
    path = _openblas_path()
    if path is None:
        return UNKNOWN
    try:
        lib = ctypes.CDLL(path)  # already loaded: this only finds it
    except OSError:
        return UNKNOWN
    for name in _CORENAME_SYMBOLS:
        fn = getattr(lib, name, None)
        if fn is not None:
            fn.restype, fn.argtypes = ctypes.c_char_p, []
            core = fn()
            return core.decode("ascii", "replace").strip() if core else UNKNOWN
    return UNKNOWN


def _numpy_simd() -> str:
    for mod in ("numpy._core._multiarray_umath", "numpy.core._multiarray_umath"):
        try:
            m = __import__(mod, fromlist=["__cpu_features__"])
            features, baseline = m.__cpu_features__, list(m.__cpu_baseline__)
            dispatch = [d for d in m.__cpu_dispatch__ if features.get(d)]
            return " ".join(baseline + dispatch) or "none"
        except (ImportError, AttributeError):
            continue
    return UNKNOWN


def _steering_env(environ: Mapping[str, str]) -> str:
    keys = sorted(k for k in environ if k.startswith(("OPENBLAS_", "GOTO"))
                  or (k.startswith("NPY_") and "CPU" in k))
    return "; ".join(f"{k}={environ[k]}" for k in keys)


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return UNKNOWN


def machine_facts(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """This process's facts (module docstring), as ``machine.*`` metadata keys.

    ``environ``: the environment to report under ``machine.env`` (default
    ``os.environ``; the kernels were chosen from the process's own at load).
    Never raises.
    """
    libc, libc_version = platform.libc_ver()
    facts = {"arch": platform.machine() or UNKNOWN, **_cpu(_cpuinfo()),
             "libc": f"{libc} {libc_version}".strip() or UNKNOWN, "blas": _blas_build(),
             "blas_core": _blas_core(), "numpy_simd": _numpy_simd(), "scipy": _version("scipy"),
             "tick_formulas": kernels.FORMULAS, "tick_kernels": kernels.KIND,
             "env": _steering_env(os.environ if environ is None else environ)}
    return {PREFIX + k: v for k, v in facts.items()}


def differences(recorded: Mapping[str, str], here: Mapping[str, str]) -> list[str]:
    """The :data:`DECIDING_KEYS` that differ between two sets of metadata, each as
    ``"key: recorded -> here"``; a fact missing on one side, or ``unknown`` on
    both, differs too. [] means the same kernels: bit-identity can be demanded."""
    out = []
    for key in DECIDING_KEYS:
        a, b = recorded.get(key), here.get(key)
        if a is None or b is None or a != b or a == UNKNOWN:
            out.append(f"{key.removeprefix(PREFIX)}: {a if a is not None else '(not recorded)'} -> "
                       f"{b if b is not None else '(not known)'}")
    return out


def describe(facts: Mapping[str, str]) -> str:
    """A one-line summary: CPU, its OpenBLAS core and numpy's SIMD targets."""
    if not any(k.startswith(PREFIX) for k in facts):
        return "a machine the log does not describe"
    get = lambda k: facts.get(PREFIX + k, UNKNOWN)  # noqa: E731
    return (f"{get('cpu_model')} ({get('cpu_vendor')}; OpenBLAS core {get('blas_core')}, "
            f"numpy SIMD {get('numpy_simd')})")
