"""A custom environment for fault tests: Pendulum whose simulator 'blows up' at a given step.

Referenced as ``tests.envs.faulty:BlowsUp-v0`` so that every process (Ray workers included)
registers it on import, as users register their own environments.
"""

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
