"""``auxrl tune`` with real Ray, Optuna (JournalStorage file) and MLflow stores."""

from __future__ import annotations

from pathlib import Path

import optuna
import pytest
from mlflow.tracking import MlflowClient
from optuna.storages.journal import JournalFileBackend

from commands import main as cli
from orchestrator.rules.spec import SpecError, load_spec

SPEC = """\
name: tt
grid: {{env: [Pendulum-v1], algo: [td3], aux: [fsp], seed: [0]}}
train: {{steps: 300, eval_every: 150, eval_episodes: 1, warmup_steps: 100, pretrain_steps: 10, batch_size: 64}}
td3: {{hidden: [32, 32]}}
tune:
  n_trials: 3
  seeds: [0, 1]
  space: {space}
  asha: {{grace_period: 150}}
execution: {{storage_path: {storage}}}
"""
@pytest.fixture(autouse=True)
def _no_ray_left_behind():
    """`auxrl tune` in-process starts a local Ray; later tests expect none."""
    yield
    import ray

    ray.shutdown()


GOOD_SPACE = "{layers: [1, 2], units: [4, 8], lr: {low: 1.0e-4, high: 1.0e-3, log: true}}"


def test_study_runs_resumes_and_records(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.format(space=GOOD_SPACE, storage=tmp_path / "ray"))
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert cli.main(["tune", str(spec), "--tracking-uri", uri]) == 0
    out = capsys.readouterr().out
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("tt")
    (refs,) = client.search_experiments(filter_string="name LIKE 'tt.tune-references.%'")  # tuning_references
    baselines = client.search_runs([refs.experiment_id], "tags.`auxrl.kind` = 'trial' and tags.aux = 'none'")
    # objective auc needs the cell's baseline: the experiment had none, so tune ran it first, once per seed
    assert sorted(int(r.data.tags["seed"]) for r in baselines) == [0, 1]
    assert {r.info.status for r in baselines} == {"FINISHED"}
    # ... and the cell at OFENet's default widths, the other reference the best is read against
    defaults = client.search_runs([refs.experiment_id], "tags.`auxrl.kind` = 'trial' and tags.aux = 'fsp'")
    assert sorted(int(r.data.tags["seed"]) for r in defaults) == [0, 1]
    assert {r.data.params["ofenet.units"] for r in defaults} == {"10"}  # Table 1's Pendulum width: the default
    # Printed beside the best, on the study's scale, with how its trials ran (ASHA-stopped ones ranked apart).
    assert "  best      " in out and "  default   " in out and "OFENet default widths 2x10" in out
    assert "  baseline  " in out and "no OFENet (seeds 0, 1)" in out
    assert "stopped early by ASHA (scored on the part they ran: ranked apart, grey in MLflow)" in out
    journal = tmp_path / "ray" / "optuna" / "tt.journal"
    storage = optuna.storages.JournalStorage(JournalFileBackend(str(journal)))
    study = optuna.load_study(study_name="tt.Pendulum-v1.td3.fsp", storage=storage)
    assert len(study.trials) == 3
    assert set(study.best_params) == {"layers", "units", "lr"}
    snippet = (tmp_path / "tt.best.yaml").read_text()
    assert "overrides:" in snippet and "Pendulum-v1:" in snippet and "layers:" in snippet
    used = "auc" if "normalised by the baseline: R0" in snippet else "final"  # a 300-step baseline may not improve
    assert f"-> objective {used} " in snippet

    assert cli.main(["tune", str(spec), "--tracking-uri", uri, "--resume"]) == 0
    study = optuna.load_study(study_name="tt.Pendulum-v1.td3.fsp", storage=storage)
    assert len(study.trials) == 6  # resume added trials to the same study

    references = client.search_runs([refs.experiment_id], "tags.`auxrl.kind` = 'trial'")
    assert sorted(r.data.tags["aux"] for r in references) == ["fsp", "fsp", "none", "none"]  # found: not run again
    runs = client.search_runs([exp.experiment_id])
    parents = [r for r in runs if r.data.tags.get("auxrl.kind") == "study"]
    trials = [r for r in runs if r.data.tags.get("auxrl.kind") == "tuning-trial"]
    assert len(parents) == 1 and len(trials) == 6
    assert sorted(int(r.data.tags["trial"]) for r in trials) == list(range(6))
    for run in trials:
        assert run.data.tags["study"] == "tt.Pendulum-v1.td3.fsp" and run.data.tags["env"] == "Pendulum-v1"
        assert run.data.tags["mlflow.parentRunId"] == parents[0].info.run_id
        assert "objective" in run.data.metrics and "tune_params.layers" in run.data.params
    parent = parents[0]
    assert {"best.layers", "best.units", "best.lr"} <= set(parent.data.params) & set(parent.data.tags)
    assert parent.data.tags["objective_used"] == used and parent.data.tags["objective_normalised"] == \
        str(used == "auc").lower()
    artifacts = {a.path for a in client.list_artifacts(parent.info.run_id)}
    assert "optimization_history.png" in artifacts and "spec.yaml" in artifacts
    assert {"reference/baseline_objective", "reference/default_objective"} <= set(parent.data.metrics)
    # The best is a trial that ran the full length; the stopped ones (the one rule: Optuna's record of each) are
    # tagged and grey, and the study run says how many.
    from orchestrator.tuning import cells, rank

    ranking = rank(study, cells(load_spec(spec))[0])
    best = next(r for r in trials if r.data.tags["trial"] == parent.data.tags["best_trial"])
    assert int(parent.data.tags["best_trial"]) == ranking.best.number and "stopped_by" not in best.data.tags
    stopped = {str(t.number) for t in ranking.stopped}
    assert {r.data.tags["trial"] for r in trials if "stopped_by" in r.data.tags} == stopped
    assert {r.data.tags["trial"] for r in trials if r.data.tags.get("mlflow.runColor") == "#bbbbbb"} == stopped
    assert parent.data.tags["stopped_early"] == str(len(stopped))
    # The tuning experiment's views show the study's trials (tracking.views.StudyView).
    assert "mlflow.sharedViewState.auxrl-study-tt.Pendulum-v1.td3.fsp" in client.get_experiment(exp.experiment_id).tags


