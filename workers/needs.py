"""What a task's target may ask of the replay buffer beyond a batch's own fields (``AuxTask.needs``): each kind
puts ``extras[need.key]`` and ``extras[need.key + "_valid"]`` into every batch, taken from the sampled
transition's own episode (workers/replay.py and workers/her.py fill them; docs/extending.md lists them)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch


@dataclass(frozen=True)
class _Steps:
    """What every need has: how many steps ``k`` it reaches ahead (a positive int, checked at once), and its key
    in ``batch.extras`` (``PREFIX_k``; with ``_valid`` after it, the mask)."""

    k: int
    PREFIX: ClassVar[str] = ""

    def __post_init__(self) -> None:
        if not (isinstance(self.k, int) and not isinstance(self.k, bool) and self.k >= 1):
            raise ValueError(f"{type(self).__name__}(k): k must be a positive int, not {self.k!r}")

    @property
    def key(self) -> str:
        return f"{self.PREFIX}_{self.k}"


@dataclass(frozen=True)
class NextObs(_Steps):
    """A need of a task's target: the next ``k`` observations of each sampled transition, o_{t+1} ... o_{t+k},
    as ``extras[key]`` (batch, k, obs_dim), with ``extras[key + "_valid"]`` (batch, k): 1.0 where o_{t+j} is
    a step of the transition's episode, 0.0 where the episode (or what the buffer holds of it) ended first and
    its last observation is repeated. HER batches relabel the desired goal of these observations as well."""

    PREFIX = "next_obs"


@dataclass(frozen=True)
class NextRewards(_Steps):
    """The rewards on the way to those observations, r_t ... r_{t+k-1} (r_t is the batch's own ``rew``), as
    ``extras[key]`` (batch, k) with ``_valid`` (batch, k) as NextObs's (0.0 past the episode's end, where the
    reward is 0.0). HER batches recompute them for the relabelled goal (the env's ``compute_reward`` of each
    step's achieved goal)."""

    PREFIX = "next_rew"


@dataclass(frozen=True)
class NextActions(_Steps):
    """The actions taken at o_{t+1} ... o_{t+k}, a_{t+1} ... a_{t+k}, as ``extras[key]`` (batch, k, act_dim, the
    agent's normalised [-1, 1] range) with ``_valid`` (batch, k): 0.0 where that step is not in the buffer's
    episode (it ended, or is still to come), its action 0."""

    PREFIX = "next_act"


@dataclass(frozen=True)
class NextDones(_Steps):
    """Whether each of the transitions t ... t+k-1 ended its episode in a terminal state (1.0; a time limit is
    no terminal state), as ``extras[key]`` (batch, k), with ``_valid`` as NextRewards's."""

    PREFIX = "next_done"


@dataclass(frozen=True)
class KStepReturn(_Steps):
    """The discounted sum of the next ``k`` rewards, r_t + gamma r_{t+1} + ... + gamma^(k-1) r_{t+k-1}, cut where
    the episode ends, as ``extras[key]`` (batch,) with ``_valid`` (batch,): 1.0 where the sum is whole (k steps,
    or the episode terminated within them), 0.0 where a time limit or the buffer's newest step cut it short.
    Relabelled with the rewards under HER. Not scaled: a target of it is as large as the env's rewards make it."""

    gamma: float = 0.99

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (isinstance(self.gamma, int | float) and 0.0 < float(self.gamma) <= 1.0):
            raise ValueError(f"KStepReturn(gamma): a discount in (0, 1], not {self.gamma!r}")

    @property
    def key(self) -> str:
        return f"kstep_return_{self.k}_{self.gamma:g}"



Need = NextObs | NextRewards | NextActions | NextDones | KStepReturn
"""What a task may ask of the replay buffer (workers.auxiliary.AuxTask.needs): every kind is listed here and in
docs/extending.md; each puts ``extras[need.key]`` and ``extras[need.key + "_valid"]`` into every batch."""
NEEDS = (NextObs, NextRewards, NextActions, NextDones, KStepReturn)


def discounted(rewards, valid, gamma: float):
    """sum_j gamma^j r_{t+j} over the steps inside the episode (numpy or torch, (batch, k) -> (batch,))."""
    weights = gamma ** np.arange(rewards.shape[1], dtype=np.float32)
    if isinstance(rewards, torch.Tensor):
        return (rewards * valid * torch.as_tensor(weights, device=rewards.device)).sum(dim=1)
    return (rewards * valid * weights).sum(axis=1)
