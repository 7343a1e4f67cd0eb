"""One (de)serialiser for every config dataclass: ``to_dict`` for ``config.json`` and the chain's state,
``from_dict`` to read them back (nested configs, tuples, ``Literal`` choices checked), and ``check`` for
the ``Literal`` fields of a config being built, so a misspelt option is one line, not a silent default.
"""
from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar

from vitrina.errors import VitrinaError

C = TypeVar("C")


def to_dict(config) -> dict:
    """A config dataclass as JSON-ready values (tuples become lists, paths strings)."""
    return jsonable(dataclasses.asdict(config))


def jsonable(value):
    """``value`` with tuples as lists, paths as strings and NumPy values as Python ones: what
    ``json.dumps`` takes (configs, reports, the chain's state)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "tolist") and type(value).__module__ == "numpy":  # arrays and scalars, without importing numpy
        return value.tolist()
    return value


def from_dict(cls: type[C], data: dict, where: str = "config") -> C:
    """``cls`` from what :func:`to_dict` wrote; unknown keys, wrong types and choices are one line."""
    if not isinstance(data, dict):
        raise VitrinaError(f"{where}: expected an object of {cls.__name__} settings, found {type(data).__name__}")
    data = {current_name(k): v for k, v in data.items()}  # nested configs: their own from_dict renames
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise VitrinaError(f"{where}: unknown {cls.__name__} settings: {', '.join(unknown)}")
    return cls(**{name: _value(hints[name], value, f"{where}.{name}") for name, value in data.items()})


def current_name(key):
    """A setting's name as older vitrina releases wrote it (British "colour") as it is now."""
    return key.replace("colour", "color") if isinstance(key, str) else key


def current_names(data):
    """``data`` (a raw ``config.json``) with :func:`current_name` applied to every key, nested objects
    included, so old run folders still read."""
    if isinstance(data, dict):
        return {current_name(k): current_names(v) for k, v in data.items()}
    if isinstance(data, list):
        return [current_names(v) for v in data]
    return data


def _value(hint, value, where: str):
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        errors = []
        for option in options:
            try:
                return _value(option, value, where)
            except VitrinaError as exc:
                errors.append(str(exc))
        raise VitrinaError(errors[0])
    if origin is Literal:
        if value not in args:
            raise VitrinaError(f"{where} is {value!r}; choose one of: {', '.join(map(repr, args))}")
        return value
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, where)
    if hint is tuple or origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise VitrinaError(f"{where} is {value!r}, not a list")
        inner = args[0] if args and (len(args) == 2 and args[1] is Ellipsis) else None
        if args and inner is None:
            if len(args) != len(value):
                raise VitrinaError(f"{where} has {len(value)} values, expected {len(args)}")
            return tuple(_value(a, v, where) for a, v in zip(args, value))
        return tuple(_value(inner, v, where) if inner is not None else _untyped(v) for v in value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise VitrinaError(f"{where} is {value!r}, not a number")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise VitrinaError(f"{where} is {value!r}, not a whole number")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise VitrinaError(f"{where} is {value!r}, not true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise VitrinaError(f"{where} is {value!r}, not text")
        return value
    if hint is Path:
        return Path(value)
    if hint is dict or origin is dict:
        if not isinstance(value, dict):
            raise VitrinaError(f"{where} is {value!r}, not an object")
        return dict(value)
    return value if hint is Any else _untyped(value)


def _untyped(value):
    """A bare ``tuple`` field's items: JSON lists back to the tuples the defaults hold."""
    return tuple(_untyped(v) for v in value) if isinstance(value, list) else value


def check(config) -> None:
    """Raise one line for a ``Literal`` field of ``config`` holding a value it does not allow."""
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        hint = hints[f.name]
        allowed = _literal_values(hint)
        value = getattr(config, f.name)
        if allowed is not None and value not in allowed and not (value is None and _optional(hint)):
            raise VitrinaError(f"{f.name} {value!r}: choose one of: {', '.join(map(repr, sorted(allowed, key=str)))}")


def _literal_values(hint) -> set | None:
    if typing.get_origin(hint) is Literal:
        return set(typing.get_args(hint))
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            if typing.get_origin(arg) is Literal:
                return set(typing.get_args(arg))
    return None


def _optional(hint) -> bool:
    return typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in typing.get_args(hint)


def override(config: C, assignments: list[str], flag: str = "--set") -> C:
    """``config`` with ``NAME=VALUE`` assignments applied (``field.sh_degree=1`` reaches a nested
    config; VALUE is JSON, or text for a text setting), checked as :func:`from_dict` checks."""
    data = to_dict(config)
    for assignment in assignments:
        name, sep, text = assignment.partition("=")
        if not sep or not name.strip():
            raise VitrinaError(f"{flag} {assignment}: expected NAME=VALUE, e.g. {flag} lr=0.2")
        try:
            value = json.loads(text)
        except ValueError:
            value = text  # a bare word: a text setting such as box=points
        *path, last = name.strip().split(".")
        target = data
        for part in path:
            if not isinstance(target.get(part), dict):
                raise VitrinaError(f"{flag} {assignment}: {type(config).__name__} has no settings group '{part}'")
            target = target[part]
        if last not in target:
            raise VitrinaError(f"{flag} {assignment}: unknown setting '{name}'; see docs or the config's fields")
        target[last] = value
    return from_dict(type(config), data, flag)
