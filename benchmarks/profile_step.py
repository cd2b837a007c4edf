"""Where the time of one training step goes: per phase (env step + buffer, OFENet update, agent
update) and, with --ops, torch.profiler's per-op table. HalfCheetah-v5, 1 torch thread.

    .venv/bin/python benchmarks/profile_step.py --algo td3 --aux fsp --steps 300 --ops
"""

from __future__ import annotations

import argparse
import time

from workers.config import TrialConfig
from workers.trial import Trial


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--algo", default="td3")
    parser.add_argument("--aux", default="fsp")
    parser.add_argument("--steps", type=int, default=300, help="timed training steps")
    parser.add_argument("--ops", action="store_true", help="print torch.profiler's per-op table too")
    args = parser.parse_args()
    warmup = 1_000
    cfg = TrialConfig(env=args.env, algo=args.algo, aux=args.aux, seed=0, steps=warmup + 10**6, eval_every=10**9,
                      eval_episodes=1, warmup_steps=warmup, pretrain_steps=0, device="cpu", threads=1)
    trial = Trial(cfg)
    trial.run(progress=False, until=warmup + 50)  # fill the buffer; first updates outside the clock
    phases = {"env step + buffer": 0.0, "OFENet update": 0.0, "agent update": 0.0}
    for _ in range(args.steps):
        t0 = time.perf_counter()
        trial._env_step()
        trial.step += 1
        t1 = time.perf_counter()
        batch = trial.buffer.sample(cfg.batch)
        if trial.aux_learner is not None:
            trial._aux_update(batch)
        t2 = time.perf_counter()
        trial.agent.update(batch)
        t3 = time.perf_counter()
        phases["env step + buffer"] += t1 - t0
        phases["OFENet update"] += t2 - t1
        phases["agent update"] += t3 - t2
    total = sum(phases.values())
    print(f"{args.env} {args.algo} {args.aux}: {1000 * total / args.steps:.2f} ms per training step "
          f"({args.steps / total:.1f} steps/s)")
    for name, seconds in phases.items():
        print(f"  {name:<18} {1000 * seconds / args.steps:7.2f} ms  {100 * seconds / total:5.1f}%")
    if args.ops:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(100):
                trial._env_step()
                trial.step += 1
                trial._train_step()
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=18))
    trial.close()


if __name__ == "__main__":
    main()
