"""Configuration sections derived from a component's own settings dataclass.

A component (the supervisor, the simulated arm, the Touch, the MYO) defines
its settings once, as a frozen dataclass whose fields carry their units in
their names, their defaults, and their ranges
(:func:`reflexd.checks.bounded`). :func:`derived_section` builds from it the
frozen dataclass of one TOML section: one field per key (in the order given),
with the component field's type and default. Constructing the section checks
every key by its type and range (a ``float`` is a finite number, an ``int`` an
integer, a ``bool`` true or false, a ``str`` a non-empty string, a ``Path`` a
path, an enum one of its values, ``X | None`` also ``"none"``), each error a
:class:`~reflexd.daemon.config.values.ConfigError` naming ``section.key``;
rules that tie several fields together are the component's own and are checked
when :meth:`DerivedSection.build` builds it. The keys a run owns (its rate, a
skill's start pose) are not section keys: the caller passes them to ``build``.
"""

from __future__ import annotations

import dataclasses
import enum
import re
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

from reflexd.checks import Bounds, bounds_of
from reflexd.daemon.config.values import (
    ConfigError,
    check_bool,
    check_enum,
    check_integer,
    check_number,
    check_path,
    check_text,
    set_field,
)

__all__ = ["DerivedSection", "Key", "check_value", "derived_section"]


@dataclasses.dataclass(frozen=True)
class Key:
    """A section key that is spelt unlike its component field, or whose value
    needs a check its type does not say.

    Attributes:
        field: the component's field the key sets.
        check: ``check(dotted_key, value) -> value`` raising ConfigError, or None
            (the key is checked by its field's type and range).
    """

    field: str
    check: Callable[[str, Any], Any] | None = None


def _optional(tp: Any) -> tuple[Any, bool]:
    """``(T, True)`` for ``T | None``, else ``(tp, False)``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def check_value(key: str, value: Any, tp: Any, bounds: Bounds | None) -> Any:
    """``value`` checked against the type ``tp`` (a field's resolved annotation)
    and ``bounds``, in its normal form.

    Raises:
        ConfigError: naming ``key``.
        TypeError: a type this loader does not read (a programming error).
    """
    inner, optional = _optional(tp)
    if value is None and optional:
        return None
    if inner is bool:
        return check_bool(key, value)
    if inner is int:
        return check_integer(key, value, bounds or Bounds(), optional=optional)
    if inner is float:
        return check_number(key, value, bounds or Bounds(), optional=optional)
    if inner is str:
        return check_text(key, value, optional=optional)
    if inner is Path:
        return check_path(key, value, optional=optional)
    if isinstance(inner, type) and issubclass(inner, enum.StrEnum):
        return check_enum(key, value, inner)
    raise TypeError(f"{key}: no configuration check for a value of type {tp!r}")


class DerivedSection:
    """Base of the sections :func:`derived_section` builds.

    Class attributes: ``SECTION`` (the TOML table's name), ``COMPONENT`` (the
    settings dataclass), ``FIELDS`` (key -> component field), ``OPTIONAL_KEYS``
    and ``PATH_KEYS`` (keys that may be ``"none"``, keys holding paths).
    """

    SECTION: ClassVar[str]
    COMPONENT: ClassVar[type]
    FIELDS: ClassVar[Mapping[str, str]]
    OPTIONAL_KEYS: ClassVar[frozenset[str]]
    PATH_KEYS: ClassVar[frozenset[str]]
    _CHECKS: ClassVar[Mapping[str, Callable[[Any], Any]]]
    _TRIAL: ClassVar[Mapping[str, Any] | None]

    def __post_init__(self) -> None:
        for key, check in self._CHECKS.items():
            set_field(self, key, check(getattr(self, key)))
        if self._TRIAL is not None:
            self.build(**self._TRIAL)

    def values(self) -> dict[str, Any]:
        """This section's values by the component's field names
        (``obstacles_board_m``, not the key ``obstacles_m``)."""
        return {f: getattr(self, k) for k, f in self.FIELDS.items()}

    def build(self, **extra: Any) -> Any:
        """The component's settings: these keys' values, with ``extra`` setting
        (or replacing) component fields that are not keys of this section.

        Raises:
            ConfigError: the component refuses a value; the key is named when
                the component's message names its field.
        """
        kwargs = {**self.values(), **extra}
        try:
            return self.COMPONENT(**kwargs)
        except ValueError as e:
            if isinstance(e, ConfigError):
                raise
            raise ConfigError(self._key_of(str(e)), str(e)) from None

    @classmethod
    def _key_of(cls, message: str) -> str:
        """``section.key`` for a component message ``"<Class>.<field>..."``, else ``section``."""
        m = re.match(rf"{cls.COMPONENT.__name__}\.(\w+)", message)
        by_field = {f: k for k, f in cls.FIELDS.items()}
        if m and m.group(1) in by_field:
            return f"{cls.SECTION}.{by_field[m.group(1)]}"
        return cls.SECTION


def derived_section(section: str, component: type, keys: Sequence[str | tuple[str, Key]], *,
                    trial: Mapping[str, Any] | None = None) -> type:
    """The frozen dataclass of the TOML table ``[section]``, derived from the dataclass ``component``.

    Args:
        section: the table's name, the prefix of every key in messages.
        component: the settings dataclass whose fields the keys set.
        keys: the section's keys in order: a field's name (the key is the
            field), or ``(key, Key(field, check))``.
        trial: when given, constructing the section also builds the component
            with these fields replaced (those it can check only for a run, such
            as a device address), so rules across keys fail at load time.

    Subclass the result to name it, document it and add methods; it is a
    :class:`DerivedSection`.
    """
    hints = typing.get_type_hints(component)
    by_name = {f.name: f for f in dataclasses.fields(component)}
    fields: dict[str, str] = {}
    checks: dict[str, Callable[[Any], Any]] = {}
    spec: list[tuple[str, Any, Any]] = []
    for entry in keys:
        key, how = (entry, Key(entry)) if isinstance(entry, str) else entry
        f = by_name[how.field]
        tp = hints[how.field]
        if how.check is not None:
            checks[key] = (lambda c, k: lambda v: c(k, v))(how.check, f"{section}.{key}")
        else:
            checks[key] = (lambda k, t, b: lambda v: check_value(k, v, t, b))(f"{section}.{key}", tp,
                                                                              bounds_of(f))
        fields[key] = how.field
        spec.append((key, tp, dataclasses.field(default=f.default)))
    optional = frozenset(k for k, f in fields.items() if _optional(hints[f])[1])
    paths = frozenset(k for k, f in fields.items() if _optional(hints[f])[0] is Path)
    name = "".join(w.capitalize() for w in section.split("_")) + "Keys"
    return dataclasses.make_dataclass(
        name, spec, bases=(DerivedSection,), frozen=True,
        namespace={"SECTION": section, "COMPONENT": component, "FIELDS": fields, "OPTIONAL_KEYS": optional,
                   "PATH_KEYS": paths, "_CHECKS": checks, "_TRIAL": trial})
