"""How read-back reads a store: an experiment's runs and their metric histories, in bulk.

A database store (``sqlite:///``, ``postgresql://``, ``mysql://``, ...) is read straight from MLflow's
tables in a few queries, without importing mlflow (3.5 s on a 2-core VM, more than reading 1,000 runs):
what makes ``auxrl status`` answer in seconds on a large grid. A tracking server (``http(s)://``), and a
database whose tables are not as expected, are read through MLflow's client, a request per history.
Both give the same runs: the shape of MLflow's ``Run`` that read-back uses (``info.run_id``,
``info.status``, ``info.start_time``, ``info.artifact_uri``; ``data.tags``, ``data.params``,
``data.metrics``, each metric's latest value), and the same numbers (a NaN is stored as 0 with
``is_nan`` set and read back as NaN; an infinity as +-1.8e308, read back as stored, as MLflow does).
"""

from __future__ import annotations

import logging
import math
import sqlite3
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import unquote, urlsplit

from orchestrator.tracking.uri import is_server, sqlite_file
from workers.metrics import Curve

log = logging.getLogger("auxrl")
CHUNK = 500  # run ids per query (SQLite's limit of bound variables was 999 before 3.32)


@dataclass(frozen=True)
class StoredInfo:
    run_id: str
    status: str
    start_time: int
    artifact_uri: str


@dataclass(frozen=True)
class StoredData:
    tags: dict[str, str] = field(default_factory=dict)
    params: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    """Each metric's latest value (MLflow's ``latest_metrics``: the highest step, then the newest)."""
    steps: dict[str, int] = field(default_factory=dict)
    """Each metric's latest step."""


@dataclass(frozen=True)
class StoredRun:
    info: StoredInfo
    data: StoredData


class Reader(Protocol):
    def experiment_id(self, name: str) -> str | None: ...

    def experiment_names(self) -> list[str]: ...

    def runs(self, experiment_id: str) -> list[Any]:
        """The experiment's active runs, newest first (MLflow's order)."""
        ...

    def histories(self, wanted: Iterable[tuple[str, str]]) -> dict[tuple[str, str], Curve]:
        """The logged history of each (run id, metric) as a curve ordered by step."""
        ...

    def last_step(self, run: Any, metric: str) -> int:
        """The highest step at which ``run`` logged ``metric``."""
        ...

    def text(self, run: Any, path: str) -> str | None:
        """An artifact of ``run`` as text; None where it has none of that name."""
        ...


def reader_for(uri: str) -> Reader:
    """The fastest reader of ``uri`` (resolved, reachable): its database directly where it is MLflow's
    SQL schema, else MLflow's client."""
    if not is_server(uri):
        try:
            return SqlReader(uri)
        except Exception as err:  # another schema, a driver missing: MLflow's client reads it (slower)
            log.debug("reading %s through MLflow's client: %s", uri, err)
    return ClientReader(uri)


def _curve(points: Sequence[tuple[int, float]]) -> Curve:
    points = sorted(points, key=lambda p: p[0])  # stable: MLflow's order (timestamp, step, value) within a step
    return Curve.of([p[0] for p in points], [p[1] for p in points])


