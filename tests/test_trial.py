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
    # The buffer is in append-only segments beside the checkpoint; the checkpoint names them.
    assert state["buffer"]["format"] == "segments" and state["buffer"]["segments"] == [(0, 200)]
    assert state["buffer"]["size"] == 200 and [p.name for p in (tmp_path / "replay").iterdir()] == [
        "seg_000000000000_000000000200.pt"]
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


def _one_episode_at_a_time(trial: Trial) -> tuple[list[float], list]:
    """The oracle: each evaluation episode alone, one actor forward per step (as before batching)."""
    from workers.envs import make_env
    from workers.seeding import SeedStream, reset_seed

    env = make_env(trial.cfg.env)[0]
    returns_, successes = [], []
    for ep in range(trial.cfg.eval_episodes):
        obs, _ = env.reset(seed=reset_seed(trial.cfg.seed, SeedStream.EVAL_RESET, ep))
        done, ret, info = False, 0.0, {}
        while not done:
            obs, reward, terminated, truncated, info = env.step(trial.to_env_action(
                trial.agent.act(obs, deterministic=True)))
            ret += float(reward)
            done = terminated or truncated
        returns_.append(ret)
        successes.append(info.get("is_success"))
    env.close()
    return returns_, successes


@pytest.mark.parametrize(("env", "algo", "aux", "episodes"), [
    ("Pendulum-v1", "td3", "fsp", 5), ("Pendulum-v1", "sac", "none", 5), ("Hopper-v5", "sac", "fsp", 3),
    ("FetchSlideDense-v4", "td3", "none", 23),  # more episodes than EVAL_BATCH: two rounds
])
def test_batched_evaluation_gives_the_returns_of_one_episode_at_a_time(env, algo, aux, episodes):
    trial = Trial(tiny(env=env, algo=algo, aux=aux, steps=200, warmup_steps=100, eval_every=200,
                       eval_episodes=episodes))
    trial.run(progress=False)  # a trained (not initial) policy
    evaluation = trial.evaluate()
    returns_, successes = _one_episode_at_a_time(trial)
    # The same episodes from the same seeds; a batched matmul rounds the last bits of an action
    # differently from a one-row one, hence the tolerance.
    assert evaluation.ret == pytest.approx(np.mean(returns_), rel=1e-6)
    if successes[0] is not None:
        assert evaluation.success_rate == pytest.approx(np.mean(successes))
    trial.close()


def _record_batches(trial: Trial) -> tuple[list, list, list]:
    """Every batch the buffer hands out, and the observations OFENet's and the agent's updates receive."""
    sampled, aux_obs, agent_obs = [], [], []
    sample, aux_update, agent_update = trial.buffer.sample, trial.aux_learner.update, trial.agent.update
    trial.buffer.sample = lambda n: sampled.append(sample(n)) or sampled[-1]
    trial.aux_learner.update = lambda obs, act, target: aux_obs.append(obs) or aux_update(obs, act, target)
    trial.agent.update = lambda batch: agent_obs.append(batch.obs) or agent_update(batch)
    return sampled, aux_obs, agent_obs


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_ofenet_batch_shared_is_one_sample_per_step_and_separate_two(algo):
    """Sect. 5: OFENet and the agent on the same sampled batch (shared); the authors' code samples once for
    OFENet and once more for the agent (separate, OFENet's first). Steps 100..150: 51 training steps after
    20 pre-training updates."""
    for batch in ("shared", "separate"):
        trial = Trial(tiny(algo=algo, steps=150, eval_every=150, ofenet={"layers": 2, "units": 8, "batch": batch}))
        sampled, aux_obs, agent_obs = _record_batches(trial)
        trial.run(progress=False)
        trial.close()
        pretrain = sampled[:20]
        assert [a is b.obs for a, b in zip(aux_obs[:20], pretrain, strict=True)] == [True] * 20
        steps = sampled[20:]
        assert len(aux_obs) - 20 == len(agent_obs) == 51
        if batch == "shared":
            assert len(steps) == 51
            assert all(a is b is s.obs for a, b, s in zip(aux_obs[20:], agent_obs, steps, strict=True))
        else:
            assert len(steps) == 102
            assert all(a is s.obs for a, s in zip(aux_obs[20:], steps[0::2], strict=True))
            assert all(b is s.obs for b, s in zip(agent_obs, steps[1::2], strict=True))
            assert not any(torch.equal(a, b) for a, b in zip(aux_obs[20:], agent_obs, strict=True))


