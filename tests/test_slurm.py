"""examples/slurm/auxrl-shards.sbatch on a real Slurm (tests/slurm.py) and a real ``mlflow server``: a tiny grid as a
three-task ``sbatch --array``, each task a shard on its own local Ray, two at once on this machine's two cores.

Shard 1 is stopped mid-grid as Slurm stops a job at its time limit's warning (``--signal=B:TERM``: SIGTERM to the
batch shell only, which forwards it to auxrl): its task ends FAILED, its running trial KILLED. The same array
submitted behind it (``--dependency=afterany``) resumes that shard and finishes the grid: every array task
COMPLETED, one FINISHED run per trial, three grid parent runs (one per shard, one spec digest), ``auxrl status``
with nothing pending. Submitted a third time, it records nothing. Skipped, with the reason, where Slurm cannot
start (tests/slurm.py's NoSlurm).
"""

from __future__ import annotations

import re
import subprocess
import time
from collections import Counter
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from orchestrator.rules.spec import load_spec
from tests.servers import MlflowServer
from tests.slurm import Cluster, slurm_fixture  # noqa: F401 (the fixture "cluster")
from workers.records import KIND_TAG, SHARD_TAG, SPEC_DIGEST_TAG, TRIAL_KEY_TAG, Kind

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "examples" / "slurm" / "auxrl-shards.sbatch"
GRID = "slurm_shards"
SPEC = f"""\
name: {GRID}
grid: {{env: [Pendulum-v1], algo: [td3], aux: [none, fsp], seed: [0, 1, 2]}}
train: {{steps: 1000, eval_every: 500, eval_episodes: 2, warmup_steps: 300, log_every: 250}}
resources: {{cpu: 1, gpu: 0}}
execution: {{max_concurrent: 1, max_failures: 1}}
"""
SHARDS = 3


def trial_runs(client: MlflowClient, experiment_id: str) -> list:
    return client.search_runs([experiment_id], f"tags.`{KIND_TAG}` = '{Kind.TRIAL}'", max_results=1000)


def wait_for(what: str, check, timeout: float, cluster: Cluster):
    deadline = time.monotonic() + timeout
    while not (found := check()):
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not after {timeout:g} s\n" + cluster.run("squeue", check=False).stdout)
        time.sleep(1)
    return found


def check_states(cluster: Cluster, job: str, expected: dict[str, str], logs: Path) -> None:
    """The array's tasks ended as ``expected`` (task id -> state); else the states and each task's log's tail."""
    states = cluster.wait(job, timeout=300)
    if states != expected:
        tails = "\n".join(f"--- {log.name}\n" + "\n".join(log.read_text(errors="replace").splitlines()[-8:])
                          for log in sorted(logs.glob(f"{job}_*.out")))
        raise AssertionError(f"job {job}: {states}, expected {expected}\n{tails}")


def exit_code(cluster: Cluster, job: str, task: str) -> int:
    line = cluster.run("scontrol", "-o", "show", "job", f"{job}_{task}").stdout
    return int(re.search(r"\bExitCode=(\d+):", line).group(1))


