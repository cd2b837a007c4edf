"""Bad input and faults, round 5 (issue 47): a record the store cannot keep is refused before anything runs, and
one file of a SQLite store has one spelling, whichever way its URI was written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from orchestrator.tracking.uri import TrackingError, resolve_tracking_uri, sqlite_file
from tests.test_cli import SMALL, auxrl


@pytest.mark.parametrize("uri", ["sqlite://", "sqlite:///:memory:", "sqlite:///file:mem?mode=memory&uri=true"])
def test_an_in_memory_sqlite_store_is_refused_in_one_line_before_anything_runs(uri, tmp_path):
    with pytest.raises(TrackingError, match="in-memory"):
        resolve_tracking_uri(uri)
    done = auxrl("run", *SMALL, "--tracking-uri", uri, cwd=tmp_path)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert "keeps nothing once the process ends" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []  # no store, no checkpoint: nothing was made


def test_a_sqlite_uri_with_an_escaped_space_names_one_file_for_every_reader_and_writer(tmp_path):
    folder = tmp_path / "with space"
    folder.mkdir()
    escaped, plain = f"sqlite:///{folder}/my%20store.db", f"sqlite:///{folder}/my store.db"
    assert resolve_tracking_uri(escaped) == resolve_tracking_uri(plain)
    assert sqlite_file(resolve_tracking_uri(escaped)) == folder / "my store.db"
    done = auxrl("run", *SMALL, "--tracking-uri", escaped, "--experiment", "spaces", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in folder.iterdir() if p.suffix == ".db") == ["my store.db"]  # the file MLflow opens
    for uri in (escaped, plain):  # read back through both spellings: the same run
        client = MlflowClient(resolve_tracking_uri(uri))
        (run,) = client.search_runs([client.get_experiment_by_name("spaces").experiment_id])
        assert run.info.status == "FINISHED"
        status = auxrl("status", "spaces", "--tracking-uri", uri, cwd=tmp_path)
        assert status.returncode == 0 and "1 finished" in status.stdout, status.stdout + status.stderr


def test_a_tag_holding_terminal_sequences_prints_inert_in_status_and_errors(tmp_path):
    from tests.test_report import BASE, SPEC, log_run, new_grid

    uri, client, exp_id, parent = new_grid(tmp_path, "synth", SPEC)
    evil = "fsp\x1b]0;pwned\x07\x1b[2J"
    log_run(client, exp_id, parent, "Pendulum-v1", "none", 0, BASE)
    log_run(client, exp_id, parent, "Pendulum-v1", evil, 0, BASE)
    done = auxrl("status", "synth", "--tracking-uri", uri, cwd=tmp_path)
    assert "\x1b" not in done.stdout + done.stderr and "\x07" not in done.stdout + done.stderr
    assert "\\x1b]0;pwned\\x07" in done.stdout + done.stderr, done.stdout + done.stderr
    missing = auxrl("status", "no\x1b[2Jsuch", "--tracking-uri", uri, cwd=tmp_path)
    assert missing.returncode == 2 and "\x1b" not in missing.stderr and "\\x1b[2J" in missing.stderr, missing.stderr


def test_a_plugins_version_covers_its_whole_package_so_a_changed_helper_is_a_changed_plugin(tmp_path, monkeypatch):
    import importlib
    import sys

    from workers import plugins

    package = tmp_path / "labpkg_r5"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "helpers.py").write_text("SCALE = 1.0\n")
    (package / "tasks.py").write_text("from labpkg_r5.helpers import SCALE\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    module = importlib.import_module("labpkg_r5.tasks")
    source = plugins._source("labpkg_r5.tasks")
    before = plugins._version(module, source)
    (package / "helpers.py").write_text("SCALE = 2.0\n")
    assert plugins._version(module, source) != before
    sys.modules.pop("labpkg_r5.tasks", None)
    sys.modules.pop("labpkg_r5", None)


def test_a_grid_named_twice_for_report_and_a_missing_long_grid_spec_are_one_line(tmp_path):
    import os
    import subprocess
    from pathlib import Path

    for extra in ([], ["--pool"]):
        done = auxrl("report", "g", "g", *extra, "--tracking-uri", f"sqlite:///{tmp_path / 's.db'}", cwd=tmp_path)
        assert done.returncode == 2 and "is named twice" in done.stderr, done.stderr
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([str(root / "scripts" / "long-grid"), "start", "experiments/no-such.yaml"], cwd=root,
                          env={**os.environ, "AUXRL_RUNS": str(tmp_path / "runs")}, capture_output=True, text=True)
    assert done.returncode == 2 and "no spec file experiments/no-such.yaml" in done.stderr, done.stderr


def test_the_dry_run_says_what_its_hours_leave_out_evaluation_and_a_missing_gpu(tmp_path, capsys, monkeypatch):
    from commands import main as cli

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'empty.db'}")
    spec = tmp_path / "spec.yaml"
    spec.write_text("name: g\ngrid: {env: [Pendulum-v1], algo: [sac], aux: [none], seed: [0]}\n"
                    "train: {steps: 1000, eval_every: 500, eval_episodes: 10}\nresources: {cpu: 1, gpu: 1}\n")
    assert cli.main(["submit", str(spec), "--dry-run"]) == 0
    out = capsys.readouterr().out
    # 3 evaluations (steps 0, 500, 1000) x 10 episodes x Pendulum's 200-step limit = 6,000 rollout steps
    assert "evaluation is not in these hours: 6,000 env steps of policy rollouts (6.0x the training steps" in out
    import pathlib

    if not any(pathlib.Path("/dev").glob("nvidia[0-9]*")):
        assert "resources.gpu 1: this machine has no NVIDIA GPU" in out


def test_a_hundred_thousand_seeds_are_refused_naming_grid_seed(tmp_path):
    spec = tmp_path / "big.yaml"
    spec.write_text("name: big\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none], seed: ["
                    + ", ".join(map(str, range(100_000))) + "]}\ntrain: {steps: 1000}\n")
    done = auxrl("submit", str(spec), "--dry-run", cwd=tmp_path)
    assert done.returncode == 2 and "grid.seed lists 100,000 values" in done.stderr, done.stderr
    assert "at most 10,000 trials" in done.stderr


def test_a_batch_larger_than_the_buffer_is_refused_naming_both(tmp_path):
    done = auxrl("run", *SMALL, "--batch-size", "512", "--buffer-size", "100", "--tracking-uri",
                 f"sqlite:///{tmp_path / 's.db'}", cwd=tmp_path)
    assert done.returncode == 2 and "batch_size 512 is larger than buffer_size 100" in done.stderr, done.stderr
    assert not (tmp_path / "s.db").exists()


def test_a_cuda_device_on_a_machine_without_one_is_refused_before_the_store_is_made(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    done = auxrl("run", *SMALL, "--device", "cuda", "--tracking-uri", f"sqlite:///{tmp_path / 's.db'}", cwd=tmp_path)
    assert done.returncode == 2 and "CUDA is not available" in done.stderr, done.stderr
    assert not (tmp_path / "s.db").exists()


def test_a_tag_edited_to_nonsense_is_named_and_the_rest_of_the_grid_reads_on(tmp_path):
    """A seed or her tag edited in MLflow's UI (family 4): status and the report name the run and the tag, leave that
    run out, and read the rest; the cell's tags are written and parsed by one protocol (workers.records)."""
    from tests.test_report import BASE, log_run, new_grid
    from workers.records import CellKey, TagError

    cell = CellKey("Pendulum-v1", "td3", True, "fsp")
    assert CellKey.from_tags(cell.tags(3)) == (cell, 3)
    for bad in ({**cell.tags(3), "seed": "-1"}, {**cell.tags(3), "her": "yes"}, {"env": "Pendulum-v1"}):
        with pytest.raises(TagError):
            CellKey.from_tags(bad)
    uri, client, exp_id, parent = new_grid(tmp_path, "edited", "name: edited\ngrid: {env: [Pendulum-v1], algo: [td3], "
                                           "aux: [none, fsp], seed: [0, 1]}\ntrain: {steps: 1000}\n")
    for aux, seed in (("none", 0), ("fsp", 0), ("none", 1)):
        log_run(client, exp_id, parent, "Pendulum-v1", aux, seed, BASE)
    log_run(client, exp_id, parent, "Pendulum-v1", "fsp", "1\x1b[2J", BASE)
    for args in (["status", "edited"], ["report", "edited", "--out", str(tmp_path / "r"), "--no-attach"]):
        done = auxrl(*args, "--tracking-uri", uri, cwd=tmp_path)
        assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
        said = done.stdout + done.stderr
        assert "is not a whole number: left out" in said and "tag seed '1\\x1b[2J'" in said and "\x1b" not in said
    assert "3 finished" in auxrl("status", "edited", "--tracking-uri", uri, cwd=tmp_path).stdout


