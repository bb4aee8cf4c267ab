"""``PlannerConfig`` fields named by dotted paths, and the tuned-parameters file that holds {path: value} pairs.

A field is named by its dotted path in ``PlannerConfig`` (``clearance``, ``solver.lambda_smooth``,
``astar.w_time``); ``optimizer.`` and ``search.`` stand for ``solver.`` and ``astar.`` (the config's properties of
those names). The robot limits v_max, a_max, ground_judge and kappa_max are set at the top level (the config copies
them into the solver and the search), so ``solver.v_max`` is refused. A value given as a string is parsed as the
field's type (float, int, bool as true/false or 1/0).

A tuned-parameters file (``save_tuned``, e.g. the experiments' ``tune`` writes one) is JSON
``{"planner_params": {path: value}, "meta": {...}}``; ``load_tuned`` sets its values on any base config (the
experiments' ``PlannerConfig()`` or the closed loop's ``LoopConfig.planner``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path

from omega_jax.planning.planner import PlannerConfig
from omega_jax.runtime.files import write_atomic

__all__ = ["LIMITS", "changed_values", "config_value", "load_tuned", "parse_value", "read_tuned", "save_tuned",
           "with_value"]

_ALIASES = {"optimizer": "solver", "search": "astar"}
LIMITS = ("v_max", "a_max", "ground_judge", "kappa_max")  # top-level only: copied into the solver and the search


def _resolve(config, path: str) -> tuple[list[str], type]:
    """The field names along ``path`` (aliases replaced) and the last field's type; a ValueError naming path."""
    parts = path.split(".")
    parts = [_ALIASES.get(parts[0], parts[0])] + parts[1:]
    if len(parts) > 1 and parts[-1] in LIMITS:
        raise ValueError(f"{path}: set the robot limit {parts[-1]} at the top level (PlannerConfig.{parts[-1]}), "
                         f"the config copies it into the solver and the search")
    node = config
    for i, name in enumerate(parts):
        fields = {f.name: f for f in dataclasses.fields(node)} if dataclasses.is_dataclass(node) else {}
        if name not in fields:
            where = ".".join(parts[:i]) or "PlannerConfig"
            raise ValueError(f"{path}: {where} has no field {name!r} (fields: {', '.join(sorted(fields))})")
        node = getattr(node, name)
    if dataclasses.is_dataclass(node):
        raise ValueError(f"{path}: names a group of fields, not one (e.g. {path}.{dataclasses.fields(node)[0].name})")
    return parts, type(node)


def _convert(path: str, kind: type, text):
    try:
        if not isinstance(text, str):
            return kind(text)
        if kind is bool:
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("true", "1")
        return kind(text)
    except (TypeError, ValueError):
        raise ValueError(f"{path}={text!r}: not a {kind.__name__}") from None


def config_value(config: PlannerConfig, path: str):
    """The value of the field at ``path`` (module doc) of ``config``."""
    parts, _ = _resolve(config, path)
    return functools.reduce(getattr, parts, config)


def parse_value(config: PlannerConfig, path: str, text):
    """``text`` (a string, or a number or bool) as the type of the field at ``path`` of ``config``; a ValueError
    naming the path for an unknown field or a bad value."""
    _, kind = _resolve(config, path)
    return _convert(path, kind, text)


def with_value(config: PlannerConfig, path: str, value) -> PlannerConfig:
    """``config`` with the field at ``path`` set to ``value`` (a string is parsed as the field's type: float, int,
    bool as true/false); a ValueError naming the path for an unknown field or a bad value."""
    parts, kind = _resolve(config, path)
    value = _convert(path, kind, value)

    def replace(node, names):
        if len(names) == 1:
            return dataclasses.replace(node, **{names[0]: value})
        return dataclasses.replace(node, **{names[0]: replace(getattr(node, names[0]), names[1:])})

    return replace(config, parts)


def changed_values(config: PlannerConfig, base: PlannerConfig = PlannerConfig()) -> dict:
    """{path: value} of every field where ``config`` differs from ``base`` (the limits inside the solver and the
    search left out: the top-level ones set them), so that ``with_value`` of each on ``base`` gives ``config``."""
    out = {}

    def walk(node, other, prefix):
        for f in dataclasses.fields(node):
            value, was = getattr(node, f.name), getattr(other, f.name)
            if dataclasses.is_dataclass(value):
                walk(value, was, f"{prefix}{f.name}.")
            elif value != was and not (prefix and f.name in LIMITS):
                out[prefix + f.name] = value

    walk(config, base, "")
    return out


def save_tuned(path: str | os.PathLike, values: dict, meta: dict | None = None) -> Path:
    """Writes {"planner_params": {path: value}, "meta": meta} (``with_value`` paths) as JSON, atomically."""
    doc = {"planner_params": dict(values), "meta": meta or {}}
    return write_atomic(path, (json.dumps(doc, indent=1, default=str) + "\n").encode())


def read_tuned(path: str | os.PathLike) -> dict:
    """The {path: value} parameters of a ``save_tuned`` file, unchecked against any config; a ValueError naming
    the file when it cannot be read or has no "planner_params" mapping."""
    try:
        doc = json.loads(Path(path).read_text())
        values = doc["planner_params"]
        if not isinstance(values, dict):
            raise TypeError(f"planner_params is a {type(values).__name__}, not a mapping of paths to values")
    except OSError as e:
        raise ValueError(f"{path}: cannot read the tuned-parameters file ({e.strerror or e})") from None
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a tuned-parameters file ({e})") from None
    return values


def load_tuned(path: str | os.PathLike, config: PlannerConfig = PlannerConfig()) -> PlannerConfig:
    """``config`` with the planner parameters of a ``save_tuned`` file set; a ValueError naming the file when it
    cannot be read, has no "planner_params" mapping, or a parameter is unknown or bad (naming the parameter)."""
    for name, value in read_tuned(path).items():
        try:
            config = with_value(config, name, value)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
    return config
