"""``auxrl run``'s one trial, start to end, as ``driver.py`` is a grid's: how it starts (afresh, or resumed into
its MLflow run from ``--checkpoint-dir``), the checks before anything is recorded, the trial recorded in one run,
and what came of it (``SingleRun``) for the command to print. Bad input is a ``UserError`` in one line, raised
before the store is touched where it can be."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from orchestrator.rules.errors import SubmitError, UserError, redact, writable_dir_problem

log = logging.getLogger("auxrl")


def run_handle(cfg, *, resume: bool, experiment: str, uri: str) -> tuple[str | None, str | None]:
    """What ``--checkpoint-dir`` holds decides how the run starts: (the run to continue, the run a killed
    attempt left without a checkpoint). A checkpoint without --resume, or a resume into another store or
    experiment than the run's, is refused (UserError) before anything starts."""
    from orchestrator.tracking.recorders import RUN_FILE, RunHandle
    from workers.trial import CHECKPOINT_FILE, Trial

    directory = cfg.checkpoint_dir
    if not directory:
        return None, None
    handle = RunHandle.read(directory)  # a StateFileError names the file and what to do
    checkpoint = Path(directory) / CHECKPOINT_FILE
    if not resume:
        if checkpoint.exists():
            try:
                at = f"a checkpoint at step {Trial.checkpoint_step(checkpoint):,}"
            except Exception as err:
                at = f"an unreadable checkpoint ({type(err).__name__})"
            raise UserError(f"--checkpoint-dir {directory} holds {at}: --resume to continue, or remove "
                            f"{directory} to start afresh")
        return None, handle.run_id if handle and handle.tracking_uri == redact(uri) else None
    if not checkpoint.exists():
        raise UserError(f"--resume: no checkpoint at {checkpoint}")
    if handle is None:
        log.warning("%s has no %s (a checkpoint of an older auxrl): the resumed part is recorded in a new run",
                    directory, RUN_FILE)
        return None, None
    if handle.tracking_uri != redact(uri):  # the handle holds the URI with its password redacted
        raise UserError(f"--resume: the run of {directory} is recorded in {handle.tracking_uri}, not {uri}: resume "
                        f"with --tracking-uri {handle.tracking_uri}")
    if handle.experiment != experiment:
        raise UserError(f"--resume: the run of {directory} is in experiment {handle.experiment!r}, not "
                        f"{experiment!r}: resume with --experiment {handle.experiment}")
    return handle.run_id, None


@dataclass
class SingleRun:
    """What came of one ``auxrl run``."""

    run_name: str
    run_id: str | None = None
    curve: list = field(default_factory=list)
    stopped: BaseException | None = None
    """The KeyboardInterrupt (or commands.common.Stopped, a signal) that ended it: its run KILLED."""
    stopped_by: str = ""
    resume_hint: str = ""
    failure: str | None = None
    """Why the trial failed (its run FAILED, or diverged), or None."""
    gone: str | None = None
    """Why the store no longer holds the record (its file removed while the run wrote to it), or None."""
    lost: tuple[str, ...] = ()
    delivered: bool = True
    last_error: str | None = None


def check_trial(cfg) -> None:
    """The checks that need no store: the trial fits this machine, its env builds, its device exists. A
    UserError in one line where one fails."""
    from orchestrator.planning import check_trial_fits_here
    from workers.device import resolve_device

    try:
        check_trial_fits_here(cfg)
    except SubmitError as err:
        raise UserError(str(err)) from None
    except Exception as err:  # the env cannot be built: said the same way as below
        raise UserError(f"cannot build the trial: {err}") from None
    try:  # a device this machine lacks: said before the store is made
        resolve_device(cfg.device)
    except RuntimeError as err:
        raise UserError(f"cannot build the trial: {err}") from None


