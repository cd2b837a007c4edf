"""A trial's evaluation: deterministic episodes stepped together, scored by return and by success.

Episode ``ep`` of every evaluation resets from the same seed (workers.seeding, apart from training),
and its return is summed in the same order as one-at-a-time evaluation would, so stepping up to
EVAL_BATCH episodes together with one batched actor forward per step changes no number.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from workers.config import TrialConfig
from workers.envs import make_env
from workers.guards import check_array
from workers.records import EPISODE_LENGTH_METRIC, RETURN_METRIC, SUCCESS_ANY_METRIC, SUCCESS_RATE_METRIC
from workers.seeding import SeedStream, reset_seed

EVAL_BATCH = 20  # evaluation episodes stepped together (environments kept for it)

Policy = Callable[[np.ndarray], np.ndarray]
"""Deterministic actions (agent units) for a batch of observations."""


@dataclass
class Evaluation:
    step: int
    ret: float
    success_rate: float | None
    """Fraction of episodes whose last step reports is_success (goal envs)."""
    length: float
    success_any: float | None = None
    """Fraction of episodes with is_success at any step."""

    def metrics(self) -> dict[str, float]:
        out = {RETURN_METRIC: self.ret, EPISODE_LENGTH_METRIC: self.length}
        if self.success_rate is not None:
            out[SUCCESS_RATE_METRIC] = self.success_rate
            out[SUCCESS_ANY_METRIC] = self.success_any
        return out


class Episode(NamedTuple):
    """One evaluation episode's outcome."""
    ret: float
    length: int
    success_last: float | None
    """is_success at its last step; None where the env reports no is_success."""
    success_any: float
    """1.0 where is_success held at any step."""


class Evaluator:
    """Runs one trial's evaluations; keeps its environments (EVAL_BATCH at most, made at the first)."""

    def __init__(self, cfg: TrialConfig, to_env_action: Callable[[np.ndarray], np.ndarray]):
        self.cfg = cfg
        self.to_env_action = to_env_action
        self.envs: list = []

    def evaluate(self, step: int, policy: Policy) -> Evaluation:
        """``eval_episodes`` deterministic episodes of ``policy`` at env step ``step``."""
        returns, lengths, last, anywhere = zip(*self.episodes(step, policy), strict=True)
        goal = last[0] is not None  # is_success reported: scored at the last step (paper Sect. 4.3)
        return Evaluation(
            step=step, ret=float(np.mean(returns)), length=float(np.mean(lengths)),
            success_rate=float(np.mean(last)) if goal else None,
            success_any=float(np.mean(anywhere)) if goal else None,
        )

    def episodes(self, step: int, policy: Policy) -> list[Episode]:
        """Each of the ``eval_episodes`` episodes of one evaluation, in order (episode ``ep`` from its seed)."""
        n = self.cfg.eval_episodes
        while len(self.envs) < min(n, EVAL_BATCH):
            self.envs.append(make_env(self.cfg.env, self.cfg.make_kwargs)[0])
        return [result for first in range(0, n, EVAL_BATCH)
                for result in self._together(step, policy, range(first, min(first + EVAL_BATCH, n)))]

    def _together(self, step: int, policy: Policy, episodes: range) -> list[Episode]:
        """Up to EVAL_BATCH episodes stepped together, one batched policy call per step."""
        envs = self.envs[:len(episodes)]
        obs = [env.reset(seed=reset_seed(self.cfg.seed, SeedStream.EVAL_RESET, ep))[0]
               for env, ep in zip(envs, episodes, strict=True)]
        ret, length = [0.0] * len(envs), [0] * len(envs)
        last: list[float | None] = [None] * len(envs)
        anywhere = [False] * len(envs)
        active = list(range(len(envs)))
        while active:
            actions = policy(np.stack([obs[i] for i in active]))
            check_array(step, "evaluation action", actions)
            running = []
            for i, action in zip(active, actions, strict=True):
                obs[i], reward, terminated, truncated, info = envs[i].step(self.to_env_action(action))
                ret[i] += float(reward)
                length[i] += 1
                anywhere[i] = anywhere[i] or bool(info.get("is_success", False))
                if terminated or truncated:
                    last[i] = float(info["is_success"]) if "is_success" in info else None
                else:
                    running.append(i)
            active = running
        return [Episode(ret[i], length[i], last[i], float(anywhere[i])) for i in range(len(envs))]

    def close(self) -> None:
        for env in self.envs:
            env.close()
        self.envs = []
