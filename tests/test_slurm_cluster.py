"""tests/slurm.py's single-node Slurm, started for real: a three-task ``sbatch --array`` runs each task once,
with its own ``SLURM_ARRAY_TASK_ID``, what a grid sharded over a job array relies on. Skipped, with the
reason, where Slurm cannot start (slurm-wlm or munge not installed, not root)."""

from __future__ import annotations

from tests.slurm import slurm_fixture  # noqa: F401 (the fixture "cluster")


def test_a_job_array_runs_each_task_once_with_its_own_index(cluster, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    job = cluster.sbatch(f'#!/bin/sh\necho "$SLURM_ARRAY_TASK_ID" > {out}/task-$SLURM_ARRAY_TASK_ID\n',
                         "--array=1-3", f"--output={out}/%A_%a.log")
    states = cluster.wait(job, timeout=120)
    assert states == {"1": "COMPLETED", "2": "COMPLETED", "3": "COMPLETED"}
    written = sorted(p.name for p in out.glob("task-*"))
    assert written == ["task-1", "task-2", "task-3"]
    assert [(out / name).read_text().strip() for name in written] == ["1", "2", "3"]
