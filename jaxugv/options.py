"""Options objects, one per concern, and the checks that guard them.

An options class is a frozen (hashable: part of the static :class:`jaxugv.Problem`) dataclass
deriving from :class:`Options`. It checks itself once, at construction, and a bad value raises
:class:`ConfigError` naming the value's **config key**: ``<GROUP>.<field>`` (``solver.tol``),
unless the field declares a key of its own with :func:`option` (``horizon_steps``,
``topology_max_neighbors``: keys SPEC §9 fixed at the top level). :meth:`Options.from_config`
builds one from a composed config: the fields are the keys, so a new option is one field, its
check and its use, plus its yaml default (``tests/test_options.py`` holds the yaml defaults to
the fields').

The concerns: :class:`jaxugv.ocp.options.SolverOptions` (``solver``),
:class:`jaxugv.formation.options.FormationOptions` (``formation``),
:class:`jaxugv.formation.options.ApfOptions` (``apf``, the topology and the neighbour search),
:class:`jaxugv.sim.options.DisturbanceOptions` (``disturbance``),
:class:`jaxugv.sim.options.FailureOptions` (``failure``); the study layer's run options are
:class:`jaxugv.studies.config.RunOptions`.

The scalar checks (:func:`fail`, :func:`number`, :func:`integer`, :func:`choice`,
:func:`boolean`) are the ones every config key of jaxugv is checked with, so that a message
always reads ``config key '<key>' = <value>: <why>``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

_ABSENT = object()


class ConfigError(ValueError):
    """A config value is invalid; the message names the key and the value."""


def fail(key: str, value: Any, why: str):
    """Raise :class:`ConfigError` ``config key 'key' = value: why``."""
    raise ConfigError(f"config key '{key}' = {value!r}: {why}")


def number(key: str, value, *, positive=False, nonneg=False) -> float:
    """A finite float (optionally ``> 0`` / ``>= 0``) or :class:`ConfigError`."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        fail(key, value, "must be a number")
    value = float(value)
    if not math.isfinite(value):
        fail(key, value, "must be finite")
    if positive and value <= 0:
        fail(key, value, "must be > 0")
    if nonneg and value < 0:
        fail(key, value, "must be >= 0")
    return value


def integer(key: str, value, *, minimum: int, maximum: int | None = None) -> int:
    """An integer in ``[minimum, maximum]`` (a float with an integral value is accepted)."""
    if isinstance(value, bool) or not (
        isinstance(value, numbers.Integral) or (isinstance(value, float) and value.is_integer())
    ):
        fail(key, value, "must be an integer")
    if int(value) < minimum:
        fail(key, value, f"must be >= {minimum}")
    if maximum is not None and int(value) > maximum:
        fail(key, value, f"must be <= {maximum}")
    return int(value)


def choice(key: str, value, allowed) -> str:
    """``value`` if it is one of ``allowed``."""
    if value not in allowed:
        fail(key, value, f"expected one of {', '.join(map(str, allowed))}")
    return value


def names(key: str, value, allowed) -> tuple[str, ...]:
    """A non-empty list of distinct entries of ``allowed``, as a tuple."""
    if isinstance(value, str) or not isinstance(value, list | tuple) or not value:
        fail(key, value, f"must be a non-empty list of {', '.join(map(str, allowed))}")
    for item in value:
        choice(key, item, allowed)
    if len(set(value)) < len(value):
        fail(key, value, "names an entry twice")
    return tuple(value)


def section(cfg: Mapping, name: str, known, config_file: str) -> Mapping:
    """``cfg[name]``: a mapping whose keys are all in ``known`` (else :class:`ConfigError`
    naming the first unknown one, ``config_file`` the yaml that shows the section)."""
    value = cfg.get(name)
    if not isinstance(value, Mapping):
        fail(name, value, f"must be a mapping (see conf/{config_file})")
    for k in value:
        if k not in known:
            fail(f"{name}.{k}", value[k], f"unknown key; expected some of {sorted(known)}")
    return value


def boolean(key: str, value) -> bool:
    """``value`` if it is ``True`` or ``False``."""
    if not isinstance(value, bool):
        fail(key, value, "must be true or false")
    return value


def lookup(cfg: Mapping, key: str, default=None):
    """``cfg`` at the dotted ``key`` (``apf.radius``: ``cfg["apf"]["radius"]``), or ``default``
    where a part is absent."""
    value = cfg
    for part in key.split("."):
        if not isinstance(value, Mapping) or part not in value:
            return default
        value = value[part]
    return value


def option(default, *, key: str | None = None):
    """A field with ``default`` whose config key is ``key`` (not ``<GROUP>.<name>``)."""
    return dataclasses.field(default=default, metadata={} if key is None else {"key": key})


@dataclass(frozen=True)
class Options:
    """Base of the options objects: config keys, :meth:`from_config`, :meth:`replace`.

    A subclass sets ``GROUP`` and checks its fields in ``__post_init__`` (normalising them with
    :meth:`_set`, e.g. an integral float to ``int``)."""

    GROUP: ClassVar[str] = ""

    @classmethod
    def key(cls, name: str) -> str:
        """The config key of field ``name``."""
        (field,) = (f for f in dataclasses.fields(cls) if f.name == name)
        return field.metadata.get("key", f"{cls.GROUP}.{name}")

    @classmethod
    def keys(cls) -> dict[str, str]:
        """``{field: config key}`` of every field."""
        return {f.name: cls.key(f.name) for f in dataclasses.fields(cls)}

    @classmethod
    def from_config(cls, cfg: Mapping, **overrides):
        """The options a composed config gives (each field read at its key; an absent key keeps
        the field's default; ``overrides`` win)."""
        values = {name: lookup(cfg, key, _ABSENT) for name, key in cls.keys().items()}
        given = {name: v for name, v in values.items() if v is not _ABSENT}
        return cls(**{**given, **overrides})

    def replace(self, **changes):
        """A copy with ``changes`` (checked again)."""
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        """``{field: value}`` (the manifest's record of the options)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def _set(self, name: str, value) -> None:
        """Normalise field ``name`` of this frozen instance (construction only)."""
        object.__setattr__(self, name, value)

    def _integer(self, name: str, *, minimum: int, optional: bool = False) -> None:
        """Field ``name`` is an integer ``>= minimum`` (or None, ``optional``)."""
        value = getattr(self, name)
        if not (optional and value is None):
            self._set(name, integer(self.key(name), value, minimum=minimum))

    def _number(self, name: str, **checks) -> None:
        """Field ``name`` is a finite number (``positive``, ``nonneg``)."""
        self._set(name, number(self.key(name), getattr(self, name), **checks))

    def _choice(self, name: str, allowed) -> None:
        """Field ``name`` is one of ``allowed``."""
        choice(self.key(name), getattr(self, name), allowed)

    def _boolean(self, name: str, *, optional: bool = False) -> None:
        """Field ``name`` is a bool (or None, ``optional``)."""
        value = getattr(self, name)
        if not (optional and value is None):
            boolean(self.key(name), value)