@pytest.mark.timeout(600)
def test_a_job_array_runs_the_grid_in_shards_resumes_a_stopped_one_and_records_nothing_twice(cluster, tmp_path):
    spec_path, work, logs = tmp_path / "spec.yaml", tmp_path / "work", tmp_path / "logs"
    spec_path.write_text(SPEC)
    for folder in (work, logs, tmp_path / "mlflow"):
        folder.mkdir()
    storage = tmp_path / "shared" / "ray_results"
    spec = load_spec(spec_path, check_envs=False)
    keys = {cfg.key for cfg in spec.trials()}
    completed = {str(k): "COMPLETED" for k in range(1, SHARDS + 1)}
    with MlflowServer(tmp_path / "mlflow") as server:
        cluster.env |= {"SPEC": str(spec_path), "MLFLOW_TRACKING_URI": server.uri, "AUXRL_STORAGE_PATH": str(storage)}
        client = MlflowClient(server.uri)

        def submit(*extra: str) -> str:
            return cluster.sbatch(RECIPE, f"--array=1-{SHARDS}", "--cpus-per-task=1", f"--chdir={work}",
                                  f"--output={logs}/%A_%a.out", *extra)

        started = time.monotonic()
        first = submit()
        again = submit(f"--dependency=afterany:{first}")  # queued behind the first, as after a time limit

        def shard_one_midway() -> bool:
            if not cluster.run("squeue", "-h", "-j", f"{first}_1", check=False).stdout.strip():
                log = logs / f"{first}_1.out"
                raise AssertionError(f"task {first}_1 ended before it was stopped:\n"
                                     + (log.read_text(errors="replace")[-2000:] if log.exists() else "no log"))
            found = client.get_experiment_by_name(GRID)
            runs = [] if found is None else [r for r in trial_runs(client, found.experiment_id)
                                             if r.data.tags.get(SHARD_TAG) == f"1/{SHARDS}"]
            statuses = Counter(r.info.status for r in runs)
            return statuses["FINISHED"] >= 1 and statuses["RUNNING"] >= 1
        wait_for("shard 1 with one trial finished and one running", shard_one_midway, 300, cluster)
        assert (storage / f"{GRID}.shard-1-of-{SHARDS}" / "tuner.pkl").exists()
        cluster.run("scancel", "--batch", "--signal=TERM", f"{first}_1")  # what --signal=B:TERM@120 sends

        check_states(cluster, first, {"1": "FAILED", "2": "COMPLETED", "3": "COMPLETED"}, logs)
        assert exit_code(cluster, first, "1") in (130, 143)
        experiment = client.get_experiment_by_name(GRID).experiment_id
        killed = [r for r in trial_runs(client, experiment) if r.info.status == "KILLED"]
        assert len(killed) == 1 and killed[0].data.tags[SHARD_TAG] == f"1/{SHARDS}"

        check_states(cluster, again, completed, logs)
        assert "--resume" in (logs / f"{again}_1.out").read_text().splitlines()[0]
        elapsed = time.monotonic() - started

        runs = trial_runs(client, experiment)
        finished = Counter(r.data.tags[TRIAL_KEY_TAG] for r in runs if r.info.status == "FINISHED")
        assert finished == dict.fromkeys(keys, 1), finished
        assert len(runs) == len(keys), [(r.data.tags[TRIAL_KEY_TAG], r.info.status) for r in runs]
        parents = client.search_runs([experiment], f"tags.`{KIND_TAG}` = '{Kind.GRID}'")
        assert sorted(p.data.tags[SHARD_TAG] for p in parents) == [f"{k}/{SHARDS}" for k in range(1, SHARDS + 1)]
        assert len({p.data.tags[SPEC_DIGEST_TAG] for p in parents}) == 1
        status = subprocess.run([str(ROOT / ".venv" / "bin" / "auxrl"), "status", GRID, "--tracking-uri", server.uri],
                                capture_output=True, text=True, timeout=120)
        assert status.returncode == 0, status.stderr
        totals = re.search(r"(\d+) finished, (\d+) running, (\d+) failed, (\d+) stopped, (\d+) diverged, (\d+) pending",
                           status.stdout)
        assert totals, status.stdout
        assert (int(totals[1]), int(totals[4]), int(totals[6])) == (len(keys), 0, 0), status.stdout

        third = submit()
        check_states(cluster, third, completed, logs)
        after = client.search_runs([experiment], "", max_results=1000)
        assert len(after) == len(runs) + len(parents)
        assert sorted((r.info.run_id, r.info.status) for r in after) == \
            sorted((r.info.run_id, r.info.status) for r in [*runs, *parents])
        print(f"\n{len(keys)} trials in {SHARDS} shards, stopped and resumed: {elapsed:.0f} s; "
              f"{len(runs)} trial runs and {len(parents)} grid runs; the third array recorded nothing "
              f"({time.monotonic() - started - elapsed:.0f} s)")
