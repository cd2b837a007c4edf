"""Training throughput (env steps/s, 1 torch thread) of auxrl against Stable-Baselines3, side by side.

Ratios (default): HalfCheetah-v5, TD3 and SAC. Every round measures SB3's plain agent (same
256-256 nets, batch 256, one gradient step per env step) and auxrl's {none, fsp} x {fp32, bf16},
each in a fresh process, one at a time, interleaved; ratios are taken within a round (this VM
varies ~15% run to run) and the table gives their median over rounds and the spread (min-max).
Every auxrl row is also read against its matmul ceiling, measured in the same round in a fresh
process (``x ceiling``: benchmarks/matmul_ceiling.py, every matmul of one step timed alone here in the
row's precision), and the header names the CPU model, its vector and bf16 ISA.

Rates (``--rates``): auxrl's default path (precision auto) on every paper environment, plain and
fsp, TD3 and SAC (FetchSlideDense also with HER), the table in ``benchmarks/results/rates.json`` (read by
``orchestrator/rules/costs.py``).

auxrl's rate is its own ``time/steps_per_sec`` metric (env steps per second of wall time over
each ``log_every`` interval, training steps only), the one ``auxrl run`` logs; the untimed
warm-up is 1,000 random steps and OFENet pre-training is off. Needs the benchmark extra:
``AUXRL_EXTRAS=dev,bench source scripts/venv.sh``.

The paper authors' code as a third peer (``--authors-code PATH``, a checkout of
MoritzLange/NK_MA_Code, measured at commit a607bf0, never copied here): every round also measures
their TD3 + OFENet (``TD3/with_ofenet/``), plain TD3 (``TD3/no_ofenet/``, Fujimoto's), SAC + OFENet
and plain SAC (``SAC/{with,no}_ofenet/``, built with their ``config/agent/sac.yaml`` values), each
with their own classes and the loop of their ``main.py``/``train.py`` (OFENet's update on one batch,
then the agent's on another), same warm-up and timed window, in a fresh process each
(``benchmarks/authors_rate.py``). An adapter there runs their gym-0.21 code on gymnasium: reset
returns the observation, step a 4-tuple with ``done = terminated or truncated``, the action is made
a flat array, their env-name lookups get ``HalfCheetah-v2``, and their unused ``gym``/``hydra``/
``progress`` imports get stand-ins (details in its docstring). The table then also gives each auxrl
row over the authors' row of the same algo and aux, within the round (``x authors``).

    .venv/bin/python benchmarks/throughput.py --rounds 3 --steps 2000
    .venv/bin/python benchmarks/throughput.py --rounds 3 --steps 2000 --authors-code /tmp/nk_ma_code
    .venv/bin/python benchmarks/throughput.py --rates --steps 1000
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from speed_config import ENV, WARMUP, speed_config

from workers.device import machine
from workers.records import RATE

LOG_EVERY = 500  # divides WARMUP: every interval after it is made of training steps only
AUTHORS_AUX = ("none", "fsp")  # the authors' rows of each algo: their plain agent and their OFENet (fsp)
RATE_ENVS = ("Pendulum-v1", "Hopper-v5", "HalfCheetah-v5", "Humanoid-v5", "FetchSlideDense-v4")


def training_rate(env: str, algo: str, aux: str, steps: int, *, threads: int = 1, her: bool = False,
                  precision: str | None = None, compile: bool = False) -> float:
    """Env steps/s over ``steps`` training steps after an untimed random warm-up (no pre-training)."""
    from workers.trial import Trial

    cfg = speed_config(env, algo, aux, steps=steps, her=her, log_every=LOG_EVERY, threads=threads, compile=compile,
                       **({"precision": precision} if precision else {}))
    rates: list[tuple[int, float]] = []
    trial = Trial(cfg)
    trial.run(lambda step, m: rates.append((step, m[RATE])) if RATE in m else None,
              progress=False)
    trial.close()
    trained = [r for _, r in rates]  # the trial logs a rate for intervals made only of training steps
    return len(trained) / sum(1 / r for r in trained)  # steps / total time over equal-length intervals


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


def ceiling(algo: str, aux: str, precision: str, threads: int) -> float:
    """The matmul ceiling (steps/s) of that trial on this machine, in a fresh process (matmul_ceiling.py)."""
    out = subprocess.run([sys.executable, str(Path(__file__).with_name("matmul_ceiling.py")), "--json", "--env", ENV,
                          "--algo", algo, "--aux", aux, "--precision", precision, "--threads", str(threads),
                          "--measure-steps", "0"], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["ceiling_steps_per_sec"]


def measure(job: dict) -> float:
    """One measurement in a fresh process (no state carried between measurements)."""
    out = subprocess.run([sys.executable, __file__, "--one", json.dumps(job)], check=True, capture_output=True,
                         text=True)
    return float(out.stdout.strip().splitlines()[-1])


def run_one(job: dict) -> float:
    if job["impl"] == "sb3":
        return sb3(job["algo"], job["steps"], job["threads"])
    return training_rate(job["env"], job["algo"], job["aux"], job["steps"], threads=job["threads"],
                         her=job.get("her", False), precision=job.get("precision"), compile=job.get("compile", False))


def authors(algo: str, aux: str, steps: int, threads: int, code: Path) -> dict:
    """The authors' code, one measurement in a fresh process (``authors_rate.py``): its JSON line."""
    out = subprocess.run([sys.executable, str(Path(__file__).with_name("authors_rate.py")), "--code", str(code),
                          "--steps", str(steps), "--threads", str(threads), "--only", f"{algo}:{aux}"],
                         check=True, capture_output=True, text=True)
    return json.loads(next(line for line in reversed(out.stdout.splitlines()) if line.startswith("{")))


