"""MLflow tracking: the only module that imports mlflow.

One MLflow run per trial (children of one parent run per grid), named
``{env}/{algo}/{aux}/seed{seed}``, tagged with the grid axes, with the whole resolved config as
dotted params. Metrics are buffered and sent with
``log_batch`` (at most 1000 per request), never one request per key.
"""

from __future__ import annotations

import csv
import fcntl
import io
import logging
import os
import pickle
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mlflow
from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient

from orchestrator import http_ok
from orchestrator.errors import UserError, first_line
from workers.config import TrialConfig
from workers.metrics import Curve, Reference, baseline_reference, normalized_max_return, se80

log = logging.getLogger("auxrl")
DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
DEFAULT_EXPERIMENT = "auxrl"
MAX_BATCH = 1000  # MLflow's limit of metrics per log_batch request
MAX_PARAMS_PER_BATCH = 100  # MLflow's limit of params per log_batch request
AXIS_TAGS = ("env", "algo", "aux", "seed", "her")


class TrackingError(UserError):
    """The tracking store cannot give what was asked (bad URI, unreachable server, refused login)."""


def resolve_tracking_uri(uri: str | None = None) -> str:
    """``--tracking-uri`` wins over ``MLFLOW_TRACKING_URI``, which wins over ./mlflow.db.

    A bare ``*.db`` path is taken as SQLite; another bare path or a ``file:`` URI (MLflow's file
    store, which MLflow 3 keeps in maintenance mode and refuses to create) is refused in one line.
    """
    uri = uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    if "://" not in uri or uri.startswith("file:"):
        if "://" not in uri and uri.endswith(".db"):
            return "sqlite:///" + str(Path(uri).expanduser().resolve())
        raise TrackingError(f"tracking URI {uri!r}: a directory is MLflow's file store, which MLflow 3 no longer "
                            f"creates; write sqlite:///PATH.db for a SQLite file (a bare PATH.db works too) or "
                            f"http://HOST:PORT for a tracking server")
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        # Make the relative sqlite path absolute so that workers in other directories agree.
        uri = "sqlite:///" + str(Path(uri.removeprefix("sqlite:///")).resolve())
    return uri


_READY_STORES: set[str] = set()


