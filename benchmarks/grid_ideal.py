"""A grid of many small trials against its ideal: the trials' own work, run alone, spread over the cores.

The grid is Pendulum-v1 x {td3, sac} x {none, rwp, fsp, fsdp} x ``--seeds`` seeds (30: 240 trials), each
trial ``--steps`` env steps with a short warm-up and a few one-episode evaluations, run by ``auxrl submit``
as a user runs it (a fresh process, local Ray, MLflow in a fresh SQLite file) with ``--cores`` trials at once.

- **alone**: ``--alone`` seeds of each cell built and run with ``workers.trial.Trial`` (no Ray, no MLflow, no
  checkpoint), in ``--cores`` plain processes side by side: what each trial has to compute, on a machine as
  busy as the grid keeps it. The ideal wall is the sum over the grid (each cell's median times its trials)
  divided by ``--cores``. The same seeds one after another in one process are printed beside it (an ideal
  that assumes the cores add up perfectly).
- **grid**: the wall of ``auxrl submit``, and where it goes, read back from the store's runs (each trial
  run's start and end): the start (launch to the first run: imports, Ray, the store, the parent run), each
  trial's run against its work alone (its actor's set-up, reports, the checkpoint at its end), the gaps
  between one trial's end and the next one's start on a core (Tune's scheduling, MLflow's run creation), and
  the end (the last run's end to the process's exit).

    .venv/bin/python benchmarks/grid_ideal.py                   # 240 trials
    .venv/bin/python benchmarks/grid_ideal.py --seeds 6         # 48 trials, to iterate
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator.rules.spec import parse_spec  # noqa: E402
from workers.device import machine  # noqa: E402
from workers.trial import Trial  # noqa: E402


def spec_text(seeds: int, steps: int, cores: int, storage: Path) -> str:
    warmup, every = steps // 3, steps // 3
    return f"""\
