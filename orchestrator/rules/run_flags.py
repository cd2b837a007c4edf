"""``auxrl run``'s flags, generated from the config models' fields (name, type, default,
description), so that a new field of ``TrialConfig``, of its OFENet part or of a registered agent's
config (a plugin's too) is on the command line and in ``--help`` without a second edit, and its default
is written only once."""

from __future__ import annotations

import argparse
import json
import types
import typing
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from orchestrator.rules.errors import UserError
from workers.agents import AGENTS
from workers.config import TrialConfig, checkpoint_interval, describe_validation_error
from workers.hyperparams import OFENetConfig

EXECUTION = ("device", "threads", "checkpoint_dir", "checkpoint_every")  # where it runs, not what it computes
ALIASES = {"ofenet.layers": "--layers", "ofenet.units": "--units"}  # the short names the README uses
SKIPPED = ("her_config", "plugins")  # HER's settings are a spec's business; plugins come with --plugin
REGISTRIES = {"algo": AGENTS}  # fields whose choices are a registry's names (read when the parser is built)


def parts() -> dict[str, type[BaseModel]]:
    """The nested models whose scalar fields become ``--PART-FIELD``: OFENet's and each registered agent's."""
    return {"ofenet": OFENetConfig, **{name: kind.config for name, kind in AGENTS.items()}}


def positive(text: str) -> int:
    return _integer(text, 1)


def non_negative(text: str) -> int:
    return _integer(text, 0)


def _integer(text: str, low: int) -> int:
    kind = "positive" if low else "non-negative"
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a {kind} integer, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected a {kind} integer, got {value}")
    return value


