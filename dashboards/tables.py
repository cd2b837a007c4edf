"""The report's tables: each cell's scores formatted for reading (Markdown, HTML) and as numbers (CSV), the
aggregate across environments, and the machines and code the runs computed on. Written as CSV and Markdown
by the helpers here (dashboards.report and dashboards.compare both)."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dashboards.analysis import MIN_INTERVAL_SEEDS, Aggregate, Cell, divergence_step
from orchestrator.tracking.readback import RunRecord
from workers.records import COMMIT_TAG, DIRTY_TAG, FALLBACK_TAG, MachineParams, her_text

RUNS_COLUMN = "runs (seed:run id)"
BEST_COLUMN = "best eval mean [worst, best] (n)"
"""Each run's best evaluation in the score's units, scored or not (``auxrl status`` calls it best eval)."""

def _fmt(values: Sequence[float | None], scored: Sequence[bool], *, lower_is_better: bool) -> str:
    """mean [lowest, highest] (n) of the scored seeds' values, so SE80 reads [fastest, slowest] and normalised
    max return [worst, best]; from fewer than MIN_INTERVAL_SEEDS seeds their values, not an interval;
    ``(k never)``: scored seeds without one (SE80 not reached). Unscored seeds (running, failed, diverged) are
    neither."""
    mean, _, best = _stats(values, lower_is_better=lower_is_better)
    if mean is None:
        return "never reached" if any(scored) else "-"
    defined = sorted(v for v in values if v is not None)
    undefined = sum(v is None and s for v, s in zip(values, scored, strict=True))
    missing = f" ({undefined} never)" if undefined else ""
    at_start = " (threshold met before training)" if lower_is_better and best == 0.0 else ""
    n = len(defined)
    if n == 1:
        spread = " (n=1)"
    elif n < MIN_INTERVAL_SEEDS:
        spread = f" (n={n}: {', '.join(f'{v:.3f}' for v in defined)}; not an interval)"
    else:
        spread = f" [{defined[0]:.3f}, {defined[-1]:.3f}] (n={n})"
    return f"{mean:.3f}{spread}{missing}{at_start}"


def _stats(values: Sequence[float | None], *, lower_is_better: bool) -> tuple[float | None, ...]:
    """(mean, worst, best) of the defined values, None where there are none."""
    defined = [v for v in values if v is not None]
    if not defined:
        return None, None, None
    worst, best = (max(defined), min(defined)) if lower_is_better else (min(defined), max(defined))
    return float(np.mean(defined)), worst, best


def _sd(values: Sequence[float]) -> float | None:
    """Sample standard deviation (ddof 1); None for fewer than two values."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else None


def _steps(steps: Sequence[int]) -> str:
    return ("step " if len(steps) == 1 else "steps ") + ", ".join(f"{s:,}" for s in steps)


def diverged_text(cell: Cell) -> str:
    """The table's "seeds diverged": '1 of 3 at step 4,000', or '-'."""
    steps = sorted(divergence_step(r) for r in cell.diverged)
    return f"{len(steps)} of {len(cell.runs)} at {_steps(steps)}" if steps else "-"


def _why_diverged(run: RunRecord) -> str:
    """seed N: what went non-finite (as the run's tags record it; for a run recorded before its quantity was, its
    whole failure reason; for one recorded before divergence was detected, its curve's first non-finite point)."""
    if run.divergence is not None and run.divergence.what is not None:
        return f"seed {run.seed}: {run.divergence.what}"
    if run.diverged_at is not None and run.failure_reason:
        return f"seed {run.seed}: {run.failure_reason}"
    if run.diverged_at is None and run.curve is not None:
        bad = run.curve.values[~np.isfinite(run.curve.values)][0]
        return f"seed {run.seed}: {run.metric} is {bad}, recorded as {run.status} before divergence was detected"
    return f"seed {run.seed}"


def diverged_note(cell: Cell) -> str:
    """'k of n seeds diverged at steps ...' with each seed's reason, for the notes."""
    runs = sorted(cell.diverged, key=divergence_step)
    return (f"{cell.group.label} / {cell.aux}: {len(runs)} of {len(cell.runs)} seeds diverged at "
            f"{_steps([divergence_step(r) for r in runs])} ({'; '.join(_why_diverged(r) for r in runs)})")


def table_rows(cells: Sequence[Cell]) -> list[dict]:
    """One row per cell, formatted for reading (Markdown, HTML)."""
    rows = []
    for c in cells:
        finals, sd = c.finals, _sd(c.finals)
        final = "-" if not finals else f"{np.mean(finals):.3f}" + (f" +- {sd:.3f}" if sd is not None else "") + \
            f" (n={len(finals)})"
        scored = [v is not None for v in c.norm]
        rows.append({
            "env": c.group.env, "algo": c.group.algo, "her": her_text(c.group.her), "aux": c.aux,
            "se80 mean [fastest, slowest] (n)": c.unscored_reason or _fmt(c.se80, scored, lower_is_better=True),
            "norm max return mean [worst, best] (n)": c.unscored_reason or _fmt(c.norm, scored,
                                                                                 lower_is_better=False),
            BEST_COLUMN: _fmt(c.bests, [True] * len(c.bests), lower_is_better=False),
            "final mean +- sd (n)": final,
            "runs / expected": f"{len(c.runs)} / {c.expected if c.expected is not None else '?'}",
            "seeds diverged": diverged_text(c),
            RUNS_COLUMN: " ".join(f"s{r.seed}:{r.run_id[:8]}" for r in c.runs),
        })
    return rows


