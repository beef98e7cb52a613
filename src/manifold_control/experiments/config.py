"""Experiments are data: nested frozen dataclasses written to and read from JSON."""

from __future__ import annotations

import dataclasses
import json
import os
import typing
from typing import Any

from manifold_control.errors import InputError


def to_dict(config: Any) -> dict:
    """A (nested) dataclass as a JSON-able dict."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def from_dict(cls: type, data: dict) -> Any:
    """Rebuild a (nested) frozen dataclass from :func:`to_dict` output, validating keys."""
    if not isinstance(data, dict):
        raise InputError(f"{cls.__name__} configuration must be an object")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise InputError(f"unknown {cls.__name__} setting(s): {', '.join(sorted(unknown))}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = from_dict(hint, value)
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def with_added_defaults(config: Any, stored: Any) -> Any:
    """``stored`` (a configuration's :func:`to_dict`, read back) with the settings that
    ``config``'s (nested) dataclasses name in ``ADDED_AT_DEFAULT`` filled in where it
    lacks them and ``config`` holds them at their defaults: settings added after runs
    were made, whose defaults do what those runs did, so such a run is the same run."""
    if not (dataclasses.is_dataclass(config) and isinstance(stored, dict)):
        return stored
    out = dict(stored)
    defaults = {f.name: f.default for f in dataclasses.fields(config)}
    for name in getattr(config, "ADDED_AT_DEFAULT", ()):
        if name not in out and getattr(config, name) == defaults[name]:
            out[name] = json.loads(json.dumps(getattr(config, name)))
    for f in dataclasses.fields(config):
        if f.name in out:
            out[f.name] = with_added_defaults(getattr(config, f.name), out[f.name])
    return out


def load_json(path: str | os.PathLike) -> dict:
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except FileNotFoundError:
        raise InputError(f"file not found: {path}") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, digit limits
        raise InputError(f"{path} is not valid JSON: {exc}") from None
    except RecursionError:
        raise InputError(f"{path}: JSON nested too deeply") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read it ({exc.strerror or exc})") from None
