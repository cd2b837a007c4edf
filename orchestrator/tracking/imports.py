"""``auxrl import``: an export folder (tracking.portable, format 1) recreated in a store, idempotently.

Each run it makes carries ``auxrl.imported_from`` (the id the run was first recorded under, kept across any number
of exports and imports), written last; a run whose id or origin the store holds already is not made again, an
imported copy of a run that went on since is replaced by the newer record, and a run an import cut short
(``auxrl.importing`` without ``auxrl.imported_from``) is made again by the next. ``auxrl.counted`` is then set
over the whole experiment by the one counting rule (tracking.counting), so shards imported from several machines
are one grid there.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from orchestrator.rules.errors import UserError, redact
from orchestrator.tracking.counting import recount_experiment
from orchestrator.tracking.portable import Export, ExportError, RunFile, read_export
from orchestrator.tracking.store import (
    MAX_BATCH,
    check_store,
    client_for,
    get_or_create_experiment,
    log_params,
    store_error,
)
from workers.records import (
    IMPORTED_FROM_TAG,
    PARENT_TAG,
    SPEC_DIGEST_TAG,
    Kind,
    Status,
    kind_filter,
)

IMPORTING_TAG = "auxrl.importing"
"""On a run while ``auxrl import`` fills it: a run holding it without ``auxrl.imported_from`` was cut short, and
the next import deletes it and makes it again (once ``STALE_IMPORT_S`` have passed: before, another import may
be filling it, and the next one is refused)."""
IMPORTING_SINCE_TAG = "auxrl.importing_since"  # when that import made the run (ms since the epoch)
STALE_IMPORT_S = 600
BOOKKEEPING = (IMPORTED_FROM_TAG, IMPORTING_TAG, IMPORTING_SINCE_TAG)
"""An import's own tags: never copied from an export's run (each import writes its own)."""



@dataclass(frozen=True)
class ImportSummary:
    folder: Path
    grid: str
    added: int
    already: int
    replaced: int
    """Runs made again: left half-made by a cut-short import, or imported copies of runs that went on since."""


def import_exports(folders: Sequence[str | os.PathLike], *, tracking_uri: str) -> list[ImportSummary]:
    """Recreate the exports in the store; every folder is read and checked, and the store checked, before
    anything is written."""
    exports = [read_export(f) for f in folders]
    check_store(tracking_uri)
    client = client_for(tracking_uri)
    try:
        for export in exports:
            _refuse_other_grid(client, export, tracking_uri)
        return [_import(client, export) for export in exports]
    except UserError:
        raise
    except Exception as err:
        raise store_error(tracking_uri, err) from None


def _refuse_other_grid(client, export: Export, uri: str) -> None:
    experiment = client.get_experiment_by_name(export.grid)
    if experiment is None:
        return
    digests = {r.data.tags.get(SPEC_DIGEST_TAG) for r in client.search_runs(
        [experiment.experiment_id], filter_string=kind_filter(Kind.GRID), max_results=50_000)}
    other = sorted(d for d in digests if d and d != export.digest)
    if other:
        raise ExportError(f"{export.folder}: {redact(uri)} holds a different grid named {export.grid!r} (spec digest "
                          f"{other[0]}, this export {export.digest}): import into another store, or rename one grid")


def _import(client, export: Export) -> ImportSummary:
    experiment_id = get_or_create_experiment(client, export.grid)
    present = client.search_runs([experiment_id], max_results=50_000)
    now, replaced = time.time() * 1000, 0
    half_made = [r for r in present if IMPORTING_TAG in r.data.tags and IMPORTED_FROM_TAG not in r.data.tags]
    if fresh := [r for r in half_made if now - _since(r) < STALE_IMPORT_S * 1000]:
        raise ExportError(f"{export.folder}: another auxrl import is filling runs of {export.grid!r} in this store "
                          f"({len(fresh)} half-made, the newest {(now - max(map(_since, fresh))) / 1000:.0f} s ago): "
                          "wait for it to end, then import again")
    for run in half_made:  # an earlier import cut short: its half-made runs go, and are made again below
        client.delete_run(run.info.run_id)
        replaced += 1
    kept = [r for r in present if r not in half_made]
    known, copies = {}, {}
    for run in kept:
        known[run.info.run_id] = run.info.run_id
        if origin := run.data.tags.get(IMPORTED_FROM_TAG):
            known.setdefault(origin, run.info.run_id)
            copies[run.info.run_id] = run
    new_id: dict[str, str] = {}  # the export's run ids -> this store's
    added = already = 0
    order = sorted(export.runs, key=lambda r: (r.kind != Kind.GRID, r.start_time, r.run_id))  # parents first
    for run in order:
        here = known.get(run.origin) or known.get(run.run_id)
        copy = copies.get(here)
        if copy is not None and (copy.info.status, copy.info.end_time) != (run.status, run.end_time):
            # An imported copy of a run that went on since (a shard exported while interrupted, then resumed and
            # exported again): the newer record replaces it. A native run is never replaced from an export.
            client.delete_run(here)
            replaced += 1
            here = None
        if here is not None:
            new_id[run.run_id] = here
            already += 1
            continue
        new_id[run.run_id] = _create(client, experiment_id, export, run, new_id)
        added += 1
    recount_experiment(client, experiment_id)
    _write_views(client, experiment_id, export.spec_text)
    return ImportSummary(folder=export.folder, grid=export.grid, added=added, already=already, replaced=replaced)


def _since(run) -> float:
    value = run.data.tags.get(IMPORTING_SINCE_TAG, "")
    return float(value) if value.isdigit() else 0.0


def _create(client, experiment_id: str, export: Export, run: RunFile, new_id: dict[str, str]) -> str:
    from mlflow.entities import Metric, RunTag

    tags = {k: v for k, v in run.tags.items() if k not in BOOKKEEPING}
    if PARENT_TAG in tags:
        tags[PARENT_TAG] = new_id.get(tags[PARENT_TAG], tags[PARENT_TAG])
    tags.pop("mlflow.runName", None)
    created = client.create_run(experiment_id, start_time=run.start_time, run_name=run.name,
                                tags={**tags, IMPORTING_TAG: run.origin,
                                      IMPORTING_SINCE_TAG: str(int(time.time() * 1000))})
    run_id = created.info.run_id
    log_params(client, run_id, run.params.items())
    points = [Metric(k, v, t, s) for k, s, t, v in export.metrics(run)]
    for i in range(0, len(points), MAX_BATCH):
        client.log_batch(run_id, metrics=points[i:i + MAX_BATCH])
    for name, text in run.artifacts.items():
        client.log_text(run_id, text, name)
    client.log_batch(run_id, tags=[RunTag(IMPORTED_FROM_TAG, run.origin)])  # last: the run is whole
    if run.status in (Status.RUNNING, Status.SCHEDULED):
        client.update_run(run_id, status=run.status)
    else:
        client.set_terminated(run_id, status=run.status, end_time=run.end_time)
    return run_id


def _write_views(client, experiment_id: str, spec_text: str) -> None:
    """MLflow's task views of the grid's groups, as a driver writes them (an imported grid browses as a native)."""
    from orchestrator.rules.scoring import group_of
    from orchestrator.tracking.readback import grid_spec
    from orchestrator.tracking.views import TaskView, write_task_views

    spec = grid_spec(spec_text)
    if spec is not None:
        write_task_views(client, experiment_id, (TaskView(group_of(c.env, c.algo, c.her), c.score_metric)
                                                 for c in spec.trials()))


def imported_store(folders: Iterable[str | os.PathLike], directory: str | os.PathLike) -> str:
    """A SQLite store in ``directory`` holding the exports (``auxrl report --curves``); its URI."""
    uri = f"sqlite:///{Path(directory).resolve() / 'exports.db'}"
    import_exports(list(folders), tracking_uri=uri)
    return uri


def as_exported(record, uri: str):
    """An experiment record read from an ``imported_store`` with each run under the id it was recorded with (its
    ``auxrl.imported_from``), not the temporary store's: a report drawn from exports names the runs as the store
    that made them does."""
    client = client_for(uri)
    origin = {r.info.run_id: r.data.tags.get(IMPORTED_FROM_TAG, r.info.run_id) for r in client.search_runs(
        [client.get_experiment_by_name(record.experiment).experiment_id], max_results=50_000)}
    runs = [replace(r, run_id=origin.get(r.run_id, r.run_id),
                    parent_run_id=origin.get(r.parent_run_id, r.parent_run_id)) for r in record.runs]
    return replace(record, runs=runs, parent_run_id=None)

