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
    differences: list[tuple[str, list[str]]] = ()
    """Every setting in which the grids' specs differ (``ofenet.units``: one value per grid), resolved presets
    included (``spec_differences``), first; then each grid's commit and machine."""
    provenance: list[str] = ()
    """Per grid: its commits and machines, as its runs recorded them."""


def _scored(values: Sequence[float | None]) -> np.ndarray:
    return np.array([v for v in values if v is not None], dtype=float)


def _mean_text(values: np.ndarray) -> str:
    return "-" if not values.size else f"{values.mean():.3f} (n={values.size})"


def _seeds_text(values: np.ndarray) -> str:
    """The seeds' range: what n = 2 shows instead of an interval."""
    if not values.size:
        return "-"
    return f"{values.min():.3f}" if values.size == 1 else f"{values.min():.3f} to {values.max():.3f}"


def _flat(data, prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for key, value in (data or {}).items():
        if isinstance(value, list) and len(value) == 1 and isinstance(value[0], dict):
            value = value[0]  # a spec's one grid block: its axes one by one (grid.seed: [0, 1] | [0, 1, 2])
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = "default" if value is None else str(value)
    return out


def spec_differences(records: Sequence[ExperimentRecord]) -> list[tuple[str, list[str]]]:
    """Every setting in which the grids differ, with each grid's value: their specs as written (name, tags and
    description aside), and the resolved config of their trials (a preset's values, an env's Table 1 widths), per
    cell the grids share. A grid without a readable spec has "?" for all."""
    from orchestrator.tracking.readback import grid_spec

    specs = [grid_spec(r.spec_text) for r in records]
    said = [_flat(s.model_dump(mode="json", exclude={"name", "tags", "description"})) if s else {} for s in specs]
    trials = [{c.cell: _flat(c.resolved()) for c in s.trials()} if s else {} for s in specs]
    shared = [cell for cell in trials[0] if all(cell in other for other in trials[1:])]
    for cell in shared:  # a trial's resolved settings, the seed aside (every grid has its own seeds)
        for grid, by_cell in zip(said, trials, strict=True):
            grid.update({f"trial.{k}": v for k, v in by_cell[cell].items() if k not in ("seed", "checkpoint_dir")})
    keys = list(dict.fromkeys(k for grid in said for k in grid))
    out = []
    for key in keys:
        values = [grid.get(key, "(not set)") if spec else "?" for grid, spec in zip(said, specs, strict=True)]
        if len(set(values)) > 1:
            out.append((key, values))
    return [(k, v) for k, v in out if not (k.startswith("trial.") and (k[6:], v) in out)]


def provenance(record: ExperimentRecord) -> str:
    """A grid's commits and machines, as its runs recorded them (``auxrl.commit``, ``cpu_model``, ``cpu_isa``)."""
    from workers.records import COMMIT_TAG

    commits = sorted({dict(r.machine).get(COMMIT_TAG, "")[:12] or "not recorded" for r in record.runs})
    cpus = sorted({f"{dict(r.machine).get('cpu_model', 'not recorded')} ({dict(r.machine).get('cpu_isa', '?')})"
                   for r in record.runs})
    taken = {r.reused_from_grid for r in record.runs if r.reused_from_grid}
    reused = "".join(f"; {sum(r.reused_from_grid == g for r in record.runs)} baseline runs are grid {g}'s "
                     f"(--reuse-baseline-from {g}), not trained here" for g in sorted(taken))
    return f"{record.experiment}: commit {', '.join(commits)}; {', '.join(cpus)}; {len(record.runs)} runs{reused}"


def _same_baseline_runs(record: ExperimentRecord, key: CellKey, reference: str) -> bool:
    """Whether every run of ``record``'s baseline cell ``key`` is one of grid ``reference``'s (reused)."""
    runs = [r for r in record.runs if (r.env, r.algo, r.her, r.aux) == tuple(key)]
    return bool(runs) and all(r.reused_from_grid == reference for r in runs)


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
        row: dict = {"env": key.env, "algo": key.algo, "her": her_text(key.her),
                     "aux": "baseline (each grid's own reference)" if key.aux == "none" else key.aux}
        norms, se80s = [], []
        for name, by_key in zip(names, cells, strict=True):
            cell: Cell = by_key[key]
            norm, se80 = _scored(cell.norm), _scored(cell.se80)
            norms.append(norm)
            se80s.append(se80)
            row[f"{name}: norm max return"] = cell.unscored_reason or _mean_text(norm)
            row[f"{name}: seeds"] = "-" if cell.unscored_reason else _seeds_text(norm)
            row[f"{name}: SE80"] = cell.unscored_reason or _mean_text(se80)
        for record, name, norm, se80 in zip(records[1:], names[1:], norms[1:], se80s[1:], strict=True):
            # a baseline's normalised max return is scaled by its own grid's reference (made of those very runs):
            # across grids that compares two scales, not a task, so it is not shown as a difference; its SE80 (how
            # soon it reached its own 80%) still differs, unless they are the same runs (--reuse-baseline-from)
            same = key.aux == "none" and _same_baseline_runs(record, key, names[0])
            row[f"{name} - {names[0]}: norm max return"] = "reference" if key.aux == "none" else \
                difference(norms[0], norm, reps=reps)
            row[f"{name} - {names[0]}: SE80"] = f"the same runs (reused from {names[0]})" if same else \
                difference(se80s[0], se80, reps=reps)
        rows.append(row)
    figures = {}
    for algo, her in dict.fromkeys((k.algo, k.her) for k in shared):
        figures[f"compare_{algo}{'_her' if her else ''}"] = _overlay(records, [k for k in shared
                                                                              if (k.algo, k.her) == (algo, her)])
    return Comparison(names, shared, only, rows, figures, spec_differences(records),
                      [provenance(r) for r in records])


def figure_title(algo: str, her: bool, grids: Sequence[str]) -> str:
    """A comparison figure's title in words: ``Learning curves, TD3: wide (solid) vs narrow (dashed)``."""
    words = {"-": "solid", "--": "dashed", ":": "dotted", "-.": "dash-dot"}
    styled = " vs ".join(f"{g} ({words[s]})" for g, s in zip(grids, LINESTYLES * len(grids), strict=False))
    return f"Learning curves, {algo.upper()}{' + HER' if her else ''}: {styled}"


def _overlay(records: Sequence[ExperimentRecord], keys: Sequence[CellKey]) -> plt.Figure:
    """Each shared cell's seed-mean curve per grid (a task's colour, a grid's line style), min-max bands."""
    from dashboards.figures import SCORE_LABELS

    envs = sorted({k.env for k in keys})
    fig, axes = plt.subplots(1, len(envs), figsize=(4.6 * len(envs), 4.8), squeeze=False)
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
        ax.legend(fontsize=7, title="task, grid (seeds)", title_fontsize=7, loc="upper center",
                  bbox_to_anchor=(0.5, -0.2), ncol=2, frameon=False)
    algo, her = keys[0].algo, keys[0].her
    fig.suptitle(f"{figure_title(algo, her, [r.experiment for r in records])}: seed mean, band = min-max across "
                 "seeds; no seed pooled across grids", fontsize=9, wrap=True)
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
             f"<h1>{html.escape(title)}</h1>", *differences_html(result),
             "<p>Each grid is scored against its own baseline; a difference is the later grid's mean minus the "
             "first's, "
             "with a bootstrap 95% interval over their seeds (none from fewer than 3 seeds a side); no seed is pooled "
             "across grids.</p>"]
    if notes:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>")
    for name, fig in result.figures.items():
        for fmt in formats:
            fig.savefig(out / f"{name}.{fmt}", dpi=DPI)
        words = figure_title(*_algo_her(name), result.grids)
        parts.append(f"<h2>{html.escape(words)}</h2><img src='{embedded_png(fig)}' alt='{html.escape(words)}'>")
        plt.close(fig)
    header = "".join(f"<th>{html.escape(k)}</th>" for k in result.rows[0])
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in row.values()) + "</tr>"
                   for row in result.rows)
    parts.append(f"<h2>Shared cells</h2><table><tr>{header}</tr>{body}</table></body></html>")
    (out / "index.html").write_text("\n".join(parts))
    return notes


