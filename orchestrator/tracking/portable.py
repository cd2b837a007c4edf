"""A grid's record as plain files that travel without a shared server: ``auxrl export`` writes them from a store,
``auxrl import`` recreates them in any store, and ``auxrl report --curves`` draws from them.

The format (``FORMAT``; docs/exports.md) is a folder:

- ``auxrl-export.json``: the manifest. The format, the grid's name and spec digest, the shard(s) it holds, when,
  from which store (its password redacted) and by which auxrl commit it was written, the machines its runs ran
  on, and every other file with its size and SHA-256 (a folder cut short or edited is refused as such);
- ``spec.yaml``: the grid's spec, as its parent runs hold it;
- ``runs/<run id>.json``: one per run, the grid's parent runs and their trial runs. Its name, status, start
  and end time, params, tags and small text artifacts (``spec.yaml``, ``summary.csv``, ``config.yaml``,
  ``curve.csv``);
- ``runs/<run id>.metrics.csv``: every point of every metric history of the run (``key,step,timestamp,value``).
  That covers the score and also ``aux/loss``, ``aux/target_var`` and the training losses.

An import is idempotent. Each run it creates carries ``auxrl.imported_from`` (the id the run was first recorded
under, kept across any number of exports and imports), and a run whose id or origin the store already holds
is not created again. ``auxrl.counted`` is then set over the whole experiment by the one counting rule
(tracking.counting), so shards imported from several machines are one grid there.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import re
import shutil
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from orchestrator.rules.errors import UserError, redact
from orchestrator.tracking.grid_summary import SUMMARY_FILE
from orchestrator.tracking.store import CONFIG_FILE, CURVE_FILE, artifact_text, client_for, code_commit, store_error
from orchestrator.tracking.uri import sqlite_file
from workers.records import (
    COUNTED_TAG,
    IMPORTED_FROM_TAG,
    KIND_TAG,
    PARENT_TAG,
    SHARD_TAG,
    SPEC_DIGEST_TAG,
    TRIAL_KEY_TAG,
    Kind,
)

FORMAT = 1
"""Of the folder (its manifest, run files and metric files); bump when any of them changes meaning."""
MANIFEST = "auxrl-export.json"
SPEC_FILE = "spec.yaml"
TEXT_ARTIFACTS = (SPEC_FILE, SUMMARY_FILE, CONFIG_FILE, CURVE_FILE)
"""The artifacts an export carries (figures and reports are drawn again from the runs)."""
METRIC_COLUMNS = ("key", "step", "timestamp", "value")
_RUN_ID = re.compile(r"[0-9a-f]{8,64}")


class ExportError(UserError):
    """An export folder that cannot be written, read or imported as asked (one line, nothing written)."""


@dataclass(frozen=True)
class RunFile:
    """One run of an export, as its ``runs/<id>.json`` holds it (and its metric points, read separately)."""

    run_id: str
    name: str
    status: str
    start_time: int
    end_time: int | None
    params: dict[str, str]
    tags: dict[str, str]
    artifacts: dict[str, str]

    @property
    def kind(self) -> str | None:
        return self.tags.get(KIND_TAG)

    @property
    def origin(self) -> str:
        """The id this run was first recorded under: what tells two copies of it apart from two runs."""
        return self.tags.get(IMPORTED_FROM_TAG) or self.run_id


@dataclass
class Export:
    """An export folder read and checked (``read_export``)."""

    folder: Path
    manifest: dict[str, Any]
    runs: list[RunFile] = field(default_factory=list)

    @property
    def grid(self) -> str:
        return self.manifest["grid"]

    @property
    def digest(self) -> str:
        return self.manifest["spec_digest"]

    @property
    def spec_text(self) -> str:
        return (self.folder / SPEC_FILE).read_text()

    def metrics(self, run: RunFile) -> list[tuple[str, int, int, float]]:
        """The run's metric points: (key, step, timestamp ms, value), as recorded."""
        with open(self.folder / "runs" / f"{run.run_id}.metrics.csv", newline="") as f:
            return [(row["key"], int(row["step"]), int(row["timestamp"]), float(row["value"]))
                    for row in csv.DictReader(f)]


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _value(value: float) -> str:
    return repr(float(value)) if math.isfinite(value) else str(float(value))  # nan, inf, -inf read back by float()


# --- export -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExportSummary:
    folder: Path
    grid: str
    parents: int
    trials: int
    points: int
    bytes: int
    shards: tuple[str, ...]