def client_for(uri: str) -> MlflowClient:
    """A client of ``uri`` (resolved); a SQLite store is created and migrated first, once, under a
    lock on its directory.

    Two processes that open a brand-new SQLite store at the same moment (two ``auxrl run`` in two
    terminals, a ``submit`` and a ``report``) would otherwise both run MLflow's schema migrations
    and one of them dies ("duplicate column name", alembic errors, half-made tables).
    """
    if not uri.startswith("sqlite:///") or uri in _READY_STORES:
        return MlflowClient(tracking_uri=uri)
    directory = Path(uri.removeprefix("sqlite:///")).parent
    directory.mkdir(parents=True, exist_ok=True)
    fd = os.open(directory, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        client = MlflowClient(tracking_uri=uri)
        client.search_experiments(max_results=1)  # the store (schema, migrations) is made on first use
    finally:
        os.close(fd)  # releases the lock
    _READY_STORES.add(uri)
    return client


def check_store(uri: str) -> None:
    """One read from the store, so that a store that cannot be used fails now, in one line."""
    try:
        client_for(uri).search_experiments(max_results=1)
    except Exception as err:
        raise store_error(uri, err) from None


def store_error(uri: str, err: Exception) -> TrackingError:
    """What went wrong with the store, said as such: unreachable, refused login, or an error it answered."""
    code = getattr(err, "error_code", None)
    if code in ("UNAUTHENTICATED", "PERMISSION_DENIED"):
        return TrackingError(f"the tracking server {uri} refused this client's login ({code}): set "
                             f"MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD (for the local cluster: "
                             f"eval \"$(scripts/local-cluster env)\")")
    if uri.startswith(("http://", "https://")) and not http_ok(f"{uri.rstrip('/')}/health", timeout=3):
        return TrackingError(f"cannot reach the tracking store {uri}: {first_line(err)} (is the server running? "
                             f"for the local cluster: scripts/local-cluster up)")
    return TrackingError(f"the tracking store {uri} answered with an error: {first_line(err)}")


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


def history_curve(client: MlflowClient, run_id: str, metric: str) -> Curve:
    """A metric's logged history as a curve ordered by step."""
    history = sorted(client.get_metric_history(run_id, metric), key=lambda m: m.step)
    return Curve.of([m.step for m in history], [m.value for m in history])


def get_or_create_experiment(client: MlflowClient, name: str) -> str:
    """The experiment's id, created if missing (and restored if deleted); safe when several
    processes create it at once (the loser of the race reads the winner's)."""
    experiment = client.get_experiment_by_name(name)
    if experiment is None:
        try:
            return client.create_experiment(name)
        except mlflow.exceptions.MlflowException:
            experiment = client.get_experiment_by_name(name)
            if experiment is None:
                raise
    if experiment.lifecycle_stage == "deleted":
        client.restore_experiment(experiment.experiment_id)
    return experiment.experiment_id


def start_trial_run(cfg: TrialConfig, *, tracking_uri: str | None = None, experiment: str = DEFAULT_EXPERIMENT,
                    extra_tags: Mapping[str, str] | None = None) -> TrialRun:
    client = client_for(resolve_tracking_uri(tracking_uri))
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


@dataclass
class _TrialState:
    """What the driver knows of one trial's run, kept in memory so that scoring needs no reads."""

    run_id: str | None  # None until the run's creation reaches the store
    status: str = "RUNNING"
    scored: bool = False
    last_step: dict[str, int] = field(default_factory=dict)
    curves: dict[str, list[tuple[int, float]]] = field(default_factory=dict)

    def curve(self) -> tuple[str, Curve] | None:
        for metric in SCORE_METRICS:
            points = sorted(self.curves.get(metric, []))
            if points:
                return metric, Curve.of([s for s, _ in points], [v for _, v in points])
        return None


@dataclass
class _Write:
    """One tracking write, addressed by the owner's key (a trial key; None: the parent run)."""

    op: str  # create | update_run | log_batch | set_terminated | log_text
    key: str | None
    args: dict[str, Any] = field(default_factory=dict)
    attempts: int = 0


def _send_write(client: MlflowClient, run_id: str, write: _Write) -> None:
    """Send one write that addresses an existing run."""
    args = write.args
    if write.op == "log_batch":
        client.log_batch(run_id, metrics=args.get("metrics", ()), params=args.get("params", ()),
                         tags=args.get("tags", ()))
    elif write.op == "update_run":
        client.update_run(run_id, status=args["status"])
    elif write.op == "set_terminated":
        client.set_terminated(run_id, status=args["status"])
    elif write.op == "log_text":
        client.log_text(run_id, args["text"], args["artifact_file"])
    else:
        raise ValueError(f"unknown tracking write {write.op!r}")


def limit_http_retries() -> None:
    """Keep MLflow's own retries short in a driver: a call into a down server blocks Tune's loop
    for as long as they last (7 retries by default, about 2 minutes); the Outbox retries instead."""
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "30")


