"""A report on disk: its figures (each format), its tables (CSV with numbers, Markdown formatted) and one
self-contained ``index.html`` (figures embedded, run links that work from disk, a tracking server and MLflow's
artifact viewer, and how to read it all)."""

from __future__ import annotations

import base64
import html
import io
import json
from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt

from dashboards.analysis import Cell
from dashboards.contents import Report
from dashboards.raw_curves import write_curves
from dashboards.tables import RUNS_COLUMN, aggregate_rows, markdown_table, write_csv
from orchestrator.tracking.readback import ExperimentRecord
from orchestrator.tracking.views import compare_url, run_url

DPI = 150  # print resolution: a 4-panel figure is 2,500 px wide


HOW_TO_READ = (
    ("Learning curves", "one panel per environment, one line per auxiliary task: the mean over seeds of each "
     "run's evaluation score (deterministic policy) against training steps; the band spans the worst to the best "
     "seed by default (--band se: the mean +- its standard error; --band ci: a bootstrap 95% interval of the mean, "
     "from 3 seeds on; the caption says which). Curves may be smoothed by a trailing mean (the caption says over "
     "how many evaluations)."),
    ("Normalised max return", "(max of a run's curve - R0) / (Rmax - R0), where R0 is the baseline's (aux none) "
     "mean score at step 0 and Rmax the maximum of the baseline's seed-mean curve, within the same environment x "
     "algorithm. 1.0 is the baseline's best; above 1 beats it. Raw or smoothed curves: see 'Scores read from'."),
    ("Best eval", "each run's best evaluation in the score's own units (return; success on a goal env), from its "
     "raw curve whatever the scores are read from, as mean [worst, best] over seeds; the largest is auxrl "
     "status's best eval. Shown whether or not the group is scored: where the baseline's reference is degenerate "
     "(FetchSlide without HER, where the baseline learns nothing) it and the final score are what is left to read."),
    ("SE80", "sample efficiency: the first training step at which a run reaches R0 + 0.8 (Rmax - R0), as a "
     "fraction of all training steps (lower is better). A run that never gets there has none; 0 means the "
     "untrained agent already met the threshold. Definitions and the other readings of the paper's sentence: "
     "docs/scoring.md in auxrl's repository."),
    ("Efficiency map", "Fig. 5: normalised max return (mean over all seeds, bars worst to best) against SE80 (the "
     "mean where every seed reached the threshold, else the best seed with a bar to the end of training). Up and "
     "left is better. Each agent has its marker and bar style (the figure's title says which); markers that would "
     "hide each other are drawn a few points apart (a note names them), every other marker sits at its values. A "
     "cell that cannot be placed is named in the notes, and a panel with none placed says why on itself."),
    ("Runs", "each row's runs as seed:run id (the id's first 8 characters; table.csv holds the whole ids). Where "
     "MLflow's address is known (a tracking server, or this page opened in MLflow's artifact viewer) each links to "
     "its run and 'compare' to the row's runs side by side; in the viewer a link opens inside the viewer's own "
     "frame (it allows no new tab): copy it for a tab of its own."),
    ("Machine and code", "the CPU model, its bf16 instruction set (amx_bf16, avx512_bf16 or none) and the "
     "precision each run's updates used (params cpu_model, cpu_isa, precision_used), and the git commit the runs "
     "were submitted from (tag auxrl.commit); 'not recorded' for runs made before auxrl recorded it."),
    ("Diverged runs", "a trial whose loss, action, parameters or score became NaN or infinite: its run is FAILED "
     "with failure_reason 'diverged at step N: ...' (runs recorded before this was detected: NaN in their curve). "
     "They count toward 'k of n seeds diverged at steps ...' (table and notes), and are left out of the curves, "
     "scores, efficiency map, IQM and P(improvement): no number in this report is computed from NaN."),
)


