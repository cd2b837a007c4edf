"""One result per trial of a grid, always (issue 34): real grids on a real local Ray and a real MLflow store,
run afresh, run again under the same name with another spec, and resumed. Status, the report, the scorer
and the tuner's baseline read the same runs, and what they leave out is said in one line."""

from __future__ import annotations

import csv
import shutil

from mlflow.tracking import MlflowClient

from dashboards.report import build, close
from dashboards.status import grid_status, render
from orchestrator.driver import submit
from orchestrator.rules.scoring import group_of
from orchestrator.rules.spec import load_spec
from orchestrator.tracking.counting import Marker, TrialCounts
from orchestrator.tracking.readback import baseline_runs, load_experiment
from orchestrator.tracking.views import TaskView
from tests.test_grid import children, spec_text, write_spec
from workers.config import CellKey

SPEC = dict(algos="[td3]", aux="[none, fsp]", seeds="[0]")


def _grid(tmp_path, text: str, uri: str, **kw):
    path = write_spec(tmp_path, text)
    return submit(load_spec(path), path.read_text(), tracking_uri=uri, progress=False, **kw)


def view_runs(client, experiment: str) -> set[str]:
    """The runs MLflow's task views of the experiment show: their saved search filter, run by MLflow."""
    exp = client.get_experiment_by_name(experiment)
    groups = {TaskView(group_of(r.data.tags["env"], r.data.tags["algo"], r.data.tags["her"] == "true"))
              for r in client.search_runs([exp.experiment_id], "tags.`auxrl.kind` = 'trial'")}
    return {r.info.run_id for g in groups for r in client.search_runs([exp.experiment_id], g.search_filter)}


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
    assert view_runs(client, "twice") == newer  # MLflow's task views show the same runs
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
    assert view_runs(MlflowClient(tracking_uri=uri), "renamed") == {r.run_id for r in record.runs}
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
    assert view_runs(MlflowClient(tracking_uri=uri), "again") == {r.run_id for r in record.runs}


def test_the_counted_tag_follows_the_rule_as_a_rerun_goes_on():
    """What the driver writes as a grid run afresh creates and ends its runs (no store: the rule's transitions)."""
    counts, trial = TrialCounts(), CellKey("Pendulum-v1", "td3", False, "fsp")
    old = Marker("old", trial, 0, "FINISHED", 1, "p1")
    assert counts.change(old) == [("old", "true")]
    new = Marker("new", trial, 0, "RUNNING", 2, "p2")
    assert counts.change(new) == [("new", "false")]  # a finished result stays until the rerun finishes
    assert counts.change(Marker("new", trial, 0, "FINISHED", 2, "p2")) == [("new", "true"), ("old", "false")]
    failed = Marker("f", CellKey("Pendulum-v1", "td3", False, "none"), 0, "FAILED", 1, "p1")
    assert counts.change(failed) == [("f", "true")]  # the newest run where none finished
    assert counts.change(Marker("g", failed.cell, 0, "RUNNING", 2, "p2")) == [("g", "true"), ("f", "false")]


def _synthetic(client, exp_name: str, digest: str, scale: float, seeds=(0, 1, 2), extra: str = "") -> None:
    """A grid (parent run with a spec digest) of Pendulum td3 none / fsp, fsp's curve ``scale`` x the baseline's."""
    import numpy as np
    from mlflow.entities import Metric

    exp_id = client.create_experiment(exp_name)
    spec = f"name: {exp_name}\ngrid: {{env: [Pendulum-v1], algo: [td3], aux: [none, fsp], seed: [0, 1, 2]}}\n" \
           "train: {steps: 1000}\n" + extra
    parent = client.create_run(exp_id, run_name=exp_name, tags={"auxrl.kind": "grid",
                                                                "auxrl.spec_digest": digest}).info.run_id
    client.log_text(parent, spec, "spec.yaml")
    for aux, factor in (("none", 1.0), ("fsp", scale)):
        for seed in seeds:
            run = client.create_run(exp_id, tags={"auxrl.kind": "trial", "env": "Pendulum-v1", "algo": "td3",
                                                  "aux": aux, "seed": str(seed), "her": "false",
                                                  "mlflow.parentRunId": parent}).info.run_id
            client.log_param(run, "steps", "1000")
            values = np.linspace(0, 100, 11) * factor * (1 + 0.02 * seed)
            client.log_batch(run, metrics=[Metric("eval/return", float(v), 0, s)
                                           for s, v in zip(range(0, 1001, 100), values, strict=True)])
            client.set_terminated(run)


