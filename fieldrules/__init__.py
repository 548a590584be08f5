"""Settings classes that carry each field's rule in its annotation, read by one checker.

A field says what a value may be in its annotation: its type (a bool, a `Literal` of choices, a
nested settings class, `X | None`) and `annotated_types` markers on it or on a tuple's items
(`Gt`, `Ge`, `Lt`, `Le`, `Interval`, `MinLen`, `Predicate`, `Unit`), or `Free` where any value
of the type will do. `@settings` makes a class a frozen dataclass; it refuses, when the class
is defined, a field whose annotation states no rule, and checks every field of every instance
it makes: a bad value is a ValueError of one line naming the field, the value and the rule,
`TrailConfig.episode_s = -5.0: must be > 0 s`. Checks that relate two fields stay in the
class's own `__post_init__`, which runs after these.

A leaf below `aircraft`, `ccwnet` and `pipeline`: it imports none of them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from collections.abc import Callable
from typing import Annotated, Any, Literal

import annotated_types as at

__all__ = [
    "Distinct",
    "Free",
    "NonEmpty",
    "Span",
    "StrictSpan",
    "check_fields",
    "check_value",
    "describe",
    "distinct",
    "is_ruled",
    "ordered",
    "settings",
    "strictly_ordered",
]


@dataclasses.dataclass(frozen=True)
class Free(at.BaseMetadata):
    """Any value of the field's type (a signed weight, a name, a seed with no range)."""


def ordered(value: tuple) -> bool:
    """(low, high) with low <= high"""
    return value[0] <= value[1]


def strictly_ordered(value: tuple) -> bool:
    """(low, high) with low < high"""
    return value[0] < value[1]


def distinct(value: tuple) -> bool:
    """distinct values"""
    return len(set(value)) == len(value)


_BOUNDS: dict[type, tuple[str, str, Callable[[Any, Any], bool]]] = {
    at.Gt: (">", "gt", lambda v, b: v > b),
    at.Ge: (">=", "ge", lambda v, b: v >= b),
    at.Lt: ("<", "lt", lambda v, b: v < b),
    at.Le: ("<=", "le", lambda v, b: v <= b),
}
"""Each bound marker: its sign, the attribute holding its bound, its test."""


def _bound(marker: Any) -> Any:
    return getattr(marker, _BOUNDS[type(marker)][1])


def _split(tp: Any) -> tuple[Any, tuple[Any, ...]]:
    """A type without its Annotated markers, and the markers (Interval unpacked into bounds)."""
    if typing.get_origin(tp) is not Annotated:
        return tp, ()
    base, *markers = typing.get_args(tp)
    flat = []
    for m in markers:
        flat += list(m) if isinstance(m, at.Interval) else [m]
    return base, tuple(flat)


def _optional(tp: Any) -> Any | None:
    """T for `T | None` (either spelling), else None."""
    if typing.get_origin(tp) in (types.UnionType, typing.Union):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(inner) == 1 and len(typing.get_args(tp)) == 2:
            return inner[0]
    return None


def _items(base: Any) -> list[Any] | None:
    """The item types of a tuple type (one, repeated, for tuple[X, ...]); None if no tuple."""
    if typing.get_origin(base) is not tuple:
        return None
    args = typing.get_args(base)
    return [args[0]] if len(args) == 2 and args[1] is Ellipsis else list(args)


def is_ruled(tp: Any) -> bool:
    """Whether an annotation states what a value may be (see the module's docstring)."""
    if (inner := _optional(tp)) is not None:
        return is_ruled(inner)
    base, markers = _split(tp)
    if (
        markers
        or base is bool
        or typing.get_origin(base) is Literal
        or dataclasses.is_dataclass(base)
    ):
        return True
    items = _items(base)
    return items is not None and all(is_ruled(i) for i in items)


def _number(value: float) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def describe(tp: Any) -> str:
    """What a value of annotation tp must be, in words: `> 0 s`, `one of cbm, capsule`."""
    if (inner := _optional(tp)) is not None:
        return describe(inner)
    base, markers = _split(tp)
    unit = next((f" {m.unit}" for m in markers if isinstance(m, at.Unit)), "")
    bounds = {type(m): _number(_bound(m)) for m in markers if type(m) in _BOUNDS}
    low = next(((t, b) for t, b in bounds.items() if t in (at.Gt, at.Ge)), None)
    high = next(((t, b) for t, b in bounds.items() if t in (at.Lt, at.Le)), None)
    if low and high:
        left, right = "(" if low[0] is at.Gt else "[", ")" if high[0] is at.Lt else "]"
        parts = [f"in {left}{low[1]}, {high[1]}{right}{unit}"]
    else:
        parts = [f"{_BOUNDS[t][0]} {b}{unit}" for t, b in bounds.items()]
    if typing.get_origin(base) is Literal:
        parts.append("one of " + ", ".join(str(a) for a in typing.get_args(base)))
    items = _items(base)
    if items is not None:
        wanted = [p.func.__doc__ for p in markers if isinstance(p, at.Predicate)]
        each = [describe(i) for i in items]
        if len(typing.get_args(base)) == 2 and typing.get_args(base)[1] is Ellipsis:
            wanted.append(
                "one or more values" if any(isinstance(m, at.MinLen) for m in markers) else "values"
            )
        elif len(set(each)) > 1:
            return ", ".join([*wanted, "(" + ", ".join(e or "any" for e in each) + ")"])
        elif not wanted:
            wanted.append(f"{len(items)} values")
        return ", ".join(wanted + ([f"each {each[0]}"] if each[0] else []))
    parts += [p.func.__doc__ for p in markers if isinstance(p, at.Predicate)]
    return " and ".join(parts)


