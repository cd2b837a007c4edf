"""TD3 (Fujimoto et al., 2018) on raw observations or OFENet features.

Defaults follow Fujimoto's reference implementation, which the paper used (Sect. 5). The
agent works in a normalised action space [-1, 1] (max_action = 1); the trial loop rescales
actions to the environment's bounds.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from workers.nets import TwinQ, adam, autocast_once, backward, critic_step, mlp, soft_update
from workers.ofenet import Features
from workers.replay import Batch
from workers.strict import Widths
from workers.td3 import TD3Config
from workers.torch_agent import TorchAgent


class Actor(nn.Module):
    def __init__(self, in_dim: int, act_dim: int, hidden: Widths):
        super().__init__()
        self.net = mlp(in_dim, hidden, act_dim)

    def forward(self, z_o: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(autocast_once(z_o)))


class TD3(TorchAgent):
    COUNTERS = ("updates",)

    def __init__(self, features: Features, act_dim: int, cfg: TD3Config, device: torch.device):
        self.cfg, self.features, self.device = cfg, features, device
        self.act_dim = act_dim
        self.actor = Actor(features.obs_dim, act_dim, cfg.hidden).to(device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic = TwinQ(features.obs_act_dim, cfg.hidden).to(device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optimizer = adam(self.actor.parameters(), lr=cfg.lr)
        self.critic_optimizer = adam(self.critic.parameters(), lr=cfg.lr)
        self.updates = 0

    @torch.no_grad()
    def act(self, obs: np.ndarray, *, deterministic: bool) -> np.ndarray:
        with self.features.agent_view():
            z_o = self.features.z_o(torch.as_tensor(obs, device=self.device).unsqueeze(0))
            action = self.actor(z_o)[0]
        if not deterministic:
            action = (action + self.cfg.exploration_noise * torch.randn_like(action)).clamp(-1.0, 1.0)
        return action.cpu().numpy()

    @torch.no_grad()
    def policy(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions for a batch of observations (evaluation: one forward for all episodes)."""
        with self.features.agent_view():
            return self.actor(self.features.z_o(torch.as_tensor(obs, device=self.device))).cpu().numpy()

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        metrics: dict[str, torch.Tensor] = {}
        with self.features.agent_view():
            with torch.no_grad():
                z_o, z_next, z_both = self.features.z_o_pair(batch.obs, batch.next_obs)
                noise = (torch.randn_like(batch.act) * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
                next_act = (self.actor_target(z_next) + noise).clamp(-1.0, 1.0)
                z_oa, z_oa_next = self.features.z_oa_pair(z_both, batch.act, next_act)
                target_q = torch.min(*self.critic_target(z_oa_next))
                target_q = batch.rew + batch.not_done * cfg.gamma * target_q

            metrics.update(critic_step(self.critic, self.critic_optimizer, z_oa, target_q))

            self.updates += 1
            if self.updates % cfg.policy_freq == 0:
                actor_loss = -self.critic.q1(self.features.z_oa(z_o, self.actor(z_o))).mean()
                self.actor_optimizer.zero_grad(set_to_none=True)
                # Only actor gradients: no critic or OFENet weight gradient is computed at all.
                backward(actor_loss, inputs=list(self.actor.parameters()))
                self.actor_optimizer.step()
                soft_update(self.critic_target, self.critic, cfg.tau)
                soft_update(self.actor_target, self.actor, cfg.tau)
                metrics["train/actor_loss"] = actor_loss.detach()
        return metrics

    def modules(self) -> dict[str, nn.Module]:
        return {"actor": self.actor, "actor_target": self.actor_target, "critic": self.critic,
                "critic_target": self.critic_target}

    def trained(self) -> tuple[str, ...]:
        return ("actor", "critic")
