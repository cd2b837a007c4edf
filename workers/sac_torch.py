"""SAC (Haarnoja et al., 2018) on raw observations or OFENet features.

Yarats' pytorch_sac lineage (which the paper used): twin Q, tanh-squashed Gaussian actor with
tanh-bounded log-std, automatic temperature towards entropy -dim(a). Widths, learning rates
and batch follow the common 256-256 / 3e-4 / 256 setting (REFERENCE.md), not Yarats' 1024-wide
nets. The defaults are the original OFENet/pytorch_sac column; the authors' port fixed alpha = 0.05,
bounded the log-std to [-20, 2] and initialised orthogonally (``preset: authors``, workers/presets.py).
Actions live in [-1, 1]; the trial loop rescales them to the environment's bounds (or, with
``max_action``, scales and clips them as the authors' code does).
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from workers.nets import TwinQ, adam, autocast_once, backward, critic_step, mlp, orthogonal_init, soft_update
from workers.ofenet import Features
from workers.replay import Batch
from workers.sac import SACConfig
from workers.torch_agent import TorchAgent


class Actor(nn.Module):
    def __init__(self, in_dim: int, act_dim: int, cfg: SACConfig):
        super().__init__()
        self.net = mlp(in_dim, cfg.hidden, 2 * act_dim)
        self.log_std_min, self.log_std_max = cfg.log_std_min, cfg.log_std_max

    def forward(self, z_o: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.net(autocast_once(z_o)).chunk(2, dim=-1)
        # Smooth bound of the log-std into [min, max] (pytorch_sac).
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(log_std) + 1)
        return mu, log_std

    def sample(self, z_o: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised tanh-Gaussian sample and its log-probability."""
        mu, log_std = self(z_o)
        std = log_std.exp()
        u = mu + std * torch.randn_like(mu)
        log_prob = (-0.5 * ((u - mu) / std).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        # log|d tanh(u)/du| = 2 (log 2 - u - softplus(-2u)), numerically stable.
        log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return torch.tanh(u), log_prob


class SAC(TorchAgent):
    COUNTERS = ("updates",)

    def __init__(self, features: Features, act_dim: int, cfg: SACConfig, device: torch.device):
        self.cfg, self.features, self.device = cfg, features, device
        self.act_dim = act_dim
        self.action_scale = cfg.max_action
        self.actor = Actor(features.obs_dim, act_dim, cfg).to(device)
        self.critic = TwinQ(features.obs_act_dim, cfg.hidden).to(device)
        if cfg.init == "orthogonal":
            self.actor.apply(orthogonal_init)
            self.critic.apply(orthogonal_init)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), device=device, requires_grad=cfg.autotune)
        self.target_entropy = -float(act_dim)
        self.actor_optimizer = adam(self.actor.parameters(), lr=cfg.lr)
        self.critic_optimizer = adam(self.critic.parameters(), lr=cfg.lr)
        self.alpha_optimizer = adam([self.log_alpha], lr=cfg.alpha_lr)
        self.updates = 0

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.detach().exp()

    @torch.no_grad()
    def act(self, obs: np.ndarray, *, deterministic: bool) -> np.ndarray:
        with self.features.agent_view():
            z_o = self.features.z_o(torch.as_tensor(obs, device=self.device).unsqueeze(0))
            action = torch.tanh(self.actor(z_o)[0]) if deterministic else self.actor.sample(z_o)[0]
        return action[0].cpu().numpy()

    @torch.no_grad()
    def policy(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions (tanh of the mean) for a batch of observations (evaluation)."""
        with self.features.agent_view():
            mu, _ = self.actor(self.features.z_o(torch.as_tensor(obs, device=self.device)))
            return torch.tanh(mu).cpu().numpy()

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        metrics: dict[str, torch.Tensor] = {}
        with self.features.agent_view():
            alpha = self.alpha
            with torch.no_grad():
                z_o, z_next, z_both = self.features.z_o_pair(batch.obs, batch.next_obs)
                next_act, next_log_prob = self.actor.sample(z_next)
                z_oa, z_oa_next = self.features.z_oa_pair(z_both, batch.act, next_act)
                target_v = torch.min(*self.critic_target(z_oa_next)) - alpha * next_log_prob
                target_q = batch.rew + batch.not_done * cfg.gamma * target_v

            metrics.update(critic_step(self.critic, self.critic_optimizer, z_oa, target_q))

            self.updates += 1
            if self.updates % cfg.actor_freq == 0:
                action, log_prob = self.actor.sample(z_o)
                q = torch.min(*self.critic(self.features.z_oa(z_o, action)))
                actor_loss = (alpha * log_prob - q).mean()
                self.actor_optimizer.zero_grad(set_to_none=True)
                # Only actor gradients: no critic or OFENet weight gradient is computed at all.
                backward(actor_loss, inputs=list(self.actor.parameters()))
                self.actor_optimizer.step()
                metrics["train/actor_loss"] = actor_loss.detach()
                metrics["train/entropy"] = -log_prob.detach().mean()
                if cfg.autotune:
                    alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
                    self.alpha_optimizer.zero_grad(set_to_none=True)
                    backward(alpha_loss, inputs=[self.log_alpha])
                    self.alpha_optimizer.step()
                metrics["train/alpha"] = self.alpha.detach()
            if self.updates % cfg.target_freq == 0:
                soft_update(self.critic_target, self.critic, cfg.tau)
        return metrics

    def modules(self) -> dict[str, nn.Module | torch.Tensor]:
        return {"actor": self.actor, "critic": self.critic, "critic_target": self.critic_target,
                "log_alpha": self.log_alpha}

    def trained(self) -> tuple[str, ...]:
        return ("actor", "critic", "log_alpha")
