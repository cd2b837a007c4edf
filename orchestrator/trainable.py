"""The Ray Tune function trainable: one auxrl trial, reporting at every evaluation.

Runs on the workers; it never talks to MLflow. Every report carries the metric records made
since the previous report (train/aux/time every ``log_every`` steps, the evaluation itself),
and a checkpoint when ``checkpoint_every`` steps have passed since the last one, and at the
end (``checkpoint_due``). A retried trial restarts from its last checkpoint, so records between
that checkpoint and the crash are reported again; the driver drops points it already logged.

A trial that diverges (workers.guards) does not raise to Tune: a retry from its last checkpoint
would diverge again. Its last report says why (``divergence``) and the driver records it FAILED.
The first report of each start carries what the trial found out about itself (``TrialStart``: its
``run_params``, precision used, CPU model and ISA, and ``run_tags``, why ``precision: auto`` fell back
to fp32, for its MLflow run; and ``notes``, lines for the driver to print: the worker's own log does
not reach the user's terminal). The reports' shape: orchestrator/rules/trial_messages.py.

A checkpoint that does not load (a corrupt or deleted file) is not the end of the trial: it resumes
from the newest older checkpoint of the trial that loads (orchestrator/checkpoints.py) and its first
report says so. With none readable it fails, naming each checkpoint and why.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from ray import tune

from orchestrator.checkpoints import name_of, older_checkpoints
from orchestrator.rules.errors import first_line
from orchestrator.rules.trial_messages import Records, TrialAssignment, TrialReport, TrialStart
from workers.config import TrialConfig, checkpoint_due, checkpoint_interval
from workers.guards import Diverged
from workers.records import Divergence
from workers.trial import CHECKPOINT_FILE, Evaluation, Trial


def run_trial_on_tune(config: dict[str, Any], assignments: dict[str, dict[str, Any]] | None = None) -> None:
    assignment = TrialAssignment.from_config(config, assignments)
    cfg = TrialConfig.model_validate(assignment.trial)
    checkpoint_every = checkpoint_interval(cfg, assignment.checkpoint_every)
    # The buffer's segments live beside the grid's Tune storage (the same path on every node), outside
    # the checkpoint directories: each checkpoint writes only what was added since the last one.
    segments = assignment.segments_dir
    checkpoint = tune.get_checkpoint()
    trial, notes = (Trial(cfg), []) if checkpoint is None else _restored(cfg, checkpoint, segments)
    records: Records = []
    start: TrialStart | None = TrialStart(run_params=trial.run_params, run_tags=trial.run_tags, notes=notes,
                                          resumed_from=trial.step)

    def on_evaluation(current: Trial, evaluation: Evaluation) -> None:
        nonlocal records, start
        result = TrialReport(env_step=current.step, records=records, eval_return=evaluation.ret,
                             start=start).to_result()
        records, start = [], None
        if not checkpoint_due(current.step, current.last_checkpoint, checkpoint_every, cfg.steps):
            tune.report(result)
            return
        with tempfile.TemporaryDirectory() as directory:
            current.save(Path(directory) / CHECKPOINT_FILE, segments=segments)
            tune.report(result, checkpoint=tune.Checkpoint.from_directory(directory))

    try:
        trial.run(lambda step, metrics: records.append((step, metrics)), progress=False, on_evaluation=on_evaluation)
    except Diverged as err:
        tune.report(TrialReport(env_step=trial.step, records=records, start=start,
                                divergence=Divergence.of(err)).to_result())
    finally:
        trial.close()


class NoReadableCheckpoint(RuntimeError):
    """None of a trial's checkpoints loads (the message names each and why)."""


def _restored(cfg: TrialConfig, checkpoint: tune.Checkpoint, segments: str | None) -> tuple[Trial, list[str]]:
    """The trial restored from ``checkpoint``, else from the newest older one that loads; and the note
    saying which it skipped. A failed load may leave a trial half-restored: each try builds it anew."""
    failures = []
    for candidate in [checkpoint, *older_checkpoints(checkpoint)]:
        trial = Trial(cfg)
        try:
            with candidate.as_directory() as directory:
                trial.load(Path(directory) / CHECKPOINT_FILE, segments=segments)
        except Exception as err:
            trial.close()
            failures.append(f"{name_of(candidate.path)} unreadable ({first_line(err, 160)})")
            continue
        notes = [f"{'; '.join(failures)}: resuming from {name_of(candidate.path)}"] if failures else []
        return trial, notes
    raise NoReadableCheckpoint(f"no checkpoint of this trial loads: {'; '.join(failures)}")
