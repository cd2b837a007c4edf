"""Issue 23, round 3: OFENet's eval-mode pass on folded weights, against the pass it replaced,
alternated in one process on one Trial (HalfCheetah-v5, fsp, 1 torch thread, precision auto).

"new" is the code: each block one ``addmm`` on its Linear with BatchNorm folded in, written in
place into the preallocated feature tensor (``workers/ofenet.run_stack``), and the agents' inputs
cast to bf16 once (``workers/nets.autocast_once``). "old" swaps in the pass of e8d8bf9 (the
BatchNorm modules block by block, each block's output copied into its rows; with autograd the
concatenating modules) and autocast's per-call casts. Medians of CPU time over alternations, so a
shared machine slows both alike; the speedup is old / new within each alternation.

    .venv/bin/python benchmarks/eval_pass_ab.py --algo td3 --rounds 10
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from speed_config import speed_config

import workers.nets as nets
import workers.ofenet as ofenet
import workers.sac_torch as sac
import workers.td3_torch as td3
from workers.device import machine
from workers.trial import Trial

NEW = {"run_stack": ofenet.run_stack, "autocast_once": nets.autocast_once}


def old_run_stack(blocks: ofenet.DenseStack, *inputs: torch.Tensor) -> torch.Tensor:
    """e8d8bf9's ``run_stack``: the modules, and without autograd one copy per block."""
    x = inputs[0] if len(inputs) == 1 else torch.cat(inputs)
    if torch.is_grad_enabled() or not len(blocks):
        return blocks(x)
    units = blocks[0].linear.out_features
    width = x.shape[0] + len(blocks) * units
    z = torch.empty(width, x.shape[1], dtype=x.dtype)
    start = width - x.shape[0]
    z[start:] = x
    for block in blocks:
        features = block.new_features(z[start:])
        start -= units
        z[start:start + units] = features
    return z


def use(old: bool) -> None:
    ofenet.run_stack = old_run_stack if old else NEW["run_stack"]
    once = (lambda x: x) if old else NEW["autocast_once"]
    nets.autocast_once = td3.autocast_once = sac.autocast_once = once


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="td3")
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=20, help="calls per variant per round")
    args = parser.parse_args()
    trial = Trial(speed_config(algo=args.algo, aux="fsp"))
    trial.run(progress=False, until=trial.cfg.warmup_steps + 100)
    batch = trial.buffer.sample(trial.cfg.batch)
    parts = {"agent update": lambda: trial.agent.update(batch), "training step": trial._train_step}
    times: dict[tuple[str, bool], list[float]] = {(part, old): [] for part in parts for old in (True, False)}
    with trial._update_context():
        for _ in range(args.rounds):
            for part, fn in parts.items():
                for old in (True, False):
                    use(old)
                    fn()
                    start = time.process_time()
                    for _ in range(args.repeats):
                        fn()
                    times[(part, old)].append(1000 * (time.process_time() - start) / args.repeats)
    use(False)
    trial.close()
    print(machine())
    print(f"HalfCheetah-v5 {args.algo} fsp, precision used {trial.precision}, {args.rounds} alternations x "
          f"{args.repeats} calls, CPU ms")
    for part in parts:
        old, new = times[(part, True)], times[(part, False)]
        ratios = [a / b for a, b in zip(old, new, strict=True)]
        print(f"  {part:<14} old {statistics.median(old):6.2f}  new {statistics.median(new):6.2f}  speedup median "
              f"{statistics.median(ratios):.3f} [{min(ratios):.3f}, {max(ratios):.3f}]")


if __name__ == "__main__":
    main()
