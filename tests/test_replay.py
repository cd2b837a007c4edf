import numpy as np
import torch

from workers.replay import ReplayBuffer


def filled(capacity=10, n=7, seed=0) -> ReplayBuffer:
    buf = ReplayBuffer(obs_dim=2, act_dim=1, capacity=capacity, seed=seed)
    for i in range(n):
        buf.add(np.full(2, i, np.float32), np.full(1, -i, np.float32), float(i), np.full(2, i + 1, np.float32),
                terminated=(i == 3), truncated=(i == 5))
    return buf


def test_storage_is_preallocated_float32():
    buf = filled()
    for t in (buf.obs, buf.act, buf.rew, buf.next_obs, buf.terminated, buf.truncated):
        assert t.dtype == torch.float32 and t.shape[0] == 10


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