def heading(name: str) -> str:
    """A figure's heading: curves_sac_her -> 'Learning curves: SAC + HER'."""
    if name == "efficiency_map":
        return "Efficiency map (Fig. 5)"
    if name.startswith("aux_loss_"):
        algo, _, her = name.removeprefix("aux_loss_").partition("_")
        return f"OFENet's auxiliary loss: {algo.upper()}{' + HER' if her else ''}"
    if name.startswith("curves_"):
        algo, _, her = name.removeprefix("curves_").partition("_")
        return f"Learning curves: {algo.upper()}{' + HER' if her else ''} (Figs. 3, 4)"
    return name.replace("_", " ")


# Inside MLflow's artifact viewer the page is a blob: URL in a frame sandboxed to scripts only: a link
# relative to MLflow loads nothing and a new tab or the top window is refused (probed in headless Chromium).
# Its address still names MLflow's origin, so this script makes each run link absolute there; the link then
# opens in the viewer's frame. Outside MLflow, without a known server, the ids stay text.
# That frame's sandbox is "allow-scripts" only (probed in headless Chromium, MLflow 3.18): a click can neither open
# a tab nor leave the frame, so the script also says, above the table, how to follow a link from there.
VIEWER_NOTE = ("Inside MLflow's artifact viewer these run links cannot open (its frame is sandboxed: no new tab, no "
               "navigation). Right-click a link and copy its address into a new tab, or open this report outside "
               "the viewer (auxrl report writes it to reports/NAME/index.html).")


LINK_SCRIPT = """<script>(function () {
  var m = /^blob:(https?:\\/\\/[^\\/]+)/.exec(location.href);
  if (!m) return;
  document.querySelectorAll("a[data-path]").forEach(function (a) {
    if (!a.getAttribute("href")) a.setAttribute("href", m[1] + a.getAttribute("data-path"));
  });
  var table = document.getElementById("cells");
  if (table) {
    var note = document.createElement("p");
    note.id = "viewer-note";
    note.style.border = "2px solid #c60"; note.style.padding = "4px";
    note.textContent = NOTE_TEXT;
    table.parentNode.insertBefore(note, table);
  }
})();</script>""".replace("NOTE_TEXT", json.dumps(VIEWER_NOTE))


def _run_links(report: Report, cell: Cell) -> str:
    """The cell's runs as links to MLflow (absolute where its UI is known, else made so by LINK_SCRIPT),
    and a link comparing them."""
    base, eid = report.ui_base, report.experiment_id
    links = [(f"s{r.seed}:{r.run_id[:8]}", r.run_id, run_url("", eid, r.run_id)) for r in cell.runs]
    if len(cell.runs) > 1:
        links.append(("compare", "these runs side by side", compare_url("", eid, [r.run_id for r in cell.runs])))
    out = []
    for text, title, path in links:
        href = f" href='{html.escape(base + path)}'" if base else ""
        # a new tab: inside MLflow's artifact viewer (a sandboxed frame without localStorage) MLflow's own pages
        # open blank; in a tab of their own they work (tests/test_browse.py clicks one)
        out.append(f"<a data-path='{html.escape(path)}'{href} target='_blank' rel='noopener' "
                   f"title='{html.escape(title)}'>{html.escape(text)}</a>")
    return " ".join(out)


HEADLINE_HELP = ("Each task's normalised max return and SE80 minus its baseline's (environment x algorithm), as the "
                 "difference of the seed means with a bootstrap 95% interval over seeds where both sides have at "
                 "least 3 scored seeds (below that, no interval: 2 seeds resample to the 2 values themselves); 'seeds' "
                 "is the range of the task's own seeds. Higher normalised max return is better; a negative SE80 "
                 "difference means the threshold was reached sooner. The baseline row is the reference every task is "
                 "taken from.")


