"""Learning must not change: the fast path (bf16 matmuls) next to the fp32 eager path, same seeds.

Pendulum-v1 TD3 and SAC x {none, fsp}, 2 seeds, 15k steps (all solve on fp32), and
HalfCheetah-v5 TD3 fsp, 2 seeds, 20k steps. Prints step-0, best and final evaluation returns
per trial for each precision and the per-cell means side by side, with the wall time, and the
machine it ran on (CPU model, its bf16 ISA: amx_bf16, avx512_bf16 or none; torch): bf16 is computed by
other kernels on each (on an Intel Xeon with AMX a kernel fault once turned every OFENet trial NaN),
so a result holds for the CPU it names only.

    .venv/bin/python benchmarks/learning_precision.py --jobs 2 | tee benchmarks/results/learning_precision.txt
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from workers.config import TrialConfig
from workers.device import machine
from workers.trial import run_trial

CELLS = [("Pendulum-v1", algo, aux, 15_000, 1_000) for algo in ("td3", "sac") for aux in ("none", "fsp")] + [
    ("HalfCheetah-v5", "td3", "fsp", 20_000, 5_000)]


def one(env: str, algo: str, aux: str, seed: int, steps: int, eval_every: int, precision: str) -> dict:
    cfg = TrialConfig(env=env, algo=algo, aux=aux, seed=seed, steps=steps, eval_every=eval_every, eval_episodes=10,
                      device="cpu", precision=precision)
    start = time.perf_counter()
    rets = [e.ret for e in run_trial(cfg, progress=False)]
    return {"env": env, "algo": algo, "aux": aux, "seed": seed, "precision": precision, "step0": rets[0],
            "best": max(rets), "final": rets[-1], "minutes": (time.perf_counter() - start) / 60}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    parser.add_argument("--jobs", type=int, default=2, help="trials in parallel (one core each)")
    args = parser.parse_args()
    # Longest first, so that the pool ends together.
    jobs = sorted(((*c[:3], s, *c[3:], p) for c in CELLS for s in args.seeds for p in args.precisions),
                  key=lambda j: (j[0] != "HalfCheetah-v5", j[-1]))
    with ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(one, *zip(*jobs, strict=True)))
    print(f"{machine()}, 1 thread per trial\n")
    print(f"{'env':<15} {'algo':<4} {'aux':<5} {'seed':>4} {'prec':<5} {'step-0':>9} {'best':>9} {'final':>9} "
          f"{'minutes':>8}")
    for r in sorted(results, key=lambda r: (r["env"], r["algo"], r["aux"], r["seed"], r["precision"])):
        print(f"{r['env']:<15} {r['algo']:<4} {r['aux']:<5} {r['seed']:>4} {r['precision']:<5} {r['step0']:>9.1f} "
              f"{r['best']:>9.1f} {r['final']:>9.1f} {r['minutes']:>8.1f}")
    print("\nmean over seeds: best / final per precision")
    header = "  ".join(f"{p + ' best':>10} {p + ' final':>11}" for p in args.precisions)
    print(f"{'env':<15} {'algo':<4} {'aux':<5} {header}")
    for env, algo, aux, _, _ in CELLS:
        cols = []
        for p in args.precisions:
            rs = [r for r in results if (r["env"], r["algo"], r["aux"], r["precision"]) == (env, algo, aux, p)]
            cols.append(f"{np.mean([r['best'] for r in rs]):>10.1f} {np.mean([r['final'] for r in rs]):>11.1f}")
        print(f"{env:<15} {algo:<4} {aux:<5} {'  '.join(cols)}")


if __name__ == "__main__":
    main()
