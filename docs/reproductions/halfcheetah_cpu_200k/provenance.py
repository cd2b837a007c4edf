"""Record the machine and code of the 200k HalfCheetah grid on its runs, after the fact.

That grid ran at f53f612, from a clean git worktree of that commit, before auxrl logged a run's CPU,
bf16 ISA, precision and commit (6fb7720 and later log them as each run starts). This writes what is
known of each of its trial runs and its parent run, so that the report's "Machine and code" section
says it, and marks every run it wrote with ``auxrl.provenance`` saying how it was known:

- ``auxrl.commit``: the commit the grid's worktree was at (``store.code_commit`` of the worktree, refused
  if it has uncommitted changes to tracked files);
- ``precision_used``: read from the run's own ``train/bf16_matmuls`` metric (1: bf16, 0: fp32), which
  f53f612 logged as what ``precision: auto`` chose; a run without it is left without the param;
- ``cpu_model`` and ``cpu_isa``: this machine's, given only with ``--this-machine-ran-it`` (the whole
  grid ran on this VM, within one boot: its first Tune state is from after the boot).

Run once, with the repository's virtual environment, after the grid has ended::

    .venv/bin/python docs/reproductions/halfcheetah_cpu_200k/provenance.py \
        --tracking-uri sqlite:////work/hc200k/mlflow.db --worktree /work/hc200k --this-machine-ran-it
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from mlflow.tracking import MlflowClient

from orchestrator.tracking.store import code_commit
from workers.device import hardware
from workers.records import COMMIT_TAG, DIRTY_TAG

EXPERIMENT = "halfcheetah_cpu"


def worktree_commit(path: str) -> str:
    tags = code_commit(Path(path))
    if COMMIT_TAG not in tags:
        raise SystemExit(f"{path} is not the top of a git checkout")
    if DIRTY_TAG in tags:
        raise SystemExit(f"{path} has uncommitted changes: its commit alone does not say what ran")
    return tags[COMMIT_TAG]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tracking-uri", required=True)
    parser.add_argument("--worktree", required=True, help="the git worktree the grid ran from")
    parser.add_argument("--this-machine-ran-it", action="store_true",
                        help="record this machine's CPU model and bf16 ISA as the runs'")
    args = parser.parse_args()

    commit = worktree_commit(args.worktree)
    client = MlflowClient(args.tracking_uri)
    experiment = client.get_experiment_by_name(EXPERIMENT)
    if experiment is None:
        raise SystemExit(f"no experiment {EXPERIMENT} in {args.tracking_uri}")
    runs = client.search_runs([experiment.experiment_id], max_results=10_000)
    how = [f"{COMMIT_TAG} from the grid's worktree ({commit[:7]}, clean)",
           "precision_used from the run's train/bf16_matmuls metric"]
    if args.this_machine_ran_it:
        how.append("cpu_model and cpu_isa of the VM the grid ran on")
    note = "recorded after the run by docs/reproductions/halfcheetah_cpu_200k/provenance.py: " + "; ".join(how)
    for run in runs:
        kind = run.data.tags.get("auxrl.kind")
        if kind not in ("trial", "grid"):
            continue
        client.set_tag(run.info.run_id, COMMIT_TAG, commit)
        client.set_tag(run.info.run_id, "auxrl.provenance", note)
        if kind != "trial":
            continue
        params = run.data.params
        history = client.get_metric_history(run.info.run_id, "train/bf16_matmuls")
        if history and "precision_used" not in params:
            values = {m.value for m in history}
            if len(values) != 1:
                raise SystemExit(f"run {run.info.run_id} logged both precisions: {sorted(values)}")
            client.log_param(run.info.run_id, "precision_used", "bf16" if values == {1.0} else "fp32")
        if args.this_machine_ran_it:
            for key, value in hardware(torch.device("cpu")).items():  # the params a trial logs of its CPU
                if key not in params:
                    client.log_param(run.info.run_id, key, value)
        print(run.info.run_name, run.info.status)


if __name__ == "__main__":
    main()
