"""MLflow tracking: the only module that imports mlflow.

One MLflow run per trial (children of one parent run per grid), named
``{env}/{algo}/{aux}/seed{seed}``, tagged with the grid axes, with the whole resolved config as
dotted params. Metrics are buffered and sent with
``log_batch`` (at most 1000 per request), never one request per key.
"""

from __future__ import annotations

import csv
import io
import os
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient

from workers.config import TrialConfig
from workers.metrics import Curve, Reference, baseline_reference, normalized_max_return, se80

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
DEFAULT_EXPERIMENT = "auxrl"
MAX_BATCH = 1000  # MLflow's limit of metrics per log_batch request
MAX_PARAMS_PER_BATCH = 100  # MLflow's limit of params per log_batch request
AXIS_TAGS = ("env", "algo", "aux", "seed", "her")


def resolve_tracking_uri(uri: str | None = None) -> str:
    """``--tracking-uri`` wins over ``MLFLOW_TRACKING_URI``, which wins over ./mlflow.db."""
    uri = uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        # Make the relative sqlite path absolute so that workers in other directories agree.
        uri = "sqlite:///" + str(Path(uri.removeprefix("sqlite:///")).resolve())
    return uri


def flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """{'ofenet': {'layers': 8}} -> {'ofenet.layers': '8'}."""
    out: dict[str, str] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = str(value)
    return out


def trial_tags(cfg: TrialConfig) -> dict[str, str]:
    return {
        "env": cfg.env, "algo": cfg.algo, "aux": cfg.aux, "seed": str(cfg.seed), "her": str(cfg.her).lower(),
        "env_resolved": cfg.resolved_env, "auxrl.kind": "trial",
    }


class TrialRun:
    """An open MLflow run that buffers metrics and flushes them in batches."""

    def __init__(self, client: MlflowClient, run_id: str, *, flush_seconds: float = 10.0):
        self.client, self.run_id = client, run_id
        self.flush_seconds = flush_seconds
        self._pending: list[Metric] = []
        self._last_flush = time.monotonic()

    def log(self, step: int, metrics: Mapping[str, float], *, flush: bool = False) -> None:
        now_ms = int(time.time() * 1000)
        self._pending.extend(Metric(key, float(value), now_ms, int(step)) for key, value in metrics.items())
        if flush or len(self._pending) >= MAX_BATCH or time.monotonic() - self._last_flush > self.flush_seconds:
            self.flush()

    def flush(self) -> None:
        while self._pending:
            chunk, self._pending = self._pending[:MAX_BATCH], self._pending[MAX_BATCH:]
            self.client.log_batch(self.run_id, metrics=chunk)
        self._last_flush = time.monotonic()

    def set_tags(self, tags: Mapping[str, str]) -> None:
        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def finish(self, status: str = "FINISHED", reason: str | None = None) -> None:
        """End the run as FINISHED, FAILED or KILLED; a failure's reason becomes a tag."""
        self.flush()
        if reason:
            self.set_tags({"failure_reason": reason[:5000]})
        self.client.set_terminated(self.run_id, status=status)


def get_or_create_experiment(client: MlflowClient, name: str) -> str:
    experiment = client.get_experiment_by_name(name)
    if experiment is not None:
        if experiment.lifecycle_stage == "deleted":
            client.restore_experiment(experiment.experiment_id)
        return experiment.experiment_id
    return client.create_experiment(name)


def start_trial_run(cfg: TrialConfig, *, tracking_uri: str | None = None, experiment: str = DEFAULT_EXPERIMENT,
                    extra_tags: Mapping[str, str] | None = None) -> TrialRun:
    client = MlflowClient(tracking_uri=resolve_tracking_uri(tracking_uri))
    experiment_id = get_or_create_experiment(client, experiment)
    tags = {**trial_tags(cfg), **(extra_tags or {})}
    run = client.create_run(experiment_id, run_name=cfg.run_name, tags=tags)
    params = flatten(cfg.resolved())
    _log_params(client, run.info.run_id, params.items())
    return TrialRun(client, run.info.run_id)


def _log_params(client: MlflowClient, run_id: str, params: Iterable[tuple[str, str]]) -> None:
    items = [Param(k, v) for k, v in params]
    for i in range(0, len(items), MAX_PARAMS_PER_BATCH):
        client.log_batch(run_id, params=items[i:i + MAX_PARAMS_PER_BATCH])



SCORE_METRICS = ("eval/success_rate", "eval/return")  # goal envs are scored by success rate (Sect. 4.3)