name: grid_ideal
grid: {{env: [Pendulum-v1], algo: [td3, sac], aux: [none, rwp, fsp, fsdp], seed: {list(range(seeds))}}}
train: {{steps: {steps}, eval_every: {every}, eval_episodes: 1, warmup_steps: {warmup}, log_every: {every}}}
resources: {{cpu: 1}}
execution: {{max_concurrent: {cores}, storage_path: {storage}}}
"""


def timed_trial(cfg) -> float:
    """Seconds to build and run one trial here (no Ray, no MLflow, no checkpoint)."""
    start = time.perf_counter()
    trial = Trial(cfg)
    trial.run(progress=False)
    trial.close()
    return time.perf_counter() - start


def alone(spec, per_cell: int, cores: int) -> tuple[dict[tuple, float], dict[tuple, float]]:
    """Median seconds of ``per_cell`` seeds of each cell, built and run alone: one after another in this
    process, and ``cores`` at once in plain processes (what the machine gives trials side by side, without
    an orchestrator: the ideal)."""
    by_cell: dict[tuple, list] = {}
    for cfg in spec.trials():
        by_cell.setdefault(cfg.cell, []).append(cfg)
    sample = [cfg for cfgs in by_cell.values() for cfg in cfgs[:per_cell]]
    timed_trial(sample[0])  # this process's first trial imports the agents: not timed
    one_by_one = [timed_trial(cfg) for cfg in sample]
    with ProcessPoolExecutor(cores, mp_context=multiprocessing.get_context("spawn")) as pool:
        list(pool.map(timed_trial, sample[:cores]))  # each process's first trial likewise
        side_by_side = list(pool.map(timed_trial, sample))
    out = []
    for times in (one_by_one, side_by_side):
        medians = {}
        for cell in by_cell:
            mine = [t for cfg, t in zip(sample, times, strict=True) if cfg.cell == cell]
            medians[cell] = statistics.median(mine)
        out.append(medians)
    for cell in by_cell:
        print(f"  alone {cell.algo} {cell.aux}: {out[0][cell]:.2f} s one by one, {out[1][cell]:.2f} s {cores} at once",
              file=sys.stderr, flush=True)
    return out[0], out[1]


def run_spans(db: Path) -> list[tuple[float, float]]:
    """(start, end) in seconds since the epoch of each trial run."""
    with sqlite3.connect(db) as con:
        rows = con.execute("select r.start_time, r.end_time from runs r join tags t on t.run_uuid = r.run_uuid "
                           "where t.key = 'auxrl.kind' and t.value = 'trial'").fetchall()
    return sorted((s / 1000, e / 1000) for s, e in rows if e)


CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def kind_of(pid: int, cmdline: str, driver: int) -> str:
    """Who a process's CPU counts for: the submitting driver, a trial's actor, Ray's own processes, or the rest
    of the machine."""
    if pid == driver:
        return "driver (auxrl submit)"
    if cmdline.startswith("ray::") and not cmdline.startswith(("ray::IDLE", "ray::DashboardAgent",
                                                                  "ray::RuntimeEnvAgent")):
        return "trial actors (ray::...)"
    if cmdline.startswith("ray::") or "raylet" in cmdline or "gcs_server" in cmdline or "/ray/" in cmdline:
        return "Ray's own (raylet, GCS, agents, idle workers)"
    return "the rest of the machine"


class CpuSampler(threading.Thread):
    """Every process's CPU seconds while the grid runs, read from /proc twice a second (a process's last reading
    before it exits counts), and the machine's idle seconds."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.driver = -1
        self.stop = threading.Event()
        self.cpu: dict[int, tuple[str, float]] = {}
        self._read()
        self.baseline = dict(self.cpu)  # processes running before the grid count as the rest of the machine
        self.first_idle = self.last_idle

    @staticmethod
    def _idle() -> float:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
        return (int(fields[3]) + int(fields[4])) / CLOCK_TICKS  # idle + iowait, all CPUs

    def _read(self) -> None:
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                stat = (entry / "stat").read_text()
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            self.cpu[int(entry.name)] = (cmdline, (int(fields[11]) + int(fields[12])) / CLOCK_TICKS)
        self.last_idle = self._idle()

    def run(self) -> None:
        while not self.stop.wait(0.5):
            self._read()

    def by_kind(self) -> dict[str, dict[str, float]]:
        """CPU seconds by kind, then by command line within it."""
        out: dict[str, dict[str, float]] = {}
        for pid, (cmdline, seconds) in self.cpu.items():
            before = self.baseline.get(pid)
            if before and before[0] == cmdline:
                spent, kind = seconds - before[1], "the rest of the machine"
            else:
                spent, kind = seconds, kind_of(pid, cmdline, self.driver)
            mine = out.setdefault(kind, {})
            mine[cmdline[:60]] = mine.get(cmdline[:60], 0.0) + spent
        return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=30, help="seeds per cell (8 cells)")
    parser.add_argument("--steps", type=int, default=600, help="env steps per trial")
    parser.add_argument("--cores", type=int, default=os.cpu_count(), help="trials at once")
    parser.add_argument("--alone", type=int, default=3, help="seeds of each cell timed alone")
    args = parser.parse_args()
    print(machine(), flush=True)
    with tempfile.TemporaryDirectory(prefix="auxrl-grid-ideal-") as tmp:
        work = Path(tmp)
        text = spec_text(args.seeds, args.steps, args.cores, work / "ray")
        (work / "grid_ideal.yaml").write_text(text)
        spec = parse_spec(text, "grid_ideal.yaml")
        trials = spec.trials()
        sequential, before = alone(spec, args.alone, args.cores)
        sequential_ideal = sum(sequential[cfg.cell] for cfg in trials) / args.cores
        sampler = CpuSampler()
        sampler.start()
        launched = time.time()
        grid = subprocess.Popen([str(Path(sys.executable).with_name("auxrl")), "submit", "grid_ideal.yaml",
                                 "--no-progress", "--tracking-uri", f"sqlite:///{work}/mlflow.db"], cwd=work,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        sampler.driver = grid.pid
        if grid.wait():
            raise SystemExit(f"auxrl submit exited {grid.returncode}")
        ended = time.time()
        sampler.stop.set()
        sampler.join()
        spans = run_spans(work / "mlflow.db")
        # Timed again after the grid: this VM's speed drifts by 10-15% over minutes, and the ideal is the mean.
        _, after = alone(spec, args.alone, args.cores)
        medians = {cell: (before[cell] + after[cell]) / 2 for cell in before}
        work_s = sum(medians[cfg.cell] for cfg in trials)
        ideal = work_s / args.cores
        drift = sum(after[cfg.cell] for cfg in trials) / sum(before[cfg.cell] for cfg in trials)
    wall = ended - launched
    first, last = spans[0][0], max(e for _, e in spans)
    in_runs = sum(e - s for s, e in spans)
    mean_alone = work_s / len(trials)
    gaps = (last - first) * args.cores - in_runs
    print(f"grid: {len(trials)} trials of Pendulum-v1 ({args.steps} steps; td3, sac x none, rwp, fsp, fsdp), "
          f"{args.cores} at once on {os.cpu_count()} logical CPUs; {len(spans)} runs ended")
    print(f"{'':38}{'s':>9}{'per trial s':>13}{'x ideal':>9}")
    print(f"the work alone, {args.cores} at once, after the grid against before it: x {drift:.3f} (the ideal is their "
          "mean)")
    label = f"ideal: work alone, {args.cores} at once / cores"
    print(f"{label:38}{ideal:>9.1f}{mean_alone:>13.3f}{1:>9.3f}")
    print(f"{'  (work alone, one by one / cores)':38}{sequential_ideal:>9.1f}"
          f"{sequential_ideal * args.cores / len(trials):>13.3f}{sequential_ideal / ideal:>9.3f}")
    print(f"{'auxrl submit wall':38}{wall:>9.1f}{wall * args.cores / len(trials):>13.3f}{wall / ideal:>9.3f}")
    print("where the wall goes beyond the ideal:")
    rows = [("start (launch to the first run)", first - launched, None),
            ("runs beyond their work alone", (in_runs - work_s) / args.cores, (in_runs - work_s) / len(trials)),
            ("gaps between runs on a core", gaps / args.cores, gaps / len(trials)),
            ("end (the last run's end to exit)", ended - last, None)]
    for name, seconds, per_trial in rows:
        per = f"{per_trial:>13.3f}" if per_trial is not None else f"{'':>13}"
        print(f"  {name:36}{seconds:>9.1f}{per}{seconds / ideal:>9.3f}")
    print(f"CPU seconds while the grid ran ({wall * os.cpu_count():.1f} CPU s of wall; the trials' work alone "
          f"{work_s:.1f}):")
    for kind, commands in sorted(sampler.by_kind().items(), key=lambda item: -sum(item[1].values())):
        seconds = sum(commands.values())
        print(f"  {kind:46}{seconds:>9.1f}{seconds / len(trials):>13.3f}")
        for command, spent in sorted(commands.items(), key=lambda item: -item[1])[:4]:
            print(f"    {command:60}{spent:>9.1f}")
    print(f"  {'idle':46}{sampler.last_idle - sampler.first_idle:>9.1f}")


if __name__ == "__main__":
    main()