def ratios(args: argparse.Namespace) -> None:
    variants = [tuple(v.split(":")) for v in args.variants]
    rows: dict[tuple, list[float]] = {}
    ceilings: dict[tuple, list[float]] = {}  # each auxrl row's matmul ceiling, measured in the same round
    commits: set[str] = set()
    for round_ in range(args.rounds):
        for algo in ("td3", "sac"):
            peer = measure({"impl": "sb3", "algo": algo, "steps": args.steps, "threads": args.threads})
            rows.setdefault((algo, "SB3", "none", "fp32"), []).append(peer)
            for aux, precision in variants:
                compiled = precision.endswith("+compile")
                rate = measure({"impl": "ours", "env": ENV, "algo": algo, "aux": aux, "compile": compiled,
                                "precision": precision.removesuffix("+compile"), "steps": args.steps,
                                "threads": args.threads})
                rows.setdefault((algo, "auxrl", aux, precision), []).append(rate)
                top = ceiling(algo, aux, precision.removesuffix("+compile"), args.threads)
                ceilings.setdefault((algo, "auxrl", aux, precision), []).append(top)
                print(f"round {round_ + 1} {algo} {aux} {precision}: {rate:.1f} steps/s (SB3 {peer:.1f}, matmul "
                      f"ceiling {top:.1f})", file=sys.stderr, flush=True)
            for aux in AUTHORS_AUX if args.authors_code else ():
                result = authors(algo, aux, args.steps, args.threads, args.authors_code)
                commits.add(result["commit"])
                rows.setdefault((algo, "authors", aux, "fp32"), []).append(result["steps_per_sec"])
                print(f"round {round_ + 1} {algo} {aux} authors: {result['steps_per_sec']:.1f} steps/s "
                      f"(SB3 {peer:.1f})", file=sys.stderr, flush=True)
    print(f"{ENV}, {args.threads} torch thread(s), {args.steps} timed training steps, batch 256, 256-256 nets, "
          f"OFENet 8 x 30; {args.rounds} interleaved rounds; {machine()}"
          + (f"; authors: MoritzLange/NK_MA_Code {', '.join(sorted(commits))} (benchmarks/authors_rate.py)"
             if args.authors_code else ""))
    authors_columns = f" {'x authors: median':>18} {'[min, max]':>14}" if args.authors_code else ""
    impl_width = 7 if args.authors_code else 6
    print(f"{'algo':<5} {'impl':<{impl_width}} {'aux':<5} {'prec':<12} {'steps/s (median)':>17} "
          f"{'x SB3 plain: median':>20} {'[min, max]':>14}{authors_columns} {'x ceiling: median':>18} "
          f"{'[min, max]':>14}")
    for (algo, impl, aux, precision), rates in rows.items():
        line = (f"{algo:<5} {impl:<{impl_width}} {aux:<5} {precision:<12} {statistics.median(rates):>17.1f} "
                f"{spread(rates, rows[(algo, 'SB3', 'none', 'fp32')], 20)}")
        if impl == "auxrl" and (algo, "authors", aux, "fp32") in rows:
            line += f" {spread(rates, rows[(algo, 'authors', aux, 'fp32')], 18)}"
        elif args.authors_code:
            line += " " * 34
        if (algo, impl, aux, precision) in ceilings:
            line += f" {spread(rates, ceilings[(algo, impl, aux, precision)], 18)}"
        print(line)
    print("x ceiling: the rate over its matmul ceiling (benchmarks/matmul_ceiling.py: every matmul of one training "
          "step timed alone on this machine, in the row's precision), per round")


