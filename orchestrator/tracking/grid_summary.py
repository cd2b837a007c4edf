"""A grid's summary: one ``SummaryRow`` per trial, scored by the one scorer (orchestrator.rules.scoring), as the driver
counts its trials and the grid's parent run keeps them (``summary.csv``); and what a scored run is given."""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from typing import TypedDict

from orchestrator.rules.scoring import SE80_AT_START, RunScore
from orchestrator.tracking.outbox import metric
from workers.records import SCORE_METRIC_TAG, SCORED_TAG, SE80_NOTE_TAG, her_text

SUMMARY_FILE = "summary.csv"  # artifact of the grid's parent run


class SummaryRow(TypedDict):
    """A trial of the grid, scored or not: a row of ``summary.csv``, in its column order. "" where undefined."""

    key: str
    env: str
    algo: str
    her: str  # true / false
    aux: str
    seed: int
    status: str  # workers.records.Status
    run_id: str  # "" while the run's creation waits in the outbox, or for a trial not started
    final: float | str  # the last evaluation of the run's score metric
    max: float | str
    se80: float | str
    se80_reached: str  # true / false
    norm_max_return: float | str
    diverged_at: int | str
    note: str  # the scorer's remark, and where it diverged


SUMMARY_COLUMNS = tuple(SummaryRow.__annotations__)


def summary_row(score: RunScore, run_id: str | None) -> SummaryRow:
    """The row of one scored (or unscored) trial whose run is ``run_id``."""
    run = score.run
    row = SummaryRow(key=run.key, env=run.env, algo=run.algo, her=her_text(run.her), aux=run.aux, seed=run.seed,
                     status=run.status, run_id=run_id or "", final="", max="", se80="", se80_reached="",
                     norm_max_return="", diverged_at="", note=score.note)
    if run.diverged:
        row["diverged_at"] = run.divergence_step
        row["note"] = "; ".join(filter(None, [f"diverged at step {run.divergence_step}: not scored", score.note]))
    if run.curve is not None and not run.diverged:
        row["final"], row["max"] = float(run.curve.values[-1]), float(run.curve.values.max())
    if score.scored:
        row.update(se80="" if score.se80 is None else score.se80, se80_reached=str(score.reached).lower(),
                   norm_max_return=score.norm_max_return)
    return row


def score_batch(score: RunScore) -> dict[str, list]:
    """What a scored run is given, once: the metrics ``norm_max_return`` (and ``se80`` where it reached the
    threshold) at step 0 and the tags that say it was scored, by which metric (a ``log_batch`` write's args)."""
    metrics = [metric("norm_max_return", score.norm_max_return, 0)]
    if score.se80 is not None:
        metrics.append(metric("se80", score.se80, 0))
    tags = [["se80_reached", str(score.reached).lower()], [SCORED_TAG, "true"], [SCORE_METRIC_TAG, score.run.metric]]
    if score.se80 == 0.0:  # drawn in the task view's scatter at 0; its table says why
        tags.append([SE80_NOTE_TAG, f"SE80 0: {SE80_AT_START}"])
    return {"metrics": metrics, "tags": tags}


def summary_csv(rows: Sequence[SummaryRow]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(SUMMARY_COLUMNS))
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()