def run_single(cfg, *, uri: str, experiment: str, resume: bool, tags: dict[str, str], progress: bool,
               on_recording: Callable[[], Any] = lambda: None) -> SingleRun:
    """The trial of ``cfg`` recorded in one MLflow run of ``experiment`` in ``uri`` (continued with ``resume``).
    ``on_recording`` is called once its run exists (the command then lets signals end it as Ctrl-C does)."""
    from orchestrator.tracking.recorders import RunRecorder, run_exists
    from orchestrator.tracking.store import check_store
    from orchestrator.tracking.witness import StoreWitness
    from workers.guards import Diverged
    from workers.records import Divergence, Status
    from workers.replay import UnreadableFile
    from workers.trial import CHECKPOINT_FILE, Trial

    if problem := writable_dir_problem(cfg.checkpoint_dir):
        raise UserError(f"--checkpoint-dir {cfg.checkpoint_dir}: {problem}")
    resume_run, supersedes = run_handle(cfg, resume=resume, experiment=experiment, uri=uri)
    check_trial(cfg)
    check_store(uri)  # before the trial's networks are built; after every check that needs no store
    try:
        trial = Trial(cfg)
    except Exception as err:  # env construction, device selection: bad input, nothing recorded
        raise UserError(f"cannot build the trial: {err}") from None
    result = SingleRun(cfg.run_name)
    try:
        if resume:
            path = f"{cfg.checkpoint_dir}/{CHECKPOINT_FILE}"
            try:
                trial.load(path)
            except UnreadableFile as err:  # a replay segment: the file at fault is named, not the checkpoint
                raise UserError(f"--resume: {err}: the checkpoint {path} needs it; remove {cfg.checkpoint_dir} to "
                                "start afresh") from None
            except Exception as err:
                raise UserError(f"--resume: cannot read the checkpoint {path} ({type(err).__name__}: "
                                f"{str(err)[:200]}): remove {cfg.checkpoint_dir} to start afresh") from None
            log.info("resumed from %s at step %d", path, trial.step)
        log.info("%s on %s, tracking in %s (experiment %r)", cfg.run_name, trial.device, uri, experiment)
        if resume_run and not run_exists(uri, resume_run):
            raise UserError(f"--resume: {uri} holds no run {resume_run} (the run of {cfg.checkpoint_dir}): resume "
                            f"with the store it was recorded in, or remove {cfg.checkpoint_dir} to start afresh")
        run = RunRecorder(cfg, tracking_uri=uri, experiment=experiment, handle_dir=cfg.checkpoint_dir,
                          resume_run=resume_run, supersedes=supersedes)
        result.run_id = run.run_id
        witness = StoreWitness.of(uri)
        if resume_run:
            log.info("continuing MLflow run %s", resume_run)
        run.describe(trial.run_params, {**tags, **trial.run_tags})
        on_recording()
        try:  # what precedes a checkpoint is in the store before it is written: a resume misses none
            result.curve = trial.run(run.log, progress=progress, before_checkpoint=run.flush,
                                     on_evaluation=lambda _trial, _evaluation: run.flush())
        except KeyboardInterrupt as stop:  # Ctrl-C, or a signal the command turned into one (its .signal)
            result.stopped = stop
            result.stopped_by = f"ended by {stop.signal}" if getattr(stop, "signal", None) else \
                "interrupted by the user"
            result.resume_hint = (f"resume with --resume --checkpoint-dir {cfg.checkpoint_dir}" if cfg.checkpoint_dir
                                  else "no --checkpoint-dir: run it again from step 0")
            run.finish(Status.KILLED, f"{result.stopped_by}: {result.resume_hint}")
            return result
        except Diverged as err:
            run.diverged(Divergence.of(err))
            result.failure = str(err)
            return result
        except Exception as err:
            result.failure = f"{type(err).__name__}: {err}"
            run.finish(Status.FAILED, result.failure)
            return result
        result.delivered = run.finish(Status.FINISHED)
    finally:
        trial.close()
    result.gone, result.lost, result.last_error = witness.gone(), tuple(run.lost), run.last_error
    return result
