"""Two (or more) grids side by side: ``auxrl report A B``. For the cells the grids share (the same tasks on
two commits, two OFENet widths, two presets), one table with each grid's normalised max return and SE80
(each scored against its own baseline), the difference of each later grid from the first with a bootstrap
interval over their seeds, and the curves overlaid. Seeds are never pooled across grids: that is
``--pool``, which the command allows only for grids of one spec digest (then it is one report of their runs).
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from dashboards.analysis import Cell, result_curve, score_cells, seed_band
from dashboards.headline import difference as seed_difference
from orchestrator.tracking.readback import ExperimentRecord
from workers.auxiliary import color
from workers.auxiliary import order as order_tasks
from workers.records import CellKey, her_text

LINESTYLES = ("-", "--", ":", "-.")  # one per grid, in the order given


@dataclass(frozen=True)
class Comparison:
    grids: list[str]
    shared: list[CellKey]
    """Cells every grid has, in the report's order."""
    only: dict[str, list[CellKey]]
    """Per grid, its cells the others lack (named, not compared)."""
    rows: list[dict]
    figures: dict[str, plt.Figure]


def _scored(values: Sequence[float | None]) -> np.ndarray:
    return np.array([v for v in values if v is not None], dtype=float)


def _mean_text(values: np.ndarray) -> str:
    return "-" if not values.size else f"{values.mean():.3f} (n={values.size})"


def difference(a: np.ndarray, b: np.ndarray, *, reps: int = 2000, seed: int = 0) -> str:
    """mean(b) - mean(a) with a percentile bootstrap 95% interval (each grid's seeds resampled on their own);
    below MIN_INTERVAL_SEEDS seeds on either side, the difference without an interval, said so (the headline's
    rule: dashboards.headline.difference)."""
    d = seed_difference(a, b, reps=reps, seed=seed)
    if d.point is None:
        return "-"
    if d.low is None:
        return f"{d.point:+.3f} (n={a.size} and {b.size}: not an interval)"
    return f"{d.point:+.3f} [{d.low:+.3f}, {d.high:+.3f}]"


def compare(records: Sequence[ExperimentRecord], *, reps: int = 2000) -> Comparison:
    """The comparison of ``records`` (the first is the reference every difference is taken from)."""
    names = [r.experiment for r in records]
    cells = [{c.key: c for c in score_cells(r.runs, r.expected)} for r in records]
    shared = [k for k in cells[0] if all(k in other for other in cells[1:])]
    only = {name: [k for k in by_key if k not in shared] for name, by_key in zip(names, cells, strict=True)}
    rows = []
    for key in shared:
        row: dict = {"env": key.env, "algo": key.algo, "her": her_text(key.her), "aux": key.aux}
        norms = []
        for name, by_key in zip(names, cells, strict=True):
            cell: Cell = by_key[key]
            norm, se80 = _scored(cell.norm), _scored(cell.se80)
            norms.append(norm)
            row[f"{name}: norm max return"] = cell.unscored_reason or _mean_text(norm)
            row[f"{name}: SE80"] = cell.unscored_reason or _mean_text(se80)
        for name, norm in zip(names[1:], norms[1:], strict=True):
            row[f"{name} - {names[0]}: norm max return"] = difference(norms[0], norm, reps=reps)
        rows.append(row)
    figures = {}
    for algo, her in dict.fromkeys((k.algo, k.her) for k in shared):
        figures[f"compare_{algo}{'_her' if her else ''}"] = _overlay(records, [k for k in shared
                                                                              if (k.algo, k.her) == (algo, her)])
    return Comparison(names, shared, only, rows, figures)


def _overlay(records: Sequence[ExperimentRecord], keys: Sequence[CellKey]) -> plt.Figure:
    """Each shared cell's seed-mean curve per grid (a task's colour, a grid's line style), min-max bands."""
    from dashboards.figures import SCORE_LABELS

    envs = sorted({k.env for k in keys})
    fig, axes = plt.subplots(1, len(envs), figsize=(4.6 * len(envs), 3.6), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=True):
        for aux in order_tasks(k.aux for k in keys if k.env == env):
            key = next(k for k in keys if k.env == env and k.aux == aux)
            for record, style in zip(records, LINESTYLES * len(records), strict=False):
                curves = [c for r in record.runs if r.cell == key and (c := result_curve(r)) is not None]
                if not curves:
                    continue
                steps, mean, low, high = seed_band(curves)
                ax.plot(steps, mean, color=color(aux), linestyle=style,
                        label=f"{'baseline' if aux == 'none' else aux}, {record.experiment} ({len(curves)})")
                ax.fill_between(steps, low, high, color=color(aux), alpha=0.12, linewidth=0)
        ax.set_title(env)
        ax.set_xlabel("training steps")
        metrics = sorted({r.metric for record in records for r in record.runs if r.env == env})
        ax.set_ylabel(" / ".join(SCORE_LABELS.get(m, m) for m in metrics))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, title="task, grid (seeds)", title_fontsize=7)
    algo, her = keys[0].algo, keys[0].her
    fig.suptitle(f"{algo.upper()}{' + HER' if her else ''}: the grids' shared cells, seed mean (line style: grid), "
                 "band = min-max across seeds; no seed pooled across grids", fontsize=9, wrap=True)
    fig.tight_layout()
    return fig


def write_comparison(result: Comparison, records: Sequence[ExperimentRecord], out: Path, *,
                     formats: Sequence[str] = ("png",)) -> list[str]:
    """compare.csv / .md, the overlaid curves and a self-contained index.html in ``out``; returns its notes
    (what each grid's reader left out, and the cells not in every grid)."""
    from dashboards.page import DPI, embedded_png
    from dashboards.tables import markdown_table, write_csv

    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "compare.csv", result.rows)
    (out / "compare.md").write_text(markdown_table(result.rows))
    notes = [f"{r.experiment}: {line}" for r in records for line in r.left_out]
    for name, keys in result.only.items():
        if keys:
            listed = ", ".join(f"{k.env} {k.algo}{'+her' if k.her else ''} {k.aux}" for k in keys)
            notes.append(f"{name}: {len(keys)} cells not in every grid, not compared ({listed})")
    title = " vs ".join(result.grids)
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>auxrl: {html.escape(title)}</title><style>"
             "body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}td,th{border:1px solid #ccc;"
             "padding:3px 6px;font-size:13px}img{max-width:100%}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>",
             "<p>Each grid is scored against its own baseline; a difference is the later grid's mean minus the "
             "first's, "
             "with a bootstrap 95% interval over their seeds (none from fewer than 3 seeds a side); no seed is pooled "
             "across grids.</p>"]
    if notes:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>")
    for name, fig in result.figures.items():
        for fmt in formats:
            fig.savefig(out / f"{name}.{fmt}", dpi=DPI)
        parts.append(f"<h2>{html.escape(name)}</h2><img src='{embedded_png(fig)}' alt='{html.escape(name)}'>")
        plt.close(fig)
    header = "".join(f"<th>{html.escape(k)}</th>" for k in result.rows[0])
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in row.values()) + "</tr>"
                   for row in result.rows)
    parts.append(f"<h2>Shared cells</h2><table><tr>{header}</tr>{body}</table></body></html>")
    (out / "index.html").write_text("\n".join(parts))
    return notes