def headline_html(report: Report) -> list[str]:
    """The report's first screen: the answer in words per group, then as a table."""
    if not report.headline:
        return []
    parts = ["<h2 id='answer'>The answer: each task against its baseline</h2>",
             f"<p class='help'>{html.escape(HEADLINE_HELP)}</p>"]
    groups = dict.fromkeys(line.group for line in report.headline)
    for group in groups:
        lines = [line for line in report.headline if line.group == group]
        parts.append(f"<p><b>{html.escape(group.label)}</b></p><ul>"
                     + "".join(f"<li>{html.escape(line.sentence())}</li>" for line in lines) + "</ul>")
    rows = [{k: v for k, v in line.row().items() if k != "in words"} for line in report.headline]
    parts.append("<table id='headline'><tr>" + "".join(f"<th>{html.escape(k)}</th>" for k in rows[0]) + "</tr>")
    parts += ["<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in r.values()) + "</tr>" for r in rows]
    parts.append("</table>")
    return parts


def embedded_png(fig: plt.Figure) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def write(report: Report, out: Path, *, formats: Sequence[str] = ("png",), title: str = "auxrl report",
          record: ExperimentRecord | None = None) -> list[Path]:
    """Figures (every format, DPI dots per inch), tables (CSV with numbers, Markdown formatted) and a
    self-contained index.html: its figures are embedded, so it reads the same from disk, in a browser and
    in MLflow's artifact viewer (a sandboxed frame where relative links load nothing). With the ``record``
    it was built from, its raw curves and spec too (dashboards.raw_curves), so its numbers can be recomputed."""
    out.mkdir(parents=True, exist_ok=True)
    written = write_curves(record, out) if record is not None else []
    for name, fig in report.figures.items():
        for fmt in formats:
            path = out / f"{name}.{fmt}"
            fig.savefig(path, dpi=DPI)
            written.append(path)
    agg = aggregate_rows(report.aggregates)
    answer = [line.row() for line in report.headline]
    for stem, numbers, rows in (("headline", answer, answer), ("table", report.numbers, report.table_rows),
                                ("aggregate", agg, agg), ("machine", report.machines, report.machines)):
        write_csv(out / f"{stem}.csv", numbers)
        (out / f"{stem}.md").write_text(markdown_table(rows))
        written += [out / f"{stem}.csv", out / f"{stem}.md"]
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;margin:2em;max-width:1400px}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:3px 6px;font-size:13px}img{max-width:100%}"
             "dt{font-weight:bold;margin-top:.4em}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>",
             f"<p id='se80-reading'><b>Scores read from the {html.escape(report.se80_reference)} curves.</b> SE80 "
             f"and normalised max return: {html.escape(report.reading)}.</p>"]
    parts += headline_html(report)
    for name, fig in report.figures.items():
        parts.append(f"<h2>{html.escape(heading(name))}</h2><img src='{embedded_png(fig)}' "
                     f"alt='{html.escape(heading(name))}'>")
    links = {RUNS_COLUMN: [_run_links(report, c) for c in report.cells]}
    for name, rows, html_cells in (("Per environment x algorithm x task", report.table_rows, links),
                                   ("Across environments (IQM, rliable method)", agg, {}),
                                   ("Machine and code", report.machines, {})):
        parts.append(f"<h2>{name}</h2><table{' id=cells' if html_cells else ''}>")
        if rows:
            parts.append("<tr>" + "".join(f"<th>{html.escape(k)}</th>" for k in rows[0]) + "</tr>")
            parts += ["<tr>" + "".join(f"<td>{html_cells[k][i] if k in html_cells else html.escape(str(v))}</td>"
                                       for k, v in r.items()) + "</tr>" for i, r in enumerate(rows)]
        parts.append("</table>")
    if report.notes:  # after the results: what qualifies them, not what they are
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in report.notes) + "</ul>")
    read = [("Scores read from", f"{report.se80_reference}: {report.reading}. The other reading: auxrl report "
             f"--se80-reference {'smoothed' if report.se80_reference == 'raw' else 'raw'}."), *HOW_TO_READ]
    parts.append("<h2>How to read this</h2><dl>" + "".join(
        f"<dt>{html.escape(term)}</dt><dd>{html.escape(text)}</dd>" for term, text in read) + "</dl>")
    parts.append(LINK_SCRIPT + "</body></html>")
    (out / "index.html").write_text("\n".join(parts))
    written.append(out / "index.html")
    return written
