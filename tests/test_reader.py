"""Read-back reads a database store straight from MLflow's tables (tracking.reader.SqlReader) and a
tracking server through MLflow's client (ClientReader): on one real store, with the awkward cases (a NaN
and an infinity logged, a step logged twice, a running run's rate, a deleted run, OFENet's loss curves, a
second grid run), both give the same records; and ``auxrl status`` imports neither mlflow nor torch."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from orchestrator.tracking import readback
from orchestrator.tracking.reader import ClientReader, SqlReader, reader_for

ROOT = Path(__file__).resolve().parents[1]
SPEC = """\
name: mixed
grid: {env: [Pendulum-v1], algo: [td3], aux: [none, fsp], seed: [0, 1]}
train: {steps: 1000, eval_every: 250}
"""


def log_run(client, exp_id, parent, aux, seed, points, status, *, extra=(), params=()):
    tags = {"auxrl.kind": "trial", "env": "Pendulum-v1", "algo": "td3", "aux": aux, "seed": str(seed), "her": "false",
            "score": "return", "mlflow.parentRunId": parent, "auxrl.plugins": "mylab 1.0"}
    run = client.create_run(exp_id, tags=tags).info.run_id
    now = int(time.time() * 1000)
    client.log_batch(run, params=[Param("steps", "1000"), Param("warmup_steps", "100"), Param("cpu_model", "AMD EPYC"),
                                  *(Param(k, v) for k, v in params)],
                     metrics=[Metric("eval/return", v, now + i, s) for i, (s, v) in enumerate(points)] +
                     [Metric(k, v, now, s) for k, v, s in extra])
    if status != "RUNNING":
        client.set_terminated(run, status=status)
    return run


@pytest.fixture
def store(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("mixed")
    old = client.create_run(exp_id, tags={"auxrl.kind": "grid", "auxrl.spec_digest": "a"}).info.run_id
    log_run(client, exp_id, old, "none", 0, [(0, -1500.0), (250, -900.0)], "FINISHED")
    time.sleep(0.01)
    parent = client.create_run(exp_id, tags={"auxrl.kind": "grid", "auxrl.spec_digest": "a"}).info.run_id
    client.log_text(parent, SPEC, "spec.yaml")
    log_run(client, exp_id, parent, "none", 0, [(0, -1400.0), (250, -800.0), (500, -300.0)], "FINISHED")
    log_run(client, exp_id, parent, "none", 1, [(0, -1450.0), (250, math.inf)], "FAILED",
            params=[("precision_used", "fp32")])
    log_run(client, exp_id, parent, "fsp", 0, [(0, -1400.0), (250, math.nan)], "FAILED",
            extra=[("aux/loss", 0.5, 100), ("aux/loss", 0.25, 200), ("aux/target_var", 1.0, 100)])
    log_run(client, exp_id, parent, "fsp", 1, [(0, -1300.0), (250, -700.0)], "RUNNING",
            extra=[("time/steps_per_sec", 40.0, 300), ("time/steps_per_sec", 45.0, 400),
                   ("aux/loss", 0.5, 100), ("aux/loss", 0.4, 200)])
    gone = log_run(client, exp_id, parent, "fsp", 2, [(0, -1.0)], "FINISHED")
    client.delete_run(gone)
    return uri


def records(uri, reader, monkeypatch, **kwargs):
    """The experiment read back through ``reader`` (SqlReader or ClientReader), whatever reader_for would pick."""
    with monkeypatch.context() as patch:
        patch.setattr(readback, "reader_for", reader)
        record = readback.load_experiment("mixed", tracking_uri=uri, **kwargs)

    def plain(run):
        data = dataclasses.asdict(run)
        for name in ("curve", "aux_loss", "aux_target_var"):
            curve = getattr(run, name)
            data[name] = None if curve is None else (curve.steps.tolist(), [repr(float(v)) for v in curve.values])
        return data

    return sorted(map(plain, record.runs), key=lambda r: r["run_id"]), record


@pytest.mark.parametrize("all_runs", [False, True])
def test_the_database_and_the_client_give_the_same_records(store, all_runs, monkeypatch):
    fast, fast_record = records(store, SqlReader, monkeypatch, all_runs=all_runs)
    slow, slow_record = records(store, ClientReader, monkeypatch, all_runs=all_runs)
    assert fast == slow
    assert len(fast) == (5 if all_runs else 4)  # the deleted run is never read; the older grid's only with all_runs
    assert (fast_record.spec_text, fast_record.left_out, fast_record.parent_run_id, fast_record.expected) == (
        slow_record.spec_text, slow_record.left_out, slow_record.parent_run_id, slow_record.expected)
    assert fast_record.spec_text == SPEC
    by = {(r["aux"], r["seed"]): r for r in fast if r["parent_run_id"] == fast_record.parent_run_id}
    assert by[("fsp", 0)]["curve"][1] == ["-1400.0", "nan"]  # MLflow stores NaN as 0 with is_nan: read as NaN
    assert by[("none", 1)]["curve"][1][1] == repr(1.7976931348623157e308)  # an infinity reads as MLflow keeps it
    assert by[("fsp", 1)]["steps_done"] == 400  # its last rate step, beyond its last evaluation
    assert by[("fsp", 0)]["aux_loss"] == ([100.0, 200.0], ["0.5", "0.25"])
    assert ("precision_used", "fp32") in [tuple(p) for p in by[("none", 1)]["machine"]]
    assert by[("fsp", 1)]["plugins"] == "mylab 1.0"


def test_a_step_logged_twice_is_refused_by_both_readers_alike(store, monkeypatch):
    """The recorder never logs a step twice; a curve that has one is not a curve (workers.metrics.Curve)."""
    client = MlflowClient(tracking_uri=store)
    exp_id = client.get_experiment_by_name("mixed").experiment_id
    parent = client.search_runs([exp_id], "tags.`auxrl.kind` = 'grid'", order_by=["attributes.start_time DESC"])[0]
    log_run(client, exp_id, parent.info.run_id, "fsp", 3, [(0, -1.0)], "FINISHED",
            extra=[("aux/loss", 0.5, 100), ("aux/loss", 0.4, 100)])
    for reader in (SqlReader, ClientReader):
        with pytest.raises(ValueError, match="strictly increasing"):
            records(store, reader, monkeypatch)


def test_status_reads_without_aux_curves_and_a_tracking_server_uses_the_client(store, monkeypatch):
    fast, _ = records(store, SqlReader, monkeypatch, aux_curves=False)
    assert all(r["aux_loss"] is None for r in fast)
    assert isinstance(reader_for(store), SqlReader)
    assert isinstance(reader_for("http://127.0.0.1:1"), ClientReader)


def test_auxrl_status_imports_neither_mlflow_nor_torch_nor_ray(store):
    """Their imports alone took 7 s on a 2-core VM: more than reading 1,000 runs."""
    probe = ("import sys; from commands.main import main; code = main(['status', 'mixed', '--tracking-uri', "
             f"{store!r}]); print('LOADED', sorted(m for m in ('mlflow', 'torch', 'ray') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "LOADED []" in out.stdout, out.stdout + out.stderr


def test_a_store_auxrl_opens_writes_ahead_so_a_reader_does_not_wait_on_a_writer(store, monkeypatch):
    """tracking.store puts SQLite stores in WAL mode: a commit costs no fsync, and ``auxrl status`` reads the
    store while the driver holds a write transaction open (in the old rollback journal it waited or failed
    with "database is locked")."""
    import sqlite3

    # A fresh process, as a driver is (this one's MLflow keeps the fixture's connections): any connection auxrl
    # makes sets the mode, which persists in the file.
    subprocess.run([sys.executable, "-c", "from orchestrator.tracking.store import client_for; "
                    f"client_for({store!r}).search_experiments()"], cwd=ROOT, check=True, timeout=120)
    path = store.removeprefix("sqlite:///")
    assert sqlite3.connect(path).execute("pragma journal_mode").fetchone()[0] == "wal"
    writer = sqlite3.connect(path, isolation_level=None, timeout=0)
    writer.execute("begin immediate")  # a write transaction open, as the driver's during a commit
    writer.execute("update runs set name = 'renamed' where 1 = 0")
    started = time.perf_counter()
    fast, _ = records(store, SqlReader, monkeypatch)
    assert len(fast) == 4 and time.perf_counter() - started < 5  # read at once, not after the 30 s busy timeout
    writer.execute("rollback")
