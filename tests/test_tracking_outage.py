"""The driver's tracking outbox against a real ``mlflow server`` that goes away and comes back."""

from __future__ import annotations

from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from orchestrator.rules.spec import load_spec
from orchestrator.rules.trial_messages import StudyReport
from orchestrator.tracking.grid import GridRecorder
from orchestrator.tracking.outbox import Outbox
from orchestrator.tracking.recorders import StudyRecorder
from tests.servers import MlflowServer


@pytest.fixture
def server(tmp_path):
    srv = MlflowServer(tmp_path)
    srv.start()
    yield srv
    if srv.proc.poll() is None:
        srv.kill()


def recorder_for(server: MlflowServer, tmp_path: Path) -> tuple[GridRecorder, list[str]]:
    spec_path = tmp_path / "spec.yaml"
    spec_path.write_text("name: outage\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [0, 1]}\n"
                         "train: {steps: 300, eval_every: 100, warmup_steps: 100}\n")
    spec = load_spec(spec_path)
    trials = {cfg.key: cfg for cfg in spec.trials()}
    recorder = GridRecorder(tracking_uri=server.uri, experiment="outage", grid_name="outage", digest=spec.digest(),
                            trials=trials, spill_path=tmp_path / "outbox.pkl")
    return recorder, sorted(trials)


def history(client: MlflowClient, run_id: str) -> list[int]:
    return sorted(m.step for m in client.get_metric_history(run_id, "eval/return"))


def test_writes_survive_an_outage_and_a_new_session(server, tmp_path, monkeypatch):
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    recorder, (first, second) = recorder_for(server, tmp_path)
    recorder.open_parent(spec_text="spec", resume=False)
    recorder.start(first)
    recorder.log_records(first, [(0, {"eval/return": -1500.0})])
    assert recorder.pending == 0 and recorder.run_id(first) is not None

    server.kill()
    recorder.log_records(first, [(100, {"eval/return": -1200.0}), (200, {"eval/return": -900.0})])
    recorder.start(second)  # its run's creation waits in the outbox too
    recorder.log_records(second, [(0, {"eval/return": -1400.0})])
    recorder.finish(first, "FINISHED")
    assert recorder.run_id(second) is None
    assert not recorder.flush()  # does not block and does not drop anything
    # first: a metric batch, its curve.csv, its termination and its recount (auxrl.counted: tracking.counting);
    # second: a creation (MLflow creates a run RUNNING: no status write follows it), its config.yaml, a batch
    assert recorder.pending == 7
    # The waiting writes are on disk as they are queued: the driver dies here, mid-outage.
    assert len(Outbox.load(tmp_path / "outbox.pkl")) == 7
    del recorder

    # The next `--resume` session delivers the saved writes first.
    server.start()
    resumed, _ = recorder_for(server, tmp_path)
    resumed.open_parent(spec_text="spec", resume=True)
    assert not (tmp_path / "outbox.pkl").exists()
    client = MlflowClient(tracking_uri=server.uri)
    exp = client.get_experiment_by_name("outage")
    runs = client.search_runs([exp.experiment_id], filter_string="tags.`auxrl.kind` = 'trial'")
    by_key = {r.data.tags["auxrl.trial_key"]: r for r in runs}
    assert sorted(by_key) == [first, second]  # one run per trial: the queued creation was not doubled
    assert history(client, by_key[first].info.run_id) == [0, 100, 200]
    assert history(client, by_key[second].info.run_id) == [0]
    assert by_key[first].info.status == "FINISHED"
    assert {r.data.tags["auxrl.counted"] for r in runs} == {"true"}  # each trial's one run counts
    assert resumed.status(first) == "FINISHED"
    # The artifacts queued during the outage arrived too: first's curve, second's config.
    curve = Path(client.download_artifacts(by_key[first].info.run_id, "curve.csv", str(tmp_path))).read_text()
    config = Path(client.download_artifacts(by_key[second].info.run_id, "config.yaml", str(tmp_path))).read_text()
    assert curve.splitlines() == ["step,eval/return", "0,-1500.0", "100,-1200.0", "200,-900.0"]
    assert "seed: 1" in config


