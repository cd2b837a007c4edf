"""The Ray Tune function trainable: one auxrl trial, reporting at every evaluation.

Runs on the workers; it never talks to MLflow. Every report carries the metric records made
since the previous report (train/aux/time every ``log_every`` steps, the evaluation itself),
and a checkpoint when ``checkpoint_every`` steps have passed since the last one (and at the
end). A retried trial restarts from its last checkpoint, so records between that checkpoint
and the crash are reported again; the driver drops points it already logged.

A trial that diverges (workers.guards) does not raise to Tune: a retry from its last checkpoint
would diverge again. Its last report says ``diverged`` (the reason) and the driver records it
FAILED. The first report carries the trial's ``run_params`` (precision used, CPU model and ISA)
and ``run_tags`` (why ``precision: auto`` fell back to fp32) for its MLflow run.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from ray import tune

from workers.config import TrialConfig, checkpoint_interval
from workers.guards import Diverged
from workers.trial import CHECKPOINT_FILE, Evaluation, Trial


def run_trial_on_tune(config: dict[str, Any]) -> None:
    grid = config["grid"]
    cfg = TrialConfig.model_validate(grid["trial"])
    checkpoint_every = checkpoint_interval(cfg, grid.get("checkpoint_every"))
    # The buffer's segments live beside the grid's Tune storage (the same path on every node), outside
    # the checkpoint directories: each checkpoint writes only what was added since the last one.
    segments = grid.get("segments_dir")
    trial = Trial(cfg)
    checkpoint = tune.get_checkpoint()
    if checkpoint is not None:
        with checkpoint.as_directory() as directory:
            trial.load(Path(directory) / CHECKPOINT_FILE, segments=segments)
    records: list[tuple[int, dict[str, float]]] = []
    last_checkpoint = trial.step
    described = {"run_params": trial.run_params, "run_tags": trial.run_tags}

    def on_evaluation(current: Trial, evaluation: Evaluation) -> None:
        nonlocal records, last_checkpoint, described
        result = {"env_step": current.step, "eval_return": evaluation.ret, "records": records, **described}
        records, described = [], {}
        due = current.step - last_checkpoint >= checkpoint_every or current.step >= cfg.steps
        if not due or current.step == 0:
            tune.report(result)
            return
        with tempfile.TemporaryDirectory() as directory:
            current.save(Path(directory) / CHECKPOINT_FILE, segments=segments)
            last_checkpoint = current.step
            tune.report(result, checkpoint=tune.Checkpoint.from_directory(directory))

    try:
        trial.run(lambda step, metrics: records.append((step, metrics)), progress=False, on_evaluation=on_evaluation)
    except Diverged as err:
        tune.report({"env_step": trial.step, "records": records, **described, "diverged": str(err),
                     "diverged_at": err.step})
    finally:
        trial.close()
