"""Replay memory and checkpoint cost at paper scale: Humanoid-v5 (Table 1 observation, 270 dims; 17-dim
actions) with 1M transitions filled, storing each observation twice (obs and next_obs, as the buffer did
before) against once (workers/replay.py now).

Prints, per layout: bytes held by the buffer, the wall time of ``state_dict()`` and of ``torch.save``
of it, and the bytes written. The two-array layout is measured with plain tensors of the same shapes
(the old class is gone). Then the segmented checkpoint (workers/replay.py ``SegmentLog``): the first
writes every transition, each later one only those added since (10,000: a paper checkpoint interval).
Last, a Pendulum trial checkpointed in segments, stopped and resumed, against the same trial run
straight: their evaluation curves must be equal.
Run: ``python benchmarks/replay_memory.py [--transitions N]``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch

from workers.replay import ReplayBuffer, SegmentLog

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


def add_more(buf: ReplayBuffer, n: int) -> None:
    obs = np.zeros(OBS, np.float32)
    for t in range(n):
        buf.add(obs, np.zeros(ACT, np.float32), 0.0, obs, False, (t + 1) % EPISODE == 0)


def resumed_equals_straight() -> bool:
    from workers.config import TrialConfig
    from workers.trial import CHECKPOINT_FILE, Trial

    with tempfile.TemporaryDirectory() as directory:
        base = dict(env="Pendulum-v1", algo="td3", aux="fsp", seed=0, steps=3000, eval_every=500, eval_episodes=2,
                    warmup_steps=500, device="cpu", precision="fp32")
        straight = Trial(TrialConfig(**base))
        full = [e.ret for e in straight.run(progress=False)]
        straight.close()
        first = Trial(TrialConfig(**base, checkpoint_every=1500, checkpoint_dir=directory))
        first.run(progress=False, until=1500)  # stops there: its checkpoint at 1,500 steps
        first.close()
        second = Trial(TrialConfig(**base, checkpoint_every=1500, checkpoint_dir=directory))
        second.load(os.path.join(directory, CHECKPOINT_FILE))
        resumed = [e.ret for e in second.run(progress=False)]
        second.close()
    print(f"Pendulum TD3+fsp, 3,000 steps: straight {[round(r, 3) for r in full]}")
    print(f"                 stopped at 1,500 and resumed from segments {[round(r, 3) for r in resumed]}")
    return full == resumed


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
    with tempfile.TemporaryDirectory() as directory:
        log = SegmentLog(directory)
        for label, more in (("segmented, first checkpoint", 0), ("segmented, 10,000 steps later", 10_000)):
            add_more(buf, more)
            start = time.perf_counter()
            buf.state_dict(log)
            took = time.perf_counter() - start
            print(f"{label:<32} checkpoint {took:6.2f} s   written {buf.last_checkpoint_bytes / 2**20:9.1f} MiB")
    del buf
    two = {"obs": torch.zeros(n, OBS), "next_obs": torch.zeros(n, OBS), "act": torch.zeros(n, ACT),
           "rew": torch.zeros(n), "terminated": torch.zeros(n), "truncated": torch.zeros(n)}
    measure("checkpoint, observations twice", lambda: {k: v[:n].clone() for k, v in two.items()})
    two.clear()
    print(f"resumed curve equals the straight run: {resumed_equals_straight()}")


if __name__ == "__main__":
    main()
