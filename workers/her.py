"""Hindsight Experience Replay (Andrychowicz et al., 2017) for flattened goal-env observations.

Transitions are stored flat, as the agent and OFENet see them: ``[observation, achieved_goal,
desired_goal]`` (workers/envs.py). At sample time a fraction k / (k + 1) of the batch (k =
``n_sampled_goal``, 'future' strategy) gets its desired goal replaced by the achieved goal of a
transition later in the same episode, in both o_t and o_{t+1}, and its reward recomputed with
the environment's vectorised ``compute_reward``. The result is the same ``Batch`` as the plain
buffer, so TD3, SAC and OFENet train on it unchanged (OFENet on the relabelled batch).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from workers.hyperparams import HERConfig
from workers.replay import (
    Batch,
    CircularBuffer,
    Need,
    NextActions,
    NextDones,
    NextObs,
    NextRewards,
    ObservationStore,
    discounted,
)

RewardFn = Callable[[np.ndarray, np.ndarray, dict | None], np.ndarray]


def _take(array: np.ndarray, rows: np.ndarray) -> np.ndarray:
    return array[rows]


class HerReplayBuffer(CircularBuffer):
    """Episode-aware buffer over flat goal observations; relabels with the 'future' strategy.
    ``ep_end`` changes when an episode ends, so checkpoints carry it whole (``_extra``)."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, *, seed: int, key_dims: dict[str, int],
                 compute_reward: RewardFn, cfg: HERConfig, device: torch.device | str = "cpu",
                 needs: tuple[Need, ...] = ()):
        self.capacity = int(capacity)
        self.needs = tuple(needs)
        self.device = torch.device(device)
        self.rng = np.random.default_rng(seed)
        self.compute_reward = compute_reward
        self.relabel_fraction = cfg.relabel_fraction
        n_obs = key_dims["observation"]
        n_goal = key_dims["achieved_goal"]
        self.achieved = slice(n_obs, n_obs + n_goal)
        self.desired = slice(n_obs + n_goal, n_obs + 2 * n_goal)
        self.observations = ObservationStore(self.capacity, obs_dim, lambda *shape: np.zeros(shape, np.float32),
                                             lambda row: np.asarray(row, np.float32))
        self.act = np.zeros((self.capacity, act_dim), np.float32)
        self.rew = np.zeros(self.capacity, np.float32)
        self.terminated = np.zeros(self.capacity, np.float32)
        self.truncated = np.zeros(self.capacity, np.float32)
        # Absolute transition counts: where each transition's episode starts and ends (exclusive).
        self.ep_end = np.full(self.capacity, -1, np.int64)  # -1: episode still running
        self.added = 0
        self.episode_start = 0
        self._init_checkpoints()

    def add(self, obs: np.ndarray, act: np.ndarray, rew: float, next_obs: np.ndarray,
            terminated: bool, truncated: bool) -> None:
        i = self.ptr
        self.observations.put(i, obs, next_obs, terminated or truncated)
        self.act[i], self.rew[i] = act, rew
        self.terminated[i], self.truncated[i] = terminated, truncated
        self.ep_end[i] = -1
        self.added += 1
        if terminated or truncated:
            idx = np.arange(self.episode_start, self.added) % self.capacity
            self.ep_end[idx] = self.added
            self.episode_start = self.added

    def sample(self, batch_size: int) -> Batch:
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        oldest = self.added - self.size
        absolute = self.rng.integers(oldest, self.added, size=batch_size)
        idx = absolute % self.capacity
        obs, rew = self.obs[idx], self.rew[idx].copy()  # fancy indexing: copies
        next_obs = self.observations.next_obs(idx, _take)

        relabel = self.rng.random(batch_size) < self.relabel_fraction
        following = {need: self.observations.following(idx, need.k, _take) for need in self.needs
                     if isinstance(need, NextObs)}
        goals = None
        if relabel.any():
            t = absolute[relabel]
            end = np.where(self.ep_end[idx[relabel]] < 0, self.added, self.ep_end[idx[relabel]])
            future = self.rng.integers(t, end)  # a later (or the same) transition of the episode
            goals = self.observations.next_obs(future % self.capacity, _take)[:, self.achieved]
            obs[relabel, self.desired] = goals
            next_obs[relabel, self.desired] = goals
            for steps, _ in following.values():  # the episode's goal is the relabelled one in every later step
                for step in steps:
                    step[relabel, self.desired] = goals
            rew[relabel] = self.compute_reward(next_obs[relabel, self.achieved], goals, None)

        def tensor(array: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32)).to(self.device)

        extras = {}
        for need, (steps, valid) in following.items():
            extras[need.key], extras[need.key + "_valid"] = tensor(np.stack(steps, axis=1)), tensor(valid)
        for need in self.needs:
            if isinstance(need, NextObs):
                continue
            k = need.k + 1 if isinstance(need, NextActions) else need.k
            slots, valid = self.observations.chain(idx, k)
            if isinstance(need, NextActions):  # a_{t+1} ... a_{t+k}
                extras[need.key] = tensor(self.act[slots[:, 1:]] * valid[:, 1:, None])
                extras[need.key + "_valid"] = tensor(valid[:, 1:])
                continue
            dones = self.terminated[slots] * valid
            if isinstance(need, NextDones):
                extras[need.key], extras[need.key + "_valid"] = tensor(dones), tensor(valid)
                continue
            rewards = self.rew[slots] * valid  # NextRewards, KStepReturn: under the relabelled goal where relabelled
            if goals is not None:
                for j in range(k):
                    achieved = self.observations.next_obs(slots[relabel, j], _take)[:, self.achieved]
                    rewards[relabel, j] = self.compute_reward(achieved, goals, None) * valid[relabel, j]
            if isinstance(need, NextRewards):
                extras[need.key], extras[need.key + "_valid"] = tensor(rewards), tensor(valid)
            else:
                extras[need.key] = tensor(discounted(rewards, valid, float(need.gamma)))
                extras[need.key + "_valid"] = tensor(valid[:, -1] | (dones > 0).any(axis=1))

        return Batch(obs=tensor(obs), act=tensor(self.act[idx]), rew=tensor(rew.astype(np.float32)),
                     next_obs=tensor(next_obs), terminated=tensor(self.terminated[idx]),
                     truncated=tensor(self.truncated[idx]), extras=extras)

    def _rows(self, name: str, slots: np.ndarray) -> np.ndarray:
        return getattr(self, name)[slots]  # fancy indexing: a copy of these rows only

    def _put_rows(self, name: str, slots: np.ndarray, values: np.ndarray) -> None:
        getattr(self, name)[slots] = values

    def _extra(self) -> dict:
        return {"episode_start": self.episode_start, "ep_end": self.ep_end[:self.size].copy()}

    def _load_extra(self, state: dict) -> None:
        self.ep_end[:self.size] = state["ep_end"]
        self.episode_start = int(state["episode_start"])