class Outbox:
    """Tracking writes queued in order and sent by ``send`` as soon as the store answers.

    When the store does not answer (a tracking server restarting, a network blip) the writes
    stay queued and are retried with backoff, each retry after a quick probe of ``/health``;
    ``flush()`` never blocks on an outage unless asked to wait. A write the store answers but
    refuses is dropped, with a warning, after ``MAX_ATTEMPTS``. Owners make their writes safe to
    repeat (find-or-create for runs; metric points keep their queue-time timestamp, which the
    store de-duplicates), because a write whose answer was lost is sent again.

    With a ``journal`` path, writes that wait for the store are also on disk: at the start of
    an outage the queue is written there, and every write queued after it is appended, so a
    driver that dies during an outage loses nothing either (``load`` reads them back). The
    file is removed once the queue is empty.
    """

    MAX_ATTEMPTS = 3
    MAX_BACKOFF = 5.0  # seconds between retries at most; a probe of /health is cheap

    def __init__(self, tracking_uri: str, send: Callable[[_Write], None], journal: str | os.PathLike | None = None):
        self.tracking_uri, self._send = tracking_uri, send
        self.journal = None if journal is None else Path(journal)
        self._journal_file = None
        self._writes: deque[_Write] = deque()
        self._retry_at = 0.0
        self._backoff = 1.0
        self._outage_since: float | None = None
        self.delivered = 0

    def __len__(self) -> int:
        return len(self._writes)

    def put(self, write: _Write) -> None:
        self._writes.append(write)
        if self._journal_file is not None:
            pickle.dump(write, self._journal_file)
            self._journal_file.flush()
        self.flush()

    def saved(self) -> list[_Write]:
        """The writes an earlier session left in the journal (none without one)."""
        return self.load(self.journal) if self.journal is not None and self.journal.exists() else []

    def deliver_saved(self, writes: list[_Write], wait: float) -> None:
        """Send an earlier session's writes before anything else, then drop its journal."""
        log.info("tracking: delivering %d writes saved by the previous session", len(writes))
        self._writes.extend(writes)
        if not self.flush(wait):
            raise TrackingError(f"tracking server {self.tracking_uri} still unreachable: {len(self)} saved "
                                f"writes kept in {self.journal}")
        self.journal.unlink(missing_ok=True)

    def flush(self, wait: float = 0.0) -> bool:
        """Send queued writes in order; True when none is left. Retries for up to ``wait`` s."""
        deadline = time.monotonic() + wait
        while self._writes:
            now = time.monotonic()
            if now < self._retry_at:
                if now >= deadline:
                    return False
                time.sleep(min(self._retry_at, deadline) - now)
                continue
            if self._outage_since is not None and not self._reachable():
                self._note_outage()
                continue
            write = self._writes[0]
            try:
                self._send(write)
            except Exception as err:
                if self._is_outage(err):
                    self._note_outage(err)
                    continue
                write.attempts += 1
                if write.attempts >= self.MAX_ATTEMPTS:
                    self._writes.popleft()
                    log.warning("tracking: dropped %s for %s after %d refusals: %s", write.op,
                                write.key or "the parent run", write.attempts, first_line(err))
                continue
            self._writes.popleft()
            self.delivered += 1
            if self._outage_since is not None:
                log.warning("tracking server %s answers again after %.0f s; delivering %d buffered writes",
                            self.tracking_uri, time.monotonic() - self._outage_since, len(self._writes) + 1)
                self._outage_since, self._backoff = None, 1.0
        self._close_journal(remove=True)
        return True

    def spill(self, path: str | os.PathLike | None = None) -> int:
        """Save the undelivered writes to ``path`` (default: the journal) for the next session."""
        path = Path(path) if path is not None else self.journal
        self._close_journal(remove=False)
        if self._writes and path is not None:
            self._write_all(path)
            self._close_journal(remove=False)
        return len(self._writes)

    @staticmethod
    def load(path: str | os.PathLike) -> list[_Write]:
        """The writes saved at ``path``; a record cut short by a crash ends the list."""
        writes = []
        with open(path, "rb") as f:
            while True:
                try:
                    writes.append(pickle.load(f))
                except (EOFError, pickle.UnpicklingError):
                    return writes

    def _write_all(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._journal_file = open(path, "wb")  # noqa: SIM115 (kept open: later writes are appended)
        for write in self._writes:
            pickle.dump(write, self._journal_file)
        self._journal_file.flush()

    def _close_journal(self, *, remove: bool) -> None:
        if self._journal_file is not None:
            self._journal_file.close()
            self._journal_file = None
            if remove and self.journal is not None:
                self.journal.unlink(missing_ok=True)

    def _note_outage(self, err: Exception | None = None) -> None:
        if self._outage_since is None:
            self._outage_since = time.monotonic()
            log.warning("tracking server %s does not answer (%s); buffering writes and retrying, the work goes on",
                        self.tracking_uri, first_line(err) if err else "unreachable")
            if self.journal is not None:
                self._close_journal(remove=False)
                self._write_all(self.journal)
        self._retry_at = time.monotonic() + self._backoff
        self._backoff = min(self._backoff * 2, self.MAX_BACKOFF)

    def _reachable(self) -> bool:
        """A quick probe (no retries) before resending into an outage."""
        if not self.tracking_uri.startswith(("http://", "https://")):
            return True
        return http_ok(f"{self.tracking_uri.rstrip('/')}/health", timeout=3)

    def _is_outage(self, err: Exception) -> bool:
        code = getattr(err, "error_code", None)
        if code in ("TEMPORARILY_UNAVAILABLE", "REQUEST_LIMIT_EXCEEDED"):
            return True
        if self.tracking_uri.startswith(("http://", "https://")):
            return not self._reachable()
        return "database is locked" in str(err)


class GridRecorder:
    """Records a grid in MLflow from the driver: one parent run, one child run per trial key.

    A trial's run is found again by its deterministic key (tag ``auxrl.trial_key`` under the
    grid's parent run), so retries and resumes continue it instead of creating a second one,
    and metric points at steps already logged are dropped. State of runs from an earlier
    session is read once (``sync``); afterwards everything is known in memory.

    Every write during the grid goes through an ``Outbox``: a tracking server that restarts
    or drops out loses nothing and doubles nothing while the grid goes on. What is still
    undelivered when the grid ends is saved to ``spill_path`` and delivered first by the next
    ``--resume``. It lives in the driver only: Tune pickles a handle to it, never the recorder.
    """

    def __init__(self, *, tracking_uri: str, experiment: str, grid_name: str, digest: str,
                 trials: Mapping[str, TrialConfig], spill_path: str | os.PathLike | None = None):
        self.tracking_uri = tracking_uri
        self.experiment = experiment
        self.grid_name = grid_name
        self.digest = digest
        self.trials = dict(trials)
        self.spill_path = None if spill_path is None else str(spill_path)
        self.parent_run_id: str | None = None
        self._reset_caches()

    def _reset_caches(self) -> None:
        self._client: MlflowClient | None = None
        self._experiment_id: str | None = None
        self._state: dict[str, _TrialState] = {}
        self._synced = False
        self._outbox = Outbox(self.tracking_uri, self._send, journal=self.spill_path)

    @property
    def client(self) -> MlflowClient:
        if self._client is None:
            self._client = client_for(self.tracking_uri)
        return self._client

    @property
    def experiment_id(self) -> str:
        if self._experiment_id is None:
            self._experiment_id = get_or_create_experiment(self.client, self.experiment)
        return self._experiment_id

    # -- the outbox
    @property
    def pending(self) -> int:
        """Writes queued and not yet delivered."""
        return len(self._outbox)

    def _queue(self, op: str, key: str | None, **args: Any) -> None:
        self._outbox.put(_Write(op, key, args))

    def flush(self, wait: float = 0.0) -> bool:
        """Send what is queued; during an outage return at once (or keep trying for ``wait`` s)."""
        return self._outbox.flush(wait)

    def _run_of(self, key: str | None) -> str:
        if key is None:
            return self.parent_run_id
        run_id = self._state[key].run_id
        if run_id is None:
            raise RuntimeError(f"run of {key} not created yet")  # cannot happen: creation is queued first
        return run_id

    def _send(self, write: _Write) -> None:
        if write.op == "create":
            self._create_run(write.key)
        else:
            _send_write(self.client, self._run_of(write.key), write)

    def _create_run(self, key: str) -> None:
        """Find-or-create, so that a creation whose answer was lost is not repeated."""
        state = self._state[key]
        if state.run_id is not None:
            return
        found = self.client.search_runs(
            [self.experiment_id], filter_string=f"tags.`mlflow.parentRunId` = '{self.parent_run_id}' "
                                                f"and tags.`auxrl.trial_key` = '{key}'", max_results=1)
        if found:
            state.run_id = found[0].info.run_id
            return
        cfg = self.trials[key]
        tags = {**trial_tags(cfg), "auxrl.trial_key": key, "mlflow.parentRunId": self.parent_run_id,
                "auxrl.grid": self.grid_name}
        run_id = self.client.create_run(self.experiment_id, run_name=cfg.run_name, tags=tags).info.run_id
        _log_params(self.client, run_id, flatten(cfg.resolved()).items())
        state.run_id = run_id

    def spill(self) -> int:
        """Save undelivered writes to ``spill_path`` (for the next --resume); returns how many."""
        return self._outbox.spill()

    def _replay_spilled(self, wait: float) -> None:
        writes = self._outbox.saved()
        if not writes:
            return
        self.sync()
        for write in writes:
            if write.key is not None and write.key not in self._state:
                self._state[write.key] = _TrialState(run_id=None)
        self._outbox.deliver_saved(writes, wait)
        self._synced = False  # read again, now with those writes
        self._state.clear()

    # -- the grid
    def open_parent(self, *, spec_text: str, resume: bool, wait: float = 60.0) -> str:
        """Create the grid's parent run (or, on resume, find the latest one of this grid).

        Synchronous: a grid does not start against a store that does not answer (TrackingError).
        """
        try:
            return self._open_parent(spec_text=spec_text, resume=resume, wait=wait)
        except TrackingError:
            raise
        except Exception as err:
            raise store_error(self.tracking_uri, err) from None

    def _open_parent(self, *, spec_text: str, resume: bool, wait: float) -> str:
        if resume:
            found = self.client.search_runs(
                [self.experiment_id],
                filter_string=f"tags.`auxrl.kind` = 'grid' and tags.`auxrl.grid` = '{self.grid_name}' "
                              f"and tags.`auxrl.spec_digest` = '{self.digest}'",
                order_by=["attributes.start_time DESC"], max_results=1,
            )
            if not found:
                # The trials Tune finished earlier would be missing from this store: refuse.
                raise TrackingError(f"--resume: {self.tracking_uri} holds no parent run of grid {self.grid_name!r} "
                                    f"(spec digest {self.digest}): resume with the --tracking-uri it was started "
                                    f"with, or remove its Tune directory to run it afresh here")
            self.parent_run_id = found[0].info.run_id
            self._replay_spilled(wait)
            self.client.update_run(self.parent_run_id, status="RUNNING")
            return self.parent_run_id
        run = self.client.create_run(self.experiment_id, run_name=self.grid_name, tags={
            "auxrl.kind": "grid", "auxrl.grid": self.grid_name, "auxrl.spec_digest": self.digest,
            "auxrl.trials": str(len(self.trials)),
        })
        self.parent_run_id = run.info.run_id
        self.client.log_text(self.parent_run_id, spec_text, "spec.yaml")
        return self.parent_run_id

    def sync(self) -> None:
        """Read the runs an earlier session left under the parent (once per session)."""
        if self._synced:
            return
        self._synced = True
        runs = self.client.search_runs(
            [self.experiment_id], filter_string=f"tags.`mlflow.parentRunId` = '{self.parent_run_id}'",
            max_results=10_000,
        )
        for run in runs:
            key = run.data.tags.get("auxrl.trial_key")
            if key not in self.trials or key in self._state:
                continue
            state = _TrialState(run_id=run.info.run_id, status=run.info.status,
                                scored=run.data.tags.get("auxrl.scored") == "true")
            for metric in run.data.metrics:
                history = self.client.get_metric_history(run.info.run_id, metric)
                state.last_step[metric] = max(m.step for m in history)
                if metric in SCORE_METRICS:
                    state.curves[metric] = [(m.step, m.value) for m in history]
            self._state[key] = state

    def _trial(self, key: str) -> _TrialState:
        """The trial's run state: known, else found under the parent, else a new run (queued)."""
        self.sync()
        if key not in self._state:
            self._state[key] = _TrialState(run_id=None)
            self._queue("create", key)
        return self._state[key]

    def run_id(self, key: str) -> str | None:
        """The trial's MLflow run id (None while its creation waits in the outbox)."""
        return self._trial(key).run_id

    def status(self, key: str) -> str:
        self.sync()
        return self._state[key].status if key in self._state else "PENDING"

    def start(self, key: str) -> None:
        state = self._trial(key)
        state.status = "RUNNING"
        self._queue("update_run", key, status="RUNNING")

    def log_records(self, key: str, records: Iterable[tuple[int, Mapping[str, float]]]) -> int:
        """Log (step, metrics) records in batches, dropping points at steps already logged."""
        state = self._trial(key)
        now_ms = int(time.time() * 1000)
        fresh: list[Metric] = []
        for step, metrics in records:
            for name, value in metrics.items():
                if step > state.last_step.get(name, -1):
                    fresh.append(Metric(name, float(value), now_ms, int(step)))
                    state.last_step[name] = int(step)
                    if name in SCORE_METRICS:
                        state.curves.setdefault(name, []).append((int(step), float(value)))
        for i in range(0, len(fresh), MAX_BATCH):
            self._queue("log_batch", key, metrics=fresh[i:i + MAX_BATCH])
        return len(fresh)

    def finish(self, key: str, status: str, reason: str | None = None) -> None:
        state = self._trial(key)
        if reason:
            self._queue("log_batch", key, tags=[RunTag("failure_reason", reason[:5000])])
        self._queue("set_terminated", key, status=status)
        state.status = status

    def tag(self, key: str, name: str, value: str) -> None:
        self._trial(key)
        self._queue("log_batch", key, tags=[RunTag(name, value)])

    def score(self, only_group_of: str | None = None) -> list[dict[str, Any]]:
        """SE80 and normalised max return for every finished run whose group's baseline is complete.

        Logs ``se80``/``norm_max_return`` once per run; returns one summary row per trial of the
        grid (or of one trial's group), scored or not, for the parent's summary CSV.
        """
        self.sync()
        groups = _groups(self.trials)
        if only_group_of is not None:
            cfg = self.trials[only_group_of]
            groups = {g: keys for g, keys in groups.items() if g == (cfg.env, cfg.algo, cfg.her)}
        rows = []
        for keys in groups.values():
            ref, note = self._reference([k for k in keys if self.trials[k].aux == "none"])
            rows.extend(self._score_run(key, ref, note) for key in keys)
        return rows

    def _reference(self, baseline_keys: list[str]) -> tuple[Reference | None, str]:
        if not baseline_keys:
            return None, "no baseline (aux: none) in this grid"
        if any(self.status(k) != "FINISHED" for k in baseline_keys):
            return None, "baseline not finished"
        curves = [self._state[k].curve() for k in baseline_keys]
        if any(c is None for c in curves):
            return None, "baseline has no evaluations"
        ref = baseline_reference([c for _, c in curves])
        return ref, "baseline never improved (degenerate)" if ref.degenerate else ""

    def _score_run(self, key: str, ref: Reference | None, note: str) -> dict[str, Any]:
        cfg = self.trials[key]
        state = self._state.get(key)
        row: dict[str, Any] = {
            "key": key, "env": cfg.env, "algo": cfg.algo, "her": cfg.her, "aux": cfg.aux, "seed": cfg.seed,
            "status": state.status if state else "PENDING", "run_id": state.run_id if state else "",
            "final": "", "max": "", "se80": "", "se80_reached": "", "norm_max_return": "", "note": note,
        }
        scored = state.curve() if state else None
        if scored is None:
            return row
        metric, curve = scored
        row["final"], row["max"] = float(curve.values[-1]), float(curve.values.max())
        if ref is None or ref.degenerate or state.status != "FINISHED":
            return row
        value = se80(curve, ref, cfg.steps)
        norm = normalized_max_return(curve, ref)
        row.update(se80="" if value is None else value, se80_reached=value is not None, norm_max_return=norm)
        if not state.scored:
            now_ms = int(time.time() * 1000)
            metrics = [Metric("norm_max_return", norm, now_ms, 0)]
            if value is not None:
                metrics.append(Metric("se80", value, now_ms, 0))
            self._queue("log_batch", key, metrics=metrics, tags=[
                RunTag("se80_reached", str(value is not None).lower()), RunTag("auxrl.scored", "true"),
                RunTag("auxrl.score_metric", metric),
            ])
            state.scored = True
        return row

    def write_summary(self, rows: list[dict[str, Any]]) -> None:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=list(rows[0]) if rows else ["key"])
        writer.writeheader()
        writer.writerows(rows)
        self._queue("log_text", None, text=buffer.getvalue(), artifact_file="summary.csv")

    def close(self, *, failed: int) -> None:
        self._queue("log_batch", None, tags=[RunTag("auxrl.failed_trials", str(failed))])
        self._queue("set_terminated", None, status="FINISHED")


