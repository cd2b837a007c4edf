"""The orchestrator's own cost per trial, and how it grows with the grid: 100, 300, 1,000 trials.

Each size is one grid of cheap trials through the real path: ``orchestrator.driver.submit`` on a local
Ray started with more logical CPUs than the machine has cores (``--concurrent``, 32 by default, one
trial per logical CPU), the real Tune trainable (a ``Trial`` of Pendulum-v1 whose TD3 never updates:
``warmup_steps`` = ``steps``, so each trial is a random policy's curve, five evaluations and one
checkpoint), the real callback, recorder and outbox, and MLflow in a fresh SQLite file. While it runs,
a thread samples the driver's resident memory and every live grid's outbox backlog. Per size it prints:

- wall time, and wall per trial;
- the driver process's CPU (its user + system time: Tune's loop, the callback, MLflow writes, Ray's
  client threads), per trial;
- the writes the outbox delivered, per second of wall, and its longest backlog;
- the driver's peak resident memory;
- what reached the store: every trial run FINISHED, and the same number of metric points in each
  (nothing dropped), checked against the trial config;
- ``auxrl status`` on the finished store, as a user runs it (a fresh process), in seconds.

Growth is linear when the per-trial figures stay flat from the smallest size to the largest; the last
line gives their ratio (largest / smallest).

    .venv/bin/python benchmarks/orchestrator_scale.py                   # 100, 300, 1000 trials
    .venv/bin/python benchmarks/orchestrator_scale.py --trials 100 --concurrent 16
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator.grid_callback import live_grids  # noqa: E402
from workers.device import machine  # noqa: E402

STEPS, EVAL_EVERY = 200, 50
EVAL_METRICS = 2  # eval/return and eval/episode_length per evaluation (Pendulum reports no success)


def spec_text(name: str, trials: int, concurrent: int, storage: Path) -> str:
    return f"""\
name: {name}
grid: {{env: [Pendulum-v1], algo: [td3], aux: [none], seed: {list(range(trials))}}}
train: {{steps: {STEPS}, eval_every: {EVAL_EVERY}, eval_episodes: 1, warmup_steps: {STEPS}, log_every: {EVAL_EVERY},
        batch_size: 32}}