@pytest.mark.parametrize(("space", "message"), [
    ("{depth: [1, 2]}", "tune.space (line 8): depth: not tunable"),
    ("{layers: []}", "layers: an empty list of choices"),
    ("{units: [4, 0]}", "units: choices must be positive numbers"),
    ("{layers: [1.5, 2]}", "layers: choices must be whole numbers"),
    ("{lr: {low: 1.0e-3, high: 1.0e-4}}", "tune.space.lr (line 8): low (0.001) must be below high (0.0001)"),
    ("{lr: {low: 0, high: 1.0e-3, log: true}}", "a log range needs low > 0"),
    ("{lr: {low: 1.0e-4, hi: 1.0e-3}}", "tune.space.lr.hi (line 8): unknown key"),
])
def test_invalid_search_spaces_fail_with_the_field_path(tmp_path, space, message):
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.format(space=space, storage=tmp_path / "ray"))
    with pytest.raises(SpecError) as err:
        load_spec(spec)
    assert message in str(err.value)
    assert "(line 8)" in str(err.value) and "list[" not in str(err.value)


def test_spec_without_tune_section_is_refused(tmp_path, capsys):
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.format(space=GOOD_SPACE, storage=tmp_path).split("tune:")[0])
    assert cli.main(["tune", str(spec)]) == 2
    assert "no tune: section" in capsys.readouterr().err
    assert Path(spec).exists()


