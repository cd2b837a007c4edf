"""The recorders besides the grid's: ``StudyRecorder`` (an Optuna study: a parent run, a child run
per Optuna trial) and ``RunRecorder`` (``auxrl run``'s one run, with ``RunHandle``, the record in its
checkpoint directory that lets ``--resume`` continue that run). Both are an ``OutboxRecorder``, as
``GridRecorder`` is, so an outage of the tracking server is met the same way everywhere."""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from mlflow.entities import Metric, Param, RunTag

from orchestrator.rules.errors import redact
from orchestrator.rules.run_flags import run_config_yaml
from orchestrator.rules.state_files import load_state, write_state
from orchestrator.rules.trial_messages import StudyReport
from orchestrator.tracking.counting import recount_experiment
from orchestrator.tracking.outbox import Write, find_run, made_before, metric, send_write
from orchestrator.tracking.recorder_base import OutboxRecorder
from orchestrator.tracking.store import (
    CONFIG_FILE,
    CURVE_FILE,
    DEFAULT_EXPERIMENT,
    MAX_BATCH,
    client_for,
    curve_csv,
    flatten,
    log_params,
    trial_tags,
)
from orchestrator.tracking.uri import resolve_tracking_uri
from orchestrator.tracking.views import StudyView, write_study_views
from workers.config import TrialConfig
from workers.records import (
    EVAL_PREFIX,
    FAILURE_TAG,
    KIND_TAG,
    MAX_TAG_VALUE,
    PARENT_TAG,
    RESUMED_WITH_TAG,
    RUN_COLOR_TAG,
    STUDY_TAG,
    Divergence,
    Kind,
    Status,
    failure_tag,
)

log = logging.getLogger("auxrl")
RUN_FILE = "auxrl-run.json"  # beside an ``auxrl run`` checkpoint: the MLflow run it belongs to (RunHandle)
RUN_FORMAT = 1  # of RUN_FILE; bump when RunHandle changes


@dataclass(frozen=True)
class RunHandle:
    """``auxrl-run.json``: which MLflow run (in which store and experiment) a checkpoint directory's
    trial records into, written when the run is created, so that ``auxrl run --resume`` continues
    that run instead of starting a second one."""

    run_id: str
    tracking_uri: str
    experiment: str
    format: int = RUN_FORMAT

    def write(self, directory: str | os.PathLike) -> None:
        data = asdict(self)
        write_state(Path(directory) / RUN_FILE, data, data.pop("format"))

    @classmethod
    def read(cls, directory: str | os.PathLike) -> RunHandle | None:
        """The directory's handle; None when it has none; a StateFileError (one line) when it cannot be used."""
        path = Path(directory) / RUN_FILE
        remedy = f"remove {directory} to start afresh"
        return load_state(path, cls, RUN_FORMAT, what="the MLflow run its checkpoint records into", remedy=remedy)


def run_exists(tracking_uri: str, run_id: str) -> bool:
    """Whether the store holds run ``run_id`` (not deleted)."""
    from mlflow.exceptions import MlflowException

    try:
        return client_for(tracking_uri).get_run(run_id).info.lifecycle_stage != "deleted"
    except MlflowException:
        return False


