"""``auxrl run``: one trial, recorded in one MLflow run (resumed into the same run)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from commands.common import Stopped, UsageError, log, parse_tags, stop_on_signals
from orchestrator.errors import redact
from orchestrator.run_flags import config_source, trial_config_from_args


def _run_handle(args: argparse.Namespace, cfg, uri: str):
    """What ``--checkpoint-dir`` holds decides how the run starts: (the run to continue, the run a killed
    attempt left without a checkpoint). A checkpoint without --resume, or a resume into another store or
    experiment than the run's, is refused (UsageError) before anything starts."""
    from orchestrator.tracking.recorders import RUN_FILE, RunHandle
    from workers.trial import CHECKPOINT_FILE, Trial

    directory = cfg.checkpoint_dir
    if not directory:
        return None, None
    handle = RunHandle.read(directory)  # a StateFileError names the file and what to do
    checkpoint = Path(directory) / CHECKPOINT_FILE
    if not args.resume:
        if checkpoint.exists():
            try:
                at = f"a checkpoint at step {Trial.checkpoint_step(checkpoint):,}"
            except Exception as err:
                at = f"an unreadable checkpoint ({type(err).__name__})"
            raise UsageError(f"--checkpoint-dir {directory} holds {at}: --resume to continue, or remove "
                             f"{directory} to start afresh")
        return None, handle.run_id if handle and handle.tracking_uri == redact(uri) else None
    if not checkpoint.exists():
        raise UsageError(f"--resume: no checkpoint at {checkpoint}")
    if handle is None:
        log.warning("%s has no %s (a checkpoint of an older auxrl): the resumed part is recorded in a new run",
                    directory, RUN_FILE)
        return None, None
    if handle.tracking_uri != redact(uri):  # the handle holds the URI with its password redacted
        raise UsageError(f"--resume: the run of {directory} is recorded in {handle.tracking_uri}, not {uri}: resume "
                         f"with --tracking-uri {handle.tracking_uri}")
    if handle.experiment != args.experiment:
        raise UsageError(f"--resume: the run of {directory} is in experiment {handle.experiment!r}, not "
                         f"{args.experiment!r}: resume with --experiment {handle.experiment}")
    return handle.run_id, None


