"""Learning checks. The long ones are marked ``slow`` (``scripts/test -m slow``); CI runs a short one."""

import pytest

from workers.config import TrialConfig
from workers.trial import run_trial


def test_td3_improves_quickly_on_pendulum():
    # 3,000 training steps after the 1,000-step warm-up: far from solved, clearly learning.
    cfg = TrialConfig(env="Pendulum-v1", algo="td3", aux="none", seed=0, steps=4000, eval_every=1000,
                      eval_episodes=5, device="cpu")
    curve = run_trial(cfg, progress=False)
    assert max(e.ret for e in curve[1:]) > curve[0].ret + 300


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["td3", "sac"])
@pytest.mark.parametrize("aux", ["none", "fsp", "fsp+rwp"])
def test_solves_pendulum_within_15k_steps(algo, aux):
    # Public TD3/SAC solve Pendulum (mean eval return >= -200) within about 10-15k steps.
    cfg = TrialConfig(env="Pendulum-v1", algo=algo, aux=aux, seed=0, steps=15_000, eval_every=1000,
                      eval_episodes=10, device="cpu")
    curve = run_trial(cfg, progress=False)
    assert max(e.ret for e in curve) >= -200
