"""scripts/long-grid, for real: a grid started in the background from a clean worktree of one commit, killed
hard after its first checkpoint, resumed, finished; one run per trial, each evaluation once, the commit on
its run; then its state lost in part, as a replaced machine loses it, and the grid run again from step 0.
Slow (the worktree installs its own .venv: minutes), so not in CI's default run."""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SPEC = """\
name: lg_tiny
grid: {env: [Pendulum-v1], algo: [td3], aux: [fsp], seed: [0]}
train: {steps: 4000, eval_every: 500, warmup_steps: 200, log_every: 250}
execution: {max_concurrent: 1, checkpoint_every: 500}
"""

pytestmark = pytest.mark.slow


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True).stdout.strip()


def _long_grid(repo: Path, runs: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    env = {**os.environ, "AUXRL_RUNS": str(runs), "AUXRL_NICE": "0"}
    out = subprocess.run([str(repo / "scripts" / "long-grid"), *args], cwd=repo, env=env, capture_output=True,
                         text=True, timeout=900)
    if check and out.returncode != 0:
        raise AssertionError(f"long-grid {' '.join(args)}: {out.returncode}\n{out.stdout}\n{out.stderr}")
    return out


def _wait(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(2)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_long_grid_survives_a_killed_driver_and_stays_one_run_per_trial_on_one_commit(tmp_path):
    repo, runs = tmp_path / "repo", tmp_path / "runs"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(repo)], check=True)
    (repo / "experiments" / "lg_tiny.yaml").write_text(SPEC)
    refused = _long_grid(repo, runs, "start", "experiments/lg_tiny.yaml", check=False)
    assert refused.returncode == 2 and "commit the spec first" in refused.stderr
    _git(repo, "add", "experiments/lg_tiny.yaml")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "tiny long grid")
    commit = _git(repo, "rev-parse", "HEAD")

    started = _long_grid(repo, runs, "start", "experiments/lg_tiny.yaml")
    grid = runs / f"lg_tiny-{commit[:7]}"
    assert "started (pid" in started.stdout and grid.is_dir()
    assert _git(grid, "rev-parse", "HEAD") == commit
    assert _git(grid, "status", "--porcelain", "--untracked-files=no") == ""
    pid = int((grid / ".long-grid.pid").read_text())
    assert "RUNNING" in _long_grid(repo, runs, "status", "lg_tiny").stdout

    trial_dir = grid / "state" / "ray_results" / "lg_tiny"
    _wait(lambda: any(trial_dir.glob("*/checkpoint_000001")), 600, "the trial's second checkpoint")
    os.killpg(pid, signal.SIGKILL)  # the driver's whole session: driver, raylet, the trial's worker
    _wait(lambda: "NOT RUNNING" in _long_grid(repo, runs, "status", "lg_tiny").stdout, 60, "the driver to be gone")
    subprocess.run(["pkill", "-9", "-f", str(grid)], check=False)  # any Ray process that outlived its group

    (grid / "README.md").write_text("changed\n")
    dirty = _long_grid(repo, runs, "resume", "lg_tiny", check=False)
    assert dirty.returncode == 2 and "changes to tracked files" in dirty.stderr
    _git(grid, "checkout", "README.md")

    # A corrupt state: the resumed driver stops at once, and the resume and status say so with its error,
    # instead of "started" and "resume finishes it" (issue 47). The state put back, it resumes as before.
    tuner = grid / "state" / "ray_results" / "lg_tiny" / "tuner.pkl"
    good = tuner.read_bytes()
    tuner.write_bytes(b"not a pickle of Tune's")
    corrupt = _long_grid(repo, runs, "resume", "lg_tiny", check=False)
    assert corrupt.returncode == 1 and "stopped at once: " in corrupt.stderr, corrupt.stdout + corrupt.stderr
    stopped = _long_grid(repo, runs, "status", "lg_tiny").stdout
    assert "STOPPED BY AN ERROR" in stopped and "resume finishes it" not in stopped, stopped
    tuner.write_bytes(good)

    assert "started (pid" in _long_grid(repo, runs, "resume", str(grid)).stdout
    _wait(lambda: any(trial_dir.glob("*/checkpoint_00000[2-9]")), 600, "the resumed trial's next checkpoint")
    # Paused for a benchmark beside it: every process of the driver's session stopped, then going on.
    pid = int((grid / ".long-grid.pid").read_text())
    assert "paused" in _long_grid(repo, runs, "pause", "lg_tiny").stdout
    assert "PAUSED" in _long_grid(repo, runs, "status", "lg_tiny").stdout.splitlines()[0]
    session = [line.split() for line in subprocess.run(["ps", "-eo", "sid=,stat="], capture_output=True,
                                                        text=True, check=True).stdout.splitlines()]
    states = [stat for sid, stat in session if int(sid) == pid]
    assert len(states) > 3 and all(stat.startswith("T") for stat in states), states  # the trial's worker too
    time.sleep(5)
    assert "continued" in _long_grid(repo, runs, "continue", "lg_tiny").stdout
    _wait(lambda: "FINISHED" in _long_grid(repo, runs, "status", "lg_tiny").stdout.splitlines()[0], 600,
          "the grid to finish")
    assert "nothing to do" in _long_grid(repo, runs, "resume", "lg_tiny").stdout
    assert "finished" in _long_grid(repo, runs, "list").stdout
    log = (grid / "grid.log").read_text()
    assert log.count("[long-grid]") == 3 and "--resume on" in log  # started, the corrupt resume, the resume

    # The state is in state/, which the project's .gitignore leaves as the worktree's untracked work (what a
    # replaced machine's worktrees carry over, where they are carried), not in ignored paths.
    assert "?? state/" in _git(grid, "status", "--porcelain").splitlines()
    db = sqlite3.connect(grid / "state" / "mlflow.db")
    trials = db.execute("select r.run_uuid, r.status from runs r join tags t on t.run_uuid = r.run_uuid "
                        "where t.key = 'auxrl.kind' and t.value = 'trial'").fetchall()
    assert [status for _, status in trials] == ["FINISHED"], trials  # one run for the trial, resumed in place
    run = trials[0][0]
    count, distinct, last = db.execute("select count(*), count(distinct step), max(step) from metrics "
                                       "where run_uuid = ? and key = 'eval/return'", (run,)).fetchone()
    assert (count, distinct, last) == (9, 9, 4000)  # steps 0, 500, ..., 4000: none lost, none doubled
    tags = dict(db.execute("select key, value from tags where run_uuid = ?", (run,)).fetchall())
    assert tags["auxrl.commit"] == commit and "auxrl.commit_dirty" not in tags
    db.close()

    # A replaced machine that carries only the small files of the state (the log, Tune's experiment state),
    # as happened to the FetchSlide pilot: Tune's state without its store or checkpoints cannot be resumed.
    # `resume` says so, keeps what came over, and runs the grid again from step 0 on the same commit.
    (grid / "state" / "mlflow.db").unlink()
    for trial in [p for p in trial_dir.iterdir() if p.is_dir()]:
        shutil.rmtree(trial)
    assert "starts it afresh" in _long_grid(repo, runs, "status", "lg_tiny").stdout.splitlines()[0]
    again = _long_grid(repo, runs, "resume", "lg_tiny")
    assert "cannot be resumed" in again.stderr and "from step 0" in again.stderr and "started (pid" in again.stdout
    lost = list(grid.glob("state.lost-*"))
    assert len(lost) == 1 and (lost[0] / "ray_results" / "lg_tiny" / "tuner.pkl").is_file()
    _wait(lambda: "FINISHED" in _long_grid(repo, runs, "status", "lg_tiny").stdout.splitlines()[0], 600,
          "the grid run again to finish")
    assert f"kept: {lost[0]}" in _long_grid(repo, runs, "status", "lg_tiny").stdout
    log = (grid / "grid.log").read_text()
    assert log.count("[long-grid]") == 4
    db = sqlite3.connect(grid / "state" / "mlflow.db")
    runs_now = db.execute("select r.run_uuid from runs r join tags t on t.run_uuid = r.run_uuid "
                          "where t.key = 'auxrl.kind' and t.value = 'trial' and r.status = 'FINISHED'").fetchall()
    assert len(runs_now) == 1
    count, distinct = db.execute("select count(*), count(distinct step) from metrics where run_uuid = ? and "
                                 "key = 'eval/return'", runs_now[0]).fetchone()
    assert (count, distinct) == (9, 9)
