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
    proc = subprocess.Popen([sys.executable, "-m", "commands", "run", *args], cwd=tmp_path, env=env,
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


FLAKY = "tests.envs.faulty:BlowsUpWhileFlagged-v0"
EXPLODES = "tests.envs.faulty:Explodes-v0"


def test_failed_trials_are_retried_by_what_status_advises_and_an_unreadable_checkpoint_is_skipped(
        tmp_path, local_ray, caplog):
    from dashboards.status import grid_status, render
    from orchestrator.driver import submit
    from orchestrator.rules.spec import load_spec
    from orchestrator.tracking.readback import load_experiment
    from tests.test_grid import spec_text, steps_of

    flag = tmp_path / "still-broken"
    flag.touch()
    overrides = f"overrides: {{'{FLAKY}': {{env_kwargs: {{flag: '{flag}', fail_at: 1500}}}}}}\n"
    text = spec_text("retry", envs=f"['{FLAKY}', '{EXPLODES}']", algos="[td3]", aux="[none]", seeds="[0]", steps=600,
                     eval_every=100, extra=overrides)
    path = tmp_path / "spec.yaml"
    path.write_text(text + f"execution: {{storage_path: {tmp_path / 'ray'}, max_failures: 0, checkpoint_every: 100}}\n")
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    spec = load_spec(path)
    first = submit(spec, path.read_text(), tracking_uri=uri, progress=False)
    assert (first.finished, first.failed, first.diverged) == (0, 2, 1)
    advice = render(grid_status(load_experiment("retry", tracking_uri=uri)))
    assert "1 failed: auxrl submit SPEC --resume retries them from their last checkpoints" in advice
    assert "1 diverged, not retried" in advice

    # The cause is fixed; the newest checkpoint of the failed trial is corrupt.
    flag.unlink()
    trial_dir = next(d for d in (tmp_path / "ray" / "retry").iterdir() if (d / "error.txt").exists())
    newest, older = sorted(trial_dir.glob("checkpoint_*"))[-1], sorted(trial_dir.glob("checkpoint_*"))[-2]
    (newest / "checkpoint.pt").write_bytes(b"not a checkpoint")
    caplog.set_level("INFO", logger="auxrl")
    again = submit(spec, path.read_text(), tracking_uri=uri, resume=True, progress=False)
    assert not again.already_finished
    assert (again.finished, again.failed, again.diverged) == (1, 1, 1)  # the diverged one is not run again
    lines = [r.getMessage() for r in caplog.records if r.name == "auxrl"]
    assert any(f"{newest.name} unreadable (" in line and f"resuming from {older.name}" in line for line in lines), lines

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("retry")
    kids = {r.data.tags["env"]: r for r in client.search_runs([exp.experiment_id])
            if r.data.tags.get("auxrl.kind") == "trial"}
    assert len(kids) == 2
    retried = kids[FLAKY]
    assert retried.info.status == "FINISHED" and "failure_reason" not in retried.data.tags
    assert steps_of(client, retried) == list(range(0, 601, 100))  # whole, each step once
    assert kids[EXPLODES].info.status == "FAILED" and "auxrl.diverged_at" in kids[EXPLODES].data.tags
    advice = render(grid_status(load_experiment("retry", tracking_uri=uri)))
    assert "failed: auxrl submit" not in advice and "1 diverged, not retried" in advice

    # Only the diverged trial is left: nothing to run, as status says.
    done = submit(spec, path.read_text(), tracking_uri=uri, resume=True, progress=False)
    assert done.already_finished and (done.finished, done.failed) == (1, 1)


def _running(pid: int) -> bool:
    """Alive and not a zombie (PID 1 here may not reap what it inherits)."""
    try:
        return "\nState:\tZ" not in Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False


def test_resume_after_a_driver_sigkill_prints_no_traceback_and_stops_what_the_killed_ray_left(tmp_path):
    from orchestrator.ray_runtime import strays
    from tests.test_grid import children, spec_text, steps_of

    text = spec_text("killed", algos="[td3]", aux="[none, fsp]", seeds="[0]", steps=900, eval_every=150)
    path = tmp_path / "spec.yaml"
    path.write_text(text + f"execution: {{storage_path: {tmp_path / 'ray'}, checkpoint_every: 150}}\n"
                           "resources: {cpu: 1}\n")
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "commands", "submit", str(path), "--no-progress"]
    driver = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_for(lambda: any((tmp_path / "ray" / "killed").glob("*/checkpoint_000002")) or driver.poll() is not None,
             what="a trial's third checkpoint")
    driver.send_signal(signal.SIGKILL)
    driver.wait(timeout=30)
    assert driver.returncode == -signal.SIGKILL
    time.sleep(2)  # Ray's own processes notice the driver's death
    left = [s for s in strays() if s.driver_pid == driver.pid]

    resumed = subprocess.run([*cmd, "--resume"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "Traceback" not in resumed.stderr, resumed.stderr[-3000:]
    if left:  # what the killed Ray left is stopped, and said in one line
        assert f"when its driver (pid {driver.pid}) was killed" in resumed.stderr
    assert not [s.pid for s in left if _running(s.pid)]
    assert not [s for s in strays() if s.driver_pid == driver.pid]

    client = MlflowClient(tracking_uri=uri)
    parents, kids = children(client, "killed")
    assert len(parents) == 1 and len(kids) == 2
    for run in kids:
        assert run.info.status == "FINISHED"
        assert steps_of(client, run) == list(range(0, 901, 150))
