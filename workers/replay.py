"""Preallocated float32 replay buffer that owns its RNG and keeps terminated/truncated apart.

Observations are stored once (``ObservationStore``): the next observation of a transition is the
observation of the one after it, except where an episode ended (its final observation is kept apart)
and for the newest transition (its next observation waits for the transition that follows). That
halves the memory of a transition (Humanoid-v5: 2 x 270 floats of 287 in all become 1 x 270) and
samples exactly what storing both would, for the same seed (tests/test_replay.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True, slots=True)
class Batch:
    obs: torch.Tensor
    act: torch.Tensor
    """Actions in the agent's normalised [-1, 1] range."""
    rew: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    """1.0 where the episode ended in a terminal state: no bootstrapping from next_obs."""
    truncated: torch.Tensor
    """1.0 where a time limit cut the episode: next_obs is still bootstrapped from."""

    @property
    def not_done(self) -> torch.Tensor:
        """Bootstrap mask: only true terminations stop the value target (truncation does not)."""
        return 1.0 - self.terminated


class ObservationStore:
    """The observations of a circular buffer's transitions, each stored once.

    ``obs`` is the array (a torch tensor or a numpy array, as ``zeros`` makes it). The next
    observation of slot i is ``obs[i + 1]`` while i's episode goes on; a transition that ended its
    episode (terminated or truncated) keeps its final observation in ``finals``; the newest one keeps
    it in ``pending`` until the next transition arrives. If the next transition does not start from
    that observation (a caller that did not continue the episode), the pending one is kept as a final
    too, so ``next_obs`` is always what was added.
    """

    def __init__(self, capacity: int, obs_dim: int, zeros):
        self.capacity = capacity
        self.obs = zeros(capacity, obs_dim)
        self.has_final = np.zeros(capacity, bool)
        self.finals: dict[int, object] = {}
        self.pending = None
        self.newest = -1

    def put(self, i: int, obs, next_obs, ended: bool, copy) -> None:
        """Store slot i's observation (overwriting the oldest transition's when the buffer is full)."""
        prev = self.newest
        if prev >= 0 and not self.has_final[prev] and not _same(self.pending, obs):
            self._keep_final(prev, self.pending)  # the episode did not continue from where it stood
        if self.has_final[i]:
            self.has_final[i] = False
            del self.finals[i]
        self.obs[i] = obs
        self.newest = i
        if ended:
            self._keep_final(i, copy(next_obs))
            self.pending = None
        else:
            self.pending = copy(next_obs)

    def _keep_final(self, i: int, value) -> None:
        self.has_final[i] = True
        self.finals[i] = value

    def next_obs(self, idx: np.ndarray, take):
        """The next observations of slots ``idx`` (numpy ints); ``take(array, rows)`` gathers rows."""
        out = take(self.obs, (idx + 1) % self.capacity)
        special = np.flatnonzero(self.has_final[idx] | (idx == self.newest))
        for k in special:
            slot = int(idx[k])
            out[k] = self.finals[slot] if self.has_final[slot] else self.pending
        return out

    def state_dict(self, n: int, copy) -> dict:
        slots = sorted(self.finals)
        return {"obs": copy(self.obs[:n]), "final_slots": np.array(slots, np.int64),
                "finals": [self.finals[s] for s in slots], "pending": self.pending, "newest": self.newest}

    def load_state_dict(self, state: dict, n: int, put_rows) -> None:
        put_rows(self.obs, n, state["obs"])
        self.has_final[:] = False
        self.finals = {}
        for slot, value in zip(state["final_slots"].tolist(), state["finals"], strict=True):
            self._keep_final(slot, value)
        self.pending, self.newest = state["pending"], int(state["newest"])


def _same(a, b) -> bool:
    if a is None:
        return False
    if isinstance(a, torch.Tensor):
        return bool(torch.equal(a, torch.as_tensor(b, device=a.device)))
    return bool(np.array_equal(a, b))


class ReplayBuffer:
    """Circular buffer of transitions stored as float32 tensors on ``device`` (observations once)."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, *, seed: int, device: torch.device | str = "cpu"):
        self.capacity = int(capacity)
        self.device = torch.device(device)
        self.rng = np.random.default_rng(seed)
        self.ptr = 0
        self.size = 0

        def alloc(*shape: int) -> torch.Tensor:
            return torch.zeros((self.capacity, *shape), dtype=torch.float32, device=self.device)

        self.observations = ObservationStore(self.capacity, obs_dim, lambda n, width: alloc(width))
        self.act = alloc(act_dim)
        self.rew = alloc()
        self.terminated = alloc()
        self.truncated = alloc()

    @property
    def obs(self) -> torch.Tensor:
        return self.observations.obs

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, act: np.ndarray, rew: float, next_obs: np.ndarray,
            terminated: bool, truncated: bool) -> None:
        i = self.ptr
        self.observations.put(i, torch.as_tensor(obs), next_obs, terminated or truncated, self._tensor)
        self.act[i] = torch.as_tensor(act)
        self.rew[i] = float(rew)
        self.terminated[i] = float(terminated)
        self.truncated[i] = float(truncated)
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> Batch:
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        rows = self.rng.integers(0, self.size, size=batch_size)
        idx = torch.from_numpy(rows).to(self.device)
        return Batch(
            obs=self.obs[idx], act=self.act[idx], rew=self.rew[idx],
            next_obs=self.observations.next_obs(rows, self._take),
            terminated=self.terminated[idx], truncated=self.truncated[idx],
        )

    def _tensor(self, value) -> torch.Tensor:
        return torch.as_tensor(value, dtype=torch.float32, device=self.device).clone()

    def _take(self, array: torch.Tensor, rows: np.ndarray) -> torch.Tensor:
        return array[torch.from_numpy(rows).to(self.device)]

    _FIELDS = ("act", "rew", "terminated", "truncated")

    def state_dict(self) -> dict:
        """Only the filled part is saved, so a checkpoint grows with the data, not the capacity."""
        n = self.size

        def cpu(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.cpu().clone()

        return {
            "ptr": self.ptr, "size": n, "rng": self.rng.bit_generator.state,
            "observations": self.observations.state_dict(n, cpu),
            **{f: getattr(self, f)[:n].cpu().clone() for f in self._FIELDS},
        }

    def load_state_dict(self, state: dict) -> None:
        n = int(state["size"])
        if n > self.capacity:
            raise ValueError(f"checkpoint holds {n} transitions, more than the capacity {self.capacity}")
        for f in self._FIELDS:
            getattr(self, f)[:n] = state[f].to(self.device)

        def rows(array: torch.Tensor, count: int, values: torch.Tensor) -> None:
            array[:count] = values.to(self.device)

        self.observations.load_state_dict(state["observations"], n, rows)
        store = self.observations
        store.finals = {k: v.to(self.device) for k, v in store.finals.items()}
        store.pending = None if store.pending is None else store.pending.to(self.device)
        self.ptr, self.size = int(state["ptr"]), n
        self.rng.bit_generator.state = state["rng"]
