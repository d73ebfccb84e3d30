"""The pure-Python blend kernel of :class:`~reflexd.skills.fuzzy.RuleBase` (hot path).

Private to the skills package: :mod:`reflexd.skills.fuzzy` builds one kernel
per rule base with :func:`make_py_kernel` when it has at most
:data:`PY_KERNEL_MAX_CELLS` (rule, input) pairs; the numpy kernel for larger
bases and the log-domain fallback far outside every set are in ``RuleBase`` itself.

Hot path. :meth:`RuleBase.blend_into` is meant for the 1 kHz control tick.
For small bases (``R * n <= 80``) it runs a pure-Python float kernel,
specialised once per input count ``n`` when the base is built (a generated
function: unpacking ``n`` (centre, 1/width) pairs per rule beats any numpy
sequence at this size, because each numpy call costs ~0.5 us). Larger bases
use numpy ufuncs on buffers preallocated in ``__init__``. Neither allocates a
numpy array per call; the Python kernel creates only floats and one short
list (``x.tolist()``), which CPython frees at once by reference counting.
Measured on the development machine (2 cores, ``OPENBLAS_NUM_THREADS=1``,
``timeit`` best of 7 x 20000) for 12 rules x 3 inputs: ``blend_into`` 4.3 us
per call with the Python kernel (3.5 us of it in the kernel), 7.6 us with
the numpy kernel. The internal buffers make a ``RuleBase`` unsafe to share
between threads.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

#: Bases with at most this many (rule, input) pairs use the Python kernel;
#: measured crossover on the development machine is near 80.
PY_KERNEL_MAX_CELLS = 80


def make_py_kernel(n_in: int, two_sided: bool = False) -> Callable[..., float]:
    """Build the pure-Python blend kernel for ``n_in`` inputs.

    The generated function computes ``d_j = sum_i ((x_i - c_ij) * iw_ij)^2``
    for every rule by unpacking the rule's ``n_in`` (centre, inverse width)
    pairs, stores ``exp(d_min - d_j)`` normalised into ``out`` and returns
    ``d_min`` (inf when every ``d_j`` overflowed: the caller then takes the
    log-domain path). With ``two_sided`` each rule holds ``n_in`` triples
    (centre, inverse width below, inverse width above) and ``iw_ij`` is the
    one of the side ``x_i`` is on (above when ``x_i > c_ij``). Only the
    integer ``n_in`` and the flag enter the source.
    """
    if not (isinstance(n_in, int) and n_in >= 1):
        raise ValueError(f"n_in must be a positive int, got {n_in!r}")
    if two_sided:
        pairs = ", ".join(f"c{i}, w{i}, a{i}" for i in range(n_in))
    else:
        pairs = ", ".join(f"c{i}, w{i}" for i in range(n_in))
    xs = ", ".join(f"x{i}" for i in range(n_in)) + ","
    body = []
    for i in range(n_in):
        if two_sided:
            body.append(f"        z = x{i} - c{i}")
            body.append(f"        z *= a{i} if z > 0.0 else w{i}")
        else:
            body.append(f"        z = (x{i} - c{i}) * w{i}")
        body.append(f"        s {'=' if i == 0 else '+='} z * z")
    src = "\n".join(
        [
            "def kernel(xs, rules, d, out, exp, inf):",
            f"    {xs} = xs",
            "    m = inf",
            "    j = 0",
            f"    for ({pairs}) in rules:",
            *body,
            "        d[j] = s",
            "        j += 1",
            "        if s < m:",
            "            m = s",
            "    if m == inf:",
            "        return m",
            "    tot = 0.0",
            "    j = 0",
            "    for s in d:",
            "        v = exp(m - s)",
            "        out[j] = v",
            "        tot += v",
            "        j += 1",
            "    out *= 1.0 / tot",
            "    return m",
        ]
    )
    namespace: dict[str, Any] = {}
    exec(compile(src, f"<reflexd.skills.fuzzy kernel n={n_in} two_sided={two_sided}>", "exec"),
         namespace)
    return namespace["kernel"]