def test_buffered_writes_are_delivered_once_the_server_is_back(server, tmp_path, monkeypatch):
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    recorder, (first, _) = recorder_for(server, tmp_path)
    recorder.open_parent(spec_text="spec", resume=False)
    recorder.log_records(first, [(0, {"eval/return": -1500.0})])
    server.kill()
    recorder.log_records(first, [(100, {"eval/return": -1200.0})])
    recorder.log_records(first, [(100, {"eval/return": -1.0}), (200, {"eval/return": -800.0})])  # 100 again: dropped
    assert recorder.pending == 2 and (tmp_path / "outbox.pkl").exists()
    server.start()
    assert recorder.flush(wait=120)
    assert not (tmp_path / "outbox.pkl").exists()  # the journal goes once everything is delivered
    client = MlflowClient(tracking_uri=server.uri)
    steps = client.get_metric_history(recorder.run_id(first), "eval/return")
    assert sorted((m.step, m.value) for m in steps) == [(0, -1500.0), (100, -1200.0), (200, -800.0)]


def test_tuning_trials_survive_an_outage_and_a_new_session(server, tmp_path, monkeypatch):
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    recorder, _ = recorder_for(server, tmp_path)
    cell = next(iter(recorder.trials.values()))
    spill = tmp_path / "study.outbox.pkl"
    study = StudyRecorder(tracking_uri=server.uri, experiment="outage", study="s", cell=cell, spill_path=spill)
    study.open(spec_text="spec")
    first = study.start_trial(0, {"units": 4}, [0, 1])
    study.log_result(first, StudyReport(objective=0.5, env_step=100, curve=[(0, -1500.0), (100, -1000.0)]), set())

    server.kill()
    second = study.start_trial(1, {"units": 8}, [0, 1])
    study.log_result(second, StudyReport(objective=0.7, env_step=100, curve=[(0, -1400.0), (100, -900.0)]), set())
    study.tag(first, "stopped_by", "ASHA at env step 100")
    study.finish(first, "FINISHED")
    study.finish(second, "FINISHED")
    assert not study.flush() and study.pending == 5
    assert study.spill() == 5

    server.start()
    again = StudyRecorder(tracking_uri=server.uri, experiment="outage", study="s", cell=cell, spill_path=spill)
    again.open(spec_text="spec")  # delivers the saved writes first
    assert not spill.exists()
    client = MlflowClient(tracking_uri=server.uri)
    exp = client.get_experiment_by_name("outage")
    runs = client.search_runs([exp.experiment_id], filter_string="tags.`auxrl.kind` = 'tuning-trial'")
    by_trial = {r.data.tags["trial"]: r for r in runs}
    assert sorted(by_trial) == ["0", "1"]
    assert all(r.info.status == "FINISHED" for r in runs)
    assert by_trial["0"].data.tags["stopped_by"] == "ASHA at env step 100"
    steps = client.get_metric_history(by_trial["1"].info.run_id, "eval/return_seed_mean")
    assert sorted((m.step, m.value) for m in steps) == [(0, -1400.0), (100, -900.0)]
    assert by_trial["1"].data.params["tune_params.units"] == "8"


def test_a_creation_whose_answer_was_lost_is_not_repeated_and_a_first_one_does_not_search(tmp_path):
    """The store makes the run, then the answer is lost: the write is sent again, looks for the run first and
    finds it (one run for the trial). A creation sent the first time makes its run without a search by tag,
    which reads every run of the experiment (what made each creation slower as a grid grew)."""
    spec_path = tmp_path / "spec.yaml"
    spec_path.write_text("name: lost\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [0, 1]}\n"
                         "train: {steps: 300, eval_every: 100, warmup_steps: 100}\n")
    spec = load_spec(spec_path)
    trials = {cfg.key: cfg for cfg in spec.trials()}
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    recorder = GridRecorder(tracking_uri=uri, experiment="lost", grid_name="lost", digest=spec.digest(), trials=trials)
    recorder.open_parent(spec_text="spec", resume=False)
    client = recorder.client
    searches, create = [], client.create_run

    def search_runs(*args, **kwargs):
        query = kwargs.get("filter_string", args[1] if len(args) > 1 else "")
        if "auxrl.trial_key" in query:  # not the one pass over the grid's runs of a session (sync)
            searches.append(query)
        return MlflowClient.search_runs(client, *args, **kwargs)

    def create_then_lose_the_answer(*args, **kwargs):
        create(*args, **kwargs)
        client.create_run = create
        raise ConnectionResetError("the answer was lost on its way back")

    client.search_runs = search_runs
    first, second = sorted(trials)
    recorder.start(first)
    assert recorder.pending == 0 and not searches  # a first creation: no search
    client.create_run = create_then_lose_the_answer
    recorder.start(second)
    recorder.flush()
    assert recorder.pending == 0 and len(searches) == 1
    runs = MlflowClient(tracking_uri=uri).search_runs([recorder.experiment_id], "tags.`auxrl.kind` = 'trial'")
    assert sorted(r.data.tags["auxrl.trial_key"] for r in runs) == [first, second]  # one run each, none doubled
