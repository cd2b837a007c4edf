"""Preallocated float32 replay buffer that owns its RNG and keeps terminated/truncated apart."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True, slots=True)
class Batch:
    obs: torch.Tensor
    act: torch.Tensor
    """Actions in the agent's normalised [-1, 1] range."""
    rew: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    """1.0 where the episode ended in a terminal state: no bootstrapping from next_obs."""
    truncated: torch.Tensor
    """1.0 where a time limit cut the episode: next_obs is still bootstrapped from."""

    @property
    def not_done(self) -> torch.Tensor:
        """Bootstrap mask: only true terminations stop the value target (truncation does not)."""
        return 1.0 - self.terminated


class ReplayBuffer:
    """Circular buffer of transitions stored as float32 tensors on ``device``."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, *, seed: int, device: torch.device | str = "cpu"):
        self.capacity = int(capacity)
        self.device = torch.device(device)
        self.rng = np.random.default_rng(seed)
        self.ptr = 0
        self.size = 0

        def alloc(*shape: int) -> torch.Tensor:
            return torch.zeros((self.capacity, *shape), dtype=torch.float32, device=self.device)

        self.obs = alloc(obs_dim)
        self.act = alloc(act_dim)
        self.rew = alloc()
        self.next_obs = alloc(obs_dim)
        self.terminated = alloc()
        self.truncated = alloc()

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, act: np.ndarray, rew: float, next_obs: np.ndarray,
            terminated: bool, truncated: bool) -> None:
        i = self.ptr
        self.obs[i] = torch.as_tensor(obs)
        self.act[i] = torch.as_tensor(act)
        self.rew[i] = float(rew)
        self.next_obs[i] = torch.as_tensor(next_obs)
        self.terminated[i] = float(terminated)
        self.truncated[i] = float(truncated)
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> Batch:
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        idx = torch.from_numpy(self.rng.integers(0, self.size, size=batch_size)).to(self.device)
        return Batch(
            obs=self.obs[idx], act=self.act[idx], rew=self.rew[idx], next_obs=self.next_obs[idx],
            terminated=self.terminated[idx], truncated=self.truncated[idx],
        )

    _FIELDS = ("obs", "act", "rew", "next_obs", "terminated", "truncated")

    def state_dict(self) -> dict:
        """Only the filled part is saved, so a checkpoint grows with the data, not the capacity."""
        n = self.size
        return {
            "ptr": self.ptr, "size": n, "rng": self.rng.bit_generator.state,
            **{f: getattr(self, f)[:n].cpu().clone() for f in self._FIELDS},
        }

    def load_state_dict(self, state: dict) -> None:
        n = int(state["size"])
        if n > self.capacity:
            raise ValueError(f"checkpoint holds {n} transitions, more than the capacity {self.capacity}")
        for f in self._FIELDS:
            getattr(self, f)[:n] = state[f].to(self.device)
        self.ptr, self.size = int(state["ptr"]), n
        self.rng.bit_generator.state = state["rng"]
