"""Progress bars for the long steps (``synth``, ``learn``, ``record``, ``demo`` and
the benchmarks), drawn with tqdm on stderr.

A bar is drawn only when stderr is a terminal (tqdm's ``disable=None``): piped,
redirected to a file, in a test or under systemd, nothing of it appears and
stdout, the commands' results, is untouched either way. A finished bar is
cleared (``leave=False``): the summary line that follows says what was done.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any, TextIO

__all__ = ["progress", "write"]


def progress(iterable: Iterable[Any] | None = None, *, total: int | None = None, desc: str | None = None,
             unit: str = "it", file: TextIO | None = None) -> Any:
    """A tqdm bar over ``iterable`` (or ``total`` steps, advanced with ``.update()``),
    on ``file`` (default stderr), drawn only when that is a terminal."""
    from tqdm import tqdm

    tqdm.monitor_interval = 0  # no monitor thread: a bar must not add a thread to a timed loop
    return tqdm(iterable, total=total, desc=desc, unit=unit, file=sys.stderr if file is None else file,
                disable=None, leave=False, dynamic_ncols=True)


def write(text: str) -> None:
    """``print(text)`` to stdout without breaking a bar being drawn (tqdm clears and
    redraws it around the line)."""
    from tqdm import tqdm

    tqdm.write(text, file=sys.stdout)
