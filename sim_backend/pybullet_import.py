"""PyBullet, imported without its build banner: the one place the simulator's
modules (:mod:`~reflexd.sim_backend.arm`, :mod:`~reflexd.sim_backend.gripper`) get
the ``pybullet`` module from.

The C module prints ``pybullet build time: <date>`` when it is first imported,
from C on file descriptor 2 (stderr; pybullet 3.2.7), so every command that loads
the simulator (``reflexd synth``, ``record --arm sim``, ``run``, ``demo``) began
with it, and no redirect of ``sys.stderr`` catches it. :func:`load` points fds 1
and 2 at temporary files around the import (both: which one a build prints on is
the build's choice), flushes C's stdio into them (``printf`` to a pipe or a file
is block-buffered and would otherwise come out at exit), and writes back whatever
else the import printed to where it was going: only the banner line is dropped,
anything else (a warning, an error) is still seen, and an import that fails
raises as before.

The redirect is process-wide for the import's few milliseconds: the simulator
modules are imported before a run's loop starts, when no other thread prints.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from types import ModuleType

__all__ = ["BANNER_PREFIX", "load"]

#: the start of the line the C module prints at import (dropped by :func:`load`)
BANNER_PREFIX = b"pybullet build time:"


def _flush_c_stdio() -> None:
    """``fflush(NULL)``: C's stdio buffers written out now, onto the fds they point at."""
    import ctypes

    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to ask: the banner may show, nothing worse
        pass


@contextlib.contextmanager
def _without_banner(fd: int, stream):
    """Fd ``fd`` into a temporary file for the block; then every line but the banner
    written to ``stream`` (the Python stream of that fd)."""
    try:
        stream.flush()
        saved = os.dup(fd)
    except (OSError, ValueError, AttributeError):  # no such fd (or no stream): nothing to hide
        yield
        return
    with tempfile.TemporaryFile() as caught:
        os.dup2(caught.fileno(), fd)
        try:
            yield
        finally:
            _flush_c_stdio()
            os.dup2(saved, fd)
            os.close(saved)
            caught.seek(0)
            rest = b"".join(line for line in caught.read().splitlines(keepends=True)
                            if not line.startswith(BANNER_PREFIX))
            if rest:  # what else the import printed: not ours to hide
                stream.write(rest.decode(errors="replace"))
                stream.flush()


def load() -> ModuleType:
    """The ``pybullet`` module, its import's banner dropped (module docstring)."""
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    with _without_banner(1, sys.stdout), _without_banner(2, sys.stderr):
        import pybullet
    return pybullet
