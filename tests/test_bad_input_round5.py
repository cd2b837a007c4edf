"""Bad input and faults, round 5 (issue 47): a record the store cannot keep is refused before anything runs, and
one file of a SQLite store has one spelling, whichever way its URI was written."""

from __future__ import annotations

import pytest
from mlflow.tracking import MlflowClient

from orchestrator.tracking.store import TrackingError, resolve_tracking_uri, sqlite_file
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
