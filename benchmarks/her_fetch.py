"""HER benchmarks on the Fetch tasks.

1. Learning: FetchReachDense-v4, TD3+HER and SAC+HER (no OFENet), N seeds: evaluation success
   rate against env steps. Public HER implementations reach ~1.0 within about 10-20k steps.
2. Throughput: FetchSlideDense-v4 training steps/s, TD3+HER and SAC+HER, without OFENet and
   with it (fsp, Table 1 defaults 8 x 30), 1 torch thread.

    .venv/bin/python benchmarks/her_fetch.py --steps 15000 --seeds 0 1 --jobs 2
"""

from __future__ import annotations

import argparse
import itertools
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from workers.config import TrialConfig
from workers.device import machine
from workers.trial import run_trial


def learn(algo: str, seed: int, steps: int, eval_every: int, episodes: int, warmup: int) -> dict:
    cfg = TrialConfig(env="FetchReachDense-v4", algo=algo, aux="none", seed=seed, her=True, steps=steps,
                      eval_every=eval_every, eval_episodes=episodes, warmup_steps=warmup, device="cpu")
    start = time.perf_counter()
    curve = run_trial(cfg, progress=False)
    return {"algo": algo, "seed": seed, "curve": [(e.step, e.success_rate) for e in curve],
            "wall": time.perf_counter() - start}


def throughput(algo: str, aux: str, steps: int) -> float:
    sys.path.insert(0, str(Path(__file__).parent))
    from throughput import training_rate

    return training_rate("FetchSlideDense-v4", algo, aux, steps, her=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=15_000)
    parser.add_argument("--eval-every", type=int, default=1_000)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--warmup-steps", type=int, default=1_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--throughput-steps", type=int, default=2_000)
    parser.add_argument("--one-throughput", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    print(machine(), flush=True)
    if args.one_throughput:
        algo, aux, steps = args.one_throughput
        print(throughput(algo, aux, int(steps)))
        return

    trials = list(itertools.product(["td3", "sac"], args.seeds))
    with ProcessPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(learn, algo, seed, args.steps, args.eval_every, args.eval_episodes, args.warmup_steps)
                   for algo, seed in trials]
        results = [f.result() for f in futures]
    steps = [s for s, _ in results[0]["curve"]]
    print(f"\nFetchReachDense-v4 + HER, success rate over {args.eval_episodes} episodes "
          f"(warm-up {args.warmup_steps}, her_config defaults)")
    print(f"{'algo':<5} {'seed':>4} " + " ".join(f"{s // 1000:>4}k" for s in steps) + f" {'wall s':>7}")
    for r in results:
        print(f"{r['algo']:<5} {r['seed']:>4} " + " ".join(f"{v:>5.2f}" for _, v in r["curve"]) + f" {r['wall']:>7.0f}")

    print(f"\nFetchSlideDense-v4 + HER training throughput, 1 torch thread, {args.throughput_steps} timed steps")
    print(f"{'algo':<5} {'aux':<5} {'steps/s':>8}")
    for algo, aux in itertools.product(["td3", "sac"], ["none", "fsp"]):
        out = subprocess.run([sys.executable, __file__, "--one-throughput", algo, aux, str(args.throughput_steps)],
                             check=True, capture_output=True, text=True)
        print(f"{algo:<5} {aux:<5} {float(out.stdout.strip().splitlines()[-1]):>8.1f}")


if __name__ == "__main__":
    main()
