"""Stage settings: one frozen dataclass per stage, overridable from a JSON file, saved resolved.

``load_config`` checks every value against the field's declared type before the dataclass is
built: a wrong type, a non-finite number, a negative value where the default is not negative, a
tuple of the wrong length or element type, or a value outside a declared range is one error naming
the file, the field and the expected form. Declared ranges use ``typing.Annotated`` markers:

- ``Positive``: a number > 0 (voxel sizes, iteration counts, point counts);
- ``Fraction``: a number in [0, 1];
- ``Interval``: a (low, high) pair with low <= high;
- ``PerStage``: one value per ICP stage; every PerStage field of one config has the same length.
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Annotated

from .errors import ToolkitError
from .io import read_json

POSITIVE, FRACTION, INTERVAL, PER_STAGE = "positive", "fraction", "interval", "per_stage"
PositiveFloat = Annotated[float, POSITIVE]
PositiveInt = Annotated[int, POSITIVE]
Fraction = Annotated[float, FRACTION]
Interval = Annotated[tuple, INTERVAL]
PerStage = Annotated[tuple, PER_STAGE]


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _describe(v) -> str:
    return f"{v!r:.60}"


def _split(hint):
    """(base type, allows None, markers) of a resolved annotation."""
    markers = ()
    if typing.get_origin(hint) is Annotated:
        hint, *markers = typing.get_args(hint)
    allows_none = False
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        allows_none = len(args) < len(typing.get_args(hint))
        hint = args[0] if len(args) == 1 else hint
        if typing.get_origin(hint) is Annotated:
            hint, *more = typing.get_args(hint)
            markers = (*markers, *more)
    return hint, allows_none, tuple(markers)


def _check_number(v, kind, default, markers) -> str | None:
    if kind is int and not (isinstance(v, int) and not isinstance(v, bool)):
        return f"expected an integer, got {_describe(v)}"
    if kind is float and not _is_number(v):
        return f"expected a number, got {_describe(v)}"
    if not math.isfinite(v):
        return f"expected a finite number, got {v!r}"
    if POSITIVE in markers and v <= 0:
        return f"expected a number > 0, got {v!r}"
    if FRACTION in markers and not 0 <= v <= 1:
        return f"expected a fraction in [0, 1], got {v!r}"
    if _is_number(default) and default >= 0 and v < 0:
        return f"expected a number >= 0, got {v!r}"
    return None


class _Bad(Exception):
    """A value that does not fit its field; the message says what was expected."""


def _check_value(hint, default, v):
    """The checked value (tuples from JSON lists); raises _Bad."""
    kind, allows_none, markers = _split(hint)
    if v is None:
        if allows_none or default is None:
            return None
        raise _Bad(f"expected {getattr(kind, '__name__', kind)}, got null")
    if kind is bool:
        if not isinstance(v, bool):
            raise _Bad(f"expected true or false, got {_describe(v)}")
        return v
    if kind in (int, float):
        problem = _check_number(v, kind, default, markers)
        if problem:
            raise _Bad(problem)
        return float(v) if kind is float else v
    if kind is str:
        if not isinstance(v, str):
            raise _Bad(f"expected a string, got {_describe(v)}")
        return v
    if kind is tuple or typing.get_origin(kind) is tuple:
        return _check_tuple(v, default, markers)
    return v


def _check_tuple(v, default, markers) -> tuple:
    if not isinstance(v, (list, tuple)):
        raise _Bad(f"expected a list, got {_describe(v)}")
    v = tuple(v)
    ref = default if isinstance(default, tuple) else ()
    if ref and _is_number(ref[0]):
        kind = int if all(isinstance(r, int) for r in ref) else float
        floor = 0 if all(r >= 0 for r in ref) else -1  # a list of non-negative defaults stays non-negative
        for j, x in enumerate(v):
            problem = _check_number(x, kind, floor, markers)
            if problem:
                raise _Bad(f"item {j}: {problem}")
    elif ref:
        for j, x in enumerate(v):
            if not isinstance(x, type(ref[0])):
                raise _Bad(f"item {j}: expected {type(ref[0]).__name__}, got {_describe(x)}")
    if INTERVAL in markers and (len(v) != 2 or v[0] > v[1]):
        raise _Bad(f"expected [low, high] with low <= high, got {list(v)}")
    if PER_STAGE in markers and not v:
        raise _Bad("expected one value per stage, got an empty list")
    return v


def read_config_file(path: Path) -> dict:
    """The JSON object of setting -> value at ``path`` (unchecked: see ``checked_config``)."""
    values = read_json(path, "config file")
    if not isinstance(values, dict):
        raise ToolkitError(f"{path}: a config file must hold a JSON object of setting -> value")
    return values


def load_config(cls, path: Path | None = None, profile_default: str | None = None, **overrides):
    """Defaults of ``cls`` updated by the JSON object at ``path`` and then by ``overrides``.
    Every value is checked (see the module docstring); the first problem is a ToolkitError.
    ``profile_default``: the profile (``with_profile``) to use when neither names one."""
    values = read_config_file(path) if path is not None else {}
    values.update({k: v for k, v in overrides.items() if v is not None})
    if profile_default is not None and getattr(cls, "PROFILES", None):
        values.setdefault(cls.PROFILE_FIELD, profile_default)
    return checked_config(cls, values, str(path) if path is not None else f"{cls.__name__} settings")


def _where(source: str, key: str) -> str:
    """The field ``key`` of ``source``: "file.json [key]", or "file.pt [config.key]" where the
    source already names a part of its file."""
    return f"{source[:-1]}.{key}]" if source.endswith("]") else f"{source} [{key}]"


def with_profile(cls, values: dict, source: str) -> dict:
    """``values`` over the defaults of the profile they name, for a class with profiles: its
    ``PROFILE_FIELD`` names the field that picks one of its ``PROFILES`` (name -> field values),
    e.g. ReconConfig's ``scene``. A class without profiles gets ``values`` back unchanged."""
    profiles = getattr(cls, "PROFILES", None)
    if not profiles:
        return values
    key = cls.PROFILE_FIELD
    name = values.get(key, getattr(cls, key))
    if not isinstance(name, str) or name not in profiles:
        raise ToolkitError(f"{_where(source, key)}: expected one of {sorted(profiles)}, got {_describe(name)}")
    return {**profiles[name], **values, key: name}


