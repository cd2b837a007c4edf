"""What a new machine meets first: a clean checkout, a brand-new MLflow store opened by several
processes at once, bad URIs and paths refused before any work, and grid directories of another
spec or auxrl version refused in one line (never a traceback, never a stale pickled object)."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from orchestrator.grid_callback import RecordingCallback
from orchestrator.grid_state import GRID_FILE, GRID_FORMAT, IncompatibleGrid
from orchestrator.tracking.uri import TrackingError, resolve_tracking_uri

ROOT = Path(__file__).resolve().parents[1]
TINY_RUN = ["--env", "Pendulum-v1", "--algo", "td3", "--aux", "none", "--steps", "200", "--eval-every", "100",
            "--eval-episodes", "1", "--warmup-steps", "100", "--log-every", "100", "--no-progress"]
SPEC = ("name: {name}\ngrid: {{env: [Pendulum-v1], algo: [td3], aux: [none], seed: [0]}}\n"
        "train: {{steps: 300, eval_every: 150, eval_episodes: 1, warmup_steps: 100}}\n"
        "execution: {{storage_path: {storage}}}\n")


def auxrl(*args, cwd, env=None, timeout=600):
    return subprocess.run([sys.executable, "-m", "commands", *args], cwd=cwd, capture_output=True, text=True,
                          env=env, timeout=timeout)


def one_line_error(done: subprocess.CompletedProcess, command: str) -> str:
    assert done.returncode == 2, done.stderr[-3000:]
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    line = done.stderr.strip().splitlines()[-1]
    assert line.startswith(f"auxrl {command}: error: ")
    return line


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="not a git checkout")
def test_nothing_generated_is_tracked():
    """A fresh clone must not start from someone's Tune state, store or venv (`.gitignore`d files in git)."""
    done = subprocess.run(["git", "ls-files", "-ci", "--exclude-standard"], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "", f"tracked files that .gitignore ignores:\n{done.stdout[:2000]}"


def test_two_runs_started_at_once_on_a_new_store_both_finish(tmp_path):
    """Two terminals, two seeds, one brand-new sqlite:///mlflow.db: both create and migrate it."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    procs = [subprocess.Popen([sys.executable, "-m", "commands", "run", *TINY_RUN, "--seed", str(seed)],
                              cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for seed in (0, 1)]
    outputs = [p.communicate(timeout=600) for p in procs]
    for proc, (_, err) in zip(procs, outputs, strict=True):
        assert proc.returncode == 0, err[-3000:]
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    runs = client.search_runs([client.get_experiment_by_name("auxrl").experiment_id])
    assert sorted(r.info.run_name for r in runs) == ["none s0 td3 Pendulum-v1", "none s1 td3 Pendulum-v1"]
    assert all(r.info.status == "FINISHED" for r in runs)


def test_tracking_uris_a_user_types():
    assert resolve_tracking_uri("runs/x.db") == f"sqlite:///{Path('runs/x.db').resolve()}"  # a bare .db is SQLite
    for bad in ("/some/dir/x", "file:///tmp/mlruns", "mlruns"):
        with pytest.raises(TrackingError, match=r"write sqlite:///PATH\.db"):
            resolve_tracking_uri(bad)


def test_a_bare_directory_as_tracking_uri_is_refused_before_the_trial(tmp_path):
    line = one_line_error(auxrl("run", *TINY_RUN, "--seed", "0", "--tracking-uri", str(tmp_path / "store"),
                                cwd=tmp_path), "run")
    assert "sqlite:///" in line
    assert not (tmp_path / "store").exists() and not (tmp_path / "mlflow.db").exists()


def test_an_unwritable_checkpoint_dir_is_refused_before_training(tmp_path):
    (tmp_path / "a_file").write_text("in the way")
    line = one_line_error(auxrl("run", *TINY_RUN, "--seed", "0", "--checkpoint-dir", "a_file/ckpt", cwd=tmp_path),
                          "run")
    assert "--checkpoint-dir a_file/ckpt" in line and "not a directory" in line
    assert not (tmp_path / "mlflow.db").exists()  # nothing was recorded, nothing trained


def test_an_unwritable_storage_path_is_refused_before_anything_starts(tmp_path):
    (tmp_path / "a_file").write_text("in the way")
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.format(name="blocked", storage=tmp_path / "a_file" / "ray"))
    line = one_line_error(auxrl("submit", str(spec), "--no-progress", cwd=tmp_path), "submit")
    assert "execution.storage_path" in line and "not a directory" in line
    assert not (tmp_path / "mlflow.db").exists()


def _grid_dir(tmp_path: Path, name: str) -> tuple[Path, Path]:
    """A spec and a Tune directory for it, as an earlier session would have left them."""
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.format(name=name, storage=tmp_path / "ray"))
    directory = tmp_path / "ray" / name
    directory.mkdir(parents=True)
    return spec, directory


def test_a_grid_left_by_an_older_version_is_refused_in_one_line(tmp_path):
    """The crash the quick start met: a tuner.pkl whose pickled recorder no longer unpickles."""
    spec, directory = _grid_dir(tmp_path, "old")
    # What the first wave pickled: the callback with its whole recorder inside.
    (directory / "tuner.pkl").write_bytes(pickle.dumps({"callbacks": ["a GridRecorder of an older version"]}))
    line = one_line_error(auxrl("submit", str(spec), "--resume", "--no-progress", cwd=tmp_path), "submit")
    assert str(directory) in line and "another auxrl version" in line
    assert "remove that directory" in line and "resume it with the auxrl version" in line

    # A newer version's record (format bumped) is refused the same way.
    (directory / GRID_FILE).write_text(json.dumps({"format": GRID_FORMAT + 1, "grid": "old"}))
    line = one_line_error(auxrl("submit", str(spec), "--resume", "--no-progress", cwd=tmp_path), "submit")
    assert "another auxrl version" in line
    assert not (tmp_path / "mlflow.db").exists()  # refused before the store or Ray were touched


def test_a_grid_of_another_spec_is_refused_in_one_line(tmp_path):
    spec, directory = _grid_dir(tmp_path, "changed")
    (directory / "tuner.pkl").write_bytes(b"")
    (directory / GRID_FILE).write_text(json.dumps({
        "format": GRID_FORMAT, "grid": "changed", "digest": "0123456789ab", "tracking_uri": "sqlite:///x.db",
        "parent_run_id": "p"}))
    line = one_line_error(auxrl("submit", str(spec), "--resume", "--no-progress", cwd=tmp_path), "submit")
    assert "of another spec" in line and "0123456789ab" in line and "remove that directory" in line


def test_the_callback_pickles_as_a_plain_versioned_handle():
    """What Tune stores in tuner.pkl: three plain fields, and a handle of another format is refused."""
    callback = RecordingCallback("smoke", "abc123")
    assert callback.__getstate__() == {"format": GRID_FORMAT, "grid": "smoke", "digest": "abc123"}
    again = pickle.loads(pickle.dumps(callback))
    assert (again.grid, again.digest) == ("smoke", "abc123")
    state = {"format": GRID_FORMAT + 1, "grid": "smoke", "digest": "abc123"}
    with pytest.raises(IncompatibleGrid, match="format"):
        RecordingCallback.__new__(RecordingCallback).__setstate__(state)


def test_a_grid_on_a_new_machine_prints_auxrls_lines_and_none_of_its_libraries_boxes(tmp_path):
    """A quiet terminal (issue 49, item 8): on a machine where Ray has never run (an empty HOME: Ray makes its
    ~/.ray/auth_token and its C++ core says so at INFO), `auxrl submit` prints its own lines and the grid's
    answer, and neither that line nor Tune's configuration box nor its "View detailed results here" pointer."""
    home = tmp_path / "home"
    home.mkdir()
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.format(name="quiet", storage=tmp_path / "ray"))
    env = {**{k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}, "HOME": str(home)}
    done = auxrl("submit", str(spec), "--no-progress", "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db",
                 cwd=tmp_path, env=env)
    said = done.stdout + done.stderr
    assert done.returncode == 0, said[-3000:]
    assert (home / ".ray" / "auth_token").is_file()  # Ray made it: the line it logs for that was left out
    for noise in ("authentication_token_loader", "Generated new authentication token", "Configuration for experiment",
                  "View detailed results here", "Trial status", "╭"):
        assert noise not in said, (noise, said[-3000:])
    assert "grid quiet: 1 trials finished, 0 failed" in said and "the answer (auxrl report draws it):" in said
