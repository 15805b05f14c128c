"""Declarative settings. A setting is a dataclass field made by :func:`setting`: its default, its
one-line documentation and its valid range or choices. :func:`check_values` validates a settings
object (nested ones too) from that metadata, :func:`check_types` against the fields' annotations,
and :func:`merge` lays a dict of overrides onto defaults. A settings class's cross-field rules are
its ``rules(path)`` method, which :func:`check_values` calls last.

Only what a user decides is a setting; a threshold tuned once is a named module constant beside the
code that uses it (with its reason and the ``docs/`` page that measured it).
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import numbers
import typing
from dataclasses import MISSING, field
from typing import Any, Iterator, Optional, Sequence, Tuple

import torch


def setting(default: Any, doc: str, *, choices: Optional[Sequence] = None, ge: Optional[float] = None,
            gt: Optional[float] = None, le: Optional[float] = None, lt: Optional[float] = None):
    """A dataclass field holding one setting: ``default``, its one-line ``doc``, and the values it may
    take (``choices``, or bounds ``ge`` / ``gt`` / ``le`` / ``lt``; None is always allowed where the
    annotation is Optional). A list default is copied for every instance."""
    metadata = {"doc": doc, "choices": None if choices is None else tuple(choices), "ge": ge, "gt": gt, "le": le,
                "lt": lt}
    if isinstance(default, list):
        return field(default_factory=functools.partial(copy.copy, default), metadata=metadata)
    return field(default=default, metadata=metadata)


def group(cls, doc: str):
    """A dataclass field holding a nested settings object of class ``cls`` (its defaults)."""
    return field(default_factory=cls, metadata={"doc": doc})


def _number(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _range_error(meta: dict, value) -> Optional[str]:
    """Why ``value`` is outside the field's range, or None."""
    ge, gt, le, lt = (meta.get(k) for k in ("ge", "gt", "le", "lt"))
    low, high = (ge, "[") if ge is not None else (gt, "("), (le, "]") if le is not None else (lt, ")")
    inside = ((ge is None or value >= ge) and (gt is None or value > gt) and (le is None or value <= le)
              and (lt is None or value < lt))
    if inside:
        return None
    if low[0] is not None and high[0] is not None:
        return f"must lie in {low[1]}{_number(low[0])}, {_number(high[0])}{high[1]}"
    if low[0] is not None:
        return f"must be {'>=' if ge is not None else '>'} {_number(low[0])}"
    return f"must be {'<=' if le is not None else '<'} {_number(high[0])}"


def check_values(settings, path: str = "") -> None:
    """ValueError naming the first setting of ``settings`` (nested ones too) outside its range or
    choices, then the class's own ``rules(path)``."""
    prefix = f"{path}." if path else ""
    for f in dataclasses.fields(settings):
        value = getattr(settings, f.name)
        name = prefix + f.name
        if dataclasses.is_dataclass(value):
            check_values(value, name)
            continue
        if value is None:
            continue
        choices = f.metadata.get("choices")
        if choices is not None and value not in choices:
            raise ValueError(f"{name} must be one of {', '.join(map(str, choices))}, got {value!r}")
        if isinstance(value, numbers.Real) and not isinstance(value, bool):
            problem = _range_error(f.metadata, value)
            if problem:
                raise ValueError(f"{name} {problem}, got {_number(value)}")
    rules = getattr(settings, "rules", None)
    if rules is not None:
        rules(path)


def _accepts(hint, value) -> bool:
    """Whether ``value`` fits the type annotation ``hint`` (bool, int, float, str, lists, Optional;
    anything else is not checked here)."""
    origin = typing.get_origin(hint)
    if origin is typing.Union:
        return any(_accepts(h, value) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin in (list, tuple) or hint in (list, tuple):
        return isinstance(value, (list, tuple))
    return True


@functools.lru_cache(maxsize=None)
def _type_hints(cls) -> dict:
    """The settings class's field annotations, resolved once (they are strings here)."""
    return typing.get_type_hints(cls)


def check_type(cls, name: str, value, path: str):
    """``value`` for field ``name`` of settings class ``cls`` (ints become floats where floats are
    expected, a ``torch.device`` a string), or a TypeError naming ``path``: a mistyped Python setting
    (``"yes"`` for a switch, ``"2"`` for a threshold) would otherwise fail deep inside a stage, or run
    with a truthy string."""
    hint = _type_hints(cls).get(name)
    if hint is str and isinstance(value, torch.device):
        return str(value)
    if hint is None or _accepts(hint, value):
        return float(value) if hint is float and not isinstance(value, float) else value
    expected = getattr(hint, "__name__", None) or str(hint).replace("typing.", "")
    article = "an" if expected[:1] in "aeiou" else "a"
    raise TypeError(f"{path} must be {'true or false' if hint is bool else f'{article} {expected}'}, "
                    f"got {type(value).__name__} {value!r}")


def check_types(settings, path: str) -> None:
    """TypeError naming the first field of a settings object (nested ones too) that does not fit its
    annotation (:func:`check_type`)."""
    for f in dataclasses.fields(settings):
        value = getattr(settings, f.name)
        if dataclasses.is_dataclass(value):
            check_types(value, f"{path}.{f.name}")
        else:
            check_type(type(settings), f.name, value, f"{path}.{f.name}")


def merge(default, value, path: str):
    """``value`` (a settings object, a dict of overrides or None) laid onto ``default``, each value
    type-checked."""
    if value is None:
        return default
    if dataclasses.is_dataclass(value):
        check_types(value, path)
        return value
    if not isinstance(value, dict):
        raise TypeError(f"{path} must be a {type(default).__name__} or a dict, got {type(value).__name__}")
    known = {f.name: f for f in dataclasses.fields(default)}
    changes = {}
    for key, item in value.items():
        if key not in known:
            raise TypeError(f"{path} has no setting '{key}' (settings: {', '.join(known)})")
        current = getattr(default, key)
        changes[key] = (merge(current, item, f"{path}.{key}") if dataclasses.is_dataclass(current)
                        else check_type(type(default), key, item, f"{path}.{key}"))
    return dataclasses.replace(default, **changes)


def leaves(cls, prefix: str = "") -> Iterator[Tuple[str, Any, str]]:
    """(dotted name, default, one-line doc) of every leaf setting of settings class ``cls``."""
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default_factory is not MISSING else f.default
        if dataclasses.is_dataclass(default):
            yield from leaves(type(default), f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", default, f.metadata.get("doc", "")


def docs(cls, prefix: str = "") -> dict:
    """{dotted name: one-line doc} of every setting of ``cls``, nested groups included."""
    out = {}
    for f in dataclasses.fields(cls):
        out[prefix + f.name] = f.metadata.get("doc", "")
        default = f.default_factory() if f.default_factory is not MISSING else f.default
        if dataclasses.is_dataclass(default):
            out.update(docs(type(default), f"{prefix}{f.name}."))
    return out