def numeric_rows(cells: Sequence[Cell]) -> list[dict]:
    """The same cells as numbers (table.csv): empty where undefined, sd the sample standard deviation."""
    rows = []
    for c in cells:
        se_mean, se_worst, se_best = _stats(c.se80, lower_is_better=True)
        nm_mean, nm_worst, nm_best = _stats(c.norm, lower_is_better=False)
        best_mean, best_worst, best_best = _stats(c.bests, lower_is_better=False)
        finals = c.finals
        rows.append({
            "env": c.group.env, "algo": c.group.algo, "her": her_text(c.group.her), "aux": c.aux,
            "se80_mean": se_mean, "se80_worst": se_worst, "se80_best": se_best,
            "se80_reached": sum(v is not None for v in c.se80), "scored": sum(v is not None for v in c.norm),
            "norm_max_return_mean": nm_mean, "norm_max_return_worst": nm_worst, "norm_max_return_best": nm_best,
            "best_eval_mean": best_mean, "best_eval_worst": best_worst, "best_eval_best": best_best,
            "final_mean": float(np.mean(finals)) if finals else None, "final_sd": _sd(finals),
            "runs": len(c.runs), "expected": c.expected,
            "diverged": len(c.diverged), "diverged_at": " ".join(str(divergence_step(r)) for r in c.diverged),
            "note": c.note, "run_ids": " ".join(r.run_id for r in c.runs),
        })
    return rows


NOT_RECORDED = "not recorded"


def machine_rows(runs: Sequence[RunRecord]) -> list[dict]:
    """"Machine and code": one row per distinct CPU model, bf16 ISA, precision used (GPU where one ran) and
    code commit of the runs (params the trial logged, tags of the code that submitted it), with how many runs
    each; most runs first. "not recorded" where runs predate the param or tag."""
    counts: dict[tuple[MachineParams, str | None], int] = {}
    for run in runs:
        info, machine = dict(run.machine), run.machine_params
        commit = info.get(COMMIT_TAG)
        if commit and info.get(DIRTY_TAG) == "true":
            commit += " (with uncommitted changes)"
        if run.plugins:  # the code of its plugin tasks and agents (workers.plugins)
            commit = f"{commit or NOT_RECORDED}; plugins {run.plugins}"
        if machine.precision_used and info.get(FALLBACK_TAG):  # auto's bf16 self-check failed: fp32, and why
            machine = machine._replace(precision_used=f"{machine.precision_used} (bf16 refused: "
                                                      f"{info[FALLBACK_TAG][:120]})")
        counts[machine, commit] = counts.get((machine, commit), 0) + 1
    gpu = any(machine.gpu_model for machine, _ in counts)
    rows = []
    for (machine, commit), n in sorted(counts.items(), key=lambda kv: (-kv[1], str((*kv[0][0], kv[0][1])))):
        row = {"CPU": machine.cpu_model or NOT_RECORDED, "bf16 ISA": machine.cpu_isa or NOT_RECORDED,
               "precision": machine.precision_used or NOT_RECORDED}
        if gpu:
            row["GPU"] = machine.gpu_model or "none"
        rows.append({**row, "code commit": commit or NOT_RECORDED, "runs": n})
    return rows


def markdown_table(rows: Sequence[dict]) -> str:
    if not rows:
        return "(nothing to show)\n"
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_csv(path: Path, rows: Sequence[dict]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["empty"])
        writer.writeheader()
        writer.writerows(rows)


def aggregate_rows(aggregates: Sequence[Aggregate]) -> list[dict]:
    def fmt(x: float | None) -> str:
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"

    def interval(low: float | None, high: float | None, fewest: int) -> str:
        if low is None:
            return "-"
        if fewest < MIN_INTERVAL_SEEDS:
            return f"n={fewest} per cell: not an interval"
        return f"[{fmt(low)}, {fmt(high)}]"

    def number(x: float | None, fewest: int) -> str:  # below 3 seeds a cell, no aggregate is a number to quote
        if x is not None and fewest < MIN_INTERVAL_SEEDS:
            return f"too few seeds (n={fewest} per cell)"
        return fmt(x)

    return [{"pooled": a.pooled, "aux": a.aux, "runs": a.runs, "IQM norm max return": number(a.iqm, a.fewest),
             "IQM 95% CI": interval(a.iqm_low, a.iqm_high, a.fewest),
             "P(improvement over baseline)": number(a.p_improve, a.fewest_pair),
             "P 95% CI": interval(a.p_low, a.p_high, a.fewest_pair) if a.p_improve is not None else "-",
             "diverged (left out)": a.diverged} for a in aggregates]