def _type_error(base: Any, value: Any) -> str | None:
    """What the value must be, if it is not of type base (None when it is)."""
    if base is bool:
        return None if isinstance(value, bool) else "true or false"
    if base is int:
        return None if isinstance(value, int) and not isinstance(value, bool) else "a whole number"
    if base is float:
        ok = (
            isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        )
        return None if ok else "a finite number"
    if base is str:
        return None if isinstance(value, str) else "text"
    if dataclasses.is_dataclass(base):
        return None if isinstance(value, (dict, base)) else "a section of settings"
    return None


def _pairs(items: list[Any], value: Any) -> list[tuple[Any, Any]]:
    return list(zip(items * len(value) if len(items) == 1 else items, value, strict=False))


def _type_why(tp: Any, value: Any) -> str | None:
    """What the value must be, if it is not of annotation tp's type (None when it is)."""
    if (inner := _optional(tp)) is not None:
        return None if value is None else _type_why(inner, value)
    base = _split(tp)[0]
    items = _items(base)
    if items is None:
        return _type_error(base, value)
    if not isinstance(value, (tuple, list)):
        return "a list of values"
    if len(items) > 1 and len(value) != len(items):
        return f"{len(items)} values"
    for item, v in _pairs(items, value):
        if (why := _type_why(item, v)) is not None:
            return f"a list of values, each {why}"
    return None


def _obeys(tp: Any, value: Any) -> bool:
    """Whether a value already of tp's type obeys tp's rules (its items' too)."""
    if (inner := _optional(tp)) is not None:
        return value is None or _obeys(inner, value)
    base, markers = _split(tp)
    if typing.get_origin(base) is Literal and value not in typing.get_args(base):
        return False
    items = _items(base)
    if items is not None and not all(_obeys(i, v) for i, v in _pairs(items, value)):
        return False
    for m in markers:
        if type(m) in _BOUNDS and not _BOUNDS[type(m)][2](value, _bound(m)):
            return False
        if isinstance(m, at.MinLen) and len(value) < m.min_length:
            return False
        if isinstance(m, at.Predicate) and not m.func(value):
            return False
    return True


def _why(tp: Any, value: Any) -> str | None:
    """None if value may be a value of annotation tp, else what it must be."""
    why = _type_why(tp, value)
    return why if why is not None or _obeys(tp, value) else describe(tp)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def check_value(cls: type, name: str, value: Any, path: str) -> None:
    """ValueError, one line, unless `value` may be field `name` of settings class `cls`:
    `<path> = <value>: must be <what>`."""
    why = _why(_hints(cls)[name], value)
    if why is not None:
        raise ValueError(f"{path} = {value!r}: must be {why}")


def check_fields(config: Any, path: str = "") -> None:
    """check_value for every field of a settings dataclass, nested ones included."""
    for f in dataclasses.fields(config):
        value, key = getattr(config, f.name), f"{path}{f.name}"
        if dataclasses.is_dataclass(value):
            check_fields(value, key + ".")
        else:
            check_value(type(config), f.name, value, key)


@typing.dataclass_transform(frozen_default=True)
def settings(cls: type) -> type:
    """cls as a frozen dataclass whose fields are checked against their annotations' rules
    whenever an instance is made (before its own `__post_init__`, which then checks what
    relates two fields); TypeError, naming the field, if any annotation states no rule."""
    own = cls.__dict__.get("__post_init__")

    def __post_init__(self) -> None:
        check_fields(self, f"{type(self).__name__}.")
        if own is not None:
            own(self)

    cls.__post_init__ = __post_init__
    cls = dataclasses.dataclass(frozen=True)(cls)
    hints = _hints(cls)
    unruled = [f.name for f in dataclasses.fields(cls) if not is_ruled(hints[f.name])]
    if unruled:
        raise TypeError(
            f"{cls.__name__}.{unruled[0]}: its annotation states no rule (add "
            f"annotated_types markers, a Literal, or fieldrules.Free)"
        )
    return cls


T = typing.TypeVar("T")
Span = Annotated[tuple[T, T], at.Predicate(ordered)]
"""A (low, high) pair of T, low <= high: `Span[Annotated[float, Gt(0), Unit("ft")]]`."""
StrictSpan = Annotated[tuple[T, T], at.Predicate(strictly_ordered)]
"""A (low, high) pair of T, low < high."""
NonEmpty = Annotated[tuple[T, ...], at.MinLen(1)]
"""One or more values of T."""
Distinct = Annotated[tuple[T, ...], at.MinLen(1), at.Predicate(distinct)]
"""One or more distinct values of T."""