def test_objective_is_normalised_auc_with_a_baseline_else_the_last_evaluations():
    import numpy as np

    from orchestrator.rules.spec import TuneSpec
    from orchestrator.tuning import objective_of
    from workers.metrics import Reference

    spec = TuneSpec(n_trials=1, space={"layers": [1]}, last_k=2)
    curve = np.array([-1000.0, -600.0, -200.0, -200.0])
    ref = Reference(r0=-1000.0, rmax=-200.0)
    assert objective_of(curve, spec, ref) == pytest.approx(np.mean([0.0, 0.5, 1.0, 1.0]))
    assert objective_of(curve, spec, None) == pytest.approx(-200.0)  # no baseline: last 2 evaluations
    assert objective_of(curve, spec, Reference(r0=0.0, rmax=0.0)) == pytest.approx(-200.0)  # degenerate
    final = TuneSpec(n_trials=1, space={"layers": [1]}, objective="final", last_k=3)
    assert objective_of(curve, final, ref) == pytest.approx(np.mean([-600.0, -200.0, -200.0]))


def test_optuna_dashboard_opens_the_journal_auxrl_tune_writes(tmp_path, monkeypatch):
    """The README's way to browse a study: `optuna-dashboard <storage_path>/optuna/NAME.journal` (the optional
    extra `studies`), in headless Chromium: the study, its best trial and its history are on the page."""
    import shutil
    import subprocess
    import time

    pytest.importorskip("optuna_dashboard")
    dashboard = shutil.which("optuna-dashboard")
    if dashboard is None or not (shutil.which("chromium") and shutil.which("chromedriver")):
        pytest.skip("optuna-dashboard (pip install 'auxrl[studies]') or headless Chromium is missing")
    from selenium.webdriver.common.by import By

    from orchestrator.browse import stop_ui
    from orchestrator.rules.http import http_ok
    from tests.test_browse import chromium, free_port, wait_for

    monkeypatch.chdir(tmp_path)
    spec = tmp_path / "spec.yaml"
    spec.write_text(SPEC.format(space=GOOD_SPACE, storage=tmp_path / "ray"))
    assert cli.main(["tune", str(spec), "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db"]) == 0
    journal = tmp_path / "ray" / "optuna" / "tt.journal"
    best = optuna.load_study(study_name="tt.Pendulum-v1.td3.fsp",
                             storage=optuna.storages.JournalStorage(JournalFileBackend(str(journal)))).best_trial
    port = free_port()
    server = subprocess.Popen([dashboard, str(journal), "--host", "127.0.0.1", "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not http_ok(f"http://127.0.0.1:{port}/api/studies") and time.monotonic() < deadline:
            time.sleep(0.5)
        with chromium() as driver:
            driver.get(f"http://127.0.0.1:{port}/dashboard/studies/0")
            text = wait_for(driver, lambda d: (t := d.find_element(By.TAG_NAME, "body").text) and
                            f"Best Trial (number={best.number})" in t and t, "the study page")
            assert "tt.Pendulum-v1.td3.fsp" in text and "History" in text and f"{best.value}" in text
            shots = Path(__import__("os").environ.get("AUXRL_SCREENSHOTS") or tmp_path)
            shots.mkdir(parents=True, exist_ok=True)
            driver.save_screenshot(str(shots / "tune_dashboard.png"))
    finally:
        stop_ui(server)


def test_auc_on_a_degenerate_baseline_falls_back_to_final_and_says_so_where_the_number_is_shown(
        tmp_path, monkeypatch, capsys, local_ray):
    """A baseline that learns nothing (constant reward) normalises nothing: the study maximises the last
    evaluations instead, and the final lines, the snippet and the study's tags say so."""
    monkeypatch.chdir(tmp_path)
    spec = tmp_path / "spec.yaml"
    text = SPEC.format(space="{units: [4, 8]}", storage=tmp_path / "ray").replace(
        "env: [Pendulum-v1]", "env: ['tests.envs.faulty:ConstantReward-v0']").replace("n_trials: 3", "n_trials: 2")
    spec.write_text(text)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert cli.main(["tune", str(spec), "--tracking-uri", uri]) == 0
    out = capsys.readouterr().out
    assert "objective final (auc could not be normalised (baseline range Rmax - R0 = 0" in out
    assert "-> objective final " in (tmp_path / "tt.best.yaml").read_text()
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("tt")
    study = client.search_runs([exp.experiment_id], "tags.`auxrl.kind` = 'study'")[0]
    assert study.data.tags["objective_used"] == "final" and study.data.tags["objective_normalised"] == "false"
    assert "degenerate" in study.data.tags["objective_note"]


def test_auc_is_normalised_by_a_baseline_the_experiment_already_holds_and_no_baseline_is_run(tmp_path, monkeypatch):
    from mlflow.entities import Metric

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("tt")
    parent = client.create_run(exp_id, run_name="tt", tags={"auxrl.kind": "grid"}).info.run_id
    for seed in (0, 1):
        run = client.create_run(exp_id, tags={"auxrl.kind": "trial", "env": "Pendulum-v1", "algo": "td3",
                                              "aux": "none", "seed": str(seed), "her": "false",
                                              "mlflow.parentRunId": parent}).info.run_id
        client.log_param(run, "steps", "300")
        client.log_batch(run, metrics=[Metric("eval/return", v, 0, step)
                                       for step, v in ((0, -1500.0), (150, -1000.0), (300, -500.0))])
        client.set_terminated(run, "FINISHED")
    spec = tmp_path / "spec.yaml"
    text = SPEC.format(space="{units: [4, 8]}", storage=tmp_path / "ray")
    spec.write_text(text.replace("n_trials: 3", "n_trials: 1"))
    assert cli.main(["tune", str(spec), "--tracking-uri", uri]) == 0
    assert "-> objective auc " in (tmp_path / "tt.best.yaml").read_text()
    assert "R0 -1500, Rmax -500" in (tmp_path / "tt.best.yaml").read_text()
    # The experiment's own baseline normalised it: no baseline was run anywhere; only the default widths (the cell's
    # other reference) were, in the tuner's references experiment.
    everywhere = [e.experiment_id for e in client.search_experiments()]
    assert len(client.search_runs(everywhere, "tags.aux = 'none'")) == 2
    (refs,) = client.search_experiments(filter_string="name LIKE 'tt.tune-references.%'")
    assert sorted(r.data.tags["aux"] for r in client.search_runs([refs.experiment_id])
                  if r.data.tags.get("auxrl.kind") == "trial") == ["fsp", "fsp"]


def test_a_trial_asha_stopped_is_never_ranked_best_against_full_length_ones_without_saying_so():
    """``rank``: the best is the best trial that ran every evaluation; a stopped one that scored higher on its part
    is named in the note. Optuna trials made by hand, as Tune leaves them (the last round is not an intermediate
    value: orchestrator.tuning.ran_full_length)."""
    from optuna.distributions import CategoricalDistribution
    from optuna.trial import create_trial

    from orchestrator.rules.spec import parse_spec
    from orchestrator.tuning import cells, rank

    cell = cells(parse_spec(SPEC.format(space="{units: [4, 8]}", storage="/tmp/unused"), check_envs=False))[0]
    study = optuna.create_study(direction="maximize")
    units = {"units": CategoricalDistribution([4, 8])}
    study.add_trial(create_trial(value=0.5, params={"units": 4}, distributions=units,
                                 intermediate_values={1: 0.1, 2: 0.3}))  # 3 rounds: step 0, 150, 300
    study.add_trial(create_trial(value=0.9, params={"units": 8}, distributions=units, intermediate_values={1: 0.9}))
    ranking = rank(study, cell)
    assert ranking.best.number == 0 and [t.number for t in ranking.stopped] == [1]
    assert ranking.note == ("trial 1 scored 0.9000 on the part ASHA let it run (2 of 3 evaluations): not ranked "
                            "against the full-length ones")
    assert study.best_trial.number == 1  # what Optuna alone would have called best