def checked_config(cls, values: dict, source: str):
    """``cls(**values)`` after checking every value against its field (see the module docstring);
    for a class with profiles the profile the values name supplies the defaults (``with_profile``)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = with_profile(cls, values, source)
    unknown = sorted(str(k) for k in values if k not in fields)
    if unknown:
        raise ToolkitError(f"{_where(source, unknown[0])}: unknown setting(s) {unknown}; valid: {sorted(fields)}")
    hints = typing.get_type_hints(cls, include_extras=True)
    checked = {}
    for k, v in values.items():
        f = fields[k]
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        try:
            checked[k] = _check_value(hints.get(k, object), default, v)
        except _Bad as e:
            raise ToolkitError(f"{_where(source, k)}: {e} (default: {default!r})") from None
    stages = {k: (checked[k] if k in checked else getattr(cls, k, None)) for k in fields
              if PER_STAGE in _split(hints.get(k, object))[2]}
    lengths = {k: len(v) for k, v in stages.items() if isinstance(v, tuple)}
    if len(set(lengths.values())) > 1:
        raise ToolkitError(f"{source}: the per-stage settings {sorted(lengths)} must have one value per stage each, "
                           f"got lengths {lengths}")
    try:
        return cls(**checked)
    except (TypeError, ValueError) as e:  # a __post_init__ check of several fields together
        raise ToolkitError(f"{source}: {e}") from None


def config_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)