def spread(rates: list[float], peer: list[float], width: int) -> str:
    """The per-round ratios of ``rates`` to ``peer``: their median and [min, max]."""
    per_round = [r / p for r, p in zip(rates, peer, strict=True)]
    return f"{statistics.median(per_round):>{width}.2f} {f'[{min(per_round):.2f}, {max(per_round):.2f}]':>14}"


def rates(args: argparse.Namespace) -> None:
    print(f"auxrl training rates (default precision: auto), {args.threads} torch thread(s), {args.steps} timed "
          f"training steps, Table 1 OFENet presets; {machine()}")
    print(f"{'env':<20} {'algo':<5} {'aux':<5} {'her':<5} {'steps/s':>8}")
    by_agent: dict[str, list] = {}
    for env in RATE_ENVS:
        for her in ((False, True) if env.startswith("Fetch") else (False,)):
            for algo in ("td3", "sac"):
                for aux in ("none", "fsp"):
                    rate = measure({"impl": "ours", "env": env, "algo": algo, "aux": aux, "her": her,
                                    "steps": args.steps, "threads": args.threads})
                    print(f"{env:<20} {algo:<5} {aux:<5} {her!s:<5} {rate:>8.1f}", flush=True)
                    by_agent.setdefault(algo, []).append([env, aux != "none", her, round(rate, 1)])
    from orchestrator.rules.costs import cpu_kind

    print("\nbenchmarks/results/rates.json's entry for this CPU kind (its \"kinds\" list):")
    print(json.dumps({"kind": cpu_kind(), "machine": machine(), "rates": by_agent}))


def main() -> None:
    from authors_rate import checkout

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2_000, help="timed training steps per measurement")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds (ratios are per round)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rates", action="store_true", help="auxrl's rates on every paper env (costs.py)")
    parser.add_argument("--variants", nargs="+", default=["none:fp32", "fsp:fp32", "none:bf16", "fsp:bf16",
                                                          "fsp:bf16+compile"],
                        help="auxrl variants AUX:PRECISION[+compile] measured against SB3 in every round")
    parser.add_argument("--authors-code", type=checkout, metavar="PATH",
                        help="a checkout of MoritzLange/NK_MA_Code: adds the authors' TD3/SAC (plain, + OFENet fsp) "
                             "to every round (benchmarks/authors_rate.py)")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if not args.one and args.steps < LOG_EVERY:
        parser.error(f"--steps: must be at least {LOG_EVERY} (auxrl's rate is taken over intervals of {LOG_EVERY} "
                     f"training steps), got {args.steps}")
    if args.one:
        print(run_one(json.loads(args.one)))
    elif args.rates:
        rates(args)
    else:
        ratios(args)


if __name__ == "__main__":
    main()
