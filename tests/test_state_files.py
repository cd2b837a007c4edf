"""One behaviour for every state file auxrl keeps beside its work (issue 48): written atomically, read back, and
refused in one line naming the file and what to do where it is cut short, not an object, or of another format."""

from __future__ import annotations

import json

import pytest

from orchestrator.cluster.local import LocalCluster
from orchestrator.grid_state import GRID_FILE, GridState
from orchestrator.rules.state_files import StateFileError
from orchestrator.tracking.recorders import RUN_FILE, RunHandle

BROKEN = {"cut short": '{"grid": "g", "dig', "not an object": "[1, 2, 3]", "a newer format": '{"format": 99}'}


def _grid(folder):
    GridState("g", "abc", "sqlite:///x.db", "run1").write(str(folder))
    return GridState.read(str(folder))


def _run(folder):
    RunHandle("run1", "sqlite:///x.db", "auxrl").write(folder)
    return RunHandle.read(folder)


@pytest.mark.parametrize(("make", "name"), [(_grid, GRID_FILE), (_run, RUN_FILE)])
def test_a_state_file_round_trips_and_a_broken_one_is_one_line_naming_it(tmp_path, make, name):
    assert make(tmp_path) is not None
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # written atomically: no temporary file left
    reader = GridState.read if name == GRID_FILE else RunHandle.read
    for why, text in BROKEN.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(StateFileError) as err:
            reader(str(tmp_path))
        line = str(err.value)
        assert str(tmp_path / name) in line and "\n" not in line and "remove" in line, (why, line)


def test_the_clusters_file_is_read_the_same_way_and_an_older_one_without_a_format_still_reads(tmp_path):
    (tmp_path / "cluster.json").write_text(json.dumps({"ports": {"mlflow": 5999}}))  # written before formats
    assert LocalCluster(tmp_path).ports.mlflow == 5999
    for text in BROKEN.values():
        (tmp_path / "cluster.json").write_text(text)
        with pytest.raises(StateFileError, match=r"cluster\.json"):
            LocalCluster(tmp_path)
