"""HER: relabelling checked against an oracle, rewards against the env, smoke runs on Fetch."""

import numpy as np
import pytest

from tests.conftest import tiny
from workers.her import HERConfig, HerReplayBuffer
from workers.trial import Trial, run_trial

DIMS = {"observation": 1, "achieved_goal": 1, "desired_goal": 1}


def distance_reward(achieved, goal, info):
    return -np.abs(achieved - goal).sum(-1)


def oracle_buffer(episodes=(5, 7, 3), open_tail=4, seed=0) -> HerReplayBuffer:
    """observation = episode id; next achieved goal at step t of episode e = 100 e + t + 1."""
    buf = HerReplayBuffer(3, 1, 1000, seed=seed, key_dims=DIMS, compute_reward=distance_reward, cfg=HERConfig())
    for e, length in enumerate([*episodes, open_tail]):
        for t in range(length):
            obs = np.array([e, 100 * e + t, -1], np.float32)
            nxt = np.array([e, 100 * e + t + 1, -1], np.float32)
            ended = e < len(episodes) and t == length - 1
            buf.add(obs, np.zeros(1, np.float32), -999.0, nxt, terminated=False, truncated=ended)
    return buf


def test_relabelled_goals_come_from_the_same_episodes_future():
    buf = oracle_buffer()
    batch = buf.sample(4000)
    obs, nxt, rew = batch.obs.numpy(), batch.next_obs.numpy(), batch.rew.numpy()
    relabelled = obs[:, 2] != -1
    assert 0.75 < relabelled.mean() < 0.85  # k / (k + 1) with k = 4
    episode, t = obs[:, 0], obs[:, 1] - 100 * obs[:, 0]
    goal = obs[relabelled, 2]
    assert np.array_equal(np.floor(goal / 100), episode[relabelled])  # same episode
    assert np.all(goal - 100 * episode[relabelled] >= t[relabelled] + 1)  # its future (or the step's own outcome)
    lengths = np.array([5, 7, 3, 4])
    assert np.all(goal - 100 * episode[relabelled] <= lengths[episode[relabelled].astype(int)])  # never past its end
    assert np.array_equal(nxt[relabelled, 2], goal)  # o_t and o_{t+1} carry the same new goal
    np.testing.assert_allclose(rew[relabelled], -np.abs(nxt[relabelled, 1] - goal))
    assert np.all(rew[~relabelled] == -999.0) and np.all(obs[~relabelled, 2] == -1)


def test_no_relabelling_with_zero_sampled_goals():
    buf = HerReplayBuffer(3, 1, 100, seed=0, key_dims=DIMS, compute_reward=distance_reward,
                          cfg=HERConfig(n_sampled_goal=0))
    for t in range(10):
        buf.add(np.array([0, t, -1], np.float32), np.zeros(1, np.float32), -5.0,
                np.array([0, t + 1, -1], np.float32), False, t == 9)
    assert np.all(buf.sample(200).obs.numpy()[:, 2] == -1)


def test_state_dict_round_trip_continues_the_same_samples():
    a = oracle_buffer()
    b = HerReplayBuffer(3, 1, 1000, seed=9, key_dims=DIMS, compute_reward=distance_reward, cfg=HERConfig())
    b.load_state_dict(a.state_dict())
    assert np.array_equal(a.sample(64).obs.numpy(), b.sample(64).obs.numpy())


@pytest.mark.parametrize("env_id", ["FetchReachDense-v4", "FetchSlideDense-v4"])
def test_rewards_match_the_envs_compute_reward(env_id):
    trial = Trial(tiny(env=env_id, her=True, steps=120, warmup_steps=120))
    for _ in range(120):
        trial._env_step()
    batch = trial.buffer.sample(512)
    nxt = batch.next_obs.numpy()
    n_obs = trial.env.key_dims["observation"]
    ag, dg = nxt[:, n_obs:n_obs + 3], nxt[:, n_obs + 3:n_obs + 6]
    expected = trial.env.unwrapped.compute_reward(ag, dg, None)
    np.testing.assert_allclose(batch.rew.numpy(), expected, rtol=1e-5, atol=1e-6)
    assert (batch.obs.numpy()[:, n_obs + 3:] != trial.buffer.obs[0, n_obs + 3:]).any()  # some goals relabelled
    trial.close()


@pytest.mark.parametrize("algo", ["td3", "sac"])
@pytest.mark.parametrize("aux", ["none", "fsp"])
@pytest.mark.parametrize("env_id", ["FetchReachDense-v4", "FetchSlideDense-v4"])
def test_smoke_her_on_fetch(env_id, algo, aux):
    seen = []
    curve = run_trial(tiny(env=env_id, algo=algo, aux=aux, her=True, steps=150, eval_every=150, warmup_steps=100),
                      lambda step, m: seen.append(m), progress=False)
    assert [e.step for e in curve] == [0, 150]
    assert all(0.0 <= e.success_rate <= 1.0 and e.success_any >= e.success_rate for e in curve)
    keys = set().union(*seen)
    assert {"eval/success_rate", "eval/success_any", "eval/return"} <= keys


def test_her_run_uses_the_her_agent_settings():
    cfg = tiny(env="FetchReachDense-v4", her=True, her_config=HERConfig(gamma=0.9, batch_size=48))
    assert cfg.agent_config().gamma == 0.9 and cfg.batch == 48
    assert cfg.run_name.endswith(" td3+her FetchReachDense-v4")
    assert tiny(env="FetchReachDense-v4").agent_config().gamma == 0.99


def test_her_on_an_env_without_goals_is_a_clear_error():
    with pytest.raises(ValueError, match="her: Pendulum-v1 has no goals"):
        Trial(tiny(her=True))


@pytest.mark.parametrize("capacity", [10_000, 120])
def test_each_observation_stored_once_gives_back_every_next_observation(capacity):
    """The HER buffer keeps one copy of each observation; what it gives as a transition's next
    observation (sampled and relabelling source alike) is exactly what was added, across episode ends
    (FetchReach truncates every 50 steps) and wrap-around."""
    from workers.envs import make_env

    env, info = make_env("FetchReachDense-v4")
    buf = HerReplayBuffer(info.obs_dim, info.act_dim, capacity, seed=0, key_dims=env.key_dims,
                          compute_reward=env.unwrapped.compute_reward, cfg=HERConfig())
    rng = np.random.default_rng(0)
    added = {}
    obs, _ = env.reset(seed=0)
    for t in range(400):
        act = rng.uniform(-1, 1, info.act_dim).astype(np.float32)
        next_obs, rew, terminated, truncated, _ = env.step(act)
        buf.add(obs, act, rew, next_obs, terminated, truncated)
        added[t % capacity] = next_obs.copy()
        slots = np.array(sorted(added))
        if t % 17 == 0 or t == 399:
            np.testing.assert_array_equal(buf.observations.next_obs(slots, lambda a, r: a[r]),
                                          np.stack([added[s] for s in slots]))
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    assert buf.obs.shape == (capacity, info.obs_dim) and not hasattr(buf, "next_obs")
