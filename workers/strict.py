"""The one rule every field of a config obeys, wherever it comes from (a spec, a flag, a trial's
config.yaml, a tuning space): no key it does not know, frozen once built, every number finite (no NaN or
infinity: pydantic's ``allow_inf_nan=False``), and never a boolean where a number belongs (YAML reads
``true``/``yes``/``on`` as booleans, which Python would take as 1: ``steps: true`` is refused, not read as one
step). Widths and counts in lists are positive (``Widths``). Every config model derives from ``StrictModel``."""

from __future__ import annotations

import difflib
import types
import typing
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

PositiveInt = Annotated[int, Field(gt=0)]
Widths = tuple[PositiveInt, ...]
"""Layer widths (``td3.hidden``, ``sac.hidden``, HER's): one positive int per layer."""

NOT_A_NUMBER = "a boolean is not a number (YAML reads true/false/yes/no/on/off as booleans): give a number"


def _numeric(annotation: Any) -> tuple[bool, bool]:
    """(whether the field takes a number itself, whether it takes a sequence of numbers)."""
    if annotation in (int, float):
        return True, False
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is Annotated:
        return _numeric(args[0])
    if origin in (typing.Union, types.UnionType):
        found = [_numeric(a) for a in args if a is not type(None)]
        if any(a is bool for a in args):
            return False, False
        return any(f[0] for f in found), any(f[1] for f in found)
    if origin in (tuple, list):
        return False, any(_numeric(a)[0] for a in args if a is not Ellipsis)
    return False, False


class StrictModel(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_boolean_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        field = cls.model_fields.get(info.field_name or "")
        if field is None:
            return value
        scalar, sequence = _numeric(field.annotation)
        if scalar and isinstance(value, bool):
            raise ValueError(NOT_A_NUMBER)
        if sequence and isinstance(value, (list, tuple)) and any(isinstance(v, bool) for v in value):
            raise ValueError(NOT_A_NUMBER)
        return value


RULES = {"extra": "forbid", "frozen": True, "allow_inf_nan": False}
"""StrictModel's config, which no subclass may loosen."""


def loosened(model: type[BaseModel]) -> list[str]:
    """Where ``model`` or a model in its fields loosens StrictModel's rules (``extra='allow'``, say, or
    ``allow_inf_nan=True``): ``'Model.key=value'`` per loosened rule, or the model that is not a StrictModel."""
    found, seen, stack = [], set(), [model]
    while stack:
        current = stack.pop()
        if current in seen:
            continue
        seen.add(current)
        if not issubclass(current, StrictModel):
            found.append(f"{current.__name__} (not a StrictModel)")
            continue
        found += [f"{current.__name__}.{key}={current.model_config.get(key)!r}" for key, want in RULES.items()
                  if current.model_config.get(key) != want]
        if current._no_boolean_numbers.__func__ is not StrictModel._no_boolean_numbers.__func__:
            found.append(f"{current.__name__}._no_boolean_numbers (overridden)")
        for field in current.model_fields.values():
            stack += _models_in(field.annotation)
    return found


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The models a field's annotation holds (through Optional, unions, lists, tuples and dict values)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    found = []
    for arg in typing.get_args(annotation):
        found += _models_in(arg)
    return found


def keys_at(model: type[BaseModel], loc: tuple) -> list[str]:
    """The keys a mapping at ``loc`` (a pydantic error location, the unknown key last) may hold: the fields
    of the model found by walking ``model``'s fields along ``loc`` (list indices, dict keys and the union
    member names pydantic puts into locations are passed over). Empty where no model is found."""
    current: list[type[BaseModel]] = [model]
    for part in loc[:-1]:
        if not isinstance(part, str):
            continue
        below = [m for c in current for m in _models_below(c, part)]
        if below:
            current = below
    keys: list[str] = []
    for c in current:
        keys += [k for k in (*c.model_fields, *_extra_keys(c)) if k not in keys]
    return keys


def _extra_keys(model: type[BaseModel]) -> dict[str, type[BaseModel]]:
    """Keys a model takes beside its fields (workers.agents.AgentBlocks: one block per registered agent)."""
    extra = getattr(model, "extra_keys", None)
    return extra() if callable(extra) else {}


def _models_below(model: type[BaseModel], key: str) -> list[type[BaseModel]]:
    if key in model.model_fields:
        return _models_in(model.model_fields[key].annotation)
    below = _extra_keys(model).get(key)
    return [below] if below is not None else []


def unknown_key(model: type[BaseModel], loc: tuple) -> str:
    """'unknown key' said with the nearest valid key and the keys valid at that level."""
    keys = keys_at(model, loc)
    if not keys:
        return "unknown key"
    near = difflib.get_close_matches(str(loc[-1]), keys, n=1, cutoff=0.6)
    hint = f"; did you mean '{near[0]}'?" if near else ""
    return f"unknown key{hint} (valid keys here: {', '.join(keys)})"