class RunRecorder(OutboxRecorder):
    """``auxrl run``'s MLflow run: metrics buffered into batches of at most ``MAX_BATCH``, sent
    through an outbox every ``flush_seconds`` (and at each evaluation and at the end).

    With ``handle_dir`` (the trial's checkpoint directory) the run's ``RunHandle`` is written there
    once the run exists. With ``resume_run`` that run is continued instead of a new one created: set
    RUNNING again, and metric points at steps it already holds (logged after the checkpoint the trial
    resumed from, before it was killed) dropped, so the run keeps one point per step. ``supersedes``:
    a run of the same checkpoint directory killed before its first checkpoint, ended KILLED here if
    it is still RUNNING (its trial starts again from step 0 in this run).
    """

    def __init__(self, cfg: TrialConfig, *, tracking_uri: str | None = None, experiment: str = DEFAULT_EXPERIMENT,
                 flush_seconds: float = 10.0, handle_dir: str | os.PathLike | None = None,
                 resume_run: str | None = None, supersedes: str | None = None):
        super().__init__(resolve_tracking_uri(tracking_uri), experiment, at_once=True)
        self.cfg, self.flush_seconds = cfg, flush_seconds
        self.handle_dir, self.resume_run, self.supersedes = handle_dir, resume_run, supersedes
        self.run_id: str | None = None
        self._logged: dict[str, int] = {}  # metric -> last step the resumed run held before this session
        self._params: dict[str, str] = {}  # the params the run holds (MLflow params never change)
        self._curves: dict[str, list[tuple[int, float]]] = {}  # evaluation metrics, for the artifact curve.csv
        self._pending: list[list] = []
        self._last_flush = time.monotonic()
        self._queue("create", None)
        if self.run_id is None:  # the store does not take even the run: say so now, not after training
            self._outbox.flush(wait=30)

    def log(self, step: int, metrics: Mapping[str, float]) -> None:
        now_ms = int(time.time() * 1000)
        fresh = {key: value for key, value in metrics.items() if step > self._logged.get(key, -1)}
        self._pending.extend(metric(key, value, step, now_ms) for key, value in fresh.items())
        for key, value in fresh.items():
            if key.startswith(EVAL_PREFIX):
                self._curves.setdefault(key, []).append((int(step), float(value)))
        if len(self._pending) >= MAX_BATCH or time.monotonic() - self._last_flush > self.flush_seconds:
            self.flush()

    def flush(self, wait: float = 0.0) -> bool:
        while self._pending:
            chunk, self._pending = self._pending[:MAX_BATCH], self._pending[MAX_BATCH:]
            self._queue("log_batch", None, metrics=chunk)
        self._last_flush = time.monotonic()
        return super().flush(wait)

    def describe(self, params: Mapping[str, str], tags: Mapping[str, str]) -> None:
        """What the trial found out about itself once built (precision used, CPU): params and tags. A
        resumed run keeps the params of its first session (a resume on another machine: its tags say so)."""
        fresh = [[k, v] for k, v in params.items() if k not in self._params]
        self._queue("log_batch", None, params=fresh, tags=list(tags.items()))

    def diverged(self, divergence: Divergence, *, wait: float = 60.0) -> bool:
        """End the run FAILED as diverged (``Divergence.of`` the trial's ``Diverged``): its step, quantity and
        value as tags, its message as the failure reason."""
        self._queue("log_batch", None, tags=divergence.tags())
        return self.finish(Status.FAILED, divergence.reason, wait=wait)

    def finish(self, status: str = Status.FINISHED, reason: str | None = None, *, wait: float = 60.0) -> bool:
        """End the run as FINISHED, FAILED or KILLED (a failure's reason becomes a tag), with its evaluation
        curve as the artifact ``curve.csv``; True once everything reached the store within ``wait`` seconds."""
        if self._curves:
            self._queue("log_text", None, text=curve_csv(self._curves), artifact_file=CURVE_FILE)
        if reason:
            self._queue("log_batch", None, tags=[failure_tag(reason)])
        self.flush()
        self._queue("set_terminated", None, status=status)
        self._queue("recount", None)  # which run of its trial counts now (tracking.counting)
        return self._outbox.flush(wait)

    def _send(self, write: Write) -> None:
        if write.op == "create":
            if self.run_id is None:
                self._reopen() if self.resume_run else self._create()
                recount_experiment(self.client, self.experiment_id)
            return
        if write.op == "recount":
            recount_experiment(self.client, self.experiment_id)
            return
        send_write(self.client, write.key or self.run_id, write)

    def _create(self) -> None:
        cfg = self.cfg
        run_id = self.client.create_run(self.experiment_id, run_name=cfg.run_name, tags=trial_tags(cfg)).info.run_id
        params = flatten(cfg.resolved())
        log_params(self.client, run_id, params.items())
        self.client.log_text(run_id, run_config_yaml(cfg, run_id), CONFIG_FILE)
        self._params, self.run_id = params, run_id
        self._write_handle()
        if self.supersedes and run_exists(self.tracking_uri, self.supersedes) and \
                self.client.get_run(self.supersedes).info.status == Status.RUNNING:
            self._queue("log_batch", self.supersedes, tags=[failure_tag(
                f"killed before its first checkpoint; run again from step 0 as run {run_id}")])
            self._queue("set_terminated", self.supersedes, status=Status.KILLED)

    def _reopen(self) -> None:
        """Continue ``resume_run``: RUNNING again, the last step of each metric it holds, the params it
        lacks (and, as the tag ``auxrl.resumed_with``, the ones this session changed: ``steps`` when a
        resume extends the trial)."""
        run = self.client.get_run(self.resume_run)
        histories = {name: self.client.get_metric_history(run.info.run_id, name) for name in run.data.metrics}
        self._logged = {name: max(m.step for m in history) for name, history in histories.items()}
        self._curves = {name: sorted((m.step, m.value) for m in history) for name, history in histories.items()
                        if name.startswith(EVAL_PREFIX)}
        held, wanted = dict(run.data.params), flatten(self.cfg.resolved())
        log_params(self.client, run.info.run_id, [(k, v) for k, v in wanted.items() if k not in held])
        changed = ", ".join(f"{k}={v} (was {held[k]})" for k, v in wanted.items() if k in held and held[k] != v)
        if changed:
            self.client.set_tag(run.info.run_id, RESUMED_WITH_TAG, changed[:MAX_TAG_VALUE])
        if FAILURE_TAG in run.data.tags:  # why the last session ended (Ctrl-C, a crash) no longer holds
            self.client.delete_tag(run.info.run_id, FAILURE_TAG)
        self.client.update_run(run.info.run_id, status=Status.RUNNING)
        # the config it now runs
        self.client.log_text(run.info.run_id, run_config_yaml(self.cfg, run.info.run_id), CONFIG_FILE)
        self._params, self.run_id = {**wanted, **held}, run.info.run_id
        self._write_handle()

    def _write_handle(self) -> None:
        if self.handle_dir is not None:
            RunHandle(run_id=self.run_id, tracking_uri=redact(self.tracking_uri), experiment=self.experiment).write(
                self.handle_dir)


