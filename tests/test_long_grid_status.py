"""scripts/long-grid status of a grid that is starting (issue 49, item 5): while its worktree installs its .venv it
says STARTING with where the install logs, never "not running" (which reads as stopped), and once its starter is
gone without a driver it says NOT RUNNING again. Fast: a worktree as long-grid writes it, no install."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _status(runs: Path, directory: Path) -> str:
    out = subprocess.run([str(ROOT / "scripts" / "long-grid"), "status", str(directory)], cwd=ROOT,
                         env={**os.environ, "AUXRL_RUNS": str(runs)}, capture_output=True, text=True, timeout=60)
    return out.stdout + out.stderr


def test_a_grid_installing_its_venv_is_starting_and_one_whose_starter_died_is_not_running(tmp_path):
    directory = tmp_path / "lg_tiny-abc1234"
    directory.mkdir()
    (directory / ".long-grid").write_text("spec=experiments/smoke.yaml\ngrid=lg_tiny\ncommit=abc1234\n"
                                          "started=2026-12-25 10:00:00 UTC\n")
    starter = subprocess.Popen(["sleep", "60"])
    try:
        (directory / ".long-grid.starting").write_text(f"{starter.pid} 2026-12-25 10:00:01 UTC\n")
        said = _status(tmp_path, directory)
        assert "long-grid: STARTING in" in said and "since 2026-12-25 10:00:01 UTC" in said and "install.log" in said
        assert "NOT RUNNING" not in said
    finally:
        starter.kill()
        starter.wait()
    said = _status(tmp_path, directory)
    assert "long-grid: NOT RUNNING in" in said and "STARTING" not in said
