"""``--reuse-baseline-from GRID`` (orchestrator.tracking.reuse): a second grid that differs from a first only in
what a baseline does not train with (OFENet's width) takes the first's baseline runs instead of running them; the
dry run says which and why not, and the report and ``report A B`` say so. A real local Ray and SQLite store."""

from __future__ import annotations

from pathlib import Path

from mlflow.tracking import MlflowClient

from commands import main as cli
from orchestrator.rules.spec import parse_spec
from orchestrator.tracking.reuse import difference
from tests.test_grid import spec_text


def write(tmp_path: Path, name: str, *, seeds: str, units: int = 4, steps: int = 300) -> Path:
    text = spec_text(name, algos="[td3]", seeds=seeds, steps=steps).replace("ofenet: {units: 4}",
                                                                             f"ofenet: {{units: {units}}}")
    path = tmp_path / f"{name}.yaml"
    path.write_text(text + f"execution: {{storage_path: {tmp_path / 'ray'}, max_failures: 1}}\n")
    return path


def trial_runs(uri: str, grid: str) -> dict[str, object]:
    client = MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name(grid)
    return {r.data.tags["auxrl.trial_key"]: r for r in client.search_runs(
        [experiment.experiment_id], "tags.`auxrl.kind` = 'trial'")}


def dry_run_after(tmp_path, capsys, source: str, first: dict, second: tuple[str, dict]) -> tuple[str, Path, str]:
    """Grid ``source`` run (``write``'s settings ``first``), then the dry run of a second grid that reuses its baseline:
    the store's URI, the second spec's path and what the dry run printed."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert cli.main(["submit", str(write(tmp_path, source, **first)), "--tracking-uri", uri, "--no-progress"]) == 0
    spec = write(tmp_path, second[0], **second[1])
    capsys.readouterr()
    assert cli.main(["submit", str(spec), "--dry-run", "--reuse-baseline-from", source, "--tracking-uri", uri]) == 0
    return uri, spec, capsys.readouterr().out


def test_what_makes_a_run_not_a_trials_baseline_is_named_param_by_param():
    spec = parse_spec(spec_text("a", algos="[td3]", seeds="[0]"), check_envs=False)
    cfg = next(c for c in spec.trials() if c.aux == "none")
    from orchestrator.tracking.store import flatten

    params = flatten(cfg.resolved())
    assert difference(params, cfg) is None
    assert difference({**params, "checkpoint_every": "5000", "cpu_model": "AMD EPYC"}, cfg) is None  # neutral
    assert difference({**params, "steps": "600"}, cfg) == "steps = 300 here, 600 there"
    assert difference({k: v for k, v in params.items() if k != "td3.lr"}, cfg) == \
        "td3.lr = 0.0003 here, not recorded there"
    assert difference({**params, "ofenet.units": "4"}, cfg) == "ofenet.units = 4 there, not a param here"


def test_a_wider_ofenet_grid_takes_the_first_grids_baseline_runs_and_says_so(tmp_path, local_ray, capsys):
    # The dry run: seed 0's baseline is taken, seed 1's has no run there and runs; only what runs is priced.
    uri, second, out = dry_run_after(tmp_path, capsys, "narrow", {"seeds": "[0]"},
                                     ("wide", {"seeds": "[0, 1]", "units": 8}))
    assert "--reuse-baseline-from narrow: 1 of the grid's 2 baseline trials taken from grid narrow's runs" in out
    assert "runs afresh: Pendulum-v1/td3/none/seed1/her0: grid narrow has no counted run of this cell and seed" in out
    assert "\n3 trials, 900 env steps in all" in out

    assert cli.main(["submit", str(second), "--reuse-baseline-from", "narrow", "--tracking-uri", uri,
                     "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "4 trials finished, 1 baseline trials taken from grid narrow (not run)" in out
    narrow, wide = trial_runs(uri, "narrow"), trial_runs(uri, "wide")
    source, taken = narrow["Pendulum-v1/td3/none/seed0/her0"], wide["Pendulum-v1/td3/none/seed0/her0"]
    assert taken.data.tags["auxrl.reused_from"] == source.info.run_id
    assert taken.data.tags["auxrl.reused_from_grid"] == "narrow"
    assert taken.data.tags["auxrl.counted"] == "true" and taken.info.status == "FINISHED"
    assert taken.data.tags["mlflow.parentRunId"] != source.data.tags["mlflow.parentRunId"]  # the new grid's run
    client = MlflowClient(tracking_uri=uri)
    history = {run.info.run_id: [(m.step, m.value) for m in sorted(client.get_metric_history(
        run.info.run_id, "eval/return"), key=lambda m: m.step)] for run in (source, taken)}
    assert history[source.info.run_id] == history[taken.info.run_id]  # its curve, not a new training
    assert taken.data.params == source.data.params  # what it trained with, machine params included
    # The trials run here were trained here: none of them is a copy.
    assert all("auxrl.reused_from" not in r.data.tags for k, r in wide.items() if k != taken.data.tags[
        "auxrl.trial_key"])
    # The grid's scores are its own: the taken run is scored as its grid's others are (all of the group or, where
    # this short baseline is degenerate, none), and by metrics logged here, not copied.
    assert len({r.data.tags.get("auxrl.scored") for r in wide.values()}) == 1
    assert ("norm_max_return" in taken.data.metrics) == (wide["Pendulum-v1/td3/fsp/seed0/her0"].data.tags.get(
        "auxrl.scored") == "true")
    assert taken.data.tags.get("auxrl.commit") == source.data.tags.get("auxrl.commit")  # the code that trained it

    assert cli.main(["report", "wide", "--tracking-uri", uri, "--out", str(tmp_path / "report")]) == 0
    out = capsys.readouterr().out
    assert "1 baseline runs are grid narrow's (Pendulum-v1 td3 s0): taken by --reuse-baseline-from narrow" in out
    assert cli.main(["report", "narrow", "wide", "--tracking-uri", uri, "--out", str(tmp_path / "cmp")]) == 0
    out = capsys.readouterr().out
    assert "ofenet.units: narrow 4 | wide 8" in out
    assert "1 baseline runs are grid narrow's (--reuse-baseline-from narrow), not trained here" in out


def test_a_baseline_that_trained_otherwise_runs_afresh_and_bad_uses_are_refused(tmp_path, local_ray, capsys):
    uri, longer, out = dry_run_after(tmp_path, capsys, "short", {"seeds": "[0]", "steps": 200},
                                     ("long", {"seeds": "[0]", "steps": 300}))
    assert "0 of the grid's 1 baseline trials taken" in out
    assert "runs afresh: Pendulum-v1/td3/none/seed0/her0: steps = 300 here, 200 there" in out
    # A grid the store does not hold, and the flag where it cannot apply: one line each, exit 2, nothing started.
    assert cli.main(["submit", str(longer), "--dry-run", "--reuse-baseline-from", "nosuch", "--tracking-uri",
                     uri]) == 2
    assert "--reuse-baseline-from nosuch: no grid 'nosuch' in" in capsys.readouterr().err
    assert cli.main(["submit", str(longer), "--shard", "1/2", "--reuse-baseline-from", "short"]) == 2
    assert "not a shard's" in capsys.readouterr().err
    assert cli.main(["submit", str(longer), "--resume", "--reuse-baseline-from", "short"]) == 2
    assert "applies when a grid starts" in capsys.readouterr().err