class StudyRecorder(OutboxRecorder):
    """MLflow side of one Optuna study: a parent run per study, a child run per Optuna trial.

    Trial runs are addressed by key (``trial{number}``); their writes go through an ``Outbox``
    like a grid's, so a tracking outage during tuning loses nothing. What is undelivered when
    the study ends is saved to ``spill_path`` and delivered by the next ``auxrl tune --resume``.
    """

    def __init__(self, *, tracking_uri: str, experiment: str, study: str, cell: TrialConfig,
                 spill_path: str | os.PathLike | None = None):
        super().__init__(tracking_uri, experiment, spill_path=spill_path, at_once=True)
        self.study, self.cell = study, cell
        self.parent_run_id: str | None = None
        self._runs: dict[str, str] = {}

    def open(self, *, spec_text: str, wait: float = 60.0) -> str:
        found = find_run(self.client, self.experiment_id, {KIND_TAG: Kind.STUDY, STUDY_TAG: self.study})
        if found is not None:
            self.parent_run_id = found.info.run_id
            self.client.update_run(self.parent_run_id, status=Status.RUNNING)
        else:
            tags = {**trial_tags(self.cell), KIND_TAG: Kind.STUDY, STUDY_TAG: self.study}
            tags.pop("seed")
            self.parent_run_id = self.client.create_run(self.experiment_id, run_name=f"study {self.study}",
                                                        tags=tags).info.run_id
            self.client.log_text(self.parent_run_id, spec_text, "spec.yaml")
        write_study_views(self.client, self.experiment_id, [StudyView(self.study, self.cell.score_metric)])
        if writes := self._outbox.saved():
            self._outbox.deliver_saved(writes, wait)
        return self.parent_run_id

    def start_trial(self, number: int, params: Mapping[str, Any], seeds: list[int]) -> str:
        """Queue the trial's run; returns the key its later writes use."""
        key = f"trial{number}"
        self._queue("create", key, number=number, params=dict(params), seeds=list(seeds))
        return key

    def log_result(self, key: str, report: StudyReport, logged_steps: set[int]) -> None:
        """The report's objective at its step, and the points of its seed-mean curve not logged yet."""
        now = int(time.time() * 1000)
        metrics = [metric("objective", report.objective, report.env_step, now)]
        for step, value in report.curve:
            if step not in logged_steps:
                metrics.append(metric(f"{report.curve_metric}_seed_mean", value, step, now))
                logged_steps.add(step)
        self._queue("log_batch", key, metrics=metrics)

    def tag(self, key: str, name: str, value: str) -> None:
        self._queue("log_batch", key, tags=[[name, value]])

    def finish(self, key: str, status: str, reason: str | None = None) -> None:
        if reason:
            self.tag(key, *failure_tag(reason))
        self._queue("set_terminated", key, status=status)

    def run_id(self, key: str) -> str | None:
        return self._runs.get(key)

    def _send(self, write: Write) -> None:
        if write.op == "create":
            self._create_run(write, **write.args)
            return
        if write.key not in self._runs:  # a write saved by an earlier session
            found = self._find(write.key)
            if found is None:
                raise ValueError(f"no MLflow run for {self.study}/{write.key}")
            self._runs[write.key] = found
        send_write(self.client, self._runs[write.key], write)

    def _tags_of(self, key: str) -> dict[str, str]:
        """The tags that find a study trial's run."""
        return {PARENT_TAG: self.parent_run_id, "trial": key.removeprefix("trial")}

    def _find(self, key: str) -> str | None:
        found = find_run(self.client, self.experiment_id, self._tags_of(key))
        return None if found is None else found.info.run_id

    def _create_run(self, write: Write, *, number: int, params: Mapping[str, Any], seeds: list[int]) -> None:
        """Create the study trial's run, or take the one an earlier attempt of this write made
        (outbox.made_before)."""
        key = write.key
        if key in self._runs:
            return
        existing = made_before(self.client, self.experiment_id, write, self._tags_of(key))
        if existing is not None:
            self._runs[key] = existing.info.run_id
            return
        cfg = self.cell
        tags = {**trial_tags(cfg), **cfg.cell.tags(",".join(map(str, seeds))), KIND_TAG: Kind.TUNING_TRIAL,
                "study": self.study, "trial": str(number), PARENT_TAG: self.parent_run_id}
        tags.pop(RUN_COLOR_TAG)  # a colour per trial (MLflow's), not the task's: one study's trials are one task
        run_id = self.client.create_run(self.experiment_id, run_name=f"{self.study}/trial{number}",
                                        tags=tags).info.run_id
        log_params(self.client, run_id, flatten({**cfg.resolved(), "tune_params": dict(params)}).items())
        self._runs[key] = run_id

    def close(self, study, *, normalised: bool, wait: float = 300.0, tags: dict[str, str] | None = None,
              best=None, metrics: dict[str, float | None] | None = None) -> bool:
        """Best parameters as params of the study's parent (its figures are drawn by dashboards/).

        First delivers what is queued (waiting up to ``wait`` s for a server that does not
        answer); if that fails, saves it to ``spill_path`` and leaves the parent for the next
        ``--resume``. Returns whether everything was recorded. ``best``: the trial ranked best (default: Optuna's
        best, stopped trials included); ``metrics``: the study's references (None: none to show, not logged).
        """
        if not self.flush(wait):
            count = self.spill()
            log.error("tracking server %s did not take %d writes of study %s; saved in %s for `auxrl tune "
                      "--resume`", self.tracking_uri, count, self.study, self.spill_path)
            return False
        best = best or study.best_trial
        client, run_id = self.client, self.parent_run_id
        # MLflow params are immutable: the first best stays as params; tags always hold the current best.
        logged = client.get_run(run_id).data.params
        params = [Param(f"best.{k}", str(v)) for k, v in best.params.items() if f"best.{k}" not in logged]
        client.log_batch(run_id, params=params,
                         metrics=[Metric("best_objective", float(best.value), int(time.time() * 1000),
                                         len(study.trials)),
                                  *(Metric(k, float(v), int(time.time() * 1000), len(study.trials))
                                    for k, v in (metrics or {}).items() if v is not None)],
                         tags=[RunTag("objective_normalised", str(normalised).lower()),
                               *(RunTag(k, v[:MAX_TAG_VALUE]) for k, v in (tags or {}).items()),
                               RunTag("best_trial", str(best.number)),
                               *(RunTag(f"best.{k}", str(v)) for k, v in best.params.items())])
        client.set_terminated(run_id, status=Status.FINISHED)
        return True
