"""A report's raw curves as plain data beside it, and the experiment read back from them, so that every
number a committed report shows can be recomputed from the repository (tests/test_reproductions.py).

``curves.csv`` (format 1): a comment line naming the format, then one row per evaluation of every run the
report was made from (a run with no evaluation yet: one row with empty ``step`` and ``value``), with the
run's id and grid axes, its status, length and the metric it is scored by. ``spec.yaml``: the grid's spec as
its parent run recorded it (the expected trial counts). Columns, in order: ``CURVE_COLUMNS``.

Read them with any CSV reader (pandas: ``pd.read_csv(path, comment="#")``) or with ``read_record``, which
gives the ``ExperimentRecord`` that ``dashboards.report.build`` scores and draws: ``auxrl report --curves
DIR`` does exactly that.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

from orchestrator.tracking.readback import ExperimentRecord, RunRecord, expected_counts
from workers.metrics import Curve
from workers.records import MACHINE_PARAMS, MACHINE_TAGS, Status, her_of, her_text, seed_of

CURVES_FILE, SPEC_FILE = "curves.csv", "spec.yaml"
CURVES_FORMAT = 1
FORMAT_LINE = f"# auxrl curves format {CURVES_FORMAT}: one row per evaluation of each run (dashboards/raw_curves.py)"
MACHINE = (*MACHINE_PARAMS, *MACHINE_TAGS)  # where and on which code each run computed (empty: not recorded)
CURVE_COLUMNS = ("run_id", "env", "algo", "her", "aux", "seed", "status", "total_steps", "metric", "diverged_at",
                 "step", "value", *MACHINE)


class CurvesError(ValueError):
    """A curves file this version cannot read; the message says which and why."""


def write_curves(record: ExperimentRecord, out: Path) -> list[Path]:
    """``curves.csv`` (and ``spec.yaml`` where the grid's spec is known) of ``record`` in ``out``."""
    path = out / CURVES_FILE
    with path.open("w", newline="") as f:
        f.write(FORMAT_LINE + "\n")
        writer = csv.writer(f)
        writer.writerow(CURVE_COLUMNS)
        for run in sorted(record.runs, key=lambda r: (r.env, r.algo, r.her, r.aux, r.seed, r.run_id)):
            axes = [run.run_id, run.env, run.algo, her_text(run.her), run.aux, run.seed, run.status,
                    run.total_steps, run.metric, "" if run.diverged_at is None else run.diverged_at]
            machine = [dict(run.machine).get(name, "") for name in MACHINE]
            points = [] if run.curve is None else zip(run.curve.steps.tolist(), run.curve.values.tolist(), strict=True)
            rows = [[*axes, int(step), repr(float(value)), *machine] for step, value in points] \
                or [[*axes, "", "", *machine]]
            writer.writerows(rows)
    written = [path]
    if record.spec_text:
        (out / SPEC_FILE).write_text(record.spec_text)
        written.append(out / SPEC_FILE)
    return written


def read_runs(path: Path) -> list[RunRecord]:
    """The runs of a ``curves.csv``, each with its curve, machine and code, as ``readback`` gives them from
    MLflow (its training rate, which no table shows, left empty)."""
    with path.open(newline="") as f:
        first = f.readline().rstrip("\n")
        if first != FORMAT_LINE:
            raise CurvesError(f"{path}: not an auxrl curves file of format {CURVES_FORMAT} (first line {first[:80]!r})")
        reader = csv.DictReader(f)
        if tuple(reader.fieldnames or ()) != CURVE_COLUMNS:
            raise CurvesError(f"{path}: columns {reader.fieldnames} are not {list(CURVE_COLUMNS)}")
        rows: dict[str, list[dict[str, str]]] = {}
        for row in reader:
            rows.setdefault(row["run_id"], []).append(row)
    runs = []
    for run_id, points in rows.items():
        try:
            runs.append(_run_of(run_id, points))
        except (ValueError, TypeError) as err:  # a TagError among them: an edited seed or her
            raise CurvesError(f"{path}: run {run_id[:8]}: {err} (the file was edited or cut short)") from None
    return runs


def _run_of(run_id: str, points: list[dict[str, str]]) -> RunRecord:
    """One run of a curves file, from its rows."""
    head = points[0]
    steps = [int(p["step"]) for p in points if p["step"] != ""]
    values = [float(p["value"]) for p in points if p["step"] != ""]
    curve = Curve.of(steps, values) if steps else None
    total = int(head["total_steps"])
    done = total if head["status"] == Status.FINISHED else (steps[-1] if steps else 0)
    return RunRecord(run_id=run_id, env=head["env"], algo=head["algo"], aux=head["aux"],
                     seed=seed_of(head["seed"]), her=her_of(head["her"]), status=head["status"],
                     total_steps=total, metric=head["metric"], curve=curve, steps_done=done,
                     diverged_at=int(head["diverged_at"]) if head["diverged_at"] else None,
                     machine=tuple((name, head[name]) for name in MACHINE if head[name]))


def read_record(directory: Path, experiment: str | None = None) -> ExperimentRecord:
    """The experiment a report directory's ``curves.csv`` (and ``spec.yaml``) hold."""
    path = directory / CURVES_FILE
    if not path.is_file():
        raise CurvesError(f"{directory}: no {CURVES_FILE} (a report written before auxrl kept its curves, or not "
                          "a report directory)")
    spec = directory / SPEC_FILE
    spec_text = spec.read_text() if spec.is_file() else None
    return ExperimentRecord(experiment=experiment or directory.name, runs=read_runs(path), parent_run_id=None,
                            spec_text=spec_text, expected=expected_counts(spec_text))


def same_numbers(a: Sequence[dict], b: Sequence[dict], *, rel: float = 1e-9) -> list[str]:
    """Where two tables of the same shape differ (numbers within ``rel``, anything else exactly), as lines;
    empty when they agree. Values are compared as the CSV writes them: text."""
    if len(a) != len(b):
        return [f"{len(a)} rows against {len(b)}"]
    out = []
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        if list(x) != list(y):
            out.append(f"row {i}: columns {list(x)} against {list(y)}")
            continue
        for key in x:
            u, v = str(x[key]), str(y[key])
            if u == v:
                continue
            try:
                p, q = float(u), float(v)
            except ValueError:
                out.append(f"row {i} {key}: {u!r} against {v!r}")
                continue
            if not (math.isclose(p, q, rel_tol=rel, abs_tol=1e-12) or (math.isnan(p) and math.isnan(q))):
                out.append(f"row {i} {key}: {u} against {v}")
    return out
