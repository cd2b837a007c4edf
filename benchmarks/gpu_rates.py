"""Training rates on a CUDA device: TD3 and SAC, plain and with OFENet (fsp), at 1 and 4 trials per GPU.

"4 per GPU" is what a grid with ``resources.gpu: 0.25`` does: Ray starts four trials that share the one
device (it only sets CUDA_VISIBLE_DEVICES); here four processes are started at once, each one trial of
speed_config's (HalfCheetah-v5, 1 CPU thread, batch 256, after an untimed warm-up), and each logs its
own rate. Prints per row: the rate of one trial alone, the mean per-trial rate of the four and their
sum (the device's throughput in trials), with the precision the trials used.

    python3 benchmarks/gpu_rates.py --steps 1000
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from workers.records import RATE

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from speed_config import ENV, speed_config  # noqa: E402

LOG_EVERY = 250


def one(algo: str, aux: str, steps: int) -> dict:
    from workers.trial import Trial

    trial = Trial(speed_config(ENV, algo, aux, steps=steps, device="cuda", log_every=LOG_EVERY))
    rates: list[float] = []
    try:
        trial.run(lambda step, m: rates.append(m[RATE]) if RATE in m else None,
                  progress=False)
    finally:
        trial.close()
    return {"steps_per_sec": len(rates) / sum(1 / r for r in rates), "precision": trial.precision}


def at_once(algo: str, aux: str, steps: int, n: int) -> list[dict]:
    """``n`` trials started together, each in its own process on the one device."""
    procs = [subprocess.Popen([sys.executable, __file__, "--one", json.dumps([algo, aux, steps])],
                              stdout=subprocess.PIPE, text=True) for _ in range(n)]
    out = []
    for proc in procs:
        stdout, _ = proc.communicate()
        if proc.returncode != 0:
            raise SystemExit(f"gpu_rates: a {algo} {aux} trial exited {proc.returncode}")
        out.append(json.loads(stdout.strip().splitlines()[-1]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1000, help="timed training steps per trial")
    parser.add_argument("--per-gpu", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(*json.loads(args.one))))
        return
    import torch

    from workers.device import machine

    if not torch.cuda.is_available():
        raise SystemExit("gpu_rates: no CUDA device here (torch sees none): nothing to measure")

    print(f"{machine()}; GPU {torch.cuda.get_device_name()}; {ENV}, {args.steps} timed training steps per trial")
    head = f"{'algo':<5} {'aux':<5} {'prec':<5}" + "".join(f" {f'{n}/GPU: each':>13} {f'{n}/GPU: sum':>12}"
                                                            for n in args.per_gpu)
    print(head, flush=True)
    for algo in ("td3", "sac"):
        for aux in ("none", "fsp"):
            start, cells, precision = time.perf_counter(), "", "?"
            for n in args.per_gpu:
                results = at_once(algo, aux, args.steps, n)
                rates = [r["steps_per_sec"] for r in results]
                precision = results[0]["precision"]
                cells += f" {statistics.mean(rates):>13.1f} {sum(rates):>12.1f}"
            print(f"{algo:<5} {aux:<5} {precision:<5}{cells}   ({time.perf_counter() - start:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
