"""Typed documents: a dataclass built from JSON / YAML data, every key and type checked.

Each document pcal reads (``store.json``, ``pcal.yaml``, ``config.json``, a checkpoint's
``task``) is a dataclass; :func:`from_dict` builds it and names the first bad key.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from pcal.errors import ManifestError, PcalError

T = TypeVar("T")


def from_dict(cls: type[T], data: Any, path: str | Path, what: str,
              error: type[PcalError] = ManifestError, required: bool = False) -> T:
    """``cls(**data)`` with every field present (or defaulted, unless ``required``), no
    unknown key, and each value of its annotated type (checked one level into lists and
    dicts); raises ``error`` naming ``path``, ``what`` the document is, and the key.

    Examples
    --------
    >>> @dataclasses.dataclass
    ... class Point:
    ...     x: float
    ...     name: str = ""
    >>> from_dict(Point, {"x": 1}, "p.json", "point")
    Point(x=1, name='')
    >>> from_dict(Point, {"x": "one"}, "p.json", "point")
    Traceback (most recent call last):
    ...
    pcal.errors.ManifestError: p.json: invalid point: 'x' is 'one', not float
    """
    if not isinstance(data, dict):
        raise error(path, f"invalid {what}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name, field in fields.items():
        if name not in data:
            if required or (field.default is dataclasses.MISSING and
                             field.default_factory is dataclasses.MISSING):
                raise error(path, f"invalid {what}: missing key {name!r}")
            continue
        if not _is(data[name], hints[name]):
            raise error(path, f"invalid {what}: {name!r} is {_short(data[name])}, not "
                              f"{_name(hints[name])}")
    unknown = sorted(set(data) - set(fields), key=str)
    if unknown:
        raise error(path, f"invalid {what}: unknown key {unknown[0]!r}")
    return cls(**data)


def _is(value: Any, hint: Any) -> bool:
    """Whether ``value`` is of type ``hint`` (int is not bool; an int is a float)."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_is(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is Any:
        return True
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin is list:
        (item,) = typing.get_args(hint) or (Any,)
        return isinstance(value, list) and (dataclasses.is_dataclass(item) or
                                            all(_is(v, item) for v in value))
    if origin is dict:
        key, item = typing.get_args(hint) or (Any, Any)
        return isinstance(value, dict) and all(_is(k, key) and _is(v, item)
                                               for k, v in value.items())
    if dataclasses.is_dataclass(hint):
        return isinstance(value, dict)
    return isinstance(value, hint)


def _name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."
