"""Typed values from loose ones, by one set of rules: model and train configs (`--set a.b=value`, config.json,
checkpoints; tritool.model.presets) and source options (`--source-option NAME=VALUE`, the CLI's flags;
tritool.data.sources.options) both go through `coerce`.

A value is given as JSON types or as CLI text and becomes the annotated type, or a one-line TritoolError
naming `label` (the flag or the config key):
- `X | None`: None, "" (an empty CLI value) and an empty list, tuple or mapping are None; a union of several
  types takes the first whose type the value already has, else the first that converts it;
- bool: true/false, or the text 1/0, true/false, yes/no, on/off;
- int: an integer, an integral float, or its text; never a bool;
- float: a number or its text, finite only (nan and inf are refused: no config or option means them);
- str: text only;
- tuple[X, ...] and list[X]: a list, or text separated by commas (items stripped, empty ones dropped);
  tuple[X, Y]: a list of that many;
- dict[str, str]: a mapping, JSON object text, or "k=v,k=v";
- a dataclass: an object of its fields (`build`: unknown keys refused, missing ones at their defaults).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from typing import Any, Mapping

from tritool.errors import TritoolError

_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def coerce(value: Any, hint: Any, label: str) -> Any:
    """`value` as type `hint` (module docstring), or a TritoolError naming `label`."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return _union(value, args, label)
    if dataclasses.is_dataclass(hint):
        return build(hint, value, label)
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in _TRUE + _FALSE:
            return value.strip().lower() in _TRUE
        raise TritoolError(f"{label} must be true or false, got {value!r}")
    if hint in (int, float):
        return _number(value, hint, label)
    if hint is str:
        if not isinstance(value, str):
            raise TritoolError(f"{label} must be text, got {value!r}")
        return value
    if origin in (tuple, list):
        return _sequence(value, origin, args, label)
    if origin is dict and args == (str, str):
        return _as_mapping(value, label)
    raise TypeError(f"{label}: unsupported type {hint}")


def _union(value: Any, args: tuple, label: str) -> Any:
    if (value is None or value == "") and type(None) in args:
        return None
    inner = [a for a in args if a is not type(None)]
    for a in inner:  # a value that already has one of the types keeps it (bool | str: "yes" stays text)
        if a in (bool, int, float, str) and type(value) is a:
            return value
    errors = []
    for a in inner:
        try:
            out = coerce(value, a, label)
        except TritoolError as e:
            errors.append(e.message)
            continue
        return None if type(None) in args and isinstance(out, (list, tuple, dict)) and not out else out
    if len(errors) == 1:
        raise TritoolError(errors[0])
    raise TritoolError(f"{label}: {value!r} fits none of its types ({'; '.join(errors)})")


def _number(value: Any, hint: type, label: str):
    if isinstance(value, bool):
        raise TritoolError(f"{label} must be a number, got {value!r}")
    try:
        number = hint(value.strip() if isinstance(value, str) else value)
    except (TypeError, ValueError, OverflowError):
        kind = "an integer" if hint is int else "a number"
        raise TritoolError(f"{label} must be {kind}, got {value!r}") from None
    if hint is float and not math.isfinite(number):
        raise TritoolError(f"{label} must be finite, got {value!r}")
    if hint is int and isinstance(value, float) and value != number:
        raise TritoolError(f"{label} must be an integer, got {value!r}")
    return number


def _sequence(value: Any, origin: type, args: tuple, label: str):
    items = [s.strip() for s in value.split(",") if s.strip()] if isinstance(value, str) else value
    if not isinstance(items, (list, tuple)):
        kind = {str: "names", int: "integers", float: "numbers"}.get(args[0] if args else None, "values")
        raise TritoolError(f"{label} must be {kind} separated by commas, got {value!r}")
    if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
        if len(items) != len(args):
            raise TritoolError(f"{label} must be {len(args)} values, got {value!r}")
        return tuple(coerce(v, a, label) for a, v in zip(args, items))
    item = args[0] if args else Any
    try:
        out = [v if item is Any else coerce(v, item, label) for v in items]
    except TritoolError:
        kind = {str: "names", int: "integers", float: "numbers"}.get(item, "values")
        raise TritoolError(f"{label} must be {kind} separated by commas, got {value!r}") from None
    return tuple(out) if origin is tuple else out


def _as_mapping(value: Any, label: str) -> dict[str, str]:
    """A dict, JSON object text, or 'k=v,k=v' text -> {str: str}."""
    if isinstance(value, Mapping):
        return {str(k): str(v) for k, v in value.items()}
    if not isinstance(value, str):
        raise TritoolError(f"{label} must be key=value pairs separated by commas, got {value!r}")
    text = value.strip()
    if text.startswith("{"):
        try:
            d = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as e:
            raise TritoolError(f"{label}: not a JSON object ({e})") from None
        if not isinstance(d, dict):
            raise TritoolError(f"{label}: not a JSON object")
        return {str(k): str(v) for k, v in d.items()}
    out = {}
    for part in text.split(","):
        if not part.strip():
            continue
        if "=" not in part:
            raise TritoolError(f"{label}: expected key=value pairs separated by commas, got {part!r}")
        k, v = part.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def build(cls: type, d: Any, label: str):
    """Dataclass `cls` from a dict of its fields, each coerced (labels `label.field`); unknown keys are refused
    (a stale or foreign config should not load silently), missing ones take the defaults."""
    if not isinstance(d, dict):
        raise TritoolError(f"{label} must be an object of {cls.__name__}'s fields, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise TritoolError(f"{label}: unknown config keys {unknown}; known: {sorted(names)}")
    return cls(**{k: coerce(v, hints[k], f"{label}.{k}") for k, v in d.items()})