def export_grid(name: str, folder: str | os.PathLike, *, tracking_uri: str, shard: str | None = None) -> ExportSummary:
    """Write grid ``name`` (its newest spec digest's parent runs and their trial runs; with ``shard`` = ``K/N``
    that shard's only) from the store to ``folder``. An existing export there is replaced whole; any other
    content is refused. Written beside it first and moved into place, so a cut-short export leaves the old one."""
    folder = Path(folder)
    if folder.exists() and (not folder.is_dir() or (any(folder.iterdir()) and not (folder / MANIFEST).exists())):
        raise ExportError(f"--to {folder}: exists and is not an auxrl export; give an empty or new folder")
    if (path := sqlite_file(tracking_uri)) is not None and not path.is_file():  # a reader makes no store
        raise ExportError(f"no MLflow store at {redact(tracking_uri)}")
    client = client_for(tracking_uri)
    try:
        experiment = client.get_experiment_by_name(name)
        runs = [] if experiment is None else client.search_runs([experiment.experiment_id], max_results=50_000)
    except Exception as err:
        raise store_error(tracking_uri, err) from None
    if experiment is None:
        raise ExportError(f"no experiment {name!r} in {redact(tracking_uri)} (auxrl submit makes one per grid)")
    parents = sorted((r for r in runs if r.data.tags.get(KIND_TAG) == Kind.GRID), key=lambda r: r.info.start_time)
    if not parents:
        raise ExportError(f"experiment {name!r} in {redact(tracking_uri)} holds no grid run (auxrl submit records "
                          "one; single runs of auxrl run are not a grid)")
    digest = parents[-1].data.tags.get(SPEC_DIGEST_TAG)
    of_grid = [p for p in parents if p.data.tags.get(SPEC_DIGEST_TAG) == digest]
    spec_text = artifact_text(client, of_grid[-1].info.run_id, SPEC_FILE)
    if spec_text is None:
        raise ExportError(f"grid {name!r}'s parent run {of_grid[-1].info.run_id} holds no {SPEC_FILE}")
    chosen, trials = _of_shard(runs, of_grid, shard, spec_text)
    if not chosen:
        held = sorted({p.data.tags.get(SHARD_TAG) or "the whole grid" for p in of_grid})
        raise ExportError(f"--shard {shard}: grid {name!r} in {redact(tracking_uri)} holds no run of that shard "
                          f"(it holds: {', '.join(held)})")
    folder.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    staging.chmod(0o755)  # mkdtemp's 0700 would follow the folder into a repository
    try:
        (staging / "runs").mkdir()
        (staging / SPEC_FILE).write_text(spec_text)
        points = 0
        for run in [*chosen, *trials]:
            points += _write_run(client, run, staging / "runs")
        files = {str(p.relative_to(staging)): {"bytes": p.stat().st_size, "sha256": _sha256(p)}
                 for p in sorted(staging.rglob("*")) if p.is_file()}
        machines = Counter(" / ".join(r.data.params.get(k, "?") for k in ("cpu_model", "cpu_isa")) for r in trials)
        manifest = {
            "format": FORMAT, "kind": "auxrl grid export", "grid": name, "spec_digest": digest,
            "shard": shard, "shards": sorted({p.data.tags.get(SHARD_TAG, "whole") for p in chosen}),
            "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "source": redact(tracking_uri),
            "exported_by": code_commit().get("auxrl.commit", "unknown"),
            "commits": sorted({r.data.tags.get("auxrl.commit", "unknown") for r in trials}),
            "machines": dict(sorted(machines.items())),
            "runs": {"grid": len(chosen), "trial": len(trials)}, "metric_points": points, "files": files,
        }
        (staging / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        old = None
        if folder.exists():
            old = folder.with_name(f".{folder.name}.old-{os.getpid()}")
            folder.rename(old)
        staging.rename(folder)
        if old is not None:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    size = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
    return ExportSummary(folder=folder, grid=name, parents=len(chosen), trials=len(trials), points=points,
                         bytes=size, shards=tuple(manifest["shards"]))


def _of_shard(runs: list, of_grid: list, shard: str | None, spec_text: str) -> tuple[list, list]:
    """The grid runs and trial runs an export holds: all of the grid's; with ``shard``, the trials of that part of
    the spec (orchestrator.rules.shards), under whichever grid run made them (a part started afresh skips trials that
    another part or an import finished), and those grid runs."""
    ids = {p.info.run_id for p in of_grid}
    trials = [r for r in runs if r.data.tags.get(KIND_TAG) == Kind.TRIAL and r.data.tags.get(PARENT_TAG) in ids]
    if shard is None:
        return of_grid, trials
    from orchestrator.rules.shards import Shard
    from orchestrator.tracking.readback import grid_spec

    spec = grid_spec(spec_text)
    if spec is None:  # a spec this process cannot read (a plugin not named): the part's own grid runs' trials
        chosen = [p for p in of_grid if p.data.tags.get(SHARD_TAG) == shard]
        mine = {p.info.run_id for p in chosen}
        return chosen, [r for r in trials if r.data.tags.get(PARENT_TAG) in mine]
    keys = {cfg.key for cfg in Shard.parse(shard).trials(spec.trials())}
    trials = [r for r in trials if r.data.tags.get(TRIAL_KEY_TAG) in keys]
    made = {r.data.tags.get(PARENT_TAG) for r in trials}
    return [p for p in of_grid if p.data.tags.get(SHARD_TAG) == shard or p.info.run_id in made], trials


def _write_run(client, run, into: Path) -> int:
    """The run's JSON and metric CSV; returns its metric points."""
    run_id = run.info.run_id
    try:
        listed = {a.path for a in client.list_artifacts(run_id)}
    except Exception:
        listed = set()
    artifacts = {name: text for name in TEXT_ARTIFACTS if name in listed
                 and (text := artifact_text(client, run_id, name)) is not None}
    record = {"run_id": run_id, "name": run.info.run_name, "status": run.info.status,
              "start_time": run.info.start_time, "end_time": run.info.end_time, "params": dict(run.data.params),
              "tags": {k: v for k, v in run.data.tags.items() if k != COUNTED_TAG}, "artifacts": artifacts}
    (into / f"{run_id}.json").write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(METRIC_COLUMNS)
    points = 0
    for key in sorted(run.data.metrics):
        history = sorted(client.get_metric_history(run_id, key), key=lambda m: (m.step, m.timestamp))
        for m in history:
            writer.writerow((key, m.step, m.timestamp, _value(m.value)))
        points += len(history)
    (into / f"{run_id}.metrics.csv").write_text(buffer.getvalue())
    return points


# --- reading ------------------------------------------------------------------------------------------------


def is_export(folder: str | os.PathLike) -> bool:
    return (Path(folder) / MANIFEST).is_file()


def read_export(folder: str | os.PathLike) -> Export:
    """The export at ``folder``, checked whole before anything uses it: its format, and every file the manifest
    lists present with its size and checksum (one line naming the first that is not)."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        raise ExportError(f"{folder}: not an auxrl export (no {MANIFEST}; `auxrl export NAME --to {folder}` writes "
                          "one)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ExportError(f"{path}: unreadable ({type(err).__name__}); export the grid again") from None
    fmt = manifest.get("format") if isinstance(manifest, dict) else None
    if not isinstance(fmt, int):
        raise ExportError(f"{path}: no format number; not an export this auxrl wrote")
    if fmt > FORMAT:
        raise ExportError(f"{folder}: export format {fmt} is newer than this auxrl reads ({FORMAT}): update auxrl")
    if fmt < FORMAT:
        raise ExportError(f"{folder}: export format {fmt} is older than this auxrl reads ({FORMAT})")
    missing = [k for k in ("grid", "spec_digest", "files") if not manifest.get(k)]
    if missing:
        raise ExportError(f"{path}: lacks {', '.join(missing)}; export the grid again")
    for name, want in manifest["files"].items():
        file = folder / name
        if not file.is_file():
            raise ExportError(f"{folder}: {name} is missing (the export was cut short or edited); export it again")
        if file.stat().st_size != want.get("bytes") or _sha256(file) != want.get("sha256"):
            raise ExportError(f"{folder}: {name} differs from what was exported (size or checksum: truncated or "
                              "edited); export it again")
    export = Export(folder=folder, manifest=manifest)
    for name in sorted(manifest["files"]):
        if name.startswith("runs/") and name.endswith(".json"):
            run_id = name.removeprefix("runs/").removesuffix(".json")
            try:
                data = json.loads((folder / name).read_text())
                run = RunFile(**{k: data[k] for k in RunFile.__dataclass_fields__})
            except (ValueError, KeyError, TypeError) as err:
                raise ExportError(f"{folder}: {name} is not a run as auxrl export writes one ({type(err).__name__}: "
                                  f"{str(err)[:80]}); export it again") from None
            if run.run_id != run_id or not _RUN_ID.fullmatch(run_id) or f"runs/{run_id}.metrics.csv" not in \
                    manifest["files"]:
                raise ExportError(f"{folder}: {name} names run {str(run.run_id)[:40]!r} or lacks its listed metrics "
                                  "file; not an export auxrl wrote")
            export.runs.append(replace(run, artifacts={k: v for k, v in run.artifacts.items()
                                                       if k in TEXT_ARTIFACTS and isinstance(v, str)}))
    return export
