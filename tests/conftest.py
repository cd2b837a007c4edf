from __future__ import annotations

from pathlib import Path

import pytest
import ray

from workers.config import TrialConfig
from workers.sac import SACConfig
from workers.td3 import TD3Config


def tiny(**overrides) -> TrialConfig:
    """A trial small enough for a unit test: tiny nets, short warm-up, few evaluations."""
    base = dict(
        env="Pendulum-v1", algo="td3", aux="fsp", seed=0, steps=300, eval_every=150, eval_episodes=1,
        warmup_steps=100, pretrain_steps=20, batch_size=32, log_every=100,
        td3=TD3Config(hidden=(32, 32)), sac=SACConfig(hidden=(32, 32)), ofenet={"layers": 2, "units": 8},
    )
    base.update(overrides)
    return TrialConfig(**base)


@pytest.fixture
def tiny_config():
    return tiny


@pytest.fixture
def local_ray():
    """A real local Ray (2 CPUs) whose workers import this checkout (and its test environments)."""
    root = Path(__file__).resolve().parents[1]
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(root)}})
    yield
    ray.shutdown()
