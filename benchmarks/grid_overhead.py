"""Scheduling overhead of ``auxrl submit`` against the same trials run one after another.

Runs the smoke grid (experiments/smoke.yaml) three ways, each with a fresh MLflow store and
Tune storage: every trial with ``auxrl run`` in sequence; ``auxrl submit --max-concurrent 1``;
``auxrl submit --max-concurrent 2``. Prints wall times, the overhead ratio (target <= 1.15)
and the speed-up at concurrency 2 on 2 cores (target >= 1.7). Wall times include each
process's start (imports, Ray start-up, MLflow schema creation): that is what a user waits for.

    .venv/bin/python benchmarks/grid_overhead.py [--spec experiments/smoke.yaml]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator.rules.spec import load_spec  # noqa: E402
from workers.device import machine  # noqa: E402


def timed(cmd: list[str], cwd: Path) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, cwd=cwd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--spec", default=str(ROOT / "experiments" / "smoke.yaml"))
    args = parser.parse_args()
    print(machine(), flush=True)
    spec = load_spec(args.spec)
    auxrl = [sys.executable, "-m", "commands"]

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        seq_dir = work / "sequential"
        seq_dir.mkdir()
        sequential = 0.0
        for cfg in spec.trials():
            cmd = [*auxrl, "run", "--env", cfg.env, "--algo", cfg.algo, "--aux", cfg.aux, "--seed", str(cfg.seed),
                   "--steps", str(cfg.steps), "--eval-every", str(cfg.eval_every), "--eval-episodes",
                   str(cfg.eval_episodes), "--warmup-steps", str(cfg.warmup), "--log-every", str(cfg.log_every),
                   "--no-progress", "--tracking-uri", f"sqlite:///{seq_dir}/mlflow.db"]
            sequential += timed(cmd, seq_dir)

        walls = {}
        for concurrency in (1, 2):
            run_dir = work / f"submit{concurrency}"
            run_dir.mkdir()
            data = yaml.safe_load(Path(args.spec).read_text())
            data.setdefault("execution", {})["storage_path"] = str(run_dir / "ray")
            spec_path = run_dir / "spec.yaml"
            spec_path.write_text(yaml.safe_dump(data))
            walls[concurrency] = timed([*auxrl, "submit", str(spec_path), "--max-concurrent", str(concurrency),
                                        "--no-progress", "--tracking-uri", f"sqlite:///{run_dir}/mlflow.db"], run_dir)

    n = len(spec.trials())
    print(f"\n{spec.name}: {n} trials, {sum(c.steps for c in spec.trials())} env steps in all")
    print(f"{'mode':<32} {'wall s':>8}")
    print(f"{'auxrl run, one after another':<32} {sequential:>8.1f}")
    print(f"{'auxrl submit, concurrency 1':<32} {walls[1]:>8.1f}")
    print(f"{'auxrl submit, concurrency 2':<32} {walls[2]:>8.1f}")
    print(f"\noverhead ratio (submit c=1 / sequential): {walls[1] / sequential:.2f}  (target <= 1.15)")
    print(f"speed-up (sequential / submit c=2):        {sequential / walls[2]:.2f}  (target >= 1.7)")


if __name__ == "__main__":
    main()
