"""Training throughput (env steps/s) on HalfCheetah-v5 with 1 torch thread, against Stable-Baselines3.

Ours: TD3 and SAC x {none, fsp} (OFENet at the Table 1 preset, 8 x 30). Reference: SB3's TD3
and SAC with the same 256-256 nets and batch 256, one gradient step per env step. Each
measurement runs in a fresh process, one at a time, after a warm-up that is not timed
(random-policy steps; OFENet pre-training is switched off so that only training steps count).
Needs the benchmark extra: `AUXRL_EXTRAS=dev,bench source scripts/venv.sh`.

    .venv/bin/python benchmarks/throughput.py --steps 3000
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

ENV = "HalfCheetah-v5"
WARMUP = 1_000


def training_rate(env: str, algo: str, aux: str, steps: int, *, threads: int = 1, her: bool = False) -> float:
    """Env steps/s over ``steps`` training steps after an untimed random warm-up (no pre-training)."""
    from workers.config import TrialConfig
    from workers.trial import Trial

    cfg = TrialConfig(env=env, algo=algo, aux=aux, seed=0, her=her, steps=WARMUP + steps, eval_every=10**9,
                      eval_episodes=1, warmup_steps=WARMUP, pretrain_steps=0, log_every=WARMUP, device="cpu",
                      threads=threads)
    rates: list[tuple[int, float]] = []
    trial = Trial(cfg)
    trial.run(lambda step, m: rates.append((step, m["time/steps_per_sec"])) if "time/steps_per_sec" in m else None,
              progress=False)
    trial.close()
    trained = [r for step, r in rates if step > WARMUP]  # intervals made only of training steps
    return len(trained) / sum(1 / r for r in trained)  # steps / total time over equal-length intervals


def ours(algo: str, aux: str, steps: int, threads: int) -> float:
    return training_rate(ENV, algo, aux, steps, threads=threads)


def sb3(algo: str, steps: int, threads: int) -> float:
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC, TD3

    torch.set_num_threads(threads)
    cls = {"td3": TD3, "sac": SAC}[algo]
    model = cls("MlpPolicy", gym.make(ENV), learning_starts=WARMUP, batch_size=256, train_freq=1, gradient_steps=1,
                policy_kwargs={"net_arch": [256, 256]}, device="cpu", seed=0, verbose=0)
    model.learn(WARMUP + 100)  # fill the buffer and make the first updates outside the clock
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def measure_in_subprocess(kind: str, algo: str, aux: str, steps: int, threads: int) -> float:
    out = subprocess.run([sys.executable, __file__, "--one", json.dumps([kind, algo, aux, steps, threads])],
                         check=True, capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3_000, help="timed training steps per measurement")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        kind, algo, aux, steps, threads = json.loads(args.one)
        print(ours(algo, aux, steps, threads) if kind == "ours" else sb3(algo, steps, threads))
        return

    rows = []
    for algo in ("td3", "sac"):
        ref = measure_in_subprocess("sb3", algo, "none", args.steps, args.threads)
        rows.append((algo, "SB3", "none", ref, 1.0))
        for aux in ("none", "fsp"):
            rate = measure_in_subprocess("ours", algo, aux, args.steps, args.threads)
            rows.append((algo, "auxrl", aux, rate, rate / ref))
    print(f"\n{ENV}, {args.threads} torch thread(s), {args.steps} timed training steps, batch 256, 256-256 nets")
    print(f"{'algo':<5} {'impl':<6} {'aux':<5} {'steps/s':>8} {'x SB3 plain':>12}")
    for algo, impl, aux, rate, ratio in rows:
        print(f"{algo:<5} {impl:<6} {aux:<5} {rate:>8.1f} {ratio:>12.2f}")


if __name__ == "__main__":
    main()