def _algo_her(name: str) -> tuple[str, bool]:
    """A comparison figure's name as (algo, her): ``compare_sac_her`` is SAC with HER."""
    algo, _, her = name.removeprefix("compare_").partition("_")
    return algo, bool(her)


def differences_text(result: Comparison) -> list[str]:
    """How the grids differ, then where each ran: the comparison's first lines (the CLI's and the page's)."""
    lines = [f"how {' and '.join(result.grids)} differ ({len(result.differences)} settings):"]
    lines += [f"  {key}: " + " | ".join(f"{g} {v}" for g, v in zip(result.grids, values, strict=True))
              for key, values in result.differences] or ["  in no setting: the same spec (another run of it)"]
    lines += ["where each ran:", *(f"  {p}" for p in result.provenance)]
    return lines


def differences_html(result: Comparison) -> list[str]:
    rows = "".join("<tr><td>" + html.escape(key) + "</td>" + "".join(f"<td>{html.escape(v)}</td>" for v in values)
                   + "</tr>" for key, values in result.differences)
    head = "".join(f"<th>{html.escape(g)}</th>" for g in result.grids)
    return [f"<h2>How the grids differ ({len(result.differences)} settings)</h2>",
            f"<table id='differences'><tr><th>setting</th>{head}</tr>{rows}</table>" if rows else
            "<p>In no setting: the same spec (another run of it).</p>",
            "<p>Where each ran:</p><ul>" + "".join(f"<li>{html.escape(p)}</li>" for p in result.provenance)
            + "</ul>"]
