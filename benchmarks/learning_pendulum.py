"""Learning benchmark: Pendulum-v1, TD3 and SAC x {none, rwp, fsp, fsdp}, N seeds.

Prints step-0, best and final evaluation returns per trial and the mean per cell. Public
TD3/SAC solve Pendulum (mean eval return >= -200) within about 10-15k steps.

    .venv/bin/python benchmarks/learning_pendulum.py --steps 15000 --seeds 0 1 --jobs 2

With ``--plugin MODULE`` its tasks and agents can be named in --algos and --aux (docs/extending.md):

    .venv/bin/python benchmarks/learning_pendulum.py --plugin examples.ddpg --plugin examples.kstep_forward \
        --algos td3 ddpg --aux none fsp3 --seeds 0 --steps 8000
"""

from __future__ import annotations

import argparse
import itertools
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from workers.config import TrialConfig
from workers.device import machine
from workers.trial import run_trial

SOLVED = -200.0


def one(algo: str, aux: str, seed: int, steps: int, eval_every: int, episodes: int, plugins: tuple[str, ...] = ()
        ) -> dict:
    cfg = TrialConfig(env="Pendulum-v1", algo=algo, aux=aux, seed=seed, steps=steps, eval_every=eval_every,
                      eval_episodes=episodes, device="cpu", plugins=plugins)
    start = time.perf_counter()
    curve = run_trial(cfg, progress=False)
    wall = time.perf_counter() - start
    rets = [e.ret for e in curve]
    first_solved = next((e.step for e in curve if e.ret >= SOLVED), None)
    return {"algo": algo, "aux": aux, "seed": seed, "step0": rets[0], "best": max(rets), "final": rets[-1],
            "solved_at": first_solved, "steps_per_sec": steps / wall, "curve": rets}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=15_000)
    parser.add_argument("--eval-every", type=int, default=1_000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--algos", nargs="+", default=["td3", "sac"])
    parser.add_argument("--aux", nargs="+", default=["none", "rwp", "fsp", "fsdp"])
    parser.add_argument("--jobs", type=int, default=2, help="trials in parallel (one core each)")
    parser.add_argument("--plugin", action="append", default=[], help="a plugin module (repeatable)")
    args = parser.parse_args()
    print(machine(), flush=True)

    trials = list(itertools.product(args.algos, args.aux, args.seeds))
    with ProcessPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(one, a, x, s, args.steps, args.eval_every, args.eval_episodes, tuple(args.plugin))
                   for a, x, s in trials]
        results = [f.result() for f in futures]

    print(f"\nPendulum-v1, {args.steps} steps, eval every {args.eval_every} over {args.eval_episodes} episodes")
    print(f"{'algo':<5} {'aux':<5} {'seed':>4} {'step-0':>9} {'best':>9} {'final':>9} {'solved@':>8} {'steps/s':>8}")
    for r in results:
        solved = r["solved_at"] if r["solved_at"] is not None else "-"
        print(f"{r['algo']:<5} {r['aux']:<5} {r['seed']:>4} {r['step0']:>9.1f} {r['best']:>9.1f} {r['final']:>9.1f} "
              f"{solved!s:>8} {r['steps_per_sec']:>8.1f}")
    print("\nmean over seeds")
    print(f"{'algo':<5} {'aux':<5} {'step-0':>9} {'best':>9} {'final':>9} {'solved (>= -200)':>17}")
    for algo, aux in itertools.product(args.algos, args.aux):
        rs = [r for r in results if r["algo"] == algo and r["aux"] == aux]
        n_solved = sum(r["best"] >= SOLVED for r in rs)
        print(f"{algo:<5} {aux:<5} {np.mean([r['step0'] for r in rs]):>9.1f} {np.mean([r['best'] for r in rs]):>9.1f} "
              f"{np.mean([r['final'] for r in rs]):>9.1f} {n_solved:>13}/{len(rs)}")


if __name__ == "__main__":
    main()
