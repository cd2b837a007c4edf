"""The agents a trial can train, as a registry, and the one function that builds a trial's learners.

An agent is a class following the ``Agent`` protocol with a pydantic config model; ``AGENTS`` names
each (TD3 and SAC here). Config validation, spec axes, flags, presets, costs, HER settings and the
report iterate over it, so a third agent is one ``register_agent`` call. ``build_learners`` makes
OFENet, its auxiliary learner, the agent's view of the features and the agent: the trial and the
memory estimate (orchestrator/costs.py) call it, so both size the same networks.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch
from pydantic import BaseModel

from workers.auxiliary import parse_objective
from workers.ofenet import AuxLearner, Features, OFENet
from workers.replay import Batch
from workers.sac import SAC, SACConfig
from workers.td3 import TD3, TD3Config

if TYPE_CHECKING:
    from workers.config import TrialConfig


class Agent(Protocol):
    """What a trial needs of an agent. Actions are in the normalised range [-1, 1]."""

    def act(self, obs: np.ndarray, *, deterministic: bool) -> np.ndarray: ...

    def policy(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions for a batch of observations (evaluation)."""
        ...

    def update(self, batch: Batch) -> dict[str, float]:
        """One training step; its metrics, namespaced (``train/critic_loss``)."""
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
class AgentKind:
    name: str
    cls: type
    """Built as ``cls(features, act_dim, config, device)``."""
    config: type[BaseModel]
    """Its hyperparameters (frozen, extra='forbid'); a spec's ``<name>:`` block where the spec has one."""


AGENTS: dict[str, AgentKind] = {}


def register_agent(name: str, cls: type, config: type[BaseModel]) -> AgentKind:
    """Add an agent: from then on ``algo: <name>`` is valid in specs, flags and trials."""
    if name in AGENTS:
        raise ValueError(f"agent {name!r} is registered already")
    AGENTS[name] = AgentKind(name, cls, config)
    return AGENTS[name]


register_agent("td3", TD3, TD3Config)
register_agent("sac", SAC, SACConfig)


def check_algo(algo: str) -> str:
    if algo not in AGENTS:
        raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(AGENTS)}")
    return algo


@dataclass
class Learners:
    """What a trial trains: OFENet and its learner (None for the baseline), the features the agent
    reads, and the agent."""

    ofenet: OFENet | None
    aux_learner: AuxLearner | None
    features: Features
    agent: Agent

    def modules(self) -> dict[str, torch.nn.Module | torch.Tensor]:
        found = dict(self.agent.modules())
        if self.ofenet is not None:
            found["ofenet"] = self.ofenet
        return found


def build_learners(cfg: TrialConfig, obs_dim: int, act_dim: int, target_dim: int,
                   device: torch.device | str = "cpu") -> Learners:
    device = torch.device(device)
    ofenet = aux_learner = None
    if cfg.uses_ofenet:
        objective = parse_objective(cfg.aux)
        ofenet = OFENet(obs_dim, act_dim, objective.width(target_dim), layers=cfg.ofenet_layers,
                        units=cfg.ofenet_units, cfg=cfg.ofenet).to(device)
        aux_learner = AuxLearner(ofenet, cfg.ofenet, objective=objective, target_dim=target_dim, compile=cfg.compile)
    features = Features(ofenet, obs_dim, act_dim)
    agent = AGENTS[cfg.algo].cls(features, act_dim, cfg.agent_config(), device)
    return Learners(ofenet, aux_learner, features, agent)
