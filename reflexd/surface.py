"""A package's public names, imported on first use (PEP 562).

A package ``__init__`` lists, for each of its modules, the public names that
module defines, and hands the table to :func:`lazy_surface`::

    __getattr__, __dir__, __all__ = lazy_surface(__name__, {
        "reflexd.drivers.arm": ("Arm", "ArmLimits"),
        "reflexd.drivers.emg": ("Emg",),
    })

Importing the package then imports none of those modules: ``from
reflexd.drivers import Arm`` imports ``reflexd.drivers.arm`` (and what it
imports) and nothing else. A package stays as cheap to import as its
``__init__`` is short, which matters where a fresh interpreter must start fast
(the run log's writer process) or must not load a vendor library it does not
use (pybullet, bleak, python-can, pyserial, matplotlib).

A public name must not be the name of one of the package's submodules unless
it is that submodule: importing ``pkg.name`` binds ``name`` in the package to
the module, so ``from pkg import name`` would give the function or the module
depending on what ran first.

Imports nothing of reflexd; usable from every layer.
"""

from __future__ import annotations

import importlib
import sys

TYPE_CHECKING = False
if TYPE_CHECKING:  # typing costs milliseconds a fresh writer process need not spend
    from collections.abc import Callable, Mapping, Sequence
    from typing import Any

__all__ = ["lazy_surface"]


def lazy_surface(package: str, surface: Mapping[str, Sequence[str]]
                 ) -> tuple[Callable[[str], Any], Callable[[], list[str]], list[str]]:
    """The ``__getattr__``, ``__dir__`` and ``__all__`` of ``package``.

    Args:
        package: the package's ``__name__``.
        surface: absolute module name -> the public names it defines, in the
            order ``__all__`` lists them. A name ``n`` listed under the module
            ``f"{package}.{n}"`` stands for that submodule itself.

    Returns:
        ``(__getattr__, __dir__, __all__)``. ``__getattr__(name)`` imports the
        module that defines ``name``, stores the value in the package's
        namespace (so it is looked up only once) and returns it; for any other
        name it raises :class:`AttributeError` naming the package, as a module
        without ``__getattr__`` does. It raises whatever importing the module
        raises (e.g. :class:`ImportError` for a missing optional library).
        ``__dir__()`` is the package's namespace and its public names, sorted.

    Raises:
        ValueError: a name is listed twice.
    """
    where: dict[str, str] = {}
    for module, names in surface.items():
        for name in names:
            if name in where:
                raise ValueError(f"{package}: {name!r} listed under {where[name]} and {module}")
            where[name] = module

    def __getattr__(name: str) -> Any:
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        loaded = importlib.import_module(module)
        value = loaded if module == f"{package}.{name}" else getattr(loaded, name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted({*vars(sys.modules[package]), *where})

    return __getattr__, __dir__, list(where)
