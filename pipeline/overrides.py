"""Settings as text and back: a profile as JSON (a stage's record) and read back from it, and
key=value overrides (`make ... SET=`, `--set`) typed from the fields and checked by their rules."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import shlex
import types
import typing
from typing import Any, Literal

from fieldrules import check_value
from pipeline.config import OVERRIDE_MARK

__all__ = [
    "OVERRIDES_ENV",
    "folder_name",
    "from_dict",
    "override",
    "override_items",
    "setting_keys",
    "to_json",
]

OVERRIDES_ENV = "CCW_SET"
"""The environment variable through which Make hands SET to every stage (never through a shell
command line, which a value could break out of)."""


def to_json(config: Any) -> str:
    """A dataclass (nested ones included) as stable, indented JSON."""
    return json.dumps(dataclasses.asdict(config), indent=2, sort_keys=True) + "\n"


def from_dict(cls: type, data: dict[str, Any], path: str = "") -> Any:
    """The dataclass cls (nested ones included) from its to_json form; ValueError, one line
    naming the setting (`path` its prefix, e.g. "env."), if it does not fit."""
    if not isinstance(data, dict):
        raise ValueError(
            f"{path.rstrip('.') or cls.__name__} = {data!r}: must be a section of settings"
        )
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{path}{sorted(unknown)[0]}: {cls.__name__} has no such setting")
    values = {}
    for k, v in data.items():
        check_value(cls, k, v, f"{path}{k}")
        values[k] = _typed(hints[k], v, f"{path}{k}.")
    return cls(**values)


def _typed(tp: Any, value: Any, path: str = "") -> Any:
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, path)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (types.UnionType, typing.Union):
        if value is None:
            return None
        return _typed(next(a for a in args if a is not type(None)), value, path)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_typed(args[0], v) for v in value)
        return tuple(_typed(a, v) for a, v in zip(args, value, strict=True))
    if tp is float and isinstance(value, int):
        return float(value)
    return value


def setting_keys(cls: type, prefix: str = "") -> list[str]:
    """Every leaf setting of a settings dataclass, as dotted keys (e.g. ccwnet.train.epochs)."""
    keys = []
    for f in dataclasses.fields(cls):
        tp = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(tp):
            keys += setting_keys(tp, f"{prefix}{f.name}.")
        else:
            keys.append(f"{prefix}{f.name}")
    return keys


def _parse(tp: Any, text: str, key: str) -> Any:
    """A command-line value as the field's type; ValueError naming the key."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (types.UnionType, typing.Union):
        if text.strip().lower() in ("none", "null"):
            return None
        return _parse(next(a for a in args if a is not type(None)), text, key)
    if origin is Literal:  # choices: the text as their type, checked against them later
        return _parse(type(args[0]), text, key)
    if tp is bool:
        value = text.strip().lower()
        if value not in ("true", "false", "1", "0", "yes", "no"):
            raise ValueError(f"{key} = {text!r}: must be true or false")
        return value in ("true", "1", "yes")
    if tp in (int, float):
        try:
            number = float(text)
        except ValueError:
            raise ValueError(f"{key} = {text!r}: must be a number") from None
        if tp is int:
            if not number.is_integer():
                raise ValueError(f"{key} = {text!r}: must be a whole number")
            return int(number)
        return number
    if tp is str:
        return text
    if origin is tuple:
        if text.strip().startswith("["):  # JSON, for tuples of tuples such as head_costs
            try:
                return _typed(tp, json.loads(text))
            except (json.JSONDecodeError, TypeError, ValueError) as err:
                raise ValueError(
                    f"{key} = {text!r}: not a list of the field's values ({err})"
                ) from None
        items = [t.strip() for t in text.split(",") if t.strip()]
        return _typed_items(tp, items, key)
    raise ValueError(f"{key}: settings of type {tp} cannot be set from the command line")


def _typed_items(tp: Any, items: list[str], key: str) -> tuple:
    args = typing.get_args(tp)
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(_parse(args[0], i, key) for i in items)
    if len(items) != len(args):
        raise ValueError(f"must be {len(args)} values, got {len(items)}")
    return tuple(_parse(a, i, key) for a, i in zip(args, items, strict=True))


def override(config: Any, items: list[str] | tuple[str, ...]) -> Any:
    """The settings dataclass `config` with `key=value` items applied (dotted keys into nested
    settings, values typed from the fields); ValueError, one line, naming the bad item and,
    for an unknown key, the closest known ones."""
    import difflib

    known = [k for k in setting_keys(type(config)) if k != "name"]  # a profile's is its folder's
    changes: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep:
            raise ValueError(f"{item!r}: write a setting as key=value, e.g. {known[0]}=...")
        if key not in known:  # a leaf name alone (epochs: ccwnet.train.epochs), else a typo
            close = [k for k in known if k.rsplit(".", 1)[-1] == key.rsplit(".", 1)[-1]][:3]
            close = close or difflib.get_close_matches(key, known, n=3, cutoff=0.5)
            hint = f"; did you mean {' or '.join(close)}?" if close else ""
            raise ValueError(f"unknown setting {key!r}{hint}")
        changes[key] = text
    return _apply(config, changes, "")


def _apply(config: Any, changes: dict[str, str], prefix: str) -> Any:
    hints = typing.get_type_hints(type(config))
    values: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(hints[f.name]):
            mine = {k: v for k, v in changes.items() if k.startswith(key + ".")}
            if mine:
                values[f.name] = _apply(getattr(config, f.name), mine, key + ".")
        elif key in changes:
            values[f.name] = _parse(hints[f.name], changes[key], key)
            check_value(type(config), f.name, values[f.name], key)
    if not values:
        return config
    try:
        return dataclasses.replace(config, **values)
    except ValueError as err:
        raise ValueError(f"{', '.join(f'{prefix}{k}' for k in values)}: {err}") from None


def override_items(text: str) -> tuple[str, ...]:
    """SET's text as key=value items: separated by spaces, a value with spaces quoted
    (SET="a=1 ccwnet.head_costs='[[\\"cbm\\", 1.0]]'")."""
    try:
        return tuple(shlex.split(text))
    except ValueError as err:
        raise ValueError(f"SET={text!r}: {err}") from None


def folder_name(name: str, items: tuple[str, ...]) -> str:
    """data/<this>: the profile's name and what changed, in characters safe in a path and in a
    Make target; a short hash when that would be long."""
    slug = OVERRIDE_MARK.join(
        re.sub(r"[^A-Za-z0-9._,-]+", "_", i.replace("=", "-", 1)) for i in items
    )
    if len(slug) > 80:
        slug = "set-" + hashlib.sha256("\n".join(items).encode()).hexdigest()[:10]
    return f"{name}{OVERRIDE_MARK}{slug}"