def test_the_baseline_draws_one_batch_whatever_ofenet_batch_says():
    shared, separate = (returns(run_trial(tiny(aux="none", ofenet={"batch": b}), progress=False))
                        for b in ("shared", "separate"))
    assert shared == separate
    with_ofenet = [returns(run_trial(tiny(ofenet={"layers": 2, "units": 8, "batch": b}), progress=False))
                   for b in ("shared", "separate")]
    assert with_ofenet[0] != with_ofenet[1]  # a second draw per step: another replay stream, another curve


def test_sac_max_action_scales_and_clips_as_the_authors_code():
    """Pendulum's torque is +-2: by default the actor's +-1 reaches it; with max_action 1.0 (the authors'
    agent/sac.py) the env gets +-1 at most, while the warm-up still covers the whole range."""
    default = Trial(tiny(algo="sac"))
    authors = Trial(tiny(algo="sac", sac={"hidden": (32, 32), "max_action": 1.0}, steps=150, warmup_steps=150))
    try:
        np.testing.assert_allclose(default.to_env_action(np.array([1.0, -0.5], np.float32)), [2.0, -1.0])
        np.testing.assert_allclose(authors.to_env_action(np.array([1.0, -0.5, 3.0], np.float32)), [1.0, -0.5, 2.0])
        for _ in range(150):
            authors._env_step()
        warmup = authors.buffer.act[:150].cpu().numpy()
        assert 1.5 < np.abs(warmup).max() <= 2.0  # stored in the agent's units: env torque / 1.0
    finally:
        default.close()
        authors.close()
    humanoid = [Trial(tiny(env="Humanoid-v5", algo="sac", aux="none", sac={"hidden": (32, 32), "max_action": m}))
                for m in (None, 0.4)]
    try:
        a = np.linspace(-1, 1, 17, dtype=np.float32)
        np.testing.assert_allclose(humanoid[0].to_env_action(a), humanoid[1].to_env_action(a), atol=1e-6)
    finally:
        for trial in humanoid:
            trial.close()


def test_the_logged_rate_is_a_training_rate_never_the_warm_ups():
    """time/steps_per_sec covers a log_every interval only when none of its steps is warm-up (random steps
    run ~8,000/s, far from training): `auxrl status`'s ETA and the benchmarks read training rates only."""
    seen: list[tuple[int, dict]] = []
    run_trial(tiny(warmup_steps=150, log_every=100), lambda step, m: seen.append((step, m)), progress=False)
    assert [step for step, m in seen if "time/steps_per_sec" in m] == [300]  # (100, 200] holds warm-up steps
    assert [step for step, m in seen if "train/critic_loss" in m] == [200, 300]


@pytest.mark.parametrize(("algo", "keys"), [
    ("td3", {"actor", "actor_target", "critic", "critic_target", "actor_optimizer", "critic_optimizer", "updates"}),
    ("sac", {"actor", "critic", "critic_target", "log_alpha", "actor_optimizer", "critic_optimizer",
             "alpha_optimizer", "updates"}),
])
def test_an_agents_derived_checkpoint_has_the_keys_it_wrote_by_hand_and_round_trips(algo, keys):
    """TorchAgent derives the state the built-in agents once wrote by hand: the same keys (checkpoints written
    before load), and a state loaded into a fresh agent gives the same actions."""
    trial = Trial(tiny(algo=algo, aux="none", steps=300))
    trial.run(lambda step, metrics: None, progress=False)
    state = trial.agent.state_dict()
    assert set(state) == keys
    fresh = Trial(tiny(algo=algo, aux="none", steps=300, seed=1))
    fresh.agent.load_state_dict(state)
    obs = np.zeros((3, trial.info.obs_dim), np.float32)
    assert np.array_equal(fresh.agent.policy(obs), trial.agent.policy(obs))
    trial.close()
    fresh.close()
