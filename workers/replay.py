"""Preallocated float32 replay buffer that owns its RNG and keeps terminated/truncated apart.

Observations are stored once (``ObservationStore``): the next observation of a transition is the
observation of the one after it, except where an episode ended (its final observation is kept apart)
and for the newest transition (its next observation waits for the transition that follows). That
halves the memory of a transition (Humanoid-v5: 2 x 270 floats of 287 in all become 1 x 270) and
samples exactly what storing both would, for the same seed (tests/test_replay.py).
"""

from __future__ import annotations

import errno
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from workers.needs import (  # noqa: F401  what a task may ask for, also importable from here
    NEEDS,
    KStepReturn,
    Need,
    NextActions,
    NextDones,
    NextObs,
    NextRewards,
    discounted,
)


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
    extras: dict[str, torch.Tensor] = field(default_factory=dict)
    """What a task's target needs beyond these fields, by ``Need.key`` (the buffer's ``needs``)."""

    @property
    def not_done(self) -> torch.Tensor:
        """Bootstrap mask: only true terminations stop the value target (truncation does not)."""
        return 1.0 - self.terminated


class ObservationStore:
    """The observations of a circular buffer's transitions, each stored once.

    ``obs`` is the array (a torch tensor or a numpy array, as ``zeros`` makes it; ``to_row`` turns a
    numpy observation into one of its rows). The next observation of slot i is ``obs[i + 1]`` while
    i's episode goes on; a transition that ended its episode (terminated or truncated) keeps its final
    observation in ``finals``; the newest one keeps it in ``pending`` (numpy) until the next transition
    arrives. If the next transition does not start from that observation (a caller that did not
    continue the episode), the pending one is kept as a final too, so ``next_obs`` is always what was
    added.
    """

    def __init__(self, capacity: int, obs_dim: int, zeros, to_row):
        self.capacity = capacity
        self.obs = zeros(capacity, obs_dim)
        self.to_row = to_row
        self.has_final = np.zeros(capacity, bool)
        self.finals: dict[int, object] = {}
        self.pending: np.ndarray | None = None
        self.newest = -1

    def put(self, i: int, obs: np.ndarray, next_obs: np.ndarray, ended: bool) -> None:
        """Store slot i's observation (overwriting the oldest transition's when the buffer is full)."""
        prev = self.newest
        if prev >= 0 and not self.has_final[prev] and not np.array_equal(self.pending, obs):
            self._keep_final(prev, self.to_row(self.pending))  # the episode did not continue from there
        if self.has_final[i]:
            self.has_final[i] = False
            del self.finals[i]
        self.obs[i] = self.to_row(obs)
        self.newest = i
        next_obs = np.array(next_obs, np.float32)  # our own copy
        if ended:
            self._keep_final(i, self.to_row(next_obs))
            self.pending = None
        else:
            self.pending = next_obs

    def _keep_final(self, i: int, value) -> None:
        self.has_final[i] = True
        self.finals[i] = value

    def next_obs(self, idx: np.ndarray, take):
        """The next observations of slots ``idx`` (numpy ints); ``take(array, rows)`` gathers rows."""
        out = take(self.obs, (idx + 1) % self.capacity)
        special = np.flatnonzero(self.has_final[idx] | (idx == self.newest))
        for k in special:
            slot = int(idx[k])
            out[k] = self.finals[slot] if self.has_final[slot] else self.to_row(self.pending)
        return out

    def chain(self, idx: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The slots of transitions t, t+1, ..., t+k-1 of each slot ``idx`` (len(idx), k), and a bool mask of those
        inside the transition's episode. A slot whose episode ended (or the newest slot) has no successor: the
        chain stays on it, masked off."""
        slot, alive = np.asarray(idx), np.ones(len(idx), bool)
        slots, valid = [slot], [alive.copy()]
        for _ in range(1, k):
            alive &= ~(self.has_final[slot] | (slot == self.newest))
            slot = np.where(alive, (slot + 1) % self.capacity, slot)
            slots.append(slot)
            valid.append(alive.copy())
        return np.stack(slots, axis=1), np.stack(valid, axis=1)

    def following(self, idx: np.ndarray, k: int, take) -> tuple[list, np.ndarray]:
        """The next ``k`` observations of slots ``idx``: a list of k gathered arrays (o_{t+1} ... o_{t+k}) and a
        (len(idx), k) bool mask of those inside the episode; past its end its final observation repeats."""
        slots, valid = self.chain(idx, k)
        return [self.next_obs(slots[:, j], take) for j in range(k)], valid

    def meta(self) -> dict:
        """What changes after a transition is added (a few rows): saved whole with every checkpoint."""
        slots = sorted(self.finals)
        return {"final_slots": np.array(slots, np.int64), "finals": [_numpy(self.finals[s]) for s in slots],
                "pending": self.pending, "newest": self.newest}

    def load_meta(self, state: dict) -> None:
        self.has_final[:] = False
        self.finals = {}
        for slot, value in zip(state["final_slots"].tolist(), state["finals"], strict=True):
            self._keep_final(slot, self.to_row(value))
        self.pending, self.newest = state["pending"], int(state["newest"])


def _numpy(row) -> np.ndarray:
    return row.detach().cpu().numpy() if isinstance(row, torch.Tensor) else np.asarray(row)


class UnreadableFile(RuntimeError):
    """A checkpoint file (the checkpoint itself or a replay segment it needs) that cannot be read; the message
    names the file at fault."""


class NoSpace(OSError):
    """A checkpoint file that could not be written for want of space; the message names the file and the disk."""


def save_atomically(obj, path: Path, what: str) -> None:
    """``torch.save`` to ``path`` through a temporary file beside it (a crash mid-write leaves the last one
    intact). A full disk is said as such, naming the file and how much is free: torch reports it as an
    ``enforce fail`` of its zip writer, or an OSError, depending on where the write stops."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as err:
        tmp.unlink(missing_ok=True)
        free = shutil.disk_usage(path.parent).free
        if getattr(err, "errno", None) == errno.ENOSPC or "No space left" in str(err) or \
                ("enforce fail" in str(err) and free < 64 * 2**20):
            raise NoSpace(errno.ENOSPC, f"cannot write the {what} {path}: no space left on its disk "
                                        f"({free / 2**20:.1f} MiB free); free some or give another checkpoint "
                                        "directory") from None
        raise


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
        save_atomically(rows, path, "replay segment")
        return path.stat().st_size

    def read(self, start: int, end: int) -> dict:
        path = self.path(start, end)
        if not path.exists():
            raise FileNotFoundError(f"replay segment {path} of this checkpoint is missing")
        try:
            return torch.load(path, weights_only=False)
        except Exception as err:  # the segment is the file at fault, not the checkpoint that names it
            raise UnreadableFile(f"replay segment {path} is unreadable ({type(err).__name__}: "
                                 f"{(str(err).splitlines() or [''])[0][:160]})") from None

    def prune(self, keep: set[tuple[int, int]]) -> None:
        for path in self.directory.glob("seg_*.pt"):
            start, end = (int(x) for x in path.stem.split("_")[1:])
            if (start, end) not in keep:
                path.unlink(missing_ok=True)


class CircularBuffer:
    """What both replay buffers share: the absolute count ``added`` (size and write slot follow from
    it), observations stored once, and checkpoints, whole or in segments.

    A buffer holds per-slot fields that never change once added (``ROWS``, read with ``_rows`` and
    written with ``_put_rows``) and a small rest that may (``_extra`` / ``_load_extra``, plus the
    observation store's finals and its RNG). ``state_dict()`` saves the rows of every filled slot;
    ``state_dict(log)`` writes only the rows added since the last checkpoint to ``log`` (append-only
    segments) and names the segments it needs.
    """

    ROWS = ("obs", "act", "rew", "terminated", "truncated")
    capacity: int
    added: int
    rng: np.random.Generator
    observations: ObservationStore

    def _init_checkpoints(self) -> None:
        self.segments: list[tuple[int, int]] = []  # what the newest checkpoint needs, oldest first
        self._previous: list[tuple[int, int]] = []  # what the one before it needs (Tune keeps both)
        self.last_checkpoint_bytes = 0

    @property
    def size(self) -> int:
        return min(self.added, self.capacity)

    @property
    def ptr(self) -> int:
        """The slot the next transition goes to."""
        return self.added % self.capacity

    def __len__(self) -> int:
        return self.size

    @property
    def obs(self):
        return self.observations.obs

    def _slots(self, start: int, end: int) -> np.ndarray:
        return np.arange(start, end) % self.capacity

    def state_dict(self, log: SegmentLog | None = None) -> dict:
        """The buffer's state: every filled row in it, or with ``log`` only the segments' names (the
        transitions added since the previous checkpoint written there as one new segment)."""
        meta = {"added": self.added, "size": self.size, "ptr": self.ptr, "rng": self.rng.bit_generator.state,
                **self.observations.meta(), **self._extra()}
        oldest = self.added - self.size
        if log is None:
            return {"format": "whole", **meta, "rows": self._rows_of(oldest, self.added)}
        start = max(self.segments[-1][1] if self.segments else 0, oldest)
        self.last_checkpoint_bytes = 0
        if self.added > start:
            self.last_checkpoint_bytes = log.write(start, self.added, self._rows_of(start, self.added))
            self._previous, self.segments = self.segments, [*self.segments, (start, self.added)]
        self.segments = [seg for seg in self.segments if seg[1] > oldest]
        log.prune(set(self.segments) | set(self._previous))
        return {"format": "segments", "segments": list(self.segments), **meta}

    def load_state_dict(self, state: dict, log: SegmentLog | None = None) -> None:
        size = min(int(state["added"]), self.capacity)
        if int(state["size"]) > self.capacity:
            raise ValueError(f"checkpoint holds {state['size']} transitions, more than the capacity {self.capacity}")
        self.added = int(state["added"])
        oldest = self.added - size
        if state["format"] == "whole":
            self._put_rows_of(oldest, self.added, state["rows"])
        else:
            if log is None:
                raise ValueError("this checkpoint keeps its replay buffer in segments: say where (segments=)")
            for start, end in state["segments"]:
                self._put_rows_of(max(start, oldest), end, log.read(start, end), skip=max(0, oldest - start))
            self.segments = [tuple(seg) for seg in state["segments"]]
            self._previous = list(self.segments)
        self.observations.load_meta(state)
        self._load_extra(state)
        self.rng.bit_generator.state = state["rng"]

    def _rows_of(self, start: int, end: int) -> dict:
        slots = self._slots(start, end)
        return {name: self._rows(name, slots) for name in self.ROWS}

    def _put_rows_of(self, start: int, end: int, rows: dict, skip: int = 0) -> None:
        slots = self._slots(start, end)
        for name in self.ROWS:
            self._put_rows(name, slots, rows[name][skip:])

    def _extra(self) -> dict:
        return {}

    def _load_extra(self, state: dict) -> None:
        pass


class ReplayBuffer(CircularBuffer):
    """Circular buffer of transitions stored as float32 tensors on ``device`` (observations once)."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, *, seed: int, device: torch.device | str = "cpu",
                 needs: tuple[Need, ...] = ()):
        self.capacity = int(capacity)
        self.device = torch.device(device)
        self.rng = np.random.default_rng(seed)
        self.needs = tuple(needs)
        self.added = 0
        self._init_checkpoints()

        def alloc(*shape: int) -> torch.Tensor:
            return torch.zeros((self.capacity, *shape), dtype=torch.float32, device=self.device)

        self.observations = ObservationStore(
            self.capacity, obs_dim, lambda n, width: alloc(width),
            lambda row: torch.as_tensor(row, dtype=torch.float32, device=self.device))
        self.act = alloc(act_dim)
        self.rew = alloc()
        self.terminated = alloc()
        self.truncated = alloc()

    def add(self, obs: np.ndarray, act: np.ndarray, rew: float, next_obs: np.ndarray,
            terminated: bool, truncated: bool) -> None:
        i = self.ptr
        self.observations.put(i, obs, next_obs, terminated or truncated)
        self.act[i] = torch.as_tensor(act)
        self.rew[i] = float(rew)
        self.terminated[i] = float(terminated)
        self.truncated[i] = float(truncated)
        self.added += 1

    def sample(self, batch_size: int) -> Batch:
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        rows = self.rng.integers(0, self.size, size=batch_size)
        idx = torch.from_numpy(rows).to(self.device)
        return Batch(
            obs=self.obs[idx], act=self.act[idx], rew=self.rew[idx],
            next_obs=self.observations.next_obs(rows, self._take),
            terminated=self.terminated[idx], truncated=self.truncated[idx], extras=self._extras(rows),
        )

    def _extras(self, rows: np.ndarray) -> dict[str, torch.Tensor]:
        out = {}

        def mask(valid: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(valid.astype(np.float32)).to(self.device)

        def stored(name: str, k: int) -> tuple[torch.Tensor, torch.Tensor]:  # transitions t ... t+k-1, masked
            slots, valid = self.observations.chain(rows, k)
            array = getattr(self, name)
            values = self._take(array, slots.reshape(-1)).reshape(*slots.shape, *array.shape[1:])
            valid_f = mask(valid)
            return values * (valid_f if values.dim() == 2 else valid_f[..., None]), valid_f

        for need in self.needs:
            if isinstance(need, NextObs):
                steps, valid = self.observations.following(rows, need.k, self._take)
                out[need.key], out[need.key + "_valid"] = torch.stack(steps, dim=1), mask(valid)
            elif isinstance(need, NextRewards):
                out[need.key], out[need.key + "_valid"] = stored("rew", need.k)
            elif isinstance(need, NextDones):
                out[need.key], out[need.key + "_valid"] = stored("terminated", need.k)
            elif isinstance(need, NextActions):  # a_{t+1} ... a_{t+k}: transitions t+1 ... t+k
                acts, valid = stored("act", need.k + 1)
                out[need.key], out[need.key + "_valid"] = acts[:, 1:], valid[:, 1:]
            elif isinstance(need, KStepReturn):
                rewards, valid = stored("rew", need.k)
                dones, _ = stored("terminated", need.k)
                out[need.key] = discounted(rewards, valid, float(need.gamma))
                out[need.key + "_valid"] = torch.maximum(valid[:, -1], dones.max(dim=1).values)
        return out

    def _take(self, array: torch.Tensor, rows: np.ndarray) -> torch.Tensor:
        return array[torch.from_numpy(rows).to(self.device)]

    def _rows(self, name: str, slots: np.ndarray) -> torch.Tensor:
        return self._take(getattr(self, name), slots).cpu()  # only these rows: no copy of the filled part

    def _put_rows(self, name: str, slots: np.ndarray, values: torch.Tensor) -> None:
        getattr(self, name)[torch.from_numpy(slots).to(self.device)] = values.to(self.device)
