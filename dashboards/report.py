"""``auxrl report``: an experiment's report built from what MLflow holds: the paper's Figs. 3-5, tables and notes.

``build`` scores the runs (dashboards.analysis) and gathers them into a ``Report`` (dashboards.contents): the
figures (dashboards.figures, dashboards.efficiency_map), the tables (dashboards.tables) and the notes that
say what was left out and why; ``write`` (dashboards.page) puts it on disk, bundled in index.html.

Curves (Figs. 3, 4): one figure per algorithm (and HER setting), a panel per environment, a
line per auxiliary task: seed mean of the smoothed curves with the min-max band across seeds.
Efficiency map (Fig. 5): per environment, normalised max return (mean over all seeds) against
SE80 (the mean where every seed reached the threshold, else the best seed with a bar to the end),
error bars from the worst to the best seed, TD3 solid and SAC dotted. Tables per group
and, beyond the paper, an aggregate across environments (IQM with stratified-bootstrap CIs and
the probability of improvement over the baseline).

Scores are read from the raw evaluations or, with ``se80_reference="smoothed"``, from the curves as drawn
(docs/scoring.md); the page says which. "Machine and code" lists the runs' CPU, bf16 ISA, precision and
the commit they were submitted from.

Diverged runs (NaN / inf: tagged ``auxrl.diverged_at`` by the trial, or NaN in the curve of a run
recorded before that) are not drawn and not scored: the legends, captions, tables ("k of n seeds
diverged at steps ...") and notes name them, so that no number shown is computed from NaN.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from dashboards.analysis import aggregate, has_diverged, missing_runs, score_cells
from dashboards.contents import Report
from dashboards.efficiency_map import efficiency_figure
from dashboards.figures import aux_loss_figure, curves_figure, smoothing_for
from dashboards.headline import headline
from dashboards.page import write
from dashboards.tables import aggregate_rows, diverged_note, machine_rows, numeric_rows, table_rows
from orchestrator.rules.scoring import SE80_AT_START
from orchestrator.tracking.readback import ExperimentRecord
from workers.metrics import SE80_READINGS
from workers.records import Status


def reused_baselines(runs) -> dict[str, list[str]]:
    """Grid -> the cells and seeds (``td3 s0``) of the runs taken from it by ``--reuse-baseline-from``."""
    out: dict[str, list[str]] = {}
    for r in sorted(runs, key=lambda r: (r.env, r.algo, r.her, r.seed)):
        if r.reused_from_grid:
            out.setdefault(r.reused_from_grid, []).append(f"{r.env} {r.algo}{'+her' if r.her else ''} s{r.seed}")
    return out


def build(record: ExperimentRecord, *, smooth_k: int = 3, reps: int = 2000, se80_reference: str = "raw",
          band: str = "minmax") -> Report:
    """The report of ``record``: curves smoothed by a trailing mean over ``smooth_k`` evaluations (at most a
    third of the shortest curve); scores read from the raw or the smoothed curves (``se80_reference``)."""
    if se80_reference not in SE80_READINGS:
        raise ValueError(f"se80_reference: choose from {', '.join(SE80_READINGS)} (got {se80_reference!r})")
    expected = record.expected
    smoothing = smoothing_for(record.runs, smooth_k)  # one trailing mean for every figure and the smoothed scores
    cells = score_cells(record.runs, expected, smooth_k=smoothing if se80_reference == "smoothed" else 1)
    figures: dict[str, plt.Figure] = {}
    notes: list[str] = list(record.left_out)
    for algo, her in sorted({(r.algo, r.her) for r in record.runs}):
        runs = [r for r in record.runs if (r.algo, r.her) == (algo, her)]
        figures[f"curves_{algo}{'_her' if her else ''}"] = curves_figure(runs, algo, her, smooth_k,
                                                                          all_runs=record.runs, band=band)
        if (aux_fig := aux_loss_figure(runs, algo, her)) is not None:
            figures[f"aux_loss_{algo}{'_her' if her else ''}"] = aux_fig
    figures["efficiency_map"], map_notes = efficiency_figure(cells, se80_reference)
    unfinished = [r for r in record.runs if r.status != Status.FINISHED and not has_diverged(r)]
    if unfinished:
        words = {Status.KILLED: "stopped, resumable", Status.FAILED: "failed", Status.RUNNING: "running"}
        by_status = {s: sum(r.status == s for r in unfinished) for s in sorted({r.status for r in unfinished})}
        said = ", ".join(f"{n} {words.get(s, s.lower())}" for s, n in by_status.items())
        resume = "; auxrl submit SPEC --resume continues the stopped ones" if Status.KILLED in by_status else ""
        notes.append(f"{len(unfinished)} runs are not finished ({said}): drawn as far as they got, scored only where "
                     f"the baseline is finished{resume}")
    for source, runs in reused_baselines(record.runs).items():
        notes.append(f"{len(runs)} baseline runs are grid {source}'s ({', '.join(runs)}): taken by "
                     f"--reuse-baseline-from {source} (the same resolved config), not trained in this grid")
    if expected is None:
        notes.append("no grid spec found on a parent run: expected run counts unknown")
    elif missing := sum(missing_runs(record.runs, expected).values()):
        notes.append(f"{missing} of {sum(expected.values())} trials of the grid have no run yet")
    if diverged := sum(len(c.diverged) for c in cells):
        notes.append(f"{diverged} of {len(record.runs)} runs diverged (NaN or inf in a loss, action, parameter or "
                     "score): not drawn, not scored, left out of the efficiency map, IQM and P(improvement); per cell:")
        notes += [diverged_note(c) for c in cells if c.diverged]
    for group in dict.fromkeys(c.group for c in cells):  # a scored group's remark on its reference
        remark = next(c.note for c in cells if c.group == group)
        if remark and next(c.reference for c in cells if c.group == group) is not None:
            notes.append(f"{group.label}: {remark}")
    notes += map_notes
    for cell in cells:
        # SE80 is only ever 0 for a scored run (finished, finite curve) whose step-0 evaluation met the
        # threshold: a diverged run has no SE80 (orchestrator.rules.scoring), so it never makes this note.
        at_start = sum(v == 0.0 for v in cell.se80)
        if at_start:
            notes.append(f"{cell.group.label} / {cell.aux}: SE80 = 0 for {at_start} of {cell.scored} scored seeds: "
                         f"{SE80_AT_START}")
    aggregates = aggregate(cells, reps=reps)
    algos = sorted({c.group.algo for c in cells})
    if len(algos) > 1:  # the pooled rows, then a set per algorithm, which pools none
        aggregates += [a for algo in algos for a in aggregate([c for c in cells if c.group.algo == algo], reps=reps)]
    if left_out := {a.aux: a.diverged for a in aggregates if a.diverged}:
        notes.append(f"IQM and P(improvement over baseline) leave out {sum(left_out.values())} diverged runs ("
                     + ", ".join(f"{aux}: {n}" for aux, n in left_out.items()) + "): computed from the scored "
                     "runs only")
    return Report(figures, cells, aggregates, notes, table_rows(cells), numeric_rows(cells),
                  se80_reference=se80_reference, smoothing=smoothing, machines=machine_rows(record.runs),
                  experiment_id=record.experiment_id, ui_base=record.ui_base, headline=headline(cells, reps=reps))



def close(report: Report) -> None:
    for fig in report.figures.values():
        plt.close(fig)


__all__ = ["Report", "aggregate_rows", "build", "close", "write"]