class GridRecorder:
    """Records a grid in MLflow from the driver: one parent run, one child run per trial key.

    A trial's run is found again by its deterministic key (tag ``auxrl.trial_key`` under the
    grid's parent run), so retries and resumes continue it instead of creating a second one,
    and metric points at steps already logged are dropped. Picklable (Tune stores callbacks
    with the experiment): the client and caches are rebuilt after unpickling.
    """

    def __init__(self, *, tracking_uri: str, experiment: str, grid_name: str, digest: str,
                 trials: Mapping[str, TrialConfig]):
        self.tracking_uri = tracking_uri
        self.experiment = experiment
        self.grid_name = grid_name
        self.digest = digest
        self.trials = dict(trials)
        self.parent_run_id: str | None = None
        self._reset_caches()

    def _reset_caches(self) -> None:
        self._client: MlflowClient | None = None
        self._experiment_id: str | None = None
        self._run_ids: dict[str, str] = {}
        self._last_step: dict[str, dict[str, int]] = {}

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        for key in ("_client", "_experiment_id", "_run_ids", "_last_step"):
            state.pop(key, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._reset_caches()

    @property
    def client(self) -> MlflowClient:
        if self._client is None:
            self._client = MlflowClient(tracking_uri=self.tracking_uri)
        return self._client

    @property
    def experiment_id(self) -> str:
        if self._experiment_id is None:
            self._experiment_id = get_or_create_experiment(self.client, self.experiment)
        return self._experiment_id

    def open_parent(self, *, spec_text: str, resume: bool) -> str:
        """Create the grid's parent run (or, on resume, find the latest one of this grid)."""
        if resume:
            found = self.client.search_runs(
                [self.experiment_id],
                filter_string=f"tags.`auxrl.kind` = 'grid' and tags.`auxrl.grid` = '{self.grid_name}' "
                              f"and tags.`auxrl.spec_digest` = '{self.digest}'",
                order_by=["attributes.start_time DESC"], max_results=1,
            )
            if found:
                self.parent_run_id = found[0].info.run_id
                self.client.update_run(self.parent_run_id, status="RUNNING")
                return self.parent_run_id
        run = self.client.create_run(self.experiment_id, run_name=self.grid_name, tags={
            "auxrl.kind": "grid", "auxrl.grid": self.grid_name, "auxrl.spec_digest": self.digest,
            "auxrl.trials": str(len(self.trials)),
        })
        self.parent_run_id = run.info.run_id
        self.client.log_text(self.parent_run_id, spec_text, "spec.yaml")
        return self.parent_run_id

    def _find_child(self, key: str):
        runs = self.client.search_runs(
            [self.experiment_id],
            filter_string=f"tags.`mlflow.parentRunId` = '{self.parent_run_id}' and tags.`auxrl.trial_key` = '{key}'",
            max_results=2,
        )
        return runs[0] if runs else None

    def run_id(self, key: str) -> str:
        """The trial's run: cached, else found under the parent, else created."""
        if key in self._run_ids:
            return self._run_ids[key]
        existing = self._find_child(key)
        if existing is not None:
            run_id = existing.info.run_id
            self._last_step[key] = {
                metric: max(m.step for m in self.client.get_metric_history(run_id, metric))
                for metric in existing.data.metrics
            }
        else:
            cfg = self.trials[key]
            tags = {**trial_tags(cfg), "auxrl.trial_key": key, "mlflow.parentRunId": self.parent_run_id,
                    "auxrl.grid": self.grid_name}
            run_id = self.client.create_run(self.experiment_id, run_name=cfg.run_name, tags=tags).info.run_id
            _log_params(self.client, run_id, flatten(cfg.resolved()).items())
            self._last_step[key] = {}
        self._run_ids[key] = run_id
        return run_id

    def start(self, key: str) -> None:
        self.client.update_run(self.run_id(key), status="RUNNING")

    def log_records(self, key: str, records: Iterable[tuple[int, Mapping[str, float]]]) -> int:
        """Log (step, metrics) records in batches, dropping points at steps already logged."""
        run_id = self.run_id(key)
        last = self._last_step.setdefault(key, {})
        now_ms = int(time.time() * 1000)
        fresh: list[Metric] = []
        for step, metrics in records:
            for name, value in metrics.items():
                if step > last.get(name, -1):
                    fresh.append(Metric(name, float(value), now_ms, int(step)))
                    last[name] = int(step)
        for i in range(0, len(fresh), MAX_BATCH):
            self.client.log_batch(run_id, metrics=fresh[i:i + MAX_BATCH])
        return len(fresh)

    def finish(self, key: str, status: str, reason: str | None = None) -> None:
        run_id = self.run_id(key)
        if reason:
            self.client.set_tag(run_id, "failure_reason", reason[:5000])
        self.client.set_terminated(run_id, status=status)

    def tag(self, key: str, name: str, value: str) -> None:
        self.client.set_tag(self.run_id(key), name, value)

    def children(self) -> list:
        return self.client.search_runs(
            [self.experiment_id], filter_string=f"tags.`mlflow.parentRunId` = '{self.parent_run_id}'",
            max_results=5000,
        )

    def _curve(self, run) -> tuple[str, Curve] | None:
        for metric in SCORE_METRICS:
            if metric in run.data.metrics:
                history = sorted(self.client.get_metric_history(run.info.run_id, metric), key=lambda m: m.step)
                return metric, Curve.of([m.step for m in history], [m.value for m in history])
        return None

    def score(self) -> list[dict[str, Any]]:
        """SE80 and normalised max return for every finished run whose group's baseline is complete.

        Returns one summary row per trial of the grid (scored or not), for the parent's CSV.
        """
        children = {run.data.tags.get("auxrl.trial_key"): run for run in self.children()}
        rows = []
        for keys in _groups(self.trials).values():
            baseline_keys = [k for k in keys if self.trials[k].aux == "none"]
            baseline_runs = [children.get(k) for k in baseline_keys]
            note = ""
            ref = None
            if not baseline_keys:
                note = "no baseline (aux: none) in this grid"
            elif any(r is None or r.info.status != "FINISHED" for r in baseline_runs):
                note = "baseline not finished"
            else:
                curves = [self._curve(r) for r in baseline_runs]
                if any(c is None for c in curves):
                    note = "baseline has no evaluations"
                else:
                    ref = baseline_reference([c for _, c in curves])
                    note = "baseline never improved (degenerate)" if ref.degenerate else ""
            for key in keys:
                rows.append(self._score_run(key, children.get(key), ref, note))
        return rows

    def _score_run(self, key: str, run, ref: Reference | None, note: str) -> dict[str, Any]:
        cfg = self.trials[key]
        row: dict[str, Any] = {
            "key": key, "env": cfg.env, "algo": cfg.algo, "her": cfg.her, "aux": cfg.aux, "seed": cfg.seed,
            "status": run.info.status if run else "PENDING", "run_id": run.info.run_id if run else "",
            "final": "", "max": "", "se80": "", "se80_reached": "", "norm_max_return": "", "note": note,
        }
        if run is None:
            return row
        scored = self._curve(run)
        if scored is not None:
            _, curve = scored
            row["final"], row["max"] = float(curve.values[-1]), float(curve.values.max())
        if ref is None or ref.degenerate or run.info.status != "FINISHED" or scored is None:
            return row
        value = se80(scored[1], ref, cfg.steps)
        norm = normalized_max_return(scored[1], ref)
        row.update(se80="" if value is None else value, se80_reached=value is not None, norm_max_return=norm)
        if run.data.tags.get("auxrl.scored") != "true":
            metrics = [Metric("norm_max_return", norm, int(time.time() * 1000), 0)]
            if value is not None:
                metrics.append(Metric("se80", value, int(time.time() * 1000), 0))
            self.client.log_batch(run.info.run_id, metrics=metrics, tags=[
                RunTag("se80_reached", str(value is not None).lower()), RunTag("auxrl.scored", "true"),
                RunTag("auxrl.score_metric", scored[0]),
            ])
        return row

    def write_summary(self, rows: list[dict[str, Any]]) -> None:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=list(rows[0]) if rows else ["env"])
        writer.writeheader()
        writer.writerows(rows)
        self.client.log_text(self.parent_run_id, buffer.getvalue(), "summary.csv")

    def close(self, *, failed: int) -> None:
        self.client.set_tag(self.parent_run_id, "auxrl.failed_trials", str(failed))
        self.client.set_terminated(self.parent_run_id, status="FINISHED")


def _groups(trials: Mapping[str, TrialConfig]) -> dict[tuple, list[str]]:
    """Trial keys per env x algo x her group (the unit SE80 is normalised within)."""
    groups: dict[tuple, list[str]] = {}
    for key, cfg in trials.items():
        groups.setdefault((cfg.env, cfg.algo, cfg.her), []).append(key)
    return groups
