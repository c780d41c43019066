"""The machinery shared by every component's settings dataclass (no component imports here).

Each component of the pipeline owns one frozen dataclass of settings (``GPISSettings`` in
:mod:`recon.gpis`, ``GraspSettings`` in :mod:`recon.planning.grasp`, ...); :mod:`recon.config`
composes them into one tree. This module holds what they share: range checks with one message
style (``invalid setting `length_scale`: must be > 0, got -1``), conversion of a settings
object to plain values, and type-checked construction from TOML values.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = [
    "check_choice",
    "check_fraction",
    "check_non_negative",
    "check_positive",
    "coerce_value",
    "settings_from_mapping",
    "settings_to_dict",
    "tree_to_dict",
]


def _fail(name: str, message: str) -> ValueError:
    return ValueError(f"invalid setting `{name}`: {message}")


def check_positive(obj: Any, *names: str) -> None:
    """Raise ValueError unless every named field of ``obj`` is > 0."""
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise _fail(name, f"must be > 0, got {value!r}")


def check_non_negative(obj: Any, *names: str) -> None:
    """Raise ValueError unless every named field of ``obj`` is >= 0."""
    for name in names:
        value = getattr(obj, name)
        if not value >= 0:
            raise _fail(name, f"must be >= 0, got {value!r}")


def check_integer(obj: Any, *names: str) -> None:
    """Raise ValueError unless every named field of ``obj`` is an integer (not a bool)."""
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or int(value) != value:
            raise _fail(name, f"must be an integer, got {value!r}")


def check_fraction(obj: Any, name: str, *, open_low: bool = True) -> None:
    """Raise ValueError unless field ``name`` lies in (0, 1] (or [0, 1) if not ``open_low``)."""
    value = getattr(obj, name)
    ok = 0.0 < value <= 1.0 if open_low else 0.0 <= value < 1.0
    if not ok:
        raise _fail(name, f"must be in {'(0, 1]' if open_low else '[0, 1)'}, got {value!r}")


def check_choice(obj: Any, name: str, choices: Sequence[str]) -> None:
    """Raise ValueError unless field ``name`` is one of ``choices`` (listed in the message)."""
    value = getattr(obj, name)
    if value not in choices:
        raise _fail(name, f"must be one of {', '.join(map(repr, choices))}; got {value!r}")


def settings_to_dict(settings: Any) -> dict[str, Any]:
    """Plain ``{field: value}`` of a settings dataclass (tuples become lists)."""
    out = {}
    for f in dataclasses.fields(settings):
        value = getattr(settings, f.name)
        out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


def tree_to_dict(tree: Any) -> dict[str, dict[str, Any]]:
    """``{section: {field: value}}`` of a dataclass whose fields are settings dataclasses."""
    return {f.name: settings_to_dict(getattr(tree, f.name)) for f in dataclasses.fields(tree)}


def _coerce_tuple(key: str, value: Any, annotation: Any) -> tuple[Any, ...]:
    args = typing.get_args(annotation)
    if not isinstance(value, list | tuple):
        raise ValueError(f"config key '{key}' expects a list, got {value!r}")
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(coerce_value(key, v, args[0]) for v in value)
    if len(value) != len(args):
        raise ValueError(
            f"config key '{key}' expects a list of {len(args)} values, got {len(value)}"
        )
    return tuple(coerce_value(key, v, a) for v, a in zip(value, args, strict=True))


def _coerce_scalar(key: str, value: Any, annotation: Any) -> Any:
    if annotation is bool:
        if not isinstance(value, bool):
            raise ValueError(f"config key '{key}' expects true/false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"config key '{key}' expects an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"config key '{key}' expects a number, got {value!r}")
        if math.isnan(float(value)):
            raise ValueError(f"config key '{key}' must be a number, got NaN")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ValueError(f"config key '{key}' expects a string, got {value!r}")
        return value
    if annotation is type(None):
        if value is not None:
            raise ValueError(f"config key '{key}' expects nothing, got {value!r}")
        return None
    raise ValueError(f"config key '{key}' has an unsupported type {annotation}")


def coerce_value(key: str, value: Any, annotation: Any) -> Any:
    """Check ``value`` (a TOML value) against a field's annotation; return the stored form.

    Floats may be infinite (``inf`` in TOML, e.g. a disabled threshold) but not NaN.
    """
    origin = typing.get_origin(annotation)
    if origin is tuple:
        return _coerce_tuple(key, value, annotation)
    if origin in (types.UnionType, typing.Union):
        for arg in typing.get_args(annotation):
            try:
                return coerce_value(key, value, arg)
            except ValueError:
                continue
        raise ValueError(f"config key '{key}': {value!r} matches none of {annotation}")
    return _coerce_scalar(key, value, annotation)


def settings_from_mapping(current: Any, values: Mapping[str, Any], section: str) -> Any:
    """``current`` (a settings dataclass) with ``values`` applied, type-checked and validated.

    Raises
    ------
    ValueError
        For an unknown key (named, with the valid keys listed), a value of the wrong type, or
        a value the settings class rejects (its ``__post_init__`` range checks).
    """
    hints = typing.get_type_hints(type(current))
    updates = {}
    for key, value in values.items():
        if key not in hints:
            raise ValueError(
                f"unknown config key '{section}.{key}'; valid keys in [{section}]: "
                + ", ".join(hints)
            )
        updates[key] = coerce_value(f"{section}.{key}", value, hints[key])
    try:
        return dataclasses.replace(current, **updates)
    except ValueError as exc:
        message = str(exc).replace("invalid setting `", f"invalid setting `{section}.", 1)
        raise ValueError(message) from exc