def test_two_grids_side_by_side_on_their_shared_cells_and_pooled_only_for_one_digest(tmp_path, capsys):
    from commands import main as cli

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    _synthetic(client, "old", "d1", 1.5)
    _synthetic(client, "new", "d2", 2.0, extra="ofenet: {units: 20}\n")
    out = tmp_path / "cmp"
    assert cli.main(["report", "old", "new", "--tracking-uri", uri, "--out", str(out)]) == 0
    said = capsys.readouterr().out
    # how the two differ opens it: the spec's field and the resolved width the trials ran (the default for Pendulum: 10)
    assert said.startswith("how old and new differ (2 settings):\n"), said
    assert "  ofenet.units: old default | new 20\n" in said and "  trial.ofenet.units: old 10 | new 20\n" in said
    assert "where each ran:\n  old: commit not recorded" in said
    rows = {r["aux"]: r for r in csv.DictReader((out / "compare.csv").open())}
    base = rows.pop("baseline (each grid's own reference)")  # shown once, as the reference, not as +0.000
    assert base["new - old: norm max return"] == "reference" and base["new - old: SE80"].startswith("+0.000")
    assert rows["fsp"]["new: seeds"] == "2.000" or " to " in rows["fsp"]["new: seeds"]
    assert rows["fsp"]["new - old: SE80"] != "-"
    # each grid against its own baseline: fsp 1.5x and 2x (seed factors cancel within a grid's own reference)
    assert rows["fsp"]["old: norm max return"] == "1.500 (n=3)" and rows["fsp"]["new: norm max return"] == "2.000 (n=3)"
    diff = rows["fsp"]["new - old: norm max return"]
    assert diff.startswith("+0.500 [")
    page = (out / "index.html").read_text()
    assert (out / "compare_td3.png").is_file() and "no seed is pooled" in page
    assert "Learning curves, TD3: old (solid) vs new (dashed)" in page and "<h2>compare_td3" not in page
    # pooling two specs is refused in one line; one spec digest is one report of all their seeds
    assert cli.main(["report", "old", "new", "--pool", "--tracking-uri", uri, "--no-attach"]) == 2
    assert "--pool: the grids are of different specs" in capsys.readouterr().err
    _synthetic(client, "again", "d1", 1.5, seeds=(3, 4))
    pooled_out = tmp_path / "pooled"
    assert cli.main(["report", "old", "again", "--pool", "--tracking-uri", uri, "--out", str(pooled_out)]) == 0
    table = {r["aux"]: r for r in csv.DictReader((pooled_out / "table.csv").open())}
    assert table["fsp"]["runs"] == "5" and "seeds pooled from 2 grids" in (pooled_out / "index.html").read_text()


def test_a_specs_description_and_tags_and_tag_flags_land_on_the_runs(tmp_path, local_ray, capsys):
    from commands import main as cli
    from orchestrator.rules.spec import SpecError, parse_spec

    plain = spec_text("described", algos="[td3]", aux="[none]", seeds="[0]")
    text = plain + "description: the pilot of a width sweep\ntags: {sweep: widths, owner: ada}\n"
    # they say what the runs are, not what they compute: the digest (and so --resume) ignores them
    assert parse_spec(text, check_envs=False).digest() == parse_spec(plain, check_envs=False).digest()
    path = write_spec(tmp_path, text)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert cli.main(["submit", str(path), "--tracking-uri", uri, "--no-progress",
                     "--tag", "commit note=first try"]) == 0
    client = MlflowClient(tracking_uri=uri)
    parents, kids = children(client, "described")
    for run in (*parents, *kids):
        assert (run.data.tags["sweep"], run.data.tags["owner"], run.data.tags["commit note"]) == \
            ("widths", "ada", "first try")
    assert parents[0].data.tags["mlflow.note.content"] == "the pilot of a width sweep"
    assert client.get_experiment_by_name("described").tags["mlflow.note.content"] == "the pilot of a width sweep"
    capsys.readouterr()
    assert cli.main(["submit", str(path), "--tracking-uri", uri, "--tag", "aux=fsp"]) == 2
    assert "--tag: 'aux' is a tag auxrl or MLflow sets itself" in capsys.readouterr().err
    assert cli.main(["submit", str(path), "--tracking-uri", uri, "--tag", "novalue"]) == 2
    assert "--tag 'novalue': give KEY=VALUE" in capsys.readouterr().err
    try:
        parse_spec(plain + "tags: {mlflow.runName: x}\n", check_envs=False)
    except SpecError as err:
        assert "'mlflow.runName' is a tag auxrl or MLflow sets itself" in str(err)
    else:
        raise AssertionError("a reserved tag key in a spec was accepted")
