"""``auxrl submit``: a spec's grid scheduled by Ray Tune, recorded in MLflow from the driver.

Data flows one way: spec -> TrialConfigs -> Tune trials (workers, no MLflow) -> reports ->
this driver's callback -> MLflow. Crashed trials are re-run from their last checkpoint
(``FailureConfig``); an interrupted grid resumes with Tune's restore and the same MLflow runs.

What outlives a session is plain, versioned data: Tune pickles the callbacks into ``tuner.pkl``,
so the callback pickles as a small handle (format, grid name, spec digest) that finds this
session's live recorder; and ``auxrl-grid.json`` beside Tune's files says which spec the grid
runs, where it is recorded and whether it finished. A directory of another format or spec is
refused in one line before Tune reads anything.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import ray
from ray import tune

from orchestrator.grid_callback import LiveGrid, RecordingCallback, live_grid
from orchestrator.grid_state import GridState, check_resumable, errored_trials, incompatible
from orchestrator.planning import (
    check_local_resources,
    check_resources_fit,
    longest_first,
    memory_requests,
)
from orchestrator.ray_runtime import init_ray
from orchestrator.rules.costs import KEEP_CHECKPOINTS
from orchestrator.rules.errors import SubmitError, redact, writable_dir_problem
from orchestrator.rules.shards import Shard, check_shard_resume, fingerprint, tune_name
from orchestrator.rules.spec import GridSpec
from orchestrator.rules.trial_messages import GRID_PARAM, TrialAssignment
from orchestrator.tracking.counting import finished_in_store, partitions_in_store
from orchestrator.tracking.grid import GridRecorder
from orchestrator.tracking.reuse import check_reuse, plan_reuse
from orchestrator.tracking.store import check_store
from orchestrator.tracking.uri import is_server, limit_http_retries, resolve_tracking_uri
from orchestrator.tracking.views import runs_url, view_url
from orchestrator.tracking.witness import StoreWitness
from orchestrator.trainable import run_trial_on_tune
from workers.config import TrialConfig
from workers.plugins import load_plugins
from workers.records import Status

log = logging.getLogger("auxrl")


SPILL_FILE = "tracking-outbox.jsonl"  # tracking writes the server did not take, for the next --resume




@dataclass(frozen=True)
class SubmitResult:
    finished: int
    failed: int
    interrupted: bool
    parent_run_id: str
    experiment_path: str
    undelivered: int = 0
    """Tracking writes the server never took (saved for the next --resume)."""
    lost: tuple[str, ...] = ()
    """Tracking writes the store refused for good ('op: reason'): the grid's record is incomplete."""
    store_gone: str | None = None
    """Why the grid's record or its Tune state did not survive it (a file or folder removed while it ran), or
    None."""
    diverged: int = 0
    """Of the failed: trials that diverged (a non-finite loss, action, parameter or score)."""
    already_finished: bool = False
    """--resume of a grid that had finished (or a shard whose trials had all finished in the store): nothing
    was run."""
    finished_before: int = 0
    """Of a shard's trials: those that had finished in the store before it started (not run again)."""
    reused: int = 0
    """Of the finished: baseline trials taken from another grid's runs (--reuse-baseline-from), not run."""
    tracking_uri: str = ""
    task_views: tuple[tuple[str, str], ...] = ()
    """(group, link) of the grid's task views in MLflow's UI, where a tracking server serves it."""


def _driven(storage: str, grid: str, holder: str) -> SubmitError:
    return SubmitError(f"grid {grid!r} is being run by another auxrl submit ({holder or 'another process'}) into "
                       f"{storage}: wait for it (watch it with `auxrl status {grid}`), or give this grid another name")


def _lock_path(storage: str, grid: str) -> str:
    return os.path.join(storage, f".{grid}.driver.lock")


def refuse_if_driven(storage: str, grid: str) -> None:
    """Refuse at once where another driver holds the grid's lock, before anything that driver has written
    (its Tune state: "already exists") is read; the lock itself is taken later (``one_driver``)."""
    path = _lock_path(storage, grid)
    if not os.path.exists(path):
        return
    with open(path) as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # released when the file closes: a peek
        except BlockingIOError:
            raise _driven(storage, grid, lock.read().strip()) from None


