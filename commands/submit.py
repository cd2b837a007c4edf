"""``auxrl submit``: a spec's grid on Ray (or its --dry-run table and cost)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from commands.common import UsageError, parse_tags, stop_on_signals
from orchestrator.rules.errors import redact


def cmd_submit(args: argparse.Namespace) -> int:
    from orchestrator.rules.shards import Shard
    from orchestrator.rules.spec import load_spec

    shard = Shard.parse(args.shard) if args.shard is not None else None
    if args.shards is not None and not args.dry_run:
        raise UsageError("--shards N prints the parts of a --dry-run; to run one part: --shard K/N")
    if args.shards is not None and shard is not None:
        raise UsageError("--shard and --shards: give one (--shard K/N for a part, --shards N for every part)")
    if args.reuse_baseline_from is not None:
        from orchestrator.tracking.reuse import check_reuse

        check_reuse(shard=shard is not None or args.shards is not None, resume=args.resume)

    if args.resume:  # a plugin the grid started with, missing now: said by name before the spec is read
        from orchestrator.grid_state import check_resumed_plugins

        check_resumed_plugins(args.spec, args.plugin or [], shard)
    spec = load_spec(args.spec, plugins=args.plugin or ())  # a SpecError is a UserError: one line, exit 2
    tags = parse_tags(args.tag)
    for warning in spec.warnings():
        print(f"auxrl submit: warning: {warning}", file=sys.stderr)
    if args.dry_run:
        import os

        from orchestrator.planning import cluster_cpus, print_dry_run, print_shards

        cpus, cpus_from = (args.cpus, f"{args.cpus} CPUs") if args.cpus else \
            cluster_cpus(args.address or os.environ.get("RAY_ADDRESS"))
        if args.shards is not None:
            print_shards(spec, args.shards, cpus=cpus, cpus_from=cpus_from, tracking_uri=args.tracking_uri)
        else:
            print_dry_run(spec, per_trial=args.trials, cpus=cpus, cpus_from=cpus_from, shard=shard,
                          tracking_uri=args.tracking_uri, reuse_from=args.reuse_baseline_from)
        return 0
    from orchestrator.driver import submit

    stop_on_signals()  # SIGTERM / SIGHUP stop the grid as Ctrl-C does: its runs KILLED, resumable
    result = submit(spec, Path(args.spec).read_text(), address=args.address, tracking_uri=args.tracking_uri,
                    resume=args.resume, max_concurrent=args.max_concurrent, progress=not args.no_progress,
                    tags=tags, shard=shard, reuse_baseline_from=args.reuse_baseline_from)
    flag = f" --shard {shard.label}" if shard else ""
    what = f"shard {shard.label} of grid {spec.name}" if shard else f"grid {spec.name}"
    if result.store_gone:  # the grid ran; its record or its state did not survive it: no resume advice
        print(f"auxrl submit: error: {result.store_gone}; run the grid again, without --resume (auxrl submit "
              f"{args.spec}{flag}), where its store and storage stay", file=sys.stderr)
        return 1
    if result.undelivered:
        print(f"auxrl submit: the tracking server did not take {result.undelivered} writes (saved with the grid); "
              f"once it answers, deliver them with:\n  auxrl submit {args.spec}{flag} --resume", file=sys.stderr)
        return 75  # EX_TEMPFAIL
    if result.interrupted:
        print(f"auxrl submit: interrupted with {result.finished} trials finished; resume with:\n"
              f"  auxrl submit {args.spec}{flag} --resume", file=sys.stderr)
        return 130
    already = " (finished earlier)" if result.already_finished else ""
    diverged = f" ({result.diverged} diverged)" if result.diverged else ""
    before = f", {result.finished_before} of them earlier in this store (not run again)" \
        if result.finished_before else ""
    if result.reused:
        before += f", {result.reused} baseline trials taken from grid {args.reuse_baseline_from} (not run)"
    parent = f"MLflow parent run {result.parent_run_id} in " if result.parent_run_id else ""
    print(f"{what}{already}: {result.finished} trials finished{before}, {result.failed} failed{diverged} "
          f"({parent}{redact(result.tracking_uri)})")
    if result.already_finished and not result.parent_run_id:
        print(f"nothing to run: every trial of this part has a finished run in the store; the grid's state: "
              f"auxrl status {spec.name}")
    elif result.already_finished:
        print(f"nothing to run; to run it afresh, remove {result.experiment_path} (its MLflow runs stay; every "
              "number still counts each seed once: README)")
    print_scores(spec.name, result.tracking_uri)
    uri = f" --tracking-uri {redact(result.tracking_uri)}" if args.tracking_uri else ""
    print(f"figures and tables:  auxrl report {spec.name}{uri}\n"
          f"browse the runs:     auxrl ui{uri}" + ("" if result.task_views else "   (it prints the task views' links)"))
    for label, url in result.task_views:
        print(f"tasks vs baseline, {label}: {url}")
    if result.lost:  # never an exit 0 that looks whole
        print(f"auxrl submit: error: the store refused {len(result.lost)} of the grid's writes, so its record is "
              f"incomplete (first: {result.lost[0]})", file=sys.stderr)
        return 1
    return 1 if result.failed else 0


def print_scores(grid: str, tracking_uri: str) -> None:
    """The grid's score table, as ``auxrl status`` prints it (read back from MLflow: one result per trial), closed
    by the grid's answer once every trial of the whole grid has ended (dashboards.status.render)."""
    from dashboards.status import grid_status, render
    from orchestrator.rules.errors import UserError
    from orchestrator.tracking.readback import load_experiment

    try:
        print(render(grid_status(load_experiment(grid, tracking_uri=tracking_uri, allow_empty=True))))
    except UserError as err:  # the grid ran; only its summary could not be read back
        print(f"(the score table could not be read back: {err}; auxrl status {grid} prints it)")

