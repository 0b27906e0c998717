"""``KEY=VALUE`` overrides of frozen dataclass configs, and rebuilding a config from its ``to_dict()``.

``apply_overrides(cfg, ["lr=1e-3", "head.max_refine=8192"])`` walks dotted keys into nested dataclasses and
parses each value as the type of the value it replaces: ``true/false/1/0`` for a bool, ``none`` for an
optional field, comma-separated items for a tuple (``fuser.k_candidates=1,2``). Unknown keys and values
of the wrong type are ``ValueError``s naming the override.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Dict, List, Sequence, Type, TypeVar

T = TypeVar("T")


def _parse(item: str, value: str, current: Any) -> Any:
    if value.lower() == "none":
        return None
    if isinstance(current, bool):
        if value.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"override {item!r}: {value!r} is not a bool (true, false, 1, 0)")
        return value.lower() in ("true", "1")
    if isinstance(current, tuple):
        kind = type(current[0]) if current else str
        return tuple(_parse(item, v.strip(), kind()) for v in value.split(",") if v.strip())
    kind = type(current) if current is not None else str
    try:
        return kind(value)
    except ValueError:
        raise ValueError(f"override {item!r}: {value!r} is not a {kind.__name__}") from None


def _set(cfg: Any, path: Sequence[str], item: str, value: str) -> Any:
    names = {f.name for f in dataclasses.fields(cfg)}
    key = path[0]
    if key not in names:
        raise ValueError(f"override {item!r}: {key!r} is not one of {', '.join(sorted(names))}")
    current = getattr(cfg, key)
    if len(path) > 1:
        if not dataclasses.is_dataclass(current):
            raise ValueError(f"override {item!r}: {key!r} holds no fields (it is {current!r})")
        return dataclasses.replace(cfg, **{key: _set(current, path[1:], item, value)})
    if dataclasses.is_dataclass(current):
        raise ValueError(f"override {item!r}: {key!r} is a group of fields; name one ({key}.FIELD=VALUE)")
    return dataclasses.replace(cfg, **{key: _parse(item, value, current)})


def split_override(item: str) -> List[str]:
    """``"head.max-refine=8"`` -> ``["head", "max_refine"]`` (the key's path); a missing ``=`` is an error."""
    key, sep, _ = item.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"override {item!r}: expected KEY=VALUE")
    return [part.strip().replace("-", "_") for part in key.split(".")]


def apply_overrides(cfg: T, overrides: Sequence[str]) -> T:
    """``cfg`` with each ``KEY=VALUE`` (dotted keys reach nested configs) applied in order."""
    for item in overrides:
        path = split_override(item)
        cfg = _set(cfg, path, item, item.partition("=")[2])
    return cfg


def _rebuild(kind: Any, value: Any) -> Any:
    """A JSON value back into the annotated type: dataclasses, tuples, Optional of either."""
    origin = typing.get_origin(kind)
    if origin is typing.Union:
        if value is None:
            return None
        kind = next(a for a in typing.get_args(kind) if a is not type(None))
        origin = typing.get_origin(kind)
    if dataclasses.is_dataclass(kind) and isinstance(value, dict):
        return from_dict(kind, value)
    if (origin is tuple or kind is tuple) and isinstance(value, (list, tuple)):
        args = [a for a in typing.get_args(kind) if a is not Ellipsis]
        inner = args[0] if len(args) == 1 or (args and all(a == args[0] for a in args)) else Any
        return tuple(_rebuild(inner, v) for v in value)
    return value


def from_dict(cls: Type[T], values: Dict[str, Any]) -> T:
    """The dataclass ``cls`` from its ``dataclasses.asdict`` form (e.g. read back from JSON); keys the
    class does not have are errors, fields the dict lacks take their defaults (configs saved before a
    field existed)."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown fields {', '.join(sorted(unknown))}")
    return cls(**{k: _rebuild(hints[k], v) for k, v in values.items()})