def _groups(trials: Mapping[str, TrialConfig]) -> dict[tuple, list[str]]:
    """Trial keys per env x algo x her group (the unit SE80 is normalised within)."""
    groups: dict[tuple, list[str]] = {}
    for key, cfg in trials.items():
        groups.setdefault((cfg.env, cfg.algo, cfg.her), []).append(key)
    return groups


@dataclass(frozen=True)
class RunRecord:
    """One trial run as read back from MLflow: its axes, status and scored curve."""

    run_id: str
    env: str
    algo: str
    aux: str
    seed: int
    her: bool
    status: str
    total_steps: int
    metric: str
    """eval/success_rate on goal envs, else eval/return."""
    curve: Curve | None


@dataclass(frozen=True)
class ExperimentRecord:
    experiment: str
    runs: list[RunRecord]
    parent_run_id: str | None
    spec_text: str | None


def load_experiment(experiment: str, *, tracking_uri: str | None = None) -> ExperimentRecord:
    """Every auxrl trial run of ``experiment`` with its curve, and the grid's parent run and spec."""
    uri = resolve_tracking_uri(tracking_uri)
    if uri.startswith("http"):
        # Fail in seconds, not after MLflow's default minutes of retries.
        os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
        os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")
    elif uri.startswith("sqlite:///") and not Path(uri.removeprefix("sqlite:///")).exists():
        raise TrackingError(f"no MLflow store at {uri}")
    try:
        client = client_for(uri)
        exp = client.get_experiment_by_name(experiment)
    except Exception as err:  # connection refused, DNS, HTTP errors, a refused login
        raise store_error(uri, err) from None
    if exp is None:
        names = sorted(e.name for e in client.search_experiments())
        raise TrackingError(f"unknown experiment {experiment!r} in {uri}; experiments there: "
                            f"{', '.join(names) or '(none)'}")
    runs = client.search_runs([exp.experiment_id], max_results=50_000)
    trials = [r for r in runs if r.data.tags.get("auxrl.kind") == "trial"]
    if not trials:
        raise TrackingError(f"experiment {experiment!r} holds no auxrl runs (runs tagged auxrl.kind=trial)")
    parents = sorted((r for r in runs if r.data.tags.get("auxrl.kind") == "grid"), key=lambda r: r.info.start_time)
    parent = parents[-1] if parents else None
    spec_text = None
    if parent is not None:
        try:
            spec_text = mlflow.artifacts.load_text(f"{parent.info.artifact_uri}/spec.yaml")
        except Exception:  # an older or hand-made parent without the spec
            spec_text = None
    records = []
    for run in trials:
        metric = next((m for m in SCORE_METRICS if m in run.data.metrics), "eval/return")
        curve = None
        if metric in run.data.metrics:
            curve = history_curve(client, run.info.run_id, metric)
        tags, params = run.data.tags, run.data.params
        records.append(RunRecord(
            run_id=run.info.run_id, env=tags["env"], algo=tags["algo"], aux=tags["aux"], seed=int(tags["seed"]),
            her=tags.get("her", "false") == "true", status=run.info.status,
            total_steps=int(params.get("steps", curve.steps[-1] if curve else 0)), metric=metric, curve=curve,
        ))
    return ExperimentRecord(experiment=experiment, runs=records,
                            parent_run_id=parent.info.run_id if parent else None, spec_text=spec_text)


