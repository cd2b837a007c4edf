"""Issue 23's speed levers, each measured on its own, in one process: several Trials of the same
config (HalfCheetah-v5, 1 torch thread, default precision), each with some levers switched back to
the code before them, stepped in alternation (blocks of --block training steps), so the load of a
shared machine hits every variant alike. Rates are steps per second of this process's CPU time.

Levers (all on in the code):
  fresh    autocast's cast cache dropped after every optimiser step (workers/nets.py adam): a
           correctness fix (bf16 read weights from before the step's update); costs the recasts
  ofe32    OFENet in fp32 inside the bf16 updates (workers/ofenet.py OFENet._fp32)
(A third, twin critics as one stacked network, did not pay in a trial and was reverted:
benchmarks/results/levers.txt.)

    .venv/bin/python benchmarks/levers.py --algo td3 --aux fsp --rounds 10
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time

import torch
from speed_config import WARMUP, speed_config

from workers.device import machine
from workers.trial import Trial


def trial(algo: str, aux: str, *, fresh: bool = True, ofe32: bool = True) -> Trial:
    t = Trial(speed_config(algo=algo, aux=aux))
    agent = t.agent
    if not ofe32 and t.ofenet is not None:
        t.ofenet._fp32 = contextlib.nullcontext
    if not fresh:
        optimizers = [o for o in vars(agent).values() if isinstance(o, torch.optim.Optimizer)]
        optimizers += [t.aux_learner.optimizer] if t.aux_learner else []
        for optimizer in optimizers:
            optimizer._optimizer_step_post_hooks.clear()
    t.run(progress=False, until=WARMUP + 20)  # fill the buffer; the first updates outside the clock
    return t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="td3")
    parser.add_argument("--aux", default="fsp")
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--block", type=int, default=40, help="training steps per variant per round")
    args = parser.parse_args()
    variants = {
        "before (none)": {"fresh": False, "ofe32": False},
        "fresh only": {"ofe32": False},
        "all (the code)": {},
    }
    if args.aux == "none":
        variants.pop("fresh only")  # without OFENet, ofe32 changes nothing
    trials = {name: trial(args.algo, args.aux, **levers) for name, levers in variants.items()}
    rates: dict[str, list[float]] = {name: [] for name in trials}
    for _ in range(args.rounds):
        for name, t in trials.items():
            start = time.process_time()
            for _ in range(args.block):
                t._env_step()
                t.step += 1
                t._train_step()
            rates[name].append(args.block / (time.process_time() - start))
    print(machine())
    print(f"HalfCheetah-v5 {args.algo} {args.aux}, precision used {next(iter(trials.values())).precision}, "
          f"{args.rounds} rounds x {args.block} steps per variant, steps/s of CPU time")
    base = rates["before (none)"]
    for name, values in rates.items():
        ratios = [v / b for v, b in zip(values, base, strict=True)]
        print(f"  {name:<16} {statistics.median(values):7.1f} steps/s   x before: median "
              f"{statistics.median(ratios):.2f} "
              f"[{min(ratios):.2f}, {max(ratios):.2f}]")


if __name__ == "__main__":
    main()
