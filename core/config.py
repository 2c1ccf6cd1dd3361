"""Stage settings: one frozen dataclass per stage, overridable from a JSON file, saved resolved."""
from __future__ import annotations

import dataclasses
from pathlib import Path

from .errors import ToolkitError
from .io import read_json


def load_config(cls, path: Path | None = None, **overrides):
    """Defaults of ``cls`` updated by the JSON object at ``path`` and then by ``overrides``.
    Unknown keys are an error naming the file and the valid keys."""
    values = {}
    if path is not None:
        values = read_json(path, "config file")
        if not isinstance(values, dict):
            raise ToolkitError(f"{path}: a config file must hold a JSON object")
    values.update({k: v for k, v in overrides.items() if v is not None})
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ToolkitError(f"{path or 'config'}: unknown setting(s) {unknown}; valid: {sorted(names)}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k, v in values.items():  # JSON gives lists where the dataclass holds tuples
        if isinstance(v, list) and isinstance(fields[k].default, tuple):
            values[k] = tuple(v)
    return cls(**values)


def config_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)
