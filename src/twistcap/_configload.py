"""Generic TOML-dict -> frozen dataclass loading with strict key and type checks.

Every problem becomes one :class:`InputError` naming the file and the dotted key, e.g.
``markers.toml: tracker.window_scale: expected a number, got 'big'``.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Literal, get_args, get_origin, get_type_hints

from .errors import InputError


def key_of(f: dataclasses.Field) -> str:
    """The TOML key of a dataclass field (``metadata['key']`` overrides, e.g. ``from``)."""
    return f.metadata.get("key", f.name)


def from_dict(cls: type, data: Any, where: str) -> Any:
    """Build dataclass ``cls`` from a TOML table, rejecting unknown keys and wrong types."""
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a table, got {type(data).__name__}")
    hints = get_type_hints(cls)
    fields = {key_of(f): f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise InputError(f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(fields))})")
    values = {}
    for key, f in fields.items():
        sub = f"{where}.{key}" if not where.endswith(":") else f"{where} {key}"
        if key in data:
            values[f.name] = convert(hints[f.name], data[key], sub)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise InputError(f"{sub}: required key missing")
    try:
        return cls(**values)
    except InputError as exc:
        # The dataclass names its field ("twist.frame_gap: ..." or "frame_gap: ..."): say it once, dotted.
        message = str(exc)
        path, _, table = where.rpartition(": ")
        if path and table and message.startswith(table + "."):
            raise InputError(f"{path}: {message}") from None
        if message.split(":", 1)[0] in fields:
            raise InputError(f"{where}.{message}" if not where.endswith(":") else f"{where} {message}") from None
        raise InputError(f"{where} {message}") from None


def convert(hint: Any, value: Any, where: str) -> Any:
    """Check and convert one TOML value against a type hint."""
    origin = get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = get_args(hint)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return convert(option, value, where)
            except InputError as exc:
                errors.append(str(exc))
        raise InputError(errors[0] if errors else f"{where}: invalid value")
    if origin is Literal:
        allowed = get_args(hint)
        if value not in allowed:
            raise InputError(f"{where}: expected one of {', '.join(map(repr, allowed))}, got {value!r}")
        return value
    if origin is tuple:
        args = get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise InputError(f"{where}: expected a list of {len(args)} values, got {len(value)}")
        return tuple(convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, where)
    if hint is bool:
        if not isinstance(value, bool):
            raise InputError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise InputError(f"{where}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {hint!r} at {where}")


def to_dict(obj: Any) -> Any:
    """Dataclass -> plain dict/list structure (for session.json and for writing TOML)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {key_of(f): to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    return obj


def to_toml(data: dict[str, Any]) -> str:
    """TOML text of a config dict (tomli-w); None values, which TOML cannot hold, are left out."""
    import tomli_w

    def drop_none(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: drop_none(v) for k, v in value.items() if v is not None}
        if isinstance(value, (list, tuple)):
            return [drop_none(v) for v in value]
        return value

    return tomli_w.dumps(drop_none(data))