@contextlib.contextmanager
def one_driver(storage: str, grid: str) -> Iterator[None]:
    """Hold the grid's driver lock (``<storage>/.<grid>.driver.lock``, an flock) while it runs: a second
    ``auxrl submit`` of the grid into the same storage, at the same moment or later, is refused at once
    instead of running it twice. The lock goes with the process, however it ends."""
    with open(_lock_path(storage, grid), "a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            raise _driven(storage, grid, lock.read().strip()) from None
        lock.seek(0)
        lock.truncate()
        lock.write(f"pid {os.getpid()} on {socket.gethostname()}, since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        lock.flush()
        yield


def submit(spec: GridSpec, spec_text: str, *, address: str | None = None, tracking_uri: str | None = None,
           resume: bool = False, max_concurrent: int | None = None, progress: bool = True,
           ray_init_kwargs: dict | None = None, tags: dict[str, str] | None = None,
           shard: Shard | None = None, reuse_baseline_from: str | None = None) -> SubmitResult:
    """Run (or, with ``resume``, finish) the spec's grid. Everything that can be checked before a
    trial starts is checked first (tracking URI and store, storage, the resumed directory, the Ray
    cluster): each failure is a SubmitError with nothing started and nothing recorded. One driver runs a
    grid at a time (``one_driver``). ``shard`` runs one part of the grid only (orchestrator.rules.shards).
    ``reuse_baseline_from`` takes the baseline trials whose resolved config grid GRID's runs share from those
    runs instead of running them (orchestrator.tracking.reuse)."""
    with contextlib.ExitStack() as held:
        return _submit(spec, spec_text, address=address, tracking_uri=tracking_uri, resume=resume,
                       max_concurrent=max_concurrent, progress=progress, ray_init_kwargs=ray_init_kwargs, tags=tags,
                       held=held, shard=shard, reuse_from=reuse_baseline_from)


def _submit(spec: GridSpec, spec_text: str, *, address: str | None, tracking_uri: str | None, resume: bool,
            max_concurrent: int | None, progress: bool, ray_init_kwargs: dict | None,
            tags: dict[str, str] | None, held: contextlib.ExitStack, shard: Shard | None,
            reuse_from: str | None = None) -> SubmitResult:
    everything = spec.trials()
    trials: dict[str, TrialConfig] = {cfg.key: cfg for cfg in (shard.trials(everything) if shard else everything)}
    digest = spec.digest()
    storage = str(spec.storage_root)
    run_name = tune_name(spec.name, shard)  # a shard's Tune state and lock are its own
    what = f"shard {shard.label} of grid {spec.name!r}" if shard else f"grid {spec.name!r}"
    experiment_path = os.path.join(storage, run_name)
    uri = resolve_tracking_uri(tracking_uri or spec.tracking.uri)
    if problem := writable_dir_problem(storage):
        raise SubmitError(f"execution.storage_path {storage}: {problem}")
    refuse_if_driven(storage, run_name)  # a running grid is said as such, not as one that "already exists"
    exists = os.path.exists(os.path.join(experiment_path, "tuner.pkl"))
    if resume and not exists:
        check_shard_resume(storage, spec.name, shard)  # started in another number of parts: said so
        raise SubmitError(f"--resume: no interrupted {what} under {storage}")
    if not resume and exists:
        raise SubmitError(f"{what} already exists at {experiment_path}: finish it with "
                          f"--resume, or rename the grid (name:) / remove that directory")
    if reuse_from:
        check_reuse(shard=shard is not None, resume=resume)
    previous = check_resumable(experiment_path, spec) if resume else None
    if previous is not None:
        digest = previous.digest  # the grid keeps the identity it was started with (its MLflow parent run's tag)
        if previous.keys is not None:  # the same search Tune saved (a shard skips what had finished before it)
            by_key = {cfg.key: cfg for cfg in everything}
            if unknown := [key for key in previous.keys if key not in by_key]:
                raise SubmitError(f"--resume: {experiment_path} runs trial {unknown[0]}, which this spec does not "
                                  "make; resume it with the spec it was started with")
            trials = {key: by_key[key] for key in previous.keys}
    if previous is not None and previous.finished:
        # What `auxrl status` advises for failed trials: --resume retries those Tune ended in error (a
        # diverged trial ended normally in Tune, FAILED in MLflow only: it would diverge again).
        retry = errored_trials(experiment_path)
        if not retry:
            return SubmitResult(finished=previous.trials_finished, failed=previous.trials_failed, interrupted=False,
                                parent_run_id=previous.parent_run_id, experiment_path=experiment_path,
                                already_finished=True, tracking_uri=uri)
        if not tune.Tuner.can_restore(experiment_path):
            raise incompatible(experiment_path, "holds no Tune state that can be restored")
        log.info("grid %s finished earlier with %d failed trials: retrying them from their last checkpoints (%s)",
                 spec.name, len(retry), ", ".join(retry))
    requests = memory_requests(spec)
    if not (address or os.environ.get("RAY_ADDRESS") or ray.is_initialized()):
        check_local_resources(spec, requests)
    limit_http_retries()
    check_store(uri)
    finished_before = 0
    if shard and not resume:  # a shard run again (elsewhere, or afresh) adds no second result: tracking.counting
        split = fingerprint(everything, shard.count)
        if other := [p for p in partitions_in_store(uri, spec.name, digest, shard.count) if p != split]:
            raise SubmitError(f"{what}: the store holds parts of this grid in {shard.count} split otherwise "
                              f"(partition {other[0]}, this auxrl's {split}: its cost rates differ); run every part "
                              "with one auxrl version, or another N")
        done = finished_in_store(uri, spec.name, digest, trials)
        finished_before = len(done)
        if done:
            log.info("%s: %d of its %d trials finished earlier in %s (another run or an import of this spec): not "
                     "run again", what, len(done), len(trials), redact(uri))
        if len(done) == len(trials):
            return SubmitResult(finished=len(done), failed=0, interrupted=False, parent_run_id="",
                                experiment_path=experiment_path, already_finished=True, tracking_uri=uri,
                                finished_before=finished_before)
        trials = {key: cfg for key, cfg in trials.items() if key not in done}
    reuse = plan_reuse(reuse_from, list(trials.values()), tracking_uri=uri) if reuse_from else None
    for line in reuse.lines() if reuse else ():
        log.info("%s", line)
    taken = set(reuse.taken if reuse else previous.reused if previous is not None else ())
    to_run = {key: cfg for key, cfg in trials.items() if key not in taken}  # Tune's trials: the taken are runs only
    os.makedirs(storage, exist_ok=True)
    held.enter_context(one_driver(storage, run_name))  # checked here, last: nothing is written before it
    init_ray(address, plugins=spec.plugins, **(ray_init_kwargs or {}))
    check_resources_fit(spec, requests)  # before anything is recorded: a grid that cannot start leaves nothing
    recorder = GridRecorder(tracking_uri=uri, experiment=spec.name, grid_name=spec.name, digest=digest,
                            trials=trials, spill_path=os.path.join(experiment_path, SPILL_FILE),
                            tags={**spec.tags, **(tags or {})}, description=spec.description,
                            shard=shard.label if shard else None, grid_trials=everything if shard else (),
                            partition=fingerprint(everything, shard.count) if shard else None)
    parent = recorder.open_parent(spec_text=spec_text, resume=resume, wait=spec.tracking.outage_wait,
                                  parent_run_id=previous.parent_run_id if previous is not None else None)
    state = GridState(grid=spec.name, digest=digest, tracking_uri=redact(uri), parent_run_id=parent,  # no password
                      plugins={plugin.module: plugin.version for plugin in load_plugins(spec.plugins)},
                      shard=shard.label if shard else None, keys=list(trials) if shard else None,
                      reused=sorted(taken))
    if reuse is not None:
        recorder.take(reuse)  # before Tune starts: the group's baseline is finished from the first trial's end
    state.write(experiment_path)
    log.info("%s: %d trials, tracking %s (parent run %s), Tune storage %s", what, len(trials), uri, parent,
             experiment_path)

    cpu, gpu = spec.resources.cpu, spec.resources.gpu
    # Per trial: Ray starts a trial only on a node with its memory free, so it never packs more
    # Humanoid trials on a node than fit (resources.memory overrides the estimate).
    assignments = {key: TrialAssignment(key=key, trial=cfg.model_dump(mode="json"),
                                        checkpoint_every=spec.execution.checkpoint_every,
                                        segments_dir=str(Path(experiment_path) / "replay" / key.replace("/", "_"))
                                        ).to_dict() for key, cfg in to_run.items()}
    trainable = tune.with_resources(tune.with_parameters(run_trial_on_tune, assignments=assignments),
                                    lambda config: {"cpu": cpu, "gpu": gpu,
                                                    "memory": requests[TrialAssignment.key_of(config)]})
    # Longest trials first (estimated from measured steps/s): a grid's makespan is then close to
    # total work / workers instead of ending on one long trial while the other workers idle. The search is
    # over the keys alone (TrialAssignment says why).
    param_space = {GRID_PARAM: tune.grid_search([cfg.key for cfg in longest_first(to_run.values())])}
    held.enter_context(live_grid(spec.name, digest, LiveGrid(  # until submit returns: the callbacks drive it
        recorder, total_steps=sum(c.steps for c in to_run.values()), progress=progress)))
    concurrent = spec.execution.max_concurrent if max_concurrent is None else max_concurrent
    if resume:
        try:
            tuner = tune.Tuner.restore(experiment_path, trainable=trainable, resume_errored=True,
                                       param_space=param_space)
        except Exception as err:  # IncompatibleGrid, or Tune state of another Ray version
            raise incompatible(experiment_path, f"cannot be restored ({type(err).__name__}: "
                                                 f"{str(err).splitlines()[0][:200] if str(err) else ''})") from None
    else:
        tuner = tune.Tuner(
            trainable,
            param_space=param_space,
            # Reusing actors saves each trial a fresh worker process (imports of torch, MuJoCo, ...);
            # safe because a Trial seeds everything it uses and holds no global state.
            tune_config=tune.TuneConfig(max_concurrent_trials=concurrent or None, reuse_actors=True,
                                        trial_dirname_creator=lambda t: t.trial_id),
            run_config=tune.RunConfig(
                name=run_name, storage_path=storage, verbose=0, callbacks=[RecordingCallback(spec.name, digest)],
                failure_config=tune.FailureConfig(max_failures=spec.execution.max_failures),
                checkpoint_config=tune.CheckpointConfig(num_to_keep=KEEP_CHECKPOINTS),
            ),
        )
    start = time.perf_counter()
    interrupted = False
    witness = StoreWitness.of(uri)
    try:
        if to_run:  # every trial taken from another grid: nothing for Tune
            tuner.fit()
    except KeyboardInterrupt:
        interrupted = True
    rows = recorder.score()
    finished = sum(r["status"] == Status.FINISHED for r in rows)
    failed = sum(r["status"] == Status.FAILED for r in rows)
    diverged = sum(r["diverged_at"] != "" for r in rows)
    interrupted = interrupted or finished + failed < len(trials)
    if not interrupted:
        recorder.close(failed=failed)
    else:
        recorder.interrupt(f"interrupted: resume the grid with `auxrl submit SPEC --resume` ({spec.name})")
    undelivered = 0
    if not recorder.flush(wait=0 if interrupted else spec.tracking.outage_wait):
        undelivered = recorder.spill()
        log.error("tracking server %s did not take %d writes; they are saved in %s and delivered by "
                  "`auxrl submit SPEC --resume` once it answers", uri, undelivered, recorder.spill_path)
    gone = witness.gone()
    if not os.path.isfile(os.path.join(experiment_path, "tuner.pkl")):  # the Tune state removed under the grid
        gone = (f"Ray's storage {experiment_path} was removed while the grid ran: its trials could not save their "
                "checkpoints, and --resume has nothing to resume from")
    if not interrupted and not undelivered and not gone:
        replace(state, finished=True, trials_finished=finished, trials_failed=failed).write(experiment_path)
    log.info("grid %s: %d finished, %d failed (%d diverged) in %.0f s", spec.name, finished, failed, diverged,
             time.perf_counter() - start)
    served = is_server(uri)  # a tracking server serves the UI the links open
    views = tuple((g.label, view_url(runs_url(uri, recorder.experiment_id), g)) for g in recorder.task_views) \
        if served else ()
    return SubmitResult(finished=finished + finished_before, failed=failed, diverged=diverged,
                        interrupted=interrupted or undelivered > 0,
                        parent_run_id=parent, experiment_path=experiment_path, undelivered=undelivered,
                        tracking_uri=uri, task_views=views, lost=tuple(recorder.lost), finished_before=finished_before,
                        store_gone=gone, reused=len(taken))
