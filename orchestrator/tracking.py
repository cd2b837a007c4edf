"""MLflow tracking: the only module that imports mlflow.

One MLflow run per trial, named ``{env}/{algo}/{aux}/seed{seed}``, tagged with the grid axes,
with the whole resolved config as dotted params. Metrics are buffered and sent with
``log_batch`` (at most 1000 per request), never one request per key.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient

from workers.config import TrialConfig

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

