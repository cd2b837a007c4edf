"""The agents a trial can train, as a registry: each agent's whole face in one registration.

An agent is a class following the ``Agent`` protocol with a pydantic config model; ``register_agent``
names it with everything the rest of auxrl derives from it: its config block (``<name>:`` in a trial
config and, with the train fields added, in a spec), its ``--<name>-FIELD`` flags (from the config's
fields), its preset layers, its plot style, its measured rates or the agent its cost is priced as until it
has some, and the fields its digests leave out at their defaults. ``AgentBlocks`` is the one rule by which a
model (a trial config, a spec, a spec's per-env override) holds one block per registered agent
(workers/learners.py builds a trial's networks).

This module is the registry, empty until agents register; auxrl reads it through workers/agents.py, which
imports auxrl's own agents into it. They register the way a plugin's do, at the foot of their own modules
(``td3.py``, ``sac.py``, torch-free; their networks in ``td3_torch.py``, ``sac_torch.py``).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

from pydantic import BaseModel, PrivateAttr, ValidationError, model_serializer, model_validator

from workers.registry import check_new_name, defined_here, origin
from workers.strict import StrictModel, loosened

if TYPE_CHECKING:  # the registry imports no torch: a spec is read without it (workers/hyperparams.py)
    import numpy as np
    import torch

    from workers.replay import Batch
    from workers.tallies import Metrics


class Agent(Protocol):
    """What a trial needs of an agent. Actions are in the normalised range [-1, 1]. ``workers.torch_agent.TorchAgent``
    derives ``state_dict``, ``load_state_dict`` and ``action_scale`` from ``modules()`` and its optimisers."""

    action_scale: float | None
    """None: the trial rescales its actions to the env's bounds; m: scales them by m and clips them."""

    def act(self, obs: np.ndarray, *, deterministic: bool) -> np.ndarray: ...

    def policy(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions for a batch of observations (evaluation)."""
        ...

    def update(self, batch: Batch) -> Metrics:
        """One training step; its metrics, namespaced (``train/critic_loss``): 0-d tensors, detached (read
        on the host once per report, workers.tallies; floats are accepted too)."""
        ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...

    def modules(self) -> Mapping[str, torch.nn.Module | torch.Tensor]:
        """Its trained and target networks and learned tensors (checked for finiteness, sized by costs):
        ``trained`` ones count three times in memory (weights and Adam's two moments)."""
        ...

    def trained(self) -> tuple[str, ...]:
        """The names in ``modules()`` an optimiser trains (the rest are targets)."""
        ...


@dataclass(frozen=True)
class AgentStyle:
    """How the report draws an agent's curves and markers (matplotlib's spellings)."""

    linestyle: str = "--"
    marker: str = "^"
    side: int = 0
    """Where its markers sit beside another agent's at the same task: -1 left, 0 centre, 1 right."""
    hollow: bool = False
    """Markers drawn as outlines (told apart from a filled one where they overlap)."""

    @property
    def words(self) -> str:
        """The style said in a figure's title: ``solid (circles)``."""
        line = {"-": "solid", ":": "dotted", "--": "dashed", "-.": "dash-dot"}.get(self.linestyle, self.linestyle)
        marker = {"o": "circles", "s": "squares", "^": "triangles", "D": "diamonds", "v": "triangles down",
                  "*": "stars", "P": "plus signs", "X": "crosses"}.get(self.marker, f"{self.marker!r} markers")
        return f"{line} ({'hollow ' if self.hollow else ''}{marker})"


def styles_said(algos) -> str:
    """How the report tells these agents apart, in words: ``TD3 solid (circles), SAC dotted (hollow squares)``."""
    return ", ".join(f"{algo.upper()} {agent_style(algo).words}" for algo in dict.fromkeys(algos))


@dataclass(frozen=True)
class AgentKind:
    name: str
    cls: type | str
    """Built as ``cls(features, act_dim, config, device)``; a ``"module:Class"`` string is imported when the
    first agent is built (``build``), so that naming an agent does not import its networks."""
    config: type[BaseModel]
    """Its hyperparameters (a StrictModel): the ``<name>:`` block of trials and specs, the ``--<name>-FIELD`` flags."""
    style: AgentStyle = AgentStyle()
    presets: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """Per preset name, a layer for this agent's trials (its own block under its name, ``ofenet``, trial fields,
    and ``when``: (condition on env / her, layer) pairs), applied after the preset's own layers (workers/presets.py)."""
    priced_as: str | None = None
    """The agent whose measured rates price its trials until rates of its own are measured
    (orchestrator/rules/costs.py)."""
    rates: Mapping[str, Mapping[tuple[str, bool, bool], float]] = field(default_factory=dict)
    """Its measured training rates: per CPU kind (``AMD EPYC / avx512_bf16``, orchestrator/rules/costs.py's
    ``cpu_kind``), (env, uses OFENet, HER) -> env steps/s at 1 torch thread. auxrl's own agents' are in
    benchmarks/results/rates.json, which costs.py reads."""
    always_dumped: bool = False
    """Its block is part of every spec's and trial's dump, given or not (TD3's and SAC's: the digests of grids
    started before agents were a registry hold them); other agents' blocks only where given."""
    added_fields: tuple[str, ...] = ()
    """Fields of its config added after grids of it were started: a spec's digest leaves them out where they
    hold their default, so that such a grid keeps its digest (orchestrator/rules/spec.py)."""
    rank: int | None = None
    """Where it comes in every list (choices, flags, dumps, the report's legends): auxrl's own agents 0 (TD3) and
    1 (SAC), whichever module is imported first; None (a plugin's): after them, in the order they register."""
    origin: str = "auxrl"
    """The module that registered it: auxrl, or a plugin's (workers/plugins.py)."""

    def build(self, features: Any, act_dim: int, config: BaseModel, device: Any) -> Agent:
        """A new agent of this kind: ``cls(features, act_dim, config, device)``."""
        cls = self.cls
        if isinstance(cls, str):
            module, _, name = cls.partition(":")
            cls = getattr(importlib.import_module(module), name)
        agent = cls(features, act_dim, config, device)
        if not hasattr(agent, "action_scale"):
            raise TypeError(f"agent {self.name}: {type(agent).__name__} has no action_scale (derive "
                            "workers.plugin_api.TorchAgent, or set action_scale = None: rescale to the env's bounds)")
        return agent


AGENTS: dict[str, AgentKind] = {}


def register_agent(name: str, cls: type | str, config: type[BaseModel], *, style: AgentStyle | None = None,
                   presets: Mapping[str, Mapping[str, Any]] | None = None, priced_as: str | None = None,
                   rates: Mapping[str, Mapping[tuple[str, bool, bool], float]] | None = None,
                   always_dumped: bool = False, added_fields: tuple[str, ...] = (), rank: int | None = None
                   ) -> AgentKind:
    """Add an agent: from then on ``algo: <name>``, its ``<name>:`` block and its flags are valid in specs, flags
    and trials, and the report, the dry run and the tuner know it."""
    check_new_name("agent", name, AGENTS, _field_names())
    defined_here("agent", name)
    if not (isinstance(config, type) and issubclass(config, StrictModel)):
        raise ValueError(f"cannot register agent {name!r}: its config must be a workers.strict.StrictModel subclass "
                         "(no unknown key, finite numbers)")
    if loose := loosened(config):
        raise ValueError(f"cannot register agent {name!r}: its config loosens auxrl's rules for every config (no "
                         f"unknown key, frozen, finite numbers): {', '.join(loose)}; remove that model_config")
    if priced_as is not None and priced_as not in AGENTS:
        raise ValueError(f"cannot register agent {name!r}: priced_as {priced_as!r} is not a registered agent")
    if unknown := [f for f in added_fields if f not in config.model_fields]:
        raise ValueError(f"cannot register agent {name!r}: added_fields {', '.join(unknown)} are not fields of "
                         f"{config.__name__}")
    AGENTS[name] = AgentKind(name, cls, config, style or AgentStyle(), dict(presets or {}), priced_as,
                             {kind: dict(table) for kind, table in (rates or {}).items()}, always_dumped,
                             tuple(added_fields), rank, origin())
    ordered = sorted(AGENTS.values(), key=lambda k: (k.rank is None, k.rank or 0))  # stable: registration order
    AGENTS.clear()
    AGENTS.update((kind.name, kind) for kind in ordered)
    return AGENTS[name]


def _field_names() -> dict[str, str]:
    """The fields of the models that hold agent blocks (a block is a key beside them): names no agent may take."""
    found: dict[str, str] = {}
    stack = list(AgentBlocks.__subclasses__())
    while stack:
        model = stack.pop()
        stack += model.__subclasses__()
        for name in model.model_fields:
            found.setdefault(name, f"a field of {model.__name__} has that name")
    return found


def check_algo(algo: str) -> str:
    if algo not in AGENTS:
        raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(AGENTS)} (or load the plugin that "
                         "registers it: plugins: in the spec, --plugin on the command line)")
    return algo


def agent_style(algo: str) -> AgentStyle:
    """The report's style of ``algo`` (a default for an agent no longer registered: its runs are still drawn)."""
    kind = AGENTS.get(algo)
    return kind.style if kind is not None else AgentStyle()


class AgentBlocks(StrictModel):
    """A model holding one block per registered agent, under the agent's name (``td3: {lr: 1e-3}``), as if
    each were a field: validated by ``block_model`` (the agent's config; a spec adds its train fields), dumped
    beside the real fields, read as ``model.block(name)`` (or ``model.td3``). The registry may grow after this
    class is built (a plugin imported at run time), which fields cannot."""

    _blocks: dict[str, BaseModel] = PrivateAttr(default_factory=dict)
    BLOCKS_AFTER: ClassVar[str | None] = None
    """The field the blocks follow in a dump (None: at the end)."""

    @classmethod
    def block_model(cls, kind: AgentKind) -> type[BaseModel]:
        return kind.config

    @classmethod
    def extra_keys(cls) -> dict[str, type[BaseModel]]:
        """Keys beyond the fields, with their models (workers.strict.keys_at lists them as valid)."""
        return {name: cls.block_model(kind) for name, kind in AGENTS.items()}

    @classmethod
    def prepare(cls, data: dict[str, Any]) -> dict[str, Any]:
        """``data`` before any field is validated (a subclass fills it from elsewhere: presets)."""
        return data

    @model_validator(mode="wrap")
    @classmethod
    def _take_blocks(cls, data: Any, handler) -> Any:
        if not isinstance(data, dict):
            return handler(data)
        data = cls.prepare(data)
        given = {name: data[name] for name in data if name in AGENTS}
        model = handler({k: v for k, v in data.items() if k not in given})
        blocks, errors = {}, []
        for name, kind in AGENTS.items():
            if name not in given and not kind.always_dumped:
                continue
            value = given.get(name, {})
            try:
                blocks[name] = cls.block_model(kind).model_validate({} if value is None and name not in given
                                                                    else value)
            except ValidationError as err:
                errors += [{"type": e["type"], "loc": (name, *e["loc"]), "input": e["input"],
                            **({"ctx": e["ctx"]} if "ctx" in e else {})} for e in err.errors()]
        if errors:
            raise ValidationError.from_exception_data(cls.__name__, errors)
        model._blocks = blocks
        model.after_blocks()
        return model

    def after_blocks(self) -> None:
        """Checks of the whole model, its blocks included (a ValueError is a validation error)."""

    @model_serializer(mode="wrap")
    def _dump_blocks(self, handler, info) -> dict[str, Any]:
        data = handler(self)
        exclude = info.exclude or {}
        blocks = {name: block.model_dump(mode=info.mode, exclude_unset=info.exclude_unset,
                                         exclude_defaults=info.exclude_defaults, exclude_none=info.exclude_none)
                  for name, block in self._blocks.items() if name not in exclude}
        if self.BLOCKS_AFTER not in data:
            return {**data, **blocks}
        out: dict[str, Any] = {}
        for key, value in data.items():
            out[key] = value
            if key == self.BLOCKS_AFTER:
                out.update(blocks)
        return out

    def block(self, name: str) -> BaseModel:
        """Agent ``name``'s block: as given, else its model's defaults."""
        found = self._blocks.get(name)
        return found if found is not None else self.block_model(AGENTS[name])()

    def given_blocks(self) -> dict[str, BaseModel]:
        """The blocks this model holds (given, or dumped always), by agent."""
        return dict(self._blocks)

    def __getattr__(self, name: str) -> Any:
        if not name.startswith("_") and name in AGENTS:
            return self.block(name)
        return super().__getattr__(name)