def attach_artifacts(parent_run_id: str, directory: str | os.PathLike, *, tracking_uri: str | None = None,
                     artifact_path: str = "report") -> None:
    client_for(resolve_tracking_uri(tracking_uri)).log_artifacts(
        parent_run_id, str(directory), artifact_path)


def baseline_reference_for(experiment: str, cfg: TrialConfig, *, tracking_uri: str | None = None) -> Reference | None:
    """R0/Rmax from finished baseline runs of cfg's env x algo x her in ``experiment``, if any."""
    client = client_for(resolve_tracking_uri(tracking_uri))
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return None
    her = str(cfg.her).lower()
    runs = client.search_runs([exp.experiment_id], filter_string=(
        f"tags.`auxrl.kind` = 'trial' and tags.env = '{cfg.env}' and tags.algo = '{cfg.algo}' "
        f"and tags.aux = 'none' and tags.her = '{her}' and attributes.status = 'FINISHED'"))
    curves = []
    for run in runs:
        metric = next((m for m in SCORE_METRICS if m in run.data.metrics), None)
        if metric:
            curves.append(history_curve(client, run.info.run_id, metric))
    return baseline_reference(curves) if curves else None


class StudyRecorder:
    """MLflow side of one Optuna study: a parent run per study, a child run per Optuna trial.

    Trial runs are addressed by key (``trial{number}``); their writes go through an ``Outbox``
    like a grid's, so a tracking outage during tuning loses nothing. What is undelivered when
    the study ends is saved to ``spill_path`` and delivered by the next ``auxrl tune --resume``.
    """

    def __init__(self, *, tracking_uri: str, experiment: str, study: str, cell: TrialConfig,
                 spill_path: str | os.PathLike | None = None):
        self.tracking_uri, self.experiment, self.study, self.cell = tracking_uri, experiment, study, cell
        self.spill_path = None if spill_path is None else str(spill_path)
        self.client = client_for(tracking_uri)
        self.experiment_id = get_or_create_experiment(self.client, experiment)
        self.parent_run_id: str | None = None
        self._runs: dict[str, str] = {}
        self._outbox = Outbox(tracking_uri, self._send, journal=self.spill_path)

    @property
    def pending(self) -> int:
        return len(self._outbox)

    def flush(self, wait: float = 0.0) -> bool:
        return self._outbox.flush(wait)

    def spill(self) -> int:
        """Save undelivered writes to ``spill_path`` (for the next --resume); returns how many."""
        return self._outbox.spill()

    def open(self, *, spec_text: str, resume: bool, wait: float = 60.0) -> str:
        found = self.client.search_runs([self.experiment_id], filter_string=(
            f"tags.`auxrl.kind` = 'study' and tags.`auxrl.study` = '{self.study}'"), max_results=1)
        if found:
            self.parent_run_id = found[0].info.run_id
            self.client.update_run(self.parent_run_id, status="RUNNING")
        else:
            tags = {**trial_tags(self.cell), "auxrl.kind": "study", "auxrl.study": self.study}
            tags.pop("seed")
            self.parent_run_id = self.client.create_run(self.experiment_id, run_name=f"study {self.study}",
                                                        tags=tags).info.run_id
            self.client.log_text(self.parent_run_id, spec_text, "spec.yaml")
        if writes := self._outbox.saved():
            self._outbox.deliver_saved(writes, wait)
        return self.parent_run_id

    def start_trial(self, number: int, params: Mapping[str, Any], seeds: list[int]) -> str:
        """Queue the trial's run; returns the key its later writes use."""
        key = f"trial{number}"
        self._outbox.put(_Write("create", key, {"number": number, "params": dict(params), "seeds": list(seeds)}))
        return key

    def log_result(self, key: str, result: Mapping[str, Any], logged_steps: set[int]) -> None:
        now = int(time.time() * 1000)
        metrics = [Metric("objective", float(result["objective"]), now, int(result["env_step"]))]
        metric_name = result.get("curve_metric", "eval/return")
        for step, value in result.get("curve", []):
            if step not in logged_steps:
                metrics.append(Metric(f"{metric_name}_seed_mean", float(value), now, int(step)))
                logged_steps.add(step)
        self._outbox.put(_Write("log_batch", key, {"metrics": metrics}))

    def tag(self, key: str, name: str, value: str) -> None:
        self._outbox.put(_Write("log_batch", key, {"tags": [RunTag(name, value)]}))

    def finish(self, key: str, status: str, reason: str | None = None) -> None:
        if reason:
            self.tag(key, "failure_reason", reason[:5000])
        self._outbox.put(_Write("set_terminated", key, {"status": status}))

    def run_id(self, key: str) -> str | None:
        return self._runs.get(key)

    def _send(self, write: _Write) -> None:
        if write.op == "create":
            self._create_run(write.key, **write.args)
            return
        if write.key not in self._runs:  # a write saved by an earlier session
            found = self._find(write.key)
            if found is None:
                raise ValueError(f"no MLflow run for {self.study}/{write.key}")
            self._runs[write.key] = found
        _send_write(self.client, self._runs[write.key], write)

    def _find(self, key: str) -> str | None:
        found = self.client.search_runs([self.experiment_id], filter_string=(
            f"tags.`mlflow.parentRunId` = '{self.parent_run_id}' and tags.trial = '{key.removeprefix('trial')}'"),
            max_results=1)
        return found[0].info.run_id if found else None

    def _create_run(self, key: str, *, number: int, params: Mapping[str, Any], seeds: list[int]) -> None:
        """Find-or-create, so that a creation whose answer was lost is not repeated."""
        if key in self._runs:
            return
        existing = self._find(key)
        if existing is not None:
            self._runs[key] = existing
            return
        cfg = self.cell
        tags = {**trial_tags(cfg), "seed": ",".join(map(str, seeds)), "auxrl.kind": "tuning-trial",
                "study": self.study, "trial": str(number), "mlflow.parentRunId": self.parent_run_id}
        run_id = self.client.create_run(self.experiment_id, run_name=f"{self.study}/trial{number}",
                                        tags=tags).info.run_id
        _log_params(self.client, run_id, flatten({**cfg.resolved(), "tune_params": dict(params)}).items())
        self._runs[key] = run_id

    def close(self, study, *, normalised: bool, wait: float = 300.0) -> bool:
        """Best parameters as params of the study's parent, its history/importance figures as artifacts.

        First delivers what is queued (waiting up to ``wait`` s for a server that does not
        answer); if that fails, saves it to ``spill_path`` and leaves the parent for the next
        ``--resume``. Returns whether everything was recorded.
        """
        if not self.flush(wait):
            count = self.spill()
            log.error("tracking server %s did not take %d writes of study %s; saved in %s for `auxrl tune "
                      "--resume`", self.tracking_uri, count, self.study, self.spill_path)
            return False
        best = study.best_trial
        client, run_id = self.client, self.parent_run_id
        # MLflow params are immutable: the first best stays as params; tags always hold the current best.
        logged = client.get_run(run_id).data.params
        params = [Param(f"best.{k}", str(v)) for k, v in best.params.items() if f"best.{k}" not in logged]
        client.log_batch(run_id, params=params,
                         metrics=[Metric("best_objective", float(best.value), int(time.time() * 1000),
                                         len(study.trials))],
                         tags=[RunTag("objective_normalised", str(normalised).lower()),
                               RunTag("best_trial", str(best.number)),
                               *(RunTag(f"best.{k}", str(v)) for k, v in best.params.items())])
        import warnings

        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from optuna.exceptions import ExperimentalWarning
        from optuna.visualization import matplotlib as ovm

        warnings.filterwarnings("ignore", category=ExperimentalWarning)

        for name, draw in (("optimization_history", ovm.plot_optimization_history),
                           ("param_importances", ovm.plot_param_importances)):
            try:
                ax = draw(study)
            except Exception as err:  # importances need >= 2 complete trials with varying params
                client.set_tag(run_id, f"{name}_skipped", str(err)[:500])
                continue
            client.log_figure(run_id, ax.figure, f"{name}.png")
            plt.close(ax.figure)
        client.set_terminated(run_id, status="FINISHED")
        return True
