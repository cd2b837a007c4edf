"""``auxrl run``: one trial, recorded in one MLflow run (resumed into the same run). It parses and prints; the
run itself is orchestrator/single_run.py's."""

from __future__ import annotations

import argparse
import sys

from commands.common import Stopped, UsageError, parse_tags, stop_on_signals
from orchestrator.rules.run_flags import config_source, trial_config_from_args


def cmd_run(args: argparse.Namespace) -> int:
    from orchestrator.single_run import run_single
    from orchestrator.tracking.uri import resolve_tracking_uri

    if args.resume and not args.checkpoint_dir:
        raise UsageError("--resume needs --checkpoint-dir (where the checkpoint is)")
    cfg = trial_config_from_args(args)
    tags = parse_tags(args.tag)
    if source := config_source(getattr(args, "config", None)):
        tags["reproduced_from"] = source  # the run whose config.yaml this reruns
    for warning in cfg.warnings:
        print(f"auxrl run: warning: {warning}", file=sys.stderr)
    uri = resolve_tracking_uri(args.tracking_uri)
    # SIGTERM / SIGHUP end the trial as Ctrl-C does once its run exists: the run KILLED, with how to resume
    done = run_single(cfg, uri=uri, experiment=args.experiment, resume=args.resume, tags=tags,
                      progress=not args.no_progress, on_recording=stop_on_signals)
    if done.stopped is not None:
        print(f"auxrl run: {done.stopped_by} ({done.resume_hint})", file=sys.stderr)
        return done.stopped.exit_code if isinstance(done.stopped, Stopped) else 130
    if done.failure is not None:
        print(f"auxrl run: trial failed: {done.failure}", file=sys.stderr)
        return 1
    curve = done.curve
    print(f"{done.run_name}: step-0 return {curve[0].ret:.1f}, best {max(e.ret for e in curve):.1f}, final "
          f"{curve[-1].ret:.1f} (MLflow run {done.run_id})")
    if done.gone:
        print(f"auxrl run: error: {done.gone}; run it again into a store that stays", file=sys.stderr)
        return 1
    if done.lost:  # the trial ran, its record did not all land: never an exit 0 that looks whole
        print(f"auxrl run: error: the store refused {len(done.lost)} of the run's writes, so its record in {uri} is "
              f"incomplete (first: {done.lost[0]})", file=sys.stderr)
        return 1
    if not done.delivered:
        why = f" (last: {done.last_error})" if done.last_error else ""
        print(f"auxrl run: error: the store {uri} did not take the run's last writes within 60 s{why}: its record "
              "is incomplete", file=sys.stderr)
        return 1
    return 0
