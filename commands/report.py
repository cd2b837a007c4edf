"""``auxrl report``: the paper's figures and tables of an experiment, attached to its parent run."""

from __future__ import annotations

import argparse
from pathlib import Path

from commands.common import UsageError


def cmd_report(args: argparse.Namespace) -> int:
    from orchestrator.tracking.readback import attach_artifacts, load_experiment

    formats = [f.strip().lower() for f in args.format.split(",") if f.strip()]
    bad = [f for f in formats if f not in ("png", "svg", "pdf")]
    if bad or not formats:
        raise UsageError(f"--format: choose from png, svg, pdf (got {args.format!r})")
    if args.curves:
        from dashboards.raw_curves import CurvesError, read_record

        try:
            record = read_record(Path(args.curves), args.experiment)
        except CurvesError as err:
            raise UsageError(f"--curves: {err}") from None
    else:
        record = load_experiment(args.experiment, tracking_uri=args.tracking_uri, all_runs=args.all_runs)
    from dashboards.report import build, close, write

    report = build(record, smooth_k=args.smooth, se80_reference=args.se80_reference, band=args.band)
    out = Path(args.out or Path("reports") / args.experiment)
    written = write(report, out, formats=formats, title=f"auxrl report: {args.experiment}", record=record)
    close(report)
    for note in report.notes:
        print(f"note: {note}")
    print(f"scores read from the {report.se80_reference} curves")
    print(f"wrote {len(written)} files to {out} (open {out / 'index.html'})")
    if record.parent_run_id and not args.no_attach:
        attach_artifacts(record.parent_run_id, out, tracking_uri=args.tracking_uri)
        print(f"attached to the grid's parent run {record.parent_run_id} under report/")
    return 0
