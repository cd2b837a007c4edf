"""A third agent: DDPG as Fujimoto et al. (2018) re-tuned it ("OurDDPG" of their TD3 repository): one critic,
actor and critic 256-256 with Adam at 3e-4, discount 0.99, Polyak 0.005, Gaussian exploration noise 0.1, the
actor updated at every critic update, no target policy smoothing. It sees raw observations or OFENet's
features through ``Features`` as TD3 and SAC do, so every auxiliary task works with it.

    auxrl run --plugin examples.ddpg --env Pendulum-v1 --algo ddpg --aux none --seed 0 --steps 8000 --ddpg-lr 1e-3
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from pydantic import Field
from torch import nn
from torch.nn import functional as F

from workers import plugin_api as api

__version__ = "1.1"


class DDPGConfig(api.StrictModel):
    """DDPG's hyperparameters (OurDDPG's values)."""

    hidden: api.Widths = Field((256, 256), min_length=1, description="actor and critic hidden widths")
    lr: float = Field(3e-4, gt=0, le=1, description="Adam learning rate of actor and critic")
    gamma: float = Field(0.99, gt=0, le=1, description="discount factor")
    tau: float = Field(0.005, gt=0, le=1, description="Polyak rate of the target networks")
    exploration_noise: float = Field(0.1, ge=0, description="Gaussian action noise std (actions in [-1, 1])")


class DDPG(api.TorchAgent):
    """Its checkpoint (networks, optimisers) and action scale come from TorchAgent and ``modules()``."""

    def __init__(self, features: api.Features, act_dim: int, cfg: DDPGConfig, device: torch.device):
        self.cfg, self.features, self.device = cfg, features, device
        self.actor = api.mlp(features.obs_dim, cfg.hidden, act_dim).to(device)
        self.critic = api.mlp(features.obs_act_dim, cfg.hidden, 1).to(device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optimizer = api.adam(self.actor.parameters(), lr=cfg.lr)
        self.critic_optimizer = api.adam(self.critic.parameters(), lr=cfg.lr)

    def _pi(self, net: nn.Module, z_o: torch.Tensor) -> torch.Tensor:
        return torch.tanh(net(api.autocast_once(z_o)))

    def _q(self, net: nn.Module, z_oa: torch.Tensor) -> torch.Tensor:
        return net(api.autocast_once(z_oa)).squeeze(-1).float()

    @torch.no_grad()
    def act(self, obs: np.ndarray, *, deterministic: bool) -> np.ndarray:
        with self.features.agent_view():
            action = self._pi(self.actor, self.features.z_o(torch.as_tensor(obs, device=self.device).unsqueeze(0)))[0]
        if not deterministic:
            action = (action + self.cfg.exploration_noise * torch.randn_like(action)).clamp(-1.0, 1.0)
        return action.float().cpu().numpy()

    @torch.no_grad()
    def policy(self, obs: np.ndarray) -> np.ndarray:
        with self.features.agent_view():
            z_o = self.features.z_o(torch.as_tensor(obs, device=self.device))
            return self._pi(self.actor, z_o).float().cpu().numpy()

    def update(self, batch: api.Batch) -> dict[str, float]:
        cfg = self.cfg
        with self.features.agent_view():
            with torch.no_grad():
                z_o, z_next, z_both = self.features.z_o_pair(batch.obs, batch.next_obs)
                next_act = self._pi(self.actor_target, z_next).float()
                z_oa, z_oa_next = self.features.z_oa_pair(z_both, batch.act, next_act)
                target_q = batch.rew + batch.not_done * cfg.gamma * self._q(self.critic_target, z_oa_next)
            critic_loss = F.mse_loss(self._q(self.critic, z_oa), target_q)
            self.critic_optimizer.zero_grad(set_to_none=True)
            api.backward(critic_loss, inputs=list(self.critic.parameters()))
            self.critic_optimizer.step()
            actor_loss = -self._q(self.critic, self.features.z_oa(z_o, self._pi(self.actor, z_o).float())).mean()
            self.actor_optimizer.zero_grad(set_to_none=True)
            api.backward(actor_loss, inputs=list(self.actor.parameters()))  # the actor's gradients only
            self.actor_optimizer.step()
            api.soft_update(self.critic_target, self.critic, cfg.tau)
            api.soft_update(self.actor_target, self.actor, cfg.tau)
        return {"train/critic_loss": critic_loss.item(), "train/actor_loss": actor_loss.item()}

    def modules(self) -> dict[str, nn.Module]:
        return {"actor": self.actor, "actor_target": self.actor_target, "critic": self.critic,
                "critic_target": self.critic_target}

    def trained(self) -> tuple[str, ...]:
        return ("actor", "critic")


# Priced as TD3 until this machine has DDPG's own rates (one critic instead of two: a little faster);
# under preset authors it gets TD3's evaluation count.
api.register_agent("ddpg", DDPG, DDPGConfig, style=api.AgentStyle("-.", "D", 0), priced_as="td3",
               presets={"authors": {"eval_episodes": 10}})