def cmd_run(args: argparse.Namespace) -> int:
    from orchestrator.errors import SubmitError, writable_dir_problem
    from orchestrator.planning import check_trial_fits_here
    from orchestrator.tracking.recorders import RunRecorder, run_exists
    from orchestrator.tracking.store import check_store, resolve_tracking_uri
    from orchestrator.tracking.witness import StoreWitness
    from workers.guards import Diverged
    from workers.records import Divergence, Status
    from workers.replay import UnreadableFile
    from workers.trial import CHECKPOINT_FILE, Trial

    if args.resume and not args.checkpoint_dir:
        raise UsageError("--resume needs --checkpoint-dir (where the checkpoint is)")
    cfg = trial_config_from_args(args)
    tags = parse_tags(args.tag)
    if source := config_source(getattr(args, "config", None)):
        tags["reproduced_from"] = source  # the run whose config.yaml this reruns
    for warning in cfg.warnings:
        print(f"auxrl run: warning: {warning}", file=sys.stderr)
    uri = resolve_tracking_uri(args.tracking_uri)
    if problem := writable_dir_problem(cfg.checkpoint_dir):
        raise UsageError(f"--checkpoint-dir {cfg.checkpoint_dir}: {problem}")
    resume_run, supersedes = _run_handle(args, cfg, uri)
    try:
        check_trial_fits_here(cfg)
    except SubmitError as err:
        raise UsageError(str(err)) from None
    except Exception as err:  # the env cannot be built: said the same way as below
        raise UsageError(f"cannot build the trial: {err}") from None
    try:  # a device this machine lacks: said before the store is made
        from workers.device import resolve_device

        resolve_device(cfg.device)
    except RuntimeError as err:
        raise UsageError(f"cannot build the trial: {err}") from None
    check_store(uri)  # before the trial's networks are built; after every check that needs no store
    try:
        trial = Trial(cfg)
    except Exception as err:  # env construction, device selection: bad input, nothing recorded
        raise UsageError(f"cannot build the trial: {err}") from None
    try:
        if args.resume:
            path = f"{cfg.checkpoint_dir}/{CHECKPOINT_FILE}"
            try:
                trial.load(path)
            except UnreadableFile as err:  # a replay segment: the file at fault is named, not the checkpoint
                raise UsageError(f"--resume: {err}: the checkpoint {path} needs it; remove {cfg.checkpoint_dir} to "
                                 "start afresh") from None
            except Exception as err:
                raise UsageError(f"--resume: cannot read the checkpoint {path} ({type(err).__name__}: "
                                 f"{str(err)[:200]}): remove {cfg.checkpoint_dir} to start afresh") from None
            log.info("resumed from %s at step %d", path, trial.step)
        log.info("%s on %s, tracking in %s (experiment %r)", cfg.run_name, trial.device, uri, args.experiment)
        if resume_run and not run_exists(uri, resume_run):
            raise UsageError(f"--resume: {uri} holds no run {resume_run} (the run of {cfg.checkpoint_dir}): resume "
                             f"with the store it was recorded in, or remove {cfg.checkpoint_dir} to start afresh")
        run = RunRecorder(cfg, tracking_uri=uri, experiment=args.experiment, handle_dir=cfg.checkpoint_dir,
                          resume_run=resume_run, supersedes=supersedes)
        witness = StoreWitness.of(uri)
        if resume_run:
            log.info("continuing MLflow run %s", resume_run)
        run.describe(trial.run_params, {**tags, **trial.run_tags})

        stop_on_signals()  # SIGTERM / SIGHUP end the trial as Ctrl-C does: its run KILLED, with how to resume

        try:  # what precedes a checkpoint is in the store before it is written: a resume misses none
            curve = trial.run(run.log, progress=not args.no_progress, before_checkpoint=run.flush,
                              on_evaluation=lambda _trial, _evaluation: run.flush())
        except KeyboardInterrupt as stop:
            by = f"ended by {stop.signal}" if isinstance(stop, Stopped) else "interrupted by the user"
            hint = f"resume with --resume --checkpoint-dir {cfg.checkpoint_dir}" if cfg.checkpoint_dir else \
                "no --checkpoint-dir: run it again from step 0"
            run.finish(Status.KILLED, f"{by}: {hint}")
            print(f"auxrl run: {by} ({hint})", file=sys.stderr)
            return stop.exit_code if isinstance(stop, Stopped) else 130
        except Diverged as err:
            run.diverged(Divergence.of(err))
            print(f"auxrl run: trial failed: {err}", file=sys.stderr)
            return 1
        except Exception as err:
            reason = f"{type(err).__name__}: {err}"
            run.finish(Status.FAILED, reason)
            print(f"auxrl run: trial failed: {reason}", file=sys.stderr)
            return 1
        delivered = run.finish(Status.FINISHED)
    finally:
        trial.close()
    best = max(e.ret for e in curve)
    print(f"{cfg.run_name}: step-0 return {curve[0].ret:.1f}, best {best:.1f}, final {curve[-1].ret:.1f} "
          f"(MLflow run {run.run_id})")
    if gone := witness.gone():
        print(f"auxrl run: error: {gone}; run it again into a store that stays", file=sys.stderr)
        return 1
    if lost := run.lost:  # the trial ran, its record did not all land: never an exit 0 that looks whole
        print(f"auxrl run: error: the store refused {len(lost)} of the run's writes, so its record in {uri} is "
              f"incomplete (first: {lost[0]})", file=sys.stderr)
        return 1
    if not delivered:
        why = f" (last: {run.last_error})" if run.last_error else ""
        print(f"auxrl run: error: the store {uri} did not take the run's last writes within 60 s{why}: its record "
              "is incomplete", file=sys.stderr)
        return 1
    return 0
