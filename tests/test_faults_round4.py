"""Faults, round 4 (issue 35), with real processes and signals, a real local Ray and a real MLflow store:
every signal that ends a run ends its MLflow runs KILLED with a resume hint (SIGTERM to ``auxrl run``,
SIGINT to ``auxrl submit``, whose grid then resumes to FINISHED), and one grid has one driver at a time."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

from tests.test_bad_input_round4 import small_disk
from tests.test_cli import SMALL
from tests.test_faults import ROOT, runs_of, wait_for
from tests.test_grid import spec_text


def test_sigterm_ends_auxrl_run_as_ctrl_c_does_with_its_run_killed_and_a_resume_hint(tmp_path):
    uri = f"sqlite:///{tmp_path}/store.db"
    ckpt = tmp_path / "ckpt"
    args = [*SMALL, "--steps", "3000", "--batch-size", "32", "--checkpoint-dir", str(ckpt), "--checkpoint-every",
            "300", "--tracking-uri", uri, "--experiment", "term", "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "commands", "run", *args], cwd=tmp_path, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (ckpt / "checkpoint.pt").exists() or proc.poll() is not None, what="the first checkpoint")
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert f"ended by SIGTERM (resume with --resume --checkpoint-dir {ckpt})" in err and "Traceback" not in err
    _, (run,) = runs_of(uri, "term")
    assert run.info.status == "KILLED"
    assert run.data.tags["failure_reason"] == f"ended by SIGTERM: resume with --resume --checkpoint-dir {ckpt}"


def _grid(tmp_path, name: str):
    text = spec_text(name, algos="[td3]", aux="[none, fsp]", seeds="[0]", steps=1500, eval_every=150)
    path = tmp_path / "spec.yaml"
    path.write_text(text + f"execution: {{storage_path: {tmp_path / 'ray'}, checkpoint_every: 150}}\n"
                           "resources: {cpu: 1}\n")
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "PYTHONPATH": str(ROOT)}
    return [sys.executable, "-m", "commands", "submit", str(path), "--no-progress"], env, uri


def test_ctrl_c_to_auxrl_submit_leaves_no_run_running_and_the_grid_resumes(tmp_path):
    cmd, env, uri = _grid(tmp_path, "stopped")
    driver = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: any((tmp_path / "ray" / "stopped").glob("*/checkpoint_000001")) or driver.poll() is not None,
             what="a trial's second checkpoint")
    driver.send_signal(signal.SIGINT)
    err = driver.communicate(timeout=300)[1]
    assert driver.returncode == 130, err[-2000:]
    _, runs = runs_of(uri, "stopped")
    assert runs and "RUNNING" not in {r.info.status for r in runs}, [(r.info.run_name, r.info.status) for r in runs]
    killed = [r for r in runs if r.info.status == "KILLED"]
    assert killed and all("auxrl submit SPEC --resume" in r.data.tags.get("failure_reason", "") for r in killed)

    resumed = subprocess.run([*cmd, "--resume"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    _, runs = runs_of(uri, "stopped")
    assert {r.info.status for r in runs} == {"FINISHED"}
    assert not [r.info.run_name for r in runs if "failure_reason" in r.data.tags]


def test_a_second_driver_of_one_grid_is_refused_while_the_first_runs(tmp_path):
    cmd, env, _ = _grid(tmp_path, "once")
    first = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lock = tmp_path / "ray" / ".once.driver.lock"
    try:
        # Once the first has written its Tune state too: the second is told the grid is being run, not that
        # it "already exists" (which would send the user to --resume a grid that is running).
        wait_for(lambda: (lock.exists() and lock.read_text().startswith("pid")
                          and (tmp_path / "ray" / "once" / "tuner.pkl").exists()) or first.poll() is not None,
                 what="the first driver's lock and Tune state")
        second = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
        assert second.returncode == 2, second.stderr
        line = second.stderr.strip().splitlines()[-1]
        assert f"grid 'once' is being run by another auxrl submit (pid {first.pid} on " in line, line
    finally:
        first.send_signal(signal.SIGINT)
        first.wait(timeout=300)


def test_a_full_checkpoint_disk_is_named_as_such(tmp_path):
    with small_disk(tmp_path / "disk", "256k") as disk:
        done = subprocess.run([sys.executable, "-m", "commands", "run", *SMALL, "--steps", "1200", "--checkpoint-dir",
                               str(disk / "ckpt"), "--checkpoint-every", "300", "--no-progress", "--tracking-uri",
                               f"sqlite:///{tmp_path}/store.db", "--experiment", "full"], cwd=tmp_path,
                              env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=600)
    assert done.returncode == 1, done.stderr[-2000:]
    assert "no space left on its disk" in done.stderr and "enforce fail" not in done.stderr, done.stderr[-2000:]
    _, (run,) = runs_of(f"sqlite:///{tmp_path}/store.db", "full")
    assert run.info.status == "FAILED" and "no space left" in run.data.tags["failure_reason"]


def test_a_corrupt_replay_segment_is_the_file_named_on_resume(tmp_path):
    ckpt = tmp_path / "ckpt"
    args = [*SMALL, "--steps", "1200", "--batch-size", "32", "--checkpoint-dir", str(ckpt), "--checkpoint-every",
            "300", "--tracking-uri", f"sqlite:///{tmp_path}/store.db", "--experiment", "seg", "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "commands", "run", *args], cwd=tmp_path, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_for(lambda: (ckpt / "checkpoint.pt").exists() or proc.poll() is not None, what="the first checkpoint")
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    (segment,) = sorted((ckpt / "replay").glob("seg_*.pt"))[:1]
    segment.write_bytes(segment.read_bytes()[: segment.stat().st_size // 2])  # torn
    done = subprocess.run([sys.executable, "-m", "commands", "run", *args, "--resume"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr[-2000:]
    line = done.stderr.strip().splitlines()[-1]
    assert f"replay segment {segment} is unreadable" in line and f"the checkpoint {ckpt / 'checkpoint.pt'} needs it" \
        in line, line
