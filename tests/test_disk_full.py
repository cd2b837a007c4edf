"""A store on a disk that fills while a run writes to it (issue 47, family 3), on a real full filesystem (a tmpfs
this test mounts, so it needs root; skipped elsewhere): the writes the store refuses wait in the outbox, and once
space is back the record is finished whole, the run FINISHED with every evaluation and its artifacts."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest
from mlflow.tracking import MlflowClient


@pytest.fixture
def small_disk(tmp_path):
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.decode().strip()[:100]}): needs root")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


def test_a_disk_that_fills_mid_run_delays_the_record_and_loses_nothing(small_disk, tmp_path):
    store = small_disk / "s.db"
    proc = subprocess.Popen([sys.executable, "-m", "commands", "run", "--env", "Pendulum-v1", "--algo", "td3", "--aux",
                             "none", "--seed", "0", "--steps", "4000", "--eval-every", "500", "--eval-episodes", "2",
                             "--warmup-steps", "500", "--log-every", "100", "--no-progress",
                             "--tracking-uri", f"sqlite:///{store}"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not store.exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(3)
    filler = small_disk / "filler"
    with open(filler, "wb") as f:  # until the disk is full
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError:
            pass
    said: list[str] = []
    reader = threading.Thread(target=lambda: said.extend(proc.stderr), daemon=True)
    reader.start()
    while not any("its disk is full" in line for line in said) and proc.poll() is None:
        time.sleep(0.5)  # the run goes on; at the latest its last writes (curve.csv, FINISHED) meet the full disk
    time.sleep(5)
    filler.unlink()  # space is back
    out = proc.stdout.read()
    proc.wait(timeout=600)
    reader.join(timeout=10)
    err = "".join(said)
    assert proc.returncode == 0, out + err
    assert "its disk is full" in err and "dropped" not in err, err
    client = MlflowClient(f"sqlite:///{store}")
    (run,) = [r for e in client.search_experiments() for r in client.search_runs([e.experiment_id])]
    assert run.info.status == "FINISHED"
    steps = sorted(m.step for m in client.get_metric_history(run.info.run_id, "eval/return"))
    assert steps == list(range(0, 4001, 500))
    assert {a.path for a in client.list_artifacts(run.info.run_id)} >= {"config.yaml", "curve.csv"}