def test_every_wrong_flag_value_is_named_in_the_one_line_not_only_the_first(capsys):
    from commands import main as cli

    with pytest.raises(SystemExit) as stopped:
        cli.main(["run", "--env", "Pendulum-v1", "--algo", "td4", "--seed", "-3", "--steps", "0"])
    err = capsys.readouterr().err.strip()
    assert stopped.value.code == 2 and "\n" not in err and "Traceback" not in err, err
    for part in ("argument --algo: invalid choice: 'td4'", "argument --seed: expected a non-negative integer, got -3",
                 "argument --steps: expected a positive integer, got 0"):
        assert part in err, err


def test_fractional_cpus_give_no_more_slots_than_the_grid_has_trials(tmp_path, capsys, monkeypatch):
    from commands import main as cli

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'empty.db'}")
    spec = tmp_path / "frac.yaml"
    spec.write_text("name: frac\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [fsp, none], seed: [0]}\n"
                    "train: {steps: 3000}\nresources: {cpu: 0.25}\n")
    assert cli.main(["submit", str(spec), "--dry-run", "--cpus", "2"]) == 0
    out = capsys.readouterr().out
    assert "(2 trials at once at 0.25 CPU each" in out, out


def test_a_store_removed_while_a_run_writes_to_it_is_an_error_not_a_success(tmp_path):
    """SQLite goes on writing to a file that was unlinked, so every write "succeeds" into nothing (family 3): the
    run ends with exit 1 and says its record is gone, instead of exit 0 over an empty store."""
    import subprocess
    import sys
    import time

    store = tmp_path / "doomed.db"
    args = [arg for arg in SMALL if arg != "--no-progress"]
    args[args.index("--steps") + 1], args[args.index("--eval-every") + 1] = "3000", "500"
    proc = subprocess.Popen([sys.executable, "-m", "commands", "run", *args, "--no-progress", "--tracking-uri",
                             f"sqlite:///{store}"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 300
    while not store.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(2)  # the run is open in it
    for path in tmp_path.glob("doomed.db*"):
        path.unlink()
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 1, out + err
    assert "was removed while it was written: every record written there is gone" in err, err
    assert "Traceback" not in err


def test_rays_storage_removed_mid_grid_is_said_without_resume_advice_that_would_fail(tmp_path):
    import shutil
    import subprocess
    import sys
    import time

    storage = tmp_path / "ray"
    spec = tmp_path / "rs.yaml"
    spec.write_text("name: rs\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [0]}\n"
                    "train: {steps: 6000, eval_every: 500, warmup_steps: 500}\n"
                    f"execution: {{checkpoint_every: 500, storage_path: {storage}}}\n")
    proc = subprocess.Popen([sys.executable, "-m", "commands", "submit", str(spec), "--no-progress", "--tracking-uri",
                             f"sqlite:///{tmp_path / 'm.db'}"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not any(storage.rglob("checkpoint_*")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.5)
    shutil.rmtree(storage)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 1, out + err
    assert f"Ray's storage {storage / 'rs'} was removed while the grid ran" in err, err
    assert "resume with:" not in err and "run the grid again, without --resume" in err


def test_a_server_that_answers_500_to_everything_is_said_at_once_by_every_command(tmp_path):
    """A real HTTP server whose /health says OK and whose every API call answers 500 (family 3): each command
    says so in one line at its first request, not after MLflow's minutes of retries."""
    import http.server
    import threading

    class Broken(http.server.BaseHTTPRequestHandler):
        def _answer(self):
            ok = self.path.startswith("/health")
            self.send_response(200 if ok else 500)
            self.end_headers()
            self.wfile.write(b"OK" if ok else b"Internal Server Error")

        do_GET = do_POST = _answer

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Broken)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    uri = f"http://127.0.0.1:{server.server_address[1]}"
    export = Path(__file__).resolve().parents[1] / "docs/reproductions/pendulum_cpu/exports/shard-1-of-2"
    try:
        for args in (["import", str(export)], ["status", "g"], ["export", "g", "--to", str(tmp_path / "x")],
                     ["run", *SMALL]):
            done = subprocess.run([sys.executable, "-m", "commands", *args, "--tracking-uri", uri], cwd=tmp_path,
                                  capture_output=True, text=True, timeout=90)  # MLflow's own retries: minutes
            assert done.returncode == 2 and "answered with an error" in done.stderr, (args, done.stderr)
            assert "Traceback" not in done.stderr
    finally:
        server.shutdown()
