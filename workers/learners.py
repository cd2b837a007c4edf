"""What a trial trains, built in one place: OFENet and its auxiliary learner, the agent's view of the features
and the agent. The trial and the memory estimate (orchestrator/rules/costs.py) both call ``build_learners``, so both
size the same networks."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from workers.agents import AGENTS, Agent
from workers.auxiliary import parse_objective
from workers.config import TrialConfig
from workers.ofenet import AuxLearner, Features, OFENet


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
    agent = AGENTS[cfg.algo].build(features, act_dim, cfg.agent_config(), device)
    return Learners(ofenet, aux_learner, features, agent)
