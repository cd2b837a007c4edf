import numpy as np
import pytest
import torch

from workers.replay import ReplayBuffer


def filled(capacity=10, n=7, seed=0) -> ReplayBuffer:
    buf = ReplayBuffer(obs_dim=2, act_dim=1, capacity=capacity, seed=seed)
    for i in range(n):
        buf.add(np.full(2, i, np.float32), np.full(1, -i, np.float32), float(i), np.full(2, i + 1, np.float32),
                terminated=(i == 3), truncated=(i == 5))
    return buf


def test_storage_is_preallocated_float32_with_each_observation_once():
    buf = filled()
    for t in (buf.obs, buf.act, buf.rew, buf.terminated, buf.truncated):
        assert t.dtype == torch.float32 and t.shape[0] == 10
    assert not hasattr(buf, "next_obs")  # next observations are the following obs, or kept apart
    assert sorted(buf.observations.finals) == [3, 5]  # the terminated and the truncated episode's ends


class TwoArrayBuffer:
    """The buffer as it was before observations were stored once (obs and next_obs arrays), as the
    oracle: same RNG use, so the same seed must draw the same transitions with the same values."""

    def __init__(self, obs_dim, act_dim, capacity, *, seed):
        self.capacity, self.rng, self.ptr, self.size = capacity, np.random.default_rng(seed), 0, 0
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)
        self.rew = np.zeros(capacity, np.float32)
        self.done = np.zeros((capacity, 2), np.float32)

    def add(self, obs, act, rew, next_obs, terminated, truncated):
        i = self.ptr
        self.obs[i], self.act[i], self.rew[i], self.next_obs[i] = obs, act, rew, next_obs
        self.done[i] = terminated, truncated
        self.ptr, self.size = (i + 1) % self.capacity, min(self.size + 1, self.capacity)

    def sample(self, n):
        idx = self.rng.integers(0, self.size, size=n)
        return self.obs[idx], self.act[idx], self.rew[idx], self.next_obs[idx], self.done[idx]


def drive(buffers, env_id: str, steps: int, seed: int = 0, restart_every: int | None = None, after_step=None):
    """Feed every buffer the same real transitions (random actions), sampling as a trial does;
    ``after_step(t)`` runs after each."""
    import gymnasium as gym

    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    batches = []
    for t in range(steps):
        act = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        next_obs, rew, terminated, truncated, _ = env.step(act)
        for b in buffers:
            b.add(obs.astype(np.float32), act, float(rew), next_obs.astype(np.float32), terminated, truncated)
        batches.append([b.sample(16) for b in buffers])
        if after_step is not None:
            after_step(t)
        obs = next_obs
        if terminated or truncated or (restart_every and t % restart_every == restart_every - 1):
            obs, _ = env.reset()  # the last case: an episode cut without telling the buffer
    env.close()
    return batches


@pytest.mark.parametrize(("capacity", "restart_every"), [(5000, None), (150, None), (150, 37)])
def test_samples_equal_the_two_array_buffers_for_the_same_seed(capacity, restart_every):
    # Hopper terminates early and often; capacity 150 wraps many times; restart_every cuts episodes
    # without an end flag (the store keeps the pending observation then).
    new, old = ReplayBuffer(11, 3, capacity, seed=7), TwoArrayBuffer(11, 3, capacity, seed=7)
    for batch, (obs, act, rew, next_obs, done) in drive([new, old], "Hopper-v5", 600, restart_every=restart_every):
        np.testing.assert_array_equal(batch.obs.numpy(), obs)
        np.testing.assert_array_equal(batch.next_obs.numpy(), next_obs)
        np.testing.assert_array_equal(batch.act.numpy(), act)
        np.testing.assert_array_equal(batch.rew.numpy(), rew)
        np.testing.assert_array_equal(torch.stack([batch.terminated, batch.truncated], 1).numpy(), done)


def test_a_transition_takes_half_the_observation_memory():
    buf = ReplayBuffer(270, 17, 1000, seed=0)  # Humanoid-v5 as in Table 1
    floats = sum(t.numel() for t in (buf.obs, buf.act, buf.rew, buf.terminated, buf.truncated)) / 1000
    assert floats == 270 + 17 + 3  # was 2 x 270 + 17 + 3


def test_terminated_and_truncated_are_kept_apart_and_only_termination_cuts_bootstrapping():
    buf = filled()
    batch = buf.sample(200)
    rows = batch.rew.long()
    assert torch.equal(batch.terminated, (rows == 3).float())
    assert torch.equal(batch.truncated, (rows == 5).float())
    assert torch.equal(batch.not_done, (rows != 3).float())  # truncated step 5 still bootstraps
    assert torch.equal(batch.obs[:, 0], rows.float()) and torch.equal(batch.next_obs[:, 0], rows.float() + 1)


def test_buffer_owns_its_rng():
    a, b = filled(seed=1), filled(seed=1)
    np.random.seed(123)
    torch.manual_seed(123)
    first = a.sample(16).rew
    np.random.seed(999)  # global RNG state must not matter
    torch.manual_seed(999)
    assert torch.equal(first, b.sample(16).rew)


def test_wraps_around_at_capacity():
    buf = filled(capacity=4, n=6)
    assert len(buf) == 4 and buf.ptr == 2
    assert sorted(buf.rew.tolist()) == [2.0, 3.0, 4.0, 5.0]


def test_state_dict_round_trip_continues_the_same_samples():
    a = filled()
    a.sample(3)
    b = ReplayBuffer(obs_dim=2, act_dim=1, capacity=10, seed=42)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.sample(8).obs, b.sample(8).obs)
    assert (b.ptr, len(b)) == (a.ptr, len(a))


def test_segmented_checkpoints_write_only_new_transitions_and_restore_exactly(tmp_path):
    from workers.replay import SegmentLog

    log = SegmentLog(tmp_path / "replay")
    buf = ReplayBuffer(11, 3, 50, seed=3)  # wraps every 50 transitions
    twin = TwoArrayBuffer(11, 3, 50, seed=3)
    states, counts = [], []

    def checkpoint_every_20(t: int) -> None:
        if t % 20 == 19:
            states.append(buf.state_dict(log))
            counts.append(buf.last_checkpoint_bytes)
            # the checkpoint itself holds no transitions: only sparse metadata (final observations, RNG)
            assert "obs" not in states[-1]

    drive([buf, twin], "Hopper-v5", 200, after_step=checkpoint_every_20)
    files = sorted(p.name for p in (tmp_path / "replay").glob("seg_*.pt"))
    # Each checkpoint wrote the 20 transitions since the one before, never the whole buffer ...
    assert all(n == counts[1] for n in counts[1:])
    assert all(log.read(a, a + 20)["obs"].shape == (20, 11) for a in range(120, 200, 20))
    # ... and only the segments the last two checkpoints need are left (a window of 50 + 20 back).
    assert files == [f"seg_{a:012d}_{a + 20:012d}.pt" for a in range(120, 200, 20)]
    for state in states[-2:]:  # either checkpoint Tune keeps restores the buffer as it was then
        back = ReplayBuffer(11, 3, 50, seed=99)
        back.load_state_dict(state, log)
        assert (back.added, back.size, back.ptr) == (state["added"], state["size"], state["ptr"])
    back = ReplayBuffer(11, 3, 50, seed=99)
    back.load_state_dict(states[-1], log)
    for _ in range(5):  # the same samples as the buffer that never stopped
        a, b = back.sample(32), buf.sample(32)
        for field in ("obs", "act", "rew", "next_obs", "terminated", "truncated"):
            assert torch.equal(getattr(a, field), getattr(b, field)), field
