"""Preallocated float32 replay buffer that owns its RNG and keeps terminated/truncated apart.

Observations are stored once (``ObservationStore``): the next observation of a transition is the
observation of the one after it, except where an episode ended (its final observation is kept apart)
and for the newest transition (its next observation waits for the transition that follows). That
halves the memory of a transition (Humanoid-v5: 2 x 270 floats of 287 in all become 1 x 270) and
samples exactly what storing both would, for the same seed (tests/test_replay.py).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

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


class SegmentLog:
    """A buffer's transitions on disk as append-only segments, ``seg_<start>_<end>.pt`` over absolute
    transition counts, each written once (atomically). A checkpoint then writes only the transitions
    added since the previous one and names the segments it needs; ``prune`` removes the files that
    none of the last two checkpoints (the ones Tune keeps) names."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)

    def path(self, start: int, end: int) -> Path:
        return self.directory / f"seg_{start:012d}_{end:012d}.pt"

    def write(self, start: int, end: int, rows: dict) -> int:
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.path(start, end)
        tmp = path.with_suffix(".tmp")
        torch.save(rows, tmp)
        os.replace(tmp, path)
        return path.stat().st_size

    def read(self, start: int, end: int) -> dict:
        path = self.path(start, end)
        if not path.exists():
            raise FileNotFoundError(f"replay segment {path} of this checkpoint is missing")
        return torch.load(path, weights_only=False)

    def prune(self, keep: set[tuple[int, int]]) -> None:
        for path in self.directory.glob("seg_*.pt"):
            start, end = (int(x) for x in path.stem.split("_")[1:])
            if (start, end) not in keep:
                path.unlink(missing_ok=True)


class Segmented:
    """Checkpoints in segments for a circular buffer with ``added`` (absolute count), ``size``,
    ``capacity``, per-slot fields that never change once added (``_ROWS``, read with ``_rows``) and
    a small mutable rest (``_meta`` / ``_load_meta``)."""

    _ROWS: tuple[str, ...] = ()

    def _segments_init(self) -> None:
        self.segments: list[tuple[int, int]] = []  # what the newest checkpoint needs, oldest first
        self._previous: list[tuple[int, int]] = []  # what the one before it needs (Tune keeps both)

    def checkpoint(self, log: SegmentLog) -> dict:
        """Write the transitions added since the last checkpoint as one segment; return the rest."""
        written = 0
        start = max(self.segments[-1][1] if self.segments else 0, self.added - self.size)
        if self.added > start:
            slots = np.arange(start, self.added) % self.capacity
            written = log.write(start, self.added, {name: self._rows(name, slots) for name in self._ROWS})
            self._previous, self.segments = self.segments, [*self.segments, (start, self.added)]
        oldest = self.added - self.size
        self.segments = [seg for seg in self.segments if seg[1] > oldest]
        log.prune(set(self.segments) | set(self._previous))
        self.last_checkpoint_bytes = written
        return {"format": "segments", "segments": list(self.segments), "added": self.added, **self._meta()}

    def restore(self, state: dict, log: SegmentLog) -> None:
        self.added = int(state["added"])
        for start, end in state["segments"]:
            rows = log.read(start, end)
            keep = np.arange(start, end) >= self.added - min(self.added, self.capacity)
            slots = np.arange(start, end)[keep] % self.capacity
            for name in self._ROWS:
                self._put_rows(name, slots, rows[name][keep])
        self.segments = [tuple(seg) for seg in state["segments"]]
        self._previous = list(self.segments)
        self._load_meta(state)


class ReplayBuffer(Segmented):
    """Circular buffer of transitions stored as float32 tensors on ``device`` (observations once)."""

    _ROWS = ("obs", "act", "rew", "terminated", "truncated")

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, *, seed: int, device: torch.device | str = "cpu"):
        self.capacity = int(capacity)
        self.device = torch.device(device)
        self.rng = np.random.default_rng(seed)
        self.ptr = 0
        self.size = 0
        self.added = 0
        self._segments_init()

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
        self.added += 1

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

    def _rows(self, name: str, slots: np.ndarray) -> torch.Tensor:
        return self._take(getattr(self, name), slots).cpu()  # only these rows: no copy of the filled part

    def _put_rows(self, name: str, slots: np.ndarray, values: torch.Tensor) -> None:
        getattr(self, name)[torch.from_numpy(slots).to(self.device)] = values.to(self.device)

    def _meta(self) -> dict:
        store = self.observations
        return {"ptr": self.ptr, "size": self.size, "rng": self.rng.bit_generator.state,
                "final_slots": np.array(sorted(store.finals), np.int64),
                "finals": [store.finals[k].cpu() for k in sorted(store.finals)],
                "pending": None if store.pending is None else store.pending.cpu(), "newest": store.newest}

    def _load_meta(self, state: dict) -> None:
        store = self.observations
        store.has_final[:] = False
        store.finals = {}
        for slot, value in zip(state["final_slots"].tolist(), state["finals"], strict=True):
            store._keep_final(slot, value.to(self.device))
        store.pending = None if state["pending"] is None else state["pending"].to(self.device)
        store.newest = int(state["newest"])
        self.ptr, self.size = int(state["ptr"]), int(state["size"])
        self.rng.bit_generator.state = state["rng"]

    _FIELDS = ("act", "rew", "terminated", "truncated")

    def state_dict(self) -> dict:
        """Only the filled part is saved, so a checkpoint grows with the data, not the capacity."""
        n = self.size

        def cpu(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.cpu().clone()

        return {
            "ptr": self.ptr, "size": n, "added": self.added, "rng": self.rng.bit_generator.state,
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
        self.added = int(state.get("added", n))
        self.rng.bit_generator.state = state["rng"]