td3: {{hidden: [8]}}
resources: {{cpu: 1, memory: 0.2}}
execution: {{max_concurrent: {concurrent}, checkpoint_every: {STEPS}, storage_path: {storage}}}
"""


@dataclass
class Sample:
    rss: int = 0
    backlog: int = 0


def rss_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def sampler(stop: threading.Event, peak: Sample, delivered: list[int]) -> None:
    while not stop.wait(0.5):
        peak.rss = max(peak.rss, rss_bytes())
        for live in live_grids():
            outbox = live.recorder.outbox
            peak.backlog = max(peak.backlog, len(outbox), outbox.peak)
            delivered[0] = outbox.delivered


def store_counts(db: Path, grid: str) -> tuple[dict[str, int], list[int]]:
    """Trial runs by status, and the number of metric points of each finished trial run."""
    with sqlite3.connect(db) as con:
        runs = con.execute("select r.run_uuid, r.status from runs r join tags t on t.run_uuid = r.run_uuid "
                           "where t.key = 'auxrl.kind' and t.value = 'trial'").fetchall()
        statuses: dict[str, int] = {}
        for _, status in runs:
            statuses[status] = statuses.get(status, 0) + 1
        points = dict(con.execute("select run_uuid, count(*) from metrics group by run_uuid").fetchall())
    return statuses, [points.get(run, 0) for run, status in runs if status == "FINISHED"]


@dataclass
class Scale:
    trials: int
    concurrent: int
    wall_s: float
    driver_cpu_s: float
    writes: int
    peak_backlog: int
    peak_rss_mib: float
    finished: int
    statuses: dict
    points_min: int
    points_max: int
    evaluations_ok: bool
    status_s: float

    @property
    def wall_per_trial_ms(self) -> float:
        return 1000 * self.wall_s / self.trials

    @property
    def cpu_per_trial_ms(self) -> float:
        return 1000 * self.driver_cpu_s / self.trials

    @property
    def writes_per_s(self) -> float:
        return self.writes / self.wall_s


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def measure(trials: int, concurrent: int, work: Path) -> Scale:
    import ray

    from orchestrator.driver import submit
    from orchestrator.rules.spec import parse_spec

    name = f"scale{trials}"
    storage, db = work / "ray", work / "mlflow.db"
    uri = f"sqlite:///{db}"
    text = spec_text(name, trials, concurrent, storage)
    spec = parse_spec(text, f"{name}.yaml")
    ray.shutdown()  # the grid starts its own local Ray, with ``concurrent`` logical CPUs
    peak, delivered, stop = Sample(), [0], threading.Event()
    thread = threading.Thread(target=sampler, args=(stop, peak, delivered), daemon=True)
    thread.start()
    cpu0, start = cpu_seconds(), time.perf_counter()
    try:
        result = submit(spec, text, tracking_uri=uri, progress=False, ray_init_kwargs={"num_cpus": concurrent})
    finally:
        wall, cpu = time.perf_counter() - start, cpu_seconds() - cpu0
        stop.set()
        thread.join()
        ray.shutdown()
    statuses, points = store_counts(db, name)
    # Each finished run holds every evaluation (step 0 and every EVAL_EVERY) of both eval metrics, and
    # the same points as every other (the train/time records of a trial that never trains are none).
    with sqlite3.connect(db) as con:
        evals = con.execute("select run_uuid, count(*) from metrics where key = 'eval/return' group by run_uuid")
        evaluations_ok = {n for _, n in evals.fetchall()} == {STEPS // EVAL_EVERY + 1}
    began = time.perf_counter()
    subprocess.run([str(Path(sys.executable).with_name("auxrl")), "status", name, "--tracking-uri", uri],
                   check=True, capture_output=True, text=True, cwd=work)
    status_s = time.perf_counter() - began
    return Scale(trials=trials, concurrent=concurrent, wall_s=wall, driver_cpu_s=cpu, writes=delivered[0],
                 peak_backlog=peak.backlog, peak_rss_mib=peak.rss / 2**20, finished=result.finished,
                 statuses=statuses, points_min=min(points, default=0), points_max=max(points, default=0),
                 evaluations_ok=evaluations_ok, status_s=status_s)


def table(results: list[Scale]) -> str:
    lines = [machine(),
             f"grids of Pendulum-v1 trials ({STEPS} steps, no update, {STEPS // EVAL_EVERY + 1} evaluations, 1 "
             f"checkpoint each), local Ray with {results[0].concurrent} logical CPUs on {os.cpu_count()} cores, "
             "MLflow in SQLite",
             f"{'trials':>6} {'wall s':>8} {'ms/trial':>9} {'driver CPU s':>12} {'CPU ms/trial':>12} {'writes':>7} "
             f"{'writes/s':>9} {'backlog':>7} {'RSS MiB':>8} {'finished':>8} {'points/run':>10} {'status s':>8}"]
    for r in results:
        points = f"{r.points_min}" if r.points_min == r.points_max else f"{r.points_min}-{r.points_max}"
        lines.append(f"{r.trials:>6} {r.wall_s:>8.1f} {r.wall_per_trial_ms:>9.0f} {r.driver_cpu_s:>12.1f} "
                     f"{r.cpu_per_trial_ms:>12.0f} {r.writes:>7} {r.writes_per_s:>9.1f} {r.peak_backlog:>7} "
                     f"{r.peak_rss_mib:>8.0f} {r.finished:>4}/{r.trials:<4}{'' if r.evaluations_ok else '!'} "
                     f"{points:>10} {r.status_s:>8.2f}")
    if len(results) > 1:
        small, large = results[0], results[-1]
        lines.append(f"growth {small.trials} -> {large.trials} trials: wall per trial x "
                     f"{large.wall_per_trial_ms / small.wall_per_trial_ms:.2f}, driver CPU per trial x "
                     f"{large.cpu_per_trial_ms / small.cpu_per_trial_ms:.2f}, writes per trial x "
                     f"{(large.writes / large.trials) / (small.writes / small.trials):.2f} (1.00: linear)")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, nargs="+", default=[100, 300, 1000])
    parser.add_argument("--concurrent", type=int, default=32, help="trials at once (Ray's logical CPUs)")
    parser.add_argument("--json", type=Path, help="also write the figures to this file")
    parser.add_argument("--keep", type=Path, metavar="DIR",
                        help="keep each size's store and Ray storage under DIR/scaleN (to profile a reader on it)")
    args = parser.parse_args()
    results = []
    for trials in args.trials:
        kept = args.keep / f"scale{trials}" if args.keep else None
        if kept:
            kept.mkdir(parents=True, exist_ok=False)
        place = contextlib.nullcontext(kept) if kept else tempfile.TemporaryDirectory(prefix=f"auxrl-scale{trials}-")
        with place as work:
            results.append(measure(trials, args.concurrent, Path(work)))
        print(table(results[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
    print(table(results), flush=True)
    if args.json:
        args.json.write_text(json.dumps([asdict(r) for r in results], indent=1))


if __name__ == "__main__":
    main()
