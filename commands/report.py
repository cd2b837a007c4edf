"""``auxrl report``: the paper's figures and tables of an experiment, attached to its parent run."""

from __future__ import annotations

import argparse
import contextlib
from collections import Counter
from pathlib import Path

from commands.common import UsageError
from orchestrator.rules.spec import directory_name


def cmd_report(args: argparse.Namespace) -> int:
    from orchestrator.tracking.counting import pool_grids
    from orchestrator.tracking.readback import load_experiment

    formats = [f.strip().lower() for f in args.format.split(",") if f.strip()]
    bad = [f for f in formats if f not in ("png", "svg", "pdf")]
    if bad or not formats:
        raise UsageError(f"--format: choose from png, svg, pdf (got {args.format!r})")
    names = args.experiment
    if twice := sorted({n for n in names if names.count(n) > 1}):
        what = "pooled with itself, it would count every seed twice" if args.pool else "compared with itself"
        raise UsageError(f"grid {twice[0]!r} is named twice: {what}; name each grid once")
    if len(names) > 1 and args.curves:
        raise UsageError("--curves reads the folders of one grid: name one experiment")
    if len(names) > 1 and not args.pool:
        return compare_grids(args, formats)
    with contextlib.ExitStack() as held:
        if args.curves:
            record = curves_record(args, names[0], held)
        elif len(names) > 1:
            record = pool_grids([load_experiment(n, tracking_uri=args.tracking_uri, all_runs=args.all_runs)
                             for n in names])
        else:
            record = load_experiment(names[0], tracking_uri=args.tracking_uri, all_runs=args.all_runs)
        return draw(args, record, formats)


def curves_record(args: argparse.Namespace, name: str, held: contextlib.ExitStack):
    """The record ``--curves`` reads: export folders imported into a store of their own (a temporary SQLite
    file, gone with the command: every rule of counting and reading applies as to the grid's own store), or one
    report directory's curves.csv."""
    from orchestrator.tracking.imports import as_exported, imported_store
    from orchestrator.tracking.portable import is_export

    folders = [Path(f) for f in args.curves]
    exports = [f for f in folders if is_export(f)]
    if exports and len(exports) < len(folders):
        plain = next(f for f in folders if not is_export(f))
        raise UsageError(f"--curves: {plain} is not an export (auxrl export) and the others are: give exports only, "
                         "or one report directory")
    if exports:
        import tempfile

        from orchestrator.tracking.portable import read_export
        from orchestrator.tracking.readback import load_experiment

        grids = {read_export(f).grid for f in exports}
        if grids != {name}:
            raise UsageError(f"--curves: the exports hold grid {', '.join(sorted(grids))}, not {name!r}")
        uri = imported_store(exports, held.enter_context(tempfile.TemporaryDirectory(prefix="auxrl-curves-")))
        args.no_attach = True  # the store is this command's own
        return as_exported(load_experiment(name, tracking_uri=uri, all_runs=args.all_runs), uri)
    if len(folders) > 1:
        raise UsageError("--curves: several folders must be exports (auxrl export); a report directory is read alone")
    from dashboards.raw_curves import CurvesError, read_record

    try:
        return read_record(folders[0], name)
    except CurvesError as err:
        raise UsageError(f"--curves: {err}") from None


def draw(args: argparse.Namespace, record, formats: list[str]) -> int:
    from orchestrator.tracking.readback import attach_artifacts

    args.experiment = record.experiment
    if not any(r.curve is not None and r.diverged_at is None for r in record.runs):
        states = ", ".join(f"{n} {s.lower()}" for s, n in Counter(r.status for r in record.runs).most_common())
        raise UsageError(f"nothing in {args.experiment!r} can be drawn or scored: none of its {len(record.runs)} "
                         f"runs ({states}) has a finite evaluation yet (see `auxrl status {args.experiment}`)")
    load_recorded_plugins(record.runs)
    from dashboards.report import build, close, write

    report = build(record, smooth_k=args.smooth, se80_reference=args.se80_reference, band=args.band)
    out = Path(args.out or Path("reports") / directory_name(args.experiment))
    written = write(report, out, formats=formats, title=f"auxrl report: {args.experiment}", record=record)
    close(report)
    from dashboards.headline import sentences

    for line in sentences(report.headline):  # the answer first, then what qualifies it
        print(line)
    for note in report.notes:
        print(f"note: {note}")
    print(f"scores read from the {report.se80_reference} curves")
    print(f"wrote {len(written)} files to {out} (open {out / 'index.html'})")
    if record.parent_run_id and not args.no_attach:
        attach_artifacts(record.parent_run_id, out, tracking_uri=args.tracking_uri)
        print(f"attached to the grid's parent run {record.parent_run_id} under report/")
    return 0


def compare_grids(args: argparse.Namespace, formats: list[str]) -> int:
    """``auxrl report A B ...``: the grids side by side (dashboards.compare), written to --out."""
    from dashboards.compare import compare, differences_text, write_comparison
    from dashboards.tables import markdown_table
    from orchestrator.tracking.readback import load_experiment

    records = [load_experiment(n, tracking_uri=args.tracking_uri, all_runs=args.all_runs) for n in args.experiment]
    result = compare(records)
    if not result.shared:
        raise UsageError(f"{' and '.join(args.experiment)} share no cell (env x algo x her x task): nothing to compare")
    out = Path(args.out or Path("reports") / directory_name("-vs-".join(args.experiment)))
    for line in differences_text(result):  # what the grids differ in, first
        print(line)
    for note in write_comparison(result, records, out, formats=formats):
        print(f"note: {note}")
    print(markdown_table(result.rows))
    print(f"wrote the comparison of {len(result.shared)} shared cells to {out} (open {out / 'index.html'})")
    return 0


def load_recorded_plugins(runs) -> None:
    """The plugins the runs were made with, as their tags record them. Nothing a store names is imported (no code
    runs from data: workers.plugins): a plugin the user did not name with --plugin is said in a line, its tasks
    and agents drawn with default colours and styles."""
    from workers.plugins import LOADED, label_modules

    modules = dict.fromkeys(module for run in runs if run.plugins for module in label_modules(run.plugins))
    for module in modules:
        if module not in LOADED:
            print(f"note: runs were made with plugin {module[:100]!r}, which auxrl does not import from a store: its "
                  f"tasks and agents are drawn with default colours and styles (--plugin {module[:100]} draws them "
                  "as registered)")
