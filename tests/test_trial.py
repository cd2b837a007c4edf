import numpy as np
import pytest
import torch

from tests.conftest import tiny
from workers.trial import CHECKPOINT_FILE, Trial, run_trial


def returns(curve):
    return [(e.step, e.ret) for e in curve]


@pytest.mark.parametrize("algo", ["td3", "sac"])
@pytest.mark.parametrize("aux", ["none", "rwp", "fsp", "fsdp"])
def test_smoke_pendulum_every_algo_and_task(algo, aux):
    seen: list[tuple[int, dict]] = []
    curve = run_trial(tiny(algo=algo, aux=aux), lambda step, m: seen.append((step, m)), progress=False)
    assert [e.step for e in curve] == [0, 150, 300]
    assert all(np.isfinite(e.ret) for e in curve)
    keys = set().union(*(m for _, m in seen))
    assert {"eval/return", "train/critic_loss", "train/actor_loss", "time/steps_per_sec"} <= keys
    assert ("aux/loss" in keys) == (aux != "none")
    assert ("aux/pretrain_loss" in keys) == (aux != "none")


@pytest.mark.parametrize("algo", ["td3", "sac"])
@pytest.mark.parametrize("aux", ["none", "fsp"])
def test_smoke_mujoco(algo, aux):
    curve = run_trial(tiny(env="Hopper-v5", algo=algo, aux=aux, steps=200, eval_every=200, warmup_steps=100),
                      progress=False)
    assert [e.step for e in curve] == [0, 200]


def test_warmup_uses_random_actions_and_then_pretrains_ofenet():
    trial = Trial(tiny(steps=150, eval_every=150, warmup_steps=100, pretrain_steps=7))
    calls = []
    trial._pretrain = lambda wrapped=trial._pretrain: calls.append(trial.step) or wrapped()
    trial.run(progress=False)
    assert calls == [100]
    assert trial.agent.updates == 51  # one agent update per env step from step 100 on
    trial.close()


def test_same_seed_gives_the_identical_curve_and_another_seed_does_not():
    a = returns(run_trial(tiny(algo="sac"), progress=False))
    b = returns(run_trial(tiny(algo="sac"), progress=False))
    c = returns(run_trial(tiny(algo="sac", seed=1), progress=False))
    assert a == b
    assert a != c


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_resume_mid_episode_continues_exactly(tmp_path, algo):
    # 260 steps is mid-episode (Pendulum episodes last 200 steps) and past the warm-up.
    kwargs = dict(algo=algo, steps=520, eval_every=130, checkpoint_every=260)
    straight = returns(run_trial(tiny(**kwargs, checkpoint_dir=str(tmp_path / "a")), progress=False))

    class Crash(Exception):
        pass

    def crash_at_300(step, metrics):
        if step == 300:
            raise Crash

    first = Trial(tiny(**kwargs, checkpoint_dir=str(tmp_path / "b")))
    with pytest.raises(Crash):
        first.run(crash_at_300, progress=False)  # dies 40 steps after its checkpoint at 260
    first.close()
    second = Trial(tiny(**kwargs, checkpoint_dir=str(tmp_path / "b")))
    second.load(tmp_path / "b" / CHECKPOINT_FILE)
    assert second.step == 260 and len(second.episode.actions) == 60
    resumed = returns(second.run(progress=False))
    second.close()
    assert resumed == straight


def test_checkpoint_holds_the_whole_state(tmp_path):
    trial = Trial(tiny(algo="sac", steps=200, checkpoint_every=200, checkpoint_dir=str(tmp_path)))
    trial.run(progress=False)
    state = torch.load(tmp_path / CHECKPOINT_FILE, weights_only=False)
    trial.close()
    assert state["step"] == 200 and state["pretrained"]
    assert {"actor", "critic", "critic_target", "log_alpha", "actor_optimizer", "critic_optimizer",
            "alpha_optimizer", "updates"} <= set(state["agent"])
    assert {"net", "optimizer"} <= set(state["aux"])
    assert state["buffer"]["size"] == 200 and state["buffer"]["obs"].shape == (200, 3)
    assert {"numpy", "torch"} <= set(state["rng"])
    assert len(state["curve"]) == 3


def test_checkpoint_of_another_trial_is_refused(tmp_path):
    trial = Trial(tiny(steps=100, checkpoint_every=100, checkpoint_dir=str(tmp_path)))
    trial.run(progress=False)
    other = Trial(tiny(seed=5, steps=100))
    with pytest.raises(ValueError, match="seed"):
        other.load(tmp_path / CHECKPOINT_FILE)


def test_time_limit_truncation_is_stored_as_truncated_not_terminated():
    trial = Trial(tiny(steps=200, warmup_steps=200))
    for _ in range(200):
        trial._env_step()
    assert trial.buffer.truncated[:200].sum() == 1 and trial.buffer.truncated[199] == 1
    assert trial.buffer.terminated[:200].sum() == 0
    trial.close()


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_bf16_updates_run_deterministically(algo):
    """precision: bf16 autocasts the updates' matmuls and stays reproducible (whether learning is
    unchanged is benchmarks/learning_precision.py's question, not a unit test's)."""
    a = returns(run_trial(tiny(algo=algo, precision="bf16"), progress=False))
    assert a == returns(run_trial(tiny(algo=algo, precision="bf16"), progress=False))
    assert all(np.isfinite(r) for _, r in a)
