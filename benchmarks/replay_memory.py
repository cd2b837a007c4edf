"""Replay memory and checkpoint cost at paper scale: Humanoid-v5 (Table 1 observation, 270 dims; 17-dim
actions) with 1M transitions filled, storing each observation twice (obs and next_obs, as the buffer did
before) against once (workers/replay.py now).

Prints, per layout: bytes held by the buffer, the wall time of ``state_dict()`` and of ``torch.save``
of it, and the bytes written. The two-array layout is measured with plain tensors of the same shapes
(the old class is gone). Run: ``python benchmarks/replay_memory.py [--transitions N]``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch

from workers.replay import ReplayBuffer

OBS, ACT = 270, 17
EPISODE = 1000  # Humanoid's time limit: an episode end (a kept final observation) every 1,000 steps


def fill(n: int) -> ReplayBuffer:
    buf = ReplayBuffer(OBS, ACT, n, seed=0)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal(OBS, dtype=np.float32)
    act = np.zeros(ACT, np.float32)
    for t in range(n):
        next_obs = obs + np.float32(0.01)
        ended = (t + 1) % EPISODE == 0
        buf.add(obs, act, 0.0, next_obs, False, ended)
        obs = rng.standard_normal(OBS, dtype=np.float32) if ended else next_obs
    return buf


def measure(name: str, state_fn) -> None:
    start = time.perf_counter()
    state = state_fn()
    built = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as directory:
        path = os.path.join(directory, "buffer.pt")
        start = time.perf_counter()
        torch.save(state, path)
        saved = time.perf_counter() - start
        size = os.path.getsize(path)
    print(f"{name:<32} state_dict {built:6.2f} s   torch.save {saved:6.2f} s   written {size / 2**30:6.2f} GiB")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--transitions", type=int, default=1_000_000)
    n = parser.parse_args().transitions
    start = time.perf_counter()
    buf = fill(n)
    print(f"filled {n:,} Humanoid-v5 transitions in {time.perf_counter() - start:.0f} s")
    once = sum(t.numel() * t.element_size() for t in (buf.obs, buf.act, buf.rew, buf.terminated, buf.truncated))
    once += buf.observations.has_final.nbytes + sum(v.numel() * 4 for v in buf.observations.finals.values())
    twice = once + n * OBS * 4
    print(f"{'buffer held, observations twice':<32} {twice / 2**30:.2f} GiB (before)")
    print(f"{'buffer held, observations once':<32} {once / 2**30:.2f} GiB (now; {len(buf.observations.finals):,} "
          "final observations kept apart)")
    measure("checkpoint, observations once", buf.state_dict)
    del buf
    two = {"obs": torch.zeros(n, OBS), "next_obs": torch.zeros(n, OBS), "act": torch.zeros(n, ACT),
           "rew": torch.zeros(n), "terminated": torch.zeros(n), "truncated": torch.zeros(n)}
    measure("checkpoint, observations twice", lambda: {k: v[:n].clone() for k, v in two.items()})


if __name__ == "__main__":
    main()
