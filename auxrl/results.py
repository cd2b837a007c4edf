"""A grid's results as pandas DataFrames, for a notebook: counted as ``auxrl status`` and ``auxrl report`` count
them (the newest grid's runs, one per trial, each seed once) and scored by the same scorer, from a tracking store
or from export folders (``auxrl export``).

    from auxrl import results
    scores = results.scores("pendulum_cpu")                    # ./mlflow.db, or MLFLOW_TRACKING_URI
    scores = results.scores("pendulum_cpu", exports=["docs/reproductions/pendulum_cpu/exports/shard-1-of-2", ...])
    scores[["env", "algo", "aux", "norm_max_return_mean", "se80_mean"]]
    scores.attrs["notes"]                                       # what the numbers leave out, as the report says it

``scores`` has the columns of the report's table.csv (one row per env x algo x her x task), ``answer`` the report's
headline (each task minus its baseline, with its interval), ``runs`` one row per counted run, ``curves`` one row
per evaluation. A diverged run's curve is left out of
``curves`` and its scores are empty, as everywhere in auxrl: no number is computed from NaN.
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import pandas as pd

from dashboards.analysis import has_diverged, result_curve, run_best, score_cells
from dashboards.headline import headline
from dashboards.tables import diverged_note, numeric_rows
from orchestrator.rules.errors import UserError
from orchestrator.tracking.readback import ExperimentRecord, load_experiment
from workers.records import her_text

__all__ = ["answer", "curves", "record", "runs", "scores"]


@contextlib.contextmanager
def _opened(grid: str, tracking_uri: str | None, exports: Sequence[str | Path] | None,
            all_runs: bool = False) -> Iterator[ExperimentRecord]:
    if not exports:
        yield load_experiment(grid, tracking_uri=tracking_uri, all_runs=all_runs)
        return
    from orchestrator.tracking.imports import as_exported, imported_store
    from orchestrator.tracking.portable import read_export

    found = {read_export(folder).grid for folder in exports}
    if found != {grid}:
        raise UserError(f"the exports hold grid {', '.join(sorted(found))}, not {grid!r}")
    with tempfile.TemporaryDirectory(prefix="auxrl-results-") as directory:
        uri = imported_store(exports, directory)  # a store of its own: every counting rule applies as to the grid's
        yield as_exported(load_experiment(grid, tracking_uri=uri, all_runs=all_runs), uri)


def record(grid: str, *, tracking_uri: str | None = None, exports: Sequence[str | Path] | None = None,
           all_runs: bool = False) -> ExperimentRecord:
    """The grid as auxrl reads it back (its counted runs with their curves, its spec and parent run)."""
    with _opened(grid, tracking_uri, exports, all_runs) as found:
        return found


def _notes(rec: ExperimentRecord, cells) -> list[str]:
    """What the numbers leave out, as the report says it: runs counting set aside, unscored groups, diverged seeds."""
    notes = list(rec.left_out)
    for group in dict.fromkeys(c.group for c in cells):
        reason = next(c.unscored_reason for c in cells if c.group == group)
        if reason:
            notes.append(f"{group.label}: not scored: {reason}")
    notes += [diverged_note(c) for c in cells if c.diverged]
    return notes


def scores(grid: str, *, tracking_uri: str | None = None, exports: Sequence[str | Path] | None = None,
           of: ExperimentRecord | None = None) -> pd.DataFrame:
    """One row per env x algo x her x task, the columns and numbers of the report's table.csv
    (``norm_max_return_mean``, ``se80_mean``, their worst and best, ``scored``, ``se80_reached``, ...); its
    ``attrs["notes"]`` say what they leave out. ``of``: a record already read (``record``)."""
    rec = of or record(grid, tracking_uri=tracking_uri, exports=exports)
    cells = score_cells(rec.runs, rec.expected)
    out = pd.DataFrame(numeric_rows(cells))
    out.attrs["notes"] = _notes(rec, cells)
    return out


def answer(grid: str, *, tracking_uri: str | None = None, exports: Sequence[str | Path] | None = None,
           of: ExperimentRecord | None = None) -> pd.DataFrame:
    """The report's headline: per env x algo x her, each task's normalised max return and SE80 minus the
    baseline's, with a bootstrap 95% interval over seeds where both sides have 3 (else none: ``*_low`` empty),
    the seed counts and the sentence the report prints."""
    rec = of or record(grid, tracking_uri=tracking_uri, exports=exports)
    rows = []
    for line in headline(score_cells(rec.runs, rec.expected)):
        row = {"env": line.group.env, "algo": line.group.algo, "her": her_text(line.group.her), "aux": line.aux,
               "scored": line.scored, "se80_reached": line.se80.size,
               "norm_max_return_mean": float(line.norm.mean()) if line.norm.size else None,
               "se80_mean": float(line.se80.mean()) if line.se80.size else None}
        for name, diff in (("norm_max_return", line.norm_diff), ("se80", line.se80_diff)):
            row[f"{name}_minus_baseline"] = diff.point if diff else None
            row[f"{name}_minus_baseline_low"] = diff.low if diff else None
            row[f"{name}_minus_baseline_high"] = diff.high if diff else None
        row["in_words"] = line.sentence()
        rows.append(row)
    return pd.DataFrame(rows)


def runs(grid: str, *, tracking_uri: str | None = None, exports: Sequence[str | Path] | None = None,
         of: ExperimentRecord | None = None) -> pd.DataFrame:
    """One row per counted run: its cell, seed, status, steps, best and final evaluation, SE80 and normalised
    max return (empty where the scorer gives none), where it diverged, and its machine and commit."""
    rec = of or record(grid, tracking_uri=tracking_uri, exports=exports)
    scored = {r.run_id: (se80, norm) for c in score_cells(rec.runs, rec.expected)
              for r, se80, norm in zip(c.runs, c.se80, c.norm, strict=True)}
    rows = []
    for r in rec.runs:
        curve = result_curve(r)
        se80, norm = scored.get(r.run_id, (None, None))
        rows.append({"run_id": r.run_id, "env": r.env, "algo": r.algo, "her": her_text(r.her), "aux": r.aux,
                     "seed": r.seed, "status": r.status, "steps_done": r.steps_done, "total_steps": r.total_steps,
                     "metric": r.metric, "best_eval": run_best(r),
                     "final_eval": float(curve.values[-1]) if curve is not None else None,
                     "se80": se80, "norm_max_return": norm, "diverged": has_diverged(r),
                     "diverged_at": r.diverged_at, "failure_reason": r.failure_reason, **dict(r.machine)})
    return pd.DataFrame(rows)


def curves(grid: str, *, tracking_uri: str | None = None, exports: Sequence[str | Path] | None = None,
           of: ExperimentRecord | None = None) -> pd.DataFrame:
    """One row per evaluation of every counted run that did not diverge (the curves the report draws and
    scores): run_id, env, algo, her, aux, seed, metric, step, value."""
    rec = of or record(grid, tracking_uri=tracking_uri, exports=exports)
    frames = []
    for r in rec.runs:
        curve = result_curve(r)
        if curve is None:
            continue
        frames.append(pd.DataFrame({"run_id": r.run_id, "env": r.env, "algo": r.algo, "her": her_text(r.her),
                                    "aux": r.aux, "seed": r.seed, "metric": r.metric,
                                    "step": curve.steps.astype(int), "value": curve.values.astype(float)}))
    columns = ["run_id", "env", "algo", "her", "aux", "seed", "metric", "step", "value"]
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=columns)