class SqlReader:
    """MLflow's tables read with plain SQL: stdlib ``sqlite3`` for SQLite, SQLAlchemy Core
    for the others. Raises at construction when the tables are not MLflow's (the client then reads)."""

    def __init__(self, uri: str):
        self.uri = uri
        path = sqlite_file(uri)
        if path is not None:
            # read and write, never create: a store in WAL mode (tracking.store) is read through its shared
            # memory file, which a read-only connection may not make; only selects are sent
            self._con = sqlite3.connect(f"{path.as_uri()}?mode=rw", uri=True, timeout=30)
            self._query = self._sqlite_query
        else:
            import sqlalchemy

            self._engine = sqlalchemy.create_engine(uri)
            self._text = sqlalchemy.text
            self._query = self._sqlalchemy_query
        # the columns read below, probed once: a store of another schema fails here, not halfway
        self._query("select r.run_uuid, r.status, r.start_time, r.artifact_uri, r.lifecycle_stage, r.experiment_id "
                    "from runs r where 1 = 0")
        self._query("select key, value, step, is_nan, run_uuid from latest_metrics where 1 = 0")
        self._query("select key, value, step, timestamp, is_nan, run_uuid from metrics where 1 = 0")

    def _sqlite_query(self, sql: str, params: dict | None = None) -> list[tuple]:
        return self._con.execute(sql, params or {}).fetchall()

    def _sqlalchemy_query(self, sql: str, params: dict | None = None) -> list[tuple]:
        with self._engine.connect() as con:
            return [tuple(row) for row in con.execute(self._text(sql), params or {})]

    def experiment_id(self, name: str) -> str | None:
        rows = self._query("select experiment_id from experiments where name = :name", {"name": name})
        return str(rows[0][0]) if rows else None

    def experiment_names(self) -> list[str]:
        return [row[0] for row in self._query("select name from experiments where lifecycle_stage = 'active'")]

    def _by_run(self, sql: str, run_ids: Sequence[str], extra: dict | None = None) -> list[tuple]:
        rows: list[tuple] = []
        for i in range(0, len(run_ids), CHUNK):
            chunk = run_ids[i:i + CHUNK]
            names = {f"r{j}": run_id for j, run_id in enumerate(chunk)}
            rows += self._query(sql.format(ids=", ".join(f":{n}" for n in names)), {**names, **(extra or {})})
        return rows

    def runs(self, experiment_id: str) -> list[StoredRun]:
        rows = self._query("select run_uuid, status, start_time, artifact_uri from runs where experiment_id = :e "
                           "and lifecycle_stage = 'active' order by start_time desc, run_uuid",
                           {"e": int(experiment_id)})
        ids = [row[0] for row in rows]
        tags: dict[str, dict[str, str]] = {i: {} for i in ids}
        params: dict[str, dict[str, str]] = {i: {} for i in ids}
        metrics: dict[str, dict[str, float]] = {i: {} for i in ids}
        steps: dict[str, dict[str, int]] = {i: {} for i in ids}
        for key, value, run_id in self._by_run("select key, value, run_uuid from tags where run_uuid in ({ids})", ids):
            tags[run_id][key] = value
        for key, value, run_id in self._by_run("select key, value, run_uuid from params where run_uuid in ({ids})",
                                               ids):
            params[run_id][key] = value
        for key, value, step, is_nan, run_id in self._by_run(
                "select key, value, step, is_nan, run_uuid from latest_metrics where run_uuid in ({ids})", ids):
            metrics[run_id][key] = math.nan if is_nan else float(value)
            steps[run_id][key] = int(step)
        return [StoredRun(StoredInfo(run_id, status, int(start or 0), artifact_uri or ""),
                          StoredData(tags[run_id], params[run_id], metrics[run_id], steps[run_id]))
                for run_id, status, start, artifact_uri in rows]

    def histories(self, wanted: Iterable[tuple[str, str]]) -> dict[tuple[str, str], Curve]:
        wanted = set(wanted)
        if not wanted:
            return {}
        keys = sorted({key for _, key in wanted})
        key_names = {f"k{j}": key for j, key in enumerate(keys)}
        points: dict[tuple[str, str], list[tuple[int, float]]] = {}
        rows = self._by_run(
            f"select run_uuid, key, step, value, is_nan from metrics where run_uuid in ({{ids}}) and key in "
            f"({', '.join(f':{n}' for n in key_names)}) order by run_uuid, key, timestamp, step, value",
            sorted({run_id for run_id, _ in wanted}), key_names)
        for run_id, key, step, value, is_nan in rows:
            if (run_id, key) in wanted:
                points.setdefault((run_id, key), []).append((int(step), math.nan if is_nan else float(value)))
        return {pair: _curve(p) for pair, p in points.items()}

    def last_step(self, run: StoredRun, metric: str) -> int:
        return run.data.steps[metric]

    def text(self, run: StoredRun, path: str) -> str | None:
        parts = urlsplit(run.info.artifact_uri)
        if parts.scheme in ("", "file"):
            try:
                return (Path(unquote(parts.path)) / path).read_text()
            except OSError:  # none of that name (an older or hand-made run), or unreadable
                return None
        return _load_text(f"{run.info.artifact_uri}/{path}")  # an artifact store elsewhere (s3://, ...)


class ClientReader:
    """A store read through MLflow's client: a tracking server, or a database of another schema."""

    def __init__(self, uri: str):
        from orchestrator.tracking.store import client_for

        self.uri, self.client = uri, client_for(uri)

    def experiment_id(self, name: str) -> str | None:
        experiment = self.client.get_experiment_by_name(name)
        return None if experiment is None else experiment.experiment_id

    def experiment_names(self) -> list[str]:
        return [e.name for e in self.client.search_experiments()]

    def runs(self, experiment_id: str) -> list[Any]:
        return self.client.search_runs([experiment_id], max_results=50_000)

    def histories(self, wanted: Iterable[tuple[str, str]]) -> dict[tuple[str, str], Curve]:
        out = {}
        for run_id, key in set(wanted):
            history = self.client.get_metric_history(run_id, key)
            if history:
                out[(run_id, key)] = _curve([(m.step, m.value) for m in history])
        return out

    def last_step(self, run: Any, metric: str) -> int:
        return max(m.step for m in self.client.get_metric_history(run.info.run_id, metric))

    def text(self, run: Any, path: str) -> str | None:
        return _load_text(f"{run.info.artifact_uri}/{path}")


def _load_text(uri: str) -> str | None:
    import mlflow

    try:
        return mlflow.artifacts.load_text(uri)
    except Exception:  # no such artifact (an older or hand-made run)
        return None
