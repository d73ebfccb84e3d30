"""Package surfaces: every package's ``__all__`` resolves, lazily, to the module that defines it.

Which libraries importing a package may load (none of pybullet, bleak,
python-can, pyserial, matplotlib) is checked in
``tests/daemon/test_backends.py::test_importing_reflexd_imports_no_device_library``.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import subprocess
import sys
import types
from pathlib import Path

import pytest

from reflexd.surface import lazy_surface

ROOT = Path(__file__).resolve().parents[2]
PACKAGE_DIRS = {"reflexd": "reflexd", "daemon": "reflexd.daemon", "drivers": "reflexd.drivers",
                "skills": "reflexd.skills", "sim_backend": "reflexd.sim_backend"}


def _packages() -> dict[str, Path]:
    out = {}
    for top, name in PACKAGE_DIRS.items():
        for init in sorted((ROOT / top).rglob("__init__.py")):
            rel = init.parent.relative_to(ROOT / top).parts
            out[".".join((name, *rel))] = init.parent
    return out


PACKAGES = _packages()


def _submodules(folder: Path) -> set[str]:
    """The names of a package's direct submodules and subpackages."""
    return ({p.stem for p in folder.glob("*.py") if p.name != "__init__.py"}
            | {p.name for p in folder.iterdir() if (p / "__init__.py").is_file()})


def _table(name: str) -> dict[str, tuple[str, ...]]:
    """The module -> names table the package's ``__init__`` hands to ``lazy_surface``, read
    from the source (what a test imported before cannot change it)."""
    tree = ast.parse((PACKAGES[name] / "__init__.py").read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and ast.unparse(n.func) == "lazy_surface"]
    assert len(calls) == 1, f"{name}: expected one lazy_surface(...) call"
    return ast.literal_eval(calls[0].args[1])


def test_every_package_is_found() -> None:
    assert {"reflexd", "reflexd.daemon.runlog", "reflexd.drivers.mitcan",
            "reflexd.sim_backend.demonstrator", "reflexd.skills"} <= PACKAGES.keys()


@pytest.mark.parametrize("name", sorted(PACKAGES))
def test_every_public_name_resolves_to_where_it_is_defined(name: str) -> None:
    pkg = importlib.import_module(name)
    where = {n: module for module, names in _table(name).items() for n in names}
    assert pkg.__all__, f"{name} has no public names"
    assert set(where) <= set(pkg.__all__)
    for module in set(where.values()):
        assert module.startswith(name + "."), f"{name} lists names of {module}, outside the package"
    assert len(set(pkg.__all__)) == len(pkg.__all__), f"{name}.__all__ lists a name twice"
    for public in pkg.__all__:
        value = getattr(pkg, public)
        if isinstance(value, types.ModuleType):
            assert value.__name__ == f"{name}.{public}"
        elif inspect.isclass(value) or inspect.isfunction(value):
            # the defining module, not one that imports the name from elsewhere
            assert value.__module__ == where[public], f"{name}.{public} is from {value.__module__}"
        namespace = {}
        exec(f"from {name} import {public}", namespace)  # noqa: S102 - the statement users write
        assert namespace[public] is value


@pytest.mark.parametrize("name", sorted(PACKAGES))
def test_an_unknown_name_is_an_attribute_error_naming_the_package(name: str) -> None:
    pkg = importlib.import_module(name)
    with pytest.raises(AttributeError, match=f"module '{name}' has no attribute 'no_such_name'"):
        pkg.no_such_name  # noqa: B018
    with pytest.raises(ImportError, match="no_such_name"):
        exec(f"from {name} import no_such_name", {})  # noqa: S102
    assert not hasattr(pkg, "no_such_name")


@pytest.mark.parametrize("name", sorted(PACKAGES))
def test_dir_lists_the_public_names_before_they_are_used(name: str) -> None:
    listed = dir(importlib.import_module(name))
    assert set(importlib.import_module(name).__all__) <= set(listed)
    assert listed == sorted(listed)


@pytest.mark.parametrize("name", sorted(PACKAGES))
def test_no_public_name_is_the_name_of_another_submodule(name: str) -> None:
    """Importing ``pkg.x`` binds ``x`` in ``pkg`` to the module, so a function ``x`` of
    the surface would be the function or the module depending on import order."""
    submodules = _submodules(PACKAGES[name])
    for module, names in _table(name).items():
        for public in set(names) & submodules:
            assert module == f"{name}.{public}", f"{name}.{public} (of {module}) shadows a submodule"


@pytest.mark.parametrize("name", sorted(PACKAGES))
def test_the_docstring_names_every_public_module(name: str) -> None:
    doc = importlib.import_module(name).__doc__ or ""
    missing = sorted(m for m in _submodules(PACKAGES[name])
                     if not m.startswith("_") and f"``{m}``" not in doc and f":mod:`{name}.{m}`" not in doc)
    assert not missing, f"{name}'s docstring does not list {missing}"


@pytest.mark.parametrize("name", sorted(PACKAGES))
def test_importing_a_package_imports_none_of_its_modules(name: str) -> None:
    code = (f"import sys, {name}\n"
            "print(' '.join(sorted(m for m in sys.modules if m.startswith('reflexd'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         timeout=60).stdout.split()
    parents = {".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 2)}
    assert set(out) == parents | {"reflexd.surface"}, sorted(set(out) - parents)


def test_the_console_script_entry_point_loads_main() -> None:
    from importlib.metadata import entry_points

    (ep,) = [e for e in entry_points(group="console_scripts") if e.name == "reflexd"]
    assert ep.value == "reflexd.daemon.cli:main"
    from reflexd.daemon.cli.commands import main

    assert ep.load() is main
    out = subprocess.run([sys.executable, "-c", "from reflexd.daemon.cli import main; main(['--version'])"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip().startswith("reflexd ")


# -- lazy_surface itself -----------------------------------------------------------

def _package(name: str, monkeypatch: pytest.MonkeyPatch, surface: dict[str, tuple[str, ...]]):
    pkg = types.ModuleType(name)
    pkg.__getattr__, pkg.__dir__, pkg.__all__ = lazy_surface(name, surface)
    monkeypatch.setitem(sys.modules, name, pkg)
    return pkg


def test_a_name_is_imported_once_and_then_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    pkg = _package("fake_pkg", monkeypatch, {"json": ("dumps", "loads"), "fake_pkg.json": ("json",)})
    assert pkg.__all__ == ["dumps", "loads", "json"]
    assert "dumps" not in vars(pkg)
    import json

    assert pkg.dumps is json.dumps and vars(pkg)["dumps"] is json.dumps
    monkeypatch.setitem(sys.modules, "fake_pkg.json", json)
    assert pkg.json is json  # a name listed under its own submodule is that module


def test_a_name_listed_twice_is_refused() -> None:
    with pytest.raises(ValueError, match="'dumps' listed under json and pickle"):
        lazy_surface("fake_pkg", {"json": ("dumps",), "pickle": ("dumps",)})