def json_mapping(text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"expected a JSON object, e.g. '{{\"key\": true}}' ({err.msg})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return value


def _scalar(annotation: Any) -> Any:
    """The field's type without None (int | None -> int), or None for a non-scalar field."""
    if typing.get_origin(annotation) is typing.Annotated:  # a validated type (PresetName): its base type
        return _scalar(typing.get_args(annotation)[0])
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        return _scalar(args[0]) if len(args) == 1 else None
    if typing.get_origin(annotation) is Literal or annotation in (int, float, str, bool):
        return annotation
    if typing.get_origin(annotation) is dict:  # a mapping (env_kwargs) is given as JSON
        return dict
    return None


def _lower_bound(info: FieldInfo) -> float | None:
    for meta in info.metadata:
        if getattr(meta, "gt", None) is not None:
            return meta.gt + 1
        if getattr(meta, "ge", None) is not None:
            return meta.ge
    return None


def _add(group: argparse._ArgumentGroup, dest: str, info: FieldInfo, flags: list[str]) -> None:
    kind = _scalar(info.annotation)
    required = info.is_required()
    default = None if required else info.get_default(call_default_factory=True)
    text = (info.description or dest).replace("%", "%%")
    shown = "" if required or default is None else f" (default: {default})"
    if kind is bool:  # --her / --no-her: a default of True can be turned off too
        group.add_argument(*flags, dest=dest, action=argparse.BooleanOptionalAction, default=None,
                           help=text + shown)
        return
    # A required field (env, algo, ...) may come from --config instead: checked once flags and file are merged.
    kwargs: dict[str, Any] = {"dest": dest, "default": None, "help": text + (" (required unless in --config)"
                                                                            if required else shown),
                              "metavar": dest.rsplit(".", 1)[-1].upper()}
    if typing.get_origin(kind) is Literal or dest in REGISTRIES:
        kwargs["choices"] = list(REGISTRIES[dest]) if dest in REGISTRIES else list(typing.get_args(kind))
        del kwargs["metavar"]
    elif kind is int:
        low = _lower_bound(info)
        kwargs["type"] = positive if low == 1 else non_negative if low == 0 else int
    elif kind is float:
        kwargs["type"] = float
    elif kind is dict:
        kwargs["type"] = json_mapping
    group.add_argument(*flags, **kwargs)


def add_trial_flags(parser: argparse.ArgumentParser) -> None:
    """Every scalar field of TrialConfig (``--eval-every``) and of its parts (``--sac-tau``)."""
    trial = parser.add_argument_group("trial")
    trial.add_argument("--config", metavar="FILE", default=None,
                       help="a trial config (YAML: TrialConfig's fields, as each run's config.yaml artifact holds "
                       "them); flags given as well override its values")
    execution = parser.add_argument_group("execution")
    for name, info in TrialConfig.model_fields.items():
        if name in SKIPPED or name in parts() or _scalar(info.annotation) is None:
            continue
        _add(execution if name in EXECUTION else trial, name, info, [f"--{name.replace('_', '-')}"])
    for part, model in parts().items():
        group = parser.add_argument_group(f"{part} ({(model.__doc__ or '').strip().splitlines()[0]})"
                                          if model.__doc__ else part)
        for name, info in model.model_fields.items():
            if _scalar(info.annotation) is None:
                continue
            flags = [f"--{part}-{name.replace('_', '-')}"]
            if f"{part}.{name}" in ALIASES:
                flags.insert(0, ALIASES[f"{part}.{name}"])
            _add(group, f"{part}.{name}", info, flags)


SOURCE_LINE = "# source run: "  # config.yaml's line naming the run it was recorded with (reproduced_from)
SOURCE_RUN = "{run_id}"  # what a grid's queued config.yaml holds there until its run exists (tracking.grid)


def run_config(cfg: TrialConfig) -> dict[str, Any]:
    """The trial as ``auxrl run --config`` reads it: every field of what it computes, resolved (the env's
    defaults written out: warm-up, pre-training, OFENet's widths, score), without the blocks it does not use
    (the other agent's, OFENet's for a baseline, HER's without HER) and without where it ran (EXECUTION)."""
    data = cfg.resolved()
    for name in EXECUTION:
        data.pop(name, None)
    if cfg.preset is None:
        data.pop("preset")  # resolved() says "none"; the field takes a preset's name or nothing
    return data


def run_config_yaml(cfg: TrialConfig, source_run: str | None = None) -> str:
    """``run_config`` as the YAML file each trial's run holds (artifact ``config.yaml``), naming that run."""
    source = f"{SOURCE_LINE}{source_run}\n" if source_run else ""
    return (f"# trial {cfg.key}: auxrl run --config config.yaml runs it again (same seed, same curve on CPU)\n"
            f"{source}" + yaml.safe_dump(run_config(cfg), sort_keys=False))


def config_source(path: str | None) -> str | None:
    """The run a config.yaml was recorded with (its ``# source run:`` line), or None."""
    if not path:
        return None
    from orchestrator.rules.yaml_files import read_yaml_text

    for line in read_yaml_text(path, "trial config", "a run's config.yaml").splitlines():
        if line.startswith(SOURCE_LINE):
            run_id = line.removeprefix(SOURCE_LINE).strip()
            return run_id if run_id and run_id != SOURCE_RUN else None
    return None


def config_plugins(path: str | None) -> list[str]:
    """The ``plugins:`` a trial config file lists ([] without one, or where the file cannot be read: that is
    said when it is read as the trial's config)."""
    if not path:
        return []
    from orchestrator.rules.yaml_files import SpecError, parse_yaml_mapping, read_yaml_text

    try:
        _, data = parse_yaml_mapping(read_yaml_text(path, "trial config"), path, "trial config")
    except SpecError:
        return []
    plugins = data.get("plugins")
    return [p for p in plugins if isinstance(p, str)] if isinstance(plugins, list) else []


def _file_data(path: str) -> dict[str, Any]:
    from orchestrator.rules.yaml_files import parse_yaml_mapping, read_yaml_text

    _, data = parse_yaml_mapping(read_yaml_text(path, "trial config", "a run's config.yaml"), path,
                                 "trial config", "TrialConfig's fields (env, algo, aux, seed, steps, ...)")
    unknown = sorted(set(data) - set(TrialConfig.model_fields) - set(AGENTS))
    if unknown:
        raise UserError(f"--config {path}: unknown field {unknown[0]!r} (a trial config holds TrialConfig's fields: "
                        "env, algo, aux, seed, steps, ...)")
    return data


def trial_config_from_args(args: argparse.Namespace) -> TrialConfig:
    """The TrialConfig the flags describe, over ``--config FILE`` when given: flags not given keep the
    file's values, then the models' defaults."""
    given = {k: v for k, v in vars(args).items() if v is not None}
    config = getattr(args, "config", None)
    data: dict[str, Any] = _file_data(config) if config else {}
    if getattr(args, "plugin", None):
        data["plugins"] = list(dict.fromkeys([*(data.get("plugins") or []), *args.plugin]))
    for name in (*TrialConfig.model_fields, *AGENTS):
        if name in parts():
            part = {k.split(".", 1)[1]: v for k, v in given.items() if k.startswith(f"{name}.")}
            if part:
                data[name] = {**(data.get(name) or {}), **part}
        elif name in given:
            data[name] = given[name]
    missing = [f"--{n.replace('_', '-')}" for n, info in TrialConfig.model_fields.items()
               if info.is_required() and n not in data]
    if missing:
        raise UserError(f"the following arguments are required: {', '.join(missing)} (or give them in --config FILE)")
    try:
        cfg = TrialConfig(**data)
    except ValidationError as err:
        where = f"--config {config}: " if config else ""
        raise UserError(where + describe_validation_error(err)) from None
    if cfg.checkpoint_dir and cfg.checkpoint_every is None:  # a checkpoint directory: checkpoints by the one rule
        cfg = cfg.model_copy(update={"checkpoint_every": checkpoint_interval(cfg)})
    return cfg
