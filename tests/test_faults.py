"""Faults with real processes: a SIGKILLed ``auxrl run`` or driver, an unreadable checkpoint, failed
trials retried by the command ``auxrl status`` names. Real Ray, a real MLflow SQLite store, real signals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from mlflow.tracking import MlflowClient

from tests.test_cli import SMALL, auxrl

ROOT = Path(__file__).resolve().parents[1]


def wait_for(predicate, timeout: float = 300, what: str = "the condition") -> None:
    deadline = time.time() + timeout
    while not predicate():
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.2)


def runs_of(uri: str, experiment: str):
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    return client, client.search_runs([exp.experiment_id]) if exp else []


def test_killed_run_resumes_into_the_same_mlflow_run_with_the_whole_curve(tmp_path):
    uri = f"sqlite:///{tmp_path}/store.db"
    ckpt = tmp_path / "ckpt"
    args = [*SMALL, "--steps", "1200", "--batch-size", "32", "--checkpoint-dir", str(ckpt), "--checkpoint-every",
            "300", "--tracking-uri", uri, "--experiment", "faults"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "run", *args], cwd=tmp_path, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (ckpt / "checkpoint.pt").exists() or proc.poll() is not None, what="the first checkpoint")
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
    client, runs = runs_of(uri, "faults")
    assert len(runs) == 1 and runs[0].info.status == "RUNNING"  # what the kill left
    run_id = runs[0].info.run_id

    # The same command again refuses in one line and starts nothing.
    again = auxrl("run", *args, cwd=tmp_path)
    assert again.returncode == 2 and "Traceback" not in again.stderr
    line = again.stderr.strip().splitlines()[-1]
    assert f"--checkpoint-dir {ckpt} holds a checkpoint at step " in line
    assert f"--resume to continue, or remove {ckpt} to start afresh" in line
    assert len(runs_of(uri, "faults")[1]) == 1

    # Another store than the run's: refused in one line, naming the run's store.
    elsewhere = f"sqlite:///{tmp_path}/elsewhere.db"
    moved = auxrl("run", *args, "--resume", "--tracking-uri", elsewhere, cwd=tmp_path)
    assert moved.returncode == 2 and "Traceback" not in moved.stderr
    assert f"is recorded in {uri}, not {elsewhere}: resume with --tracking-uri {uri}" in moved.stderr
    assert not (tmp_path / "elsewhere.db").exists()

    resumed = auxrl("run", *args, "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"continuing MLflow run {run_id}" in resumed.stderr
    client, runs = runs_of(uri, "faults")
    assert [r.info.run_id for r in runs] == [run_id]
    assert runs[0].info.status == "FINISHED"
    steps = [m.step for m in client.get_metric_history(run_id, "eval/return")]
    assert sorted(steps) == list(range(0, 1201, 150))  # the whole curve, each step once
    train = [m.step for m in client.get_metric_history(run_id, "train/critic_loss")]
    assert sorted(train) == list(range(100, 1201, 100))
