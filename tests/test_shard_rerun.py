"""A part of a grid run again where the store holds finished runs of some of its trials (orchestrator.driver): a
real local Ray and SQLite store, without the tracking server tests/test_shards.py shares between its tests."""

from __future__ import annotations

from mlflow.tracking import MlflowClient

from commands import main as cli
from tests.test_reuse import trial_runs, write


def test_a_shard_run_again_with_one_of_its_runs_gone_runs_that_one_only(tmp_path, local_ray, capsys):
    """A part run again (its Tune state gone, as on another machine) runs only the trials the store has no finished
    run of: Tune's trials are chosen after those are left out (orchestrator.driver)."""
    import shutil

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    spec = write(tmp_path, "parts", seeds="[0, 1]")
    assert cli.main(["submit", str(spec), "--shard", "1/2", "--tracking-uri", uri, "--no-progress"]) == 0
    runs = trial_runs(uri, "parts")
    assert len(runs) == 2
    gone = sorted(runs)[0]
    MlflowClient(tracking_uri=uri).delete_run(runs[gone].info.run_id)
    shutil.rmtree(tmp_path / "ray" / "parts.shard-1-of-2")
    capsys.readouterr()
    assert cli.main(["submit", str(spec), "--shard", "1/2", "--tracking-uri", uri, "--no-progress"]) == 0
    assert "2 trials finished, 1 of them earlier in this store (not run again)" in capsys.readouterr().out
    again = trial_runs(uri, "parts")
    assert sorted(again) == sorted(runs) and again[gone].info.run_id != runs[gone].info.run_id
    kept = next(k for k in runs if k != gone)
    assert again[kept].info.run_id == runs[kept].info.run_id  # not trained twice
