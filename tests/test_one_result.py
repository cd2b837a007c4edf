"""One result per trial of a grid, always (issue 34): real grids on a real local Ray and a real MLflow store,
run afresh, run again under the same name with another spec, and resumed. Status, the report, the scorer
and the tuner's baseline read the same runs, and what they leave out is said in one line."""

from __future__ import annotations

import shutil

from mlflow.tracking import MlflowClient

from dashboards.report import build, close
from dashboards.status import grid_status, render
from orchestrator.driver import submit
from orchestrator.spec import load_spec
from orchestrator.tracking.readback import baseline_runs, load_experiment
from tests.test_grid import children, spec_text, write_spec

SPEC = dict(algos="[td3]", aux="[none, fsp]", seeds="[0]")


def _grid(tmp_path, text: str, uri: str, **kw):
    path = write_spec(tmp_path, text)
    return submit(load_spec(path), path.read_text(), tracking_uri=uri, progress=False, **kw)


def test_a_grid_run_afresh_counts_each_seed_once_and_says_what_it_left_out(tmp_path, local_ray):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    first = _grid(tmp_path, spec_text("twice", **SPEC), uri)
    shutil.rmtree(tmp_path / "ray")  # what the README's "run it afresh" does
    second = _grid(tmp_path, spec_text("twice", **SPEC), uri)
    assert (first.finished, second.finished) == (2, 2)
    client = MlflowClient(tracking_uri=uri)
    parents, kids = children(client, "twice")
    assert len(parents) == 2 and len(kids) == 4  # both grids' runs stay in the store

    record = load_experiment("twice", tracking_uri=uri)
    newer = {r.info.run_id for r in kids if r.data.tags["mlflow.parentRunId"] == second.parent_run_id}
    assert {r.run_id for r in record.runs} == newer  # the newest finished run of each seed
    assert len(record.left_out) == 2 and all("was run 2 times" in line and "--all-runs" in line
                                               for line in record.left_out)
    status = grid_status(record)
    assert sum(c.finished for c in status.cells) == 2
    assert sum(c.steps_total for c in status.cells) == 600  # 2 trials x 300 steps, not 4
    assert "was run 2 times" in render(status)
    report = build(record, smooth_k=1, reps=50)
    rows = {r["aux"]: r for r in report.table_rows}
    assert rows["fsp"]["runs / expected"] == "1 / 1" and rows["none"]["runs / expected"] == "1 / 1"
    assert any("was run 2 times" in note for note in report.notes)
    close(report)
    trials = load_spec(write_spec(tmp_path, spec_text("twice", **SPEC))).trials()
    base = baseline_runs("twice", next(t for t in trials if t.aux == "none"), tracking_uri=uri)
    assert [r.key for r in base] == [r.run_id for r in record.runs if r.aux == "none"]  # the tuner's reference too

    everything = load_experiment("twice", tracking_uri=uri, all_runs=True)
    assert len(everything.runs) == 4 and everything.left_out == ()


def test_a_second_grid_of_the_same_name_with_another_spec_is_never_pooled(tmp_path, local_ray):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    _grid(tmp_path, spec_text("renamed", **SPEC), uri)
    shutil.rmtree(tmp_path / "ray")
    longer = _grid(tmp_path, spec_text("renamed", **SPEC, steps=450), uri)  # another digest, same name
    record = load_experiment("renamed", tracking_uri=uri)
    assert {r.parent_run_id for r in record.runs} == {longer.parent_run_id}
    assert {r.total_steps for r in record.runs} == {450}
    assert len(record.left_out) == 1 and "2 runs not of the spec of this experiment's newest grid run" \
        in record.left_out[0]
    report = build(record, smooth_k=1, reps=50)
    assert {r["runs / expected"] for r in report.table_rows} == {"1 / 1"}
    close(report)


def test_a_resumed_grid_stays_one_run_per_trial_with_nothing_left_out(tmp_path, local_ray):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    first = _grid(tmp_path, spec_text("again", **SPEC), uri)
    again = _grid(tmp_path, spec_text("again", **SPEC), uri, resume=True)  # the finished grid: nothing reruns
    assert again.already_finished and again.parent_run_id == first.parent_run_id
    _, kids = children(MlflowClient(tracking_uri=uri), "again")
    record = load_experiment("again", tracking_uri=uri)
    assert len(kids) == 2 and len(record.runs) == 2 and record.left_out == ()
