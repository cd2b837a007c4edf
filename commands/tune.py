"""``auxrl tune``: Optuna studies over OFENet's widths, one per cell of a spec."""

from __future__ import annotations

import argparse
from pathlib import Path

from commands.common import UsageError


def cmd_tune(args: argparse.Namespace) -> int:
    from orchestrator.rules.spec import load_spec

    spec = load_spec(args.spec, plugins=args.plugin or ())  # a SpecError is a UserError: one line, exit 2
    if spec.tune is None:
        raise UsageError(f"{args.spec}: no tune: section (see experiments/tune_widths.yaml)")
    from orchestrator.tuning import cells, snippet, tune_spec

    if not cells(spec):
        raise UsageError(f"{args.spec}: grid.aux has no OFENet task (rwp, fsp, fsdp): nothing to tune")
    results = tune_spec(spec, Path(args.spec).read_text(), address=args.address, tracking_uri=args.tracking_uri,
                        resume=args.resume)
    from dashboards.tuning import study_figures
    from orchestrator.tracking.readback import log_figures

    for result in results:  # history and importances of each study, attached to its parent run
        log_figures(result.parent_run_id, study_figures(result.optuna_study), tracking_uri=args.tracking_uri)
    for result in results:  # the objective each study maximised and the best beside its references, on one scale
        print("\n".join(result.lines()))
    text = snippet(results)
    out = Path(args.out or f"{spec.name}.best.yaml")
    out.write_text(text)
    print(text)
    print(f"wrote {out}")
    return 0
