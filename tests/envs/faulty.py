"""A custom environment for fault tests: Pendulum whose simulator 'blows up' at a given step.

Referenced as ``tests.envs.faulty:BlowsUp-v0`` so that every process (Ray workers included)
registers it on import, as users register their own environments.
"""

import os

import gymnasium as gym


class BlowsUp(gym.Wrapper):
    """Raises on the ``fail_at``-th step of the process (each retry is a new process)."""

    steps_taken = 0

    def __init__(self, fail_at: int = 250):
        super().__init__(gym.make("Pendulum-v1"))
        self.fail_at = fail_at

    def step(self, action):
        BlowsUp.steps_taken += 1
        if BlowsUp.steps_taken >= self.fail_at:
            raise RuntimeError("simulated physics blow-up")
        return self.env.step(action)


if "BlowsUp-v0" not in gym.registry:
    gym.register("BlowsUp-v0", entry_point=BlowsUp)


class Explodes(gym.Wrapper):
    """Pendulum whose rewards become huge (finite, 1e36) from the ``at``-th step of an episode on:
    the critic's squared error overflows to inf, as a diverging trial's does."""

    def __init__(self, at: int = 120, scale: float = 1e36):
        super().__init__(gym.make("Pendulum-v1"))
        self.at, self.scale, self.t = at, scale, 0

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        self.t += 1
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward * (self.scale if self.t >= self.at else 1.0), terminated, truncated, info


class NaNReward(gym.Wrapper):
    """Pendulum that returns a NaN reward on its ``at``-th step (counted over episodes), in the first
    instance made in the process only (a trial's training env; its evaluation envs come later)."""

    instances = 0

    def __init__(self, at: int = 250):
        super().__init__(gym.make("Pendulum-v1"))
        NaNReward.instances += 1
        self.at, self.first, self.steps_taken = at, NaNReward.instances == 1, 0

    def step(self, action):
        self.steps_taken += 1
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, float("nan") if self.first and self.steps_taken == self.at else reward, terminated, truncated, info


for _name, _cls in (("Explodes-v0", Explodes), ("NaNReward-v0", NaNReward)):
    if _name not in gym.registry:
        gym.register(_name, entry_point=_cls)


class BlowsUpWhileFlagged(gym.Wrapper):
    """Pendulum that raises on the ``fail_at``-th step of the process while the file ``flag`` exists: a
    trial that fails until its cause is fixed (the file removed), then resumes and finishes."""

    steps_taken = 0

    def __init__(self, flag: str, fail_at: int = 400):
        super().__init__(gym.make("Pendulum-v1"))
        self.flag, self.fail_at = flag, fail_at

    def step(self, action):
        BlowsUpWhileFlagged.steps_taken += 1
        if BlowsUpWhileFlagged.steps_taken >= self.fail_at and os.path.exists(self.flag):
            raise RuntimeError("simulated physics blow-up")
        return self.env.step(action)


if "BlowsUpWhileFlagged-v0" not in gym.registry:
    gym.register("BlowsUpWhileFlagged-v0", entry_point=BlowsUpWhileFlagged)


class ConstantReward(gym.Wrapper):
    """Pendulum whose reward is always -1: every policy's return is the same, so a baseline learns nothing
    that could normalise a score (a degenerate reference, as FetchSlide's success without HER)."""

    def __init__(self):
        super().__init__(gym.make("Pendulum-v1"))

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        return obs, -1.0, terminated, truncated, info


if "ConstantReward-v0" not in gym.registry:
    gym.register("ConstantReward-v0", entry_point=ConstantReward)
